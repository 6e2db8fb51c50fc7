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

The estimate is imperfect by design (a configuration value, typically 70-90 % of the true
play): the residual error is part of the open-loop error budget, as on the real robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

# Only the four bending sliders have backlash (the paper: "the backlashes only existed in the
# transmission for the bending motors").
BENDING_MOTORS = (2, 3, 4, 5)


@dataclass(frozen=True)
class BacklashCompensationParams:
    """``width_mm`` estimated play per bending slider (mm, 0 disables), or ``widths_mm``
    one per slider (e.g. from service.control.calibration);
    ``deadband_mm_s`` slider speed below which the direction is kept (mm/s);
    ``rate_mm_s`` the fastest the offset may change (mm/s); ``accel_mm_s2`` the largest
    acceleration of the offset (mm/s²; None: its speed may jump). ``width_mm``, ``rate_mm_s``
    and ``accel_mm_s2`` come from the scenario ([compensation]; no default here)."""

    width_mm: float
    rate_mm_s: float
    accel_mm_s2: float | None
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
    # Plain floats (six numbers each): numpy's per-element access would cost more than the
    # arithmetic of four sliders.
    _direction: list[float] = field(default_factory=lambda: [0.0] * 6)
    _offset: list[float] = field(default_factory=lambda: [0.0] * 6)
    _speed: list[float] = field(default_factory=lambda: [0.0] * 6)

    @property
    def direction(self) -> Array:
        return np.array(self._direction)

    @property
    def offset_mm(self) -> Array:
        return np.array(self._offset)

    def apply(self, motors: Array, motor_rates: Array, dt_s: float) -> Array:
        """Motor setpoints with the slewing half-play offset added on the bending sliders."""
        widths = self.params.per_slider_mm
        if max(widths) == 0.0:
            return motors
        rate = self.params.rate_mm_s
        step = rate * dt_s
        accel = self.params.accel_mm_s2
        dv = 0.0 if accel is None else accel * dt_s
        speed = self._speed
        band = self.params.deadband_mm_s
        rates = motor_rates.tolist()
        direction = self._direction
        offset = self._offset
        for k, i in enumerate(BENDING_MOTORS):
            if rates[i] > band:
                direction[i] = 1.0
            elif rates[i] < -band:
                direction[i] = -1.0
            target = 0.5 * widths[k] * direction[i]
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
        return np.asarray(motors, dtype=float) + np.array(offset)
