"""The safety property: whatever the configuration, speed request and cycle time, the step
never takes χ past a hard limit (beyond the documented 1e-9) and never breaks a velocity
row; with the real kinematics rows and Jacobians as well as with the test rows."""

from __future__ import annotations

import numpy as np
import qp_test_rows as R
from hypothesis import given, settings
from hypothesis import strategies as st
from qp_test_rows import plain_weights

import kinematics
from qp import Rows, Status, StepLimits, build, make_solver

NORMAL_SPEED_MM_S = 10.0
POS_TOL = 1e-9
SAFE_BACKENDS = ("daqp", "osqp")
SOLVERS = {name: make_solver(name) for name in SAFE_BACKENDS}
PARAMS = kinematics.ManipulatorParams()
KIN_POS = Rows.of(kinematics.limit_rows(PARAMS))
KIN_VEL = Rows.of(kinematics.motor_speed_rows(PARAMS))
ACT = kinematics.actuation_matrix(PARAMS)
STROKE_MAX = np.array([PARAMS.stroke_max_mm[0]] * 4 + [PARAMS.stroke_max_mm[1]] * 16)


def _assert_safe(pos: Rows, vel: Rows, chi: np.ndarray, chi_dot: np.ndarray, dt: float) -> None:
    before = pos.A @ chi
    after = pos.A @ (chi + chi_dot * dt)
    # never beyond a bound, and a bound already broken never gets worse
    assert (after <= np.maximum(pos.upper, before) + POS_TOL).all()
    assert (after >= np.minimum(pos.lower, before) - POS_TOL).all()
    rate = vel.A @ chi_dot
    assert (rate <= vel.upper + 1e-9).all() and (rate >= vel.lower - 1e-9).all()


# Any direction, up to 100x the normal speed.
requests = st.builds(
    lambda direction, speed: direction * speed,
    R.directions(),
    R.floats(0.0, 100.0 * NORMAL_SPEED_MM_S),
)


@settings(max_examples=150, deadline=None)
@given(
    inside=R.chis_inside(),
    scale=st.sampled_from([0.3, 0.9, 1.0, 1.002, 1.02]),
    J=R.jacobians(),
    request=requests,
    prev=st.builds(np.multiply, R.normals(6, 1.0), st.just(np.array([0.5, 10, 1, 1, 1, 1]))),
    dt=st.floats(0.0005, 0.02),
    accel=st.booleans(),
    margin=st.sampled_from([0.0, 0.05]),
)
def test_step_never_leaves_a_limit_test_rows(
    inside: np.ndarray,
    scale: float,
    J: np.ndarray,
    request: np.ndarray,
    prev: np.ndarray,
    dt: float,
    accel: bool,
    margin: float,
) -> None:
    lim = R.limits(accel=accel, margin_time_s=margin)
    chi = R.push_out(inside, scale)
    p = build(J, request, chi, prev, dt, lim, plain_weights())
    for name, solver in SOLVERS.items():
        res = solver.solve(p)
        assert res.status in (Status.OK, Status.LIMITED, Status.SCALED), (name, res)
        _assert_safe(lim.position, lim.velocity, chi, res.chi_dot, dt)


# A configuration inside the real limits: the box of φ, d and |u_t| ≤ θ_max (both segments'
# θ_max are equal), pulled inside the limit rows.
assert PARAMS.theta_max_rad[0] == PARAMS.theta_max_rad[1]
KIN_BOX = (PARAMS.phi_range_rad, PARAMS.d_range_mm, PARAMS.theta_max_rad[0])
KIN_CENTRE = np.array([0.5 * sum(PARAMS.phi_range_rad), 0.5 * sum(PARAMS.d_range_mm), 0, 0, 0, 0])


@settings(max_examples=60, deadline=None)
@given(
    inside=R.chis_inside(KIN_POS, KIN_BOX),
    scale=st.sampled_from([0.5, 1.0, 1.005]),
    request=requests,
    prev=R.normals(6, 0.5),
    dt=st.floats(0.0005, 0.02),
    accel=st.booleans(),
)
def test_step_never_leaves_a_limit_real_kinematics(
    inside: np.ndarray, scale: float, request: np.ndarray, prev: np.ndarray, dt: float, accel: bool
) -> None:
    lim = StepLimits(
        position=KIN_POS,
        velocity=KIN_VEL,
        accel_max=(5.0, 100.0, 5.0, 5.0, 5.0, 5.0) if accel else None,
    )
    chi = R.push_out(inside, scale, KIN_CENTRE)
    J = kinematics.position_jacobian_chi(PARAMS, chi)
    p = build(J, request, chi, prev, dt, lim, plain_weights())
    q_before = ACT @ chi
    for name, solver in SOLVERS.items():
        res = solver.solve(p)
        assert res.status in (Status.OK, Status.LIMITED, Status.SCALED), (name, res)
        _assert_safe(KIN_POS, KIN_VEL, chi, res.chi_dot, dt)
        q_after = ACT @ (chi + res.chi_dot * dt)
        # every backbone stroke stays in range (or, if already out, gets no worse)
        assert (np.abs(q_after) <= np.maximum(STROKE_MAX, np.abs(q_before)) + POS_TOL).all()


def test_closed_loop_run_into_a_limit_stays_inside() -> None:
    """Integrate χ with the step while the task keeps pushing past the bending limit."""
    lim = StepLimits(position=KIN_POS, velocity=KIN_VEL, margin_time_s=0.05)
    solver = make_solver("daqp")
    chi = np.array([0.0, 60.0, 0.0, 0.0, 0.0, 0.0])
    prev = np.zeros(6)
    dt = 0.005
    statuses = set()
    for _ in range(1000):
        J = kinematics.position_jacobian_chi(PARAMS, chi)
        res = solver.solve(
            build(J, np.array([100.0, 0.0, 0.0]), chi, prev, dt, lim, plain_weights())
        )
        statuses.add(res.status)
        chi = chi + res.chi_dot * dt
        prev = res.chi_dot
        v = KIN_POS.A @ chi
        assert (v <= KIN_POS.upper + POS_TOL).all() and (v >= KIN_POS.lower - POS_TOL).all()
    assert Status.LIMITED in statuses  # it did reach a limit and was held there


def test_a_daqp_refusal_at_a_degenerate_vertex_is_solved_exactly() -> None:
    # Found by the property above: a configuration pushed 0.5 % past a position row, with an
    # acceleration box, where that row and the box's edges are nearly dependent. DAQP says
    # infeasible (exitflag -1) though zero velocity meets every row; the primal active-set
    # fallback cycled there, so the step came back INFEASIBLE with zero velocity.
    inside = np.array([0.0, 100.0, 0.6907211981907982, 1.3814423963815965, 0.3453605990953991, 0.0])
    lim = StepLimits(position=KIN_POS, velocity=KIN_VEL, accel_max=(5.0, 100.0, 5.0, 5.0, 5.0, 5.0))
    chi = R.push_out(inside, 1.005, KIN_CENTRE)
    J = kinematics.position_jacobian_chi(PARAMS, chi)
    request = np.array([35.11964988142908, 54.695614012513275, 0.0])
    prev = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0])
    p = build(J, request, chi, prev, 0.015625, lim, plain_weights())
    res = SOLVERS["daqp"].solve(p)
    assert res.status is Status.LIMITED, res
    _assert_safe(KIN_POS, KIN_VEL, chi, res.chi_dot, 0.015625)
    assert np.abs(res.chi_dot).max() > 0.5  # a real step, not the zero of a refusal

    # Optimal: no feasible point costs less; OSQP's feasible answer is one such point.
    def cost(x: np.ndarray) -> float:
        return float(0.5 * x @ p.P @ x + p.q @ x)

    other = make_solver("osqp").solve(p)
    _assert_safe(KIN_POS, KIN_VEL, chi, other.chi_dot, 0.015625)
    assert cost(res.chi_dot) <= cost(other.chi_dot) + 1e-9
