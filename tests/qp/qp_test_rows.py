"""Realistic constraint rows for the qp tests, built here so the tests do not depend on the
kinematics package: φ and d boxes, an inscribed 16-gon for |u_t| ≤ θ_max per segment, the
backbone strokes q = A χ (eq. 7, segment-2 rods coupled through segment 1) and motor speed
rows through the motor map."""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import strategies as st
from numpy.typing import NDArray

import qp
from qp import Rows, StepLimits

THETA_MAX_RAD = np.pi / 2
R1_MM, R2_MM = 2.5, 2.7
STROKE_MAX_MM = (3.5, 3.9)
PHI_RANGE_RAD = (-np.pi, np.pi)
D_RANGE_MM = (0.0, 60.0)
MOTOR_SPEED_MAX = np.array([1.0, 20.0, 4.0, 4.0, 4.0, 4.0])  # rad/s, mm/s, mm/s ...
N_SIDES = 16

BETA1 = np.deg2rad([0.0, 90.0, 180.0, 270.0])
BETA2 = np.deg2rad(np.arange(16) * 22.5)


def actuation_matrix() -> NDArray[np.float64]:
    """(20, 6): q = A χ, 4 segment-1 rods then 16 segment-2 rods (mm per rad)."""
    A = np.zeros((20, 6))
    for i, b in enumerate(BETA1):
        A[i, 2:4] = -R1_MM * np.array([np.cos(b), -np.sin(b)])
    for i, b in enumerate(BETA2):
        row = -R2_MM * np.array([np.cos(b), -np.sin(b)])
        A[4 + i, 2:4] = row
        A[4 + i, 4:6] = row
    return A


def motor_matrix() -> NDArray[np.float64]:
    """(6, 6): motors = M χ (rotation, feed, two sliders per segment)."""
    q = actuation_matrix()
    return np.vstack([np.eye(6)[0], np.eye(6)[1], q[0], q[1], q[4], q[8]])


def position_rows() -> Rows:
    names: list[str] = ["phi", "d"]
    A = [np.eye(6)[0], np.eye(6)[1]]
    lo = [PHI_RANGE_RAD[0], D_RANGE_MM[0]]
    hi = [PHI_RANGE_RAD[1], D_RANGE_MM[1]]
    apothem = THETA_MAX_RAD * np.cos(np.pi / N_SIDES)
    for seg, col in ((1, 2), (2, 4)):
        for k in range(N_SIDES // 2):
            ang = (2 * k + 1) * np.pi / N_SIDES
            row = np.zeros(6)
            row[col : col + 2] = (np.cos(ang), np.sin(ang))
            names.append(f"u{seg}_side{k}")
            A.append(row)
            lo.append(-apothem)
            hi.append(apothem)
    q = actuation_matrix()
    for i in range(20):
        smax = STROKE_MAX_MM[0] if i < 4 else STROKE_MAX_MM[1]
        names.append(f"stroke{i}")
        A.append(q[i])
        lo.append(-smax)
        hi.append(smax)
    return Rows(tuple(names), np.array(A), np.array(lo), np.array(hi))


def velocity_rows() -> Rows:
    names = tuple(
        f"motor_{n}" for n in ("rotation", "feed", "seg1_a", "seg1_b", "seg2_a", "seg2_b")
    )
    return Rows(names, motor_matrix(), -MOTOR_SPEED_MAX, MOTOR_SPEED_MAX)


def limits(accel: bool = False, margin_time_s: float = 0.05) -> StepLimits:
    return StepLimits(
        position=position_rows(),
        velocity=velocity_rows(),
        accel_max=(5.0, 100.0, 5.0, 5.0, 5.0, 5.0) if accel else None,
        margin_time_s=margin_time_s,
    )


def random_jacobian(rng: np.random.Generator) -> NDArray[np.float64]:
    """A Jacobian with the magnitudes of the real arm: φ column ~ tens of mm/rad, d column
    close to the feed axis, bending columns ~ 100 mm/rad."""
    J = np.zeros((3, 6))
    J[:, 0] = rng.normal(0.0, 30.0, 3)
    J[:, 1] = np.array([0.0, 0.0, 1.0]) + rng.normal(0.0, 0.05, 3)
    J[:, 2:] = rng.normal(0.0, 80.0, (3, 4))
    return J


def random_chi_inside(rng: np.random.Generator, scale: float = 1.0) -> NDArray[np.float64]:
    """A χ with every position row met when scale ≤ 1; scale > 1 pushes it out."""
    rows = position_rows()
    while True:
        chi = np.array(
            [
                rng.uniform(*PHI_RANGE_RAD),
                rng.uniform(*D_RANGE_MM),
                *rng.uniform(-THETA_MAX_RAD, THETA_MAX_RAD, 4),
            ]
        )
        v = rows.A @ chi
        if ((v >= rows.lower) & (v <= rows.upper)).all():
            break
    centre = np.array([0.0, 30.0, 0.0, 0.0, 0.0, 0.0])
    return centre + scale * (chi - centre)


# --- the same draws as Hypothesis strategies (so a failing example shrinks) ---------------
#
# Uniform draws keep their ranges; a normal N(0, σ) is drawn from [-4σ, 4σ].


_POSITION_ROWS = position_rows()


def floats(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, allow_subnormal=False)


def vectors(shape: int | tuple[int, ...], lo: float, hi: float) -> st.SearchStrategy[Any]:
    # A list, not hypothesis.extra.numpy.arrays: the same shrinking, ~35 % less drawing time.
    n = int(np.prod(shape))
    return st.lists(floats(lo, hi), min_size=n, max_size=n).map(
        lambda x: np.array(x, dtype=float).reshape(shape)
    )


def normals(shape: int | tuple[int, ...], sigma: float) -> st.SearchStrategy[Any]:
    return vectors(shape, -4.0 * sigma, 4.0 * sigma)


_JACOBIAN_SIGMA = np.array([30.0, 0.05, 80.0, 80.0, 80.0, 80.0])
_JACOBIAN_MEAN = np.zeros((3, 6))
_JACOBIAN_MEAN[2, 1] = 1.0  # the feed moves the tip along z


def jacobians() -> st.SearchStrategy[NDArray[np.float64]]:
    """:func:`random_jacobian`'s magnitudes: φ column N(0, 30), d column ẑ + N(0, 0.05),
    bending columns N(0, 80) (one array of standard normals, scaled by column)."""
    return normals((3, 6), 1.0).map(lambda z: _JACOBIAN_MEAN + z * _JACOBIAN_SIGMA)


def pull_inside(rows: Rows, chi: NDArray[np.float64]) -> NDArray[np.float64]:
    """``chi`` if it meets every row, else its bending part (χ[2:]) scaled toward straight
    until it does, to just inside the first row it meets. The rows on the bending part must
    not involve φ or d and must hold when straight, as the manipulator's do."""
    v = rows.A @ chi
    if ((v >= rows.lower) & (v <= rows.upper)).all():
        return chi
    bend = np.abs(rows.A[:, 2:]).sum(axis=1) > 0.0
    assert (rows.A[bend, :2] == 0.0).all()
    assert (rows.lower[bend] <= 0.0).all() and (rows.upper[bend] >= 0.0).all()
    assert ((v[~bend] >= rows.lower[~bend]) & (v[~bend] <= rows.upper[~bend])).all()
    vb, lo, hi = v[bend], rows.lower[bend], rows.upper[bend]
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        room = np.where(vb > 0.0, hi / vb, np.where(vb < 0.0, lo / vb, np.inf))
    out = chi.copy()
    out[2:] *= min(1.0, float(room.min())) * (1.0 - 1e-9)
    return out


def chis_inside(
    rows: Rows | None = None,
    box: tuple[tuple[float, float], tuple[float, float], float] = (
        PHI_RANGE_RAD,
        D_RANGE_MM,
        THETA_MAX_RAD,
    ),
) -> st.SearchStrategy[NDArray[np.float64]]:
    """:func:`random_chi_inside`'s box (φ, d ranges, |u| components ≤ θ_max), pulled inside
    ``rows`` (:func:`position_rows` by default) by :func:`pull_inside` instead of rejected."""
    (phi_lo, phi_hi), (d_lo, d_hi), th = box
    mid = np.array([0.5 * (phi_lo + phi_hi), 0.5 * (d_lo + d_hi), 0.0, 0.0, 0.0, 0.0])
    half = np.array([0.5 * (phi_hi - phi_lo), 0.5 * (d_hi - d_lo), th, th, th, th])
    rows_ = _POSITION_ROWS if rows is None else rows
    # One array in [-1, 1], so an example shrinks toward the middle of the box (straight).
    return vectors(6, -1.0, 1.0).map(lambda x: pull_inside(rows_, mid + x * half))


def push_out(
    chi: NDArray[np.float64], scale: float, centre: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """As in :func:`random_chi_inside`: scaled about ``centre`` (by default φ = 0, d in the
    middle of its range, straight); scale > 1 pushes it out."""
    c = np.array([0.0, 30.0, 0.0, 0.0, 0.0, 0.0]) if centre is None else centre
    return c + scale * (chi - c)


@st.composite
def directions(draw: st.DrawFn) -> NDArray[np.float64]:
    """A unit vector in 3-D (uniform on the sphere: z and the azimuth uniform)."""
    z = draw(floats(-1.0, 1.0))
    az = draw(floats(-np.pi, np.pi))
    r = np.sqrt(max(0.0, 1.0 - z * z))
    return np.array([r * np.cos(az), r * np.sin(az), z])


def plain_weights(**values: object) -> qp.Weights:
    """The QP's cost weights for these tests: unit task weight, λ = 1e-4, nothing else
    (the controller's defaults live in the scenario schema, not in qp)."""
    base: dict[str, object] = {
        "task_weight": (1.0, 1.0, 1.0),
        "damping": 1e-4,
        "smoothing": 0.0,
        "centering": 0.0,
        "centering_rate_per_s": 1.0,
    }
    return qp.Weights(**(base | values))  # type: ignore[arg-type]
