"""How a closed loop recovers from a load hung in mid-edge (issue 20's load step).

Runs ``scenarios/paper_closed_load_step.toml`` (the unloaded cube, 100 g hung 20 s in) with
any ``--set``, then reads the run's trace: the true tip error's peak (mm) and when it was,
the error at fixed times after the peak (mm, with the largest within ±0.1 s of each, since
the hung weight rings), and the recovery time: the first time after the peak from which
every cycle of the next ``--hold-s`` (1 s) stays under ``--below-mm`` (0.5 mm). Issue 20's
target is a recovery within 1 s.

    .venv/bin/python bench/load_step.py
    .venv/bin/python bench/load_step.py --set controller.max_correction_mm_s=60

Prints one JSON line. Not a timed test (simulated time, lock-step).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
from numpy.typing import NDArray

from service.config.load import load_scenario
from service.runner import run_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper_closed_load_step.toml"
AFTER_S = (0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0)


def recovery_s(
    t_s: NDArray[np.float64],
    err_mm: NDArray[np.float64],
    t0_s: float,
    below_mm: float,
    hold_s: float,
) -> float | None:
    """The first time after ``t0_s`` (s, relative to it) from which the error stays below
    ``below_mm`` for ``hold_s``; None if it never does before the run ends."""
    over = np.flatnonzero((t_s > t0_s) & (err_mm >= below_mm))
    # Candidates start just after an over-threshold cycle (or at t0 if none follows it).
    starts = [t0_s] + [float(t_s[i]) for i in over]
    for start in starts:
        window = (t_s > start) & (t_s <= start + hold_s)
        if t_s[-1] < start + hold_s:
            return None
        if np.all(err_mm[window] < below_mm):
            return start - t0_s
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", action="append", default=[], metavar="K=V", help="scenario override")
    ap.add_argument("--below-mm", type=float, default=0.5)
    ap.add_argument("--hold-s", type=float, default=1.0)
    args = ap.parse_args(argv)
    res = run_scenario(load_scenario(str(SCENARIO), list(args.set)))
    tr = res.trace
    t = np.asarray(tr.t_s, dtype=float)
    err = np.linalg.norm(np.asarray(tr.p_true_mm) - np.asarray(tr.p_d_mm), axis=1)
    err = np.where(np.asarray(tr.in_window, dtype=bool), err, 0.0)
    k = int(np.argmax(err))
    t_peak = float(t[k])
    after = {}
    for dt in AFTER_S:
        j = int(np.argmin(np.abs(t - (t_peak + dt))))
        near = (t >= t_peak + dt - 0.1) & (t <= t_peak + dt + 0.1)
        after[f"{dt:g}"] = {
            "mm": round(float(err[j]), 3),
            "max_pm_0.1s_mm": round(float(err[near].max()), 3),
        }
    rec = recovery_s(t, err, t_peak, args.below_mm, args.hold_s)
    s = res.summary
    print(
        json.dumps(
            {
                "set": args.set,
                "state": s["state"],
                "true_mean_mm": round(float(s["error_mm"]["true"]["mean"]), 3),
                "peak_mm": round(float(err[k]), 3),
                "peak_t_s": round(t_peak, 2),
                "after_peak_s": after,
                "recovery_s": None if rec is None else round(rec, 2),
                "below_mm": args.below_mm,
                "hold_s": args.hold_s,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
