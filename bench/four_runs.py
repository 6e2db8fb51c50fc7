"""The simulator-speed target of issue 5: the four paper cube runs (open/closed × 0/100 g)
at a 2 ms servo cycle, controller and motion calibration included, in at most 60 s of wall
time in total on the project's 2-core machine.

    .venv/bin/python bench/four_runs.py             # two runs at a time (one per core)
    .venv/bin/python bench/four_runs.py --jobs 1    # one after the other, in one process

Prints one JSON line per run (simulated seconds, wall seconds, simulated/wall ratio, the
loop's compute time per cycle) and a last line with the total wall time from the first
start to the last end, the sum of the runs' own wall times, and the mean error of each run
(so a speed-up that changed the results would show).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.config.load import load_scenario
from service.runner import run_scenario

ROOT = Path(__file__).resolve().parents[1]
CASES = [(loop, load) for loop in ("open", "closed") for load in (0, 100)]


def run_case(case: tuple[str, int]) -> dict[str, Any]:
    loop, load = case
    sc = load_scenario(ROOT / "scenarios" / f"paper_{loop}_{load}g.toml")
    t0 = time.perf_counter()
    s = run_scenario(sc).summary
    wall = time.perf_counter() - t0
    return {
        "case": f"{loop}-{load}g",
        "sim_s": round(s["duration_s"], 1),
        "wall_s": round(wall, 2),
        "sim_per_wall": round(s["duration_s"] / wall, 2),
        "cycle_us_p50": round(s["cycle_us"]["p50"], 1),
        "mean_error_mm": round(s["error_mm"]["true"]["mean"], 4),
        "max_error_mm": round(s["error_mm"]["true"]["max"], 4),
        "violations": sum(s["violations"].values()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--jobs",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="runs at a time, each in its own process (default: 2, or 1 on a 1-core machine)",
    )
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs must be >= 1, got {args.jobs}")
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    if args.jobs == 1:
        for case in CASES:
            rows.append(run_case(case))
            print(json.dumps(rows[-1]), flush=True)
    else:
        # Fork: the children inherit the imported modules, so none pays the imports again.
        ctx = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx) as pool:
            for row in pool.map(run_case, CASES):
                rows.append(row)
                print(json.dumps(row), flush=True)
    total = time.perf_counter() - t0
    sim = sum(r["sim_s"] for r in rows)
    print(
        json.dumps(
            {
                "jobs": args.jobs,
                "total_wall_s": round(total, 1),
                "sum_of_run_wall_s": round(sum(r["wall_s"] for r in rows), 1),
                "simulated_s": round(sim, 1),
                "sim_per_wall": round(sim / total, 2),
                "target_s": 60.0,
                "met": total <= 60.0,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
