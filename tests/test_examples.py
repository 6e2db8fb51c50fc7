"""examples/: the scripts run, and what they print is what the Python API returns."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_run_scenario_example_prints_the_summary_and_plots(tmp_path: Path) -> None:
    from service.config.load import load_scenario
    from service.runner import run_scenario

    scenario = ROOT / "scenarios" / "paper_closed_100g.toml"
    overrides = ["trajectory.edge_mm=2", "settle_s=0"]  # a 2 mm cube: a few seconds
    png = tmp_path / "error.png"
    cmd = [sys.executable, str(ROOT / "examples" / "run_scenario.py"), str(scenario), str(png)]
    for item in overrides:
        cmd += ["--set", item]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000

    printed = {}
    for kind in ("true", "measured"):
        m = re.search(
            rf"^{kind} error \(mm\): mean (\S+) max (\S+) rms (\S+)$", out.stdout, re.MULTILINE
        )
        assert m is not None, out.stdout
        printed[kind] = dict(zip(("mean", "max", "rms"), map(float, m.groups()), strict=True))
    # The simulator is seeded and runs in lock-step: the same scenario gives the same figures.
    summary = run_scenario(load_scenario(scenario, overrides)).summary
    for kind, figures in printed.items():
        for stat, value in figures.items():
            assert value == pytest.approx(summary["error_mm"][kind][stat], abs=5e-7)
    assert f"hard-limit violations: {sum(summary['violations'].values())}" in out.stdout
