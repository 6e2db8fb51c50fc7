"""The manipulator's parameters: one frozen, validated object with the reference defaults.

Every length is in millimetres, every angle in radians, every speed in motor units per
second. Defaults are the reference values of ARCHITECTURE.md (an SJTU-like two-segment
arm); docs/kinematics.md tabulates them with their sources.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

_QUARTER = math.pi / 2.0


def _evenly_spaced(n: int, offset_rad: float = 0.0) -> tuple[float, ...]:
    return tuple(offset_rad + 2.0 * math.pi * i / n for i in range(n))


def _grouped(
    groups: int, per_group: int, spacing_rad: float, offset_rad: float
) -> tuple[float, ...]:
    """Rods bundled in ``groups`` groups of ``per_group`` rods, ``spacing_rad`` apart."""
    out: list[float] = []
    for g in range(groups):
        centre = offset_rad + 2.0 * math.pi * g / groups
        for k in range(per_group):
            out.append(centre + (k - (per_group - 1) / 2.0) * spacing_rad)
    return tuple(out)


# Segment-2 rods: 4 groups of 4, group centres at 45° + k·90° so they clear the segment-1
# rods (which sit at 0° + k·90° on a pitch circle only 0.2 mm smaller), 12° apart in a group
# (≈0.57 mm of arc at r = 2.7 mm for Ø0.40 mm rods).
_BETA2_DEFAULT = _grouped(4, 4, math.radians(12.0), math.pi / 4.0)


class ManipulatorParams(BaseModel):
    """Geometry, limits and motor map of a two-segment multi-backbone continuum manipulator.

    Lengths (mm): ``L1_mm``, ``L2_mm`` (central backbones of the segments), ``Ln_mm`` (rigid
    link between them), ``Lg_mm`` (from the segment-2 end ring to the tracked sphere, along
    the end tangent), ``stem_length_mm`` (the stem the actuation rods run through).

    Backbones: ``beta1_rad``/``beta2_rad`` are the division angles β_ti of every rod, on
    pitch circles ``r1_mm``/``r2_mm``; ``rod1_diameter_mm``/``rod2_diameter_mm`` and
    ``E_GPa`` (nitinol) are used by the simulator's mechanics, not by the kinematics.

    ``coupling``: segment-2 rods run through segment 1 (parallel to its central backbone, at
    radius ``r2_mm``, guided by its spacer disks), so bending segment 1 changes their path
    length too: q_2i = -r2 [θ1 cos(δ1+β) + θ2 cos(δ2+β)]. Off, eq. 7 is applied per segment.

    Limits: ``theta_max_rad`` per segment (|u_t| = θ_t ≤ θ_max), ``phi_range_rad`` and
    ``d_range_mm`` for the stem, ``stroke_max_mm`` per segment (|q_ti| ≤ limit, mm), and
    ``motor_speed_max`` per motor (rad/s for rotation, mm/s for feed and sliders);
    ``motor_accel_rated`` the acceleration each motor's drive is rated and set up for
    (rad/s², mm/s²: a drive setting the controller knows, not a fitted value), against which
    the run summary checks the commanded motor accelerations.

    Motor map: one rotation motor, one feed motor and two bending sliders per segment, each
    driving an antagonistic pair of backbones (or of backbone groups). ``motor_beta1_rad`` and
    ``motor_beta2_rad`` are the division angles of the first backbone (group centre) of each
    pair; a slider's position is that backbone's push-pull, its partner at β + π moves by the
    opposite amount.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    L1_mm: float = Field(80.0, gt=0.0)
    Ln_mm: float = Field(30.0, ge=0.0)
    L2_mm: float = Field(20.0, gt=0.0)
    Lg_mm: float = Field(15.0, ge=0.0)
    stem_length_mm: float = Field(380.0, gt=0.0)
    r1_mm: float = Field(2.5, gt=0.0)
    r2_mm: float = Field(2.7, gt=0.0)
    beta1_rad: tuple[float, ...] = _evenly_spaced(4)
    beta2_rad: tuple[float, ...] = _BETA2_DEFAULT
    n_backbones1: int = Field(4, ge=2)
    n_backbones2: int = Field(16, ge=2)
    rod1_diameter_mm: float = Field(0.95, gt=0.0)
    rod2_diameter_mm: float = Field(0.40, gt=0.0)
    E_GPa: float = Field(52.5, gt=0.0)
    theta_max_rad: tuple[float, float] = (_QUARTER, _QUARTER)
    phi_range_rad: tuple[float, float] = (-math.pi, math.pi)
    d_range_mm: tuple[float, float] = (0.0, 200.0)
    d_home_mm: float = 60.0
    stroke_max_mm: tuple[float, float] = (4.0, 5.0)
    coupling: bool = True
    motor_beta1_rad: tuple[float, float] = (0.0, _QUARTER)
    motor_beta2_rad: tuple[float, float] = (math.pi / 4.0, 3.0 * math.pi / 4.0)
    motor_speed_max: tuple[float, float, float, float, float, float] = (
        1.0,
        20.0,
        4.0,
        4.0,
        4.0,
        4.0,
    )
    motor_accel_rated: tuple[float, float, float, float, float, float] = (
        20.0,
        500.0,
        200.0,
        200.0,
        200.0,
        200.0,
    )

    @field_validator("*", mode="before")
    @classmethod
    def _finite(cls, value: Any, info: Any) -> Any:
        values = value if isinstance(value, (tuple, list)) else (value,)
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{info.field_name} must be finite, got {value!r}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> ManipulatorParams:
        if len(self.beta1_rad) != self.n_backbones1:
            raise ValueError(
                f"beta1_rad has {len(self.beta1_rad)} angles but n_backbones1 = {self.n_backbones1}"
            )
        if len(self.beta2_rad) != self.n_backbones2:
            raise ValueError(
                f"beta2_rad has {len(self.beta2_rad)} angles but n_backbones2 = {self.n_backbones2}"
            )
        for i, th in enumerate(self.theta_max_rad):
            if not 0.0 < th < math.pi:
                raise ValueError(f"theta_max_rad[{i}] must be in (0, π), got {th!r}")
        for name in ("phi_range_rad", "d_range_mm"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name} must be (low, high) with low < high, got {(lo, hi)!r}")
        lo, hi = self.d_range_mm
        if not lo <= self.d_home_mm <= hi:
            raise ValueError(
                f"d_home_mm must lie in d_range_mm {self.d_range_mm}, got {self.d_home_mm!r}"
            )
        for i, s in enumerate(self.stroke_max_mm):
            if not s > 0.0:
                raise ValueError(f"stroke_max_mm[{i}] must be > 0, got {s!r}")
        for i, v in enumerate(self.motor_speed_max):
            if not v > 0.0:
                raise ValueError(f"motor_speed_max[{i}] must be > 0, got {v!r}")
        for name in ("motor_beta1_rad", "motor_beta2_rad"):
            a, b = getattr(self, name)
            if abs(math.sin(b - a)) < 0.2:
                raise ValueError(f"{name} pairs must be far from parallel, got {(a, b)!r}")
        return self

    @property
    def n_backbones(self) -> int:
        """Total number of backbones (segment 1 first, then segment 2)."""
        return self.n_backbones1 + self.n_backbones2

    @property
    def beta1(self) -> NDArray[np.float64]:
        return np.asarray(self.beta1_rad, dtype=float)

    @property
    def beta2(self) -> NDArray[np.float64]:
        return np.asarray(self.beta2_rad, dtype=float)

    def as_dict(self) -> dict[str, Any]:
        """Plain numbers (and lists of numbers); ``theta_max_rad`` is the tighter of the two."""
        out: dict[str, Any] = {}
        for key, value in self.model_dump().items():
            out[key] = list(value) if isinstance(value, tuple) else value
        out["theta_max_rad"] = float(min(self.theta_max_rad))
        out["theta1_max_rad"] = float(self.theta_max_rad[0])
        out["theta2_max_rad"] = float(self.theta_max_rad[1])
        return out
