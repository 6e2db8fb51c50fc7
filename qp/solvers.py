"""Solvers behind one interface: ``make_solver(name).solve(problem) -> StepResult``.

* ``"osqp"``: a persistent OSQP object, set up once per StepLimits with the full
  sparsity pattern (structural zeros kept), then ``update`` + warm start every cycle.
* ``"daqp"``: DAQP called directly (dual active set, exact at the active set).
* ``"dual"``: the same method compiled here (``qp.dual_active_set``), warm-started.
* ``"fused"``: the dual backend here; the QP controller runs it with the build and the
  check as one compiled call per cycle (``qp.fused.FusedStep``).
* ``"qpsolvers:<backend>"``: any qpsolvers backend, for experiments.
* ``"pinv"``: the paper's eq. (11) damped pseudoinverse, which ignores every constraint.

Every answer of a constrained backend goes through ``check_and_repair``: a velocity that
breaks a hard row is never returned. No exception escapes ``solve``: a solver failure gives
zero velocity with status INFEASIBLE and the reason.
"""

from __future__ import annotations

import time
import warnings
from typing import Any, ClassVar, Protocol

import numpy as np
import scipy.sparse as sp

from qp.compiled import free_minimiser
from qp.dual_active_set import OK as DUAL_OK
from qp.dual_active_set import STATUS_NAMES as DUAL_STATUS
from qp.dual_active_set import solve_dual
from qp.problem import (
    N_DOF,
    FloatArray,
    Problem,
    Status,
    StepLimits,
    StepResult,
    check_and_repair,
    violated_rows,
)

PINV_DAMPING = 1e-4
"""λ of the paper's eq. (11), used when σ_min < PINV_EPSILON."""
PINV_EPSILON = 1e-3
"""ε of the paper's eq. (11): the threshold on the smallest nonzero singular value."""
_RANK_TOL = 1e-12


class Solver(Protocol):
    """A persistent per-cycle solver."""

    name: str

    def solve(self, problem: Problem) -> StepResult: ...


def _zero_result(problem: Problem, status: Status, reason: str, t0: int, it: int = 0) -> StepResult:
    return StepResult(
        chi_dot=np.zeros(N_DOF),
        status=status,
        active=(),
        violated=(),
        iterations=it,
        build_us=problem.build_us,
        solve_us=(time.perf_counter_ns() - t0) * 1e-3,
        reason=reason,
    )


def _finish(
    problem: Problem, x: FloatArray, iterations: int, t0: int, name: str, braking: str
) -> StepResult:
    check = check_and_repair(problem, x)
    if not check.ok:
        return _zero_result(problem, Status.INFEASIBLE, f"{name}: {check.detail}", t0, iterations)
    if check.scaled:
        status = Status.SCALED
    elif check.active:
        status = Status.LIMITED
    else:
        status = Status.OK
    reason = f"{check.detail}; {braking}" if check.detail and braking else check.detail or braking
    return StepResult(
        chi_dot=check.chi_dot,
        status=status,
        active=check.active,
        violated=check.violated,
        iterations=iterations,
        build_us=problem.build_us,
        solve_us=(time.perf_counter_ns() - t0) * 1e-3,
        reason=reason,
    )


def _braking_note(problem: Problem) -> str:
    return "acceleration bound relaxed to brake (a position/velocity row needed it)" * int(
        problem.braking
    )


class PinvSolver:
    """The paper's eq. (10)-(11): χ̇ = J⁺ ẋ_ref, ignoring every constraint and weight.

    J is 3×6 here (control coordinates χ), so the paper's "J⁻¹" is the right
    pseudoinverse J⁺ = Jᵀ (J Jᵀ)⁻¹ (np.linalg.pinv, which equals it at full row rank); when
    the smallest nonzero singular value σ_min < ε = 1e-3 it is the damped
    J⁺ = Jᵀ (J Jᵀ + λ I)⁻¹ with λ = 1e-4. Status UNCONSTRAINED; ``violated`` lists the hard
    rows the velocity breaks (reported, not repaired: this is the baseline).
    """

    name = "pinv"

    def solve(self, problem: Problem) -> StepResult:
        t0 = time.perf_counter_ns()
        if not problem.valid:
            return _zero_result(problem, Status.INVALID, problem.reason, t0)
        try:
            J = problem.J
            s = np.linalg.svd(J, compute_uv=False)
            nonzero = s[s > _RANK_TOL * max(float(s[0]), 1.0)]
            if nonzero.size == 0:
                return _zero_result(problem, Status.INFEASIBLE, "pinv: J is zero", t0)
            if float(nonzero[-1]) < PINV_EPSILON:
                x = J.T @ np.linalg.solve(J @ J.T + PINV_DAMPING * np.eye(3), problem.xdot_ref)
                note = "damped (sigma_min < eps)"
            elif nonzero.size == 3:
                x = J.T @ np.linalg.solve(J @ J.T, problem.xdot_ref)
                note = ""
            else:
                # Rank-deficient J whose nonzero singular values are all ≥ ε: the
                # Moore-Penrose inverse is the plain inverse's generalisation.
                x = np.linalg.pinv(J) @ problem.xdot_ref
                note = "rank-deficient J"
        except (np.linalg.LinAlgError, ValueError) as exc:
            return _zero_result(problem, Status.INFEASIBLE, f"pinv: {exc}", t0)
        return StepResult(
            chi_dot=x,
            status=Status.UNCONSTRAINED,
            active=(),
            violated=violated_rows(problem, x),
            iterations=0,
            build_us=problem.build_us,
            solve_us=(time.perf_counter_ns() - t0) * 1e-3,
            reason="ignores constraints" + (f"; {note}" if note else ""),
        )


class DaqpSolver:
    """DAQP on the dense problem: the 6 box rows as simple bounds, the rest as rows.

    primal_tol is tight (1e-12 rate units), far below the check tolerance. First, the
    unconstrained minimiser −P⁻¹q is tried (``qp.compiled.free_minimiser``): when it meets
    every row it is the solution (convex problem, no active row) and DAQP is not called;
    iterations are then reported as 0."""

    name = "daqp"

    def __init__(self, primal_tol: float = 1e-12, iter_limit: int = 1000) -> None:
        import daqp

        self._daqp = daqp
        self._settings: dict[str, Any] = {"primal_tol": primal_tol, "iter_limit": iter_limit}
        self._limits: StepLimits | None = None
        self._A_general = np.zeros((0, N_DOF))
        self._sense = np.zeros(0, dtype=np.int32)
        self._fallback: OsqpSolver | None = None

    def solve(self, problem: Problem) -> StepResult:
        t0 = time.perf_counter_ns()
        if not problem.valid:
            return _zero_result(problem, Status.INVALID, problem.reason, t0)
        # Most cycles have no active row: then the unconstrained minimiser meets every row
        # and is the solution, and DAQP need not run (the check below decides as always).
        x_free, free = free_minimiser(problem.P, problem.q, problem.A, problem.l, problem.u)
        if free:
            return _finish(problem, x_free, 0, t0, "daqp", _braking_note(problem))
        if problem.extra_rows:
            # Appended rows (fixtures) change every cycle: this cycle's matrix, not a cache.
            self._A_general = np.array(problem.A[N_DOF:], dtype=np.float64, order="C")
            self._sense = np.zeros(problem.A.shape[0], dtype=np.int32)
            self._limits = None
        elif self._limits is not problem.limits:
            # DAQP needs writable buffers; the problem's A is shared and read-only.
            self._A_general = np.array(problem.A[N_DOF:], dtype=np.float64, order="C")
            self._sense = np.zeros(problem.A.shape[0], dtype=np.int32)
            self._limits = problem.limits
        try:
            x, _, flag, info = self._daqp.solve(
                problem.P,
                problem.q,
                self._A_general,
                problem.u,
                problem.l,
                self._sense,
                **self._settings,
            )
        except Exception as exc:  # any failure inside the extension must not reach the loop
            return _zero_result(problem, Status.INFEASIBLE, f"daqp raised: {exc!r}", t0)
        it = int(info.get("iterations", 0))
        widened = ""
        if flag < 1 and problem.extra_rows:
            # Many fixture rows through one point (bound 0: body points beyond their
            # region) make a degenerate vertex DAQP may call infeasible; widening those
            # rows by half their check tolerance breaks the tie, and the answer is still
            # checked against the exact rows below.
            n_extra = problem.A.shape[0] - problem.limits.layout.m
            u = problem.u.copy()
            u[problem.A.shape[0] - n_extra :] += (
                0.5 * problem.limits.position_tolerance / (problem.dt_s)
            )
            try:
                x, _, flag, info = self._daqp.solve(
                    problem.P,
                    problem.q,
                    self._A_general,
                    u,
                    problem.l,
                    self._sense,
                    **self._settings,
                )
            except Exception as exc:  # any failure inside the extension must not reach the loop
                return _zero_result(problem, Status.INFEASIBLE, f"daqp raised: {exc!r}", t0)
            it += int(info.get("iterations", 0))
            widened = "daqp: fixture rows widened by half their tolerance (degenerate vertex)"
            if flag < 1:
                # Still refused: ADMM does not mind degenerate vertices; its answer is
                # refined and checked (repaired toward the feasible anchor if need be).
                if self._fallback is None:
                    self._fallback = OsqpSolver(eps=1e-7, max_iter=4000)
                res = self._fallback.solve(problem)
                note = f"daqp exitflag {flag}, solved by osqp"
                if res.status is Status.INFEASIBLE:
                    # Neither converged: DAQP's last iterate, repaired into the rows
                    # (scaled toward the feasible anchor): a feasible, slower step.
                    xd = np.asarray(x, dtype=np.float64)
                    start = xd if xd.shape == (N_DOF,) and np.isfinite(xd).all() else problem.anchor
                    note = f"daqp exitflag {flag} and {res.reason}: its iterate repaired"
                    res = _finish(problem, start, 0, t0, "daqp", _braking_note(problem))
                return res._replace(
                    reason="; ".join(r for r in (note, res.reason) if r),
                    iterations=res.iterations + it,
                    solve_us=(time.perf_counter_ns() - t0) * 1e-3,
                )
        if flag < 1:
            # The problem is feasible by construction (zero velocity meets every row), so a
            # failure is numerical (a degenerate vertex: several nearly dependent rows
            # active at once). The compiled dual active-set method solves it cold; the
            # primal active-set method from zero is the last resort.
            x0: FloatArray | None
            x0, dflag, dit, _ = solve_dual(
                problem.P, problem.q, problem.A, problem.l, problem.u,
                np.zeros(0, dtype=np.int64), 200, 1e-11,
            )  # fmt: skip
            it += int(dit)
            note = f"daqp exitflag {flag}, solved by the dual active set"
            if dflag != DUAL_OK:
                x0 = refine_active_set(problem, np.zeros(N_DOF))
                note = f"daqp exitflag {flag}, solved by the active-set fallback"
            if x0 is None:
                return _zero_result(problem, Status.INFEASIBLE, f"daqp exitflag {flag}", t0, it)
            return _finish(
                problem,
                x0,
                it,
                t0,
                "daqp",
                "; ".join(r for r in (note, _braking_note(problem)) if r),
            )
        x = np.asarray(x, dtype=np.float64)
        note = "; ".join(r for r in (widened, _braking_note(problem)) if r)
        return _finish(problem, x, it, t0, "daqp", note)


class DualSolver:
    """The compiled dual active-set method of :mod:`qp.dual_active_set` (DAQP's method, no
    Python inside the solve), warm-started from the previous cycle's working set.

    As with DAQP, the unconstrained minimiser is tried first and the solver runs only when
    a row is active. Its tolerance is 1e-11 relative to the size of each row's terms, far
    below the check's 1e-9. A refusal is numerical (zero velocity meets every row): it
    happens at degenerate vertices of many fixture rows, and DAQP's path then solves the
    cycle."""

    name = "dual"

    def __init__(self, tol: float = 1e-11, max_iter: int = 200) -> None:
        self._tol = tol
        self._max_iter = max_iter
        self._warm = np.zeros(0, dtype=np.int64)
        self._limits: StepLimits | None = None
        self._fallback: DaqpSolver | None = None

    def solve(self, problem: Problem) -> StepResult:
        t0 = time.perf_counter_ns()
        if not problem.valid:
            return _zero_result(problem, Status.INVALID, problem.reason, t0)
        x_free, free = free_minimiser(problem.P, problem.q, problem.A, problem.l, problem.u)
        if free:
            self._warm = np.zeros(0, dtype=np.int64)
            return _finish(problem, x_free, 0, t0, "dual", _braking_note(problem))
        if self._limits is not problem.limits or problem.extra_rows:
            # Row indices mean other rows under other limits, and appended (fixture) rows
            # change from cycle to cycle: start cold (a stale set is safe, only wasted work).
            self._warm = np.zeros(0, dtype=np.int64)
            self._limits = problem.limits
        x, flag, it, ws = solve_dual(
            problem.P, problem.q, problem.A, problem.l, problem.u, self._warm,
            self._max_iter, self._tol,
        )  # fmt: skip
        if flag != DUAL_OK:
            # Feasible by construction (zero velocity meets every row), so a refusal is
            # numerical: many fixture rows through one point make a degenerate vertex. DAQP's
            # path (its widened retry, then OSQP, then a repair) takes it from here.
            self._warm = np.zeros(0, dtype=np.int64)
            if self._fallback is None:
                self._fallback = DaqpSolver()
            res = self._fallback.solve(problem)
            note = f"dual active set {DUAL_STATUS[flag]}, solved by daqp"
            return res._replace(
                reason="; ".join(r for r in (note, res.reason) if r),
                iterations=res.iterations + it,
                solve_us=(time.perf_counter_ns() - t0) * 1e-3,
            )
        self._warm = ws
        return _finish(problem, x, it, t0, "dual", _braking_note(problem))


def _eqp_step(problem: Problem, x: FloatArray, act: list[int]) -> tuple[FloatArray, FloatArray]:
    """Step p and multipliers y of min ½(x+p)ᵀP(x+p) + qᵀ(x+p) s.t. A_W p = 0."""
    n, k = N_DOF, len(act)
    g = problem.P @ x + problem.q
    if k == 0:
        p0 = np.asarray(np.linalg.solve(problem.P, -g), dtype=np.float64)
        return p0, np.zeros(0)
    Aw = problem.A[act]
    if k == n:
        # A vertex: no step is left, and the KKT matrix is as ill-conditioned as the rows
        # are nearly dependent (a position row along an acceleration box's edges), which
        # made its multipliers round-off and the method cycle; least squares does not.
        y_v = np.linalg.lstsq(Aw.T, -g, rcond=None)[0]
        return np.zeros(n), np.asarray(y_v, dtype=np.float64)
    K = np.zeros((n + k, n + k))
    K[:n, :n] = problem.P
    K[:n, n:] = Aw.T
    K[n:, :n] = Aw
    sol = np.asarray(np.linalg.solve(K, np.concatenate((-g, np.zeros(k)))), dtype=np.float64)
    return sol[:n], sol[n:]


def refine_active_set(problem: Problem, x: FloatArray, max_steps: int = 30) -> FloatArray | None:
    """The exact minimiser, by a primal active-set method started from an approximate x.

    x is first made feasible (``check_and_repair``: clip, then scale toward the anchor).
    Each step solves the equality-constrained problem on the working set W, moves as far
    as the nearest blocking row allows (ratio test, feasibility kept), adds that row, and
    drops a row whose multiplier has the wrong sign when the step is zero. It stops at a
    KKT point, the unique minimiser since P is positive definite; returns None if that
    takes more than max_steps (the caller keeps its checked approximate x).

    Why: ADMM converges slowly along the directions where P is weak (λ small, e.g. the
    paper's 1e-4), so OSQP stops at a point whose cost is within 1e-8 of the optimum while
    χ̇ is still visibly off; OSQP's own polish skips problems with no active row.
    """
    start = check_and_repair(problem, x)
    if not start.ok:
        return None
    x = start.chi_dot.copy()
    A, lo, up = problem.A, problem.l, problem.u
    act: list[int] = []
    side: list[bool] = []
    stationary = False
    seen: set[tuple[tuple[int, ...], bytes]] = set()
    for _ in range(max_steps):
        key = (tuple(sorted(act)), x.tobytes())
        if key in seen:
            return None  # cycling in place at a degenerate vertex: the caller has a fallback
        seen.add(key)
        try:
            p, y = _eqp_step(problem, x, act)
        except np.linalg.LinAlgError:
            return None
        if not np.isfinite(p).all():
            return None
        # x is the working-set minimiser after a full step or with a full working set; the
        # recomputed step is then round-off (K is ill-conditioned when λ is small), not 0.
        if (
            stationary
            or len(act) == N_DOF
            or float(np.abs(p).max()) <= 1e-12 * max(1.0, float(np.abs(x).max()))
        ):
            stationary = False
            # Upper-bound rows need y ≥ 0, lower-bound rows y ≤ 0 (P x + q + Aᵀ y = 0).
            if not act:
                return x
            signed = np.where(side, y, -y)
            j = int(np.argmin(signed))
            if signed[j] >= -1e-10 * max(1.0, float(np.abs(y).max())):
                return x
            act.pop(j)
            side.pop(j)
            continue
        ax, ap = A @ x, A @ p
        with np.errstate(divide="ignore", invalid="ignore"):
            t_up = np.where(ap > 1e-14, np.maximum(up - ax, 0.0) / ap, np.inf)
            t_lo = np.where(ap < -1e-14, np.maximum(ax - lo, 0.0) / -ap, np.inf)
        if act:
            t_up[act] = np.inf
            t_lo[act] = np.inf
        iu, il = int(np.argmin(t_up)), int(np.argmin(t_lo))
        t_block, i_block, is_up = (
            (float(t_up[iu]), iu, True) if t_up[iu] <= t_lo[il] else (float(t_lo[il]), il, False)
        )
        if t_block >= 1.0:
            x = x + p
            stationary = True
            continue
        x = x + t_block * p
        if len(act) >= N_DOF:
            return None
        act.append(i_block)
        side.append(is_up)
    return None


class OsqpSolver:
    """A persistent OSQP object.

    Set up once per StepLimits (the matrix A is constant for given limits) with P's full
    upper triangle and every entry of A's general rows in the pattern, structural zeros
    included, so later cycles only ``update(q, l, u, Px)`` and warm start from the previous
    solution. ADMM tolerances eps_abs = eps_rel = 1e-5, then ``refine_active_set`` from the
    point OSQP found (OSQP's own polishing is off: it skips problems with no active row and
    prints to stdout); the answer is then clipped and checked like every backend's.
    """

    name = "osqp"

    def __init__(self, eps: float = 1e-5, max_iter: int = 2000) -> None:
        import osqp

        self._osqp_mod = osqp
        self._settings: dict[str, Any] = {
            "eps_abs": eps,
            "eps_rel": eps,
            "max_iter": max_iter,
            "polishing": False,
            "warm_starting": True,
            "verbose": False,
        }
        self._limits: StepLimits | None = None
        self._solver: Any = None
        # CSC order of the upper triangle: column by column, rows 0..column ascending.
        cols, rows = np.tril_indices(N_DOF)
        self._p_rows, self._p_cols = rows, cols

    def _setup(self, problem: Problem) -> None:
        n = N_DOF
        P_pat = sp.csc_matrix(
            (problem.P[self._p_rows, self._p_cols], self._p_rows, self._colptr_triu()),
            shape=(n, n),
        )
        A = problem.A
        m = A.shape[0]
        # Column-major dense pattern of A: every entry explicit so the pattern is fixed.
        rows = np.tile(np.arange(m), n)
        data = A.T.reshape(-1).copy()
        indptr = np.arange(0, m * n + 1, m)
        A_pat = sp.csc_matrix((data, rows, indptr), shape=(m, n))
        solver = self._osqp_mod.OSQP()
        solver.setup(P_pat, problem.q, A_pat, problem.l, problem.u, **self._settings)
        self._solver = solver
        self._limits = problem.limits

    @staticmethod
    def _colptr_triu() -> np.ndarray:
        return np.concatenate([[0], np.cumsum(np.arange(1, N_DOF + 1))])

    def solve(self, problem: Problem) -> StepResult:
        t0 = time.perf_counter_ns()
        if not problem.valid:
            return _zero_result(problem, Status.INVALID, problem.reason, t0)
        try:
            if problem.extra_rows or self._limits is not problem.limits:
                # Appended rows (fixtures) change A every cycle: set up anew (slow, but
                # OSQP is not the default backend).
                self._setup(problem)
                if problem.extra_rows:
                    self._limits = None
            else:
                self._solver.update(
                    q=problem.q, l=problem.l, u=problem.u, Px=problem.P[self._p_rows, self._p_cols]
                )
            res = self._solver.solve(raise_error=False)
            status_val = int(res.info.status_val)
            it = int(res.info.iter)
            x = np.asarray(res.x, dtype=np.float64)
        except Exception as exc:  # any failure inside the extension must not reach the loop
            self._limits = None
            return _zero_result(problem, Status.INFEASIBLE, f"osqp raised: {exc!r}", t0)
        statuses = self._osqp_mod.SolverStatus
        approximate = status_val in (
            statuses.OSQP_SOLVED,
            statuses.OSQP_SOLVED_INACCURATE,
            statuses.OSQP_MAX_ITER_REACHED,
            statuses.OSQP_TIME_LIMIT_REACHED,
        )
        # The refinement certifies its answer itself, so even an unfinished ADMM iterate
        # is a fine starting point.
        polished = refine_active_set(problem, x) if approximate and np.isfinite(x).all() else None
        if polished is not None:
            x = polished
        elif status_val not in (statuses.OSQP_SOLVED, statuses.OSQP_SOLVED_INACCURATE):
            # A failed solve leaves the iterate in a poor state: start the next one cold.
            self._limits = None
            why = f"osqp status {res.info.status}"
            return _zero_result(problem, Status.INFEASIBLE, why, t0, it)
        return _finish(problem, x, it, t0, "osqp", _braking_note(problem))


class QpsolversSolver:
    """Any qpsolvers backend (``qpsolvers.solve_qp``): rows l ≤ A x ≤ u become G x ≤ h
    (infinite sides dropped), the coordinate box becomes lb ≤ x ≤ ub. Known backends get
    tight tolerances; the answer goes through ``refine_active_set`` and is then checked
    like every backend's."""

    _TIGHT: ClassVar[dict[str, dict[str, Any]]] = {
        "osqp": {"eps_abs": 1e-5, "eps_rel": 1e-5, "polishing": False, "max_iter": 4000},
        "daqp": {"primal_tol": 1e-12},
        "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
        "proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0},
        "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10},
        "highs": {},
        "quadprog": {},
        "cvxopt": {"abstol": 1e-10, "reltol": 1e-10, "feastol": 1e-10},
    }

    def __init__(self, backend: str) -> None:
        import qpsolvers

        if backend not in qpsolvers.available_solvers:
            raise ValueError(
                f"qpsolvers backend {backend!r} is not available; "
                f"installed: {sorted(qpsolvers.available_solvers)}"
            )
        self._qpsolvers = qpsolvers
        self.backend = backend
        self.name = f"qpsolvers:{backend}"
        self._kwargs = self._TIGHT.get(backend, {})
        self._sparse = (
            backend in qpsolvers.sparse_solvers and backend not in qpsolvers.dense_solvers
        )

    def solve(self, problem: Problem) -> StepResult:
        t0 = time.perf_counter_ns()
        if not problem.valid:
            return _zero_result(problem, Status.INVALID, problem.reason, t0)
        A = problem.A[N_DOF:]
        lo, hi = problem.l[N_DOF:], problem.u[N_DOF:]
        up_rows = np.isfinite(hi)
        lo_rows = np.isfinite(lo)
        G = np.vstack([A[up_rows], -A[lo_rows]])
        h = np.concatenate([hi[up_rows], -lo[lo_rows]])
        P: Any = problem.P
        if self._sparse:
            P, G = sp.csc_matrix(P), sp.csc_matrix(G)
        try:
            with warnings.catch_warnings():
                # qpsolvers calls osqp's solve() the pre-1.x way and warns on max_iter; the
                # iterate is still a fine start for the refinement below.
                warnings.simplefilter("ignore", PendingDeprecationWarning)
                warnings.simplefilter("ignore", UserWarning)
                sol = self._qpsolvers.solve_problem(
                    self._qpsolvers.Problem(
                        P,
                        problem.q,
                        G if G.shape[0] else None,
                        h if G.shape[0] else None,
                        lb=problem.l[:N_DOF],
                        ub=problem.u[:N_DOF],
                    ),
                    solver=self.backend,
                    **self._kwargs,
                )
        except Exception as exc:  # any failure inside a backend must not reach the loop
            return _zero_result(problem, Status.INFEASIBLE, f"{self.name} raised: {exc!r}", t0)
        x = sol.x
        if x is None or np.shape(x) != (N_DOF,):
            return _zero_result(problem, Status.INFEASIBLE, f"{self.name} found no solution", t0)
        x = np.asarray(x, dtype=np.float64)
        polished = refine_active_set(problem, x) if np.isfinite(x).all() else None
        if polished is not None:
            x = polished
        elif not sol.found:
            return _zero_result(problem, Status.INFEASIBLE, f"{self.name} found no solution", t0)
        return _finish(problem, x, 0, t0, self.name, _braking_note(problem))


def make_solver(name: str) -> Solver:
    """A persistent solver by name: "osqp", "daqp", "dual", "fused", "pinv" or
    "qpsolvers:<backend>".

    Raises ValueError (naming the value) for an unknown or unavailable name; this happens at
    construction, never per cycle."""
    if name == "osqp":
        return OsqpSolver()
    if name == "daqp":
        return DaqpSolver()
    if name == "pinv":
        return PinvSolver()
    if name == "dual":
        return DualSolver()
    if name == "fused":
        # For a built Problem (the cycles the fused step leaves on the reference path,
        # e.g. with fixture rows) "fused" is its method, the dual active set; the QP
        # controller runs the other cycles as one compiled call (qp.fused.FusedStep).
        fused = DualSolver()
        fused.name = "fused"
        return fused
    if name.startswith("qpsolvers:") and len(name) > len("qpsolvers:"):
        return QpsolversSolver(name.split(":", 1)[1])
    raise ValueError(
        "solver name must be 'osqp', 'daqp', 'dual', 'fused', 'pinv' or 'qpsolvers:<backend>', "
        f"got {name!r}"
    )
