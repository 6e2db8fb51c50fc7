"""Where one family plant's max error comes from: the run of bench/family.py's law ``ours``
on one seed, with its trace read back.

    .venv/bin/python bench/family_peaks.py 107 --registration      # fiducials first

Prints the true tip error's percentiles over the cube (mm), the fraction of cycles above
0.8 and 1.2 mm, and the largest peaks (at least 0.5 s apart, ≥ 0.8 mm) with when they were
(s into the cube), the error vector and the reference's speed; then, around the largest,
every 50 ms: the error vector and the bending sliders' commanded speeds (mm/s).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import family
import numpy as np

from service.config.load import load_scenario
from service.runner import run_scenario


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("seed", type=int, help=f"a family seed (>= {family.SEEDS[0]})")
    ap.add_argument("--registration", nargs="?", const="fiducials", choices=["fiducials", "tip"])
    ap.add_argument("--set", action="append", default=[], metavar="K=V")
    ap.add_argument("--peaks", type=int, default=12, help="how many peaks to list")
    args = ap.parse_args(argv)
    plant = family.plant_of(args.seed)
    reg = family.calibrate_one((plant, args.registration)) if args.registration else None
    sets = family.overrides(plant) + family.registration_sets(reg) + family.LAW_SETS["ours"]
    res = run_scenario(load_scenario(family.SCENARIO, sets + args.set))
    tr = res.trace
    t = np.asarray(tr.t_s, dtype=float)
    e_vec = np.asarray(tr.p_true_mm) - np.asarray(tr.p_d_mm)
    e = np.linalg.norm(e_vec, axis=1)
    inside = np.asarray(tr.in_window, dtype=bool)
    e = np.where(inside, e, 0.0)
    p_d = np.asarray(tr.p_d_mm)
    speed = np.r_[0.0, np.linalg.norm(np.diff(p_d, axis=0), axis=1) / np.diff(t)]
    m = np.asarray(tr.motors_cmd)
    m_dot = np.vstack([np.zeros((1, 6)), np.diff(m, axis=0) / np.diff(t)[:, None]])
    err = res.summary["error_mm"]["true"]
    print(f"seed {args.seed}: true mean {err['mean']:.3f} mm, max {err['max']:.3f} mm")
    ew = e[inside]
    q = np.percentile(ew, [50, 90, 99, 99.9])
    print(
        f"p50 {q[0]:.3f}  p90 {q[1]:.3f}  p99 {q[2]:.3f}  p99.9 {q[3]:.3f} mm;  "
        f"cycles > 0.8 mm {100 * (ew > 0.8).mean():.2f} %, > 1.2 mm {100 * (ew > 1.2).mean():.2f} %"
    )
    t0 = float(t[inside][0])
    picked: list[int] = []
    for k in np.argsort(-e):
        if e[k] < 0.8 or len(picked) >= args.peaks:
            break
        if all(abs(t[k] - t[j]) > 0.5 for j in picked):
            picked.append(int(k))
    for k in sorted(picked):
        print(
            f"  {t[k] - t0:7.2f} s: {e[k]:.2f} mm, e = {np.round(e_vec[k], 2).tolist()}, "
            f"reference {speed[k]:.1f} mm/s"
        )
    if picked:
        k0 = picked[0]
        print(f"around the largest ({t[k0] - t0:.2f} s), every 50 ms:")
        near = np.where((t > t[k0] - 1.0) & (t < t[k0] + 0.5))[0]
        step = max(1, round(0.05 / float(np.median(np.diff(t)))))
        for k in near[::step]:
            print(
                f"  {t[k] - t0:7.2f} s  |e| {e[k]:.2f}  e {np.round(e_vec[k], 2).tolist()}  "
                f"slider speeds {np.round(m_dot[k, 2:], 2).tolist()} mm/s"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
