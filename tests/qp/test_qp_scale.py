"""Per-coordinate regulariser scales: the unconstrained step matches the closed form."""

import numpy as np
from qp_test_rows import plain_weights

import qp


def test_scaled_regularisers_match_closed_form() -> None:
    rng = np.random.default_rng(4)
    J = rng.normal(size=(3, 6)) * 50.0
    xdot = rng.normal(size=3) * 10.0
    chi = np.array([0.1, 60.0, 0.2, -0.1, 0.3, 0.05])
    prev = rng.normal(size=6) * 0.01
    s = np.array([1.0, 1e-4, 1.0, 2.0, 1.0, 1.0])
    c = np.array([1.0, 0.0, 1.0, 1.0, 0.5, 1.0])
    rest = np.array([0.0, 60.0, 0.0, 0.0, 0.0, 0.0])
    w = plain_weights(
        damping=1e-3,
        smoothing=1e-2,
        centering=0.1,
        centering_rate_per_s=2.0,
        chi_rest=tuple(rest),
        scale=tuple(s),
        centering_scale=tuple(c),
    )
    problem = qp.build(J, xdot, chi, prev, 0.002, qp.StepLimits(), w)
    res = qp.make_solver("daqp").solve(problem)
    H = J.T @ J + np.diag((1e-3 + 1e-2) * s + 0.1 * c)
    g = J.T @ xdot + 1e-2 * s * prev + 0.1 * 2.0 * c * (rest - chi)
    assert np.allclose(res.chi_dot, np.linalg.solve(H, g), atol=1e-8)


def test_scales_are_validated() -> None:
    import pytest

    with pytest.raises(ValueError, match="scale"):
        plain_weights(scale=(1.0, 0.0, 1.0, 1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="centering_scale"):
        plain_weights(centering_scale=(1.0, -1.0, 1.0, 1.0, 1.0, 1.0))
