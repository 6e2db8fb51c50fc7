"""Time the full control step for the pseudoinverse baseline and each QP backend.

Usage: .venv/bin/python bench/bench_qp.py [--cycles N] [--json] [--backends a,b,...]
Prints a table (or, with --json, the object of ``service.bench.run_qp_bench``), plus the
per-part breakdown (build, solve) and the status counts of each backend.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from service.bench import format_qp_bench, run_backend, run_qp_bench


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=2000, help="states per case")
    ap.add_argument("--backends", default="osqp,daqp,qpsolvers:daqp,qpsolvers:osqp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--breakdown", action="store_true", help="also time build/solve parts")
    args = ap.parse_args()
    names = tuple(n for n in args.backends.split(",") if n)
    result = run_qp_bench(args.cycles, names, args.seed)
    if args.json:
        print(json.dumps(result))
        return
    print(format_qp_bench(result))
    if args.breakdown:
        print("\nbreakdown (µs, p50 / p99), statuses, worst position excess after the step")
        for name in ("pinv", *names):
            b = run_backend(name, args.cycles, args.seed)
            qp_part = b.build_us + b.solve_us
            print(
                f"{name:18s} build {np.percentile(b.build_us, 50):6.1f}/"
                f"{np.percentile(b.build_us, 99):6.1f}  build+solve "
                f"{np.percentile(qp_part, 50):6.1f}/{np.percentile(qp_part, 99):6.1f}  "
                f"kinematics+rest {np.percentile(b.step_us - qp_part, 50):7.1f}  "
                f"{b.statuses}  {b.max_position_excess:.2e}"
            )


if __name__ == "__main__":
    main()
