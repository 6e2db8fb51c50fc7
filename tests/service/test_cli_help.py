"""The command line's own description: every flag and argument has a help text; --version."""

import argparse
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import service
from service.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[2]


def _parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    out = [("contiq", build_parser())]
    for name, parser in out:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                out += [(f"{name} {n}", p) for n, p in action.choices.items()]
    return out


def test_every_command_and_every_flag_has_help() -> None:
    missing = []
    parsers = _parsers()
    assert len(parsers) > 10  # the subcommands were found
    for name, parser in parsers:
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if not action.help or action.help == argparse.SUPPRESS:
                missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}")
            if isinstance(action, argparse._SubParsersAction):
                missing += [f"{name} {c.dest}" for c in action._choices_actions if not c.help]
    assert missing == []


def test_version_is_the_package_version(capsys: pytest.CaptureFixture[str]) -> None:
    # One place: pyproject's version, read back through the installed metadata.
    with open(ROOT / "pyproject.toml", "rb") as f:
        declared = tomllib.load(f)["project"]["version"]
    assert service.__version__ == declared
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out == f"contiq {declared}\n"
    # The console script's own process says the same.
    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "--version"], capture_output=True, text=True
    )
    assert out.returncode == 0 and out.stdout.strip() == f"contiq {declared}"
