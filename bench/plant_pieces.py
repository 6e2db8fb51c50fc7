"""What the simulator's pieces cost, compiled and as the NumPy forms they replaced (issue 22).

Usage: .venv/bin/python bench/plant_pieces.py [--load 100] [--number N]

Builds the default plant (``--load`` g at the tip, seed 0), drives it a second along a
loaded motion so its anchor, linearisation and loads are in their running state, then times
each piece on that state (``timeit``, µs per call, the best of 5 repetitions of
``--number`` calls), beside the readable form it is tested against where the code keeps
one: the load gradient (the anchor's five loads) against ``load_gradient_reference``, and a
common plant step (between correctors) with ``Plant.glide`` on and off. Then the anchor,
the corrector (anchor + Newton step), the Hessian, the statics' twist and stem bending, the
tip's correction by them, the forward pass of one shape and the tip in the base frame.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import timeit
from collections.abc import Callable
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import kinematics
from drivers.sim import PlantParams, SimulatedRobot
from drivers.sim.mechanics import load_gradient_reference


def _best_us(fn: Callable[[], object], number: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--load", type=float, default=100.0, help="tip load, g (default 100)")
    ap.add_argument("--number", type=int, default=2000, help="calls per repetition")
    args = ap.parse_args()
    nominal = kinematics.ManipulatorParams()
    robot = SimulatedRobot(nominal, PlantParams(tip_load_g=args.load), seed=0)
    m0 = robot.link.read_state().positions.copy()
    for i in range(500):  # 1 s of a bending and stem-turning motion
        s = math.sin(math.pi * i / 500)
        robot.link.send_setpoints(m0 + np.array([0.3, 2.0, 1.5, -1.0, 0.8, -0.5]) * s, i * 0.002)
        robot.clock.sleep_until((i + 1) * 0.002)
    plant = robot.plant
    chain = plant.chain
    n = args.number
    out = plant.transmission.output()
    w = plant.w_star.copy()
    fw = chain.forward(w.reshape(1, plant.n, 2))
    F, dF = plant._forces(float(out[0]))
    Fb = plant._anchor_loads.copy()
    Fb[0], Fb[1] = F, dF

    def step_with(glide: bool) -> Callable[[], None]:
        p = copy.deepcopy(plant)
        p.glide = glide
        # Far from the next corrector and the Hessian refresh: only common steps are timed.
        p._t_corrector = math.inf
        return lambda: p.step(0.002)

    hess_args = (w.reshape(plant.n, 2), plant._actuation(out), F)
    pieces: list[tuple[str, Callable[[], object], Callable[[], object] | None, int]] = [
        ("load gradient, the anchor's 5 loads", lambda: chain.load_gradient(fw, Fb),
         lambda: load_gradient_reference(fw, Fb), n),
        ("a common step (between correctors)", step_with(True), step_with(False), n),
        ("the anchor", lambda: plant._anchor(w, out), None, n // 10),
        ("the Hessian", lambda: chain.hessian(*hess_args), None, n // 20),
        ("the twist and stem bending", lambda: plant.static_transforms(fw, F), None, n),
        ("the tip's correction by them", lambda: plant.static_correction(fw, F), None, n),
        ("forward pass, one shape", lambda: chain.forward(w.reshape(1, plant.n, 2)), None, n),
        ("the tracked tip (plant.tip_mm)", plant.tip_mm, None, n),
    ]  # fmt: skip
    rows = [
        (name, _best_us(fast, k), None if ref is None else _best_us(ref, k))
        for name, fast, ref, k in pieces
    ]
    print(f"{'piece (µs per call, best of 5)':44s} {'compiled':>9s} {'NumPy form':>11s}")
    for name, fast, ref in rows:
        tail = f"{ref:11.2f}  ({ref / fast:.1f}×)" if ref is not None else ""
        print(f"{name:44s} {fast:9.2f} {tail}")


if __name__ == "__main__":
    main()
