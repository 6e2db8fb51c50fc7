"""Virtual fixtures in the QP: rows, priorities, feasibility and what the commanded model
does, on random fixtures, start states (inside and outside), references and cycle times."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import kinematics as k
import qp
from qp.fixtures import (
    DRIFT_MAX_MM_S,
    PULL_MAX_MM_S,
    PULL_WEIGHT,
    Fixture,
    FixtureSet,
    binding_fixture,
    clip_scale,
)

P = k.ManipulatorParams()
WEIGHTS = qp.Weights(
    task_weight=(1.0, 1.0, 1.0),
    damping=1e-4,
    smoothing=1e-3,
    centering=1e-2,
    centering_rate_per_s=1.0,
    chi_rest=(0.0, P.d_home_mm, 0.0, 0.0, 0.0, 0.0),
    scale=(1.0, 1e-4, 1.0, 1.0, 1.0, 1.0),
    centering_scale=(1.0, 0.0, 1.0, 1.0, 1.0, 1.0),
)


def _limits(accel: bool) -> qp.StepLimits:
    return qp.StepLimits(
        position=qp.Rows.of(k.limit_rows(P)),
        velocity=qp.Rows.of(k.motor_speed_rows(P)),
        accel_max=(20.0, 400.0, 20.0, 20.0, 20.0, 20.0) if accel else None,
    )


LIMITS = {False: _limits(False), True: _limits(True)}
SOLVER = qp.make_solver("daqp")
DUAL = qp.make_solver("dual")


def _step(
    fs: FixtureSet, chi: np.ndarray, prev: np.ndarray, v_ref: np.ndarray, dt: float, accel: bool
) -> tuple[qp.StepResult, qp.Problem]:
    J = k.position_jacobian_chi(P, chi)
    limits = LIMITS[accel]
    problem = qp.build(J, v_ref, chi, prev, dt, limits, WEIGHTS)
    fr = fs.rows(chi, None, 1.0 / max(limits.margin_time_s, dt))
    problem = qp.append_rows(problem, fr.names, fr.G, fr.ramp, PULL_WEIGHT)
    return SOLVER.solve(problem), problem


def fx(
    name: str, kind: str, side: str, points: object, margin: float = 0.0, **kw: object
) -> Fixture:
    """A Fixture with the tube polygon's 8 sides and the joint rows' ramp unless given."""
    n_sides = kw.pop("n_sides", 8)
    ramp_s = kw.pop("ramp_s", None)
    return Fixture(name, kind, side, points, margin, n_sides, ramp_s, **kw)  # type: ignore[arg-type]


def _dual_agrees(res: qp.StepResult, problem: qp.Problem) -> None:
    """The compiled dual active set solves the same problem (fixture rows included) as
    DAQP's path, when that path solved this problem (not its widened retry: another one):
    the same point to 1e-6, or else a point that meets every row at no higher a cost
    (1e-8 of it). The cost decides, not the argmin, where the argmin is not well
    determined by the arithmetic or DAQP's path did not certify it:

    * DAQP refused the problem (reason "daqp exitflag …": a degenerate vertex of many
      fixture rows, called infeasible even widened), and its fallback (OSQP refined by
      ``refine_active_set``, that refinement from zero, or a repaired iterate) is feasible
      but not certified optimal. At the vertex of
      ``test_the_dual_solves_a_degenerate_vertex_daqp_refuses`` the refinement took a
      dependent row into a full working set and stopped 0.01 rad/s short in χ̇₄, at a cost
      0.031 above the minimiser the dual found (a KKT point: test_dual_active_set.py).
    * An ill-conditioned vertex: with nearly dependent rows at their bounds (smallest
      singular value of the working set 1e-3 … 1e-8 of the largest) the minimiser moves by
      the rows' rounding (1e-11 of their terms) over that singular value; answers were
      seen 2.6e-6 … 6e-6 apart, both KKT points to 1e-11, the costs equal to 1e-10 of
      them or the dual's the lower.

    P is positive definite, so the minimiser is unique: a lower cost among feasible
    points is the better answer."""
    if res.status is qp.Status.SCALED or "widened" in res.reason:
        return
    dual = DUAL.solve(problem)
    assert dual.status in (qp.Status.OK, qp.Status.LIMITED), dual.reason
    assert not qp.violated_rows(problem, dual.chi_dot)
    scale = max(1.0, float(np.abs(res.chi_dot).max()))
    if np.abs(dual.chi_dot - res.chi_dot).max() <= 1e-6 * scale:
        return
    norms = np.linalg.norm(problem.A, axis=1)
    if (norms <= 1e-9 * norms.max()).any():
        # A row whose normal is round-off (seen: ±4.2e-12 χ̇₁ ≤ 0 beside rows of norm 50,
        # a tube's rows at a straight segment) pins what it touches in exact arithmetic
        # (the dual: χ̇₁ = 0) and is noise to DAQP (χ̇₁ = 20); the check accepts both, and
        # the rows do not decide which is the minimiser: only feasibility is compared.
        return

    def cost(x: np.ndarray) -> float:
        return float(0.5 * x @ problem.P @ x + problem.q @ x)

    f_dual, f_ref = cost(dual.chi_dot), cost(res.chi_dot)
    assert f_dual <= f_ref + 1e-8 * max(1.0, abs(f_ref)), (dual.chi_dot, res.chi_dot, res.reason)


def box(name: str, side: str, points: object, c: object, h: object, margin: float) -> Fixture:
    return Fixture.box(name, side, points, c, h, margin, None)  # type: ignore[arg-type]


def _sd(f: Fixture, chi: np.ndarray) -> np.ndarray:
    return f.signed_distance_mm(k.body.body_points_chi(P, chi, f.points))


chis = st.tuples(
    st.floats(-1.0, 1.0),
    st.floats(40.0, 120.0),
    st.floats(0.0, 1.3),
    st.floats(-math.pi, math.pi),
    st.floats(0.0, 1.3),
    st.floats(-math.pi, math.pi),
).map(
    lambda t: np.array(
        [
            t[0],
            t[1],
            t[2] * math.cos(t[3]),
            t[2] * math.sin(t[3]),
            t[4] * math.cos(t[5]),
            t[4] * math.sin(t[5]),
        ]
    )
)
units = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: math.hypot(*v) > 0.2
)


@st.composite
def fixtures(draw: st.DrawFn, chi: np.ndarray) -> Fixture:
    """A random fixture placed near the body at ``chi``: the body may start on either side."""
    pts = k.body.body_points_chi(P, chi)
    anchor = pts[draw(st.integers(0, len(pts) - 1))]
    offset = np.array(draw(st.tuples(*[st.floats(-8.0, 8.0)] * 3)))
    points = draw(st.sampled_from(["tip", "backbone", "seg2", ["gap", "tip"]]))
    margin = draw(st.sampled_from([0.0, 0.25, 1.0]))
    kind = draw(
        st.sampled_from(
            ["half_space", "forbidden_box", "safe_box", "sphere_out", "sphere_in", "tube"]
        )
    )
    c = anchor + offset
    if kind == "half_space":
        return fx(
            "f", "half_space", "forbidden", points, margin, point_mm=tuple(c), normal=draw(units)
        )
    if kind in ("forbidden_box", "safe_box"):
        h = draw(st.tuples(*[st.floats(2.0, 40.0)] * 3))
        side = "forbidden" if kind == "forbidden_box" else "safe"
        return box("f", side, points, c, h, margin)
    if kind == "sphere_out":
        return fx(
            "f",
            "sphere",
            "forbidden",
            points,
            margin,
            center_mm=tuple(c),
            radius_mm=draw(st.floats(1.0, 20.0)),
        )
    if kind == "sphere_in":
        return fx(
            "f",
            "sphere",
            "safe",
            points,
            margin,
            center_mm=tuple(c),
            radius_mm=draw(st.floats(margin + 1.0, 60.0)),
        )
    d = np.array(draw(units))
    return fx(
        "f",
        "tube",
        "safe",
        points,
        margin * 0.2,
        radius_mm=draw(st.floats(0.5, 5.0)),
        path_mm=(tuple(c - 30 * d), tuple(c + 30 * d)),
        n_sides=8,
    )


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data(), chis, st.sampled_from([1e-3, 2e-3, 5e-3, 2e-2]), st.booleans())
def test_one_step_meets_every_fixture_row_and_names_the_binding_one(data, chi, dt, accel):  # type: ignore[no-untyped-def]
    f = data.draw(fixtures(chi))
    fs = FixtureSet(P, [f])
    v_ref = np.array(data.draw(st.tuples(*[st.floats(-60.0, 60.0)] * 3)))
    prev = np.array(data.draw(st.tuples(*[st.floats(-0.5, 0.5)] * 6)))
    res, problem = _step(fs, chi, prev, v_ref, dt, accel)
    # Always feasible: never INFEASIBLE/INVALID, every hard row (fixtures included) met.
    assert res.status in (qp.Status.OK, qp.Status.LIMITED, qp.Status.SCALED), (
        res.reason,
        chi,
        dt,
        accel,
    )
    assert not qp.violated_rows(problem, res.chi_dot)
    _dual_agrees(res, problem)
    m = problem.extra_rows
    G, up = problem.hard_A[-m:], problem.hard_upper[-m:]
    assert (G @ res.chi_dot <= up + problem.hard_tol[-m:]).all()
    # The named binding rows are the ones at their bound (and every row at it is named).
    gx = G @ res.chi_dot
    tol = problem.limits.active_tolerance
    at_bound = {f"{n}:upper" for n, g, u in zip(fs.row_names, gx, up, strict=True) if u - g <= tol}
    named = {a for a in res.active if a.startswith("fix:")}
    assert named == at_bound
    if named:
        assert res.status in (qp.Status.LIMITED, qp.Status.SCALED)
        assert binding_fixture(res.active) == "f"
    # First order, no point moves further into its region than it already is (the rows
    # are those linearisations): inside or outside, d/dt of the clearance ≥ −tolerance.
    P0, Js = k.body.body_points_and_jacobians_chi(P, chi, f.points)
    sd0 = f.signed_distance_mm(P0)
    h = 1e-6
    sd1 = f.signed_distance_mm(P0 + h * np.einsum("kij,j->ki", Js, res.chi_dot))
    rate = (sd1 - sd0) / h
    broken = sd0 < f.margin_mm
    if f.kind == "tube" or (f.kind == "sphere" and f.side == "safe"):
        pass  # their rows are inscribed / tangent approximations: checked by the runs below
    else:
        assert (rate[broken] >= -1e-5).all()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data(), chis, st.sampled_from([1e-3, 2e-3, 5e-3]), st.booleans())
def test_the_commanded_model_never_enters_a_forbidden_region(data, chi, dt, accel):  # type: ignore[no-untyped-def]
    """Closed in the model: each cycle asks for a tip velocity toward a target (random,
    often behind the fixture) and integrates the QP's χ̇. Points that start outside never
    get in by more than 0.01 mm (exact forward kinematics): the rows are first-order, and
    the second-order term of each cycle, ½ χ̇ᵀ∇²p χ̇ dt², is accumulated by the margin
    ramp up to τ/dt times (τ = 50 ms); points that start inside never go deeper by more
    than 0.03 mm plus 0.1 % of their depth (no ramp there takes the drift back). A
    fixture's margin_mm absorbs it (docs/fixtures.md)."""
    f = data.draw(fixtures(chi))
    fs = FixtureSet(P, [f])
    target = k.tip_position_chi(P, chi) + np.array(data.draw(st.tuples(*[st.floats(-40, 40)] * 3)))
    prev = np.zeros(6)
    sd_start = _sd(f, chi)
    worst = sd_start.copy()
    c = chi.copy()
    for _ in range(int(0.6 / dt)):
        e = target - k.tip_position_chi(P, c)
        n = float(np.linalg.norm(e))
        v_ref = e * min(20.0, 10.0 * n) / max(n, 1e-9)
        res, _ = _step(fs, c, prev, v_ref, dt, accel)
        assert res.status in (qp.Status.OK, qp.Status.LIMITED, qp.Status.SCALED), res.reason
        c = c + res.chi_dot * dt
        prev = res.chi_dot
        worst = np.minimum(worst, _sd(f, c))
    tol = 1e-2
    outside = sd_start >= 0.0
    if f.kind == "sphere" and f.side == "safe":
        tol = 2e-2  # tangent planes contain the sphere: second-order excursions, bounded
    assert (worst[outside] >= -tol).all(), (f.kind, f.side, worst, sd_start)
    # A point past its bound by more than the pull reaches has bound 0 and no ramp to take
    # the second-order drift back: it adds up over the run (seen: 0.012 mm in 0.6 s, and
    # 0.0207 mm for a tip 42.7 mm inside a plane, sliding along it at 5 ms cycles).
    # Far past the bound (tens of mm outside a safe sphere) the rows' linearisation is
    # coarser still: allow 0.1 % of the depth on top (a saved Hypothesis example: body
    # points 11-81 mm outside a safe sphere drifting past 3 × tol).
    slack = 3 * tol + 1e-3 * np.abs(sd_start[~outside])
    assert (worst[~outside] >= sd_start[~outside] - slack).all(), (f.kind, worst, sd_start)


def test_at_a_plane_the_tip_slides_along_it_and_the_status_names_the_row() -> None:
    chi = np.array([0.0, 60.0, 0.0, 0.0, 0.0, 0.0])
    tip = k.tip_position_chi(P, chi)
    wall = fx(
        "wall",
        "half_space",
        "forbidden",
        "tip",
        0.0,
        point_mm=tuple(tip + np.array([1.0, 0, 0])),
        normal=(1.0, 0.0, 0.0),
    )
    fs = FixtureSet(P, [wall])
    prev = np.zeros(6)
    c = chi.copy()
    dt = 2e-3
    for _ in range(500):  # 1 s of asking for 10 mm/s along +x and +y
        res, _ = _step(fs, c, prev, np.array([10.0, 10.0, 0.0]), dt, False)
        c, prev = c + res.chi_dot * dt, res.chi_dot
    p = k.tip_position_chi(P, c)
    assert res.status is qp.Status.LIMITED
    assert "fix:wall:tip:upper" in res.active
    assert tip[0] + 1.0 - 1e-3 <= p[0] <= tip[0] + 1.0 + 1e-3  # on the plane, not beyond
    assert p[1] - tip[1] > 8.0  # free along it


def test_start_inside_allows_any_motion_out_and_none_further_in() -> None:
    chi = np.array([0.0, 60.0, 0.2, 0.0, 0.0, 0.0])
    tip = k.tip_position_chi(P, chi)
    # The tip is 2 mm inside the forbidden side x > tip_x − 2.
    wall = fx(
        "w",
        "half_space",
        "forbidden",
        "tip",
        0.0,
        point_mm=tuple(tip - np.array([2.0, 0, 0])),
        normal=(1.0, 0.0, 0.0),
    )
    fs = FixtureSet(P, [wall])
    deeper, _ = _step(fs, chi, np.zeros(6), np.array([10.0, 0.0, 0.0]), 2e-3, False)
    J = k.position_jacobian_chi(P, chi)
    assert (J @ deeper.chi_dot)[0] <= 1e-6
    assert deeper.status is qp.Status.LIMITED and "fix:w:tip:upper" in deeper.active
    out, _ = _step(fs, chi, np.zeros(6), np.array([-10.0, 0.0, 0.0]), 2e-3, False)
    # Out at least as fast as asked (the soft pull adds to it: 2 mm in over τ = 50 ms).
    v = J @ out.chi_dot
    assert v[0] <= -10.0 + 0.05 and abs(v[1]) < 0.05 and abs(v[2]) < 0.05
    # 2 mm in is deeper than the soft pull reaches (PULL_DEPTH_MM): asked for nothing,
    # nothing moves; 0.5 mm in, the pull alone brings it out, at most at PULL_MAX_MM_S.
    still, _ = _step(fs, chi, np.zeros(6), np.zeros(3), 2e-3, False)
    assert abs((J @ still.chi_dot)[0]) < 1e-3
    near = FixtureSet(
        P,
        [
            fx(
                "w",
                "half_space",
                "forbidden",
                "tip",
                0.0,
                point_mm=tuple(tip - np.array([0.5, 0, 0])),
                normal=(1.0, 0.0, 0.0),
            )
        ],
    )
    pulled, _ = _step(near, chi, np.zeros(6), np.zeros(3), 2e-3, False)
    assert -PULL_MAX_MM_S - 1e-6 <= (J @ pulled.chi_dot)[0] < -1.0
    assert not [a for a in out.active if a.startswith("fix:")]


def _drift_run(use_rate: bool) -> tuple[float, FixtureSet, np.ndarray]:
    """2 s of a tip estimate whose correction drifts toward a plane at 10 mm/s with no
    command (the second-pass plant's smoothed correction does this on the loaded cube),
    the task holding still; returns the worst estimated tip past the plane (mm)."""
    chi = np.array([0.0, 60.0, 0.2, 0.0, 0.0, 0.0])
    tip = k.tip_position_chi(P, chi)
    wall = fx(
        "w",
        "half_space",
        "forbidden",
        "tip",
        0.25,
        point_mm=tuple(tip + np.array([2.0, 0, 0])),
        normal=(1.0, 0.0, 0.0),
    )
    fs = FixtureSet(P, [wall])
    dt, rate = 2e-3, np.array([10.0, 0.0, 0.0])
    c, prev, corr = chi.copy(), np.zeros(6), np.zeros(3)
    worst = -math.inf
    limits = LIMITS[False]
    for _ in range(1000):
        p_fb = k.tip_position_chi(P, c) + corr
        worst = max(worst, float(p_fb[0] - (tip[0] + 2.0)))
        J = k.position_jacobian_chi(P, c)
        # The task: hold the estimate where it is (no feedback term, only the rows act).
        problem = qp.build(J, np.zeros(3), c, prev, dt, limits, WEIGHTS)
        fr = fs.rows(c, p_fb, 1.0 / max(limits.margin_time_s, dt), rate if use_rate else None)
        problem = qp.append_rows(problem, fr.names, fr.G, fr.ramp, PULL_WEIGHT)
        res = SOLVER.solve(problem)
        c, prev = c + res.chi_dot * dt, res.chi_dot
        corr = corr + rate * dt
    return worst, fs, c


def test_the_estimates_own_drift_is_taken_out_of_the_rows() -> None:
    # Without the rate the rows bound only the commanded motion: the soft pull (at most
    # PULL_MAX_MM_S) loses to a 10 mm/s drift, and the estimate crosses the plane.
    worst_blind, _, _ = _drift_run(False)
    assert worst_blind > 0.5
    # With it the commanded body moves back as fast as the correction carries it in: the
    # estimate stops at the margin (0.25 mm) short of the plane.
    worst, fs, c = _drift_run(True)
    assert worst <= -0.2
    # A drift away from the bound never loosens it, and the drift taken out is capped.
    J = k.position_jacobian_chi(P, c)
    p = k.tip_position_chi(P, c)
    away = fs.rows(c, p, 20.0, np.array([-50.0, 0.0, 0.0]))
    plain = fs.rows(c, p, 20.0, None)
    assert np.array_equal(away.ramp, plain.ramp)
    fast = fs.rows(c, p, 20.0, np.array([1e4, 0.0, 0.0]))
    assert fast.ramp[0] == pytest.approx(plain.ramp[0] - DRIFT_MAX_MM_S)
    assert np.array_equal(fast.G, plain.G) and J.shape == (3, 6)


def test_no_fixture_gives_the_same_step_bit_for_bit() -> None:
    chi = np.array([0.1, 70.0, 0.3, -0.2, 0.4, 0.1])
    J = k.position_jacobian_chi(P, chi)
    problem = qp.build(J, np.array([5.0, -3.0, 2.0]), chi, np.zeros(6), 2e-3, LIMITS[True], WEIGHTS)
    same = qp.append_rows(problem, (), np.zeros((0, 6)), np.zeros(0))
    assert same is problem


def test_append_rows_refuses_malformed_and_non_finite_rows() -> None:
    chi = np.array([0.0, 60.0, 0.1, 0.0, 0.0, 0.0])
    J = k.position_jacobian_chi(P, chi)
    problem = qp.build(J, np.zeros(3), chi, np.zeros(6), 2e-3, LIMITS[False], WEIGHTS)
    bad = qp.append_rows(problem, ("a",), np.full((1, 6), np.nan), np.zeros(1))
    assert not bad.valid and "not finite" in bad.reason
    assert SOLVER.solve(bad).status is qp.Status.INVALID
    shape = qp.append_rows(problem, ("a", "b"), np.zeros((1, 6)), np.zeros(1))
    assert not shape.valid


def test_braking_anchor_yields_to_a_fixture() -> None:
    """Moving fast toward a plane with a tight acceleration box: the box's braking point
    would cross the plane, so the box widens to 0 (braking) and the plane holds."""
    chi = np.array([0.0, 60.0, 0.0, 0.0, 0.0, 0.0])
    J = k.position_jacobian_chi(P, chi)
    tip = k.tip_position_chi(P, chi)
    prev = np.linalg.pinv(J) @ np.array([0.0, 0.0, 15.0])
    wall = fx(
        "w",
        "half_space",
        "forbidden",
        "tip",
        0.0,
        point_mm=tuple(tip + np.array([0, 0, 0.01])),
        normal=(0.0, 0.0, 1.0),
    )
    fs = FixtureSet(P, [wall])
    limits = qp.StepLimits(accel_max=(1.0,) * 6)
    problem = qp.build(J, np.array([0.0, 0.0, 15.0]), chi, prev, 2e-3, limits, WEIGHTS)
    fr = fs.rows(chi, None, 1.0 / max(limits.margin_time_s, 2e-3))
    problem = qp.append_rows(problem, fr.names, fr.G, fr.upper)
    assert problem.braking
    res = SOLVER.solve(problem)
    assert not qp.violated_rows(problem, res.chi_dot)
    assert (J @ res.chi_dot)[2] <= 0.01 / 0.05 + 1e-6


def test_fixture_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="normal: must not be zero"):
        fx("a", "half_space", "forbidden", "tip", point_mm=(0, 0, 0), normal=(0, 0, 0))
    with pytest.raises(ValueError, match="radius_mm: must be finite and > 0"):
        fx("a", "sphere", "forbidden", "tip", center_mm=(0, 0, 0), radius_mm=-1.0)
    with pytest.raises(ValueError, match="side: a tube is a safe region"):
        fx("a", "tube", "forbidden", "tip", radius_mm=1.0, path_mm=((0, 0, 0), (1, 0, 0)))
    with pytest.raises(ValueError, match="path_mm: two consecutive path points coincide"):
        fx("a", "tube", "safe", "tip", radius_mm=1.0, path_mm=((0, 0, 0), (0, 0, 0)))
    with pytest.raises(ValueError, match="margin_mm"):
        fx("a", "tube", "safe", "tip", 0.5, radius_mm=0.5, path_mm=((0, 0, 0), (1, 0, 0)))
    with pytest.raises(ValueError, match="unknown body point"):
        fx("a", "sphere", "forbidden", "elbow", center_mm=(0, 0, 0), radius_mm=1.0)
    with pytest.raises(ValueError, match="names must be unique"):
        s = fx("a", "sphere", "forbidden", "tip", center_mm=(0, 0, 0), radius_mm=1.0)
        FixtureSet(P, [s, s])


def test_clip_scale_is_the_governors_rule() -> None:
    G = np.array([[1.0, 0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0, 0]])
    assert clip_scale(G, np.array([1.0, 1.0]), np.array([0.5, 0.5, 0, 0, 0, 0])) == 1.0
    assert clip_scale(G, np.array([1.0, 0.5]), np.array([2.0, 1.0, 0, 0, 0, 0])) == 0.5
    assert clip_scale(G, np.array([0.0, 1.0]), np.array([2.0, 0, 0, 0, 0, 0])) == 0.0


def test_tube_keeps_the_model_tip_within_the_radius_along_a_line() -> None:
    chi = np.array([0.0, 60.0, 0.0, 0.0, 0.0, 0.0])
    tip = k.tip_position_chi(P, chi)
    d = np.array([1.0, 1.0, 1.0]) / math.sqrt(3)
    tube = fx(
        "t", "tube", "safe", "tip", 0.0, radius_mm=0.5, path_mm=(tuple(tip), tuple(tip + 40 * d))
    )
    fs = FixtureSet(P, [tube])
    c, prev, dt = chi.copy(), np.zeros(6), 2e-3
    worst = 0.0
    for i in range(1500):
        # A reference off the path by 3 mm (sideways), moving along it at 10 mm/s.
        ref = tip + d * 10.0 * i * dt + np.array([3.0, -3.0, 0.0]) / math.sqrt(2)
        e = ref - k.tip_position_chi(P, c)
        res, _ = _step(fs, c, prev, 10.0 * d + 25.0 * e, dt, False)
        c, prev = c + res.chi_dot * dt, res.chi_dot
        worst = max(worst, tube.path_distance_mm(k.tip_position_chi(P, c)[None])[0][0])
    assert worst <= 0.5 + 1e-3
    along = float((k.tip_position_chi(P, c) - tip) @ d)
    assert along > 25.0  # along-path motion is free


def test_the_dual_solves_a_degenerate_vertex_daqp_refuses() -> None:
    """The Hypothesis example that compared the dual's point with DAQP's fallback's: a
    forbidden box over all 21 body points, segment 2 straight. The rows of the segment-1
    points act on χ̇₀, χ̇₂, χ̇₃ only and four rows are tight there together; DAQP calls it
    infeasible, the fallback stops at a feasible point 0.01 rad/s off in χ̇₄, and the dual
    finds the minimiser (lower cost)."""
    f = Fixture(
        "f",
        "polytope",
        "forbidden",
        "backbone",
        0.0,
        8,
        None,
        normals=(
            (1.0, 0.0, 0.0),
            (-1.0, 0.0, 0.0),
            (0.0, 1.0, 0.0),
            (0.0, -1.0, 0.0),
            (0.0, 0.0, 1.0),
            (0.0, 0.0, -1.0),
        ),
        offsets_mm=(
            5.307772828359796,
            2.692227171640204,
            -15.441453848201991,
            21.44145384820199,
            133.44321575747995,
            -121.44321575747995,
        ),
    )
    chi = np.array([-1.0, 40.0, 0.3290934607088898, 0.17978457697657613, 0.0, 0.0])
    res, problem = _step(
        FixtureSet(P, [f]), chi, np.zeros(6), np.array([1.0, 0.0, 3.0]), 1e-3, True
    )
    assert not qp.violated_rows(problem, res.chi_dot)
    _dual_agrees(res, problem)
    dual = DUAL.solve(problem)
    np.testing.assert_allclose(dual.chi_dot[4], -0.011989427986, atol=1e-9)
