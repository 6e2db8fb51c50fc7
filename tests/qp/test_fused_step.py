"""``FusedStep.step``: the whole control step as one compiled call (FK and ∂p/∂χ, build,
solve, check, χ + χ̇ dt, its motors, the governor's verdict) against the separate calls it
replaces: ``kinematics.tip_and_position_jacobian_chi``, ``FusedStep.solve`` and the dual
backend on ``qp.build``, NumPy's χ + χ̇ dt, ``kinematics.motors_from_chi`` and the loop's
``govern``; on random states inside, at and beyond the limits with every kind of row
active, along a warm trajectory, and with invalid input."""

from __future__ import annotations

import math

import numpy as np
import pytest

import kinematics
import qp
from qp.compiled import step_keeps_rows
from qp.fused import CODE_INVALID, CODE_LIMITED, CODE_OK, CODE_SCALED, FusedStep
from qp.solvers import DualSolver

DT_S = 0.002
ATOL = 1e-9
PARAMS = kinematics.ManipulatorParams()


def _limits(accel: bool) -> qp.StepLimits:
    return qp.StepLimits(
        position=qp.Rows.of(kinematics.limit_rows(PARAMS)),
        velocity=qp.Rows.of(kinematics.motor_speed_rows(PARAMS)),
        accel_max=(20.0, 400.0, 30.0, 30.0, 30.0, 30.0) if accel else None,
        margin_time_s=0.05,
    )


def _weights() -> qp.Weights:
    return qp.Weights(
        task_weight=(1.0, 1.0, 1.0),
        damping=1e-4,
        smoothing=1e-3,
        centering=1e-2,
        centering_rate_per_s=1.0,
        chi_rest=(0.0, 60.0, 0.0, 0.0, 0.0, 0.0),
        scale=(1.0,) * 6,
        centering_scale=None,
    )


def _random_chi(rng: np.random.Generator) -> np.ndarray:
    """Inside the joint box and the bending polygons, near their edges, or a little beyond."""
    bend = PARAMS.theta_max_rad * rng.uniform(0.0, 1.03, size=2)
    ang = rng.uniform(-math.pi, math.pi, size=2)
    return np.array(
        [
            rng.uniform(-1.02, 1.02) * math.pi,
            rng.uniform(-2.0, 202.0),
            bend[0] * math.cos(ang[0]),
            bend[0] * math.sin(ang[0]),
            bend[1] * math.cos(ang[1]),
            bend[1] * math.sin(ang[1]),
        ]
    )


def _rows(lim: qp.StepLimits) -> tuple[kinematics.LinearRows, kinematics.LinearRows]:
    p, v = lim.position, lim.velocity
    return (
        kinematics.LinearRows(p.names, p.A, p.lower, p.upper),
        kinematics.LinearRows(v.names, v.A, v.lower, v.upper),
    )


def _check_one(
    one: FusedStep,
    split: FusedStep,
    dual: DualSolver,
    chi: np.ndarray,
    xdot: np.ndarray,
    prev: np.ndarray,
) -> qp.StepResult:
    code = one.step(chi, xdot, prev, DT_S)
    tip, J = kinematics.tip_and_position_jacobian_chi(PARAMS, chi)
    # The FK inside the call is the same compiled code: the same bits.
    assert np.array_equal(one.tip, tip)
    assert np.array_equal(one.jacobian, J)
    res = one.result()
    brief = one.brief()  # the controller's common-cycle answer: result() without its object
    if brief is None:
        assert code > CODE_LIMITED or "brake" in res.reason
    else:
        x, status, active, it, _ = brief
        assert code <= CODE_LIMITED and res.reason == "" and res.violated == ()
        assert (status, active, it) == (res.status.name, res.active, res.iterations)
        assert np.array_equal(x, res.chi_dot) and x is not one.chi_dot
    ref = split.solve(J, xdot, chi, prev, DT_S)
    assert res[1:5] == ref[1:5], (res, ref)
    assert res.reason == ref.reason
    assert np.array_equal(res.chi_dot, ref.chi_dot)
    if code > CODE_SCALED:  # solved on the reference path by result(): the views are not it
        assert not one.governed
        return res
    assert np.array_equal(one.chi_dot, res.chi_dot)
    # The reference path, its warm set carried along the same states (a cold start may end
    # ~1e-9 away on these ill-conditioned draws).
    ref_dual = dual.solve(qp.build(J, xdot, chi, prev, DT_S, one.limits, one.weights))
    np.testing.assert_allclose(res.chi_dot, ref_dual.chi_dot, rtol=0, atol=ATOL)
    nxt = chi + res.chi_dot * DT_S
    assert np.array_equal(one.chi_next, nxt)
    m = kinematics.motors_from_chi(PARAMS, nxt)
    np.testing.assert_allclose(one.motors, m, rtol=0, atol=1e-12 * max(1.0, abs(m).max()))
    pos, vel = _rows(one.limits)
    keeps = step_keeps_rows(pos.A, pos.lower, pos.upper, vel.A, vel.lower, vel.upper,
                            chi, res.chi_dot, DT_S)  # fmt: skip
    assert one.governed == keeps
    if one.governed:
        from service.control.safety import govern  # the loop's governor passes χ̇ unchanged

        g = govern(chi, res.chi_dot, DT_S, pos, vel)
        assert (g.alpha, g.limiting) == (1.0, None)
        assert g.chi_dot is res.chi_dot
    return res


def _check_given_j(withj: FusedStep, chi: np.ndarray, xdot: np.ndarray, prev: np.ndarray) -> None:
    """The J-given variant (the loop's) against solve on the same J, another J than the
    model's included (the FK is not run)."""
    _, J = kinematics.tip_and_position_jacobian_chi(PARAMS, chi)
    for Jx in (J, 1.01 * J):
        split = FusedStep(withj.limits, withj.weights)
        split._state[:] = withj._state  # the same warm set
        code = withj.step(chi, xdot, prev, DT_S, J=Jx)
        res, ref = withj.result(), split.solve(Jx, xdot, chi, prev, DT_S)
        assert res[1:5] == ref[1:5] and res.reason == ref.reason
        assert np.array_equal(res.chi_dot, ref.chi_dot)
        if code <= CODE_SCALED:
            assert np.array_equal(withj.chi_dot, ref.chi_dot)
            assert np.array_equal(withj.jacobian, Jx)


@pytest.mark.parametrize("accel", [False, True])
def test_one_call_matches_the_separate_calls_with_every_kind_of_row_active(accel: bool) -> None:
    rng = np.random.default_rng(220 + accel)
    lim, w = _limits(accel), _weights()
    one, split, dual = FusedStep(lim, w, params=PARAMS), FusedStep(lim, w), DualSolver()
    withj = FusedStep(lim, w, params=PARAMS)
    kinds: set[str] = set()
    codes: set[qp.Status] = set()
    governed = 0
    for i in range(600):
        chi = _random_chi(rng)
        if i % 3:
            xdot = rng.normal(size=3) * 10 ** rng.uniform(0, 3.3)
            prev = rng.normal(size=6) * rng.uniform(0, 2)
        else:  # slow, from rest, near χ_rest (the centering pull small): no row active
            chi = np.array([0.0, 60.0, 0.0, 0.0, 0.0, 0.0]) + 1e-3 * rng.normal(size=6)
            xdot = rng.normal(size=3) * 10 ** rng.uniform(-2, -0.5)
            prev = np.zeros(6)
        res = _check_one(one, split, dual, chi, xdot, prev)
        if i % 5 == 0:
            _check_given_j(withj, chi, xdot, prev)
        codes.add(res.status)
        governed += one.governed
        kinds |= {n.split(":")[0] + ":" + n.split(":")[1].split("_")[0] for n in res.active}
    assert {qp.Status.OK, qp.Status.LIMITED} <= codes
    prefixes = {k.split(":")[0] for k in kinds}
    assert {"pos", "vel"} | ({"acc"} if accel else set()) <= prefixes
    bodies = {k.split(":")[1] for k in kinds if k.startswith("pos:")}
    assert {"phi", "d", "seg1", "stroke"} <= bodies or {"phi", "seg1", "stroke"} <= bodies
    assert 0 < governed < 600


def test_one_call_follows_a_warm_trajectory() -> None:
    # The loop's case: consecutive cycles share the warm set and χ̇_prev is the last
    # output (the view the call writes into: it must be read before it is overwritten).
    rng = np.random.default_rng(7)
    lim, w = _limits(True), _weights()
    one, split = FusedStep(lim, w, params=PARAMS), FusedStep(lim, w)
    chi = kinematics.solve_ik(PARAMS, kinematics.default_cube_center_mm(PARAMS)).chi
    prev_split = np.zeros(6)
    prev_view = np.zeros(6)
    limited = 0
    for i in range(400):
        xdot = 200.0 * rng.normal(size=3)
        code = one.step(chi, xdot, prev_view if i else np.zeros(6), DT_S)
        _, J = kinematics.tip_and_position_jacobian_chi(PARAMS, chi)
        ref = split.solve(J, xdot, chi, prev_split, DT_S)
        assert np.array_equal(one.chi_dot, ref.chi_dot)
        assert one.result()[1:5] == ref[1:5]
        limited += code == CODE_LIMITED
        chi = one.chi_next.copy()
        prev_split = ref.chi_dot
        prev_view = one.chi_dot  # the output view itself, as a caller may pass it
    assert limited > 50


@pytest.mark.parametrize("field", ["xdot_ref", "chi", "chi_dot_prev", "dt_s"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_input_gives_invalid_and_zero_velocity(field: str, bad: float) -> None:
    rng = np.random.default_rng(1)
    one = FusedStep(_limits(True), _weights(), params=PARAMS)
    args: dict[str, object] = {
        "chi": _random_chi(rng) * 0.5,
        "xdot_ref": rng.normal(size=3),
        "chi_dot_prev": rng.normal(size=6),
        "dt_s": DT_S,
    }
    if field == "dt_s":
        args[field] = bad
    else:
        a = np.array(args[field])
        a.flat[0] = bad
        args[field] = a
    assert one.step(**args) == CODE_INVALID  # type: ignore[arg-type]
    assert not one.governed
    res = one.result()
    assert res.status is qp.Status.INVALID
    assert np.array_equal(res.chi_dot, np.zeros(6))
    assert field.split("_s")[0] in res.reason
    ok = one.step(_random_chi(rng) * 0.5, np.zeros(3), np.zeros(6), DT_S)
    assert ok in (CODE_OK, CODE_LIMITED)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("J", np.zeros((3, 5))),
        ("xdot_ref", np.zeros(4)),
        ("chi", np.zeros(5)),
        ("chi", [0.0, 60.0, 0.0, 0.0, 0.0, 0.0]),
        ("chi_dot_prev", np.zeros(6, dtype=np.float32)),
        ("dt_s", 0.0),
        ("dt_s", "fast"),
    ],
)
def test_malformed_input_gives_what_solve_gives(field: str, value: object) -> None:
    rng = np.random.default_rng(2)
    lim, w = _limits(False), _weights()
    one, split = FusedStep(lim, w, params=PARAMS), FusedStep(lim, w)
    args: dict[str, object] = {
        "chi": np.array([0.1, 60.0, 0.2, -0.1, 0.3, 0.1]),
        "xdot_ref": rng.normal(size=3),
        "chi_dot_prev": np.zeros(6),
        "dt_s": DT_S,
    }
    args[field] = value
    one.step(**args)  # type: ignore[arg-type]
    res = one.result()
    if field == "J":  # the J-given variant: the reference build names it
        ref = split.solve(**args)  # type: ignore[arg-type]
        assert res.status is qp.Status.INVALID and res.reason == ref.reason
        return
    try:
        _, J = kinematics.tip_and_position_jacobian_chi(PARAMS, args["chi"])  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:  # a χ the FK refuses: its reason
        assert res.status is qp.Status.INVALID
        assert res.reason == str(exc)
        return
    ref = split.solve(J, **args)  # type: ignore[arg-type]
    assert res[1:5] == ref[1:5]
    assert res.reason == ref.reason
    np.testing.assert_allclose(res.chi_dot, ref.chi_dot, rtol=0, atol=ATOL)


def test_step_needs_the_params() -> None:
    with pytest.raises(RuntimeError, match="params"):
        FusedStep(_limits(False), _weights()).step(np.zeros(6), np.zeros(3), np.zeros(6), DT_S)
