"""Statics of a multi-backbone continuum chain by energy minimisation.

The centreline is a chain of ``n`` constant-curvature sub-arcs (piecewise-constant
curvature, PCC). Sub-arc k has length ℓ_k and bending vector w_k = θ_k (cos δ_k, sin δ_k)
(rad); in its base frame its end is

    p(w) = ℓ [ b(s) w_x, -b(s) w_y, a(s) ],   R(w) = exp([ω]×),  ω = (w_y, w_x, 0)

with s = θ², a = sin θ / θ, b = (1 - cos θ) / θ² (the paper's eq. 1-2 for one arc, in
bending-vector form). After sub-arc k a rigid straight piece of length ``gap_k`` follows
along the local z axis (the rigid link Ln, the tip offset Lg). The point at the end of that
piece is *station* k; point loads act at stations.

Rods run parallel to the centreline at fixed offsets (r_i cos β_i, r_i sin β_i) in the
torsion-free section frame. Over sub-arc k a rod's length changes by (eq. 7 per sub-arc)

    Δℓ_ik = -r_i (w_kx cos β_i - w_ky sin β_i),

so the rods' geometric length changes are g = G w with a constant matrix G (a rod has
entries only for the sub-arcs it runs through). Each rod is an axial spring of stiffness
k_i = 1 / (L_free,i / (E A_i) + c_i) (N/mm; free length through the segments and the stem,
plus a series anchor compliance c_i): its actuation a_i (mm, pushed positive) minus its
geometric length change is its elongation. The total potential energy (N·mm) is

    U(w) = ½ (a - G w)ᵀ K_ax (a - G w) + ½ Σ_k (EI_k / ℓ_k) |w_k|² - Σ_j F_j · P_j(w)

(axial strain energy of the rods, bending energy of all rods in each sub-arc — κ = |w|/ℓ,
½ EI κ² ℓ — and the potential of point forces F_j (N) at points P_j (mm): the stations
and the sub-arc ends).
The equilibrium is its minimiser. The first two terms are quadratic with the constant
Hessian Gᵀ K_ax G + diag(EI/ℓ); the load term's gradient is analytic (below) and its
Hessian is taken by finite differences of that gradient, batched. Newton's method with a
backtracking line search converges in a few iterations from a warm start.

Gradient of F·P_j with respect to w_k (k ≤ j), with R_k⁰ the world orientation of the
sub-arc's base, R_k¹ = R_k⁰ R(w_k) that of its end, E_k its end point and J_r the right
Jacobian of SO(3):

    ∂(F·P_j)/∂w_k = (∂p/∂w)ᵀ R_k⁰ᵀ F + (∂ω/∂w)ᵀ J_r(ω_k)ᵀ R_k¹ᵀ ((P_j - E_k) × F).

All lengths are mm, forces N, moments N·mm, stiffnesses N/mm (axial) and N·mm² (EI).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, types
from numpy.typing import NDArray

Array = NDArray[np.float64]

# Below this s = θ² the closed forms divide by ~0: three series terms are exact there.
_SMALL_S = 1e-6
_EYE3 = np.eye(3)
_EYE3.flags.writeable = False


def arc_functions(s: Array) -> tuple[Array, Array, Array, Array, Array]:
    """a = sin θ/θ, b = (1 - cos θ)/θ², c = (θ - sin θ)/θ³, da/ds, db/ds of s = θ².

    Closed forms with b = 2 sin²(θ/2)/θ² (no cancellation). c, da/ds and db/ds lose
    relative digits as θ → 0, but they only enter the outputs multiplied by θ or θ², so
    the absolute error stays at rounding level; below θ = 1e-3 three series terms are used.
    """
    s = np.asarray(s, dtype=float)
    small = s < _SMALL_S
    ss = np.where(small, 1.0, s) if small.any() else s
    t = np.sqrt(ss)
    st, ct, sh = np.sin(t), np.cos(t), np.sin(0.5 * t)
    omc = 2.0 * sh * sh
    a = st / t
    b = omc / ss
    c = (t - st) / (t * ss)
    da = (t * ct - st) / (2.0 * t * ss)
    db = (t * st - 2.0 * omc) / (2.0 * ss * ss)
    if small.any():
        a = np.where(small, 1.0 - s / 6.0 + s * s / 120.0, a)
        b = np.where(small, 0.5 - s / 24.0 + s * s / 720.0, b)
        c = np.where(small, 1.0 / 6.0 - s / 120.0 + s * s / 5040.0, c)
        da = np.where(small, -1.0 / 6.0 + s / 60.0 - s * s / 1680.0, da)
        db = np.where(small, -1.0 / 24.0 + s / 360.0 - s * s / 13440.0, db)
    return a, b, c, da, db


@njit(cache=True)
def _arc_functions_scalar(s: float) -> tuple[float, float, float, float, float]:
    """:func:`arc_functions` for one s in floats (compiled, for :func:`forward_one`): the
    same operations in the same order, so the same results to the bit."""
    if s < _SMALL_S:
        return (
            1.0 - s / 6.0 + s * s / 120.0,
            0.5 - s / 24.0 + s * s / 720.0,
            1.0 / 6.0 - s / 120.0 + s * s / 5040.0,
            -1.0 / 6.0 + s / 60.0 - s * s / 1680.0,
            -1.0 / 24.0 + s / 360.0 - s * s / 13440.0,
        )
    t = math.sqrt(s)
    st, ct, sh = math.sin(t), math.cos(t), math.sin(0.5 * t)
    omc = 2.0 * sh * sh
    return (
        st / t,
        omc / s,
        (t - st) / (t * s),
        (t * ct - st) / (2.0 * t * s),
        (t * st - 2.0 * omc) / (2.0 * s * s),
    )


_ARR2 = types.Array(types.float64, 2, "A", readonly=True)
_ARR1 = types.Array(types.float64, 1, "A", readonly=True)


@njit((_ARR2, _ARR1, _ARR1), cache=True)
def forward_one(
    w: Array, ell: Array, gap: Array
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """:meth:`ElasticChain.forward` for one shape ``w`` (n, 2), compiled: R0, R1, E, P,
    dp, Jr without the batch axis. The per-arc arithmetic is :meth:`ElasticChain._local_one`'s
    and every 3×3 product is BLAS's, as NumPy's (the same bits: tests compare)."""
    n = w.shape[0]
    R = np.empty((n, 3, 3))
    Jr = np.empty((n, 3, 3))
    p = np.empty((n, 3))
    dp = np.empty((n, 3, 2))
    for k in range(n):
        wx = w[k, 0]
        wy = w[k, 1]
        el = ell[k]
        s = wx * wx + wy * wy
        a, b, c, da, db = _arc_functions_scalar(s)
        ax, ay, bxy, cxy = a * wx, a * wy, b * wx * wy, c * wx * wy
        R[k, 0, 0] = 1.0 - b * wx * wx
        R[k, 0, 1] = bxy
        R[k, 0, 2] = ax
        R[k, 1, 0] = bxy
        R[k, 1, 1] = 1.0 - b * wy * wy
        R[k, 1, 2] = -ay
        R[k, 2, 0] = -ax
        R[k, 2, 1] = ay
        R[k, 2, 2] = 1.0 - b * s
        Jr[k, 0, 0] = 1.0 - c * wx * wx
        Jr[k, 0, 1] = cxy
        Jr[k, 0, 2] = -b * wx
        Jr[k, 1, 0] = cxy
        Jr[k, 1, 1] = 1.0 - c * wy * wy
        Jr[k, 1, 2] = b * wy
        Jr[k, 2, 0] = b * wx
        Jr[k, 2, 1] = -b * wy
        Jr[k, 2, 2] = 1.0 - c * s
        lb = el * b
        p[k, 0] = lb * wx
        p[k, 1] = -lb * wy
        p[k, 2] = el * a
        l2db = 2.0 * el * db
        dp[k, 0, 0] = lb + l2db * wx * wx
        dp[k, 0, 1] = l2db * wx * wy
        dp[k, 1, 0] = -l2db * wx * wy
        dp[k, 1, 1] = -lb - l2db * wy * wy
        dp[k, 2, 0] = 2.0 * el * da * wx
        dp[k, 2, 1] = 2.0 * el * da * wy
    R0 = np.empty((n, 3, 3))
    R1 = np.empty((n, 3, 3))
    E = np.empty((n, 3))
    P = np.empty((n, 3))
    cur = np.eye(3)
    acc = np.zeros(3)
    for k in range(n):
        R0[k] = cur
        cur = cur @ R[k]
        R1[k] = cur
        rp = R0[k] @ p[k]
        for i in range(3):
            step = rp[i] + gap[k] * R1[k, i, 2]
            acc[i] = step if k == 0 else acc[i] + step
            P[k, i] = acc[i]
            E[k, i] = acc[i] - step + rp[i]
    return R0, R1, E, P, dp, Jr


# u × v componentwise: (u × v)_i = u_{i+1} v_{i+2} - u_{i+2} v_{i+1} (indices mod 3).
_NEXT1 = np.array([1, 2, 0])
_NEXT2 = np.array([2, 0, 1])


def cross3(u: Array, v: Array) -> Array:
    """u × v over the last axis (broadcast over the leading ones)."""
    u1, u2 = u.take(_NEXT1, axis=-1), u.take(_NEXT2, axis=-1)
    v1, v2 = v.take(_NEXT1, axis=-1), v.take(_NEXT2, axis=-1)
    return u1 * v2 - u2 * v1


def _matvec_t(R: Array, v: Array) -> Array:
    """Rᵀ v over leading dimensions."""
    return (v[..., None, :] @ R)[..., 0, :]


def _matvec(R: Array, v: Array) -> Array:
    return (R @ v[..., None])[..., 0]


def load_gradient_reference(fw: Forward, F: Array) -> Array:
    """:meth:`ElasticChain.load_gradient` in NumPy (the readable form, and what the compiled
    kernel is tested against): with the suffix sums F̄_k = Σ_{j≥k} (F_Ej + F_Pj) and
    Q_k = Σ_{j≥k} (P_j × F_Pj + E_j × F_Ej), the moment about E_k of every load beyond it is
    τ_k = Q_k - E_k × F̄_k, and ∂/∂w_k = (∂p/∂w)ᵀ R_k⁰ᵀ F̄_k + (∂ω/∂w)ᵀ J_rᵀ R_k¹ᵀ τ_k."""
    FE, FP = F[..., 0, :], F[..., 1, :]
    Ftot = FE + FP
    Fsum = np.add.accumulate(Ftot[:, ::-1], axis=1)[:, ::-1]
    Q = np.add.accumulate((cross3(fw.P, FP) + cross3(fw.E, FE))[:, ::-1], axis=1)[:, ::-1]
    tau = Q - cross3(fw.E, Fsum)
    f_loc = _matvec_t(fw.R0, Fsum)
    t_jr = _matvec_t(fw.Jr, _matvec_t(fw.R1, tau))
    g = (f_loc[..., None, :] @ fw.dp)[..., 0, :]
    # dω/dw maps (w_x, w_y) to (w_y, w_x, 0): its transpose swaps the first two entries.
    g[..., 0] += t_jr[..., 1]
    g[..., 1] += t_jr[..., 0]
    return g


_ARR4 = types.Array(types.float64, 4, "A", readonly=True)
_ARR3 = types.Array(types.float64, 3, "A", readonly=True)


@njit((_ARR3, _ARR3, _ARR4, _ARR4, _ARR4, _ARR4, _ARR4), cache=True)
def load_gradient_kernel(
    P: Array, E: Array, R0: Array, R1: Array, Jr: Array, dp: Array, F: Array
) -> Array:
    """:func:`load_gradient_reference` compiled, for ``F`` (B, n, 2, 3) and a forward pass
    of B shapes or of one. The same operations in the same order: the suffix sums from
    the tip, each vector-matrix product as NumPy's for these shapes, a sum over the row
    index in order (no fused multiply-add), so the same bits."""
    B = F.shape[0]
    n = F.shape[1]
    one = P.shape[0] == 1
    g = np.empty((B, n, 2))
    for b in range(B):
        fb = 0 if one else b
        s0 = s1 = s2 = q0 = q1 = q2 = 0.0
        for k in range(n - 1, -1, -1):
            fe0, fe1, fe2 = F[b, k, 0, 0], F[b, k, 0, 1], F[b, k, 0, 2]
            fp0, fp1, fp2 = F[b, k, 1, 0], F[b, k, 1, 1], F[b, k, 1, 2]
            p0, p1, p2 = P[fb, k, 0], P[fb, k, 1], P[fb, k, 2]
            e0, e1, e2 = E[fb, k, 0], E[fb, k, 1], E[fb, k, 2]
            c0 = (p1 * fp2 - p2 * fp1) + (e1 * fe2 - e2 * fe1)
            c1 = (p2 * fp0 - p0 * fp2) + (e2 * fe0 - e0 * fe2)
            c2 = (p0 * fp1 - p1 * fp0) + (e0 * fe1 - e1 * fe0)
            if k == n - 1:
                s0, s1, s2 = fe0 + fp0, fe1 + fp1, fe2 + fp2
                q0, q1, q2 = c0, c1, c2
            else:
                s0 += fe0 + fp0
                s1 += fe1 + fp1
                s2 += fe2 + fp2
                q0 += c0
                q1 += c1
                q2 += c2
            t0 = q0 - (e1 * s2 - e2 * s1)
            t1 = q1 - (e2 * s0 - e0 * s2)
            t2 = q2 - (e0 * s1 - e1 * s0)
            R = R0[fb, k]
            f0 = s0 * R[0, 0] + s1 * R[1, 0] + s2 * R[2, 0]
            f1 = s0 * R[0, 1] + s1 * R[1, 1] + s2 * R[2, 1]
            f2 = s0 * R[0, 2] + s1 * R[1, 2] + s2 * R[2, 2]
            R = R1[fb, k]
            u0 = t0 * R[0, 0] + t1 * R[1, 0] + t2 * R[2, 0]
            u1 = t0 * R[0, 1] + t1 * R[1, 1] + t2 * R[2, 1]
            u2 = t0 * R[0, 2] + t1 * R[1, 2] + t2 * R[2, 2]
            R = Jr[fb, k]
            j0 = u0 * R[0, 0] + u1 * R[1, 0] + u2 * R[2, 0]
            j1 = u0 * R[0, 1] + u1 * R[1, 1] + u2 * R[2, 1]
            D = dp[fb, k]
            g[b, k, 0] = (f0 * D[0, 0] + f1 * D[1, 0] + f2 * D[2, 0]) + j1
            g[b, k, 1] = (f0 * D[0, 1] + f1 * D[1, 1] + f2 * D[2, 1]) + j0
    return g


@dataclass(frozen=True)
class ChainSpec:
    """A PCC chain with rods. Shapes: ``n`` sub-arcs, ``m`` rods.

    ``arc_length_mm`` (n,) sub-arc lengths; ``gap_mm`` (n,) rigid straight piece after each
    sub-arc; ``arc_EI_Nmm2`` (n,) total bending stiffness of everything bending in that
    sub-arc (N·mm²); ``G`` (m, 2n) rod length change per bending-vector component (mm/rad);
    ``k_axial_N_mm`` (m,) axial stiffness of each rod (N/mm, 0 = a free rod).
    """

    arc_length_mm: Array
    gap_mm: Array
    arc_EI_Nmm2: Array
    G: Array
    k_axial_N_mm: Array

    def __post_init__(self) -> None:
        n = self.arc_length_mm.shape[0]
        for name in ("arc_length_mm", "gap_mm", "arc_EI_Nmm2"):
            v = getattr(self, name)
            if v.shape != (n,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be a finite array of shape ({n},), got {v!r}")
        if np.any(self.arc_length_mm <= 0.0):
            raise ValueError(f"arc_length_mm must be > 0, got {self.arc_length_mm!r}")
        if np.any(self.arc_EI_Nmm2 <= 0.0):
            raise ValueError(f"arc_EI_Nmm2 must be > 0, got {self.arc_EI_Nmm2!r}")
        if self.G.ndim != 2 or self.G.shape[1] != 2 * n:
            raise ValueError(f"G must have shape (m, {2 * n}), got {self.G.shape}")
        if self.k_axial_N_mm.shape != (self.G.shape[0],) or np.any(self.k_axial_N_mm < 0.0):
            raise ValueError(f"k_axial_N_mm must be >= 0 with shape ({self.G.shape[0]},)")

    @property
    def n_arcs(self) -> int:
        return int(self.arc_length_mm.shape[0])


@dataclass(frozen=True)
class Forward:
    """Forward pass (batched, leading dim B): base orientations ``R0`` (B,n,3,3), end
    orientations ``R1`` (B,n,3,3), end points ``E`` (B,n,3), stations ``P`` (B,n,3), plus the
    per-arc local quantities needed for derivatives."""

    R0: Array
    R1: Array
    E: Array
    P: Array
    dp: Array
    Jr: Array


class StaticsNotConverged(RuntimeError):
    """A statics solve that did not reach its tolerance: the plant's state would be wrong,
    so it is an error, never a silent result."""


@dataclass(frozen=True)
class StaticsResult:
    """Equilibrium bending vectors ``w`` (n,2), the Hessian ``H`` (2n,2n) there (N·mm/rad²),
    Newton ``iterations``, ``converged`` and the final gradient norm (N·mm/rad)."""

    w: Array
    H: Array
    iterations: int
    converged: bool
    grad_norm: float


class ElasticChain:
    """Energy, gradient, Hessian and the equilibrium solve for one :class:`ChainSpec`."""

    def __init__(self, spec: ChainSpec) -> None:
        self.spec = spec
        n = spec.n_arcs
        self.n = n
        self._ell = spec.arc_length_mm
        kb = spec.arc_EI_Nmm2 / spec.arc_length_mm
        self.K_bend = np.repeat(kb, 2)
        self.GtK = spec.G.T * spec.k_axial_N_mm
        self.H_quad = self.GtK @ spec.G + np.diag(self.K_bend)
        self._gap = spec.gap_mm

    # --- geometry --------------------------------------------------------------------

    def forward(self, w: Array) -> Forward:
        """Forward pass for bending vectors ``w`` of shape (B, n, 2), in the chain's base
        frame (origin at the first sub-arc's base, z along its tangent)."""
        B, n = w.shape[0], self.n
        if B == 1:
            # One shape (the plant's every anchor): compiled, the same bits (forward_one).
            R0_, R1_, E_, P_, dp_, Jr_ = forward_one(
                np.asarray(w[0], dtype=np.float64), self._ell, self._gap
            )
            return Forward(R0=R0_[None], R1=R1_[None], E=E_[None], P=P_[None], dp=dp_[None],
                           Jr=Jr_[None])  # fmt: skip
        R, Jr, p, dp = self._local_batch(w)
        R0 = np.empty((B, n, 3, 3))
        R1 = np.empty((B, n, 3, 3))
        R0[:, 0] = np.eye(3)
        for k in range(n):
            np.matmul(R0[:, k], R[:, k], out=R1[:, k])
            if k + 1 < n:
                R0[:, k + 1] = R1[:, k]
        rp = _matvec(R0, p)
        step = rp + self._gap[:, None] * R1[..., :, 2]
        # np.add.accumulate is np.cumsum without its Python-level wrapper.
        P = np.add.accumulate(step, axis=1)
        E = P - step + rp
        return Forward(R0=R0, R1=R1, E=E, P=P, dp=dp, Jr=Jr)

    def _local_batch(self, w: Array) -> tuple[Array, Array, Array, Array]:
        """Per-arc rotation R, right Jacobian J_r, end point p and ∂p/∂w (B, n, ...)."""
        B, n = w.shape[0], self.n
        wx, wy = w[..., 0], w[..., 1]
        s = wx * wx + wy * wy
        a, b, c, da, db = arc_functions(s)
        ell = self._ell
        ax, ay, bxy, cxy = a * wx, a * wy, b * wx * wy, c * wx * wy
        # R = I + a[ω]× + b[ω]×², J_r = I - b[ω]× + c[ω]×², ω = (w_y, w_x, 0), written out.
        R = np.empty((B, n, 3, 3))
        R[..., 0, 0] = 1.0 - b * wx * wx
        R[..., 0, 1] = bxy
        R[..., 0, 2] = ax
        R[..., 1, 0] = bxy
        R[..., 1, 1] = 1.0 - b * wy * wy
        R[..., 1, 2] = -ay
        R[..., 2, 0] = -ax
        R[..., 2, 1] = ay
        R[..., 2, 2] = 1.0 - b * s
        Jr = np.empty((B, n, 3, 3))
        Jr[..., 0, 0] = 1.0 - c * wx * wx
        Jr[..., 0, 1] = cxy
        Jr[..., 0, 2] = -b * wx
        Jr[..., 1, 0] = cxy
        Jr[..., 1, 1] = 1.0 - c * wy * wy
        Jr[..., 1, 2] = b * wy
        Jr[..., 2, 0] = b * wx
        Jr[..., 2, 1] = -b * wy
        Jr[..., 2, 2] = 1.0 - c * s
        lb = ell * b
        p = np.empty((B, n, 3))
        p[..., 0] = lb * wx
        p[..., 1] = -lb * wy
        p[..., 2] = ell * a
        dp = np.empty((B, n, 3, 2))
        l2db = 2.0 * ell * db
        dp[..., 0, 0] = lb + l2db * wx * wx
        dp[..., 1, 0] = -l2db * wx * wy
        dp[..., 2, 0] = 2.0 * ell * da * wx
        dp[..., 0, 1] = l2db * wx * wy
        dp[..., 1, 1] = -lb - l2db * wy * wy
        dp[..., 2, 1] = 2.0 * ell * da * wy
        return R, Jr, p, dp

    def _local_one(self, w: Array) -> tuple[Array, Array, Array, Array]:
        """:meth:`_local_batch` for B = 1 in floats (numpy calls on length-n arrays cost
        more than the arithmetic): the same elementwise operations in the same order, so
        the same results to the bit."""
        n = self.n
        Rf: list[float] = []
        Jf: list[float] = []
        pf: list[float] = []
        dpf: list[float] = []
        for (wx, wy), ell in zip(w.reshape(n, 2).tolist(), self._ell.tolist(), strict=True):
            s = wx * wx + wy * wy
            a, b, c, da, db = _arc_functions_scalar(s)
            ax, ay, bxy, cxy = a * wx, a * wy, b * wx * wy, c * wx * wy
            Rf += (1.0 - b * wx * wx, bxy, ax, bxy, 1.0 - b * wy * wy, -ay, -ax, ay, 1.0 - b * s)
            Jf += (
                1.0 - c * wx * wx,
                cxy,
                -b * wx,
                cxy,
                1.0 - c * wy * wy,
                b * wy,
                b * wx,
                -b * wy,
                1.0 - c * s,
            )
            lb = ell * b
            pf += (lb * wx, -lb * wy, ell * a)
            l2db = 2.0 * ell * db
            dpf += (
                lb + l2db * wx * wx,
                l2db * wx * wy,
                -l2db * wx * wy,
                -lb - l2db * wy * wy,
                2.0 * ell * da * wx,
                2.0 * ell * da * wy,
            )
        return (
            np.array(Rf).reshape(1, n, 3, 3),
            np.array(Jf).reshape(1, n, 3, 3),
            np.array(pf).reshape(1, n, 3),
            np.array(dpf).reshape(1, n, 3, 2),
        )

    def load_gradient(self, fw: Forward, F: Array) -> Array:
        """∂(Σ_j F_j·X_j)/∂w, shape (B, n, 2), for point forces ``F`` (B, n, 2, 3) in N:
        ``F[:, k, 0]`` acts at the end E_k of sub-arc k, ``F[:, k, 1]`` at station P_k
        (``fw`` one shape or B of them). Compiled (:func:`load_gradient_kernel`), the bits
        of :func:`load_gradient_reference` (tests/drivers/test_sim_fastpaths.py)."""
        B = max(F.shape[0], fw.P.shape[0])
        if F.shape[0] != B:
            F = np.broadcast_to(F, (B, *F.shape[1:]))
        return load_gradient_kernel(fw.P, fw.E, fw.R0, fw.R1, fw.Jr, fw.dp, F)

    def energy(self, w: Array, a: Array, F: Array) -> float:
        """U(w) in N·mm for one configuration: w (n,2), rod actuation a (m,) mm, forces F
        (n, 2, 3) N (see :meth:`load_gradient`)."""
        fw = self.forward(w[None])
        wf = w.reshape(-1)
        e = a - self.spec.G @ wf
        return float(
            0.5 * e @ (self.spec.k_axial_N_mm * e)
            + 0.5 * wf @ (self.K_bend * wf)
            - np.sum(F[:, 0] * fw.E[0])
            - np.sum(F[:, 1] * fw.P[0])
        )

    def gradient_batch(self, w: Array, a: Array, F: Array) -> Array:
        """∂U/∂w flattened, shape (B, 2n), for a batch of configurations (B, n, 2)."""
        fw = self.forward(w)
        B = w.shape[0]
        wf = w.reshape(B, -1)
        quad = wf @ self.H_quad.T - self.GtK @ a
        if not np.any(F):
            return quad
        Fb = np.broadcast_to(F, (B, self.n, 2, 3))
        return quad - self.load_gradient(fw, Fb).reshape(B, -1)

    def gradient(self, w: Array, a: Array, F: Array) -> Array:
        """∂U/∂w flattened (2n,) for one configuration."""
        return self.gradient_batch(w[None], a, F)[0]

    def hessian(self, w: Array, a: Array, F: Array, h: float = 1e-6) -> Array:
        """∂²U/∂w² (2n, 2n): exact quadratic part plus central finite differences of the
        analytic load gradient (symmetrised)."""
        if not np.any(F):
            return self.H_quad.copy()
        nn = 2 * self.n
        wf = w.reshape(-1)
        pert = np.concatenate([wf + h * np.eye(nn), wf - h * np.eye(nn)], axis=0)
        fw = self.forward(pert.reshape(2 * nn, self.n, 2))
        Fb = np.broadcast_to(F, (2 * nn, self.n, 2, 3))
        gl = self.load_gradient(fw, Fb).reshape(2 * nn, nn)
        Hl = (gl[:nn] - gl[nn:]) / (2.0 * h)
        return self.H_quad - 0.5 * (Hl + Hl.T)

    def solve(
        self,
        a: Array,
        F: Array,
        w0: Array | None = None,
        tol: float = 1e-10,
        max_iter: int = 60,
    ) -> StaticsResult:
        """Equilibrium for rod actuation ``a`` (m,) mm and point forces ``F`` (n,2,3) N.

        Newton with an energy backtracking line search; ``tol`` is on the gradient norm
        relative to the scale of the actuation and load terms (N·mm/rad).
        """
        n = self.n
        w = np.zeros((n, 2)) if w0 is None else np.array(w0, dtype=float).reshape(n, 2)
        scale = 1.0 + float(np.linalg.norm(self.GtK @ a)) + float(np.abs(F).sum()) * 100.0
        g = self.gradient(w, a, F)
        H = self.hessian(w, a, F)
        it = 0
        converged = float(np.linalg.norm(g)) <= tol * scale
        while not converged and it < max_iter:
            it += 1
            try:
                step = -np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                step = -g / np.max(np.diag(H))
            if float(step @ g) >= 0.0:
                # Past a buckling point the Hessian may be indefinite: fall back to a
                # gradient step scaled by the quadratic part.
                step = -np.linalg.solve(self.H_quad, g)
            u0 = self.energy(w, a, F)
            t = 1.0
            while t > 1e-6:
                wn = w + t * step.reshape(n, 2)
                if self.energy(wn, a, F) <= u0 + 1e-4 * t * float(step @ g) + 1e-12 * abs(u0):
                    break
                t *= 0.5
            w = wn
            g = self.gradient(w, a, F)
            converged = float(np.linalg.norm(g)) <= tol * scale
            if not converged:
                H = self.hessian(w, a, F)
        if converged and it > 0:
            H = self.hessian(w, a, F)
        return StaticsResult(
            w=w, H=H, iterations=it, converged=converged, grad_norm=float(np.linalg.norm(g))
        )

    # --- outputs ---------------------------------------------------------------------

    def stations(self, w: Array) -> Array:
        """Station points (n, 3) in the chain's base frame, mm."""
        return self.forward(w[None]).P[0]

    def station_jacobian(self, w: Array, j: int) -> Array:
        """∂P_j/∂w (3, 2n), mm/rad."""
        F = np.zeros((3, self.n, 2, 3))
        F[:, j, 1, :] = np.eye(3)
        fw = self.forward(np.broadcast_to(w, (3, self.n, 2)).copy())
        return self.load_gradient(fw, F).reshape(3, -1)

    def tip_pose(self, w: Array) -> tuple[Array, Array]:
        """Orientation (3,3) and position (3,) of the last station, chain base frame."""
        fw = self.forward(w[None])
        return fw.R1[0, -1], fw.P[0, -1]

    def centreline(self, w: Array, n_per_arc: int = 4) -> Array:
        """Points along the centreline, chain base frame: the base, ``n_per_arc`` points per
        sub-arc (a fraction σ of a sub-arc bends by σ w) and the end of every gap."""
        fw = self.forward(w[None])
        sig = np.arange(1, n_per_arc + 1) / n_per_arc
        ws = sig[None, :, None] * w[:, None, :]
        s = np.sum(ws * ws, axis=-1)
        a, b, _, _, _ = arc_functions(s)
        L = sig[None, :] * self._ell[:, None]
        loc = np.stack([L * b * ws[..., 0], -L * b * ws[..., 1], L * a], axis=-1)
        base = np.concatenate([np.zeros((1, 3)), fw.P[0, :-1]], axis=0)
        pts = base[:, None, :] + np.einsum("kij,ksj->ksi", fw.R0[0], loc)
        out = [np.zeros((1, 3))]
        for k in range(self.n):
            out.append(pts[k])
            if self._gap[k] > 0.0:
                out.append(fw.P[0, k][None])
        return np.concatenate(out, axis=0)


# The first call's one-time set-up of the BLAS it calls (service.control.kernels._warm_blas):
# at import, not in the middle of a real-time loop.
forward_one(np.zeros((1, 2)), np.ones(1), np.zeros(1))
