"""Compiled (numba) fast tests of the safety layer: is a step inside every row?

Each returns only a verdict for the common case; when it says no, the caller runs its
NumPy code, which decides exactly as before. So these change speed, never a decision the
slow path would make differently by more than rounding (~1e-16 relative) at a bound.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from kinematics.compiled import F8, MATRIX, VECTOR

Array = NDArray[np.float64]


@njit((MATRIX, VECTOR, VECTOR, MATRIX, VECTOR, VECTOR, VECTOR, VECTOR, F8), cache=True)
def step_keeps_rows(
    A_pos: Array,
    lower: Array,
    upper: Array,
    A_vel: Array,
    v_lower: Array,
    v_upper: Array,
    chi: Array,
    chi_dot: Array,
    dt_s: float,
) -> bool:
    """True when y = A_pos (χ + χ̇ dt), computed as A_pos χ + (A_pos χ̇) dt, is inside
    [lower, upper] row by row and A_vel χ̇ inside [v_lower, v_upper]."""
    n = chi.shape[0]
    for r in range(A_pos.shape[0]):
        y0 = 0.0
        rate = 0.0
        for j in range(n):
            y0 += A_pos[r, j] * chi[j]
            rate += A_pos[r, j] * chi_dot[j]
        y1 = y0 + rate * dt_s
        if not (y1 <= upper[r] and y1 >= lower[r]):
            return False
    for r in range(A_vel.shape[0]):
        v = 0.0
        for j in range(n):
            v += A_vel[r, j] * chi_dot[j]
        if not (v <= v_upper[r] and v >= v_lower[r]):
            return False
    return True


@njit((MATRIX, VECTOR, VECTOR, VECTOR, F8), cache=True)
def rows_hold(A: Array, lower: Array, upper: Array, x: Array, tol: float) -> bool:
    """True when lower − tol ≤ A x ≤ upper + tol row by row."""
    for r in range(A.shape[0]):
        y = 0.0
        for j in range(x.shape[0]):
            y += A[r, j] * x[j]
        if not (y <= upper[r] + tol and y >= lower[r] - tol):
            return False
    return True
