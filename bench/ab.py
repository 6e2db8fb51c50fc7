"""This checkout against a baseline checkout, in one window, alternating (issue 22).

Usage:
    git clone -q /work/main /tmp/base && git -C /tmp/base checkout -q <commit>
    .venv/bin/python bench/ab.py --baseline /tmp/base [--repeats 3] [--only run,paper,sweep]

Each job runs in a fresh process (``python -m service.cli ...`` with the checkout as the
working directory, so each imports its own code) under this venv's interpreter; the two
checkouts alternate (ABBA...) so the machine's drift falls on both alike. A first untimed
pass of each compiles the checkout's numba cache. Jobs:

- ``run``: ``contiq run scenarios/paper_closed_100g.toml --json``: its ``sim_speed``
  (simulated over wall time, the motion calibration included in both) and ``cycle_us``
  p50 (the loop's compute per cycle), and the process's wall time;
- ``paper``: ``contiq paper --out DIR`` (8 runs, two workers): wall time;
- ``sweep``: ``contiq sweep scenarios/sweeps/bench_point.toml --workers 1 --no-report``
  (32 short runs): wall time.

Prints each measurement, then per job the medians and the ratio baseline / this.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _cli(cwd: Path, *args: str) -> tuple[float, str]:
    t0 = time.perf_counter()
    out = subprocess.run(
        [PY, "-m", "service.cli", *args], cwd=cwd, capture_output=True, text=True, check=False
    )
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(f"{cwd}: contiq {' '.join(args)} failed:\n{out.stderr[-2000:]}")
    return wall, out.stdout


def _job(name: str, cwd: Path, tmp: Path) -> dict[str, float]:
    if name == "run":
        wall, out = _cli(cwd, "run", "scenarios/paper_closed_100g.toml", "--json")
        s = json.loads(out)
        return {"wall_s": wall, "sim_speed": s["sim_speed"], "cycle_us_p50": s["cycle_us"]["p50"]}
    if name == "paper":
        wall, _ = _cli(cwd, "paper", "--out", tempfile.mkdtemp(dir=tmp))
        return {"wall_s": wall}
    if name == "sweep":
        out_dir = tempfile.mkdtemp(dir=tmp)  # a fresh folder: a sweep resumes into an old one
        wall, _ = _cli(cwd, "sweep", "scenarios/sweeps/bench_point.toml", "--workers", "1",
                       "--no-report", "--out", out_dir)  # fmt: skip
        return {"wall_s": wall}
    raise SystemExit(f"unknown job {name!r}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--baseline", required=True, type=Path, help="the baseline checkout")
    ap.add_argument("--repeats", type=int, default=3, help="pairs per job (default 3)")
    ap.add_argument("--only", default="run,paper,sweep", help="jobs, comma-separated")
    args = ap.parse_args()
    sides = {"baseline": args.baseline.resolve(), "this": ROOT}
    jobs = [j for j in args.only.split(",") if j]
    results: dict[str, dict[str, list[dict[str, float]]]] = {
        j: {"baseline": [], "this": []} for j in jobs
    }
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for cwd in sides.values():  # compile each checkout's numba cache, untimed
            _cli(cwd, "run", "scenarios/paper_closed_0g.toml", "--json")
        for job in jobs:
            for i in range(args.repeats):
                order = ["baseline", "this"] if i % 2 == 0 else ["this", "baseline"]
                for side in order:
                    r = _job(job, sides[side], tmp)
                    results[job][side].append(r)
                    shown = ", ".join(f"{k} {v:.2f}" for k, v in r.items())
                    print(f"{job:6s} {side:8s} {shown}", flush=True)
    print()
    for job in jobs:
        keys = results[job]["this"][0].keys()
        for k in keys:
            b = statistics.median(r[k] for r in results[job]["baseline"])
            t = statistics.median(r[k] for r in results[job]["this"])
            print(f"{job:6s} {k:13s} baseline {b:9.2f}  this {t:9.2f}  baseline/this {b / t:5.2f}")


if __name__ == "__main__":
    main()
