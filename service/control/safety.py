"""Safety: the last-line limit governor and the per-cycle monitors.

Every controller's velocity, the paper's pseudoinverse included, passes through
:func:`govern` before it is integrated, so no command can leave a position, stroke or
motor-speed limit whatever the controller did. The monitors turn stale tracking, large
tracking errors, non-finite values and overruns into the reactions of docs/control.md.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from kinematics import LinearRows
from service.control import kernels
from service.control.compiled import rows_hold, step_keeps_rows

Array = NDArray[np.float64]


class Governed(NamedTuple):
    """``chi_dot`` after scaling by ``alpha`` ∈ [0, 1]; ``limiting`` names the row that set
    alpha (``None`` when alpha = 1)."""

    chi_dot: Array
    alpha: float
    limiting: str | None


def govern(
    chi: Array,
    chi_dot: Array,
    dt_s: float,
    position: LinearRows,
    velocity: LinearRows,
    tol: float = 1e-12,
    max_projections: int = 6,
) -> Governed:
    """χ̇ made admissible: motion into a position row that is already at its bound is
    projected out (χ̇ ← χ̇ − (a·χ̇/a·a) a, up to ``max_projections`` rows), so a
    controller that ignores limits slides along them instead of stalling; what remains is
    scaled by :func:`scale_into_limits`. The result keeps every row whatever the input."""
    v = np.asarray(chi_dot, dtype=float)
    g = scale_into_limits(chi, v, dt_s, position, velocity, tol)
    projected = 0
    while g.alpha < 1e-6 and g.limiting in position.names and projected < max_projections:
        a = position.A[position.names.index(g.limiting)]
        v = v - (a @ v) / (a @ a) * a
        projected += 1
        g = scale_into_limits(chi, v, dt_s, position, velocity, tol)
    if projected and g.limiting is None:
        return Governed(g.chi_dot, g.alpha, f"projected on {projected} limit row(s)")
    return g


def scale_into_limits(
    chi: Array,
    chi_dot: Array,
    dt_s: float,
    position: LinearRows,
    velocity: LinearRows,
    tol: float = 1e-12,
) -> Governed:
    """Largest α ∈ [0, 1] such that χ + α χ̇ dt keeps every position row and α χ̇ every
    velocity row; a position row already violated (after a disturbance) may not be pushed
    further out. α χ̇ is returned; zero velocity is always admissible, so this never fails.

    The ratio test is exact for linear rows: for a row y = a·χ with y₀ inside [lo, hi] and
    rate r = a·χ̇ dt, α ≤ (hi − y₀)/r for r > 0 and α ≤ (lo − y₀)/r for r < 0.
    """
    chi = np.asarray(chi, dtype=float)
    chi_dot = np.asarray(chi_dot, dtype=float)
    # NaN/inf propagate into the sums (plain floats: numpy's reductions cost more than the
    # six additions); an overflowing sum of finite values takes the exact test.
    if not (math.isfinite(sum(chi.tolist()) + sum(chi_dot.tolist())) and math.isfinite(dt_s)):
        if not (np.isfinite(chi).all() and np.isfinite(chi_dot).all() and math.isfinite(dt_s)):
            return Governed(np.zeros(6), 0.0, "non-finite input")
    # The common case, compiled: the step keeps every row (stricter than the test below,
    # which lets a row already outside move back).
    f8 = np.float64
    if step_keeps_rows(
        np.asarray(position.A, dtype=f8),
        np.asarray(position.lower, dtype=f8),
        np.asarray(position.upper, dtype=f8),
        np.asarray(velocity.A, dtype=f8),
        np.asarray(velocity.lower, dtype=f8),
        np.asarray(velocity.upper, dtype=f8),
        chi,
        chi_dot,
        float(dt_s),
    ):
        return Governed(chi_dot, 1.0, None)
    y0 = position.A @ chi
    r = position.A @ chi_dot * dt_s
    v = velocity.A @ chi_dot
    y1 = y0 + r
    if (
        (y1 <= np.maximum(position.upper, y0)).all()
        and (y1 >= np.minimum(position.lower, y0)).all()
        and (v <= velocity.upper).all()
        and (v >= velocity.lower).all()
    ):
        # No row moves further out (a row already outside may move back).
        return Governed(chi_dot, 1.0, None)
    # Per-row admissible fraction (inf where the row does not bind); a row already outside
    # its bound has zero room in the outward direction.
    with np.errstate(divide="ignore", invalid="ignore"):
        pos = np.where(
            r > tol,
            np.maximum(position.upper - y0, 0.0) / r,
            np.where(r < -tol, np.maximum(y0 - position.lower, 0.0) / -r, np.inf),
        )
        vel = np.where(
            v > velocity.upper,
            np.maximum(velocity.upper, 0.0) / v,
            np.where(v < velocity.lower, np.maximum(-velocity.lower, 0.0) / -v, np.inf),
        )
    alpha = 1.0
    limiting: str | None = None
    i = int(np.argmin(pos))
    if pos[i] < alpha:
        alpha, limiting = float(pos[i]), position.names[i]
    j = int(np.argmin(vel))
    if vel[j] < alpha:
        alpha, limiting = float(vel[j]), velocity.names[j]
    # Shave a relative 1e-12 so rounding in χ + α χ̇ dt cannot land a hair outside.
    alpha = max(0.0, min(1.0, alpha * (1.0 - 1e-12) if alpha < 1.0 else 1.0))
    return Governed(alpha * chi_dot, alpha, limiting)


def violations(
    chi_prev: Array, chi: Array, position: LinearRows, tol: float = 1e-9
) -> dict[str, int]:
    """Position-limit violations of one commanded step, counted by kind (phi, d, bend,
    stroke). A row already violated at ``chi_prev`` counts only if the step made it worse."""
    out = {"phi": 0, "d": 0, "bend": 0, "stroke": 0}
    x = np.asarray(chi, dtype=float)
    f8 = np.float64
    A, lo, hi = (np.asarray(a, dtype=f8) for a in (position.A, position.lower, position.upper))
    if rows_hold(A, lo, hi, x, float(tol)):
        return out  # the common case: every row holds at chi (no residual above tol)
    y = position.A @ x
    res = np.maximum(np.maximum(position.lower - y, y - position.upper), 0.0)
    res_prev = position.residual(chi_prev)
    for i in np.flatnonzero((res > tol) & (res > res_prev + tol)):
        name = position.names[i]
        kind = "bend" if "_bend_" in name else "stroke" if name.startswith("stroke") else name
        out[kind] = out.get(kind, 0) + 1
    return out


_F8 = np.dtype(np.float64)  # a singleton: an identity test is the cheap dtype test


def first_non_finite(**values: object) -> str | None:
    """The name of the first argument holding a NaN or inf (arrays or numbers), or None."""
    # NaN/inf propagate into one sum over everything (of plain floats: cheaper than numpy's
    # reductions for the loop's 3- and 6-vectors); only a finite overflow or a bad value
    # needs the per-argument test. The loop's own float64 vectors are summed as they are
    # (no conversion: 0.9 µs for four of them where converting each first took 7 µs).
    total = 0.0
    for v in values.values():
        if type(v) is np.ndarray and v.dtype is _F8 and v.ndim == 1:
            total += sum(v.tolist())
        elif v is not None:
            total = math.nan  # anything else: the exact test below
            break
    if math.isfinite(total):
        return None
    arrays = [(name, np.asarray(v, dtype=float)) for name, v in values.items() if v is not None]
    if math.isfinite(sum(sum(a.ravel().tolist()) for _, a in arrays)):
        return None
    for name, arr in arrays:
        if not np.isfinite(arr).all():
            return name
    return None


@dataclass(frozen=True)
class SafetyParams:
    """Thresholds of the monitors.

    ``stale_hold_s``: a closed loop holds position (zero velocity) when the newest valid
    tracker sample is older than this; ``stale_fault_s``: older than this → ``stale_action``
    ("pause" or "fault"); ``max_tracking_error_mm``: ‖p_d − p̂‖ above this → FAULT;
    ``overrun_window``/``overrun_fault_count``: that many overruns within the last
    ``overrun_window`` cycles → FAULT (only where deadlines are real: the wall clock).

    Holding is itself watched (a hold that never ends is a stop the operator does not
    see): one hold lasting longer than ``hold_max_s``, or holds taking more than
    ``hold_duty_max`` (0-1) of the last ``hold_window_s`` → ``stale_action``, with the
    cause. ``tracker_latency_max_s``: frames that reach the loop later than this after
    their capture, on :data:`LATE_FRAMES_TO_ESCALATE` frames in a row → ``stale_action``.
    ``solver_error_fault_count``: that many cycles in a row whose controller failed
    (ERROR, INVALID, INFEASIBLE) → FAULT with the solver's reason.

    No field has a default here: the scenario schema ([safety]) is the one place they live
    (service.config.build.default_parameters() gives them as objects)."""

    stale_hold_s: float
    stale_fault_s: float
    stale_action: str
    max_tracking_error_mm: float
    overrun_window: int
    overrun_fault_count: int
    hold_max_s: float
    hold_window_s: float
    hold_duty_max: float
    tracker_latency_max_s: float
    solver_error_fault_count: int
    #: A tracking error above ``max_tracking_error_mm`` faults only once it has stayed above
    #: for ``tracking_error_grace_s`` without falling over that time (a disturbance the
    #: loop is recovering from, a load step, is not a fault), or at once above
    #: ``tracking_error_hard_mm`` (0 s of grace: the plain limit).
    tracking_error_grace_s: float
    tracking_error_hard_mm: float
    #: Runaway (see RunawayMonitor): window (s; 0 disables), least model motion over it
    #: (mm), least deviation (mm).
    runaway_window_s: float
    runaway_min_motion_mm: float
    runaway_min_mm: float
    #: Motor following (see MotorFollowingMonitor): tolerance of the linear motors (mm) and
    #: of the rotation (rad), the reading's allowed lateness (s), cycles in a row (0: off).
    motor_following_mm: float
    motor_following_rad: float
    motor_following_lag_s: float
    motor_following_cycles: int

    def __post_init__(self) -> None:
        if not 0.0 < self.stale_hold_s < self.stale_fault_s:
            raise ValueError(
                "safety.stale_hold_s must be > 0 and < stale_fault_s, got "
                f"{self.stale_hold_s!r} and {self.stale_fault_s!r}"
            )
        if self.stale_action not in ("pause", "fault"):
            raise ValueError(
                f"safety.stale_action must be 'pause' or 'fault', got {self.stale_action!r}"
            )
        if not self.max_tracking_error_mm > 0.0:
            raise ValueError(
                f"safety.max_tracking_error_mm must be > 0, got {self.max_tracking_error_mm!r}"
            )
        if not 1 <= self.overrun_fault_count <= self.overrun_window:
            raise ValueError(
                "safety.overrun_fault_count must be in [1, overrun_window], got "
                f"{self.overrun_fault_count!r}"
            )
        for name in ("hold_max_s", "hold_window_s", "tracker_latency_max_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"safety.{name} must be a finite number > 0, got {v!r}")
        if not 0.0 < self.hold_duty_max <= 1.0:
            raise ValueError(f"safety.hold_duty_max must be in (0, 1], got {self.hold_duty_max!r}")
        if not (math.isfinite(self.tracking_error_grace_s) and self.tracking_error_grace_s >= 0):
            raise ValueError(
                "safety.tracking_error_grace_ms must be finite and >= 0, got "
                f"{self.tracking_error_grace_s * 1e3!r}"
            )
        if not self.tracking_error_hard_mm > 0.0:
            raise ValueError(
                f"safety.tracking_error_hard_mm must be > 0, got {self.tracking_error_hard_mm!r}"
            )
        for name in ("runaway_window_s", "runaway_min_motion_mm", "runaway_min_mm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"safety.{name} must be a finite number >= 0, got {v!r}")
        for name in ("motor_following_mm", "motor_following_rad", "motor_following_lag_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"safety.{name} must be a finite number > 0, got {v!r}")
        if self.motor_following_cycles < 0:
            raise ValueError(
                f"safety.motor_following_cycles must be >= 0, got {self.motor_following_cycles!r}"
            )
        if self.solver_error_fault_count < 1:
            raise ValueError(
                "safety.solver_error_fault_count must be >= 1, got "
                f"{self.solver_error_fault_count!r}"
            )


@dataclass
class MotorFollowingMonitor:
    """A motor that does not follow its setpoints (a swapped phase or encoder sign, a
    stalled drive), seen at the motor itself: each new encoder reading is compared with
    what the setpoints sent should have made of it, the motors' nominal response: a
    first-order lag ``tau_s`` (s) whose speed is held within ``speed_max`` and whose
    acceleration within ``accel_max`` (per motor: the ratings; rad/s and rad/s² for the
    rotation, mm otherwise), integrated over the time between readings,

        v ← clip((s_prev − m̂)(1 − e^(−dt/τ))/dt, ±speed_max, v ± accel_max·dt),
        m̂ ← m̂ + v dt,   e = |s − m_enc| − |s − m̂|   (s the newest setpoint sent).

    A motor farther from its setpoint than expected (e > 0: one ahead of the model, a
    faster drive than the nominal lag, is following) by more than ``tol`` (per motor: rad
    for the rotation, mm otherwise) plus
    ``lag_s`` (s) times its expected speed (the time the reading may be late by: the
    link's delay, the model's error) on ``cycles`` readings in a row is a fault. A
    reversed motor moves away from its setpoint, so e grows at twice its speed; the tip,
    its load and the tracker do not enter (only the motor does), so nothing the arm does
    can trigger it. It cannot see a slipped transmission (the motor turns; the rods do
    not). ``cycles`` = 0 turns it off. :meth:`reset` re-starts m̂ from the encoders."""

    tau_s: float
    tol: tuple[float, ...]
    lag_s: float
    cycles: int
    speed_max: tuple[float, ...]
    accel_max: tuple[float, ...]
    # float64 / int64 (6,) arrays, updated in place by the compiled kernel; _started False
    # until the first reading (or after a reset).
    _pred: Array = field(default_factory=lambda: np.zeros(6))
    _vel: Array = field(default_factory=lambda: np.zeros(6))
    _runs: NDArray[np.int64] = field(default_factory=lambda: np.zeros(6, dtype=np.int64))
    _started: bool = False

    def __post_init__(self) -> None:
        self._tol = np.array(self.tol, dtype=float)
        self._vmax = np.array(self.speed_max, dtype=float)
        self._amax = np.array(self.accel_max, dtype=float)
        self._worst = np.zeros(2)

    def reset(self) -> None:
        self._started = False
        self._vel[:] = 0.0
        self._runs[:] = 0

    def _decay(self, dt_s: float) -> float:
        return -math.expm1(-dt_s / self.tau_s) / dt_s if self.tau_s > 0.0 else 1.0 / dt_s

    def _start(self, encoders: Array) -> None:
        self._pred[:] = encoders
        self._vel[:] = 0.0
        self._started = True

    def record(self, dt_s: float, sent: Array, encoders: Array) -> str | None:
        """One reading: ``sent`` the setpoints sent before it, ``encoders`` the reading,
        ``dt_s`` the time since the previous reading (s). The per-motor loop is compiled
        (``kernels.following_record``, the arithmetic of :meth:`record_reference`)."""
        if self.cycles <= 0:
            return None
        if not self._started or not dt_s > 0.0:
            self._start(encoders)
            return None
        j = kernels.following_record(
            self._pred, self._vel, self._runs, self._tol, self._vmax, self._amax,
            self.lag_s, self.cycles, dt_s, self._decay(dt_s), sent, encoders, self._worst,
        )  # fmt: skip
        if j < 0:
            return None
        e, allowed = self._worst.tolist()
        return self._reason(j, e, allowed)

    def _reason(self, j: int, e: float, allowed: float) -> str:
        unit = "rad" if j == 0 else "mm"
        return (
            f"motor {j} does not follow its setpoints: the encoder is {e:.3f} {unit} farther "
            f"from its setpoint than expected (allowed {allowed:.3f} {unit}) for "
            f"{int(self._runs[j])} readings"
        )

    def record_reference(self, dt_s: float, sent: Array, encoders: Array) -> str | None:
        """:meth:`record` in plain Python (the readable reference the kernel is tested
        against)."""
        if self.cycles <= 0:
            return None
        enc = encoders.tolist()
        if not self._started or not dt_s > 0.0:
            self._start(encoders)
            return None
        decay = self._decay(dt_s)
        pred, vel, runs = self._pred.tolist(), self._vel.tolist(), self._runs.tolist()
        tol, lag, vmaxs, amaxs = self.tol, self.lag_s, self.speed_max, self.accel_max
        worst: tuple[int, float, float] | None = None
        # The drives' rated response, as the board's data sheet gives it; the simulator's
        # transmission integrates the same law for its own (true) motors, and the two stay
        # separate: the controller must not borrow the plant's model.
        for j, sj in enumerate(sent.tolist()):
            p = pred[j]
            v = (sj - p) * decay
            vmax = vmaxs[j]
            if v > vmax:
                v = vmax
            elif v < -vmax:
                v = -vmax
            dv = amaxs[j] * dt_s
            vp = vel[j]
            if v > vp + dv:
                v = vp + dv
            elif v < vp - dv:
                v = vp - dv
            vel[j] = v
            p += v * dt_s
            pred[j] = p
            # Farther from the setpoint than expected: a motor ahead of the model (a faster
            # drive than the nominal lag) is not failing to follow.
            e = abs(sj - enc[j]) - abs(sj - p)
            allowed = tol[j] + lag * abs(v)
            if e > allowed:
                runs[j] += 1
                if runs[j] >= self.cycles and (worst is None or e > worst[1]):
                    worst = (j, e, allowed)
            elif runs[j]:
                runs[j] = 0
        self._pred[:], self._vel[:], self._runs[:] = pred, vel, runs
        if worst is None:
            return None
        return self._reason(*worst)


#: Late frames in a row before the latency monitor escalates: one late frame is a hiccup of
#: the tracker's host, a run of them is a latency the feedback was not designed for.
LATE_FRAMES_TO_ESCALATE = 3


@dataclass
class HoldMonitor:
    """Watches the loop's holds: a hold is safe for a moment but, if it lasts or keeps
    recurring, the robot is stopped without anyone being told. ``record`` takes each
    ENABLED cycle's hold cause (None when the loop moved) and returns the reason to
    escalate, or None."""

    period_s: float
    max_s: float
    window_s: float
    duty_max: float
    _run: int = 0
    _recent: deque[bool] = field(default_factory=deque)
    _in_window: int = 0

    @property
    def window(self) -> int:
        return max(1, round(self.window_s / self.period_s))

    def reset(self) -> None:
        self._run = 0
        self._recent.clear()
        self._in_window = 0

    def record(self, cause: str | None) -> str | None:
        held = cause is not None
        self._run = self._run + 1 if held else 0
        self._recent.append(held)
        self._in_window += held
        if len(self._recent) > self.window:
            self._in_window -= self._recent.popleft()
        if not held:
            return None
        if self._run * self.period_s > self.max_s + 1e-12:
            return f"held for {self._run * self.period_s * 1e3:.0f} ms ({cause})"
        if len(self._recent) >= self.window and self._in_window > self.duty_max * self.window:
            share = self._in_window / self.window
            return (
                f"held {share:.0%} of the last {self.window_s:g} s, more than "
                f"{self.duty_max:.0%} ({cause})"
            )
        return None


@dataclass
class OverrunMonitor:
    """Counts deadline overruns; ``sustained`` when too many fall in a sliding window."""

    window: int
    fault_count: int
    total: int = 0
    _recent: deque[bool] = field(default_factory=deque)
    _in_window: int = 0

    def record(self, overran: bool) -> bool:
        """Record one cycle; True when overruns are sustained."""
        self._recent.append(overran)
        self._in_window += overran
        if len(self._recent) > self.window:
            self._in_window -= self._recent.popleft()
        if overran:
            self.total += 1
        return self._in_window >= self.fault_count


@dataclass
class TrackingErrorMonitor:
    """The tracking-error limit, disturbance-aware: ``record(t, err)`` returns the reason
    to FAULT or None. Above ``limit_mm`` the error must fall: it faults when it has been
    above the limit for ``grace_s`` and is not below what it was ``grace_s`` ago (growing,
    or stuck), and at once above ``hard_mm``. A load step (28 mm at once, then closed at the
    correction's speed) falls all the time; a runaway grows."""

    limit_mm: float
    grace_s: float
    hard_mm: float
    _above_since: float | None = None
    _recent: deque[tuple[float, float]] = field(default_factory=deque)

    def reset(self) -> None:
        self._above_since = None
        self._recent.clear()

    def record(self, t_s: float, err_mm: float) -> str | None:
        # The hard limit is never below the plain one (a raised limit raises it too).
        hard = max(self.hard_mm, self.limit_mm)
        if err_mm > hard:
            return f"tracking error {err_mm:.2f} mm > {hard:g} mm"
        rec = self._recent
        rec.append((t_s, err_mm))
        while len(rec) > 1 and rec[1][0] <= t_s - self.grace_s:
            rec.popleft()
        if err_mm <= self.limit_mm:
            self._above_since = None
            return None
        if self._above_since is None:
            self._above_since = t_s
        if t_s - self._above_since < self.grace_s - 1e-12:
            return None
        then = rec[0][1]
        if err_mm >= then:
            return (
                f"tracking error {err_mm:.2f} mm > {self.limit_mm:g} mm and not falling "
                f"({then:.2f} mm {self.grace_s * 1e3:.0f} ms before)"
            )
        return None


@dataclass
class RunawayMonitor:
    """A runaway (a motor turning the wrong way, a slipped transmission): the tip does not
    make the motion the commands make. Each tracker frame gives the expected response
    x(t_k) (what the commands should have done to the tip) and the measurement y(t_k);
    over the last ``window_s`` the deviation Δi = Δy − Δx is compared with the commanded
    motion Δx. Runaway when, on two frames in a row, the model moved ‖Δx‖ ≥
    ``min_motion_mm``, the deviation is at least ``min_mm`` and 0.8 of it, it points
    against the motion (Δi·Δx < 0: the tip fell behind or went the other way), and it is not
    much larger than the motion (‖Δi‖ ≤ 3 ‖Δx‖; a load dropping the tip by centimetres in
    that time is a disturbance, not the commands failing)."""

    window_s: float
    min_motion_mm: float
    min_mm: float
    _frames: deque[tuple[float, Array, Array]] = field(default_factory=deque)
    _hits: int = 0

    def reset(self) -> None:
        self._frames.clear()
        self._hits = 0

    def record(self, t_s: float, x_mm: Array, y_mm: Array) -> str | None:
        if self.window_s <= 0.0:
            return None
        fr = self._frames
        fr.append((t_s, np.asarray(x_mm, dtype=float), np.asarray(y_mm, dtype=float)))
        while len(fr) > 1 and fr[1][0] <= t_s - self.window_s:
            fr.popleft()
        t0, x0, y0 = fr[0]
        if t_s - t0 < 0.5 * self.window_s:
            self._hits = 0
            return None
        dx = x_mm - x0
        di = (y_mm - y0) - dx
        nx = float(np.linalg.norm(dx))
        ni = float(np.linalg.norm(di))
        hit = (
            nx >= self.min_motion_mm
            and ni >= max(self.min_mm, 0.8 * nx)
            and float(di @ dx) < 0.0
            and ni <= 3.0 * nx
        )
        self._hits = self._hits + 1 if hit else 0
        if self._hits >= 2:
            return (
                f"runaway: the tip did not follow the commands (commanded {nx:.2f} mm, "
                f"off by {ni:.2f} mm against it over {(t_s - t0) * 1e3:.0f} ms)"
            )
        return None
