"""Compiled (numba) fast tests of the safety layer: is a step inside every row?

Each returns only a verdict for the common case; when it says no, the caller runs its
NumPy code, which decides exactly as before. So these change speed, never a decision the
slow path would make differently by more than rounding (~1e-16 relative) at a bound.
``step_keeps_rows`` lives in :mod:`qp.compiled` (the fused control step runs it as the
governor's verdict inside its one call; qp may not import service) and is re-exported here.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from kinematics.compiled import F8, MATRIX, VECTOR
from qp.compiled import step_keeps_rows

__all__ = ["rows_hold", "step_keeps_rows"]

Array = NDArray[np.float64]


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
