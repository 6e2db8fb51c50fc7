"""Validation of the energy-based statics (drivers.sim.mechanics) against known solutions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

import kinematics
from drivers.sim import PlantParams
from drivers.sim.mechanics import ChainSpec, ElasticChain, arc_functions
from drivers.sim.plant import build_chain, ideal_geometry


def _free_rod(n: int, length_mm: float, EI: float) -> ElasticChain:
    """A plain elastic rod (no actuation rods): the cantilever / elastica configuration."""
    return ElasticChain(
        ChainSpec(
            arc_length_mm=np.full(n, length_mm / n),
            gap_mm=np.zeros(n),
            arc_EI_Nmm2=np.full(n, EI),
            G=np.zeros((1, 2 * n)),
            k_axial_N_mm=np.zeros(1),
        )
    )


def _tip_load(n: int, force_N: np.ndarray) -> np.ndarray:
    F = np.zeros((n, 2, 3))
    F[-1, 1] = force_N
    return F


def test_arc_functions_are_smooth_through_zero() -> None:
    s = np.array([0.0, 1e-8, 0.999e-6, 1.001e-6, 0.01, 1.0])
    a, b, c, da, db = arc_functions(s)
    t = np.sqrt(s[3:])
    assert np.allclose(a[3:], np.sin(t) / t, rtol=1e-12)
    assert np.allclose(b[3:], (1 - np.cos(t)) / t**2, rtol=1e-10)
    assert a[0] == 1.0 and b[0] == 0.5 and c[0] == pytest.approx(1 / 6)
    # Continuity across the series switch.
    assert abs(c[2] - c[3]) < 1e-6 and abs(da[2] - da[3]) < 1e-6 and abs(db[2] - db[3]) < 1e-6


N_ARCS, N_RODS = 6, 5


def _arrays(shape: int | tuple[int, ...], lo: float, hi: float) -> st.SearchStrategy[np.ndarray]:
    n = int(np.prod(shape))
    elements = st.floats(lo, hi, allow_nan=False, allow_subnormal=False)
    return st.lists(elements, min_size=n, max_size=n).map(lambda x: np.reshape(x, shape))


def _normals(shape: int | tuple[int, ...], sigma: float = 1.0) -> st.SearchStrategy[np.ndarray]:
    return _arrays(shape, -4.0 * sigma, 4.0 * sigma)  # N(0, σ) within 4σ


@settings(max_examples=25, deadline=None)
@given(
    arc_length=_arrays(N_ARCS, 5.0, 20.0),
    gap=_arrays(N_ARCS, 0.0, 20.0),
    EI=_arrays(N_ARCS, 1e3, 1e4),
    G=_normals((N_RODS, 2 * N_ARCS)),
    k_axial=_arrays(N_RODS, 10.0, 100.0),
    w=_normals((N_ARCS, 2), 0.3),
    a=_normals(N_RODS),
    F=_normals((N_ARCS, 2, 3)),
)
def test_gradient_matches_finite_differences(
    arc_length: np.ndarray,
    gap: np.ndarray,
    EI: np.ndarray,
    G: np.ndarray,
    k_axial: np.ndarray,
    w: np.ndarray,
    a: np.ndarray,
    F: np.ndarray,
) -> None:
    n = N_ARCS
    chain = ElasticChain(
        ChainSpec(
            arc_length_mm=arc_length,
            gap_mm=gap,
            arc_EI_Nmm2=EI,
            G=G,
            k_axial_N_mm=k_axial,
        )
    )
    g = chain.gradient(w, a, F)
    h = 1e-6
    fd = np.empty(2 * n)
    for i in range(2 * n):
        e = np.zeros(2 * n)
        e[i] = h
        fd[i] = (
            chain.energy(w + e.reshape(n, 2), a, F) - chain.energy(w - e.reshape(n, 2), a, F)
        ) / (2 * h)
    assert np.allclose(g, fd, atol=1e-6 * (1 + np.abs(g).max()))


def _consistent_setup(
    chi: np.ndarray, stiff: float = 1.0
) -> tuple[ElasticChain, kinematics.ManipulatorParams]:
    nominal = kinematics.ManipulatorParams()
    plant = PlantParams(error_scale=0.0)
    chain, _ = build_chain(nominal, ideal_geometry(nominal, plant), plant)
    if stiff != 1.0:
        s = chain.spec
        chain = ElasticChain(
            ChainSpec(s.arc_length_mm, s.gap_mm, s.arc_EI_Nmm2, s.G, s.k_axial_N_mm * stiff)
        )
    return chain, nominal


@pytest.mark.parametrize(
    "chi",
    [
        np.array([0.0, 60.0, 0.5, -0.2, 0.3, 0.4]),
        np.array([0.4, 30.0, -0.8, 0.6, -0.9, -0.5]),
        np.array([0.0, 60.0, 0.0, 0.0, 0.0, 0.0]),
    ],
)
def test_no_load_consistent_push_pull_is_a_constant_curvature_arc(chi: np.ndarray) -> None:
    chain, nominal = _consistent_setup(chi)
    K = chain.n // 2
    q = kinematics.backbone_displacements_chi(nominal, chi)
    res = chain.solve(q, np.zeros((chain.n, 2, 3)))
    assert res.converged
    w = res.w
    # Every sub-arc of a segment carries the same bending vector: a single arc.
    assert np.allclose(w[:K], w[0], atol=1e-12) and np.allclose(w[K:], w[K], atol=1e-12)
    chi_eq = np.r_[0.0, 0.0, w[:K].sum(axis=0), w[K:].sum(axis=0)]
    ref = kinematics.backbone_points_chi(nominal, chi_eq, n_per_segment=K * 4)
    pts = chain.centreline(w, n_per_arc=4)
    # centreline: base, 4 points per sub-arc, plus the gap ends (Ln after segment 1, Lg).
    seg1 = pts[: 4 * K + 1]
    seg2 = np.r_[pts[4 * K + 1 : 4 * K + 2], pts[4 * K + 2 : 8 * K + 2]]
    assert np.abs(seg1 - ref[: 4 * K + 1]).max() < 1e-6
    assert np.abs(seg2 - ref[4 * K + 1 : 8 * K + 2]).max() < 1e-6
    assert np.abs(pts[-1] - ref[-1]).max() < 1e-6


def test_no_load_arc_bends_less_than_commanded_by_the_rod_compliance() -> None:
    chi = np.array([0.0, 60.0, 0.5, 0.0, 0.0, 0.0])
    chain, nominal = _consistent_setup(chi)
    q = kinematics.backbone_displacements_chi(nominal, chi)
    w = chain.solve(q, np.zeros((chain.n, 2, 3))).w
    theta1 = w[: chain.n // 2].sum(axis=0)
    assert 0.3 < theta1[0] < 0.5  # a real elastic deficit, in the commanded plane
    assert abs(theta1[1]) < 0.05
    # With (nearly) rigid rods the arc is exactly the commanded one.
    stiff, _ = _consistent_setup(chi, stiff=1e8)
    w = stiff.solve(q, np.zeros((stiff.n, 2, 3))).w
    tip = stiff.stations(w)[-1]
    ref = kinematics.tip_position_chi(nominal, np.r_[0.0, 0.0, chi[2:]])
    assert np.abs(tip - ref).max() < 1e-6


@pytest.mark.parametrize("n", [8, 16])
def test_small_tip_load_matches_euler_bernoulli(n: int) -> None:
    L, EI, P = 100.0, 1e4, 1e-3  # PL²/EI = 1e-3: linear regime
    chain = _free_rod(n, L, EI)
    res = chain.solve(np.zeros(1), _tip_load(n, np.array([-P, 0.0, 0.0])))
    tip = chain.stations(res.w)[-1]
    delta = -tip[0]
    exact = P * L**3 / (3 * EI)
    # PCC with n sub-arcs: relative error ~ 1/(4 n²) (each sub-arc has uniform moment).
    assert abs(delta / exact - 1.0) < 1.0 / n**2


def _elastica(alpha: float) -> tuple[float, float]:
    """Cantilever with a dead tip load, EI θ'' = -P cos θ, θ(0) = 0, θ'(L) = 0 (L = 1).

    Returns (vertical deflection, horizontal shortening) / L by shooting on θ'(0)."""

    def rhs(_s: float, y: np.ndarray) -> list[float]:
        th, k, _x, _y = y
        return [k, -alpha * math.cos(th), math.cos(th), math.sin(th)]

    def end_curvature(k0: float) -> float:
        sol = solve_ivp(rhs, (0, 1), [0, k0, 0, 0], rtol=1e-12, atol=1e-12)
        return float(sol.y[1, -1])

    k0 = brentq(end_curvature, 0.0, alpha * 1.5)
    sol = solve_ivp(rhs, (0, 1), [0, k0, 0, 0], rtol=1e-12, atol=1e-12)
    return float(sol.y[3, -1]), 1.0 - float(sol.y[2, -1])


def test_elastica_reference_constants() -> None:
    dv, dh = _elastica(1.0)
    assert dv == pytest.approx(0.3017, abs=5e-4)
    assert dh == pytest.approx(0.0566, abs=5e-4)


def test_large_deflection_matches_the_elastica_and_converges() -> None:
    L, EI = 100.0, 1e4
    P = EI / L**2  # PL²/EI = 1
    dv_ref, dh_ref = _elastica(1.0)
    errors = []
    for n in (4, 8, 16, 32):
        chain = _free_rod(n, L, EI)
        res = chain.solve(np.zeros(1), _tip_load(n, np.array([-P, 0.0, 0.0])))
        assert res.converged
        tip = chain.stations(res.w)[-1]
        dv, dh = -tip[0] / L, 1.0 - tip[2] / L
        errors.append((abs(dv / dv_ref - 1), abs(dh / dh_ref - 1)))
    e = np.array(errors)
    assert e[-1, 0] < 0.01 and e[-1, 1] < 0.01
    assert e[2, 0] < 0.01  # 16 sub-arcs already within 1 %
    # Second-order convergence: halving the sub-arc length divides the error by ~4.
    ratios = e[:-1, 0] / e[1:, 0]
    assert np.all(ratios > 3.0)
