"""``contiq calibrate registration``: the registration calibration on the scenario's plant
(the simulator in lock-step, or the devices of [hardware] on the wall clock), through the
same builder as a run (service/control/registration.py has the method).

Two methods. ``fiducials`` (:func:`run_fiducial_registration`): a tracked pointer touches
the divots of a registration phantom whose drawing gives them in the base frame; the fit
is point to point and independent of the arm's model. ``tip``
(:func:`run_registration`): the arm's tracked tip against the model's. The tip method's
stations are visited by the scenario's own servo loop in **open loop** (the model's
commands, the motion calibration's backlash and rod-stretch compensation included, the
tracker only watching): moved to straight-line, jerk-limited, held until the tip has come
to rest, then the tracker's samples (marker frame) are averaged against the model tip."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

import kinematics
import trajectories
from service.config import build
from service.config.scenario import Scenario
from service.control.loop import HoldReference
from service.control.registration import (
    RegistrationError,
    RegistrationFit,
    StationParams,
    cube_stations,
    fit_registration,
)
from service.control.state import OperatingState

#: The rotation prior's standard deviation (rad): how far the base marker's mounting may
#: be turned from its nominal. The rotation is weakly determined by stations whose model
#: error is a millimetre, the translation well: see fit_registration.
ROTATION_PRIOR_RAD = 0.002


def run_registration(sc: Scenario, station: StationParams | None = None) -> RegistrationFit:
    """Open the plant of ``sc``, visit the cube's vertices, fit marker ← base (the
    rotation pulled toward the nominal mounting, see ROTATION_PRIOR_RAD)."""
    sp = station or StationParams(period_s=sc.controller.period_ms * 1e-3)
    open_sc = sc.model_copy(
        update={"controller": sc.controller.model_copy(update={"loop": "open", "type": "qp"})}
    )
    params = build.manipulator_params(open_sc)
    plant = build.open_plant(open_sc)
    tracker = plant.tracker
    if tracker is None:
        plant.close()
        raise RegistrationError("registration needs the tracker ([hardware] tracker)")
    try:
        # Planned before the plant starts: on the wall clock a pause in the commands trips
        # the board's watchdog.
        stations = cube_stations(params)
        plant.start()
        built = build.build_loop(open_sc, plant)
        if plant.realtime:
            plant.hold()
        loop = built.loop
        loop.command("enable")
        base, seen_all = [], []
        for k, chi in enumerate(stations):
            target = kinematics.tip_position_chi(params, chi)
            start = loop.model_tip()
            if float(np.linalg.norm(target - start)) > 1e-6:
                if plant.realtime:
                    plant.hold()  # planning pauses the commands; the next one resumes
                ref = trajectories.line_trajectory(start, target)
                loop.set_reference(ref)
                loop.run_until(plant.clock.now_s() + ref.duration_s + sp.settle_s)
            loop.set_reference(HoldReference(target))
            t1 = plant.clock.now_s()
            seen: dict[int, np.ndarray] = {}
            while plant.clock.now_s() < t1 + sp.hold_s - 1e-12:
                loop.run_until(plant.clock.now_s() + sp.period_s)
                smp = tracker.latest()
                if smp is not None and smp.valid and smp.position_mm is not None:
                    if smp.timestamp_s >= t1:
                        seen[smp.frame] = np.asarray(smp.position_mm, dtype=float)
            if loop.state.state is OperatingState.FAULT:
                raise RegistrationError(
                    f"registration: the loop faulted at station {k}: {loop.state.fault_reason}"
                )
            if not seen:
                raise RegistrationError(f"registration station {k}: no valid tracker sample")
            base.append(loop.model_tip())
            seen_all.append(np.median(np.array(list(seen.values())), axis=0))
        nominal = Rotation.from_matrix(np.asarray(plant.registration)[:3, :3]).as_rotvec()
        return fit_registration(
            np.array(base), np.array(seen_all), prior=(nominal, ROTATION_PRIOR_RAD)
        )
    finally:
        plant.close()


class PointsInputError(ValueError):
    """A measured-points file or a method's input that cannot be used (the message names
    the file and line, or what to give instead)."""


def read_points(path: str | Path, n_expected: int) -> np.ndarray:
    """Measured divot positions from a text file: one divot per line, ``x y z`` or
    ``x, y, z`` (mm, the base-marker frame), in the phantom's order; ``#`` starts a
    comment. Raises PointsInputError naming the line of a malformed entry."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PointsInputError(f"--points {path}: cannot read it ({exc})") from None
    rows: list[list[float]] = []
    for n, line in enumerate(text.splitlines(), start=1):
        body = line.split("#", 1)[0].replace(",", " ").split()
        if not body:
            continue
        if len(body) != 3:
            raise PointsInputError(
                f"--points {path} line {n}: needs 3 values (x y z mm), got {len(body)}"
            )
        try:
            xyz = [float(v) for v in body]
        except ValueError:
            raise PointsInputError(
                f"--points {path} line {n}: not a number in {line.strip()!r}"
            ) from None
        if not all(math.isfinite(v) for v in xyz):
            raise PointsInputError(f"--points {path} line {n}: non-finite value {xyz!r}")
        rows.append(xyz)
    if len(rows) != n_expected:
        raise PointsInputError(
            f"--points {path}: {len(rows)} divots measured, the phantom ([phantom] "
            f"fiducials_mm) has {n_expected}"
        )
    return np.array(rows, dtype=float)


def run_fiducial_registration(sc: Scenario, points_mm: np.ndarray | None = None) -> RegistrationFit:
    """Fit marker ← base to the phantom's divots ([phantom] ``fiducials_mm``, base frame)
    against their measured positions (base-marker frame): ``points_mm`` (N×3, measured
    with a tracked pointer, in the phantom's order), or, on the simulator, a simulated
    pointer touching each for ``hold_s``. On hardware the points must be given (the
    service does not track a pointer tool). The arm is not moved."""
    drawing = np.asarray(sc.phantom.fiducials_mm, dtype=float)
    if points_mm is None:
        if sc.hardware is not None:
            raise PointsInputError(
                "registration by fiducials on hardware: touch the phantom's divots with a "
                "tracked pointer (in the order of [phantom] fiducials_mm) and give the "
                "positions with --points FILE (or use --method tip: the arm's tip against "
                "its model)"
            )
        _, robot, _ = build.simulated_robot(sc)
        points_mm = robot.touch_fiducials(drawing, sc.phantom.hold_s)
    measured = np.asarray(points_mm, dtype=float)
    if measured.shape != drawing.shape:
        raise PointsInputError(
            f"registration by fiducials: {measured.shape[0]} points measured for "
            f"{drawing.shape[0]} divots"
        )
    return fit_registration(drawing, measured, planar_ok=True)


__all__ = ["PointsInputError", "read_points", "run_fiducial_registration", "run_registration"]
