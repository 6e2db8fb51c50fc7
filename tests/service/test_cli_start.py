"""The command line starts light and starts its workers first (service.workers): nothing
heavy at import, and a command that fails after its workers started leaves none behind."""

import multiprocessing
import subprocess
import sys
from pathlib import Path

import pytest

from service.cli import main

ROOT = Path(__file__).resolve().parents[2]


def test_importing_the_command_line_imports_no_kernels() -> None:
    """`contiq --help` and a sweep's spawned workers (which import the command line as their
    main module) do not pay numba's start-up or the kernels' cache loads for it."""
    code = (
        "import sys, service.cli; "
        "print(sorted(m for m in ('numba', 'kinematics', 'scipy.optimize', 'drivers.sim') "
        "if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("command", ["sweep", "tune"])
def test_a_malformed_file_after_the_workers_started_leaves_no_worker(
    tmp_path: Path, command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('version = 1\nname = "bad"\n[parameters]\n"controller.gain_1_s" = "x"\n')
    args = [command, str(bad), "--workers", "2", "--out", str(tmp_path / "out")]
    if command == "tune":
        args += ["--trials", "2"]
    assert main(args) == 2
    assert "gain_1_s" in capsys.readouterr().err
    assert multiprocessing.active_children() == []
