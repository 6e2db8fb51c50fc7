"""The held-out family of plants of issue 20: ours against the paper's law on every one.

    .venv/bin/python bench/family.py                   # 7 plants × 2 laws, 2 processes
    .venv/bin/python bench/family.py --quick           # 3 plants (0, 100, 200 g)
    .venv/bin/python bench/family.py --laws ours,paper,nominal --json out.json
    .venv/bin/python bench/family.py --laws ours --set compensation.identify=false

``--set K=V`` (repeatable) is applied to every law after its own settings.

Each plant comes from one seed of the printed seed list: the seed draws the tip damping
(0.05-0.3), the tracker latency (10-40 ms), the slider backlash (0.1-0.4 mm), the
manufacturing-error scale (1-3) and the registration error (up to 3 mm, 3-D; the tracker's
per-axis tolerance is set to it/√3) with NumPy's default_rng, and is the scenario's seed
(the plant's own manufacturing draw); the load is the seed's place in the load list
0, 25, 50, 75, 100, 150, 200 g. Nothing here is known to the controllers: they run the paper
scenario (scenarios/paper_closed_100g.toml, its motion calibration included) with the
defaults, only the plant changes (``--set plant.*``/``tracker.*``, as a user would).

With ``--registration [fiducials|tip]``, ``contiq calibrate registration --method ...`` is
made on each plant unloaded first (the same seed and errors) and its result is the
registration every law assumes; each calibration's error is printed as ``error_at_cube_mm``
(mean and max over the 27 points of a 3×3×3 grid on the paper's cube of how far the
calibrated registration puts a point from where the true one does: what the calibration
adds to the tip). ``fiducials`` (a tracked pointer at the phantom's divots) is the bare
``--registration``; ``tip`` (the arm's tip against its model) made every plant worse
(docs/results.md: the fit takes the model's own static error, millimetres at error scales
1-3, for registration).
``--exact-registration`` gives the controllers their plant's true registration instead (no
calibration could do better): what is left is the controller's own error.

Laws (each spelled out here, so the table does not change with the defaults): ``ours``
(the QP law with online identification, its nominal fallback and the smoothed correction,
``estimator.identify = true``, ``estimator.id_fallback = "nominal"``,
``estimator.smooth_hz = 20``, the backlash offset's acceleration bound
``compensation.accel_mm_s2 = 100``, and the backlash offset following the rod force for the
announced 100 g, ``compensation.law = "force"``, ``load_g = 100``: the paper scenario as it
is), ``ours-none`` (the same with the no-lead fallback ``id_fallback = "none"``),
``ours-motion`` (ours with the offset following the direction of motion,
``compensation.law = "motion"``: the sixth session's), ``ours-step`` (ours-motion without the
acceleration bounds: the offset's speed stepping, ``accel_mm_s2 = 0``, and no χ̈ bound,
``limits.accel_from_motors = false``: the fifth session's defaults), ``paper`` (the paper's law,
controller.type = paper at 20 ms, the same compensation as ours) and ``nominal`` (ours with
the fixed 3.5 Hz / 0.15 model, smoothed: identify = false), ``former`` (the defaults before
issue 20's second pass: the fixed model, no smoothing, the stepping offset following the
motion, no χ̈ bound) and
``defaults`` (the scenario as it is, whatever the schema's defaults are).

Prints the seed list, one line per run as it ends, then the table (true tip error mean/max
in mm, violations, commanded tip jerk RMS in mm/s³, the largest commanded motor
acceleration as a share of its rating, ``ManipulatorParams.motor_accel_rated``) and the
targets: ours mean ≤ 0.30 mm and max ≤ 1.2 mm, at least 2× better mean than the paper's
law, zero violations, no cycle with a motor commanded above its rated acceleration; the
jerk target (≤ 1/5 of 242,000 mm/s³, the closed-loop cube before issue 20) on the 100 g
plant.
Exit status 0; 1 with ``--strict`` when a target is missed. Not a timed test.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from service.config.load import load_scenario
from service.runner import run_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper_closed_100g.toml"
LOADS_G = (0.0, 25.0, 50.0, 75.0, 100.0, 150.0, 200.0)
SEEDS = (101, 102, 103, 104, 105, 106, 107)
QUICK_SEEDS = (101, 105, 107)
#: The closed-loop command's jerk RMS before issue 20 (mm/s³) and the target's share of it.
JERK_BEFORE_MM_S3 = 242_000.0
JERK_SHARE = 0.2
TARGET_MEAN_MM = 0.30
TARGET_MAX_MM = 1.2
TARGET_RATIO = 2.0

_IDENTIFY = ["estimator.identify=true", "estimator.smooth_hz=20"]
_OFFSET_BOUND = "compensation.accel_mm_s2=100"
_NO_BOUNDS = ["compensation.accel_mm_s2=0", "limits.accel_from_motors=false"]
# The scenario's announced 100 g, whatever the plant carries.
_FORCE = ["compensation.law=force", "compensation.load_g=100"]
_MOTION = "compensation.law=motion"
LAW_SETS: dict[str, list[str]] = {
    "ours": [*_IDENTIFY, "estimator.id_fallback=nominal", _OFFSET_BOUND, *_FORCE],
    "ours-none": [*_IDENTIFY, "estimator.id_fallback=none", _OFFSET_BOUND, *_FORCE],
    "ours-motion": [*_IDENTIFY, "estimator.id_fallback=nominal", _OFFSET_BOUND, _MOTION],
    "ours-step": [*_IDENTIFY, "estimator.id_fallback=nominal", *_NO_BOUNDS, _MOTION],
    "paper": ["controller.type=paper", "controller.period_ms=20", _OFFSET_BOUND, *_FORCE],
    "nominal": ["estimator.identify=false", "estimator.smooth_hz=20", _OFFSET_BOUND, *_FORCE],
    "former": ["estimator.identify=false", "estimator.smooth_hz=0", *_NO_BOUNDS, _MOTION],
    "defaults": [],
}


def plant_of(seed: int) -> dict[str, Any]:
    """The plant of ``seed`` (see the module docstring)."""
    rng = np.random.default_rng(seed)
    damping = float(rng.uniform(0.05, 0.3))
    latency_ms = float(rng.uniform(10.0, 40.0))
    backlash_mm = float(rng.uniform(0.1, 0.4))
    error_scale = float(rng.uniform(1.0, 3.0))
    registration_mm = float(rng.uniform(0.0, 3.0))
    load_g = LOADS_G[(seed - SEEDS[0]) % len(LOADS_G)]
    return {
        "seed": seed,
        "load_g": load_g,
        "damping": round(damping, 3),
        "latency_ms": round(latency_ms, 1),
        "backlash_mm": round(backlash_mm, 3),
        "error_scale": round(error_scale, 2),
        "registration_mm": round(registration_mm, 2),
    }


def overrides(plant: dict[str, Any]) -> list[str]:
    return [
        f"seed={plant['seed']}",
        f"plant.tip_load_g={plant['load_g']}",
        f"plant.damping_ratio={plant['damping']}",
        f"tracker.latency_s={plant['latency_ms'] * 1e-3:.4f}",
        f"plant.backlash_mm={plant['backlash_mm']}",
        f"plant.error_scale={plant['error_scale']}",
        f"tracker.registration_tol_mm={plant['registration_mm'] / math.sqrt(3.0):.4f}",
        # A slower tracker is declared as a user would (its latency is on its data sheet):
        # the stale-hold threshold above latency + one frame, the latency limit above it.
        f"safety.stale_hold_ms={max(50, math.ceil(plant['latency_ms'] + 1000 / 60) + 10)}",
        f"safety.tracker_latency_max_ms={max(40, math.ceil(plant['latency_ms']) + 10)}",
    ]


def registration_sets(reg: dict[str, Any] | None) -> list[str]:
    if reg is None:
        return []
    rv = ", ".join(repr(float(v)) for v in reg["marker_from_base_rotvec_rad"])
    tv = ", ".join(repr(float(v)) for v in reg["marker_from_base_mm"])
    return [
        f"registration.marker_from_base_rotvec_rad=[{rv}]",
        f"registration.marker_from_base_mm=[{tv}]",
    ]


def cube_grid_mm() -> np.ndarray:
    """27 points: the paper's cube (80 mm, centre (0, 0, 205) mm) on a 3×3×3 grid."""
    c = (-40.0, 0.0, 40.0)
    return np.array([[x, y, 205.0 + z] for x in c for y in c for z in c], dtype=float)


def registration_error_mm(plant: dict[str, Any], assumed: np.ndarray) -> tuple[float, float]:
    """Mean and max over :func:`cube_grid_mm` of |T_assumed⁻¹ T_true p − p| (mm): where a
    controller assuming ``assumed`` (4×4 marker ← base) puts a point the tracker sees."""
    from service.config.build import simulated_robot

    _, robot, _ = simulated_robot(load_scenario(SCENARIO, overrides(plant)))
    T = robot.tracker_model.marker_from_base_true
    p = cube_grid_mm()
    q = p @ T[:3, :3].T + T[:3, 3]
    back = (q - assumed[:3, 3]) @ assumed[:3, :3]
    d = np.linalg.norm(back - p, axis=1)
    return float(d.mean()), float(d.max())


def calibrate_one(job: tuple[dict[str, Any], str]) -> dict[str, Any]:
    """``contiq calibrate registration --method`` on the plant unloaded (the tip method:
    the load hung afterwards, a load's sag would be taken for registration)."""
    from service.registration import run_fiducial_registration, run_registration

    plant, method = job
    sc = load_scenario(SCENARIO, [*overrides(plant), "plant.tip_load_g=0"])
    fit = run_fiducial_registration(sc) if method == "fiducials" else run_registration(sc)
    mean, mx = registration_error_mm(plant, fit.marker_from_base)
    return {
        "seed": plant["seed"],
        "method": method,
        **fit.report(),
        "error_at_cube_mm": [round(mean, 3), round(mx, 3)],
    }


def exact_one(plant: dict[str, Any]) -> dict[str, Any]:
    """The plant's true registration (what a perfect calibration would find), to separate
    the controller's own error from the registration's."""
    from scipy.spatial.transform import Rotation

    from service.config.build import simulated_robot

    sc = load_scenario(SCENARIO, overrides(plant))
    _, robot, _ = simulated_robot(sc)
    T = robot.tracker_model.marker_from_base_true
    return {
        "seed": plant["seed"],
        "marker_from_base_rotvec_rad": Rotation.from_matrix(T[:3, :3]).as_rotvec().tolist(),
        "marker_from_base_mm": [float(v) for v in T[:3, 3]],
        "exact": True,
    }


def run_one(
    job: tuple[dict[str, Any], str, dict[str, Any] | None, tuple[str, ...]],
) -> dict[str, Any]:
    plant, law, reg, extra = job
    sets = overrides(plant) + registration_sets(reg) + LAW_SETS[law] + list(extra)
    sc = load_scenario(SCENARIO, sets)
    t0 = time.perf_counter()
    s = run_scenario(sc).summary
    err = s["error_mm"]["true"]
    ident = s.get("identification") or {}
    return {
        "seed": plant["seed"],
        "law": law,
        "mean_mm": round(err["mean"], 3),
        "max_mm": round(err["max"], 3),
        "violations": int(sum(s["violations"].values())),
        "jerk_rms_mm_s3": round(s["smoothness"]["cmd_jerk_rms_mm_s3"]),
        "motor_accel_ratio": round(s["smoothness"].get("cmd_motor_accel_ratio_max", math.nan), 2),
        "motor_accel_over_cycles": s["smoothness"].get("cmd_motor_accel_over_cycles", 0),
        "state": s["state"],
        "faults": [f["reason"] for f in s["faults"]],
        "identified_hz": ident.get("natural_frequency_hz"),
        "identified_zeta": ident.get("damping_ratio"),
        "trusted": ident.get("trusted"),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def check(plants: list[dict[str, Any]], rows: list[dict[str, Any]]) -> list[str]:
    """The targets each plant misses (one line per miss, with its size)."""
    by = {(r["seed"], r["law"]): r for r in rows}
    misses: list[str] = []
    for p in plants:
        ours = by.get((p["seed"], "ours"))
        paper = by.get((p["seed"], "paper"))
        if ours is None:
            continue
        tag = f"seed {p['seed']} ({p['load_g']:g} g)"
        if ours["state"] != "ENABLED":
            misses.append(f"{tag}: ours ended {ours['state']} ({'; '.join(ours['faults'])})")
        if not ours["mean_mm"] <= TARGET_MEAN_MM:
            misses.append(f"{tag}: mean {ours['mean_mm']} mm > {TARGET_MEAN_MM} mm")
        if not ours["max_mm"] <= TARGET_MAX_MM:
            misses.append(f"{tag}: max {ours['max_mm']} mm > {TARGET_MAX_MM} mm")
        if ours["violations"]:
            misses.append(f"{tag}: {ours['violations']} violations")
        if ours["motor_accel_over_cycles"]:
            misses.append(
                f"{tag}: a motor commanded above its rated acceleration on "
                f"{ours['motor_accel_over_cycles']} cycles (up to {ours['motor_accel_ratio']}×)"
            )
        if paper is not None:
            ratio = paper["mean_mm"] / ours["mean_mm"] if ours["mean_mm"] > 0 else math.inf
            if not ratio >= TARGET_RATIO:
                misses.append(f"{tag}: paper/ours mean {ratio:.2f}× < {TARGET_RATIO:g}×")
        if p["load_g"] == 100.0:
            jerk_max = JERK_SHARE * JERK_BEFORE_MM_S3
            if not ours["jerk_rms_mm_s3"] <= jerk_max:
                misses.append(
                    f"{tag}: jerk RMS {ours['jerk_rms_mm_s3']} mm/s³ > {jerk_max:.0f} mm/s³"
                )
    return misses


def table(plants: list[dict[str, Any]], rows: list[dict[str, Any]], laws: list[str]) -> str:
    by = {(r["seed"], r["law"]): r for r in rows}
    head = "| seed | load g | ζ | latency ms | backlash mm | error scale | registration mm |"
    rule = "|---|---|---|---|---|---|---|"
    for law in laws:
        head += f" {law} mean/max mm | {law} viol. | {law} jerk RMS mm/s³ | {law} accel/rated |"
        rule += "---|---|---|---|"
    lines = [head, rule]
    for p in plants:
        line = (
            f"| {p['seed']} | {p['load_g']:g} | {p['damping']} | {p['latency_ms']} | "
            f"{p['backlash_mm']} | {p['error_scale']} | {p['registration_mm']} |"
        )
        for law in laws:
            r = by.get((p["seed"], law))
            if r is None:
                line += " — | — | — | — |"
                continue
            state = "" if r["state"] == "ENABLED" else f" ({r['state']})"
            line += (
                f" {r['mean_mm']:.2f} / {r['max_mm']:.2f}{state} | {r['violations']} | "
                f"{r['jerk_rms_mm_s3']:,} | {r['motor_accel_ratio']:.2f} |"
            )
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="3 plants (0, 100, 200 g)")
    ap.add_argument("--seeds", help="comma-separated seeds (default: the printed list)")
    ap.add_argument(
        "--laws",
        default="ours,paper",
        help="of ours, ours-none, ours-step, paper, nominal, former, defaults",
    )
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="K=V",
        help="a scenario override applied to every law after its own (repeatable)",
    )
    ap.add_argument("--json", help="write the rows and the misses to this file")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")
    ap.add_argument(
        "--registration",
        nargs="?",
        const="fiducials",
        choices=["fiducials", "tip"],
        help="`calibrate registration --method` (fiducials when bare) on each plant first "
        "(default: the nominal registration)",
    )
    ap.add_argument(
        "--exact-registration",
        action="store_true",
        help="give each controller its plant's true registration (the controller's own error)",
    )
    args = ap.parse_args(argv)
    if args.registration and args.exact_registration:
        ap.error("--registration and --exact-registration exclude each other")
    laws = [x.strip() for x in args.laws.split(",") if x.strip()]
    unknown = [x for x in laws if x not in LAW_SETS]
    if unknown:
        ap.error(f"--laws: unknown {', '.join(unknown)} (of {', '.join(LAW_SETS)})")
    if args.jobs < 1:
        ap.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.seeds:
        try:
            seeds = tuple(int(x) for x in args.seeds.split(","))
        except ValueError:
            ap.error(f"--seeds: comma-separated integers >= {SEEDS[0]}, got {args.seeds!r}")
        if min(seeds) < SEEDS[0]:
            ap.error(f"--seeds: integers >= {SEEDS[0]}, got {args.seeds!r}")
    else:
        seeds = QUICK_SEEDS if args.quick else SEEDS
    plants = [plant_of(s) for s in seeds]
    print(f"seeds: {', '.join(str(s) for s in seeds)}", flush=True)
    if args.set:
        print(f"every law with: {' '.join('--set ' + x for x in args.set)}", flush=True)
    for p in plants:
        print(json.dumps(p), flush=True)
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    regs: dict[int, dict[str, Any] | None] = {p["seed"]: None for p in plants}
    ctx = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx) as pool:
        if args.registration:
            for reg in pool.map(calibrate_one, [(p, args.registration) for p in plants]):
                regs[reg["seed"]] = reg
                print(json.dumps({"registration": reg}), flush=True)
        if args.exact_registration:
            for reg in map(exact_one, plants):
                regs[reg["seed"]] = reg
        extra = tuple(args.set)
        jobs = [(p, law, regs[p["seed"]], extra) for p in plants for law in laws]
        for row in pool.map(run_one, jobs):
            rows.append(row)
            print(json.dumps(row), flush=True)
    print()
    print(table(plants, rows, laws))
    misses = check(plants, rows)
    print()
    if "ours" not in laws:
        print("targets not checked: they apply to the law 'ours', which did not run")
    elif misses:
        print(f"targets missed ({len(misses)}):")
        for m in misses:
            print(f"  {m}")
    else:
        print("every target met")
    print(f"wall {time.perf_counter() - t0:.0f} s")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {"plants": plants, "registration": regs, "rows": rows, "misses": misses}, indent=1
            )
            + "\n"
        )
    return 1 if (args.strict and misses) else 0


if __name__ == "__main__":
    sys.exit(main())
