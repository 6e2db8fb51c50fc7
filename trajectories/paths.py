"""Geometric paths parametrised by arc length s (mm): straight lines and circular helices.

``derivatives(s)`` returns p(s) and its first three derivatives with respect to s. With a
time law s(t), the chain rule gives the Cartesian reference

    v = ṡ p',   a = s̈ p' + ṡ² p'',   j = s⃛ p' + 3 ṡ s̈ p'' + ṡ³ p''',

and since |p'| = 1 and p' ⟂ p'' for an arc-length parametrisation, |v| = |ṡ| and
|a|² = s̈² + κ² ṡ⁴ (κ = |p''| the curvature).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trajectories.errors import TrajectoryError, finite_float, finite_positive, vec3

FloatArray = NDArray[np.float64]
Derivatives = tuple[FloatArray, FloatArray, FloatArray, FloatArray]

#: Shorter straight motions than this (mm) are treated as "already there" (approach only).
MIN_LENGTH_MM = 1e-9


class Path(Protocol):
    """A curve of finite arc length ``length_mm`` with curvature ``curvature_per_mm`` (κ)
    and torsion ``torsion_per_mm`` (τ), both constant along the paths we build."""

    @property
    def length_mm(self) -> float: ...
    @property
    def curvature_per_mm(self) -> float: ...
    @property
    def torsion_per_mm(self) -> float: ...
    def derivatives(self, s_mm: ArrayLike) -> Derivatives: ...


@dataclass(frozen=True)
class LinePath:
    """p(s) = start + s u with u = (end - start) / |end - start|, 0 <= s <= |end - start|."""

    start_mm: FloatArray
    end_mm: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_mm", vec3("start_mm", self.start_mm))
        object.__setattr__(self, "end_mm", vec3("end_mm", self.end_mm))
        if not self.length_mm > MIN_LENGTH_MM:
            raise TrajectoryError(
                "end_mm",
                f"zero-length line: {self.start_mm.tolist()} -> {self.end_mm.tolist()}",
            )
        # The servo loop asks for the direction every cycle: computed once (read-only).
        u = (self.end_mm - self.start_mm) / self.length_mm
        u.setflags(write=False)
        object.__setattr__(self, "_direction", u)
        object.__setattr__(self, "_floats", (self.start_mm.tolist(), u.tolist()))

    @property
    def start_and_direction(self) -> tuple[list[float], list[float]]:
        """(start mm, unit direction) as plain floats, for sampling one point per cycle
        without array arithmetic (start + s u element by element is the same arithmetic)."""
        floats: tuple[list[float], list[float]] = object.__getattribute__(self, "_floats")
        return floats

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.end_mm - self.start_mm))

    @property
    def direction(self) -> FloatArray:
        """Unit direction u (dimensionless)."""
        u: FloatArray = object.__getattribute__(self, "_direction")
        return u

    @property
    def curvature_per_mm(self) -> float:
        return 0.0

    @property
    def torsion_per_mm(self) -> float:
        return 0.0

    def derivatives(self, s_mm: ArrayLike) -> Derivatives:
        s = np.asarray(s_mm, dtype=np.float64)[..., None]
        u = self.direction
        # At s = L return the end point exactly, so consecutive segments meet bit-for-bit.
        p = np.where(s >= self.length_mm, self.end_mm, self.start_mm + s * u)
        d1 = np.broadcast_to(u, p.shape).copy()
        zero = np.zeros_like(p)
        return p, d1, zero, zero.copy()


def _plane_basis(normal: FloatArray) -> tuple[FloatArray, FloatArray]:
    """e1, e2 with (e1, e2, n) right-handed; e1 is world x projected on the plane (or y)."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - normal * float(ref @ normal)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


@dataclass(frozen=True)
class HelixPath:
    """Circular helix about the axis through ``center_mm`` along unit ``normal``:

        p(φ) = c + R (cos φ e1 + sin φ e2) + c_p (φ - φ0)/σ n,   φ = φ0 + σ s/ℓ,

    with R = ``radius_mm``, c_p = ``pitch_mm`` / 2π (rise per radian), ℓ = sqrt(R² + c_p²)
    (arc length per radian), σ = sign(``turns``) and |turns| full turns. A circle when
    pitch_mm = 0. Curvature κ = R/ℓ², torsion τ = c_p/ℓ² (per mm).
    """

    center_mm: FloatArray
    radius_mm: float
    normal: FloatArray
    start_angle_rad: float = 0.0
    turns: float = 1.0
    pitch_mm: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_mm", vec3("center_mm", self.center_mm))
        object.__setattr__(self, "radius_mm", finite_positive("radius_mm", self.radius_mm))
        n = vec3("normal", self.normal)
        norm = float(np.linalg.norm(n))
        if norm < 1e-12:
            raise TrajectoryError("normal", f"must be a non-zero vector, got {n.tolist()}")
        object.__setattr__(self, "normal", n / norm)
        angle = finite_float("start_angle_rad", self.start_angle_rad)
        object.__setattr__(self, "start_angle_rad", angle)
        turns = finite_float("turns", self.turns)
        if turns == 0.0:
            raise TrajectoryError("turns", "must be non-zero")
        object.__setattr__(self, "turns", turns)
        object.__setattr__(self, "pitch_mm", finite_float("pitch_mm", self.pitch_mm))

    @property
    def _rise_per_rad_mm(self) -> float:
        return self.pitch_mm / (2.0 * math.pi)

    @property
    def _length_per_rad_mm(self) -> float:
        return math.hypot(self.radius_mm, self._rise_per_rad_mm)

    @property
    def length_mm(self) -> float:
        return abs(self.turns) * 2.0 * math.pi * self._length_per_rad_mm

    @property
    def curvature_per_mm(self) -> float:
        return self.radius_mm / self._length_per_rad_mm**2

    @property
    def torsion_per_mm(self) -> float:
        return abs(self._rise_per_rad_mm) / self._length_per_rad_mm**2

    def derivatives(self, s_mm: ArrayLike) -> Derivatives:
        s = np.asarray(s_mm, dtype=np.float64)[..., None]
        e1, e2 = _plane_basis(self.normal)
        n = self.normal
        sigma = 1.0 if self.turns > 0 else -1.0
        ell = self._length_per_rad_mm
        r = self.radius_mm
        psi = s / ell
        phi = self.start_angle_rad + sigma * psi
        c, sn = np.cos(phi), np.sin(phi)
        radial = c * e1 + sn * e2
        tangential = -sn * e1 + c * e2
        p = self.center_mm + r * radial + self._rise_per_rad_mm * psi * n
        d1 = (sigma * r * tangential + self._rise_per_rad_mm * n) / ell
        d2 = -r * radial / ell**2
        d3 = -sigma * r * tangential / ell**3
        return p, d1, d2, d3
