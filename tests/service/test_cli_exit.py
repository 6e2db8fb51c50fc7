"""contiq run's exit codes (README.md) and its strict JSON, through service.cli.main."""

import json
from pathlib import Path
from typing import Any

import pytest

from service.cli import main

POINT = """version = 1
settle_s = 0.2
[trajectory]
kind = "point"
target_mm = [5.0, 0.0, 208.0]
"""


def _write(tmp_path: Path, text: str) -> str:
    p = tmp_path / "s.toml"
    p.write_text(POINT + text)
    return str(p)


def _strict(text: str) -> Any:
    def refuse(token: str) -> None:
        raise ValueError(f"not JSON: {token}")

    return json.loads(text, parse_constant=refuse)


def test_json_without_measured_samples_is_strict_json_with_null(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The tracker is occluded for the whole (open-loop) run: no measured sample at all. Its
    # clock runs in step with the host's here: with the default 1 ms offset the last frame
    # acquired before the dropout is stamped inside the run and counts as measured.
    path = _write(
        tmp_path,
        '[controller]\nloop = "open"\n'
        "[tracker]\nclock_offset_s = 0.0\n"
        '[[faults]]\nt_s = 0.0\nkind = "tracker_dropout"\nduration_s = 100.0\n',
    )
    assert main(["run", path, "--json"]) == 0
    summary = _strict(capsys.readouterr().out)
    assert summary["error_mm"]["measured"] == {"mean": None, "max": None, "rms": None}
    assert summary["error_mm"]["true"]["mean"] >= 0.0


def test_a_run_that_faults_exits_4_after_its_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(
        tmp_path,
        '[safety]\nstale_action = "fault"\n'
        '[[faults]]\nt_s = 0.3\nkind = "tracker_dropout"\nduration_s = 100.0\n',
    )
    assert main(["run", path, "--json"]) == 4
    out = capsys.readouterr()
    assert _strict(out.out)["state"] == "FAULT"
    assert "run ended in FAULT: tracker stale" in out.err


def test_a_link_lost_in_the_run_exits_3_after_its_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path, '[[faults]]\nt_s = 0.3\nkind = "link_loss"\n')
    assert main(["run", path]) == 3
    out = capsys.readouterr()
    assert "state FAULT" in out.out and "true error" in out.out  # the summary was printed
    assert "actuator link" in out.err and "Traceback" not in out.err


def test_a_device_that_does_not_answer_exits_3_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(
        tmp_path,
        '[controller]\nloop = "open"\n'
        '[hardware]\nboard = "udp://127.0.0.1:9"\nconnect_timeout_s = 0.3\n',
    )
    assert main(["run", path]) == 3
    err = capsys.readouterr().err
    assert err.startswith("contiq: device error:") and "127.0.0.1:9" in err


def test_invalid_input_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path, '[[faults]]\nt_s = 0.3\nkind = "load"\n')
    assert main(["run", path]) == 2
    assert "faults.0.value" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "missing.toml")]) == 2


def test_a_calibration_with_a_blind_tracker_stops_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Before: NaN widths became a compensation of zero and the run went on, silently.
    path = _write(
        tmp_path,
        "[compensation]\nidentify = true\n[tracker]\nocclusion_windows_s = [[0.0, 1000.0]]\n",
    )
    assert main(["run", path]) == 3
    err = capsys.readouterr().err
    assert "motion calibration: no hysteresis width measured for slider 2 (0 tracker" in err


def test_a_reader_that_went_away_is_not_a_device_error() -> None:
    """``contiq vertices | head -1``: standard output's reader closes first; the command
    stops quietly with 141 (128 + SIGPIPE), not "device error" and 3."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the first line
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "service.cli", "vertices"],
            cwd=root,
            stdout=w,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
        )
    finally:
        os.close(w)
    assert proc.returncode == 141, proc.stderr
    assert proc.stderr == ""  # neither "device error" nor the interpreter's failed flush


def test_a_devices_broken_pipe_is_still_a_device_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import service.cli as cli

    def broken(args: object) -> int:
        raise BrokenPipeError(32, "Broken pipe")  # a device's socket, stdout is fine

    monkeypatch.setattr(cli, "_cmd_vertices", broken)
    assert cli.main(["vertices"]) == cli.EXIT_DEVICE
    assert "contiq: device error: [Errno 32] Broken pipe" in capsys.readouterr().err
