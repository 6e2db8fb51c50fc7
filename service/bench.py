"""Benchmarks of the control step (``contiq bench qp``).

``run_qp_bench`` times one full control step, what the servo loop does per cycle: the
forward kinematics and the position Jacobian in χ (one call, the scalar fast path), the
method, and the actuation map (motor setpoints for χ + χ̇ dt). The states come from a
cube-like run (the tip follows the edges of the paper's 80 mm cube at 10 mm/s with a
20 ms cycle, ẋ_ref = ṗ_d + k_p (p_d − p(χ))), and from the same configurations with a
faster task velocity in random directions, binned by how many rows the default step has
active (0, 1, 3, 6). Every method runs on the same states, interleaved.

``run_backend`` (bench/bench_qp.py --breakdown) drives one backend's own run and keeps its
build and solve times.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

import kinematics
import qp
from kinematics.forward import tip_and_position_jacobian_chi
from qp.fixtures import PULL_WEIGHT, Fixture, FixtureSet, clip_scale
from qp.fused import FusedStep

FloatArray = NDArray[np.float64]

SPEED_MM_S = 10.0
"""Tip speed along the cube edges (the paper's 10 mm/s)."""
CYCLE_S = 0.02
"""Servo cycle (the paper's 20 ms)."""
FEEDBACK_GAIN_PER_S = 5.0
"""k_p of the tracking law, 1/s."""
CUBE_EDGE_MM = 80.0
# A vertex tour of the cube (unit coordinates) that covers all 12 edges (some twice).
_TOUR = (
    (-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, 1, -1), (-1, -1, -1), (-1, -1, 1),
    (1, -1, 1), (1, -1, -1), (1, -1, 1), (1, 1, 1), (1, 1, -1), (1, 1, 1),
    (-1, 1, 1), (-1, 1, -1), (-1, 1, 1), (-1, -1, 1),
)  # fmt: skip


@dataclass(frozen=True)
class StepSamples:
    """Raw per-cycle timings of one backend, µs."""

    step_us: FloatArray
    build_us: FloatArray
    solve_us: FloatArray
    statuses: dict[str, int]
    max_position_excess: float


def cube_reference(
    center_mm: FloatArray, t_s: float, seed: int = 0
) -> tuple[FloatArray, FloatArray]:
    """(p_d mm, ṗ_d mm/s) at time t_s on the cube tour at SPEED_MM_S (a constant-speed
    polyline; seed rotates the starting vertex)."""
    half = 0.5 * CUBE_EDGE_MM
    verts = [center_mm + half * np.array(v, dtype=np.float64) for v in _TOUR]
    start = seed % len(verts)
    verts = verts[start:] + verts[:start]
    edge_s = CUBE_EDGE_MM / SPEED_MM_S
    n = len(verts)
    k = int(t_s // edge_s)
    a, b = verts[k % n], verts[(k + 1) % n]
    if np.allclose(a, b):
        return a, np.zeros(3)
    frac = (t_s - k * edge_s) / edge_s
    return a + frac * (b - a), (b - a) / edge_s


def _percentile(a: FloatArray, q: float) -> float:
    return round(float(np.percentile(a, q)), 2)


def run_backend(
    name: str, cycles: int, seed: int = 0, params: kinematics.ManipulatorParams | None = None
) -> StepSamples:
    """Run the cube-like loop for one backend and return the raw timings."""
    params = params or kinematics.ManipulatorParams()
    limits = _limits(params)
    weights = _weights()
    solver = qp.make_solver(name)
    center = kinematics.default_cube_center_mm(params)
    p0, _ = cube_reference(center, 0.0, seed)
    chi = kinematics.solve_ik(params, p0).chi
    chi_dot = np.zeros(6)
    step_us = np.empty(cycles)
    build_us = np.empty(cycles)
    solve_us = np.empty(cycles)
    statuses: dict[str, int] = {}
    pos = limits.position
    worst = 0.0
    gc.collect()
    for i in range(cycles):
        p_d, v_d = cube_reference(center, i * CYCLE_S, seed)
        t0 = time.perf_counter_ns()
        tip, J = tip_and_position_jacobian_chi(params, chi)
        xdot_ref = v_d + FEEDBACK_GAIN_PER_S * (p_d - tip)
        problem = qp.build(J, xdot_ref, chi, chi_dot, CYCLE_S, limits, weights)
        res = solver.solve(problem)
        chi_next = chi + res.chi_dot * CYCLE_S
        kinematics.motors_from_chi(params, chi_next)
        step_us[i] = (time.perf_counter_ns() - t0) * 1e-3
        build_us[i] = res.build_us
        solve_us[i] = res.solve_us
        statuses[res.status.value] = statuses.get(res.status.value, 0) + 1
        v = pos.A @ chi_next
        worst = max(worst, float(np.max(v - pos.upper)), float(np.max(pos.lower - v)))
        chi, chi_dot = chi_next, res.chi_dot
    return StepSamples(step_us, build_us, solve_us, statuses, worst)


@dataclass(frozen=True)
class StepState:
    """One cycle's inputs of the control step: χ, χ̇_prev (χ units, /s), ẋ_ref (mm/s)."""

    chi: FloatArray
    chi_dot_prev: FloatArray
    xdot_ref_mm_s: FloatArray


#: Active-row counts of the bench's cases (the first: the paper's cycles, no row active).
ACTIVE_CASES = (0, 1, 3, 6)
#: λ of the bare pseudoinverse baseline, (mm/s)² (the paper's eq. 11 damping).
BARE_PINV_DAMPING = 1e-4


def _limits(params: kinematics.ManipulatorParams) -> qp.StepLimits:
    return qp.StepLimits(
        position=qp.Rows.of(kinematics.limit_rows(params)),
        velocity=qp.Rows.of(kinematics.motor_speed_rows(params)),
        margin_time_s=0.05,
    )


def _weights() -> qp.Weights:
    return qp.Weights(
        task_weight=(1.0, 1.0, 1.0),
        damping=1e-4,
        smoothing=0.0,
        centering=0.0,
        centering_rate_per_s=1.0,
        chi_rest=None,
        scale=(1.0,) * 6,
        centering_scale=None,
    )


def bench_states(
    cycles: int, seed: int = 0, params: kinematics.ManipulatorParams | None = None
) -> dict[int, list[StepState]]:
    """States of the control step binned by how many rows the default step has active:
    0 from the cube-like run (the paper's cycles), then 1, 3 and 6 from the same states
    with a faster, randomly turned task velocity (so motor-speed and joint rows bind),
    ``cycles`` of each where the search finds them. The same states feed every method."""
    params = params or kinematics.ManipulatorParams()
    limits, weights = _limits(params), _weights()
    solver = qp.make_solver(qp.DEFAULT_SOLVER)
    center = kinematics.default_cube_center_mm(params)
    p0, _ = cube_reference(center, 0.0, seed)
    chi = kinematics.solve_ik(params, p0).chi
    chi_dot = np.zeros(6)
    run: list[StepState] = []
    for i in range(cycles):
        p_d, v_d = cube_reference(center, i * CYCLE_S, seed)
        tip, J = tip_and_position_jacobian_chi(params, chi)
        xdot = v_d + FEEDBACK_GAIN_PER_S * (p_d - tip)
        run.append(StepState(chi.copy(), chi_dot.copy(), xdot))
        res = solver.solve(qp.build(J, xdot, chi, chi_dot, CYCLE_S, limits, weights))
        chi, chi_dot = chi + res.chi_dot * CYCLE_S, res.chi_dot
    out: dict[int, list[StepState]] = {k: [] for k in ACTIVE_CASES}
    rng = np.random.default_rng(seed)
    tries = 0
    budget = max(40 * cycles, 20_000)
    while tries < budget and any(len(out[k]) < cycles for k in ACTIVE_CASES):
        tries += 1
        base = run[tries % len(run)]
        if tries <= len(run):
            st = base
        else:
            d = rng.normal(size=3)
            speed = float(rng.uniform(20.0, 400.0))
            st = StepState(base.chi, base.chi_dot_prev, speed * d / np.linalg.norm(d))
        _, J = tip_and_position_jacobian_chi(params, st.chi)
        res = solver.solve(
            qp.build(J, st.xdot_ref_mm_s, st.chi, st.chi_dot_prev, CYCLE_S, limits, weights)
        )
        k = len(res.active)
        if k in out and len(out[k]) < cycles:
            out[k].append(st)
    return out


def _bare_pinv(J: FloatArray, xdot: FloatArray) -> FloatArray:
    """The floor: eq. (11) in NumPy, Jᵀ(JJᵀ + λI)⁻¹ ẋ, no limits, no build."""
    out: FloatArray = J.T @ np.linalg.solve(J @ J.T + BARE_PINV_DAMPING * np.eye(3), xdot)
    return out


def _pink_mink(problem: qp.Problem) -> FloatArray:
    """What the QP differential-IK libraries do per cycle: a NumPy build (here the same
    problem) and a fresh ``qpsolvers.solve_qp`` call with DAQP."""
    import qpsolvers

    A, lo, hi = problem.A[6:], problem.l[6:], problem.u[6:]
    up, dn = np.isfinite(hi), np.isfinite(lo)
    G = np.vstack([A[up], -A[dn]])
    h = np.concatenate([hi[up], -lo[dn]])
    x = qpsolvers.solve_qp(
        problem.P,
        problem.q,
        G if len(h) else None,
        h if len(h) else None,
        lb=problem.l[:6],
        ub=problem.u[:6],
        solver="daqp",
    )
    return np.zeros(6) if x is None else np.asarray(x, dtype=np.float64)


def _time_interleaved(
    methods: dict[str, Any], states: Sequence[StepState], params: kinematics.ManipulatorParams
) -> dict[str, dict[str, float]]:
    """Each state runs every method (FK and the method inside it, then the motor map of
    χ + χ̇ dt, unless the method returns None: it made the setpoints itself), in an order
    that rotates, so drift and noise fall on all alike; per method p50, p99, max (µs) and
    the p50's ratio to ``bare_pinv``'s."""
    names = list(methods)
    times: dict[str, list[float]] = {n: [] for n in names}
    gc.collect()
    for i, st in enumerate(states):
        for n in names[i % len(names) :] + names[: i % len(names)]:
            t0 = time.perf_counter_ns()
            chi_dot = methods[n](st)
            if chi_dot is not None:  # None: the method made its motor setpoints itself
                kinematics.motors_from_chi(params, st.chi + chi_dot * CYCLE_S)
            times[n].append((time.perf_counter_ns() - t0) * 1e-3)
    floor = float(np.percentile(times["bare_pinv"], 50))
    return {
        n: {
            "p50": _percentile(np.asarray(t), 50),
            "p99": _percentile(np.asarray(t), 99),
            "max": round(float(np.max(t)), 2),
            "ratio_p50_to_bare_pinv": round(float(np.percentile(t, 50)) / floor, 2),
        }
        for n, t in times.items()
    }


def run_qp_bench(
    cycles: int = 2000,
    backends: Sequence[str] = ("osqp", "daqp", "dual"),
    seed: int = 0,
) -> dict[str, Any]:
    """Time the full control step (FK and Jacobian, the method, the motor map of
    χ + χ̇ dt) of every method on the same states, interleaved (each state runs every
    method, in an order that rotates, so drift and noise fall on all alike), per case of
    0, 1, 3 and 6 active rows. Methods: ``bare_pinv`` (eq. 11 in NumPy: the floor, no
    limits), ``qp+pinv`` (the QP build, then the pseudoinverse backend), ``pink_mink``
    (the NumPy reference build and a fresh qpsolvers DAQP call), each QP backend of
    ``backends`` (persistent solver), ``fused_split`` (``qp.fused.FusedStep.solve``: the
    FK in its own call, then build, dual active set and check as one compiled call, then
    the NumPy motor map), ``fused`` (``FusedStep.step``, the default controller's path:
    FK and ∂p/∂χ, build, dual active set, check, χ + χ̇ dt, its motors and the governor's
    verdict as one compiled call, then its answer as the controller takes it (``brief()``;
    the ``StepResult`` only on a cycle repaired, braking or invalid);
    both warm-started across the states of a case), and ``fk+map`` (the FK and the motor
    map alone, what every method's time includes besides its own work). JSON of
    ``contiq bench qp --json``: {"cycles", "default", "cases": {"0": {"n", "methods":
    {NAME: {"p50", "p99", "max", "ratio_p50_to_bare_pinv"}}}}} (µs)."""
    if cycles < 1:
        raise ValueError(f"cycles must be >= 1, got {cycles!r}")
    params = kinematics.ManipulatorParams()
    limits, weights = _limits(params), _weights()
    states = bench_states(cycles, seed, params)
    solvers = {name: qp.make_solver(name) for name in backends}
    pinv_solver = qp.make_solver("pinv")

    def bare(st: StepState) -> FloatArray:
        _, J = tip_and_position_jacobian_chi(params, st.chi)
        return _bare_pinv(J, st.xdot_ref_mm_s)

    def qp_pinv(st: StepState) -> FloatArray:
        _, J = tip_and_position_jacobian_chi(params, st.chi)
        pr = qp.build(J, st.xdot_ref_mm_s, st.chi, st.chi_dot_prev, CYCLE_S, limits, weights)
        return pinv_solver.solve(pr).chi_dot

    def pink(st: StepState) -> FloatArray:
        _, J = tip_and_position_jacobian_chi(params, st.chi)
        pr = qp.build(
            J, st.xdot_ref_mm_s, st.chi, st.chi_dot_prev, CYCLE_S, limits, weights, reference=True
        )
        return _pink_mink(pr)

    def backend(solver: qp.Solver) -> Any:
        def step(st: StepState) -> FloatArray:
            _, J = tip_and_position_jacobian_chi(params, st.chi)
            pr = qp.build(J, st.xdot_ref_mm_s, st.chi, st.chi_dot_prev, CYCLE_S, limits, weights)
            return solver.solve(pr).chi_dot

        return step

    split_step = FusedStep(limits, weights)

    def fused_split(st: StepState) -> FloatArray:
        _, J = tip_and_position_jacobian_chi(params, st.chi)
        return split_step.solve(J, st.xdot_ref_mm_s, st.chi, st.chi_dot_prev, CYCLE_S).chi_dot

    one_step = FusedStep(limits, weights, params=params)

    def fused(st: StepState) -> None:
        # The whole step, FK and motor map included, in one call, and its answer as the
        # controller takes it: brief() (χ̇, status, the active rows' names), the StepResult
        # only where that is not enough (repaired, braking, invalid: reasons).
        one_step.step(st.chi, st.xdot_ref_mm_s, st.chi_dot_prev, CYCLE_S)
        if one_step.brief() is None:
            one_step.result()

    zero6 = np.zeros(6)

    def fk_only(st: StepState) -> FloatArray:
        tip_and_position_jacobian_chi(params, st.chi)
        return zero6

    methods: dict[str, Any] = {"bare_pinv": bare, "qp+pinv": qp_pinv, "pink_mink": pink}
    methods |= {name: backend(sv) for name, sv in solvers.items()}
    methods["fused_split"] = fused_split
    methods["fused"] = fused
    methods["fk+map"] = fk_only
    out: dict[str, Any] = {"cycles": cycles, "default": qp.DEFAULT_SOLVER, "cases": {}}
    for k, sts in states.items():
        if not sts:
            out["cases"][str(k)] = {"n": 0, "methods": {}}
            continue
        out["cases"][str(k)] = {
            "n": len(sts),
            "methods": _time_interleaved(methods, sts, params),
        }
    return out


def format_qp_bench(result: dict[str, Any]) -> str:
    """The ``run_qp_bench`` object as a plain-text table per case (µs)."""
    lines = [f"cycles {result['cycles']} per case, default backend {result['default']}"]
    for k, case in result["cases"].items():
        lines.append(f"\n{k} active rows ({case['n']} states)")
        if not case["n"]:
            continue
        lines.append(f"{'method':18s} {'p50':>8s} {'p99':>8s} {'max':>9s} {'x bare pinv':>12s}")
        for name, r in case["methods"].items():
            lines.append(
                f"{name:18s} {r['p50']:8.1f} {r['p99']:8.1f} {r['max']:9.1f} "
                f"{r['ratio_p50_to_bare_pinv']:12.2f}"
            )
    return "\n".join(lines)


#: Fixture row counts of ``run_fixture_bench``.
FIXTURE_CASES = (1, 5, 20)


def bench_fixtures(params: kinematics.ManipulatorParams, n_rows: int) -> FixtureSet:
    """Fixtures with ``n_rows`` rows in all, placed on the cube run so that they bind on
    part of it: 1, the +x face 5 mm inside the cube (x ≤ 35 mm) for the tip; 5, the same
    plane for 5 body points; 20, a guidance tube (8 rows) of 10 mm radius around the
    feed axis for the tip and that plane for 12 more body points."""
    c = kinematics.default_cube_center_mm(params)
    plane = (tuple(c + np.array([35.0, 0.0, 0.0])), (1.0, 0.0, 0.0))
    five = ("tip", "seg2_0", "seg2_2", "seg2_4", "seg1_8")
    if n_rows == 1:
        fx = [Fixture("face", "half_space", "forbidden", ("tip",), 0.25, 8, None, *plane)]
    elif n_rows == 5:
        fx = [Fixture("face", "half_space", "forbidden", five, 0.25, 8, None, *plane)]
    elif n_rows == 20:
        body = tuple(f"seg1_{i}" for i in range(1, 9)) + tuple(f"seg2_{i}" for i in range(4))
        axis = (tuple(c - np.array([0, 0, 60.0])), tuple(c + np.array([0, 0, 60.0])))
        fx = [
            Fixture("face", "half_space", "forbidden", body, 0.25, 8, None, *plane),
            Fixture("tube", "tube", "safe", ("tip",), 0.0, 8, None, radius_mm=60.0, path_mm=axis),
        ]
    else:
        raise ValueError(f"n_rows must be one of {FIXTURE_CASES}, got {n_rows!r}")
    fs = FixtureSet(params, fx)
    assert fs.n_rows == n_rows
    return fs


def run_fixture_bench(cycles: int = 2000, seed: int = 0) -> dict[str, Any]:
    """The full control step with 1, 5 and 20 fixture rows in force (``bench_fixtures``),
    interleaved with the bare pseudoinverse and the QP without fixtures on the same
    states (the cube-like run of ``bench_states``, case 0): ``daqp+fixtures`` (the QP
    build, the fixture rows at the body points, DAQP), ``pinv+clip`` (the paper's law
    with the governor's clipping of the same rows). JSON of ``contiq bench qp --fixtures
    --json``: {"cycles", "cases": {"1": {"n", "bound_share", "methods": {NAME: {"p50",
    "p99", "max", "ratio_p50_to_bare_pinv"}}}}} (µs); bound_share is the share of states
    where a fixture row bound."""
    if cycles < 1:
        raise ValueError(f"cycles must be >= 1, got {cycles!r}")
    params = kinematics.ManipulatorParams()
    limits, weights = _limits(params), _weights()
    states = bench_states(cycles, seed, params)[0]
    solver = qp.make_solver(qp.DEFAULT_SOLVER)
    inv_tau = 1.0 / max(limits.margin_time_s, CYCLE_S)
    out: dict[str, Any] = {"cycles": len(states), "default": qp.DEFAULT_SOLVER, "cases": {}}
    for n_rows in FIXTURE_CASES:
        fs = bench_fixtures(params, n_rows)
        bound = 0

        def bare(st: StepState) -> FloatArray:
            _, J = tip_and_position_jacobian_chi(params, st.chi)
            return _bare_pinv(J, st.xdot_ref_mm_s)

        def plain(st: StepState) -> FloatArray:
            _, J = tip_and_position_jacobian_chi(params, st.chi)
            pr = qp.build(J, st.xdot_ref_mm_s, st.chi, st.chi_dot_prev, CYCLE_S, limits, weights)
            return solver.solve(pr).chi_dot

        def fixtures(st: StepState, fs: FixtureSet = fs) -> FloatArray:
            nonlocal bound
            _, J = tip_and_position_jacobian_chi(params, st.chi)
            pr = qp.build(J, st.xdot_ref_mm_s, st.chi, st.chi_dot_prev, CYCLE_S, limits, weights)
            fr = fs.rows(st.chi, None, inv_tau)
            res = solver.solve(qp.append_rows(pr, fr.names, fr.G, fr.ramp, PULL_WEIGHT))
            bound += any(a.startswith("fix:") for a in res.active)
            return res.chi_dot

        def clipped(st: StepState, fs: FixtureSet = fs) -> FloatArray:
            _, J = tip_and_position_jacobian_chi(params, st.chi)
            x = _bare_pinv(J, st.xdot_ref_mm_s)
            fr = fs.rows(st.chi, None, inv_tau)
            return x * clip_scale(fr.G, fr.upper, x)

        methods: dict[str, Any] = {
            "bare_pinv": bare,
            "daqp": plain,
            "daqp+fixtures": fixtures,
            "pinv+clip": clipped,
        }
        timed = _time_interleaved(methods, states, params)  # counts ``bound``: first
        out["cases"][str(n_rows)] = {
            "n": len(states),
            "bound_share": round(bound / max(1, len(states)), 3),
            "methods": timed,
        }
    return out


def format_fixture_bench(result: dict[str, Any]) -> str:
    """The ``run_fixture_bench`` object as a plain-text table per case (µs)."""
    lines = [f"cycles {result['cycles']} per case, backend {result['default']}"]
    for k, case in result["cases"].items():
        lines.append(
            f"\n{k} fixture rows ({case['n']} states, a fixture bound in "
            f"{100 * case['bound_share']:.1f} %)"
        )
        lines.append(f"{'method':18s} {'p50':>8s} {'p99':>8s} {'max':>9s} {'x bare pinv':>12s}")
        for name, r in case["methods"].items():
            lines.append(
                f"{name:18s} {r['p50']:8.1f} {r['p99']:8.1f} {r['max']:9.1f} "
                f"{r['ratio_p50_to_bare_pinv']:12.2f}"
            )
    return "\n".join(lines)
