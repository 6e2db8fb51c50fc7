"""Open-loop backlash compensation (the paper's "motion calibration").

Each bending slider drives its backbones through a transmission with play of (true) width
w. A calibrated open-loop controller adds half of its *estimated* play w_est in the current
direction of motion, with a small deadband so that noise does not flip the direction:

    m_cmd = m + o,   o → s · w_est / 2 at no more than ``rate_mm_s``,
    s ← +1 if ṁ > band, −1 if ṁ < −band, else unchanged

The offset o slews at a bounded rate instead of jumping, so a direction change cannot
exceed a motor's speed limit: the loop reserves ``rate_mm_s`` of each slider's speed for it.
At a bounded rate alone its speed still jumps (0 → ±rate, ±rate → ∓rate in one cycle: at
2 mm/s and 2 ms, 1000-2000 mm/s², ten times a slider's rated 200 mm/s²). With
``accel_mm_s2`` set, the offset's speed v moves at most a·dt per cycle toward the fastest
speed that can still stop at the target, v* = sign(e)·min(rate, ≈√(2 a |e|)), e = target − o
(the discrete form: what n cycles of braking by a·dt cover): a trapezoidal (or triangular)
move of the offset, its acceleration within a on every cycle, arrival included.

Which flank the carriage rests on (the scenario's ``law``): "motion" takes the direction of
motion, as above (a play the motor drags: right for a free transmission). "force" follows the net
rod force on the slider, from the nominal model: F̂ = −S m + F_g (S the sliders' stiffness
with the arm relaxing, N/mm; F_g what gravity adds for the assumed load, N;
drivers.sim.ActuationCompensation). A transmission preloaded by the arm's elasticity is a
dead zone: the carriage sits where the rods put it within the play, c − m =
clip(F̂/S_jj, −w/2, w/2) (F̂ > 0 pushes it toward +), so it rests on the flank the rods
pull it to through a motor reversal and crosses the play, over a force range of S_jj w,
where the force changes sign. The measured hysteresis is the play plus the rods' channel
friction, and friction does follow the motion: a share φ of the width follows the
force, the rest the motion,

    o → φ clip(−F̂/S_jj, −w/2, w/2) + (1 − φ) s w/2.

The estimate is imperfect by design (a configuration value, typically 70-90 % of the true
play): the residual error is part of the open-loop error budget, as on the real robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from service.control import kernels

Array = NDArray[np.float64]

# Only the four bending sliders have backlash (the paper: "the backlashes only existed in the
# transmission for the bending motors").
BENDING_MOTORS = (2, 3, 4, 5)


@dataclass(frozen=True)
class ForceFlank:
    """The law "force" (the module docstring): ``stiffness_N_mm`` S (4×4, N/mm, the sliders'
    stiffness with the arm relaxing), ``gravity_force_N`` F_g (4, N, the nominal weight on
    each slider), ``share`` φ (0-1) of the width that follows the force."""

    stiffness_N_mm: tuple[tuple[float, float, float, float], ...]
    gravity_force_N: tuple[float, float, float, float]
    share: float

    def __post_init__(self) -> None:
        S = np.asarray(self.stiffness_N_mm, dtype=float)
        if S.shape != (4, 4) or not np.all(np.isfinite(S)) or np.any(np.diag(S) <= 0.0):
            raise ValueError(
                "backlash.force.stiffness_N_mm must be a finite 4×4 matrix (N/mm) with a "
                f"positive diagonal, got {self.stiffness_N_mm!r}"
            )
        if len(self.gravity_force_N) != 4 or not all(
            math.isfinite(f) for f in self.gravity_force_N
        ):
            raise ValueError(
                "backlash.force.gravity_force_N must be 4 finite forces (N), got "
                f"{self.gravity_force_N!r}"
            )
        if not (math.isfinite(self.share) and 0.0 <= self.share <= 1.0):
            raise ValueError(f"backlash.force.share must be in [0, 1], got {self.share!r}")


@dataclass(frozen=True)
class BacklashCompensationParams:
    """``width_mm`` estimated play per bending slider (mm, 0 disables), or ``widths_mm``
    one per slider (e.g. from service.control.calibration);
    ``deadband_mm_s`` slider speed below which the direction is kept (mm/s);
    ``rate_mm_s`` the fastest the offset may change (mm/s); ``accel_mm_s2`` the largest
    acceleration of the offset (mm/s²; None: its speed may jump); ``force`` the law "force"
    (:class:`ForceFlank`; None: the law "motion"). ``width_mm``, ``rate_mm_s``,
    ``accel_mm_s2`` and ``force`` come from the scenario ([compensation]; no default
    here)."""

    width_mm: float
    rate_mm_s: float
    accel_mm_s2: float | None
    force: ForceFlank | None
    deadband_mm_s: float = 0.02
    widths_mm: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.width_mm) and self.width_mm >= 0.0):
            raise ValueError(f"backlash.width_mm must be finite and >= 0, got {self.width_mm!r}")
        if not (math.isfinite(self.deadband_mm_s) and self.deadband_mm_s >= 0.0):
            raise ValueError(
                f"backlash.deadband_mm_s must be finite and >= 0, got {self.deadband_mm_s!r}"
            )
        if not (math.isfinite(self.rate_mm_s) and self.rate_mm_s > 0.0):
            raise ValueError(f"backlash.rate_mm_s must be finite and > 0, got {self.rate_mm_s!r}")
        if self.accel_mm_s2 is not None and not (
            math.isfinite(self.accel_mm_s2) and self.accel_mm_s2 > 0.0
        ):
            raise ValueError(
                f"backlash.accel_mm_s2 must be finite and > 0, got {self.accel_mm_s2!r}"
            )
        if self.widths_mm is not None and (
            len(self.widths_mm) != 4
            or not all(math.isfinite(w) and 0.0 <= w <= 5.0 for w in self.widths_mm)
        ):
            raise ValueError(
                f"backlash.widths_mm must be 4 finite values in [0, 5] mm, got {self.widths_mm!r}"
            )

    @property
    def per_slider_mm(self) -> tuple[float, float, float, float]:
        """The play estimate of each bending slider (``widths_mm`` if given)."""
        if self.widths_mm is not None:
            return self.widths_mm
        return (self.width_mm,) * 4

    @property
    def reserved_speed_mm_s(self) -> float:
        """Slider speed the loop must keep free for the offset (0 when disabled)."""
        return self.rate_mm_s if max(self.per_slider_mm) > 0.0 else 0.0


@dataclass
class BacklashCompensator:
    """The per-slider state: ``direction`` (±1, 0 before the first motion) and
    ``offset_mm`` (mm), both (6,) in motor order (zero on the feed and rotation motors)."""

    params: BacklashCompensationParams
    # float64 (6,) arrays, updated in place by the compiled kernel (service.control.kernels).
    _direction: Array = field(default_factory=lambda: np.zeros(6))
    _offset: Array = field(default_factory=lambda: np.zeros(6))
    _speed: Array = field(default_factory=lambda: np.zeros(6))

    @property
    def direction(self) -> Array:
        return self._direction.copy()

    @property
    def offset_mm(self) -> Array:
        return self._offset.copy()

    def __post_init__(self) -> None:
        # The force law's flank position −F̂_j/S_jj = Σ_k (S_jk/S_jj) m_k − g_j/S_jj, as an
        # affine map on plain floats (a 4×4 numpy product would cost more than it).
        f = self.params.force
        self._flank_rows: list[tuple[float, float, float, float, float]] = []
        self._share = 0.0 if f is None else f.share
        if f is not None:
            for j, row in enumerate(f.stiffness_N_mm):
                d = float(row[j])
                a0, a1, a2, a3 = (float(x) / d for x in row)
                self._flank_rows.append((a0, a1, a2, a3, float(f.gravity_force_N[j]) / d))
        # The kernel's constant arguments.
        self._widths = np.array(self.params.per_slider_mm, dtype=float)
        self._off = float(np.max(self._widths)) == 0.0
        self._flank_flat = np.array(self._flank_rows, dtype=float).ravel()
        accel = self.params.accel_mm_s2
        self._accel = math.nan if accel is None else float(accel)

    def flank_mm(self, motors: Array) -> list[float] | None:
        """Where the nominal rod force puts each bending slider's carriage relative to its
        motor before the play's clip, −F̂/S_jj (mm, 4), or None (law "motion")."""
        if not self._flank_rows:
            return None
        m = motors.tolist()
        m2, m3, m4, m5 = m[2], m[3], m[4], m[5]
        return [a0 * m2 + a1 * m3 + a2 * m4 + a3 * m5 - b for a0, a1, a2, a3, b in self._flank_rows]

    def apply(self, motors: Array, motor_rates: Array, dt_s: float) -> Array:
        """Motor setpoints with the slewing half-play offset added on the bending sliders
        (float64 (6,) arrays; compiled: ``kernels.backlash_apply``, the arithmetic of
        :meth:`apply_reference`)."""
        if self._off:
            return motors
        p = self.params
        out: Array = kernels.backlash_apply(
            motors,
            motor_rates,
            dt_s,
            self._direction,
            self._offset,
            self._speed,
            self._widths,
            p.rate_mm_s,
            self._accel,
            p.deadband_mm_s,
            self._share,
            self._flank_flat,
        )
        return out

    def apply_reference(self, motors: Array, motor_rates: Array, dt_s: float) -> Array:
        """:meth:`apply` in plain Python (the readable reference the kernel is tested
        against)."""
        widths = self.params.per_slider_mm
        if max(widths) == 0.0:
            return motors
        rate = self.params.rate_mm_s
        step = rate * dt_s
        accel = self.params.accel_mm_s2
        dv = 0.0 if accel is None else accel * dt_s
        speed = self._speed.tolist()
        band = self.params.deadband_mm_s
        rates = motor_rates.tolist()
        direction = self._direction.tolist()
        offset = self._offset.tolist()
        flank = self.flank_mm(motors)
        share = self._share
        for k, i in enumerate(BENDING_MOTORS):
            if rates[i] > band:
                direction[i] = 1.0
            elif rates[i] < -band:
                direction[i] = -1.0
            half = 0.5 * widths[k]
            if flank is None:
                target = half * direction[i]
            else:
                sit = min(max(flank[k], -half), half)
                target = share * sit + (1.0 - share) * half * direction[i]
            if accel is None:
                offset[i] += min(max(target - offset[i], -step), step)
                continue
            e = target - offset[i]
            # The fastest speed n·dv from which n cycles of −dv stop within |e|
            # (dv·dt·n(n+1)/2 = |e|): the discrete form of √(2 a |e|).
            n = 0.5 * (math.sqrt(1.0 + 8.0 * abs(e) / (dv * dt_s)) - 1.0)
            v_stop = min(rate, n * dv)
            v_want = v_stop if e > 0.0 else -v_stop
            v_arrive = e / dt_s
            if abs(v_arrive - speed[i]) <= dv and abs(v_arrive) <= dv:
                # The target is one cycle's reach away at a speed that can stop next cycle.
                offset[i], speed[i] = target, 0.0
                continue
            v = speed[i] + min(max(v_want - speed[i], -dv), dv)
            offset[i] += v * dt_s
            speed[i] = v
        self._direction[:], self._offset[:], self._speed[:] = direction, offset, speed
        return np.asarray(motors, dtype=float) + np.array(offset)
