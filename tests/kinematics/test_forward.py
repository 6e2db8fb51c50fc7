"""Forward kinematics: eq. (1)/(2) as printed, the θ → 0 limit, continuity in χ."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import kinematics as k
from kinematics import arc, paper

P = k.ManipulatorParams()
angles = st.floats(-math.pi, math.pi)
thetas = st.floats(1e-3, math.pi / 2)


@given(thetas, angles)
def test_eq1_matches_composed_rotations_of_eq2(theta: float, delta: float) -> None:
    # The end ring's tangent (R ẑ) must be the derivative of the arc's position at its end:
    # integrating R(σu) ẑ over σ gives eq. (1). Check by quadrature of the χ form.
    R = paper.segment_end_rotation(theta, delta)
    p = paper.segment_end_position(80.0, theta, delta)
    u = theta * np.array([math.cos(delta), math.sin(delta)])
    sig = np.linspace(0.0, 1.0, 2001)
    tangents = arc.arc_rotation(sig[:, None] * u[None, :])[:, :, 2]
    integral = 80.0 * np.trapezoid(tangents, sig, axis=0)
    assert np.allclose(integral, p, atol=1e-4)
    assert np.allclose(R[:, 2], tangents[-1], atol=1e-12)
    # And the χ form is eq. (1)/(2) exactly.
    assert np.allclose(arc.arc_position(80.0, u), p, atol=1e-12)
    assert np.allclose(arc.arc_rotation(u), R, atol=1e-12)


def test_straight_limit() -> None:
    assert np.allclose(paper.segment_end_position(80.0, 0.0, 1.0), [0, 0, 80])
    assert np.allclose(k.tip_position(P, np.zeros(6)), [0, 0, 145.0])
    assert np.allclose(k.tip_rotation_chi(P, np.zeros(6)), np.eye(3))
    # Eq. (1) as printed approaches the limit as θ → 0.
    for th in (1e-3, 1e-5, 1e-7):
        assert np.allclose(paper.segment_end_position(80.0, th, 0.3), [0, 0, 80.0], atol=80 * th)


@given(st.floats(-1e-6, 1e-6), st.floats(-1e-6, 1e-6))
def test_chi_form_is_continuous_across_straight(ux: float, uy: float) -> None:
    p0 = k.tip_position_chi(P, np.array([0.0, 10.0, 0, 0, 0, 0]))
    p = k.tip_position_chi(P, np.array([0.0, 10.0, ux, uy, -uy, ux]))
    # The tip moves by O(L |u|): at most ~ 145 mm/rad × 2e-6 rad.
    assert np.linalg.norm(p - p0) < 145.0 * 3e-6
    J0 = k.position_jacobian_chi(P, np.array([0.0, 10.0, 0, 0, 0, 0]))
    J = k.position_jacobian_chi(P, np.array([0.0, 10.0, ux, uy, -uy, ux]))
    assert np.abs(J - J0).max() < 1e-3


@pytest.mark.parametrize("theta", [0.0, 1e-12, 1e-9, 0.05, 0.2499999, 0.25, 0.2500001, 1.0, 3.0])
def test_series_and_closed_forms_agree(theta: float) -> None:
    s = np.array(theta**2)
    t = max(theta, 1e-300)
    if theta > 1e-3:
        assert np.isclose(arc.sinc_a(s), math.sin(t) / t, rtol=1e-12)
        assert np.isclose(arc.cosc_b(s), (1 - math.cos(t)) / t**2, rtol=1e-9)
    for f in (arc.sinc_a, arc.cosc_b, arc.sinc_c, arc.d_sinc_a, arc.d_cosc_b):
        v = f(s)
        assert np.isfinite(v)
    # Continuity at the switch point between series and closed form.
    sw = arc.SERIES_THETA**2
    lo, hi = np.array(sw * (1 - 1e-12)), np.array(sw * (1 + 1e-12))
    for f in (arc.sinc_a, arc.cosc_b, arc.sinc_c, arc.d_sinc_a, arc.d_cosc_b):
        assert abs(f(lo) - f(hi)) < 1e-13


def test_psi_chi_round_trip() -> None:
    rng = np.random.default_rng(1)
    psi = rng.uniform([-3, 0, 0.01, -3, 0.01, -3], [3, 200, 1.5, 3, 1.5, 3], size=(50, 6))
    back = k.chi_to_psi(k.psi_to_chi(psi))
    assert np.allclose(back, psi, atol=1e-12)


def _planar_arc(length: float, start: float, bend: float) -> np.ndarray:
    """Chord of a circular arc in the bending plane, by hand: (along the bending direction,
    along the feed axis) for an arc of ``length`` whose tangent turns from ``start`` to
    ``start + bend`` (angles from the feed axis): L/θ (cos α0 − cos α1, sin α1 − sin α0)."""
    if bend == 0.0:
        return length * np.array([math.sin(start), math.cos(start)])
    end = start + bend
    return (
        length / bend * np.array([math.cos(start) - math.cos(end), math.sin(end) - math.sin(start)])
    )


# Ψ = [φ, d, θ1, δ1, θ2, δ2] with both bends in one plane (δ2 = δ1 or δ1 + π, or a straight
# segment), so the whole arm is a planar chain of two arcs and three straight pieces.
HAND_CASES = [
    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # straight: the tip on the feed axis at L1 + Ln + L2 + Lg
    (1.1, 37.0, 0.0, 2.0, 0.0, -1.0),  # straight: φ and δ change nothing, d feeds along z
    (0.0, 20.0, math.pi / 2, 0.0, 0.0, 0.0),  # a quarter circle toward +x, the rest straight
    (0.0, 20.0, 0.0, 0.0, math.pi / 2, math.pi / 2),  # segment 2 alone, toward -y (δ = π/2)
    (0.4, 60.0, 0.7, -2.5, 0.0, 1.0),  # segment 1 alone in an oblique plane, rotated stem
    (-2.0, 10.0, 0.6, 0.9, 1.2, 0.9),  # both segments bending the same way
    (0.3, 45.0, 1.0, 0.2, 0.4, 0.2 + math.pi),  # segment 2 bending back (S-curve in one plane)
]


@pytest.mark.parametrize("psi", HAND_CASES)
def test_tip_position_matches_hand_computed_arc_geometry(psi: tuple[float, ...]) -> None:
    # Independent of kinematics.arc: planar circle geometry. The tangent starts along the
    # feed axis ẑ and turns by θ1 over segment 1, then by ±θ2 over segment 2 (− when δ2 is
    # δ1 + π); the bending direction is (cos δ, −sin δ) in the stem frame (eq. 1, printed
    # sign of y), then the stem is turned by φ about ẑ and fed by d.
    phi, d, th1, de1, th2, de2 = psi
    de = de1 if th1 != 0.0 else de2
    sign = 1.0 if th1 == 0.0 or th2 == 0.0 or math.isclose(de2, de1) else -1.0
    t2 = sign * th2
    reach = np.zeros(2)  # (along the bending direction, along ẑ)
    reach += _planar_arc(P.L1_mm, 0.0, th1)
    reach += _planar_arc(P.Ln_mm, th1, 0.0)
    reach += _planar_arc(P.L2_mm, th1, t2)
    reach += _planar_arc(P.Lg_mm, th1 + t2, 0.0)
    bend_dir = np.array([math.cos(de), -math.sin(de)])
    xy = reach[0] * bend_dir
    c, s = math.cos(phi), math.sin(phi)
    want = np.array([c * xy[0] - s * xy[1], s * xy[0] + c * xy[1], d + reach[1]])
    got = k.tip_position(P, np.array(psi))
    np.testing.assert_allclose(got, want, atol=1e-9)
    # The batched path (NumPy, not the compiled kernel) gives the same point.
    np.testing.assert_allclose(k.tip_position(P, np.array([psi]))[0], want, atol=1e-9)


def test_hand_geometry_of_the_quarter_circle() -> None:
    # Spelled out for one case: θ1 = π/2 toward +x (δ1 = 0), φ = 0, d = 20 mm. Segment 1
    # ends at L1/θ (1 − cos θ, 0, sin θ) = (2 L1/π, 0, 2 L1/π) with its tangent along +x,
    # so Ln + L2 + Lg continue along +x: with the defaults (80, 30, 20, 15 mm) the tip is at
    # (50.93 + 65, 0, 20 + 50.93) mm.
    r = 2 * P.L1_mm / math.pi
    want = np.array([r + P.Ln_mm + P.L2_mm + P.Lg_mm, 0.0, 20.0 + r])
    assert np.allclose(want, [115.9296, 0.0, 70.9296], atol=1e-4)
    got = k.tip_position(P, np.array([0.0, 20.0, math.pi / 2, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_vectorised_matches_single() -> None:
    rng = np.random.default_rng(2)
    chi = rng.uniform(-1, 1, size=(7, 6))
    batch = k.tip_position_chi(P, chi)
    for i in range(7):
        assert np.allclose(batch[i], k.tip_position_chi(P, chi[i]))


def test_frames_and_backbone_points_are_consistent() -> None:
    chi = np.array([0.3, 40.0, 0.5, -0.2, -0.4, 0.7])
    F = k.frames_chi(P, chi)
    assert np.allclose(F["tip"][:3, 3], k.tip_position_chi(P, chi))
    pts = k.backbone_points_chi(P, chi, n_per_segment=40)
    assert np.allclose(pts[0], F["seg1_base"][:3, 3])
    assert np.allclose(pts[40], F["seg1_end"][:3, 3])
    assert np.allclose(pts[41], F["seg2_base"][:3, 3])
    assert np.allclose(pts[-1], F["tip"][:3, 3])
    # Consecutive points on an arc are a chord apart: the polyline length approaches L.
    seg1 = np.linalg.norm(np.diff(pts[:41], axis=0), axis=1).sum()
    assert 79.99 < seg1 <= 80.0 + 1e-9
    with_stem = k.backbone_points_chi(P, chi, n_per_segment=4, stem_mm=380.0)
    assert np.isclose(np.linalg.norm(with_stem[1] - with_stem[0]), 380.0)


def test_bending_direction_convention() -> None:
    # Eq. (1): a segment with δ = 0 bends toward +x, with δ = π/2 toward -y.
    p = paper.segment_end_position(80.0, 0.5, 0.0)
    assert p[0] > 0 and abs(p[1]) < 1e-12
    p = paper.segment_end_position(80.0, 0.5, math.pi / 2)
    assert p[1] < 0 and abs(p[0]) < 1e-12


@pytest.mark.parametrize("sx,sy,sz", list(itertools.product([-1, 1], repeat=3)))
def test_rotation_is_orthonormal(sx: int, sy: int, sz: int) -> None:
    chi = np.array([0.2 * sx, 10.0, 0.6 * sy, 0.4 * sz, -0.7, 0.2])
    R = k.tip_rotation_chi(P, chi)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
