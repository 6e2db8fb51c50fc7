"""build(): the cost, every constraint row, validation, and INVALID input handling."""

from __future__ import annotations

import numpy as np
import pytest
import qp_test_rows as R
from qp_test_rows import plain_weights

from qp import Problem, Rows, Status, StepLimits, Weights, build, make_solver

BACKENDS = ("daqp", "osqp", "qpsolvers:osqp", "qpsolvers:daqp")
RNG_SEED = 7


def _problem(
    limits: StepLimits | None = None, weights: Weights | None = None, dt: float = 0.01
) -> tuple[Problem, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(RNG_SEED)
    J = R.random_jacobian(rng)
    chi = np.array([0.0, 30.0, 0.1, -0.1, 0.2, 0.05])
    v = np.array([3.0, -2.0, 1.0])
    p = build(J, v, chi, np.zeros(6), dt, limits or R.limits(), weights or plain_weights())
    return p, J, v


def test_rows_validation_names_the_field() -> None:
    A = np.eye(6)[:2]
    with pytest.raises(ValueError, match="lower > upper"):
        Rows(("a", "b"), A, np.array([1.0, 0.0]), np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="unique"):
        Rows(("a", "a"), A, np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match="shape"):
        Rows(("a",), A, np.zeros(1), np.ones(1))
    with pytest.raises(ValueError, match="all-zero"):
        Rows(("a",), np.zeros((1, 6)), np.zeros(1), np.ones(1))
    with pytest.raises(ValueError, match="NaN"):
        Rows(("a",), A[:1], np.array([np.nan]), np.ones(1))
    with pytest.raises(ValueError, match="finite"):
        Rows(("a",), np.full((1, 6), np.inf), np.zeros(1), np.ones(1))
    ok = Rows(("a",), A[:1], np.array([-np.inf]), np.array([np.inf]))
    assert ok.m == 1 and not ok.A.flags.writeable


def test_weights_and_limits_validation() -> None:
    with pytest.raises(ValueError, match="damping"):
        plain_weights(damping=0.0)
    with pytest.raises(ValueError, match="task_weight"):
        plain_weights(task_weight=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="chi_rest"):
        plain_weights(centering=1.0)
    with pytest.raises(ValueError, match="smoothing"):
        plain_weights(smoothing=float("nan"))
    with pytest.raises(ValueError, match="zero velocity"):
        StepLimits(velocity=Rows(("v",), np.eye(6)[:1], np.array([0.5]), np.array([1.0])))
    with pytest.raises(ValueError, match="accel_max"):
        StepLimits(accel_max=(1.0, 1.0, 1.0, 1.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="margin_time_s"):
        StepLimits(margin_time_s=-1.0)
    with pytest.raises(ValueError, match="position_tolerance"):
        StepLimits(position_tolerance=0.0)


def test_cost_matrices_are_the_documented_ones() -> None:
    w = plain_weights(
        task_weight=(1.0, 2.0, 3.0),
        damping=0.01,
        smoothing=0.5,
        centering=0.2,
        centering_rate_per_s=4.0,
        chi_rest=(0.0, 10.0, 0.0, 0.0, 0.0, 0.0),
    )
    rng = np.random.default_rng(1)
    J = R.random_jacobian(rng)
    chi = np.array([0.1, 20.0, 0.1, 0.0, 0.0, 0.1])
    prev = rng.normal(0, 0.1, 6)
    v = np.array([1.0, 2.0, 3.0])
    p = build(J, v, chi, prev, 0.01, R.limits(), w)
    W = np.diag([1.0, 2.0, 3.0])
    np.testing.assert_allclose(p.P, J.T @ W @ J + (0.01 + 0.5 + 0.2) * np.eye(6))
    rest = np.array(w.chi_rest)
    np.testing.assert_allclose(p.q, -J.T @ W @ v - 0.5 * prev - 0.2 * 4.0 * (rest - chi))
    assert p.A.shape == (len(p.names), 6) and p.l.shape == p.u.shape == (len(p.names),)
    np.testing.assert_array_equal(p.A[:6], np.eye(6))


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_active_constraint_equals_damped_least_squares(backend: str) -> None:
    w = plain_weights(task_weight=(1.0, 0.5, 2.0), damping=1e-2, smoothing=0.1)
    rng = np.random.default_rng(3)
    J = R.random_jacobian(rng)
    chi = np.array([0.0, 30.0, 0.1, -0.1, 0.2, 0.05])
    prev = rng.normal(0.0, 0.01, 6)
    v = np.array([0.5, -0.3, 0.4])  # slow: no row is anywhere near active
    p = build(J, v, chi, prev, 0.01, R.limits(), w)
    res = make_solver(backend).solve(p)
    W = np.diag(w.task_weight)
    closed = np.linalg.solve(J.T @ W @ J + (1e-2 + 0.1) * np.eye(6), J.T @ W @ v + 0.1 * prev)
    assert res.status is Status.OK, res
    assert res.active == () and res.violated == ()
    np.testing.assert_allclose(res.chi_dot, closed, rtol=1e-7, atol=1e-9)


def test_margin_ramp_bounds_the_approach_rate() -> None:
    lim = R.limits(margin_time_s=0.1)
    chi = np.array([0.0, 59.0, 0.0, 0.0, 0.0, 0.0])  # 1 mm below the d upper bound
    for dt in (0.002, 0.02, 0.5):
        p = build(np.eye(3, 6), np.zeros(3), chi, np.zeros(6), dt, lim, plain_weights())
        i = p.hard_names.index("pos:d")
        tau = max(0.1, dt)
        assert p.hard_upper[i] == pytest.approx(1.0 / tau)
        assert p.hard_lower[i] == pytest.approx(-59.0 / tau)
        # the merged coordinate box takes the tighter of the d row and the feed speed row
        assert p.u[1] == pytest.approx(min(1.0 / tau, R.MOTOR_SPEED_MAX[1]))


def test_row_already_broken_allows_only_motion_back() -> None:
    chi = np.array([0.0, 61.0, 0.0, 0.0, 0.0, 0.0])  # 1 mm beyond the d upper bound
    v_out = np.array([0.0, 0.0, 50.0])  # the task pushes further out along the feed
    J = np.zeros((3, 6))
    J[2, 1] = 1.0
    J[0, 2] = J[1, 3] = J[0, 4] = J[1, 5] = 50.0
    p = build(J, v_out, chi, np.zeros(6), 0.01, R.limits(), plain_weights())
    i = p.hard_names.index("pos:d")
    assert p.hard_upper[i] == 0.0
    res = make_solver("daqp").solve(p)
    assert res.status is Status.LIMITED and "pos:d:upper" in res.active
    assert res.chi_dot[1] == pytest.approx(0.0, abs=1e-12)
    back = build(J, -v_out, chi, np.zeros(6), 0.01, R.limits(), plain_weights())
    res_back = make_solver("daqp").solve(back)
    assert res_back.chi_dot[1] < -1.0  # moving back is allowed, at speed


def test_acceleration_box_and_braking_priority() -> None:
    lim = R.limits(accel=True, margin_time_s=0.0)
    J = R.random_jacobian(np.random.default_rng(2))
    chi = np.array([0.0, 30.0, 0.0, 0.0, 0.0, 0.0])
    prev = np.array([0.0, 10.0, 0.0, 0.0, 0.0, 0.0])
    p = build(J, np.zeros(3), chi, prev, 0.01, lim, plain_weights())
    assert not p.braking
    res = make_solver("daqp").solve(p)
    # a_max(d) = 100 mm/s², so one 10 ms cycle can shed at most 1 mm/s
    assert res.chi_dot[1] == pytest.approx(9.0, abs=1e-9)
    assert "acc:d:lower" in res.active
    # 0.05 mm before the feed limit at 10 mm/s: the box cannot stop in time, so it yields
    near = np.array([0.0, 59.95, 0.0, 0.0, 0.0, 0.0])
    pb = build(J, np.zeros(3), near, prev, 0.01, lim, plain_weights())
    assert pb.braking
    rb = make_solver("daqp").solve(pb)
    assert near[1] + rb.chi_dot[1] * 0.01 <= 60.0 + 1e-9
    assert "brake" in rb.reason


@pytest.mark.parametrize("backend", (*BACKENDS, "pinv"))
@pytest.mark.parametrize("field", ("J", "xdot_ref", "chi", "chi_dot_prev", "dt_s"))
@pytest.mark.parametrize("bad", (np.nan, np.inf))
def test_non_finite_input_gives_invalid_and_zero_velocity(
    backend: str, field: str, bad: float
) -> None:
    rng = np.random.default_rng(0)
    args: dict[str, object] = {
        "J": R.random_jacobian(rng),
        "xdot_ref": np.ones(3),
        "chi": np.array([0.0, 30.0, 0.0, 0.0, 0.0, 0.0]),
        "chi_dot_prev": np.zeros(6),
        "dt_s": 0.01,
    }
    value = args[field]
    if isinstance(value, np.ndarray):
        value = value.copy()
        value.flat[0] = bad
    else:
        value = bad
    args[field] = value
    p = build(limits=R.limits(), weights=plain_weights(), **args)  # type: ignore[arg-type]
    assert not p.valid and field in p.reason
    res = make_solver(backend).solve(p)
    assert res.status is Status.INVALID
    np.testing.assert_array_equal(res.chi_dot, np.zeros(6))


@pytest.mark.parametrize("backend", ("daqp", "pinv"))
def test_malformed_input_gives_invalid(backend: str) -> None:
    p = build(
        np.zeros((2, 6)), np.zeros(3), np.zeros(6), np.zeros(6), 0.01, R.limits(), plain_weights()
    )
    assert "J must have shape" in p.reason
    assert make_solver(backend).solve(p).status is Status.INVALID
    p2 = build(
        np.zeros((3, 6)), np.zeros(3), np.zeros(6), np.zeros(6), 0.0, R.limits(), plain_weights()
    )
    assert "dt_s" in p2.reason


def test_make_solver_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="solver name"):
        make_solver("cplex")
    with pytest.raises(ValueError, match="not available"):
        make_solver("qpsolvers:no_such_backend")


def test_margin_ramp_follows_the_cycle_time() -> None:
    # One StepLimits shared across cycle times (τ = 0 ramps at 1/dt): each build must match
    # a build on fresh limits, whatever dt the previous build used.
    shared = R.limits(margin_time_s=0.0)
    rng = np.random.default_rng(3)
    J = R.random_jacobian(rng)
    chi = np.array([0.0, 30.0, 0.1, -0.1, 0.2, 0.05])
    v = np.array([3.0, -2.0, 1.0])
    for dt in (0.002, 0.01, 0.002, 0.05):
        got = build(J, v, chi, np.zeros(6), dt, shared, plain_weights())
        want = build(J, v, chi, np.zeros(6), dt, R.limits(margin_time_s=0.0), plain_weights())
        np.testing.assert_array_equal(got.l, want.l)
        np.testing.assert_array_equal(got.u, want.u)
        np.testing.assert_array_equal(got.hard_lower, want.hard_lower)
        np.testing.assert_array_equal(got.hard_upper, want.hard_upper)
    # The position rows' rate bounds scale with 1/dt: halving dt doubles them.
    a = build(J, v, chi, np.zeros(6), 0.01, shared, plain_weights())
    b = build(J, v, chi, np.zeros(6), 0.005, shared, plain_weights())
    mp = shared.position.m
    np.testing.assert_allclose(b.hard_upper[:mp], 2.0 * a.hard_upper[:mp])
