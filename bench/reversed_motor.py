"""How fast the motor-following monitor sees a reversed motor on the paper's cube: the
0 g closed-loop scenario with motor j reversed 20 s into the cube, for each motor.

    .venv/bin/python bench/reversed_motor.py            # motors 0-5, 2 processes

Prints, per motor: the time from the reversal to the FAULT (ms), its reason, the motor's
commanded speed just before the reversal (from a run without the fault) and the largest
true tip error between the reversal and the FAULT (mm).
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from service.config.load import load_scenario
from service.runner import RunResult, run_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper_closed_0g.toml"
AT_S = 20.0


def _run(motor: int | None) -> RunResult:
    sets = []
    if motor is not None:
        sets = [f'faults=[{{t_s = {AT_S}, kind = "motor_reversed", value = {motor}}}]']
    return run_scenario(load_scenario(SCENARIO, sets))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    ctx = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx) as pool:
        results = list(pool.map(_run, [None, 0, 1, 2, 3, 4, 5]))
    clean, runs = results[0], results[1:]
    t_c = np.asarray(clean.trace.t_s) - clean.summary["trajectory_t0_s"]
    m_c = np.asarray(clean.trace.motors_cmd)
    k0 = int(np.argmin(np.abs(t_c - AT_S)))
    speed = (m_c[k0] - m_c[k0 - 25]) / (t_c[k0] - t_c[k0 - 25])
    print(
        "| motor | speed before (mm/s, rad/s) | reversal → FAULT ms | tip error until then mm "
        "| reason |"
    )
    print("|---|---|---|---|---|")
    for j, res in enumerate(runs):
        s = res.summary
        t = np.asarray(res.trace.t_s) - s["trajectory_t0_s"]
        if not s["faults"]:
            print(f"| {j} | {speed[j]:+.3f} | no FAULT | | |")
            continue
        f = s["faults"][0]
        t_f = f["t_s"] - s["trajectory_t0_s"]
        err = np.linalg.norm(np.asarray(res.trace.p_true_mm) - np.asarray(res.trace.p_d_mm), axis=1)
        seen = err[(t >= AT_S) & (t <= t_f)]
        worst = float(seen.max()) if seen.size else float("nan")
        print(f"| {j} | {speed[j]:+.3f} | {(t_f - AT_S) * 1e3:.0f} | {worst:.3f} | {f['reason']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
