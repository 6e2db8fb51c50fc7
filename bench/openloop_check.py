"""Open-loop calibration check of the simulated plant (issue 5), without the service.

For every sample of the paper's cube path (80 mm, centre ``default_cube_center_mm``, one
edge along the feed axis z, 10 mm/s, stop at every vertex) command the configuration that
the *nominal* model says reaches it (``kinematics.solve_ik`` warm-started sample to
sample, ``motors_from_chi``), with the compensation a calibrated open-loop controller
applies: the nominal-model elongation compensation (drivers.sim.ActuationCompensation)
and half of an *estimated* backlash (a fraction of the true width) in the direction of
motion. Compare the plant's true tip with the target.

    .venv/bin/python bench/openloop_check.py              # 0 g and 100 g, seed 0
    .venv/bin/python bench/openloop_check.py --seeds 0 1 2 --load 0 100

After the per-run JSON lines it compares every run with the paper's open-loop figures
(``PAPER_OPENLOOP_MM``) inside the acceptance band (mean within ±15 %, max within ±20 %,
``--mean-band``/``--max-band``) and prints PASS or MISS per figure; the exit status stays 0
(a calibration report, not a gate).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import kinematics
from drivers.sim import ActuationCompensation, PlantParams, SimulatedRobot

Array = NDArray[np.float64]

# A tour of all 12 cube edges (corners as ±1 signs): the bottom face, one vertical edge,
# the top face, then the other three vertical edges (three top edges are traversed twice).
CUBE_TOUR: tuple[tuple[int, int, int], ...] = (
    (-1, -1, -1),
    (1, -1, -1),
    (1, 1, -1),
    (-1, 1, -1),
    (-1, -1, -1),
    (-1, -1, 1),
    (1, -1, 1),
    (1, 1, 1),
    (-1, 1, 1),
    (-1, -1, 1),
    (1, -1, 1),
    (1, -1, -1),
    (1, 1, -1),
    (1, 1, 1),
    (-1, 1, 1),
    (-1, 1, -1),
)


#: The paper's open-loop errors (Section IV), mm: load (g) -> (mean, max).
PAPER_OPENLOOP_MM: dict[float, tuple[float, float]] = {0.0: (4.61, 10.96), 100.0: (16.94, 21.93)}
#: Acceptance band of the plant's calibration: relative half-widths for (mean, max).
ACCEPT_BAND_REL: tuple[float, float] = (0.15, 0.20)


def compare_with_paper(
    result: dict[str, float], band_rel: tuple[float, float] = ACCEPT_BAND_REL
) -> list[tuple[str, float, float, float, bool]]:
    """(figure, simulated, paper, relative deviation, within band) for the mean and the max
    of one run; empty when the paper has no figure for the run's load."""
    paper = PAPER_OPENLOOP_MM.get(float(result["load_g"]))
    if paper is None:
        return []
    rows = []
    for name, key, ref, band in (
        ("mean", "mean_mm", paper[0], band_rel[0]),
        ("max", "max_mm", paper[1], band_rel[1]),
    ):
        dev = result[key] / ref - 1.0
        rows.append((name, result[key], ref, dev, abs(dev) <= band))
    return rows


@dataclass(frozen=True)
class Path3:
    """Piecewise-linear path with rest-to-rest trapezoidal speed on every edge."""

    points: Array
    speed_mm_s: float
    accel_mm_s2: float
    dwell_s: float

    def _edge_time(self, length: float) -> float:
        v, a = self.speed_mm_s, self.accel_mm_s2
        if length >= v * v / a:
            return length / v + v / a
        return 2.0 * math.sqrt(length / a)

    @property
    def edge_times_s(self) -> Array:
        lengths = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        return np.array([self._edge_time(float(L)) + self.dwell_s for L in lengths])

    @property
    def duration_s(self) -> float:
        return float(self.edge_times_s.sum())

    def sample(self, t_s: float) -> Array:
        """Position at time t (mm): rest at each vertex for ``dwell_s`` after arriving."""
        times = self.edge_times_s
        v, a = self.speed_mm_s, self.accel_mm_s2
        for i, T in enumerate(times):
            if t_s < T or i == len(times) - 1:
                p0, p1 = self.points[i], self.points[i + 1]
                L = float(np.linalg.norm(p1 - p0))
                tm = min(max(t_s, 0.0), T - self.dwell_s)
                if L >= v * v / a:
                    ta = v / a
                    if tm < ta:
                        s = 0.5 * a * tm * tm
                    elif tm < L / v:
                        s = 0.5 * a * ta * ta + v * (tm - ta)
                    else:
                        td = T - self.dwell_s - tm
                        s = L - 0.5 * a * td * td
                else:
                    th = math.sqrt(L / a)
                    s = 0.5 * a * tm * tm if tm < th else L - 0.5 * a * (2 * th - tm) ** 2
                return p0 + (p1 - p0) * (min(max(s, 0.0), L) / L if L > 0 else 0.0)
            t_s -= T
        return self.points[-1].copy()


def cube_path(
    params: kinematics.ManipulatorParams,
    edge_mm: float = 80.0,
    speed_mm_s: float = 10.0,
    accel_mm_s2: float = 100.0,
    dwell_s: float = 0.3,
    n_vertices: int | None = None,
) -> Path3:
    """The cube tour around the default centre (first ``n_vertices`` corners if given)."""
    c = kinematics.default_cube_center_mm(params)
    tour = CUBE_TOUR if n_vertices is None else CUBE_TOUR[:n_vertices]
    pts = np.array([c + 0.5 * edge_mm * np.array(v, dtype=float) for v in tour])
    return Path3(pts, speed_mm_s, accel_mm_s2, dwell_s)


def track_ik(
    params: kinematics.ManipulatorParams, target_mm: Array, chi: Array, iterations: int = 3
) -> Array:
    """Warm-started inverse kinematics for a slowly moving target: weighted damped
    Gauss-Newton steps Δχ = W⁻¹Jᵀ(J W⁻¹ Jᵀ + λI)⁻¹ e (W as in ``kinematics.solve_ik``:
    a millimetre of feed weighs like 0.01 rad of bending). From the previous sample's
    solution 2-3 steps reach ~1e-9 mm (``kinematics.solve_ik``, with its null-space
    straightening, needs ~100 iterations per call, too slow for every sample)."""
    w_inv = np.array([1.0, 1e4, 1.0, 1.0, 1.0, 1.0])
    for _ in range(iterations):
        e = target_mm - kinematics.tip_position_chi(params, chi)
        if float(np.linalg.norm(e)) < 1e-9:
            break
        J = kinematics.position_jacobian_chi(params, chi)
        JW = J * w_inv
        chi = chi + JW.T @ np.linalg.solve(JW @ J.T + 1e-9 * np.eye(3), e)
    return chi


def run_openloop(
    load_g: float,
    seed: int = 0,
    plant: PlantParams | None = None,
    dt_s: float = 0.02,
    backlash_estimate: float = 0.8,
    elastic_compensation: bool = True,
    n_vertices: int | None = None,
    ik_iterations: int = 2,
) -> dict[str, float]:
    """One open-loop cube run; returns error statistics in mm (and the wall time, s)."""
    params = kinematics.ManipulatorParams()
    plant = PlantParams() if plant is None else plant
    plant = plant.model_copy(update={"tip_load_g": load_g})
    path = cube_path(params, n_vertices=n_vertices)
    chi = kinematics.rest_configuration(params)
    # Approach: from the straight pose to the first corner, not measured.
    approach = Path3(
        np.array([kinematics.tip_position_chi(params, chi), path.points[0]]), 10.0, 100.0, 1.0
    )
    robot = SimulatedRobot(
        params, plant, seed=seed, initial_motors=kinematics.motors_from_chi(params, chi)
    )
    # The controller's nominal rod mechanics, not the plant's true ones.
    comp = ActuationCompensation(params) if elastic_compensation else None
    half_est = 0.5 * backlash_estimate * plant.backlash_mm
    direction = np.zeros(4)
    prev_sliders: Array | None = None
    errors: list[Array] = []
    t0 = time.perf_counter()
    t = 0.0
    for seg, measured in ((approach, False), (path, True)):
        n = math.ceil(seg.duration_s / dt_s)
        for i in range(n + 1):
            target = seg.sample(i * dt_s)
            chi = track_ik(params, target, chi, ik_iterations)
            motors = kinematics.motors_from_chi(params, chi)
            if comp is not None:
                motors = comp.apply(motors)
            sliders = motors[2:6]
            if prev_sliders is not None:
                ds = sliders - prev_sliders
                direction = np.where(np.abs(ds) > 1e-6, np.sign(ds), direction)
            prev_sliders = sliders.copy()
            cmd = motors.copy()
            cmd[2:6] += half_est * direction
            robot.link.send_setpoints(cmd, t)
            t += dt_s
            robot.clock.sleep_until(t)
            if measured:
                errors.append(robot.truth().tip_mm - seg.sample((i + 1) * dt_s))
    wall = time.perf_counter() - t0
    e = np.array(errors)
    norm = np.linalg.norm(e, axis=1)
    g = np.asarray(plant.gravity_dir, dtype=float)
    g /= np.linalg.norm(g)
    return {
        "load_g": load_g,
        "seed": float(seed),
        "mean_mm": float(norm.mean()),
        "max_mm": float(norm.max()),
        "mean_along_gravity_mm": float((e @ g).mean()),
        "mean_vector_mm_x": float(e[:, 0].mean()),
        "mean_vector_mm_y": float(e[:, 1].mean()),
        "mean_vector_mm_z": float(e[:, 2].mean()),
        "simulated_s": t,
        "wall_s": wall,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--load", type=float, nargs="+", default=[0.0, 100.0], help="tip loads, g")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--dt", type=float, default=0.02, help="command period, s (the paper: 20 ms)")
    ap.add_argument("--backlash-estimate", type=float, default=0.8)
    ap.add_argument("--no-elastic-compensation", action="store_true")
    ap.add_argument("--mean-band", type=float, default=ACCEPT_BAND_REL[0], help="rel., ±")
    ap.add_argument("--max-band", type=float, default=ACCEPT_BAND_REL[1], help="rel., ±")
    ap.add_argument(
        "--plant",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a PlantParams field (JSON value), e.g. backlash_model='\"play\"'",
    )
    args = ap.parse_args(argv)
    overrides: dict[str, object] = {}
    for item in args.plant:
        key, _, value = item.partition("=")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    plant = PlantParams(**overrides)
    results = []
    for load in args.load:
        for seed in args.seeds:
            r = run_openloop(
                load,
                seed,
                plant=plant,
                dt_s=args.dt,
                backlash_estimate=args.backlash_estimate,
                elastic_compensation=not args.no_elastic_compensation,
            )
            print(json.dumps({k: round(v, 3) for k, v in r.items()}), flush=True)
            results.append(r)
    band = (args.mean_band, args.max_band)
    print(f"paper comparison (band: mean ±{band[0]:.0%}, max ±{band[1]:.0%}):")
    n_pass = n_all = 0
    for r in results:
        for name, sim, ref, dev, ok in compare_with_paper(r, band):
            n_all += 1
            n_pass += ok
            print(
                f"  {r['load_g']:5.0f} g seed {int(r['seed'])}: {name:4s} {sim:6.2f} mm"
                f" vs paper {ref:6.2f} mm ({dev:+6.1%})  {'PASS' if ok else 'MISS'}"
            )
    print(f"  {n_pass}/{n_all} figures within the band")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
