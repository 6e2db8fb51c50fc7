"""The per-cycle arithmetic of :func:`qp.build` and :func:`qp.problem.check_and_repair`, compiled.

The same formulas as the NumPy reference in :mod:`qp.problem` (``build(..., reference=True)``
and ``_worst_slack``), written as loops and compiled with numba (no fast-math). The
results agree with the reference to rounding (~1e-15 relative: NumPy's BLAS products may
fuse multiply-adds), which the tests check. Why: the reference spends ~60 µs of a 2 ms
cycle in ~25 NumPy calls on 6-vectors and a 60-row matrix, almost all of it call overhead.

Cached on disk (``cache=True``): the first process after an install compiles (~2 s).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numpy.typing import NDArray

from kinematics.compiled import F8, MATRIX, VECTOR

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

_I8 = types.int64
_IDX = types.Array(types.intp, 2, "A", readonly=True)


_BUILD_ARGS = (
    *(MATRIX, VECTOR, VECTOR, VECTOR, F8),  # J, xdot_ref, chi, chi_dot_prev, dt
    *(VECTOR, VECTOR, VECTOR, VECTOR, VECTOR),  # w, diag, smooth, pull, rest
    *(F8, VECTOR, MATRIX, _I8, _I8, _I8),  # inv_tau, ext_base, ext_A, mp, ms, mh
    *(types.boolean, VECTOR, MATRIX, _IDX, MATRIX, _I8),  # has_accel, accel_max, src_A, bounds, m
)


@njit(_BUILD_ARGS, cache=True)
def build_kernel(
    J: FloatArray,
    xdot_ref: FloatArray,
    chi: FloatArray,
    chi_dot_prev: FloatArray,
    dt: float,
    w: FloatArray,
    diag: FloatArray,
    smooth: FloatArray,
    pull: FloatArray,
    rest: FloatArray,
    inv_tau: float,
    ext_base: FloatArray,
    ext_A: FloatArray,
    mp: int,
    ms: int,
    mh: int,
    has_accel: bool,
    accel_max: FloatArray,
    src_A: FloatArray,
    bound_idx: IntArray,
    bound_inv: FloatArray,
    m: int,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, bool]:
    """P (6,6), q (6,), ext (2 mh + 2: the hard rows' lower then upper rate bounds, then
    −inf, +inf), l (m,), u (m,), anchor (6,), braking: see ``qp.build``.

    ``w`` (3,) task weights; ``diag`` (6,) the regularisers' diagonal; ``smooth`` (6,)
    μ s_i; ``pull`` (6,) c k_c c_i (zeros for none); ``rest`` χ_rest."""
    n = 6
    P = np.empty((n, n))
    q = np.empty(n)
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(3):
                acc += J[k, i] * (J[k, j] * w[k])
            P[i, j] = acc + (diag[i] if i == j else 0.0)
        acc = 0.0
        for k in range(3):
            acc += (J[k, i] * w[k]) * xdot_ref[k]
        acc += smooth[i] * chi_dot_prev[i]
        acc += pull[i] * (rest[i] - chi[i])
        q[i] = -acc

    ne = ext_base.shape[0]
    ext = np.empty(ne)
    for r in range(ne):
        acc = 0.0
        for j in range(n):
            acc += ext_A[r, j] * chi[j]
        ext[r] = ext_base[r] - acc
    for r in range(mh):
        lo = min(ext[r], 0.0)
        hi = max(ext[mh + r], 0.0)
        if r < mp:
            lo *= inv_tau
            hi *= inv_tau
        ext[r] = lo
        ext[mh + r] = hi

    anchor = np.zeros(n)
    braking = False
    if has_accel:
        acc_lo = np.empty(n)
        acc_hi = np.empty(n)
        cand = np.empty(n)
        for i in range(n):
            step = accel_max[i] * dt
            acc_lo[i] = chi_dot_prev[i] - step
            acc_hi[i] = chi_dot_prev[i] + step
            cand[i] = max(acc_lo[i], min(acc_hi[i], 0.0))
        inside = True
        for r in range(ms):
            acc = 0.0
            for j in range(n):
                acc += src_A[r, j] * cand[j]
            if not (acc <= ext[mh + r] and acc >= ext[r]):
                inside = False
                break
        if inside:
            anchor[:] = cand
        else:
            # Even the strongest braking the box allows breaks a position or velocity row:
            # those rows take priority, so braking to rest is allowed.
            braking = True
            for i in range(n):
                acc_lo[i] = min(acc_lo[i], 0.0)
                acc_hi[i] = max(acc_hi[i], 0.0)
        for i in range(n):
            ext[ms + i] = acc_lo[i]
            ext[mh + ms + i] = acc_hi[i]

    rows, width = bound_idx.shape
    bounds = np.empty(rows)
    for r in range(rows):
        best = -np.inf
        for c in range(width):
            v = ext[bound_idx[r, c]] * bound_inv[r, c]
            if v > best:
                best = v
        bounds[r] = best
    l_vec = bounds[:m].copy()
    u_vec = -bounds[m:]
    return P, q, ext, l_vec, u_vec, anchor, braking


@njit((VECTOR, VECTOR, VECTOR, MATRIX, VECTOR, VECTOR), cache=True)
def check_kernel(
    x_raw: FloatArray,
    l6: FloatArray,
    u6: FloatArray,
    hard_A: FloatArray,
    hard_lower: FloatArray,
    hard_upper: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, float]:
    """x clipped into the box, then per hard row A x, the upper slack and the signed slack
    of the nearer side (rate units), and the smallest of those (+inf without rows)."""
    n = x_raw.shape[0]
    x = np.empty(n)
    for i in range(n):
        x[i] = min(max(x_raw[i], l6[i]), u6[i])
    mh = hard_A.shape[0]
    ax = np.empty(mh)
    s_up = np.empty(mh)
    worst = np.empty(mh)
    wmin = np.inf
    for r in range(mh):
        acc = 0.0
        for j in range(n):
            acc += hard_A[r, j] * x[j]
        ax[r] = acc
        su = hard_upper[r] - acc
        s_up[r] = su
        wr = min(su, acc - hard_lower[r])
        worst[r] = wr
        if wr < wmin:
            wmin = wr
    return x, ax, s_up, worst, wmin


@njit((MATRIX, VECTOR, MATRIX, VECTOR, VECTOR), cache=True)
def free_minimiser(
    P: FloatArray, q: FloatArray, A: FloatArray, lower: FloatArray, upper: FloatArray
) -> tuple[FloatArray, bool]:
    """The unconstrained minimiser x = −P⁻¹q (Cholesky, one step of iterative refinement)
    and whether it meets every row lower ≤ A x ≤ upper exactly. When it does, it is the
    QP's solution (the problem is convex and no row is active), so a solver need not run.
    False also when P is not numerically positive definite."""
    n = P.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = P[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return np.zeros(n), False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = P[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    x = np.zeros(n)
    r = np.empty(n)
    y = np.empty(n)
    for _ in range(2):  # solve, then refine once against the residual
        for i in range(n):
            acc = -q[i]
            for j in range(n):
                acc -= P[i, j] * x[j]
            r[i] = acc
        for i in range(n):
            acc = r[i]
            for k in range(i):
                acc -= L[i, k] * y[k]
            y[i] = acc / L[i, i]
        for i in range(n - 1, -1, -1):
            acc = y[i]
            for k in range(i + 1, n):
                acc -= L[k, i] * r[k]
            r[i] = acc / L[i, i]
        for i in range(n):
            x[i] += r[i]
    for row in range(A.shape[0]):
        v = 0.0
        for j in range(n):
            v += A[row, j] * x[j]
        if not (v >= lower[row] and v <= upper[row]):
            return x, False
    return x, True


@njit((MATRIX, VECTOR, VECTOR, MATRIX, VECTOR, VECTOR, VECTOR, VECTOR, F8), cache=True)
def step_keeps_rows(
    A_pos: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    A_vel: FloatArray,
    v_lower: FloatArray,
    v_upper: FloatArray,
    chi: FloatArray,
    chi_dot: FloatArray,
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
