"""The fused step against the reference path on the bench's states: agreement and call time.

Usage: .venv/bin/python bench/fused_check.py [--cycles N] [--seed S] [--profile]

Per case of ``service.bench.bench_states`` (0, 1, 3, 6 active rows), on the same states,
interleaved, for both entry points of ``qp.fused.FusedStep``:

* ``solve`` (J given): the largest |χ̇ − χ̇_ref| against build + dual (the same method) and
  against build + DAQP;
* ``step`` (the whole step as one call: FK and ∂p/∂χ, build, solve, check, χ + χ̇ dt, its
  motors, the governor's verdict): the largest difference of χ̇ from build + dual on the
  model's J, of the tip and ∂p/∂χ from ``kinematics.tip_and_position_jacobian_chi``, of
  χ + χ̇ dt from NumPy's, of the motors from ``kinematics.motors_from_chi``; whether
  ``result()`` equals ``solve``'s StepResult (status, active, violated, reason,
  iterations) and the verdict equals the loop's ``govern`` (α = 1, χ̇ passed unchanged);

and the p50 (µs) of ``step`` + ``result()``, of ``solve`` alone (without the FK and the
motor map) and of ``qp.build`` + the DAQP backend.

``--profile``: the cost of each piece of the one call, timed inside compiled loops (no
dispatch) on the same states, and the dispatch and Python around it.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit

import kinematics
import qp
from kinematics.compiled import _COEFFS, tip_and_jacobian_kernel
from kinematics.forward import tip_and_position_jacobian_chi
from qp.compiled import build_kernel, check_kernel, free_minimiser, step_keeps_rows
from qp.dual_active_set import solve_dual
from qp.fused import CODE_LIMITED, FusedStep, control_kernel
from service.bench import CYCLE_S, StepState, _limits, _weights, bench_states
from service.control.safety import govern


def _agreement(args: argparse.Namespace) -> None:
    params = kinematics.ManipulatorParams()
    limits, weights = _limits(params), _weights()
    states = bench_states(args.cycles, args.seed, params)
    fused, dual, daqp = FusedStep(limits, weights), qp.make_solver("dual"), qp.make_solver("daqp")
    one = FusedStep(limits, weights, params=params)
    pos, vel = qp_rows_as_linear(limits)
    print(f"{'rows':>4s} {'n':>5s} {'solve-dual':>10s} {'solve-daqp':>10s} {'step-dual':>10s} "
          f"{'tip,J':>8s} {'next':>8s} {'motors':>8s} {'result':>6s} {'gov':>5s} "
          f"{'step+res us':>11s} {'solve us':>9s} {'bld+daqp us':>11s}")  # fmt: skip
    for k, sts in states.items():
        if not sts:
            continue
        t_s: list[float] = []
        t_f: list[float] = []
        t_d: list[float] = []
        e = dict.fromkeys(("dual", "daqp", "step", "fk", "next", "motors"), 0.0)
        same_result = same_gov = 0
        for i, st in enumerate(sts):
            tip, J = tip_and_position_jacobian_chi(params, st.chi)
            args_ = (J, st.xdot_ref_mm_s, st.chi, st.chi_dot_prev, CYCLE_S)
            order = (0, 1, 2) if i % 3 == 0 else (1, 2, 0) if i % 3 == 1 else (2, 0, 1)
            for which in order:
                t0 = time.perf_counter_ns()
                if which == 0:
                    rf = fused.solve(*args_)
                    t_f.append((time.perf_counter_ns() - t0) * 1e-3)
                elif which == 1:
                    pr = qp.build(*args_, limits, weights)
                    xq = daqp.solve(pr).chi_dot
                    t_d.append((time.perf_counter_ns() - t0) * 1e-3)
                else:
                    one.step(st.chi, st.xdot_ref_mm_s, st.chi_dot_prev, CYCLE_S)
                    rs = one.result()
                    t_s.append((time.perf_counter_ns() - t0) * 1e-3)
            rd = dual.solve(pr)
            e["dual"] = max(e["dual"], float(np.abs(rf.chi_dot - rd.chi_dot).max()))
            e["daqp"] = max(e["daqp"], float(np.abs(rf.chi_dot - xq).max()))
            e["step"] = max(e["step"], float(np.abs(rs.chi_dot - rd.chi_dot).max()))
            e["fk"] = max(e["fk"], float(np.abs(one.tip - tip).max()), _maxabs(one.jacobian - J))
            nxt = st.chi + rs.chi_dot * CYCLE_S
            e["next"] = max(e["next"], _maxabs(one.chi_next - nxt))
            motors = kinematics.motors_from_chi(params, nxt)
            e["motors"] = max(e["motors"], _maxabs(one.motors - motors))
            same_result += rs[1:5] == rf[1:5] and rs.reason == rf.reason
            g = govern(st.chi, rs.chi_dot, CYCLE_S, pos, vel)
            passed = g.alpha == 1.0 and g.limiting is None and g.chi_dot is rs.chi_dot
            # The verdict is the governor's fast test: when it holds the governor passes
            # χ̇ unchanged; when it does not, the governor's exact test decides (it may
            # still pass χ̇: a row already outside moving back).
            same_gov += (not one.governed) or passed
        res = "all" if same_result == len(sts) else str(same_result)
        print(f"{k:4d} {len(sts):5d} {e['dual']:10.2e} {e['daqp']:10.2e} {e['step']:10.2e} "
              f"{e['fk']:8.1e} {e['next']:8.1e} {e['motors']:8.1e} {res:>6s} "
              f"{same_gov == len(sts)!s:>5s} {np.percentile(t_s, 50):11.1f} "
              f"{np.percentile(t_f, 50):9.1f} {np.percentile(t_d, 50):11.1f}")  # fmt: skip
        assert same_result == len(sts), f"{k} rows: result() differs from solve() on some states"


def qp_rows_as_linear(limits: qp.StepLimits) -> tuple[Any, Any]:
    """The StepLimits' position and velocity rows as the loop's ``LinearRows``."""
    p, v = limits.position, limits.velocity
    return (
        kinematics.LinearRows(p.names, p.A, p.lower, p.upper),
        kinematics.LinearRows(v.names, v.A, v.lower, v.upper),
    )


def _maxabs(a: np.ndarray) -> float:
    return float(np.abs(a).max())


@njit(cache=False)
def _loop_step(chis, xs, ps, dt, fb, ib):  # type: ignore[no-untyped-def,unused-ignore]
    s = 0
    for i in range(chis.shape[0]):
        s += control_kernel(chis[i], xs[i], ps[i], dt, fb, ib)
    return s


@njit(cache=False)
def _loop_fk(chis, L, coeffs):  # type: ignore[no-untyped-def,unused-ignore]
    s = 0.0
    for i in range(chis.shape[0]):
        p, J = tip_and_jacobian_kernel(L[0], L[1], L[2], L[3], chis[i], True, coeffs)
        s += p[0] + J[0, 0]
    return s


@njit(cache=False)
def _loop_pieces(Js, xs, chis, ps, dt, c, which):  # type: ignore[no-untyped-def,unused-ignore]
    """One piece of the QP step per state, ``which``: 0 build, 1 free minimiser, 2 dual
    (cold, on the states whose minimiser breaks a row), 3 check, 4 governor's verdict; each
    with the pieces before it."""
    (w, diag, sm, pull, rest, inv_tau, eb, eA, mp, ms, mh, acc, amax, sA, bidx, binv, m,
     A, hA, pA, plo, phi, vA, vlo, vhi) = c  # fmt: skip
    s = 0.0
    ws0 = np.zeros(0, dtype=np.int64)
    for i in range(chis.shape[0]):
        P, q, ext, lo, up, _anchor, _b = build_kernel(
            Js[i], xs[i], chis[i], ps[i], dt, w, diag, sm, pull, rest, inv_tau, eb, eA,
            mp, ms, mh, acc, amax, sA, bidx, binv, m,
        )  # fmt: skip
        if which == 0:
            s += q[0]
            continue
        x, free = free_minimiser(P, q, A, lo, up)
        if which >= 2 and not free:
            x, _f, _it, _ws = solve_dual(P, q, A, lo, up, ws0, 200, 1e-11)
        if which >= 3:
            wmin = check_kernel(x, lo[:6], up[:6], hA, ext[:mh], ext[mh : 2 * mh])[4]
            s += wmin
        if which >= 4:
            s += step_keeps_rows(pA, plo, phi, vA, vlo, vhi, chis[i], x, dt)
        s += x[0]
    return s


def _ns_per(f: Callable[[int, int], object], n: int, chunk: int = 25) -> float:
    """µs per state of ``f(a, b)`` (one compiled pass over states a..b): per chunk of
    ``chunk`` states the fastest of 7 passes (a pass is ~100 µs, so most are not preempted
    on a loaded machine), averaged over the chunks (every state counted once)."""
    f(0, min(n, chunk))
    total = 0.0
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        best = float("inf")
        for _ in range(7):
            t0 = time.perf_counter_ns()
            f(a, b)
            best = min(best, time.perf_counter_ns() - t0)
        total += best
    return total / n * 1e-3


def _profile(args: argparse.Namespace) -> None:
    params = kinematics.ManipulatorParams()
    limits, weights = _limits(params), _weights()
    states = bench_states(args.cycles, args.seed, params)
    one = FusedStep(limits, weights, params=params)
    lay = limits.layout
    L = np.array([params.L1_mm, params.Ln_mm, params.L2_mm, params.Lg_mm])
    wt: Any = weights
    p, v = limits.position, limits.velocity
    consts = (
        wt._w_vec, wt._diag_vec, wt._smooth, wt._pull_vec, wt._rest,
        1.0 / max(limits.margin_time_s, CYCLE_S), lay.ext_base, lay.ext_A, lay.mp, lay.ms,
        lay.mh, bool(lay.has_accel), lay.accel_max, lay.src_A,
        np.ascontiguousarray(lay.bound_idx, dtype=np.intp), lay.bound_inv, lay.m,
        lay.solver_A, lay.hard_A, p.A, p.lower, p.upper, v.A, v.lower, v.upper,
    )  # fmt: skip
    print("µs per state (compiled loops, no dispatch; the Python rows on the same states):")
    names = ("build", "+ free minimiser", "+ dual (cold)", "+ check", "+ governor")
    print(f"{'rows':>4s} {'one call':>8s} {'fk':>6s} " + " ".join(f"{n:>16s}" for n in names)
          + f" {'dispatch':>8s} {'step()':>7s} {'result()':>8s}")  # fmt: skip
    for k, sts in states.items():
        if not sts:
            continue
        chis, xs, ps = _stack(sts)
        Js = np.array([tip_and_position_jacobian_chi(params, c)[1] for c in chis])
        n = len(sts)
        whole = _ns_per(_sliced(_loop_step, (chis, xs, ps), (CYCLE_S, one._fb, one._ib)), n)
        fk = _ns_per(_sliced(_loop_fk, (chis,), (L, _COEFFS)), n)
        pieces = [
            _ns_per(_sliced(_loop_pieces, (Js, xs, chis, ps), (CYCLE_S, consts, w)), n)
            for w in range(5)
        ]
        py = _py_times(one, sts)
        print(f"{k:4d} {whole:8.2f} {fk:6.2f} " + " ".join(f"{t:16.2f}" for t in pieces)
              + f" {py[0] - whole:8.2f} {py[0]:7.2f} {py[1]:8.2f}")  # fmt: skip
    print("(cumulative: each column adds one piece to the one before; the dual column is")
    print(" cold, the one call warm-starts; dispatch = step() p50 − the one call, i.e. numba's")
    print(" dispatch, the two clock reads and the wrapper's Python)")


def _sliced(
    f: Callable[..., object], per_state: tuple[np.ndarray, ...], rest: tuple[Any, ...]
) -> Callable[[int, int], object]:
    """``f`` on states a..b: the per-state arrays sliced, then the rest of its arguments."""

    def run(a: int, b: int) -> object:
        return f(*(x[a:b] for x in per_state), *rest)

    return run


def _stack(sts: list[StepState]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (
        np.array([s.chi for s in sts]),
        np.array([s.xdot_ref_mm_s for s in sts]),
        np.array([s.chi_dot_prev for s in sts]),
    )


def _py_times(one: FusedStep, sts: list[StepState]) -> tuple[float, float]:
    """p50 µs of ``step()`` and of ``result()`` after it."""
    t_step: list[float] = []
    t_res: list[float] = []
    for _ in range(3):
        for st in sts:
            t0 = time.perf_counter_ns()
            code = one.step(st.chi, st.xdot_ref_mm_s, st.chi_dot_prev, CYCLE_S)
            t1 = time.perf_counter_ns()
            one.result()
            t2 = time.perf_counter_ns()
            t_step.append((t1 - t0) * 1e-3)
            if code <= CODE_LIMITED:
                t_res.append((t2 - t1) * 1e-3)
    return float(np.percentile(t_step, 50)), float(np.percentile(t_res or [0.0], 50))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=1000, help="states per case")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", action="store_true", help="the cost of each piece instead")
    args = ap.parse_args()
    (_profile if args.profile else _agreement)(args)


if __name__ == "__main__":
    main()
