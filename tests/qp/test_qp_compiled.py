"""The compiled arithmetic of build() and check_and_repair() against the NumPy reference."""

from __future__ import annotations

import numpy as np
import pytest
import qp_test_rows as R
from hypothesis import given, settings
from hypothesis import strategies as st
from qp_test_rows import plain_weights

from qp import build, make_solver
from qp.compiled import free_minimiser
from qp.problem import _worst_slack, check_and_repair

WEIGHTS = (
    plain_weights(),
    plain_weights(
        task_weight=(1.0, 2.0, 0.5),
        damping=1e-3,
        smoothing=0.2,
        centering=0.05,
        chi_rest=(0.0, 30.0, 0.0, 0.0, 0.0, 0.0),
        scale=(1.0, 1e-4, 1.0, 1.0, 1.0, 1.0),
    ),
)


def _close(a: np.ndarray, b: np.ndarray) -> None:
    # Rounding only (NumPy's BLAS may fuse multiply-adds); infinite bounds must agree exactly.
    np.testing.assert_array_equal(np.isinf(a), np.isinf(b))
    fin = np.isfinite(a)
    np.testing.assert_allclose(a[fin], b[fin], rtol=1e-12, atol=1e-9)


@settings(max_examples=150, deadline=None)
@given(
    J=R.jacobians(),
    inside=R.chis_inside(),
    v=R.normals(3, 20.0),
    prev=R.normals(6, 0.5),
    scale=st.sampled_from([0.5, 1.0, 1.3]),
    accel=st.booleans(),
    margin=st.sampled_from([0.0, 0.05]),
    dt=st.sampled_from([0.002, 0.02]),
    which=st.sampled_from([0, 1]),
)
def test_build_matches_the_numpy_reference(
    J: np.ndarray,
    inside: np.ndarray,
    v: np.ndarray,
    prev: np.ndarray,
    scale: float,
    accel: bool,
    margin: float,
    dt: float,
    which: int,
) -> None:
    # Inside and outside the limits (scale 1.3), with and without the acceleration box (so
    # the braking branch is taken too), both cost variants.
    limits = R.limits(accel=accel, margin_time_s=margin)
    chi = R.push_out(inside, scale)
    got = build(J, v, chi, prev, dt, limits, WEIGHTS[which])
    want = build(J, v, chi, prev, dt, limits, WEIGHTS[which], reference=True)
    assert got.valid and want.valid
    for name in ("P", "q", "l", "u", "hard_lower", "hard_upper", "anchor"):
        _close(getattr(got, name), getattr(want, name))
    assert got.braking == want.braking
    assert got.names == want.names and got.hard_names == want.hard_names


# Hypothesis draws rates as small as 1e-308 too: np.where evaluates both of its branches,
# so dividing by them overflows in the branch that is thrown away.
@pytest.mark.filterwarnings("ignore:overflow encountered in divide:RuntimeWarning")
@settings(max_examples=150, deadline=None)
@given(
    J=R.jacobians(),
    v=R.normals(3, 20.0),
    chi=R.chis_inside(),
    prev=R.normals(6, 0.5),
    x_unit=R.normals(6, 1.0),
    spread=st.sampled_from([0.1, 5.0, 200.0]),
)
def test_check_matches_the_numpy_slacks(
    J: np.ndarray,
    v: np.ndarray,
    chi: np.ndarray,
    prev: np.ndarray,
    x_unit: np.ndarray,
    spread: float,
) -> None:
    # The compiled clip and slacks equal the NumPy ones; so do the verdict and the names.
    limits = R.limits(accel=True)
    problem = build(J, v, chi, prev, 0.002, limits, plain_weights())
    x_raw = x_unit * spread
    x = np.minimum(np.maximum(x_raw, problem.l[:6]), problem.u[:6])
    _, _, worst = _worst_slack(problem, x)
    check = check_and_repair(problem, x_raw)
    assert check.ok
    if not check.scaled:
        np.testing.assert_array_equal(check.chi_dot, x)
        active = {n for i, n in enumerate(problem.hard_names) if worst[i] <= 1e-7}
        assert {a.rsplit(":", 1)[0] for a in check.active} == active
    else:
        # Repaired: the result meets every hard row within its tolerance.
        _, _, worst2 = _worst_slack(problem, check.chi_dot)
        assert (worst2 >= -problem.hard_tol).all()
        assert check.violated


@settings(max_examples=150, deadline=None)
@given(
    J=R.jacobians(),
    v_unit=R.normals(3, 1.0),
    chi=R.chis_inside(),
    prev=R.normals(6, 0.5),
    speed=st.sampled_from([1.0, 30.0, 300.0]),
    odd=st.booleans(),
)
def test_free_minimiser_is_the_qp_solution_when_no_row_binds(
    J: np.ndarray, v_unit: np.ndarray, chi: np.ndarray, prev: np.ndarray, speed: float, odd: bool
) -> None:
    # Against an independent solve (DAQP through qpsolvers, which takes no shortcut): when
    # the unconstrained minimiser meets every row it is the solution; when it does not,
    # the shortcut declines (slow references push rows into play). With the acceleration
    # box and the second cost, or neither.
    problem = build(J, v_unit * speed, chi, prev, 0.002, R.limits(accel=odd), WEIGHTS[int(odd)])
    x, free = free_minimiser(problem.P, problem.q, problem.A, problem.l, problem.u)
    x_unc = np.linalg.solve(problem.P, -problem.q)
    ax = problem.A @ x_unc
    inside = bool((ax >= problem.l - 1e-9).all() and (ax <= problem.u + 1e-9).all())
    if free:
        # Stationarity P x + q = 0 to rounding (P is ill-conditioned, ~1e8, so x itself is
        # only determined to ~1e-8 relative in its weak directions).
        scale = np.linalg.norm(problem.P) * np.linalg.norm(x) + np.linalg.norm(problem.q)
        assert np.linalg.norm(problem.P @ x + problem.q) <= 1e-12 * scale
        ref = make_solver("qpsolvers:daqp").solve(problem)
        np.testing.assert_allclose(x, ref.chi_dot, rtol=1e-6, atol=1e-7)
        assert make_solver("daqp").solve(problem).iterations == 0
    else:
        ax_x = problem.A @ x
        assert not inside or not ((ax_x >= problem.l).all() and (ax_x <= problem.u).all())


def test_free_minimiser_declines_an_indefinite_cost() -> None:
    P = np.eye(6)
    P[2, 2] = -1.0
    A = np.eye(6)
    _, free = free_minimiser(P, np.ones(6), A, -np.ones(6) * 10, np.ones(6) * 10)
    assert not free
