"""The paper's law: eq. (9)-(11), the threshold, the clamped pseudoinverse."""

import dataclasses
import math

import numpy as np
import pytest

import kinematics
from service.config import build
from service.control.controllers import ControlInput, PaperController, damped_pinv

P = kinematics.ManipulatorParams()
ROWS = kinematics.limit_rows(P)
SPEED = kinematics.motor_speed_rows(P)


def _inp(chi: np.ndarray, target: np.ndarray, p_fb: np.ndarray) -> ControlInput:
    return ControlInput(0.0, 0.02, chi, np.zeros(6), target, np.zeros(3), p_fb, ROWS, SPEED)


def test_eq11_switches_damping_on_sigma_min() -> None:
    J = np.array([[1.0, 0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0, 0], [0, 0, 1e-4, 0, 0, 0]])
    undamped = damped_pinv(np.eye(3, 6), 1e-4, 1e-3)
    assert np.allclose(undamped, np.eye(6, 3))
    # σ_min = 1e-4 < ε: damped. For a diagonal J, Jᵀ(JJᵀ + λI)⁻¹ is diagonal with entries
    # σ/(σ² + λ): 1/(1 + 1e-4) for σ = 1 and 1e-4/(1e-8 + 1e-4) = 1/1.0001 for σ = 1e-4
    # (the exact inverse would give 1e4 there).
    damped = damped_pinv(J, 1e-4, 1e-3)
    want = np.zeros((6, 3))
    want[0, 0] = want[1, 1] = want[2, 2] = 1.0 / 1.0001
    np.testing.assert_allclose(damped, want, rtol=1e-12, atol=1e-15)
    # σ_min = 2e-3 ≥ ε: the exact right inverse, 1/σ on the diagonal (damped, the last entry
    # would be 2e-3/(4e-6 + 1e-4) ≈ 19.2 instead of 500).
    J2 = np.zeros((3, 6))
    J2[0, 0], J2[1, 1], J2[2, 2] = 2.0, 0.5, 2e-3
    exact = damped_pinv(J2, 1e-4, 1e-3)
    want2 = np.zeros((6, 3))
    want2[0, 0], want2[1, 1], want2[2, 2] = 0.5, 2.0, 500.0
    np.testing.assert_allclose(exact, want2, rtol=1e-12, atol=1e-15)


def test_moves_at_v_lim_toward_the_target_and_stops_inside_the_threshold() -> None:
    law = PaperController(
        P, dataclasses.replace(build.default_parameters().paper_law, v_lim_mm_s=15.0)
    )
    chi = np.array([0.0, 60.0, 0.2, 0.1, -0.1, 0.2])
    law.reset(chi)
    p = kinematics.tip_position_chi(P, chi)
    out = law.step(_inp(chi, p + np.array([5.0, 0.0, 0.0]), p))
    assert np.allclose(out.xdot_ref_mm_s, [15.0, 0.0, 0.0])
    J = kinematics.position_jacobian_chi(P, chi)
    assert np.allclose(J @ out.chi_dot, [15.0, 0.0, 0.0], atol=0.05)
    still = law.step(_inp(chi, p + np.array([0.05, 0.0, 0.0]), p))
    assert still.status == "AT_TARGET" and np.all(still.chi_dot == 0)


def test_a_coordinate_at_its_limit_is_frozen_and_the_rest_still_moves() -> None:
    law = PaperController(P, build.default_parameters().paper_law)
    inner = P.theta_max_rad[1] * math.cos(math.pi / 16)
    psi = np.array([0.0, 60.0, 0.3, 0.0, inner, 0.0])
    chi = kinematics.psi_to_chi(psi)
    law.reset(chi)
    p = kinematics.tip_position_chi(P, chi)
    # Further out along the bending direction would need θ2 beyond its bound.
    out = law.step(_inp(chi, p + np.array([10.0, 0.0, -2.0]), p))
    nxt = kinematics.chi_to_psi(chi + out.chi_dot * 0.02)
    assert nxt[4] <= inner + 1e-9
    J = kinematics.position_jacobian_chi(P, chi)
    assert np.dot(J @ out.chi_dot, [10.0, 0.0, -2.0]) > 0.0  # still makes progress


def test_natural_frequency_from_sag() -> None:
    from service.config.build import natural_frequency_from_sag_hz

    # A spring-mass that sags 19.8 mm under gravity rings at √(g/δ)/2π ≈ 3.54 Hz.
    hz = natural_frequency_from_sag_hz(np.array([0.3, -19.8, 0.5]), [0.0, -1.0, 0.0])
    assert abs(hz - math.sqrt(9810.0 / 19.8) / (2 * math.pi)) < 1e-9
    assert abs(hz - 3.5425994) < 1e-6  # √(9810/19.8) = √495.45 = 22.2587 rad/s; / 2π
    # The gravity direction need not be a unit vector; a correction against gravity (the tip
    # sits higher than the model) is no sag at all: the 20 Hz ceiling.
    assert natural_frequency_from_sag_hz(np.array([0.3, -19.8, 0.5]), [0.0, -2.0, 0.0]) == hz
    assert natural_frequency_from_sag_hz(np.array([0.3, -19.8, 0.5]), [0.0, 1.0, 0.0]) == 20.0
    assert natural_frequency_from_sag_hz(np.zeros(3), [0.0, -1.0, 0.0]) == 20.0
    # A sag of 500 mm would ring at √(9810/500)/2π = 0.70 Hz: clipped to the 1 Hz floor.
    assert natural_frequency_from_sag_hz(np.array([0.0, -500.0, 0.0]), [0.0, -1.0, 0.0]) == 1.0


def test_lead_terms() -> None:
    from service.config.build import lead_terms

    # By hand, ζ = 0.15, τ = 0.015 s, f = 3.5 Hz: ω = 2π·3.5 = 7π = 21.991149 rad/s;
    # T1 = τ + 2ζ/ω = 0.015 + 0.3/21.991149 = 0.015 + 0.0136418523 = 0.0286418523 s;
    # T2 = 2ζτ/ω + 1/ω² = 0.0045/21.991149 + 1/483.610616 = 0.0002046278 + 0.0020677793
    #    = 0.0022724070 s².
    t1, t2 = lead_terms(3.5, 0.15, 0.015)
    assert abs(t1 - 0.0286418523) < 1e-9
    assert abs(t2 - 0.0022724070) < 1e-9
    # What they are: the s and s² coefficients of the inverse of the tip's response
    # (τs + 1)(s²/ω² + 2ζs/ω + 1), multiplied out as polynomials here.
    for f, zeta, tau in ((3.5, 0.15, 0.015), (1.0, 0.7, 0.0), (12.0, 0.05, 0.04)):
        w = 2 * math.pi * f
        poly = np.polymul([tau, 1.0], [1.0 / w**2, 2.0 * zeta / w, 1.0])  # highest power first
        np.testing.assert_allclose(lead_terms(f, zeta, tau), [poly[-2], poly[-3]], rtol=1e-12)
    # No actuator lag and no damping: a pure spring-mass, T1 = 0 and T2 = 1/ω²
    # (f = 10/2π Hz is ω = 10 rad/s, so T2 = 0.01 s²); T1 → 0 as ζ → 0.
    t1, t2 = lead_terms(10.0 / (2 * math.pi), 0.0, 0.0)
    assert t1 == 0.0 and abs(t2 - 0.01) < 1e-15
    assert lead_terms(10.0 / (2 * math.pi), 1e-9, 0.0)[0] == pytest.approx(2e-10, rel=1e-9)
    # No plant model: only the actuator lag is led.
    assert lead_terms(0.0, 0.15, 0.015) == (0.015, 0.0)
