"""SIGTERM / SIGINT to ``contiq run``: the loop brakes to rest, holds, the summary is
printed, and the exit code says the run was interrupted (143 / 130), no traceback."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.wallclock


@pytest.mark.parametrize(
    ("sig", "code", "name"), [(signal.SIGTERM, 143, "SIGTERM"), (signal.SIGINT, 130, "SIGINT")]
)
def test_a_signal_brakes_holds_and_reports(sig: int, code: int, name: str) -> None:
    cmd = [sys.executable, "-m", "service.cli", "run", "scenarios/paper_closed_0g.toml", "--json"]
    # The 80 mm cube at 5 mm/s: 4 min of simulated motion, far longer than the wait below
    # even at the simulator's best speed.
    cmd += ["--set", "compensation.identify=false", "--set", "trajectory.v_max_mm_s=5"]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    time.sleep(4.0)  # imports, then into the cube
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "Traceback" not in err
    summary = json.loads(out)
    assert summary["interrupted"] == name
    assert summary["state"] == "ENABLED" and not [
        f for f in summary["faults"] if f["state"] == "FAULT"
    ]
    assert f"interrupted by {name}" in err
