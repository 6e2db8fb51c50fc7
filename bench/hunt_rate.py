"""What the hunting guard watches: the smoothed correction's rate, RMS over a window.

Runs a scenario (or a plant of bench/family.py's family with the law ``ours``) with the
guard off, records the estimator's correction rate every cycle (mm/s), and prints the
distribution of its RMS over ``--window-s`` (an exponential mean of the square, as
``estimator.hunt_rate_mm_s`` sees it) from ``--skip-s`` after the start (past the motion
calibration and the first sync): p50, p90 and max (mm/s), beside the run's error and
commanded jerk. A loop that hunts stands out; the guard's threshold sits between the two.

    .venv/bin/python bench/hunt_rate.py scenarios/paper_closed_100g.toml
    .venv/bin/python bench/hunt_rate.py 113          # a family plant
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import family
import numpy as np

from service.config import build
from service.config.load import load_scenario
from service.runner import run_scenario


def windowed_rms(t_s: np.ndarray, rate: np.ndarray, window_s: float) -> np.ndarray:
    """√ of the exponential mean (time constant ``window_s``) of rate² at each sample."""
    out = np.zeros(len(t_s))
    m = 0.0
    for i in range(1, len(t_s)):
        k = 1.0 - math.exp(-max(t_s[i] - t_s[i - 1], 0.0) / window_s)
        m += k * (rate[i] ** 2 - m)
        out[i] = math.sqrt(m)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("target", help="a scenario file, or a family seed (e.g. 113)")
    ap.add_argument("--window-s", type=float, default=2.0)
    ap.add_argument("--skip-s", type=float, default=25.0)
    ap.add_argument("--set", action="append", default=[], metavar="K=V")
    args = ap.parse_args(argv)
    if args.target.isdigit():
        plant = family.plant_of(int(args.target))
        path, sets = family.SCENARIO, family.overrides(plant) + family.LAW_SETS["ours"]
    else:
        path, sets = Path(args.target), []
    sc = load_scenario(path, [*sets, *args.set, "estimator.hunt_rate_mm_s=0"])
    samples: list[tuple[float, float]] = []
    real_build = build.build_loop

    def watched(*a: object, **kw: object) -> build.BuiltLoop:
        built = real_build(*a, **kw)  # type: ignore[arg-type]
        est = built.loop.estimator
        record = est.record_model

        def record_and_watch(t_s: float, p_mm: np.ndarray) -> None:
            record(t_s, p_mm)
            r = est.correction_rate_mm_s()
            samples.append((t_s, 0.0 if r is None else float(np.linalg.norm(r))))

        est.record_model = record_and_watch  # type: ignore[method-assign,assignment]
        return built

    build.build_loop = watched
    try:
        s = run_scenario(sc).summary
    finally:
        build.build_loop = real_build
    t = np.array([x for x, _ in samples])
    rms = windowed_rms(t, np.array([r for _, r in samples]), args.window_s)
    w = rms[t > t[0] + args.skip_s]
    print(
        json.dumps(
            {
                "target": args.target,
                "set": args.set,
                "true_mean_mm": round(float(s["error_mm"]["true"]["mean"]), 3),
                "jerk_rms_mm_s3": round(float(s["smoothness"]["cmd_jerk_rms_mm_s3"])),
                "rate_rms_mm_s": {
                    "window_s": args.window_s,
                    "p50": round(float(np.percentile(w, 50)), 2),
                    "p90": round(float(np.percentile(w, 90)), 2),
                    "max": round(float(w.max()), 2),
                },
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
