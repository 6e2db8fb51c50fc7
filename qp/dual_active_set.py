"""A dual active-set QP solver for the per-cycle step, compiled (numba, no fast-math).

Solves   min ½ xᵀ P x + qᵀ x   subject to   l ≤ A x ≤ u   (P positive definite, A m×n)

by the method of Goldfarb and Idnani (1983) on the least-distance form that DAQP uses too:
with the Cholesky factor P = L Lᵀ and z = Lᵀ x, the problem is

    min ½ ‖z − z₀‖²   s.t.   M z ≤ b,     z₀ = −L⁻¹ q,   rows mᵢ = sᵢ L⁻¹ aᵢ, bᵢ = sᵢ·bound

where each two-sided row gives two one-sided constraints (s = +1 upper, −1 lower; an
infinite side never becomes one). The method keeps an *S-pair*: a working set W of linearly
independent constraints and the minimiser z = z₀ − M_Wᵀ λ of the distance on M_W z = b_W
with multipliers λ ≥ 0. It starts from the unconstrained minimiser (W empty) or from a
previous cycle's working set (warm start), then repeatedly adds the most violated
constraint p: along the direction dz = −(I − Π_W) m_p (Π_W the projector onto the span of
W's normals, from a QR factorisation of M_Wᵀ) the dual step dλ = −R⁻¹ Q₁ᵀ m_p moves the
multipliers; a multiplier reaching zero drops its constraint (partial step), otherwise p
joins W when it becomes tight (full step). When no constraint is violated by more than the
tolerance, z is the solution; a p that is linearly dependent on W and has no multiplier to
release proves the problem infeasible. After a full step, when the rows of W have drifted
off their sides by more than 100·tol (a p nearly in W's span: the step is long and its
round-off moves the others), the S-pair is recomputed from W as for a warm start.

Why not DAQP itself: DAQP is the same method in C, but the Python call and its argument
conversion cost several times its arithmetic on a 6-variable problem; compiled here, the
whole solve is one call from the loop (and from a fused step). The result goes through
``qp.problem.check_and_repair`` like every backend's.

Working-set sizes are at most n (n = 6 here); the factorisation is recomputed at every
change (≈ n k² flops), which for these sizes costs less than updating it would in code.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

OK = 0
"""Solved: no constraint violated by more than the tolerance."""
INFEASIBLE = 1
"""A violated constraint depends linearly on the working set with no multiplier to release."""
ITERATION_LIMIT = 2
"""More than ``max_iter`` working-set changes."""
NOT_POSITIVE_DEFINITE = 3
"""The Cholesky factorisation of P failed."""
STATUS_NAMES = ("OK", "INFEASIBLE", "ITERATION_LIMIT", "NOT_POSITIVE_DEFINITE")

_F = types.float64
_V = types.Array(_F, 1, "A", readonly=True)
_M = types.Array(_F, 2, "A", readonly=True)
_IV = types.Array(types.int64, 1, "A", readonly=True)


@njit(cache=True)
def _qr_span(Mt: FloatArray, k: int, Q: FloatArray, R: FloatArray) -> bool:
    """Modified Gram-Schmidt (twice, for orthogonality at round-off) of the first k columns
    of Mt (n×k): Mt = Q R. False when a column is dependent on the previous ones."""
    n = Mt.shape[0]
    for j in range(k):
        for i in range(n):
            Q[i, j] = Mt[i, j]
        for c in range(k):
            R[c, j] = 0.0
        norm0 = 0.0
        for i in range(n):
            norm0 += Q[i, j] * Q[i, j]
        norm0 = math.sqrt(norm0)
        for _ in range(2):
            for c in range(j):
                d = 0.0
                for i in range(n):
                    d += Q[i, c] * Q[i, j]
                R[c, j] += d
                for i in range(n):
                    Q[i, j] -= d * Q[i, c]
        nr = 0.0
        for i in range(n):
            nr += Q[i, j] * Q[i, j]
        nr = math.sqrt(nr)
        if not nr > 1e-10 * max(norm0, 1e-300):
            return False
        R[j, j] = nr
        for i in range(n):
            Q[i, j] /= nr
    return True


@njit(cache=True)
def _row(Linv: FloatArray, A: FloatArray, r: int, s: float, out: FloatArray) -> None:
    """out = s · L⁻¹ a_r (a_r the r-th row of A)."""
    n = Linv.shape[0]
    for i in range(n):
        acc = 0.0
        for j in range(i + 1):
            acc += Linv[i, j] * A[r, j]
        out[i] = s * acc


@njit(cache=True)
def _back(R: FloatArray, k: int, rhs: FloatArray, out: FloatArray) -> None:
    """out[:k] = R[:k,:k]⁻¹ rhs[:k] (R upper triangular)."""
    for i in range(k - 1, -1, -1):
        acc = rhs[i]
        for j in range(i + 1, k):
            acc -= R[i, j] * out[j]
        out[i] = acc / R[i, i]


@njit(cache=True)
def _forward_t(R: FloatArray, k: int, rhs: FloatArray, out: FloatArray) -> None:
    """out[:k] = R[:k,:k]⁻ᵀ rhs[:k]."""
    for i in range(k):
        acc = rhs[i]
        for j in range(i):
            acc -= R[j, i] * out[j]
        out[i] = acc / R[i, i]


@njit(cache=True)
def _solve_on(
    Mt: FloatArray,
    k: int,
    Q: FloatArray,
    R: FloatArray,
    bW: FloatArray,
    codes: IntArray,
    z0: FloatArray,
    y: FloatArray,
    lam: FloatArray,
    tmp2: FloatArray,
    z: FloatArray,
) -> int:
    """The minimiser z on the sides of the working set (its first k columns of Mt, k
    bounds bW) and its multipliers λ, dropping the most negative multiplier until all are
    ≥ 0; returns the working set's new size. y = Q₁ᵀ z₀ − R⁻ᵀ b, z = z₀ − Q₁ y, λ = R⁻¹ y:
    the same S-pair as the normal equations (M Mᵀ) λ = M z₀ − b, without squaring the
    conditioning of M."""
    n = z0.shape[0]
    while k > 0:
        _qr_span(Mt, k, Q, R)
        _forward_t(R, k, bW, tmp2)
        for c in range(k):
            acc = 0.0
            for i in range(n):
                acc += Q[i, c] * z0[i]
            y[c] = acc - tmp2[c]
        _back(R, k, y, lam)
        worst = -1
        wv = 0.0
        for c in range(k):
            if lam[c] < wv:
                wv = lam[c]
                worst = c
        if worst < 0:
            break
        for c in range(worst, k - 1):
            codes[c] = codes[c + 1]
            bW[c] = bW[c + 1]
            for i in range(n):
                Mt[i, c] = Mt[i, c + 1]
        k -= 1
    for i in range(n):
        acc = z0[i]
        for c in range(k):
            acc -= Q[i, c] * y[c]
        z[i] = acc
    return k


@njit(
    types.Tuple(
        (types.Array(_F, 1, "C"), types.int64, types.int64, types.Array(types.int64, 1, "C"))
    )(_M, _V, _M, _V, _V, _IV, types.int64, _F),
    cache=True,
)
def solve_dual(
    P: FloatArray,
    q: FloatArray,
    A: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    warm: IntArray,
    max_iter: int,
    tol: float,
) -> tuple[FloatArray, int, int, IntArray]:
    """x, status (``OK`` …), the number of working-set changes, and the final working set.

    ``warm`` lists a previous working set as signed codes (row r at its upper side: r + 1,
    at its lower side: −(r + 1)); codes out of range, on an infinite side or dependent on
    earlier ones are skipped. The returned working set uses the same codes (pass it back
    next cycle). ``tol``: a constraint counts as violated when A x exceeds its side by more
    than tol·max(1 + Σⱼ|aⱼxⱼ|, |side|): relative to the size of the terms whose rounding
    decides the sign (rate units of the row)."""
    n = P.shape[0]
    m = A.shape[0]
    x = np.zeros(n)
    empty = np.zeros(0, dtype=np.int64)
    # Cholesky P = L Lᵀ and L⁻¹ (lower triangular).
    L = np.zeros((n, n))
    for j in range(n):
        s = P[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return x, NOT_POSITIVE_DEFINITE, 0, empty
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = P[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    Linv = np.zeros((n, n))
    for c in range(n):
        for i in range(c, n):
            acc = 1.0 if i == c else 0.0
            for k in range(c, i):
                acc -= L[i, k] * Linv[k, c]
            Linv[i, c] = acc / L[i, i]
    z0 = np.empty(n)
    for i in range(n):
        acc = 0.0
        for j in range(i + 1):
            acc += Linv[i, j] * q[j]
        z0[i] = -acc
    # The working set: codes, normals (columns of Mt), right-hand sides, multipliers.
    codes = np.zeros(n, dtype=np.int64)
    Mt = np.zeros((n, n))
    bW = np.zeros(n)
    lam = np.zeros(n)
    Q = np.zeros((n, n))
    R = np.zeros((n, n))
    tmp = np.zeros(n)
    tmp2 = np.zeros(n)
    mp = np.zeros(n)
    dz = np.zeros(n)
    dlam = np.zeros(n)
    z = z0.copy()
    k = 0
    # Warm start: take the previous set's independent constraints, then drop the most
    # negative multiplier until all are ≥ 0: an S-pair to start from.
    for w in range(warm.shape[0]):
        if k >= n:
            break
        code = warm[w]
        r = abs(code) - 1
        if r < 0 or r >= m:
            continue
        side = 1.0 if code > 0 else -1.0
        bound = upper[r] if code > 0 else lower[r]
        if not math.isfinite(bound):
            continue
        dup = False
        for c in range(k):
            if abs(codes[c]) == abs(code):
                dup = True
        if dup:
            continue
        _row(Linv, A, r, side, mp)
        for i in range(n):
            Mt[i, k] = mp[i]
        if not _qr_span(Mt, k + 1, Q, R):
            continue
        codes[k] = code
        bW[k] = side * bound
        k += 1
    y = np.zeros(n)
    k = _solve_on(Mt, k, Q, R, bW, codes, z0, y, lam, tmp2, z)
    iters = 0
    status = ITERATION_LIMIT
    while iters <= max_iter:
        # x = L⁻ᵀ z; the most violated constraint, relative to the size of its side.
        for i in range(n):
            acc = 0.0
            for j in range(i, n):
                acc += Linv[j, i] * z[j]
            x[i] = acc
        p = -1
        p_side = 0.0
        worst_v = 0.0
        for r in range(m):
            ax = 0.0
            mag = 1.0
            for j in range(n):
                ax += A[r, j] * x[j]
                mag += abs(A[r, j] * x[j])
            if math.isfinite(upper[r]):
                v = (ax - upper[r]) / max(mag, abs(upper[r]))
                if v > tol and v > worst_v:
                    worst_v, p, p_side = v, r, 1.0
            if math.isfinite(lower[r]):
                v = (lower[r] - ax) / max(mag, abs(lower[r]))
                if v > tol and v > worst_v:
                    worst_v, p, p_side = v, r, -1.0
        if p < 0:
            status = OK
            break
        _row(Linv, A, p, p_side, mp)
        b_p = p_side * (upper[p] if p_side > 0 else lower[p])
        t_p = 0.0
        added = False
        while not added:
            iters += 1
            if iters > max_iter:
                break
            if k > 0:
                _qr_span(Mt, k, Q, R)
            # dz = −(I − Q₁Q₁ᵀ) m_p,  dλ = −R⁻¹ Q₁ᵀ m_p
            for c in range(k):
                acc = 0.0
                for i in range(n):
                    acc += Q[i, c] * mp[i]
                tmp[c] = acc
            nz = 0.0
            for i in range(n):
                acc = mp[i]
                for c in range(k):
                    acc -= Q[i, c] * tmp[c]
                dz[i] = -acc
                nz += acc * acc
            _back(R, k, tmp, dlam)
            for c in range(k):
                dlam[c] = -dlam[c]
            # The dual step that first zeroes a multiplier.
            t1 = math.inf
            j_block = -1
            for c in range(k):
                if dlam[c] < 0.0:
                    t = lam[c] / -dlam[c]
                    if t < t1:
                        t1, j_block = t, c
            mpn = 0.0
            for i in range(n):
                mpn += mp[i] * mp[i]
            dependent = nz <= 1e-20 * max(mpn, 1e-300)
            if dependent:
                if j_block < 0:
                    return x, INFEASIBLE, iters, codes[:k].copy()
                t = t1
            else:
                viol = -b_p
                slope = 0.0
                for i in range(n):
                    viol += mp[i] * z[i]
                    slope -= mp[i] * dz[i]
                t2 = max(viol, 0.0) / slope
                t = min(t1, t2)
                for i in range(n):
                    z[i] += t * dz[i]
                if t2 <= t1:
                    added = True
            for c in range(k):
                lam[c] += t * dlam[c]
            t_p += t
            if added:
                codes[k] = int(p + 1) if p_side > 0 else -int(p + 1)
                bW[k] = b_p
                lam[k] = t_p
                for i in range(n):
                    Mt[i, k] = mp[i]
                k += 1
                # z moved by t dz, dz = −(I − Π)m_p of norm rel·‖m_p‖, and dz has a
                # round-off part in W's span of ≈ ε‖m_p‖: over the step t = viol / (rel
                # ‖m_p‖)² that moves the rows of W off their sides by ≈ ε viol / rel².
                # Negligible unless m_p is nearly in W's span (seen: rel ≈ 1e-6, rows of
                # W left 6e-8 of their terms inside, the cost 0.018 above the minimum);
                # then recompute the S-pair from W (z on W's sides, λ from them). 100·tol:
                # the rows' own rounding (bench/fused_check.py's cycles stay below it).
                drift = 0.0
                for c in range(k):
                    acc = -bW[c]
                    mag = 1.0
                    for i in range(n):
                        acc += Mt[i, c] * z[i]
                        mag += abs(Mt[i, c] * z[i])
                    tmp[c] = acc
                    drift = max(drift, abs(acc) / max(mag, abs(bW[c])))
                if drift > 100.0 * tol:
                    # The S-pair afresh from W, as for a warm start: the minimiser on W's
                    # sides and its multipliers, dropping the most negative until all ≥ 0.
                    k = _solve_on(Mt, k, Q, R, bW, codes, z0, y, lam, tmp2, z)
            else:
                for c in range(j_block, k - 1):
                    codes[c] = codes[c + 1]
                    bW[c] = bW[c + 1]
                    lam[c] = lam[c + 1]
                    for i in range(n):
                        Mt[i, c] = Mt[i, c + 1]
                k -= 1
    for i in range(n):
        acc = 0.0
        for j in range(i, n):
            acc += Linv[j, i] * z[j]
        x[i] = acc
    return x, status, iters, codes[:k].copy()
