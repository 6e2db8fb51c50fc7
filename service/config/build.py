"""The one builder: a validated Scenario becomes running parts (docs/architecture.md).

:func:`open_plant` gives what the loop runs against (the simulator in lock-step or on the
wall clock, or the motor board and the tracker of ``[hardware]``), :func:`build_loop` the
loop on it: controller, estimator, compensation and its calibration, safety, telemetry.
Every front end (``contiq run``, ``paper``, sweeps, hardware runs, ``contiq serve``) builds
its loop here and nowhere else."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError

import kinematics
import qp
import trajectories
from drivers.board import BoardLink, BoardLinkParams, parse_udp_address
from drivers.clock import WallClock
from drivers.emulate import HardwareEmulator, board_params_for
from drivers.interfaces import ActuatorLink, Clock, LinkError, Tracker
from drivers.ndi import NdiTracker, NdiTrackerParams, parse_ndi_address
from drivers.sim import (
    ActuationCompensation,
    PlantParams,
    RealtimeRunner,
    SimulatedRobot,
    TrackerParams,
    registration_matrix,
)
from kinematics import ManipulatorParams
from qp.fixtures import FixtureSet
from service.config.scenario import (
    FixtureSection,
    HardwareSection,
    Scenario,
    ScenarioError,
    validation_message,
)
from service.control import identification
from service.control.calibration import CalibrationParams, calibrated_widths
from service.control.compensation import BacklashCompensationParams, ForceFlank
from service.control.controllers import (
    Controller,
    PaperController,
    PaperParams,
    QPController,
    QPLawParams,
)
from service.control.estimator import EstimatorParams
from service.control.identification import IdentificationParams
from service.control.loop import LoopParams, Reference, ServoLoop, TelemetrySink
from service.control.safety import SafetyParams

# 1 rad of bending moves the tip by about this much (mm): the exchange rate between feed and
# bending in the QP's regularisers.
FEED_LENGTH_MM = 100.0


def _wrap(section: str, exc: Exception) -> ScenarioError:
    if isinstance(exc, ValidationError):
        return ScenarioError(validation_message(exc, "invalid scenario", prefix=section))
    return ScenarioError(f"{section}: {exc}")


def manipulator_params(sc: Scenario) -> ManipulatorParams:
    """The nominal manipulator: [manipulator] fields, then [limits] overrides."""
    data: dict[str, Any] = dict(sc.manipulator)
    lim = sc.limits
    if lim.theta_max_deg is not None:
        degs = lim.theta_max_deg if isinstance(lim.theta_max_deg, list) else [lim.theta_max_deg] * 2
        if len(degs) != 2:
            raise ScenarioError(f"limits.theta_max_deg: one value or two, got {degs!r}")
        data["theta_max_rad"] = tuple(math.radians(d) for d in degs)
    if lim.stroke_max_mm is not None:
        if len(lim.stroke_max_mm) != 2:
            raise ScenarioError(f"limits.stroke_max_mm: two values, got {lim.stroke_max_mm!r}")
        data["stroke_max_mm"] = tuple(lim.stroke_max_mm)
    try:
        return ManipulatorParams(**data)
    except (ValidationError, ValueError, TypeError) as exc:
        raise _wrap("manipulator", exc) from None


def plant_params(sc: Scenario) -> tuple[PlantParams, TrackerParams]:
    try:
        plant = PlantParams(**sc.plant)
    except (ValidationError, ValueError, TypeError) as exc:
        raise _wrap("plant", exc) from None
    try:
        tracker = TrackerParams(**sc.tracker)
    except (ValidationError, ValueError, TypeError) as exc:
        raise _wrap("tracker", exc) from None
    return plant, tracker


def check_sections(sc: Scenario, source: str, *, plan: bool = True) -> None:
    """Build every parameter object once so that a bad value fails at load time; with
    ``plan``, also the scenario's trajectory and faults (:func:`check_plan`; not for the
    service, which plans each move as it comes, against the limits in force)."""
    try:
        manipulator_params(sc)
        plant_params(sc)
        loop_params(sc)
        safety_params(sc)
        estimator_params(sc)
        compensation_params(sc)
        controller_law(sc)
        if sc.trajectory.kind == "point" and sc.trajectory.target_mm is None:
            raise ScenarioError("trajectory.target_mm is required for kind = 'point'")
        if (
            sc.trajectory.kind == "waypoints"
            and sc.trajectory.waypoints_mm is None
            and sc.trajectory.file is None
        ):
            raise ScenarioError("trajectory: kind = 'waypoints' needs waypoints_mm or file")
        if sc.trajectory.waypoints_mm is not None and sc.trajectory.file is not None:
            raise ScenarioError(
                "trajectory.waypoints_mm and trajectory.file: give one of them, not both"
            )
        if sc.controller.type == "qp":
            solver_name(sc)
        if sc.hardware is not None:
            hardware_config(sc)
        check_speeds(sc)
        check_stale_thresholds(sc)
        if plan:
            check_plan(sc)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None


def check_speeds(sc: Scenario) -> None:
    """The backlash offset's slew is reserved from each bending slider's speed limit
    (service.control.compensation): a reserve as large as the limit leaves the controller
    an empty speed range (lower > upper) and every cycle's step fails."""
    c = sc.compensation
    if not c.backlash_on:
        return
    params = manipulator_params(sc)
    slider_max = min(params.motor_speed_max[2:])
    if c.rate_mm_s >= slider_max:
        raise ScenarioError(
            f"compensation.rate_mm_s = {c.rate_mm_s:g} mm/s is reserved from the bending "
            f"sliders' speed limit manipulator.motor_speed_max (slowest slider "
            f"{slider_max:g} mm/s) and must be below it, or no motion is left"
        )


def check_stale_thresholds(sc: Scenario) -> None:
    """The tracker monitors must let a live tracker through at the configured period. At a
    cycle the newest frame is up to the tracker's latency plus one frame interval old, so
    ``stale_hold_ms`` must exceed that; and after a jump of the model error the estimator
    needs ``gate_reset_after`` frames to re-sync (one per cycle when the loop is slower than
    the tracker), during which no sample is accepted, so ``stale_fault_ms`` and
    ``hold_max_ms`` must exceed that time. (At controller.period_ms = 100 the loop paused a
    live tracker as stale before this check.)"""
    if sc.controller.loop != "closed":
        return
    tracker = plant_params(sc)[1]
    latency_ms = (
        sc.hardware.tracker_latency_ms if sc.hardware is not None else tracker.latency_s * 1e3
    )
    frame_ms = 1e3 / tracker.rate_hz
    newest_ms = latency_ms + frame_ms
    if sc.safety.tracker_latency_max_ms <= latency_ms:
        raise ScenarioError(
            f"safety.tracker_latency_max_ms = {sc.safety.tracker_latency_max_ms:g} ms is not "
            f"above the tracker's own latency ({latency_ms:g} ms): every frame would be late"
        )
    if sc.safety.stale_hold_ms <= newest_ms:
        raise ScenarioError(
            f"safety.stale_hold_ms = {sc.safety.stale_hold_ms:g} ms: a live tracker's newest "
            f"frame can be {newest_ms:.0f} ms old ({latency_ms:g} ms latency, "
            f"{tracker.rate_hz:g} Hz): raise it above that"
        )
    resync_ms = latency_ms + sc.estimator.gate_reset_after * max(sc.controller.period_ms, frame_ms)
    for name in ("stale_fault_ms", "hold_max_ms"):
        v = getattr(sc.safety, name)
        if v <= resync_ms:
            raise ScenarioError(
                f"safety.{name} = {v:g} ms: at controller.period_ms = "
                f"{sc.controller.period_ms:g} the estimator needs {resync_ms:.0f} ms to re-sync "
                f"(estimator.gate_reset_after = {sc.estimator.gate_reset_after} frames, one "
                f"per {max(sc.controller.period_ms, frame_ms):.1f} ms, plus the latency), and "
                "would stop a live tracker: raise it above that, or shorten the period"
            )


#: A target the IK cannot bring the tip closer to than this, within the limits, is refused.
REACH_TOL_MM = 0.1


def plan_targets(sc: Scenario, params: ManipulatorParams) -> list[tuple[str, np.ndarray]]:
    """The points the trajectory must reach (cube vertices, waypoints or the target), named
    for messages."""
    tr = sc.trajectory
    if tr.kind == "cube":
        centre = np.asarray(
            kinematics.default_cube_center_mm(params) if tr.center_mm is None else tr.center_mm,
            dtype=float,
        )
        verts = trajectories.cube_vertices_mm(tr.edge_mm, centre)
        return [(f"cube vertex {i}", np.asarray(v, dtype=float)) for i, v in enumerate(verts)]
    if tr.kind == "waypoints":
        pts = (
            trajectories.load_waypoints(tr.file)
            if tr.file is not None
            else np.asarray(tr.waypoints_mm, dtype=float)
        )
        return [(f"waypoint {i}", np.asarray(p, dtype=float)) for i, p in enumerate(pts)]
    return [("trajectory.target_mm", np.asarray(tr.target_mm, dtype=float))]


def check_plan(sc: Scenario) -> None:
    """Before anything moves: the reference as it would be planned from the nominal start
    pose (every trajectory field, its file), every target reachable within the limits (IK
    within the joint, polygon and stroke rows), and every timed fault inside the run."""
    params = manipulator_params(sc)
    chi0 = kinematics.rest_configuration(params)
    ref = make_reference(sc, params, kinematics.tip_position_chi(params, chi0))
    try:
        targets = plan_targets(sc, params)
    except (ValueError, OSError) as exc:
        raise ScenarioError(f"trajectory: {exc}") from None
    rows = kinematics.limit_rows(params, sc.limits.n_sides)
    chi = chi0
    for name, p in targets:
        res = kinematics.solve_ik(params, p, chi, tol_mm=1e-6, n_sides=sc.limits.n_sides)
        if not (res.within_limits and res.residual_mm <= REACH_TOL_MM):
            y = rows.A @ res.chi
            tol = 1e-6 * (1.0 + np.abs(y))
            with np.errstate(invalid="ignore"):
                at_bound = (y >= rows.upper - tol) | (y <= rows.lower + tol)
            # One name per kind of row (the polygon's 16 sides are one bend limit).
            binding = list(
                dict.fromkeys(
                    n.rstrip("0123456789").rstrip("_")
                    for n, b in zip(rows.names, at_bound, strict=True)
                    if b
                )
            )
            raise ScenarioError(
                f"trajectory: {name} {np.round(p, 2).tolist()} mm is out of reach within the "
                f"limits: the nearest in-limit tip is {res.residual_mm:.2f} mm away, with "
                f"{', '.join(binding) or 'no row'} at its bound; move or shrink the path, or "
                "widen [limits]"
            )
        chi = res.chi
    t_end = min(ref.duration_s + sc.settle_s, sc.max_duration_s)
    for i, ev in enumerate(sc.faults):
        if ev.t_s >= t_end:
            raise ScenarioError(
                f"faults.{i}.t_s = {ev.t_s:g} s: after the run's end ({t_end:.1f} s after the "
                "trajectory starts, settle_s included); it would never take place"
            )


def solver_name(sc: Scenario) -> str:
    name = sc.controller.solver
    if name == "pinv":
        # Measured (issue 21): on the paper's cube it FAULTs on the tracking error in every
        # case (0 g and 100 g, open and closed loop, 9-34 s into the cube).
        raise ScenarioError(
            'controller.solver = "pinv": the damped pseudoinverse ignores every hard limit, '
            "so the governor has to scale its steps and the run does not complete a path "
            "(the paper's cube FAULTs on the tracking error, open or closed loop, 0 or 100 g); "
            'it is the baseline of `contiq bench qp`. Use "daqp" or "osqp", or '
            'controller.type = "paper" for the paper\'s own law'
        )
    try:
        qp.make_solver(name)
    except (ValueError, KeyError, ImportError) as exc:
        raise ScenarioError(f"controller.solver: {exc}") from None
    return name


def loop_params(sc: Scenario) -> LoopParams:
    try:
        return LoopParams(period_s=sc.controller.period_ms * 1e-3, feedback=sc.controller.loop)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


def safety_params(sc: Scenario) -> SafetyParams:
    s = sc.safety
    try:
        return SafetyParams(
            stale_hold_s=s.stale_hold_ms * 1e-3,
            stale_fault_s=s.stale_fault_ms * 1e-3,
            stale_action=s.stale_action,
            max_tracking_error_mm=s.max_tracking_error_mm,
            overrun_window=s.overrun_window,
            overrun_fault_count=s.overrun_fault_count,
            hold_max_s=s.hold_max_ms * 1e-3,
            hold_window_s=s.hold_window_s,
            hold_duty_max=s.hold_duty_max,
            tracker_latency_max_s=s.tracker_latency_max_ms * 1e-3,
            solver_error_fault_count=s.solver_error_fault_count,
            tracking_error_grace_s=s.tracking_error_grace_ms * 1e-3,
            tracking_error_hard_mm=s.tracking_error_hard_mm,
            runaway_window_s=s.runaway_window_ms * 1e-3,
            runaway_min_motion_mm=s.runaway_min_motion_mm,
            runaway_min_mm=s.runaway_min_mm,
            motor_following_mm=s.motor_following_mm,
            motor_following_rad=s.motor_following_rad,
            motor_following_lag_s=s.motor_following_lag_ms * 1e-3,
            motor_following_cycles=s.motor_following_cycles,
        )
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


def identification_params(sc: Scenario) -> IdentificationParams | None:
    """The online identification of [estimator] (None when ``identify`` is off)."""
    e = sc.estimator
    if not e.identify:
        return None
    try:
        return IdentificationParams(
            noise_mm=e.id_noise_mm,
            q_omega_rel=e.id_q_omega_rel,
            q_zeta=e.id_q_zeta,
            q_delay_s=e.id_q_delay_ms * 1e-3,
            q_offset_mm=e.id_q_offset_mm,
            q_offset_rate_mm_s=e.id_q_offset_rate_mm_s,
            p0_omega_rel=e.id_p0_omega_rel,
            p0_zeta=e.id_p0_zeta,
            p0_delay_s=e.id_p0_delay_ms * 1e-3,
            excite_fraction=e.id_excite_fraction,
            min_excited=e.id_min_excited,
            trust_rel_omega=e.id_trust_rel_omega,
            trust_zeta=e.id_trust_zeta,
            trust_residual=e.id_trust_residual,
            residual_tau_s=e.id_residual_tau_s,
        )
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


def estimator_params(sc: Scenario) -> EstimatorParams:
    e = sc.estimator
    # Only our law uses the estimator's model (the paper's acts on the raw measurement).
    closed_qp = sc.controller.loop == "closed" and sc.controller.type == "qp"
    ident = identification_params(sc) if closed_qp else None
    try:
        return EstimatorParams(
            cutoff_hz=e.cutoff_hz,
            gate_mm=e.gate_mm,
            gate_reset_after=e.gate_reset_after,
            plant_hz=e.plant_hz,
            plant_damping=e.plant_damping,
            actuator_tau_s=e.actuator_tau_s,
            identification=ident,
            fallback_cutoff_hz=e.fallback_cutoff_hz,
            smooth_hz=e.smooth_hz,
            fallback=e.id_fallback,
            blend_s=e.id_blend_s,
            # The guard watches the smoothed correction and switches the identified law's
            # fallback: without either there is nothing to watch or to switch.
            hunt_rate_mm_s=e.hunt_rate_mm_s if ident is not None and e.smooth_hz > 0.0 else 0.0,
            hunt_window_s=e.hunt_window_s,
        )
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


def compensation_params(sc: Scenario) -> BacklashCompensationParams:
    """[compensation] as the loop's parameters. The force law's model is built only when
    the scenario has a backlash offset (``identify`` or ``backlash_mm``): parameters of a
    scenario without one, given a width later by hand, run the motion law."""
    c = sc.compensation
    force = None
    # Without a backlash offset the law has nothing to place (and the nominal model is not
    # built for nothing).
    if c.law == "force" and c.backlash_on:
        comp = ActuationCompensation(manipulator_params(sc))
        S = comp.slider_stiffness_N_mm
        g = comp.gravity_slider_forces_N(c.load_g, tuple(sc.estimator.gravity_dir))
        force = ForceFlank(
            stiffness_N_mm=tuple((float(r[0]), float(r[1]), float(r[2]), float(r[3])) for r in S),
            gravity_force_N=(float(g[0]), float(g[1]), float(g[2]), float(g[3])),
            share=c.force_share,
        )
    return BacklashCompensationParams(
        width_mm=c.backlash_mm,
        rate_mm_s=c.rate_mm_s,
        accel_mm_s2=c.accel_mm_s2 or None,
        force=force,
    )


@dataclass(frozen=True)
class DefaultParameters:
    """The library's parameter objects as the scenario schema's defaults make them (for
    code that builds parts by hand: tests, benchmarks, notebooks); the schema is the one
    place a default lives, so these are never restated."""

    manipulator: ManipulatorParams
    loop: LoopParams
    safety: SafetyParams
    estimator: EstimatorParams
    backlash: BacklashCompensationParams
    qp_law: QPLawParams
    paper_law: PaperParams
    weights: qp.Weights


def default_parameters() -> DefaultParameters:
    """:class:`DefaultParameters` of an empty scenario (``Scenario()``)."""
    sc = Scenario()
    qp_law = controller_law(sc)
    paper_law = controller_law(
        sc.model_copy(update={"controller": sc.controller.model_copy(update={"type": "paper"})})
    )
    assert isinstance(qp_law, QPLawParams) and isinstance(paper_law, PaperParams)
    params = manipulator_params(sc)
    return DefaultParameters(
        manipulator=params,
        loop=loop_params(sc),
        safety=safety_params(sc),
        estimator=estimator_params(sc),
        backlash=compensation_params(sc),
        qp_law=qp_law,
        paper_law=paper_law,
        weights=qp_weights(sc, params),
    )


def actuation_gain(sc: Scenario, params: ManipulatorParams) -> np.ndarray | None:
    """The 6×6 motor-command compensation G (m = G M χ), or None when disabled."""
    if not sc.compensation.elongation:
        return None
    comp = ActuationCompensation(params)
    G = np.eye(6)
    G[2:6, 2:6] = comp.slider_gain
    return G


def natural_frequency_from_sag_hz(correction_mm: np.ndarray, gravity_dir: list[float]) -> float:
    """ω_n/2π of a spring-mass whose static deflection along gravity is the estimator's
    model correction (mm): √(g/δ)/2π, g = 9810 mm/s², clipped to 1-20 Hz."""
    g = np.asarray(gravity_dir, dtype=float)
    n = float(np.linalg.norm(g))
    if not (np.isfinite(n) and n > 0.0):
        raise ScenarioError(f"estimator.gravity_dir must be a nonzero vector, got {gravity_dir!r}")
    sag = float(np.asarray(correction_mm, dtype=float) @ (g / n))
    sag = max(sag, 9810.0 / (2.0 * math.pi * 20.0) ** 2)
    return float(np.clip(math.sqrt(9810.0 / sag) / (2.0 * math.pi), 1.0, 20.0))


def lead_terms(plant_hz: float, damping: float, tau_s: float) -> tuple[float, float]:
    """T1 = τ + 2ζ/ω_n and T2 = 2ζτ/ω_n + 1/ω_n² (see QPLawParams)."""
    return identification.lead_terms(2.0 * math.pi * max(plant_hz, 0.0), damping, tau_s)


def controller_law(sc: Scenario) -> PaperParams | QPLawParams:
    c = sc.controller
    if c.type == "paper":
        return PaperParams(
            c.v_lim_mm_s, c.threshold_mm, c.pinv_damping, c.pinv_epsilon, c.feed_length_mm
        )
    lead, lead2 = 0.0, 0.0
    e = sc.estimator
    if c.lead and c.loop == "closed" and e.plant_hz > 0.0:
        lead, lead2 = lead_terms(e.plant_hz, e.plant_damping, e.actuator_tau_s)
    return QPLawParams(c.gain_1_s, c.max_correction_mm_s, c.solver, lead, lead2)


#: The share of each motor's rated acceleration the QP law's derived bound may use: the
#: elongation compensation scales the sliders' commands by a few per cent beyond M χ.
ACCEL_RATING_SHARE = 0.95


def accel_limits(sc: Scenario, params: ManipulatorParams) -> np.ndarray | None:
    """The QP law's bound on χ̈ (6,), or None (see LimitsSection)."""
    lim = sc.limits
    if lim.accel_max_rad_s2 is not None or lim.accel_max_mm_s2 is not None:
        rad = lim.accel_max_rad_s2 if lim.accel_max_rad_s2 is not None else 1e6
        mm = lim.accel_max_mm_s2 if lim.accel_max_mm_s2 is not None else 1e6
        return np.array([rad, mm, rad, rad, rad, rad])
    if not lim.accel_from_motors:
        return None
    rated = np.array(params.motor_accel_rated, dtype=float)
    budget = ACCEL_RATING_SHARE * rated
    c = sc.compensation
    if c.backlash_on and c.accel_mm_s2 > 0.0:
        budget[2:] -= c.accel_mm_s2  # the offset's share of each slider's rating
        if (budget[2:] <= 0.0).any():
            raise ScenarioError(
                f"compensation.accel_mm_s2 = {c.accel_mm_s2:g} mm/s² leaves the controller no "
                f"slider acceleration: the sliders are rated {rated[2:].min():g} mm/s² "
                f"(limits.accel_from_motors uses {ACCEL_RATING_SHARE:.0%} of it)"
            )
    return kinematics.chi_accel_box(params, budget)


def make_controller(sc: Scenario, params: ManipulatorParams) -> Controller:
    law = controller_law(sc)
    if isinstance(law, PaperParams):
        return PaperController(params, law)
    return QPController(params, law, qp_weights(sc, params), accel_limits(sc, params))


def fixture_set(fixtures: list[FixtureSection], params: ManipulatorParams) -> FixtureSet | None:
    """The virtual fixtures of ``[[fixtures]]`` (or of a live change) for the controller;
    None when there are none."""
    if not fixtures:
        return None
    try:
        return FixtureSet(params, [f.to_fixture() for f in fixtures])
    except ValueError as exc:
        raise ScenarioError(f"fixtures: {exc}") from None


def qp_weights(sc: Scenario, params: ManipulatorParams) -> qp.Weights:
    """The QP's cost weights of [controller]."""
    c = sc.controller
    # The regularisers weigh a millimetre of feed like 1/FEED_LENGTH_MM radians of bending
    # (about the same tip motion), and centering pulls φ and the bending toward straight
    # while leaving the feed free.
    feed = (1.0 / FEED_LENGTH_MM) ** 2
    return qp.Weights(
        task_weight=(c.task_weight,) * 3,
        damping=c.damping,
        smoothing=c.smoothing,
        centering=c.centering,
        centering_rate_per_s=c.centering_rate_per_s,
        chi_rest=(0.0, params.d_home_mm, 0.0, 0.0, 0.0, 0.0) if c.centering > 0 else None,
        scale=(1.0, feed, 1.0, 1.0, 1.0, 1.0),
        centering_scale=(1.0, 0.0, 1.0, 1.0, 1.0, 1.0),
    )


def make_reference(sc: Scenario, params: ManipulatorParams, start_mm: np.ndarray) -> Reference:
    """The trajectory, beginning with an approach from the current tip ``start_mm``."""
    tr = sc.trajectory
    try:
        if tr.kind == "cube":
            centre = (
                kinematics.default_cube_center_mm(params) if tr.center_mm is None else tr.center_mm
            )
            return trajectories.cube_trajectory(
                edge_mm=tr.edge_mm,
                center_mm=centre,
                v_max_mm_s=tr.v_max_mm_s,
                a_max_mm_s2=tr.a_max_mm_s2,
                j_max_mm_s3=tr.j_max_mm_s3,
                start_mm=start_mm,
                order=tr.order,
                dwell_s=tr.dwell_s,
            )
        if tr.kind == "waypoints":
            pts = (
                trajectories.load_waypoints(tr.file)
                if tr.file is not None
                else np.asarray(tr.waypoints_mm, dtype=float)
            )
            return trajectories.polyline_trajectory(
                pts, tr.v_max_mm_s, tr.a_max_mm_s2, tr.j_max_mm_s3, start_mm, tr.dwell_s
            )
        if tr.target_mm is None:
            raise ScenarioError("trajectory.target_mm is required for kind = 'point'")
        return trajectories.line_trajectory(
            start_mm, tr.target_mm, tr.v_max_mm_s, tr.a_max_mm_s2, tr.j_max_mm_s3
        )
    except ValueError as exc:
        raise ScenarioError(f"trajectory: {exc}") from None


@dataclass(frozen=True)
class HardwareConfig:
    """The validated [hardware] section: board and tracker endpoints, the ROM, timeouts
    (s), and the registration marker ← base (4×4)."""

    board: tuple[str, int]
    tracker: tuple[str, int] | None
    rom: str | None
    link_timeout_s: float
    connect_timeout_s: float
    tracker_latency_s: float
    registration: np.ndarray


def hardware_config(sc: Scenario) -> HardwareConfig:
    """Check the [hardware] section (addresses, ROM file, registration)."""
    hw = sc.hardware
    if hw is None:
        raise ScenarioError("hardware: section missing")
    try:
        board = parse_udp_address(hw.board)
    except ValueError as exc:
        raise ScenarioError(f"hardware.board: {exc}") from None
    tracker = None
    if hw.tracker is not None:
        try:
            tracker = parse_ndi_address(hw.tracker)
        except ValueError as exc:
            raise ScenarioError(f"hardware.tracker: {exc}") from None
        if hw.rom is None:
            raise ScenarioError("hardware.rom: the base marker's ROM file is required")
        if not Path(hw.rom).is_file():
            raise ScenarioError(f"hardware.rom: no such file {hw.rom!r}")
    elif sc.controller.loop == "closed":
        raise ScenarioError("hardware.tracker: a closed loop needs the tracker (ndi://HOST:PORT)")
    if sc.faults:
        raise ScenarioError("faults: timed faults act on the simulator; not with [hardware]")
    nominal = plant_params(sc)[1]
    rv = hw.marker_from_base_rotvec_rad
    tv = hw.marker_from_base_mm
    for name, v in (("marker_from_base_rotvec_rad", rv), ("marker_from_base_mm", tv)):
        if v is not None and len(v) != 3:
            raise ScenarioError(f"hardware.{name}: three values, got {v!r}")
    reg = registration_matrix(
        np.asarray(rv if rv is not None else nominal.marker_from_base_rotvec_rad),
        np.asarray(tv if tv is not None else nominal.marker_from_base_mm),
    )
    return HardwareConfig(
        board,
        tracker,
        hw.rom,
        hw.link_timeout_ms * 1e-3,
        hw.connect_timeout_s,
        hw.tracker_latency_ms * 1e-3,
        reg,
    )


def simulated_robot(sc: Scenario) -> tuple[ManipulatorParams, SimulatedRobot, np.ndarray]:
    """The scenario's nominal parameters, its simulated robot (seeded) and the start pose χ0
    (straight at the home feed), shared by ``contiq run``, ``serve`` and ``emulate``."""
    params = manipulator_params(sc)
    plant, tracker_params = plant_params(sc)
    chi0 = kinematics.rest_configuration(params)
    robot = SimulatedRobot(
        params,
        plant,
        tracker_params,
        seed=sc.seed,
        initial_motors=kinematics.motors_from_chi(params, chi0),
    )
    return params, robot, chi0


PlantKind = Literal["sim", "hardware"]


class Plant:
    """What a loop runs against: a link, a tracker (None open loop on hardware without one)
    and a clock, with the registration marker ← base the controller assumes.

    ``robot`` is the simulator (its truth and its timed faults) or None on hardware;
    ``runner`` steps the simulator to the wall clock when the plant is real-time. Build one
    with :func:`open_plant`; :meth:`start` before the first cycle on the wall clock,
    :meth:`close` at the end (idempotent)."""

    def __init__(
        self,
        kind: PlantKind,
        link: ActuatorLink,
        tracker: Tracker | None,
        clock: Clock,
        registration: np.ndarray,
        *,
        robot: SimulatedRobot | None = None,
        runner: RealtimeRunner | None = None,
        hardware: HardwareConfig | None = None,
        period_s: float = 0.002,
    ) -> None:
        self.kind: PlantKind = kind
        self.link = link
        self.tracker = tracker
        self.clock = clock
        self.registration = np.asarray(registration, dtype=float)
        self.robot = robot
        self.runner = runner
        self.hardware = hardware
        self.period_s = period_s
        self._started = False
        self._closed = False

    @property
    def realtime(self) -> bool:
        """True on the wall clock (hardware, or the simulator stepped by its runner)."""
        return self.kind == "hardware" or self.runner is not None

    def start(self) -> None:
        if self.runner is not None and not self._started:
            self.runner.start()
        self._started = True

    def stop(self) -> None:
        if self.runner is not None and self._started:
            self.runner.stop()
        self._started = False

    def close(self) -> None:
        """Stop the simulator's runner and close the link and the tracker."""
        if self._closed:
            return
        self._closed = True
        self.stop()
        self.link.close()
        if self.tracker is not None and self.tracker is not self.link:
            close = getattr(self.tracker, "close", None)
            if callable(close):
                close()

    def hold(self) -> None:
        """Ask the actuators to hold where they are (a board disarms its watchdog until the
        next command); the simulator's link needs nothing."""
        hold = getattr(self.link, "hold", None)
        if callable(hold):
            hold()

    def true_tip_mm(self) -> np.ndarray | None:
        """The simulator's true tip (mm), None on hardware."""
        if self.robot is None:
            return None
        return np.asarray(self.robot.truth().tip_mm, dtype=float)

    @property
    def reconnectable(self) -> bool:
        """The link can be opened anew (hardware): after a latched link fault, the
        operator's explicit command reconnects instead of reusing the dead link."""
        return self.hardware is not None

    def reconnect_link(self) -> ActuatorLink:
        """A new link to the board of ``[hardware]`` (handshake; raises LinkError when the
        board does not answer); the old link is closed. Hardware only."""
        if self.hardware is None:
            raise LinkError("the simulator's link cannot be reconnected")
        # The operator's explicit command: a fault the board latched is cleared (RESET).
        link = _board_link(self.hardware, self.clock, self.period_s, clear_fault=True)
        self.link.close()
        self.link = link
        return link


def _board_link(
    cfg: HardwareConfig, clock: Clock, period_s: float, clear_fault: bool = False
) -> BoardLink:
    """The link to the board. A fault the board latched before we connected is cleared
    only when ``clear_fault`` says so (an operator's explicit command); otherwise the link
    reports it and the loop starts in FAULT with its name."""
    return BoardLink(
        *cfg.board,
        clock,
        BoardLinkParams(
            period_s=period_s,
            timeout_s=max(cfg.link_timeout_s, 3.0 * period_s),
            connect_timeout_s=cfg.connect_timeout_s,
            reset_on_connect=clear_fault,
        ),
    )


def clear_board_fault(address: str, connect_timeout_s: float = 5.0) -> str:
    """``contiq board clear-fault``: connect to the board at ``address`` (udp://HOST:PORT),
    clear a latched fault (RESET) and disconnect (the motors held); what was cleared."""
    host, port = parse_udp_address(address)

    def connect(reset: bool) -> BoardLink:
        return BoardLink(
            host,
            port,
            WallClock(),
            BoardLinkParams(
                period_s=CALIBRATION_PERIOD_S,
                timeout_s=1.0,
                connect_timeout_s=connect_timeout_s,
                reset_on_connect=reset,
            ),
        )

    link = connect(reset=False)
    latched = link.fault
    link.close()
    if latched is None:
        return f"udp://{host}:{port}: no fault latched"
    connect(reset=True).close()  # the RESET the operator asked for
    return f"udp://{host}:{port}: cleared {latched}"


def open_drivers(sc: Scenario, clock: WallClock) -> Plant:
    """Connect to the board (handshake + reset) and start the tracker (wait for frames)."""
    cfg = hardware_config(sc)
    period_s = sc.controller.period_ms * 1e-3
    link = _board_link(cfg, clock, period_s)
    tracker: NdiTracker | None = None
    if cfg.tracker is not None:
        if cfg.rom is None:
            raise ScenarioError("hardware.rom: required with a tracker")
        tracker = NdiTracker(
            *cfg.tracker,
            clock,
            NdiTrackerParams(rom_path=cfg.rom, latency_s=cfg.tracker_latency_s),
        )
        t0 = time.monotonic()
        while time.monotonic() - t0 < cfg.connect_timeout_s and tracker.latest() is None:
            time.sleep(0.01)
        if tracker.latest() is None:
            err = tracker.last_error or "no frames"
            tracker.close()
            link.close()
            host, port = cfg.tracker
            raise LinkError(f"tracker at ndi://{host}:{port} not tracking: {err}")
    return Plant(
        "hardware", link, tracker, clock, cfg.registration, hardware=cfg, period_s=period_s
    )


def open_plant(sc: Scenario, *, realtime: bool = False, rate_hz: float = 1000.0) -> Plant:
    """The plant of ``sc``: the devices of ``[hardware]`` (always on the wall clock), else
    the simulator, in lock-step (``realtime`` False: the clock advances when the loop
    sleeps) or stepped to the wall clock at ``rate_hz`` (Hz) by a RealtimeRunner."""
    period_s = sc.controller.period_ms * 1e-3
    if sc.hardware is not None:
        return open_drivers(sc, WallClock())
    _, robot, _ = simulated_robot(sc)
    registration = robot.tracker.marker_from_base_nominal
    if sc.registration is not None:
        # A calibrated registration (contiq calibrate registration) replaces the nominal.
        registration = registration_matrix(
            np.asarray(sc.registration.marker_from_base_rotvec_rad, dtype=float),
            np.asarray(sc.registration.marker_from_base_mm, dtype=float),
        )
    if not realtime:
        return Plant(
            "sim",
            robot.link,
            robot.tracker,
            robot.clock,
            registration,
            robot=robot,
            period_s=period_s,
        )
    runner = RealtimeRunner(robot, rate_hz)
    return Plant(
        "sim",
        robot.link,
        robot.tracker,
        runner.clock,
        registration,
        robot=robot,
        runner=runner,
        period_s=period_s,
    )


@dataclass
class BuiltLoop:
    """A loop ready to run: the loop, its controller and what its start-up measured
    (the motion calibration's report, or None)."""

    loop: ServoLoop
    controller: Controller
    params: ManipulatorParams
    calibration: dict[str, Any] | None


#: The motion calibration's command period (s), never slower than the loop's.
CALIBRATION_PERIOD_S = 0.002


def build_loop(
    sc: Scenario,
    plant: Plant,
    telemetry: TelemetrySink | None = None,
) -> BuiltLoop:
    """The servo loop of ``sc`` on ``plant``. When ``compensation.identify`` is set the
    paper's motion calibration runs first, on this plant with its tracker (start the plant
    first on the wall clock). Deadline overruns can fault on the wall clock only."""
    params = manipulator_params(sc)
    lp = loop_params(sc)
    loop_p = dataclasses.replace(lp, deadlines=plant.realtime)
    backlash = compensation_params(sc)
    calibration: dict[str, Any] | None = None
    if sc.compensation.identify:
        if plant.tracker is None:
            raise ScenarioError("compensation.identify needs a tracker")
        widths, calibration = calibrated_widths(
            plant.link,
            plant.tracker,
            plant.clock,
            np.asarray(plant.link.read_state().positions, dtype=np.float64),
            sc.compensation.identify_fraction,
            CalibrationParams(period_s=min(lp.period_s, CALIBRATION_PERIOD_S)),
            np.asarray(np.linalg.inv(plant.registration), dtype=np.float64),
            # After its last command the fits and the build below send nothing, for longer
            # than a board's 20 ms watchdog may allow: hold explicitly, the loop's first
            # command resumes.
            pause=plant.hold,
        )
        backlash = dataclasses.replace(backlash, widths_mm=widths)
    controller = make_controller(sc, params)
    loop = ServoLoop(
        params,
        plant.link,
        plant.tracker,
        plant.clock,
        controller,
        loop_p,
        safety=safety_params(sc),
        estimator=estimator_params(sc),
        backlash=backlash,
        position_rows=kinematics.limit_rows(params, sc.limits.n_sides),
        telemetry=telemetry,
        paper_feedback=sc.controller.type == "paper",
        adaptive_lead=(
            sc.controller.type == "qp"
            and sc.controller.lead
            and sc.controller.loop == "closed"
            and sc.estimator.identify
        ),
        registration=plant.registration,
        actuation_gain=actuation_gain(sc, params),
    )
    fixtures = fixture_set(sc.fixtures, params)
    if fixtures is not None:
        # The scenario says where the regions are: a start pose inside one is the case
        # the rows handle (no motion further in, any motion out), not a reason to refuse.
        loop.set_fixtures(fixtures, override=True)
    return BuiltLoop(loop, controller, params, calibration)


def build_emulator(
    sc: Scenario,
    host: str = "127.0.0.1",
    board_port: int = 0,
    vega_port: int = 8765,
    watchdog_ms: float | None = None,
) -> Any:
    """The simulated robot of ``sc`` (same seed, plant, tracker model and start pose as
    ``contiq run``) on the wall clock, served as a motor board and a Polaris Vega.
    ``watchdog_ms`` the board's watchdog (ms; default :func:`board_watchdog_ms`), checked
    by :class:`~drivers.board.BoardParams` (ValueError naming ``board.watchdog_s``)."""
    params, robot, _ = simulated_robot(sc)
    ms = board_watchdog_ms(sc) if watchdog_ms is None else float(watchdog_ms)
    board = board_params_for(params, ms * 1e-3)
    runner = RealtimeRunner(robot, rate_hz=500.0)
    return HardwareEmulator(robot, runner, board, host, board_port, vega_port)


def board_watchdog_ms(sc: Scenario) -> float:
    """The board's watchdog (ms): the scenario's [hardware] value, or the schema's default
    for a scenario without that section (``contiq emulate`` on a simulator scenario)."""
    if sc.hardware is not None:
        return sc.hardware.board_watchdog_ms
    default = HardwareSection.model_fields["board_watchdog_ms"].default
    return float(default)
