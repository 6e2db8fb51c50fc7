"""The servo loop: one fixed-rate cycle, on simulated or wall-clock time.

Each cycle (docs/control.md):

1. take the newest tracker sample, if it is a new frame, and fold it into the estimator;
2. read the motor state (a link fault → FAULT);
3. estimate the tip: the model FK(χ_cmd) open loop, model + tracker correction closed loop
   (or, for the paper's law, the newest measurement itself);
4. sample the reference p_d, ṗ_d;
5. run the monitors (stale tracker → hold / pause, tracking error → FAULT, non-finite → hold);
6. the controller gives χ̇; the governor scales it into every hard limit; χ_cmd += χ̇ dt;
7. motors = M χ_cmd (+ open-loop backlash compensation), checked finite, sent;
8. hand a record to telemetry (never blocking) and sleep to the next cycle.

The loop talks to an ``ActuatorLink``, a ``Tracker`` and a ``Clock`` only: it does not know
whether they are simulated.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

import kinematics
from drivers.interfaces import ActuatorLink, Clock, MotorState, Tracker, TrackerSample
from kinematics import LinearRows, ManipulatorParams
from kinematics.compiled import SERIES_COEFFS, tip_and_jacobian_kernel
from qp.fixtures import FixtureSet
from service.control.compensation import BacklashCompensationParams, BacklashCompensator
from service.control.controllers import ControlInput, Controller, ControlOutput
from service.control.estimator import EstimatorParams, TipEstimator
from service.control.identification import lead_terms
from service.control.kernels import advance_and_map, step_is_clean
from service.control.safety import (
    LATE_FRAMES_TO_ESCALATE,
    Governed,
    HoldMonitor,
    MotorFollowingMonitor,
    OverrunMonitor,
    RunawayMonitor,
    SafetyParams,
    TrackingErrorMonitor,
    first_non_finite,
    govern,
    violations,
)
from service.control.state import OperatingState, StateEvent, StateMachine
from service.control.timing import TimingStats

Array = NDArray[np.float64]

#: A position limit that shapes the motion for this long without a break (s) is reported as
#: a warning (once per stretch): the target is where the limits do not let the tip go.
LIMITED_WARN_S = 0.25

#: The runaway monitor watches from this long after an enable on (s).
RUNAWAY_ARM_S = 0.5


class Reference(Protocol):
    """A tip reference: position, velocity and acceleration at time t (mm, mm/s, mm/s²)."""

    @property
    def duration_s(self) -> float: ...

    def sample(self, t_s: float) -> tuple[Array, Array, Array]: ...


@dataclass(frozen=True)
class HoldReference:
    """Stay at one point."""

    point_mm: Array
    duration_s: float = math.inf

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        return self.point_mm, np.zeros(3), np.zeros(3)


class CycleRecord(NamedTuple):
    """Everything one cycle decided, for telemetry and metrics (plain arrays, mm/rad).
    (A NamedTuple, immutable like a frozen dataclass and cheaper to build every cycle.)"""

    cycle: int
    t_s: float
    state: OperatingState
    p_d_mm: Array
    v_d_mm_s: Array
    p_model_mm: Array
    p_fb_mm: Array
    p_meas_mm: Array | None
    tracker_frame: int
    chi: Array
    chi_dot: Array
    motors: Array
    qp_status: str
    active: tuple[str, ...]
    governor_alpha: float
    governor_limit: str | None
    solve_us: float
    compute_us: float
    overrun: bool
    hold_reason: str | None
    #: The motor positions the link reported this cycle (encoders), None if it failed.
    motors_measured: Array | None = None
    #: How long after its scheduled start the cycle began (µs; 0 for a cycle run without a
    #: schedule, e.g. in lock-step).
    late_us: float = 0.0
    #: The online identification's current natural frequency (Hz) and damping ratio
    #: (NaN without identification).
    identified_hz: float = math.nan
    identified_damping: float = math.nan


#: One table of the per-cycle statuses (``CycleRecord.qp_status``) with numeric codes, in
#: the manner of MoveIt Servo's status codes: ≥ 0 the robot moves as commanded or holds on
#: purpose, < 0 the step failed and the robot holds (zero velocity). docs/qp.md explains
#: each one.
STATUS_CODES: dict[str, int] = {
    "OK": 0,  # the QP's step, no hard row active
    "LIMITED": 1,  # decelerating for a limit: a hard row active, motion goes on
    "SCALED": 2,  # the solver's answer was repaired into the limits
    "UNCONSTRAINED": 3,  # the paper's law (pseudoinverse); the governor keeps the limits
    "AT_TARGET": 4,  # the paper's law inside its threshold: no motion
    "IDLE": 5,  # not ENABLED: no motion commanded
    "HOLD": 6,  # ENABLED but halting: a monitor holds (stale tracker, non-finite input, ...)
    "INVALID": -1,  # malformed or non-finite input or output: halt
    "INFEASIBLE": -2,  # the solver failed: halt
    "ERROR": -3,  # the controller raised: halt
}


def status_code(status: str) -> int:
    """The numeric code of a per-cycle status (``STATUS_CODES``); -99 for an unknown one."""
    return STATUS_CODES.get(status, -99)


class TelemetrySink(Protocol):
    def submit(self, record: CycleRecord) -> None:
        """Take one record; must never block the loop."""
        ...


@dataclass(frozen=True)
class LoopParams:
    """``period_s`` the servo cycle (s); ``feedback``: "open" (model) or "closed"
    (tracker); ``deadlines``: overruns can fault (True on the wall clock; in lock-step
    simulation they are counted only, since the compute time of a shared machine says
    nothing of the simulated robot)."""

    period_s: float
    feedback: str
    deadlines: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and 1e-4 <= self.period_s <= 0.1):
            raise ValueError(
                f"controller.period_ms must be in [0.1, 100] ms, got {self.period_s * 1e3!r}"
            )
        if self.feedback not in ("open", "closed"):
            raise ValueError(f"controller.loop must be 'open' or 'closed', got {self.feedback!r}")


#: The kinds of violation counted per run (``LoopStats.violations``' keys).
VIOLATION_KINDS = ("phi", "d", "bend", "stroke", "speed")


@dataclass
class LoopStats:
    """Counters over the run."""

    cycles: int = 0
    enabled_cycles: int = 0
    overruns: int = 0
    status_counts: Counter[str] = field(default_factory=Counter)
    violations: Counter[str] = field(default_factory=Counter)
    holds: Counter[str] = field(default_factory=Counter)
    rejected_inputs: Counter[str] = field(default_factory=Counter)
    tracker_events: Counter[str] = field(default_factory=Counter)
    solve_us: list[float] = field(default_factory=list)
    compute_us: list[float] = field(default_factory=list)
    max_latency_ms: float = 0.0
    # ENABLED cycles by controller status (the share LIMITED is the part of the motion the
    # hard limits shaped)
    enabled_status: Counter[str] = field(default_factory=Counter)
    # (t_s, message): what the operator should know about although nothing stopped
    warnings: list[tuple[float, str]] = field(default_factory=list)


class ServoLoop:
    """Owns χ_cmd, the state machine and the monitors; runs cycles on a clock."""

    def __init__(
        self,
        params: ManipulatorParams,
        link: ActuatorLink,
        tracker: Tracker | None,
        clock: Clock,
        controller: Controller,
        loop: LoopParams,
        *,
        safety: SafetyParams,
        estimator: EstimatorParams,
        backlash: BacklashCompensationParams,
        position_rows: LinearRows | None = None,
        telemetry: TelemetrySink | None = None,
        paper_feedback: bool = False,
        adaptive_lead: bool = False,
        n_sides: int = 16,
        registration: Array | None = None,
        actuation_gain: Array | None = None,
    ) -> None:
        self.params = params
        self.link = link
        self.tracker = tracker
        self.clock = clock
        self.controller = controller
        self.loop = loop
        self.safety = safety
        self.estimator = TipEstimator(estimator)
        self.compensator = BacklashCompensator(backlash)
        self.position_rows = position_rows or kinematics.limit_rows(params, n_sides)
        # The position rows as float64 for the compiled check of each step, and whose they
        # are (rebuilt when the loop's rows are replaced).
        self._check_rows: tuple[LinearRows | None, Array, Array, Array] = (
            None, np.zeros((0, 6)), np.zeros(0), np.zeros(0)
        )  # fmt: skip
        # Motors m = G M χ: G is the (linear) actuation compensation of a calibrated
        # controller (identity without one); the speed rows act on the commanded motors.
        G = np.eye(6) if actuation_gain is None else np.asarray(actuation_gain, dtype=float)
        if G.shape != (6, 6) or not np.all(np.isfinite(G)):
            raise ValueError(f"actuation_gain must be a finite 6x6 matrix, got shape {G.shape}")
        self.M = G @ kinematics.motor_matrix(params)
        self.velocity_rows = self._velocity_rows(params)
        self._motor_speed_max = np.asarray(params.motor_speed_max, dtype=float)
        self.telemetry = telemetry
        self.paper_feedback = paper_feedback
        # The controller's lead follows the estimator's model in use (identified or the
        # fallback's none); None until first applied.
        self.adaptive_lead = adaptive_lead and self.estimator.ident is not None
        self._lead_of: tuple[float, float] | None = None
        # Tracker positions arrive in the base-marker frame; ``registration`` is the 4×4
        # transform marker ← manipulator base (identity when the frames coincide).
        self.registration = np.eye(4) if registration is None else np.asarray(registration)
        self._base_from_marker = np.linalg.inv(self.registration)
        self.state = StateMachine()
        self.stats = LoopStats()
        self.timing = TimingStats(loop.period_s)
        # The scheduled start of the next cycle (clock s), set by wait_next; None for a
        # cycle its owner runs without a schedule (lock-step tests calling run_cycle).
        self._scheduled_s: float | None = None
        self._t_sched = 0.0
        self.overrun_monitor = OverrunMonitor(
            self.safety.overrun_window, self.safety.overrun_fault_count
        )
        self.hold_monitor = self._hold_monitor()
        self.error_monitor, self.runaway_monitor = self._error_monitors()
        self.following_monitor = self._following_monitor()
        self._following_t_s: float | None = None
        self._late_frames = 0
        self._last_latency_s = 0.0
        self._failed_steps = 0
        self._limited_s = 0.0
        self._limited_rows: dict[str, None] = {}
        motors0 = link.read_state().positions
        self.chi = np.linalg.solve(self.M, np.asarray(motors0, dtype=float))
        self.chi_dot = np.zeros(6)
        self.motors_sent = np.array(motors0, dtype=float)
        self.reference: Reference = HoldReference(kinematics.tip_position_chi(params, self.chi))
        self.reference_t0_s = 0.0
        self.cycle = 0
        self.t_enabled_s = 0.0
        self.last_meas: TrackerSample | None = None
        self.on_record: Callable[[CycleRecord], None] | None = None
        #: Called by wait_next with the time to spare (s) before it sleeps: idle-time work
        #: of the loop's owner (garbage collection, flushing a channel), never in a cycle.
        self.on_idle: Callable[[float], None] | None = None
        self._warm_up()
        self._raw_sample: TrackerSample | None = None
        self._base_sample: TrackerSample | None = None
        # Per-cycle constant: the sent motors' largest step per cycle (mm or rad), just inside
        # the speed bound.
        self._speed_check = self._motor_speed_max * (1.0 - 1e-9) * loop.period_s
        controller.set_limits(self.position_rows, self.velocity_rows)
        controller.reset(self.chi)
        self.fixtures: FixtureSet | None = None

    def _hold_monitor(self) -> HoldMonitor:
        s = self.safety
        return HoldMonitor(self.loop.period_s, s.hold_max_s, s.hold_window_s, s.hold_duty_max)

    def _error_monitors(self) -> tuple[TrackingErrorMonitor, RunawayMonitor]:
        s = self.safety
        return (
            TrackingErrorMonitor(
                s.max_tracking_error_mm, s.tracking_error_grace_s, s.tracking_error_hard_mm
            ),
            RunawayMonitor(s.runaway_window_s, s.runaway_min_motion_mm, s.runaway_min_mm),
        )

    def _following_monitor(self) -> MotorFollowingMonitor:
        s = self.safety
        tol = (s.motor_following_rad,) + (s.motor_following_mm,) * 5
        return MotorFollowingMonitor(
            self.estimator.params.actuator_tau_s,
            tol,
            s.motor_following_lag_s,
            s.motor_following_cycles,
            tuple(float(v) for v in self.params.motor_speed_max),
            tuple(float(v) for v in self.params.motor_accel_rated),
        )

    def _escalate(self, reason: str, t: float) -> None:
        """A tracker-side condition that outlasted its hold: PAUSED or FAULT per
        ``safety.stale_action``."""
        if self.safety.stale_action == "fault":
            self.state.fault(reason, t)
        else:
            self.state.pause(reason, t)

    def _velocity_rows(self, params: ManipulatorParams) -> LinearRows:
        """Motor-speed rows on the commanded motors (m = G M χ) for the controller, with room
        left for the backlash offset's slew."""
        speed = kinematics.motor_speed_rows(params)
        reserve = np.zeros(6)
        reserve[2:] = self.compensator.params.reserved_speed_mm_s
        return LinearRows(speed.names, self.M, speed.lower + reserve, speed.upper - reserve)

    # --- live changes (the loop's owner calls these between cycles) -----------------------

    def set_limits(
        self,
        params: ManipulatorParams,
        position_rows: LinearRows,
        safety: SafetyParams | None = None,
    ) -> None:
        """New hard limits from the next cycle: the joint and stroke rows ``position_rows``
        of ``params``, its motor-speed limits (the speed rows and the check of what is sent
        follow), and optionally new ``safety`` limits. The motor map is unchanged: limits do
        not move the robot's geometry."""
        self.params = params
        self.position_rows = position_rows
        self.velocity_rows = self._velocity_rows(params)
        self._motor_speed_max = np.asarray(params.motor_speed_max, dtype=float)
        self._speed_check = self._motor_speed_max * (1.0 - 1e-9) * self.loop.period_s
        if safety is not None:
            self.safety = safety
            self.hold_monitor = self._hold_monitor()
            self.error_monitor, self.runaway_monitor = self._error_monitors()
        # The motors' ratings may have changed with the parameters.
        self.following_monitor = self._following_monitor()
        self.controller.set_limits(self.position_rows, self.velocity_rows)

    def set_fixtures(self, fixtures: FixtureSet | None, *, override: bool = False) -> None:
        """Virtual fixtures from the next cycle (None: none). Refused (ValueError with the
        reason, nothing changed) when the estimated body already stands on the wrong side
        of a fixture that is not in force now, unless ``override``: then the fixture's
        rows allow no motion further in and any motion out. The controller must take
        fixtures (``set_fixtures``)."""
        setter = getattr(self.controller, "set_fixtures", None)
        if setter is None:
            if fixtures is not None and len(fixtures):
                raise ValueError(f"the {self.controller.name} controller takes no fixtures")
            return
        if fixtures is not None and len(fixtures) and not override:
            held = {f.name: f.definition for f in self.fixtures.fixtures} if self.fixtures else {}
            new = [f for f in fixtures.fixtures if held.get(f.name) != f.definition]
            if new:
                check = FixtureSet(self.params, new)
                inside = check.inside_forbidden(self.chi, self.feedback_tip(), tol_mm=1e-6)
                if inside:
                    raise ValueError(
                        "the robot stands inside a new fixture's forbidden side: "
                        + "; ".join(inside)
                        + " (override escapes it: no motion further in, any motion out)"
                    )
        setter(fixtures)
        self.fixtures = fixtures if fixtures is not None and len(fixtures) else None

    def chi_from_motors(self, motors: Array | None) -> Array | None:
        """The configuration χ the motor positions ``motors`` stand for (the inverse of the
        motor map m = G M χ; compensation offsets included as measured); None for None."""
        if motors is None:
            return None
        out: Array = np.linalg.solve(self.M, np.asarray(motors, dtype=float))
        return out

    def set_plant_model(self, plant_hz: float) -> None:
        """The estimator's expected tip response: its natural frequency (Hz), e.g. after
        estimating it from the static sag."""
        self.estimator.params = dataclasses.replace(self.estimator.params, plant_hz=plant_hz)

    def reattach(self, link: ActuatorLink) -> None:
        """Run on a new actuator link (after the operator reconnected the board following a
        link fault); only outside motion. χ_cmd restarts from the motors where they stand
        and the reference holds there, so nothing jumps."""
        if self.state.motion_allowed:
            raise RuntimeError("reattach: only while disabled, paused or faulted")
        self.link = link
        motors0 = np.asarray(link.read_state().positions, dtype=float)
        self.chi = np.linalg.solve(self.M, motors0)
        self.chi_dot = np.zeros(6)
        self.motors_sent = motors0.copy()
        self.set_reference(HoldReference(kinematics.tip_position_chi(self.params, self.chi)))
        self.controller.reset(self.chi)

    def _warm_up(self) -> None:
        """One dry pass of the cycle's numerics (kinematics, controller, governor, violation
        check) on this loop's own rows, with no effect on the robot: the controller's
        per-rows set-up (the QP layout) and the solver's first call happen now. Without it
        the first real-time cycle took 3.6 ms instead of 0.3 ms (an overrun at 2 ms)."""
        p, J = kinematics.tip_and_position_jacobian_chi(self.params, self.chi)
        z6, z3 = np.zeros(6), np.zeros(3)
        inp = ControlInput(
            0.0,
            self.loop.period_s,
            self.chi,
            z6,
            p,
            z3,
            p,
            self.position_rows,
            self.velocity_rows,
            z3,
            J,
        )
        try:
            out = self.controller.step(inp)
        except Exception:  # best effort: a failing controller is held in its first cycle
            out = ControlOutput(z6, z3, "ERROR")
        govern(self.chi, out.chi_dot, self.loop.period_s, self.position_rows, self.velocity_rows)
        violations(self.chi, self.chi, self.position_rows)

    # --- commands (the loop's owner calls these between cycles) ---------------------------

    def command(self, cmd: str) -> StateEvent:
        t = self.clock.now_s()
        ev = self.state.command(cmd, t)
        if not ev.refused and self.state.state is OperatingState.ENABLED:
            self.t_enabled_s = t
            self.controller.reset(self.chi)
            self.chi_dot = np.zeros(6)
            # Each enable starts the monitors afresh: what held before a pause is not
            # held now.
            self.hold_monitor.reset()
            self.error_monitor.reset()
            self.runaway_monitor.reset()
            self.following_monitor.reset()
            self._late_frames = 0
            self._failed_steps = 0
        return ev

    def set_reference(self, ref: Reference, t0_s: float | None = None) -> None:
        self.reference = ref
        self.reference_t0_s = self.clock.now_s() if t0_s is None else t0_s

    def hold_here(self) -> None:
        self.set_reference(HoldReference(self.model_tip()))

    def model_tip(self) -> Array:
        return kinematics.tip_position_chi(self.params, self.chi)

    def feedback_tip(self, p_model: Array | None = None) -> Array:
        """The tip position the controller acts on: the model (open loop), the newest
        measurement (the paper's closed loop) or the corrected estimate (ours)."""
        if p_model is None:
            p_model = self.model_tip()
        if self.loop.feedback == "open":
            return p_model
        if self.paper_feedback:
            if self.last_meas is not None and self.last_meas.position_mm is not None:
                return np.asarray(self.last_meas.position_mm, dtype=float)
            return p_model
        return self.estimator.estimate(p_model)

    def _feedback_rate(self) -> Array | None:
        """How fast the feedback tip moves with no command (mm/s): the estimator's smoothed
        correction in our closed loop, else None (the model moves only when commanded;
        the paper's raw measurement has no known rate)."""
        if self.loop.feedback == "open" or self.paper_feedback:
            return None
        return self.estimator.correction_rate_mm_s()

    @property
    def reference_done(self) -> bool:
        return self.clock.now_s() - self.reference_t0_s >= self.reference.duration_s

    def _to_base(self, sample: TrackerSample | None) -> TrackerSample | None:
        if sample is None or sample.position_mm is None:
            return sample
        # A tracker repeats its newest sample until the next frame (60 Hz against a 500 Hz
        # loop): convert each sample once.
        if sample is self._raw_sample and self._base_sample is not None:
            return self._base_sample
        p = np.asarray(sample.position_mm, dtype=float)
        base = self._base_from_marker[:3, :3] @ p + self._base_from_marker[:3, 3]
        self._raw_sample = sample
        self._base_sample = dataclasses.replace(sample, position_mm=base)
        return self._base_sample

    # --- one cycle ---------------------------------------------------------------------------

    def start_schedule(self) -> float:
        """Start the fixed-rate schedule now: the next cycle is due now (clock s)."""
        self._t_sched = self.clock.now_s()
        self._scheduled_s = self._t_sched
        return self._t_sched

    def wait_next(self) -> float:
        """Sleep to the next slot of the schedule and return its time (clock s). The schedule
        keeps its phase: slots that passed entirely while the loop was held off are skipped
        and counted (never run in a burst to catch up), and the next cycle is measured
        against its own slot, so a late wake-up shows as lateness."""
        period = self.loop.period_s
        t_next = self._t_sched + period
        now = self.clock.now_s()
        if now - t_next >= period:
            missed = int((now - t_next) // period)
            self.timing.skipped_cycles += missed
            t_next += missed * period
        self._t_sched = t_next
        self._scheduled_s = t_next
        if self.on_idle is not None:
            self.on_idle(t_next - now)
        self.clock.sleep_until(t_next)
        return t_next

    def next_slot_s(self) -> float:
        """When the next cycle is due on the schedule (clock s)."""
        return self._t_sched + self.loop.period_s

    def run_cycle(self) -> CycleRecord:
        t = self.clock.now_s()
        w0 = time.perf_counter()
        dt = self.loop.period_s
        sched = self._scheduled_s
        self._scheduled_s = None
        late_s = 0.0 if sched is None else t - sched
        started_late = self.timing.record(t, late_s)
        self.state.tick(t)
        hold: str | None = None

        # 1. tracker
        meas_pos: Array | None = None
        if self.tracker is not None:
            try:
                sample = self._to_base(self.tracker.latest())
            except Exception as exc:  # a dead tracker must fault the loop, never crash it
                sample = None
                if self.state.state is not OperatingState.FAULT:
                    self.state.fault(f"tracker: {exc}", t)
            if sample is not None:
                what = self.estimator.add_sample(sample)
                if what != "old":
                    self.stats.tracker_events[what] += 1
                pair = self.estimator.last_pair
                if (
                    what not in ("old", "invalid", "no-history")
                    and pair is not None
                    and self.state.motion_allowed
                    and self.loop.feedback == "closed"
                    # Armed RUNAWAY_ARM_S after enabling: the first correction of the start
                    # offset outruns the motors' acceleration and the tip lags the model
                    # by a millimetre for a few frames (measured on the paper's cube).
                    and t - self.t_enabled_s >= RUNAWAY_ARM_S
                ):
                    why = self.runaway_monitor.record(*pair)
                    if why is not None:
                        self.state.fault(why, t)
                if what not in ("old", "invalid"):
                    # The frame reached the loop within the last period: its latency is at
                    # least this (so a slow loop is not taken for a slow tracker).
                    latency = max(t - sample.timestamp_s - dt, 0.0)
                    self.stats.max_latency_ms = max(self.stats.max_latency_ms, latency * 1e3)
                    self._last_latency_s = latency
                    late = latency > self.safety.tracker_latency_max_s
                    self._late_frames = self._late_frames + 1 if late else 0
                if what in ("used", "resync"):
                    self.last_meas = sample
                    meas_pos = sample.position_mm
                    if self.adaptive_lead:
                        self._follow_model()
                elif what == "outlier" and self.paper_feedback:
                    # The paper's law has no estimator: it takes the tracker as it comes.
                    self.last_meas = sample
                    meas_pos = sample.position_mm

        # 2. motors
        mstate: MotorState | None = None
        try:
            mstate = self.link.read_state()
            link_fault = mstate.fault
        except Exception as exc:  # a dead link must fault the loop, never crash it
            link_fault = f"link read failed: {exc}"
        motors_measured = None if mstate is None else mstate.positions
        if link_fault is not None and self.state.state is not OperatingState.FAULT:
            self.state.fault(f"actuator link: {link_fault}", t)
        if mstate is not None and self.state.motion_allowed:
            # Only a new reading is compared, over the time between readings: a board's
            # telemetry may skip a cycle or arrive late, and a stale one is the link
            # monitor's to judge.
            t_prev = self._following_t_s
            if t_prev is None or mstate.timestamp_s > t_prev:
                self._following_t_s = mstate.timestamp_s
                why = self.following_monitor.record(
                    0.0 if t_prev is None else mstate.timestamp_s - t_prev,
                    self.motors_sent,
                    np.asarray(mstate.positions, dtype=float),
                )
                if why is not None:
                    self.state.fault(why, t)
        elif self._following_t_s is not None:
            self.following_monitor.reset()
            self._following_t_s = None

        # 3. estimate (the Jacobian at the same χ comes with the tip, for the controller)
        # The compiled FK without the checks of kinematics.tip_and_position_jacobian_chi: χ
        # is the loop's own float64 (6,) (a non-finite one would show as a non-finite p_fb
        # below and hold).
        prm = self.params
        p_model, J = tip_and_jacobian_kernel(
            prm.L1_mm, prm.Ln_mm, prm.L2_mm, prm.Lg_mm, self.chi, True, SERIES_COEFFS
        )
        self.estimator.record_model(t, p_model)
        closed = self.loop.feedback == "closed"
        p_fb = self.feedback_tip(p_model)

        # 4. reference
        p_d, v_d, a_d = self.reference.sample(t - self.reference_t0_s)
        bad = first_non_finite(p_d=p_d, v_d=v_d, a_d=a_d, p_fb=p_fb)
        if bad is not None:
            hold = f"non-finite {bad}"
            self.stats.rejected_inputs[bad] += 1

        # 5. monitors
        if closed and self.state.motion_allowed:
            age = t - max(self.estimator.last_sample_t_s, self.t_enabled_s)
            outliers = self.estimator.rejected_in_row
            if age > self.safety.stale_fault_s:
                reason = f"tracker stale for {age * 1e3:.0f} ms"
                if outliers:
                    reason += f" (tracker outliers: {outliers} in a row that do not agree)"
                if self.safety.stale_action == "fault":
                    self.state.fault(reason, t)
                else:
                    self.state.pause(reason, t)
            elif age > self.safety.stale_hold_s or self.estimator.samples_used == 0:
                hold = hold or ("tracker outliers" if outliers else "tracker stale")
            if self._late_frames >= LATE_FRAMES_TO_ESCALATE and self.state.motion_allowed:
                self._escalate(
                    f"tracker latency {self._last_latency_s * 1e3:.0f} ms on "
                    f"{self._late_frames} frames in a row > "
                    f"{self.safety.tracker_latency_max_s * 1e3:g} ms",
                    t,
                )
        if self.state.motion_allowed:
            why = self.hold_monitor.record(hold)
            if why is not None:
                self._escalate(why, t)
        if self.state.motion_allowed and hold is None:
            e0, e1, e2 = (p_d - p_fb).tolist()
            err = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)  # e @ e's bits, in floats
            why = self.error_monitor.record(t, err)
            if why is not None:
                self.state.fault(why, t)

        # 6. control
        out: ControlOutput
        if self.state.motion_allowed and hold is None:
            try:
                out = self.controller.step(
                    ControlInput(
                        t,
                        dt,
                        self.chi,
                        self.chi_dot,
                        p_d,
                        v_d,
                        p_fb,
                        self.position_rows,
                        self.velocity_rows,
                        a_d,
                        J,
                        self._feedback_rate(),
                    )
                )
            except Exception as exc:  # a controller bug must hold the robot, not crash it
                out = ControlOutput(np.zeros(6), np.zeros(3), "ERROR", reason=str(exc))
            # A governed χ̇ has passed the governor's comparisons, which no NaN passes.
            if not out.governed and first_non_finite(chi_dot=out.chi_dot) is not None:
                out = ControlOutput(np.zeros(6), out.xdot_ref_mm_s, "INVALID", reason="non-finite")
            if out.status in ("ERROR", "INVALID", "INFEASIBLE"):
                # One failed step is held (zero velocity); a run of them is a controller
                # that cannot work with these settings: say so, with its own reason.
                self._failed_steps += 1
                if self._failed_steps >= self.safety.solver_error_fault_count:
                    self.state.fault(
                        f"controller {out.status} for {self._failed_steps} cycles in a row: "
                        f"{out.reason or 'no reason given'}",
                        t,
                    )
            else:
                self._failed_steps = 0
        else:
            if hold is not None:
                self.stats.holds[hold] += 1
            out = ControlOutput(np.zeros(6), np.zeros(3), "HOLD" if hold else "IDLE")
            if self.state.motion_allowed:
                self.controller.reset(self.chi)
        self.stats.status_counts[out.status] += 1
        if self.state.state is OperatingState.ENABLED:
            self.stats.enabled_cycles += 1
            self.stats.enabled_status[out.status] += 1
        # The fused step ran the governor's fast test on these rows inside its one call
        # (ControlOutput.governed): govern would return exactly this.
        if out.governed:
            g = Governed(out.chi_dot, 1.0, None)
        else:
            g = govern(self.chi, out.chi_dot, dt, self.position_rows, self.velocity_rows)
        self._watch_position_limits(out, g.limiting, t)
        chi_prev = self.chi
        # χ + χ̇ dt, M χ and M χ̇ in one compiled call (NumPy's bits).
        self.chi, motors, motor_rate = advance_and_map(self.chi, g.chi_dot, dt, self.M)
        self.chi_dot = g.chi_dot

        # 7. motors
        motors = self.compensator.apply(motors, motor_rate, dt)
        if first_non_finite(motors=motors) is not None:
            # Unreachable unless the model is broken; never send it.
            self.stats.rejected_inputs["motors"] += 1
            self.chi = chi_prev
            motors = self.motors_sent
        # Speed is judged on what is sent (compensation included), against the full limits.
        # First the common case in one compiled call: every position row holds at χ and
        # every motor's step is clearly inside its speed; else the exact counts.
        if self._check_rows[0] is not self.position_rows:
            pr = self.position_rows
            f8 = np.float64
            self._check_rows = (
                pr,
                np.asarray(pr.A, f8),
                np.asarray(pr.lower, f8),
                np.asarray(pr.upper, f8),
            )
        _, A_pos, lo_pos, hi_pos = self._check_rows
        counts = self.stats.violations
        if step_is_clean(
            A_pos, lo_pos, hi_pos, self.chi, 1e-9, motors, self.motors_sent, self._speed_check
        ):
            if len(counts) < len(VIOLATION_KINDS):
                for kind in VIOLATION_KINDS:
                    counts[kind] += 0
        else:
            v = violations(chi_prev, self.chi, self.position_rows)
            step_abs = np.abs(motors - self.motors_sent)
            if (step_abs <= self._speed_check).all():
                v["speed"] = 0
            else:
                excess = step_abs / dt - self._motor_speed_max
                v["speed"] = int(np.count_nonzero(excess > 1e-6 * (1.0 + self._motor_speed_max)))
            for kind, n in v.items():
                counts[kind] += n
        if self.state.state is not OperatingState.FAULT:
            try:
                self.link.send_setpoints(motors, t)
                self.motors_sent = motors
            except Exception as exc:
                self.state.fault(f"actuator link: send failed: {exc}", t)

        compute_us = (time.perf_counter() - w0) * 1e6
        # An overrun is a cycle that computed for longer than its period, or that began
        # more than half a period late, whatever held it off (another thread, the OS).
        overran = compute_us > dt * 1e6 or started_late
        if self.overrun_monitor.record(overran) and self.loop.deadlines:
            if self.state.state is not OperatingState.FAULT:
                self.state.fault("sustained deadline overruns", t)
        self.stats.cycles += 1
        self.stats.overruns = self.overrun_monitor.total
        self.stats.compute_us.append(compute_us)
        if out.solve_us:
            self.stats.solve_us.append(out.solve_us)
        rec = CycleRecord(
            self.cycle,
            t,
            self.state.state,
            p_d,
            v_d,
            p_model,
            p_fb,
            meas_pos,
            self.last_meas.frame if self.last_meas is not None else -1,
            self.chi,
            self.chi_dot,
            motors,
            out.status,
            out.active,
            g.alpha,
            g.limiting,
            out.solve_us,
            compute_us,
            overran,
            hold,
            motors_measured,
            max(late_s, 0.0) * 1e6,
            *self._identified(),
        )
        if self.telemetry is not None:
            self.telemetry.submit(rec)
        if self.on_record is not None:
            self.on_record(rec)
        self.cycle += 1
        return rec

    def _identified(self) -> tuple[float, float]:
        ident = self.estimator.ident
        if ident is None:
            return math.nan, math.nan
        return ident.omega / (2.0 * math.pi), ident.zeta

    def _follow_model(self) -> None:
        """Give the controller the lead of the estimator's model in use (the identified
        response when trusted, none in the fallback), when it changed."""
        model = self.estimator.model_response()
        prev = self._lead_of
        # The blended model moves a little every frame: follow it in steps of 0.5 %.
        if prev is not None and all(
            abs(a - b) <= 0.005 * abs(b) for a, b in zip(model, prev, strict=True)
        ):
            return
        w, z = model
        if w > 0.0:
            t1, t2 = lead_terms(w, z, self.estimator.params.actuator_tau_s)
        else:
            # The fallback leads by nothing: a lead of a response that is not known would
            # be a guess (measured: leading by the identified low-frequency lag while ω and
            # ζ were not trusted doubled the mean error at 50 and 200 g).
            t1, t2 = 0.0, 0.0
        try:
            self.controller.set_gains(lead_s=min(t1, 1.0), lead2_s2=min(t2, 1.0))
        except ValueError as exc:  # a controller without a lead: stop trying
            self.adaptive_lead = False
            self.stats.warnings.append((self.clock.now_s(), f"adaptive lead off: {exc}"))
        self._lead_of = model

    def _watch_position_limits(
        self, out: ControlOutput, governor_row: str | None, t: float
    ) -> None:
        """Warn once per stretch when position rows (joint, polygon, stroke: the QP's active
        ``pos:`` rows, or the governor's limiting row) shape the motion for LIMITED_WARN_S."""
        rows = [n[4:] for n in out.active if n.startswith("pos:")]
        if governor_row is not None and governor_row in self.position_rows.names:
            rows.append(governor_row)
        if not rows or self.state.state is not OperatingState.ENABLED:
            self._limited_s = 0.0
            self._limited_rows.clear()
            return
        before = self._limited_s
        self._limited_s += self.loop.period_s
        for r in rows:
            # One name per kind of row (the 16 polygon sides of a segment are one limit).
            self._limited_rows[r.rstrip("0123456789").rstrip("_")] = None
        if before < LIMITED_WARN_S <= self._limited_s + 1e-12:
            self.stats.warnings.append(
                (
                    t,
                    f"position limits bind for {LIMITED_WARN_S * 1e3:.0f} ms: "
                    f"{', '.join(self._limited_rows)} (the target is beyond them)",
                )
            )

    def run_until(self, t_end_s: float, stop_on_fault: bool = True) -> None:
        """Run cycles on the schedule until the clock reaches ``t_end_s`` (or a FAULT, by
        default)."""
        t_next = self.start_schedule()
        while t_next < t_end_s - 1e-12:
            self.run_cycle()
            if stop_on_fault and self.state.state is OperatingState.FAULT:
                return
            t_next = self.wait_next()
