"""How well this machine's cores run in parallel right now: a pure-Python loop, timed alone
and then as two processes at once. The ratio tells how much a two-process benchmark
(bench/four_runs.py) can gain on a shared VM at the moment it is run.

    .venv/bin/python bench/parallel_check.py [--iterations 30000000]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time


def spin(iterations: int) -> float:
    t0 = time.perf_counter()
    s = 0
    for i in range(iterations):
        s += i * i % 7
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--iterations", type=int, default=30_000_000, help="loop iterations")
    args = ap.parse_args(argv)
    if args.iterations < 1:
        ap.error(f"--iterations must be >= 1, got {args.iterations}")
    alone = spin(args.iterations)
    with multiprocessing.get_context("fork").Pool(2) as pool:
        pair = pool.map(spin, [args.iterations] * 2)
    # Two loops' work in the time of the slower one, against one loop's alone.
    speedup = 2.0 * alone / max(pair)
    print(
        json.dumps(
            {
                "alone_s": round(alone, 2),
                "two_at_once_s": [round(t, 2) for t in pair],
                "parallel_speedup": round(speedup, 2),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
