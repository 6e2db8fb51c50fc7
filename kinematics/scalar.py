"""The single-configuration fast path of the forward kinematics and its Jacobian.

Same mathematics as :mod:`kinematics.arc` and :mod:`kinematics.forward` (see there), in
plain Python floats: the servo loop evaluates one configuration per cycle, where numpy's
per-call overhead on 3×3 arrays would dominate (measured: ~10× slower). Tests check both
paths against finite differences and against each other.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from kinematics.arc import _A, _B, _C, _DA, _DB, SERIES_THETA

Array = NDArray[np.float64]
Vec = tuple[float, float, float]
Mat = tuple[Vec, Vec, Vec]

_SW = SERIES_THETA**2
_CA, _CB, _CC, _CDA, _CDB = (list(map(float, c)) for c in (_A, _B, _C, _DA, _DB))


def _horner(coeffs: list[float], s: float) -> float:
    acc = 0.0
    for c in coeffs:
        acc = acc * s + c
    return acc


def arc_scalars(s: float) -> tuple[float, float, float, float, float]:
    """a, b, c, da/ds, db/ds at s = θ² (see kinematics.arc)."""
    if s < _SW:
        return (
            _horner(_CA, s),
            _horner(_CB, s),
            _horner(_CC, s),
            _horner(_CDA, s),
            _horner(_CDB, s),
        )
    t = math.sqrt(s)
    st, ct = math.sin(t), math.cos(t)
    return (
        st / t,
        (1.0 - ct) / s,
        (t - st) / (s * t),
        (t * ct - st) / (2.0 * s * t),
        (t * st - 2.0 * (1.0 - ct)) / (2.0 * s * s),
    )


def _mv(A: Mat, v: Vec) -> Vec:
    return (
        A[0][0] * v[0] + A[0][1] * v[1] + A[0][2] * v[2],
        A[1][0] * v[0] + A[1][1] * v[1] + A[1][2] * v[2],
        A[2][0] * v[0] + A[2][1] * v[1] + A[2][2] * v[2],
    )


def _arc(length: float, ux: float, uy: float) -> tuple[Vec, Mat, list[Vec], Mat]:
    """p, R, the two columns of ∂p/∂u, and J_r(w) with its columns in u order (3×2 used)."""
    s = ux * ux + uy * uy
    a, b, c, da, db = arc_scalars(s)
    wx, wy = uy, ux  # w = (u_y, u_x, 0)
    R: Mat = (
        (1.0 + b * (wx * wx - s), b * wx * wy, a * wy),
        (b * wx * wy, 1.0 + b * (wy * wy - s), -a * wx),
        (-a * wy, a * wx, 1.0 - b * s),
    )
    # J_r · ∂w/∂u: column for u_x is J_r[:, 1], for u_y is J_r[:, 0].
    JrW: Mat = (
        (c * wx * wy, 1.0 + c * (wx * wx - s), 0.0),
        (1.0 + c * (wy * wy - s), c * wx * wy, 0.0),
        (-b * wx, b * wy, 0.0),
    )
    p: Vec = (length * b * ux, -length * b * uy, length * a)
    dpx: Vec = (
        length * (b + 2.0 * ux * db * ux),
        -length * 2.0 * ux * db * uy,
        length * 2.0 * ux * da,
    )
    dpy: Vec = (
        length * 2.0 * uy * db * ux,
        length * (-b - 2.0 * uy * db * uy),
        length * 2.0 * uy * da,
    )
    return p, R, [dpx, dpy], JrW


def _arc_columns(dp: list[Vec], R: Mat, v: Vec, JrW: Mat) -> list[Vec]:
    """∂(p + R v)/∂u = ∂p/∂u − R [v]× J_r ∂w/∂u, as two columns.

    [v]× J_r is formed column by column as v × (column) (J_r ∂w/∂u has two nonzero
    columns): the same products and sums as the full 3×3 products with their zero terms
    dropped, so the result is the same to the last bit, at a third of the operations."""
    v0, v1, v2 = v
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    out: list[Vec] = []
    for k in (0, 1):
        j0, j1, j2 = JrW[0][k], JrW[1][k], JrW[2][k]
        n0 = v1 * j2 - v2 * j1
        n1 = v2 * j0 - v0 * j2
        n2 = v0 * j1 - v1 * j0
        d = dp[k]
        out.append(
            (
                d[0] - (r00 * n0 + r01 * n1 + r02 * n2),
                d[1] - (r10 * n0 + r11 * n1 + r12 * n2),
                d[2] - (r20 * n0 + r21 * n1 + r22 * n2),
            )
        )
    return out


def tip_and_jacobian(
    L1: float, Ln: float, L2: float, Lg: float, chi: Array, jacobian: bool = True
) -> tuple[Array, Array | None]:
    """Tip position (mm) and, if asked, ∂p/∂χ (3×6) for one configuration."""
    phi, d, u1x, u1y, u2x, u2y = np.asarray(chi, dtype=float).tolist()
    p1, R1, dp1, JrW1 = _arc(L1, u1x, u1y)
    p2, R2, dp2, JrW2 = _arc(L2, u2x, u2y)
    v1: Vec = (p2[0] + Lg * R2[0][2], p2[1] + Lg * R2[1][2], p2[2] + Lg * R2[2][2] + Ln)
    r1v1 = _mv(R1, v1)
    pre: Vec = (p1[0] + r1v1[0], p1[1] + r1v1[1], p1[2] + r1v1[2] + d)
    cf, sf = math.cos(phi), math.sin(phi)
    p = (cf * pre[0] - sf * pre[1], sf * pre[0] + cf * pre[1], pre[2])
    if not jacobian:
        return np.array(p), None
    c1 = _arc_columns(dp1, R1, v1, JrW1)
    c2 = _arc_columns(dp2, R2, (0.0, 0.0, Lg), JrW2)
    # Rz = rot_z(φ) has four nonzero entries off its unit row: its products are written out
    # (the zero terms of the full products dropped, the same result).
    (a00, a01, a02), (a10, a11, a12), row2 = R1
    RzR1: Mat = (
        (cf * a00 - sf * a10, cf * a01 - sf * a11, cf * a02 - sf * a12),
        (sf * a00 + cf * a10, sf * a01 + cf * a11, sf * a02 + cf * a12),
        row2,
    )
    cols = [(-p[1], p[0], 0.0), (0.0, 0.0, 1.0)]
    cols += [(cf * c[0] - sf * c[1], sf * c[0] + cf * c[1], c[2]) for c in c1]
    cols += [_mv(RzR1, c) for c in c2]
    return np.array(p), np.array(cols).T
