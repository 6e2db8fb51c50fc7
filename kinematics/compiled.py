"""The single-configuration forward kinematics and Jacobian, compiled (numba).

The same mathematics, operations and order of operations as the plain-float reference in
:mod:`kinematics.scalar` (which documents it); compiled without fast-math, so every
product and sum is the same IEEE operation and the results agree to the last bit (tests
compare the two). Why compiled: the servo loop evaluates one configuration every 2 ms,
and in Python the ~400 float operations cost ~25 µs; compiled they cost ~1 µs plus the call.

Compiled functions are cached on disk (``cache=True``): the first process after an install
compiles them (about a second), later ones load them; either happens at import.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numpy.typing import NDArray

from kinematics.arc import SERIES_THETA
from kinematics.scalar import _CA, _CB, _CC, _CDA, _CDB

Array = NDArray[np.float64]

_SW = SERIES_THETA**2
# Highest-first series coefficients of a, b, c, da/ds, db/ds (kinematics.arc), one per row;
# the derivative series have one term fewer (their first column is unused padding).
_N = len(_CA)
_COEFFS = np.zeros((5, _N))
_COEFFS[0], _COEFFS[1], _COEFFS[2] = _CA, _CB, _CC
_COEFFS[3, 1:], _COEFFS[4, 1:] = _CDA, _CDB
_COEFFS.setflags(write=False)
#: The series coefficients :func:`tip_and_jacobian_kernel` takes (read-only).
SERIES_COEFFS = _COEFFS

# Argument types of every compiled entry point of the project (qp and service use these
# too), given explicitly: each compiles once, at import (or loads from the disk cache), and
# accepts read-only or writable, C- or F-ordered float64 arrays alike, so nothing compiles
# again in the middle of a run.
F8 = types.float64
VECTOR = types.Array(types.float64, 1, "A", readonly=True)
MATRIX = types.Array(types.float64, 2, "A", readonly=True)


@njit(cache=True)
def _horner(coeffs: Array, start: int, s: float) -> float:
    acc = 0.0
    for i in range(start, coeffs.shape[0]):
        acc = acc * s + coeffs[i]
    return acc


@njit(cache=True)
def _arc(length: float, ux: float, uy: float, coeffs: Array, out: Array) -> None:
    """Fill ``out`` (25,): p (3), R (9, row-major), ∂p/∂u_x (3), ∂p/∂u_y (3), the first two
    columns of J_r ∂w/∂u (rows 0-2 of column 0, then of column 1: 6), and a (1)."""
    s = ux * ux + uy * uy
    if s < _SW:
        a = _horner(coeffs[0], 0, s)
        b = _horner(coeffs[1], 0, s)
        c = _horner(coeffs[2], 0, s)
        da = _horner(coeffs[3], 1, s)
        db = _horner(coeffs[4], 1, s)
    else:
        t = math.sqrt(s)
        st = math.sin(t)
        ct = math.cos(t)
        a = st / t
        b = (1.0 - ct) / s
        c = (t - st) / (s * t)
        da = (t * ct - st) / (2.0 * s * t)
        db = (t * st - 2.0 * (1.0 - ct)) / (2.0 * s * s)
    wx = uy
    wy = ux
    out[0] = length * b * ux
    out[1] = -length * b * uy
    out[2] = length * a
    out[3] = 1.0 + b * (wx * wx - s)
    out[4] = b * wx * wy
    out[5] = a * wy
    out[6] = b * wx * wy
    out[7] = 1.0 + b * (wy * wy - s)
    out[8] = -a * wx
    out[9] = -a * wy
    out[10] = a * wx
    out[11] = 1.0 - b * s
    out[12] = length * (b + 2.0 * ux * db * ux)
    out[13] = -length * 2.0 * ux * db * uy
    out[14] = length * 2.0 * ux * da
    out[15] = length * 2.0 * uy * db * ux
    out[16] = length * (-b - 2.0 * uy * db * uy)
    out[17] = length * 2.0 * uy * da
    # J_r ∂w/∂u, column for u_x then for u_y (the reference's JrW[:, 0] and JrW[:, 1]).
    out[18] = c * wx * wy
    out[19] = 1.0 + c * (wy * wy - s)
    out[20] = -b * wx
    out[21] = 1.0 + c * (wx * wx - s)
    out[22] = c * wx * wy
    out[23] = b * wy
    out[24] = a


@njit(cache=True)
def _columns(arc: Array, v0: float, v1: float, v2: float, cols: Array) -> None:
    """∂(p + R v)/∂u as two columns into ``cols`` (2, 3) (the reference's _arc_columns)."""
    for k in range(2):
        j0 = arc[18 + 3 * k]
        j1 = arc[19 + 3 * k]
        j2 = arc[20 + 3 * k]
        n0 = v1 * j2 - v2 * j1
        n1 = v2 * j0 - v0 * j2
        n2 = v0 * j1 - v1 * j0
        for i in range(3):
            r0 = arc[3 + 3 * i]
            r1 = arc[4 + 3 * i]
            r2 = arc[5 + 3 * i]
            cols[k, i] = arc[12 + 3 * k + i] - (r0 * n0 + r1 * n1 + r2 * n2)


@njit((F8, F8, F8, F8, VECTOR, types.boolean, MATRIX), cache=True)
def tip_and_jacobian_kernel(
    L1: float, Ln: float, L2: float, Lg: float, chi: Array, jacobian: bool, coeffs: Array
) -> tuple[Array, Array]:
    """Tip (3,) and, if ``jacobian``, ∂p/∂χ (3, 6) (zeros otherwise)."""
    phi = chi[0]
    d = chi[1]
    a1 = np.empty(25)
    a2 = np.empty(25)
    _arc(L1, chi[2], chi[3], coeffs, a1)
    _arc(L2, chi[4], chi[5], coeffs, a2)
    # v1 = p2 + Lg R2[:, 2] + Ln ẑ
    v0 = a2[0] + Lg * a2[5]
    v1 = a2[1] + Lg * a2[8]
    v2 = a2[2] + Lg * a2[11] + Ln
    r0 = a1[3] * v0 + a1[4] * v1 + a1[5] * v2
    r1 = a1[6] * v0 + a1[7] * v1 + a1[8] * v2
    r2 = a1[9] * v0 + a1[10] * v1 + a1[11] * v2
    pre0 = a1[0] + r0
    pre1 = a1[1] + r1
    pre2 = a1[2] + r2 + d
    cf = math.cos(phi)
    sf = math.sin(phi)
    p = np.empty(3)
    p[0] = cf * pre0 - sf * pre1
    p[1] = sf * pre0 + cf * pre1
    p[2] = pre2
    # Built as its transpose and returned as a view, so that J has the memory layout of the
    # reference's (np.array(columns).T): numpy's products with it then round alike.
    Jt = np.zeros((6, 3))
    J = Jt.T
    if not jacobian:
        return p, J
    c1 = np.empty((2, 3))
    c2 = np.empty((2, 3))
    _columns(a1, v0, v1, v2, c1)
    _columns(a2, 0.0, 0.0, Lg, c2)
    J[0, 0] = -p[1]
    J[1, 0] = p[0]
    J[2, 1] = 1.0
    for k in range(2):
        J[0, 2 + k] = cf * c1[k, 0] - sf * c1[k, 1]
        J[1, 2 + k] = sf * c1[k, 0] + cf * c1[k, 1]
        J[2, 2 + k] = c1[k, 2]
    # Rz R1 with the zero terms of the full product dropped (as the reference).
    m = np.empty((3, 3))
    for j in range(3):
        m[0, j] = cf * a1[3 + j] - sf * a1[6 + j]
        m[1, j] = sf * a1[3 + j] + cf * a1[6 + j]
        m[2, j] = a1[9 + j]
    for k in range(2):
        for i in range(3):
            J[i, 4 + k] = m[i, 0] * c2[k, 0] + m[i, 1] * c2[k, 1] + m[i, 2] * c2[k, 2]
    return p, J


def tip_and_jacobian(
    L1: float, Ln: float, L2: float, Lg: float, chi: Array, jacobian: bool = True
) -> tuple[Array, Array | None]:
    """Tip position (mm) and, if asked, ∂p/∂χ (3×6) for one configuration (6,) (the
    compiled :func:`kinematics.scalar.tip_and_jacobian`)."""
    c = np.asarray(chi, dtype=np.float64)
    p, J = tip_and_jacobian_kernel(
        float(L1), float(Ln), float(L2), float(Lg), c, bool(jacobian), _COEFFS
    )
    return p, (J if jacobian else None)


@njit((F8, F8, F8, F8, VECTOR, VECTOR, VECTOR, MATRIX), cache=True)
def body_points_kernel(
    L1: float,
    Ln: float,
    L2: float,
    Lg: float,
    chi: Array,
    segments: Array,
    sigmas: Array,
    coeffs: Array,
) -> tuple[Array, Array]:
    """Positions (k, 3) and Jacobians (k, 3, 6) of backbone points: point i on piece
    ``segments[i]`` (1, 2 the segments, 4 the gap, 5 Lg; 3 = the tip) at fraction
    ``sigmas[i]``, each the tip of the chain cut there (kinematics.body explains it)."""
    k = segments.shape[0]
    P = np.empty((k, 3))
    J = np.empty((k, 3, 6))
    c = np.empty(6)
    for i in range(k):
        for j in range(6):
            c[j] = chi[j]
        s = sigmas[i]
        seg = segments[i]
        col = -1
        if seg == 1.0:
            lengths = (s * L1, 0.0, 0.0, 0.0)
            c[2] *= s
            c[3] *= s
            col = 2
        elif seg == 2.0:
            lengths = (L1, Ln, s * L2, 0.0)
            c[4] *= s
            c[5] *= s
            col = 4
        elif seg == 4.0:
            lengths = (L1, s * Ln, 0.0, 0.0)
        elif seg == 5.0:
            lengths = (L1, Ln, L2, s * Lg)
        else:
            lengths = (L1, Ln, L2, Lg)
        p, Jp = tip_and_jacobian_kernel(
            lengths[0], lengths[1], lengths[2], lengths[3], c, True, coeffs
        )
        for r in range(3):
            P[i, r] = p[r]
            for j in range(6):
                J[i, r, j] = Jp[r, j]
            if col >= 0:
                J[i, r, col] *= s
                J[i, r, col + 1] *= s
    return P, J


def body_points_and_jacobians(
    L1: float, Ln: float, L2: float, Lg: float, chi: Array, segments: Array, sigmas: Array
) -> tuple[Array, Array]:
    """The compiled :func:`body_points_kernel` (positions mm, Jacobians mm per χ unit)."""
    return body_points_kernel(
        float(L1),
        float(Ln),
        float(L2),
        float(Lg),
        np.asarray(chi, dtype=np.float64),
        segments,
        sigmas,
        _COEFFS,
    )
