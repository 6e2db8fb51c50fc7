"""Where the registration phantom's divots should be: the fiducial registration's error at
the paper's cube for two drawings, over the family of plants (bench/family.py's seeds and
plant draws).

    .venv/bin/python bench/phantom_layout.py            # seeds 101-114

``work volume``: the default drawing ([phantom] fiducials_mm, the corners of a 100 mm cube
around the cube centre); ``base plate``: six divots on a 60 mm ring around the stem,
alternately at z = 0 and −30 mm, 205 mm behind the cube centre. For each plant the simulated
pointer touches the divots (``SimulatedRobot.touch_fiducials``), the fit is made as
``contiq calibrate registration --method fiducials`` makes it, and the error is
bench/family.py's ``error_at_cube_mm`` (mean and max over a 3×3×3 grid on the cube).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import family
import numpy as np

from service.config.build import simulated_robot
from service.config.load import load_scenario
from service.control.registration import fit_registration


def base_plate_mm() -> np.ndarray:
    """Six divots on a 60 mm ring around the stem, alternately at z = 0 and -30 mm."""
    return np.array(
        [
            [60.0 * math.cos(k * math.pi / 3), 60.0 * math.sin(k * math.pi / 3), -30.0 * (k % 2)]
            for k in range(6)
        ]
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="101-114", help="A-B or a comma list (default 101-114)")
    args = ap.parse_args(argv)
    if "-" in args.seeds:
        a, b = (int(x) for x in args.seeds.split("-"))
        seeds = list(range(a, b + 1))
    else:
        seeds = [int(x) for x in args.seeds.split(",")]
    print(f"seeds: {', '.join(map(str, seeds))}")
    print("| seed | nominal mean mm | work volume mean / max mm | base plate mean / max mm |")
    print("|---|---|---|---|")
    sums = np.zeros(3)
    worst = np.zeros(2)
    for seed in seeds:
        plant = family.plant_of(seed)
        sc = load_scenario(family.SCENARIO, family.overrides(plant))
        _, robot, _ = simulated_robot(sc)
        nominal = family.registration_error_mm(plant, robot.tracker_model.marker_from_base_nominal)
        cells = [f"{nominal[0]:.3f}"]
        for k, drawing in enumerate((np.asarray(sc.phantom.fiducials_mm), base_plate_mm())):
            measured = robot.touch_fiducials(drawing, sc.phantom.hold_s)
            fit = fit_registration(drawing, measured, min_spread_mm=1.0)
            mean, mx = family.registration_error_mm(plant, fit.marker_from_base)
            sums[k + 1] += mean
            worst[k] = max(worst[k], mx)
            cells.append(f"{mean:.3f} / {mx:.3f}")
        sums[0] += nominal[0]
        print(f"| {seed} | " + " | ".join(cells) + " |")
    n = len(seeds)
    print(
        f"mean over the plants: nominal {sums[0] / n:.3f} mm, work volume {sums[1] / n:.3f} mm "
        f"(max {worst[0]:.3f}), base plate {sums[2] / n:.3f} mm (max {worst[1]:.3f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
