"""Position limits as linear rows on χ: lower ≤ A χ ≤ upper.

Everything the manipulator may not leave is linear in χ:

* ``phi``, ``d``: boxes on the stem rotation and feed;
* ``seg{t}_bend_{k}``: |u_t| ≤ θ_max as the inscribed regular n-gon
  n_k · u_t ≤ θ_max cos(π/n) with n_k = (cos 2πk/n, sin 2πk/n) (inscribed: every
  point of the polygon satisfies θ_t ≤ θ_max, the bound is conservative by at most
  1 - cos(π/n), 1.9 % for n = 16);
* ``stroke_{i}``: |q_i| ≤ stroke_max of its segment, q = A χ (eq. 7 with coupling).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.actuation import actuation_matrix, motor_matrix
from kinematics.params import ManipulatorParams

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LinearRows:
    """Named linear rows ``lower ≤ A x ≤ upper`` (bounds may be ±inf)."""

    names: tuple[str, ...]
    A: Array
    lower: Array
    upper: Array

    def __post_init__(self) -> None:
        m = len(self.names)
        if self.A.shape != (m, 6) or self.lower.shape != (m,) or self.upper.shape != (m,):
            raise ValueError(
                f"LinearRows shapes disagree: {m} names, A {self.A.shape}, "
                f"lower {self.lower.shape}, upper {self.upper.shape}"
            )

    def residual(self, x: Array) -> Array:
        """Per-row violation (≥ 0; 0 when the row holds) at x."""
        y = self.A @ np.asarray(x, dtype=float)
        return np.maximum(np.maximum(self.lower - y, y - self.upper), 0.0)


def limit_rows(params: ManipulatorParams, n_sides: int = 16) -> LinearRows:
    """All position limits on χ (see the module docstring)."""
    if n_sides < 4:
        raise ValueError(f"n_sides must be >= 4, got {n_sides}")
    names: list[str] = ["phi", "d"]
    rows: list[Array] = [np.eye(6)[0], np.eye(6)[1]]
    lo: list[float] = [params.phi_range_rad[0], params.d_range_mm[0]]
    hi: list[float] = [params.phi_range_rad[1], params.d_range_mm[1]]
    for t in (0, 1):
        bound = params.theta_max_rad[t] * math.cos(math.pi / n_sides)
        for k in range(n_sides):
            a = 2.0 * math.pi * k / n_sides
            row = np.zeros(6)
            row[2 + 2 * t] = math.cos(a)
            row[3 + 2 * t] = math.sin(a)
            names.append(f"seg{t + 1}_bend_{k}")
            rows.append(row)
            lo.append(-math.inf)
            hi.append(bound)
    A = actuation_matrix(params)
    for i in range(params.n_backbones):
        s = params.stroke_max_mm[0 if i < params.n_backbones1 else 1]
        names.append(f"stroke_{i}")
        rows.append(A[i])
        lo.append(-s)
        hi.append(s)
    return LinearRows(tuple(names), np.array(rows), np.array(lo), np.array(hi))


def motor_speed_rows(params: ManipulatorParams) -> LinearRows:
    """Motor speed limits as rows on χ̇: |M χ̇| ≤ motor_speed_max (rad/s, mm/s)."""
    M = motor_matrix(params)
    v = np.asarray(params.motor_speed_max, dtype=float)
    names = (
        "speed_rotation",
        "speed_feed",
        "speed_seg1_a",
        "speed_seg1_b",
        "speed_seg2_a",
        "speed_seg2_b",
    )
    return LinearRows(names, M, -v, v)


def chi_accel_box(params: ManipulatorParams, motor_budget: ArrayLike) -> NDArray[np.float64]:
    """A box on χ̈ (6,) (rad/s² and mm/s², χ's units per s²) inside which every motor's
    acceleration |M χ̈|_k stays within ``motor_budget``_k (rad/s², mm/s²).

    Each motor's budget is split over the coordinates it moves in proportion to their
    weight |M_kj|: b_j = min over the motors k that coordinate j moves of
    budget_k / Σ_j' |M_kj'|, so Σ_j |M_kj| b_j ≤ budget_k for every k. Conservative where
    a motor moves several coordinates (a segment-2 slider moves all four bending
    coordinates: b = budget / (4 · 1.909 mm/rad)), exact where it moves one."""
    M = np.abs(motor_matrix(params))
    budget = np.asarray(motor_budget, dtype=float)
    if budget.shape != (M.shape[0],) or not (np.isfinite(budget).all() and (budget > 0).all()):
        raise ValueError(f"motor_budget must be {M.shape[0]} finite values > 0, got {budget!r}")
    per_unit = budget / M.sum(axis=1)  # (motors,)
    box = np.full(M.shape[1], np.inf)
    for j in range(M.shape[1]):
        moved = M[:, j] > 0.0
        box[j] = per_unit[moved].min()
    return box
