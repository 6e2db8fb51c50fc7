"""One compiled call per control step: build, unconstrained minimiser, dual active set, check.

``FusedStep(limits, weights).solve(J, xdot_ref, chi, chi_dot_prev, dt_s)`` returns the same
``StepResult`` as ``make_solver("dual").solve(qp.build(...))`` (tests/qp/test_fused.py holds
it to 1e-9 on random states, at the limits, with every kind of row active, braking and
invalid input), but the whole chain runs in one numba call:

* the build arithmetic (``qp.compiled.build_kernel``: cost, rate bounds of every position,
  velocity and acceleration row, the braking anchor);
* the unconstrained minimiser (``qp.compiled.free_minimiser``), and only when it breaks a
  row, the dual active-set solve (``qp.dual_active_set.solve_dual``) warm-started from the
  previous cycle's working set;
* the check of every hard row and the repair toward the anchor (``check_and_repair``'s
  arithmetic, written here as loops).

The kernels called are the very dispatchers the reference path calls, so the arithmetic is
the same code; only the repair is re-written (its NumPy products may round differently,
~1e-16). Everything the call needs that is constant per StepLimits and Weights is packed
once, in the constructor, into four arrays, so the call has 12 arguments instead of the
reference's 22 + 5 + 6 across three calls. Row names, the ``Problem`` and the repair's
message are built in Python only when a row is active, the answer was repaired, or the
input was invalid: the common cycle allocates nothing but χ̇ and the result.

``FusedStep(limits, weights, params=params).step(chi, xdot_ref, chi_dot_prev, dt_s)`` is the
whole control step as one call (``control_kernel``, six arguments): the FK and ∂p/∂χ at χ
(``kinematics.compiled.tip_and_jacobian_kernel``, the same compiled code as
``kinematics.tip_and_position_jacobian_chi``: the same bits), everything above, then
χ + χ̇ dt, its motor setpoints and the governor's verdict (``qp.compiled.step_keeps_rows``,
the loop governor's own fast test). The constants and the outputs are two preallocated
buffers (float64 and int64); the outputs are views (``chi_dot``, ``chi_next``, ``motors``,
``tip``, ``jacobian``, ``governed``) and ``result()`` builds the ``StepResult`` only when
asked, the active rows named from a compact list the kernel writes. With ``J=`` given
(``control_kernel_j``) the FK is skipped: the loop passes the Jacobian of its own model.
tests/qp/test_fused_step.py holds it to the separate calls bit for bit.

Why: issue 22 measured the step at 34 µs with no active row, most of it Python and numba
dispatch around 2 µs of arithmetic. The fixtures' rows (``qp.append_rows``) change shape
every cycle and stay on the reference path (the controller routes them there).
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit, types
from numpy.typing import NDArray

import kinematics
from kinematics.compiled import _COEFFS, F8, MATRIX, VECTOR, tip_and_jacobian_kernel
from qp.compiled import build_kernel, check_kernel, free_minimiser, step_keeps_rows
from qp.dual_active_set import OK as DUAL_OK
from qp.dual_active_set import STATUS_NAMES as DUAL_STATUS
from qp.dual_active_set import solve_dual
from qp.problem import N_DOF, FloatArray, Problem, Status, StepLimits, StepResult, Weights, build
from qp.solvers import DaqpSolver, DualSolver

IntArray = NDArray[np.int64]

# Status codes of the kernel (the first four are qp.Status; the last two send the cycle to
# the reference path, which gives the reason or DAQP's answer).
CODE_OK = 0
CODE_LIMITED = 1
CODE_SCALED = 2
CODE_INFEASIBLE = 3
CODE_INVALID = 4
CODE_FALLBACK = 5
"""The dual active set refused (numerical: zero velocity is feasible); DAQP's path solves."""
CODE_BAD_SHAPE = 6
"""An input of the wrong shape: the reference build names it."""
STATUS_OF_CODE = (Status.OK, Status.LIMITED, Status.SCALED, Status.INFEASIBLE, Status.INVALID)
_NAME_OF_CODE = tuple(s.name for s in STATUS_OF_CODE)

# Layout of the packed integer constants ``ic``.
_MP, _MS, _MH, _M, _ACC, _ITER, _EXT0, _SRC0, _SOL0, _HARD0 = range(10)
# Layout of the packed float constants ``fc`` (then ext_base (2 mh + 2), then pos_mask (mh)).
_W, _DIAG, _SMOOTH, _PULL, _REST, _AMAX = 0, 3, 9, 15, 21, 27
_MARGIN, _ATOL, _PTOL, _VTOL, _DTOL, _FC_HEAD = 33, 34, 35, 36, 37, 38
# Layout of the per-call integer output ``oi``: iterations, braking, dual flag, then one
# code per hard row (0, +1 upper side active, −1 lower side active), then one violated
# flag per hard row. And ``of``: the repair's factor and the raw answer's worst violation.
_O_IT, _O_BRAKE, _O_FLAG, _O_HEAD = 0, 1, 2, 3

_FC = types.Array(types.float64, 1, "C", readonly=True)
_ROWS = types.Array(types.float64, 2, "C", readonly=True)
_BIDX = types.Array(types.intp, 2, "C", readonly=True)
_IC = types.Array(types.int64, 1, "C", readonly=True)
_STATE = types.Array(types.int64, 1, "C")
_OF = types.Array(types.float64, 1, "C")


@njit(
    types.Tuple((types.Array(types.float64, 1, "C"), types.int64))(
        MATRIX, VECTOR, VECTOR, VECTOR, F8, _FC, _ROWS, _ROWS, _BIDX, _IC, _STATE, _OF
    ),
    cache=True,
    error_model="numpy",
)
def fused_kernel(
    J: FloatArray,
    xdot_ref: FloatArray,
    chi: FloatArray,
    chi_dot_prev: FloatArray,
    dt: float,
    fc: FloatArray,
    rows: FloatArray,
    binv: FloatArray,
    bidx: NDArray[np.intp],
    ic: IntArray,
    state: IntArray,
    of: FloatArray,
) -> tuple[FloatArray, int]:
    """χ̇ and a status code (``CODE_*``). ``state`` (in/out): [warm-set size, 6 codes, then
    the per-call outputs ``oi``: iterations, braking, dual flag, active side per hard row,
    violated flag per hard row]; ``of`` (out): repair factor, worst raw violation."""
    n = 6
    zero = np.zeros(n)
    mp, ms, mh, m = ic[_MP], ic[_MS], ic[_MH], ic[_M]
    oi = 1 + n  # where the per-call outputs start in ``state``
    for r in range(_O_HEAD + 2 * mh):
        state[oi + r] = 0
    if not (
        J.shape[0] == 3
        and J.shape[1] == n
        and xdot_ref.shape[0] == 3
        and chi.shape[0] == n
        and chi_dot_prev.shape[0] == n
    ):
        return zero, CODE_BAD_SHAPE
    # One sum: NaN and inf propagate through it, so one test covers every input.
    total = 0.0
    for i in range(3):
        total += xdot_ref[i]
        for j in range(n):
            total += J[i, j]
    for j in range(n):
        total += chi[j] + chi_dot_prev[j]
    if not math.isfinite(total) or not (math.isfinite(dt) and dt > 0.0):
        return zero, CODE_INVALID

    ne = 2 * mh + 2
    e0, s0, o0, h0 = ic[_EXT0], ic[_SRC0], ic[_SOL0], ic[_HARD0]
    inv_tau = 1.0 / max(fc[_MARGIN], dt)
    P, q, ext, l_vec, u_vec, anchor, braking = build_kernel(
        J, xdot_ref, chi, chi_dot_prev, dt,
        fc[_W:_DIAG], fc[_DIAG:_SMOOTH], fc[_SMOOTH:_PULL], fc[_PULL:_REST], fc[_REST:_AMAX],
        inv_tau, fc[_FC_HEAD : _FC_HEAD + ne], rows[e0 : e0 + ne], mp, ms, mh,
        ic[_ACC] != 0, fc[_AMAX:_MARGIN], rows[s0 : s0 + ms], bidx, binv, m,
    )  # fmt: skip
    state[oi + _O_BRAKE] = 1 if braking else 0
    A = rows[o0 : o0 + m]
    x, free = free_minimiser(P, q, A, l_vec, u_vec)
    if free:
        state[0] = 0
    else:
        k = state[0]
        x, flag, it, ws = solve_dual(P, q, A, l_vec, u_vec, state[1 : 1 + k], ic[_ITER], fc[_DTOL])
        state[oi + _O_IT] = it
        if flag != DUAL_OK:
            state[0] = 0
            state[oi + _O_FLAG] = flag
            return zero, CODE_FALLBACK
        state[0] = ws.shape[0]
        for c in range(ws.shape[0]):
            state[1 + c] = ws[c]

    xs = 0.0
    for i in range(n):
        xs += x[i]
    if not math.isfinite(xs):
        return zero, CODE_INFEASIBLE
    hard_A = rows[h0 : h0 + mh]
    lo = ext[:mh]
    hi = ext[mh : 2 * mh]
    x, ax, s_up, worst, wmin = check_kernel(x, l_vec[:n], u_vec[:n], hard_A, lo, hi)
    if wmin == math.inf:
        wmin = 0.0
    atol = fc[_ATOL]
    vtol = fc[_VTOL]
    ptol = fc[_PTOL] / dt
    side = oi + _O_HEAD
    code = CODE_OK
    if wmin < -min(vtol, ptol):
        pm = _FC_HEAD + ne
        n_bad = 0
        worst_bad = 0.0
        for r in range(mh):
            tol = fc[pm + r] * (ptol - vtol) + vtol
            if worst[r] < -tol:
                state[side + mh + r] = 1
                n_bad += 1
                worst_bad = min(worst_bad, worst[r])
        if n_bad:
            # Move toward the anchor (which meets every row) by the largest s ∈ [0, 1]
            # that meets every row: x = anchor + s (x − anchor).
            code = CODE_SCALED
            s = math.inf
            for r in range(mh):
                a0 = 0.0
                for j in range(n):
                    a0 += hard_A[r, j] * anchor[j]
                dv = ax[r] - a0
                s_hi = (hi[r] - a0) / dv if ax[r] > hi[r] else 1.0
                s_lw = (lo[r] - a0) / dv if ax[r] < lo[r] else 1.0
                if math.isnan(s_hi) or math.isnan(s_lw):
                    s = math.nan
                elif not math.isnan(s):
                    s = min(s, s_hi, s_lw)
            if math.isnan(s):
                s = 0.0
            s = min(max(s, 0.0), 1.0)
            xr = np.empty(n)
            for i in range(n):
                xr[i] = anchor[i] + s * (x[i] - anchor[i])
            ok = True
            for r in range(mh):
                acc = 0.0
                for j in range(n):
                    acc += hard_A[r, j] * xr[j]
                su = hi[r] - acc
                wr = min(su, acc - lo[r])
                s_up[r], worst[r] = su, wr
                if wr < -(fc[pm + r] * (ptol - vtol) + vtol):
                    ok = False
            if not ok:
                s = 0.0
                for i in range(n):
                    xr[i] = anchor[i]
                for r in range(mh):
                    acc = 0.0
                    for j in range(n):
                        acc += hard_A[r, j] * xr[j]
                    su = hi[r] - acc
                    s_up[r], worst[r] = su, min(su, acc - lo[r])
            x = xr
            of[0] = s
            of[1] = -worst_bad
    for r in range(mh):
        if worst[r] <= atol:
            state[side + r] = 1 if s_up[r] == worst[r] else -1
            if code == CODE_OK:
                code = CODE_LIMITED
    return x, code


# The whole step's packed buffers (``control_kernel``): ``fb`` (float64) holds the
# constants and the outputs, ``ib`` (int64) the offsets into both, the integer constants,
# the warm set and the per-call integer outputs. Two arrays instead of twelve: numba's
# dispatch costs ~60-100 ns per array argument (measured: 12 arguments 1.27 µs, 6 0.42 µs).
# Header of ``ib``: where each piece starts (and its size) in ``fb`` or ``ib``.
(
    _H_FC, _H_NFC, _H_ROWS, _H_NROWS, _H_BINV, _H_BR, _H_BW, _H_PA, _H_NP, _H_VA, _H_NV,
    _H_COEF, _H_NCOEF, _H_OUT, _H_OF, _H_IC, _H_NIC, _H_BIDX, _H_STATE, _H_NSTATE, _H_GOV,
    _H_ACT, _H_NACT, _H_LEN,
) = range(24)  # fmt: skip
# From ib[_H_ACT], ib[_H_NACT] codes of the active hard rows, in row order: 2 r + 1 for row
# r's upper side, 2 r for its lower side (so naming them is one list lookup each).
# ``fb`` starts with L1, Ln, L2, Lg and the motor matrix (6×6, row-major).
_K_M = 4
# The outputs in ``fb`` from ib[_H_OUT]: χ̇, χ + χ̇ dt, the motors of χ + χ̇ dt, the tip at
# χ, ∂p/∂χ at χ (3×6, row-major).
_OUT_CHI_DOT, _OUT_NEXT, _OUT_MOTORS, _OUT_TIP, _OUT_J, _OUT_LEN = 0, 6, 12, 18, 21, 39

_FB = types.Array(types.float64, 1, "C")
_IB = types.Array(types.int64, 1, "C")


@njit(cache=True, error_model="numpy", inline="always")
def _step_given_j(
    J: FloatArray,
    chi: FloatArray,
    xdot_ref: FloatArray,
    chi_dot_prev: FloatArray,
    dt: float,
    fb: FloatArray,
    ib: IntArray,
) -> int:
    """Everything of the step after the FK (``control_kernel``), shapes already checked."""
    fc = fb[ib[_H_FC] : ib[_H_FC] + ib[_H_NFC]]
    nr = ib[_H_NROWS]
    rows = fb[ib[_H_ROWS] : ib[_H_ROWS] + 6 * nr].reshape((nr, 6))
    br, bw = ib[_H_BR], ib[_H_BW]
    binv = fb[ib[_H_BINV] : ib[_H_BINV] + br * bw].reshape((br, bw))
    bidx = ib[ib[_H_BIDX] : ib[_H_BIDX] + br * bw].reshape((br, bw))
    ic = ib[ib[_H_IC] : ib[_H_IC] + ib[_H_NIC]]
    state = ib[ib[_H_STATE] : ib[_H_STATE] + ib[_H_NSTATE]]
    of = fb[ib[_H_OF] : ib[_H_OF] + 2]
    x, code = fused_kernel(J, xdot_ref, chi, chi_dot_prev, dt, fc, rows, binv, bidx, ic, state, of)
    o = ib[_H_OUT]
    # χ̇_prev may be the previous call's output (a view of fb): it has been read by now.
    for i in range(6):
        fb[o + _OUT_CHI_DOT + i] = x[i]
        fb[o + _OUT_NEXT + i] = chi[i] + x[i] * dt  # as NumPy's chi + chi_dot * dt
    for r in range(6):
        acc = 0.0
        for j in range(6):
            acc += fb[_K_M + 6 * r + j] * fb[o + _OUT_NEXT + j]
        fb[o + _OUT_MOTORS + r] = acc
    for i in range(3):
        for j in range(6):
            fb[o + _OUT_J + 6 * i + j] = J[i, j]
    if code <= CODE_SCALED:
        npos, nv = ib[_H_NP], ib[_H_NV]
        pa, va = ib[_H_PA], ib[_H_VA]
        keeps = step_keeps_rows(
            fb[pa : pa + 6 * npos].reshape((npos, 6)),
            fb[pa + 6 * npos : pa + 7 * npos],
            fb[pa + 7 * npos : pa + 8 * npos],
            fb[va : va + 6 * nv].reshape((nv, 6)),
            fb[va + 6 * nv : va + 7 * nv],
            fb[va + 7 * nv : va + 8 * nv],
            chi,
            x,
            dt,
        )
        ib[_H_GOV] = 1 if keeps else 0
    n_act = 0
    if code == CODE_LIMITED or code == CODE_SCALED:
        mh = ic[_MH]
        side = 1 + 6 + _O_HEAD
        a0 = ib[_H_ACT]
        for r in range(mh):
            v = state[side + r]
            if v != 0:
                ib[a0 + n_act] = 2 * r + (1 if v > 0 else 0)
                n_act += 1
    ib[_H_NACT] = n_act
    return code


@njit(types.int64(VECTOR, VECTOR, VECTOR, F8, _FB, _IB), cache=True, error_model="numpy")
def control_kernel(
    chi: FloatArray,
    xdot_ref: FloatArray,
    chi_dot_prev: FloatArray,
    dt: float,
    fb: FloatArray,
    ib: IntArray,
) -> int:
    """The whole control step in one call: FK and ∂p/∂χ at χ, then ``fused_kernel`` (build,
    free minimiser, dual active set, check and repair), then χ + χ̇ dt, its motors and the
    governor's verdict (``step_keeps_rows`` on the position and velocity rows: 1 when the
    loop's governor would pass χ̇ unchanged). Outputs in ``fb`` (``_OUT_*``) and ``ib``;
    returns the status code (``CODE_*``)."""
    ib[_H_GOV] = 0
    ib[_H_NACT] = 0
    if not (chi.shape[0] == 6 and xdot_ref.shape[0] == 3 and chi_dot_prev.shape[0] == 6):
        return CODE_BAD_SHAPE
    nc = ib[_H_NCOEF]
    coeffs = fb[ib[_H_COEF] : ib[_H_COEF] + 5 * nc].reshape((5, nc))
    tip, J = tip_and_jacobian_kernel(fb[0], fb[1], fb[2], fb[3], chi, True, coeffs)
    o = ib[_H_OUT]
    for i in range(3):
        fb[o + _OUT_TIP + i] = tip[i]
    return _step_given_j(J, chi, xdot_ref, chi_dot_prev, dt, fb, ib)


@njit(types.int64(MATRIX, VECTOR, VECTOR, VECTOR, F8, _FB, _IB), cache=True, error_model="numpy")
def control_kernel_j(
    J: FloatArray,
    chi: FloatArray,
    xdot_ref: FloatArray,
    chi_dot_prev: FloatArray,
    dt: float,
    fb: FloatArray,
    ib: IntArray,
) -> int:
    """``control_kernel`` with ∂p/∂χ given (the loop has it from its own FK, whose model
    may be another than this step's ``params``): the tip output is left as it was."""
    ib[_H_GOV] = 0
    ib[_H_NACT] = 0
    if not (
        chi.shape[0] == 6
        and xdot_ref.shape[0] == 3
        and chi_dot_prev.shape[0] == 6
        and J.shape[0] == 3
        and J.shape[1] == 6
    ):
        return CODE_BAD_SHAPE
    return _step_given_j(J, chi, xdot_ref, chi_dot_prev, dt, fb, ib)


class FusedStep:
    """The control step of one StepLimits and Weights as one compiled call (module doc).

    Persistent: it keeps the dual active set's working set from cycle to cycle (a stale
    set is safe, only wasted work). Make a new one when the limits or weights change."""

    def __init__(
        self,
        limits: StepLimits,
        weights: Weights,
        tol: float = 1e-11,
        max_iter: int = 200,
        params: kinematics.ManipulatorParams | None = None,
    ) -> None:
        self.limits = limits
        self.weights = weights
        self.params = params
        lay = limits.layout
        mh, m = lay.mh, lay.m
        fc = np.concatenate(
            [
                weights._w_vec,  # type: ignore[attr-defined]
                weights._diag_vec,  # type: ignore[attr-defined]
                weights._smooth,  # type: ignore[attr-defined]
                weights._pull_vec,  # type: ignore[attr-defined]
                weights._rest,  # type: ignore[attr-defined]
                lay.accel_max,
                [limits.margin_time_s, limits.active_tolerance, limits.position_tolerance],
                [limits.velocity_tolerance, tol],
                lay.ext_base,
                lay.pos_mask,
            ]
        )
        assert fc.shape[0] == _FC_HEAD + 2 * mh + 2 + mh
        blocks = [lay.ext_A, lay.src_A, lay.solver_A, lay.hard_A]
        offsets = np.cumsum([0] + [b.shape[0] for b in blocks])
        rows = np.ascontiguousarray(np.vstack(blocks))
        ic = np.array(
            [lay.mp, lay.ms, mh, m, int(lay.has_accel), max_iter, *offsets[:4].tolist()],
            dtype=np.int64,
        )
        self._fc = _frozen(fc)
        self._rows = _frozen(rows)
        self._binv = _frozen(np.ascontiguousarray(lay.bound_inv, dtype=np.float64))
        self._bidx = _frozen(np.ascontiguousarray(lay.bound_idx, dtype=np.intp))
        self._ic = _frozen(ic)
        self._mh = mh
        self._fallback: object | None = None
        self._pack(params)
        self._code = CODE_OK
        self._ns = 0
        self._inputs: tuple[FloatArray, FloatArray, FloatArray, float, FloatArray | None] | None
        self._inputs = None

    def _pack(self, params: kinematics.ManipulatorParams | None) -> None:
        """The two buffers of ``control_kernel`` (layout beside it). Without ``params`` the
        lengths and motor matrix are NaN and only ``solve`` (J given) is meaningful."""
        if params is None:
            kin = np.full(_K_M + 36, math.nan)
        else:
            lengths = [params.L1_mm, params.Ln_mm, params.L2_mm, params.Lg_mm]
            kin = np.concatenate([lengths, kinematics.motor_matrix(params).ravel()])
        pos, vel = self.limits.position, self.limits.velocity
        f_parts = [
            kin,
            _COEFFS.ravel(),
            self._fc,
            self._rows.ravel(),
            self._binv.ravel(),
            np.ravel(pos.A), pos.lower, pos.upper,
            np.ravel(vel.A), vel.lower, vel.upper,
            np.zeros(2),  # of: the repair's factor, the raw answer's worst violation
            np.zeros(_OUT_LEN),
        ]  # fmt: skip
        f_off = np.cumsum([0] + [len(a) for a in f_parts]).tolist()
        fb = np.ascontiguousarray(np.concatenate(f_parts), dtype=np.float64)
        n_state = 1 + N_DOF + _O_HEAD + 2 * self._mh
        i_parts = [
            np.zeros(_H_LEN), self._ic, self._bidx.ravel(), np.zeros(n_state), np.zeros(self._mh)
        ]  # fmt: skip
        i_off = np.cumsum([0] + [len(a) for a in i_parts]).tolist()
        ib = np.ascontiguousarray(np.concatenate(i_parts), dtype=np.int64)
        br, bw = self._binv.shape
        head = {
            _H_FC: f_off[2], _H_NFC: len(self._fc), _H_ROWS: f_off[3],
            _H_NROWS: self._rows.shape[0], _H_BINV: f_off[4], _H_BR: br, _H_BW: bw,
            _H_PA: f_off[5], _H_NP: len(pos.lower), _H_VA: f_off[8], _H_NV: len(vel.lower),
            _H_COEF: f_off[1], _H_NCOEF: _COEFFS.shape[1], _H_OF: f_off[11],
            _H_OUT: f_off[12], _H_IC: i_off[1], _H_NIC: len(self._ic), _H_BIDX: i_off[2],
            _H_STATE: i_off[3], _H_NSTATE: n_state, _H_ACT: i_off[4],
        }  # fmt: skip
        for k, v in head.items():
            ib[k] = v
        self._fb, self._ib = fb, ib
        # Views shared by ``solve`` and ``step``: one warm set, one set of outputs.
        self._state = ib[i_off[3] : i_off[3] + n_state]
        self._act = ib[i_off[4] : i_off[4] + self._mh]
        lay = self.limits.layout
        self._side_names = [
            n for pair in zip(lay.lower_names, lay.upper_names, strict=True) for n in pair
        ]
        self._of = fb[f_off[11] : f_off[11] + 2]
        o = f_off[12]
        self.chi_dot: FloatArray = fb[o + _OUT_CHI_DOT : o + _OUT_CHI_DOT + 6]
        """``step``'s χ̇ (a view, overwritten by the next call: copy what you keep)."""
        self.chi_next: FloatArray = fb[o + _OUT_NEXT : o + _OUT_NEXT + 6]
        """χ + χ̇ dt, computed as NumPy's ``chi + chi_dot * dt`` (the same bits)."""
        self.motors: FloatArray = fb[o + _OUT_MOTORS : o + _OUT_MOTORS + 6]
        """The motor setpoints of χ + χ̇ dt (the motor matrix as loops: ~1e-16 from NumPy's)."""
        self.tip: FloatArray = fb[o + _OUT_TIP : o + _OUT_TIP + 3]
        """The model tip at χ (mm)."""
        self.jacobian: FloatArray = fb[o + _OUT_J : o + _OUT_J + 18].reshape(3, 6)
        """∂p/∂χ at χ (3×6)."""

    @property
    def governed(self) -> bool:
        """After ``step``: the governor's common case holds (χ + χ̇ dt keeps every position
        row and χ̇ every velocity row, ``step_keeps_rows``), so it would pass χ̇ with α = 1."""
        return bool(self._ib[_H_GOV])

    def step(
        self,
        chi: FloatArray,
        xdot_ref: FloatArray,
        chi_dot_prev: FloatArray,
        dt_s: float,
        J: FloatArray | None = None,
    ) -> int:
        """The whole control step as one compiled call (``control_kernel``): FK and ∂p/∂χ
        at χ, the QP step, χ + χ̇ dt, its motors and the governor's verdict. Returns the
        status code (``CODE_*``; ``CODE_OK`` and ``CODE_LIMITED`` are the common cycles);
        the outputs are the views ``chi_dot``, ``chi_next``, ``motors``, ``tip``,
        ``jacobian`` and ``governed``. Nothing is allocated in Python: ``result()`` builds
        the ``StepResult`` (names, reasons) only when asked. Above ``CODE_SCALED`` (invalid
        input, the dual refused) the views hold zero velocity and the answer is
        ``result()``'s (which then runs the reference path: DAQP, or the reason).
        Needs the ``params`` of the constructor. With ``J`` given (3×6) the FK is not run:
        the call uses that ∂p/∂χ (the loop's, from its own model) and ``tip`` is stale."""
        if self.params is None:
            raise RuntimeError("FusedStep.step needs the params of the constructor")
        t0 = time.perf_counter_ns()
        try:
            if J is None:
                code: int = control_kernel(chi, xdot_ref, chi_dot_prev, dt_s, self._fb, self._ib)
            else:
                code = control_kernel_j(J, chi, xdot_ref, chi_dot_prev, dt_s, self._fb, self._ib)
        except (TypeError, ValueError):  # not float64 arrays / not a number: no dispatch
            code = CODE_BAD_SHAPE
        self._ns = time.perf_counter_ns() - t0
        self._code = code
        self._inputs = (chi, xdot_ref, chi_dot_prev, dt_s, J)
        return code

    def brief(self) -> tuple[FloatArray, str, tuple[str, ...], int, float] | None:
        """The last ``step``'s answer when it was a common cycle (nothing repaired, no
        braking: the cases ``result()`` builds from the kernel's outputs alone) as (χ̇, a
        copy; the status name; the active rows' names; iterations; solve_us), without the
        ``StepResult``; None for every other cycle (ask ``result()``)."""
        code = self._code
        st = self._state
        if code > CODE_LIMITED or st[1 + N_DOF + _O_BRAKE]:
            return None
        n = int(self._ib[_H_NACT])
        names = self._side_names
        active = () if n == 0 else tuple([names[c] for c in self._act[:n].tolist()])
        it = int(st[1 + N_DOF + _O_IT])
        return self.chi_dot.copy(), _NAME_OF_CODE[code], active, it, self._ns * 1e-3

    def result(self) -> StepResult:
        """The last ``step``'s ``StepResult``, as ``solve`` would give it for the same
        input with J the model's (solve_us: the compiled call's time; a cycle that needs
        the reference path, invalid input or a fallback, solves there now)."""
        assert self._inputs is not None and self.params is not None, "result() before step()"
        chi, xdot_ref, prev, dt_s, J_in = self._inputs
        code = self._code
        brief = self.brief()
        if brief is not None:
            # The common cycles: nothing repaired, no braking (brief's answer, as an object).
            x, _, active, it, us = brief
            return StepResult(x, STATUS_OF_CODE[code], active, (), it, 0.0, us)
        x = self.chi_dot.copy()
        t0 = time.perf_counter_ns() - self._ns
        J: FloatArray = self.jacobian.copy()
        if code in (CODE_INVALID, CODE_BAD_SHAPE):
            x = np.zeros(N_DOF)
            if J_in is not None:
                J = J_in
            else:
                try:
                    _, J = kinematics.tip_and_position_jacobian_chi(self.params, chi)
                except (TypeError, ValueError) as exc:
                    return _zero(Status.INVALID, str(exc), t0)
        return self._slow(code, x, J, xdot_ref, chi, prev, dt_s, t0)

    def solve(
        self,
        J: FloatArray,
        xdot_ref: FloatArray,
        chi: FloatArray,
        chi_dot_prev: FloatArray,
        dt_s: float,
    ) -> StepResult:
        """The step's ``StepResult`` (as ``make_solver("dual").solve(qp.build(...))``).

        build_us is 0: the build is inside the one call, whose time is solve_us. Never
        raises for per-cycle input: malformed or non-finite input gives INVALID and zero
        velocity with the reference build's reason (naming the input)."""
        t0 = time.perf_counter_ns()
        try:
            x, code = fused_kernel(
                J, xdot_ref, chi, chi_dot_prev, dt_s,
                self._fc, self._rows, self._binv, self._bidx, self._ic, self._state, self._of,
            )  # fmt: skip
        except (TypeError, ValueError):  # not float64 arrays / not a number: no dispatch
            code = CODE_BAD_SHAPE
            x = np.zeros(N_DOF)
        st = self._state
        if code == CODE_OK and not st[1 + N_DOF + _O_BRAKE]:
            # The common cycle: no row active, no repair, no braking; nothing to name.
            it = int(st[1 + N_DOF + _O_IT])
            return StepResult(x, Status.OK, (), (), it, 0.0, (time.perf_counter_ns() - t0) * 1e-3)
        return self._slow(code, x, J, xdot_ref, chi, chi_dot_prev, dt_s, t0)

    def problem(
        self,
        J: FloatArray,
        xdot_ref: FloatArray,
        chi: FloatArray,
        chi_dot_prev: FloatArray,
        dt_s: float,
    ) -> Problem:
        """The cycle's ``Problem`` (``qp.build``), built only when someone asks."""
        return build(J, xdot_ref, chi, chi_dot_prev, dt_s, self.limits, self.weights)

    def _slow(
        self,
        code: int,
        x: FloatArray,
        J: FloatArray,
        xdot_ref: FloatArray,
        chi: FloatArray,
        chi_dot_prev: FloatArray,
        dt_s: float,
        t0: int,
    ) -> StepResult:
        st = self._state
        base = 1 + N_DOF
        it = int(st[base + _O_IT])
        if code in (CODE_INVALID, CODE_BAD_SHAPE):
            pr = self.problem(J, xdot_ref, chi, chi_dot_prev, dt_s)
            if pr.valid:
                # Input the reference converts (a list, float32): solved on its path.
                return DualSolver().solve(pr)._replace(build_us=0.0)
            return _zero(Status.INVALID, pr.reason, t0)
        if code == CODE_FALLBACK:
            if self._fallback is None:
                self._fallback = DaqpSolver()
            assert isinstance(self._fallback, DaqpSolver)
            res = self._fallback.solve(self.problem(J, xdot_ref, chi, chi_dot_prev, dt_s))
            note = f"dual active set {DUAL_STATUS[int(st[base + _O_FLAG])]}, solved by daqp"
            return res._replace(
                reason="; ".join(r for r in (note, res.reason) if r),
                iterations=res.iterations + it,
                build_us=0.0,
                solve_us=(time.perf_counter_ns() - t0) * 1e-3,
            )
        if code == CODE_INFEASIBLE:
            return _zero(Status.INFEASIBLE, "dual: solver returned a non-finite x", t0, it)
        lay = self.limits.layout
        mh = self._mh
        side = st[base + _O_HEAD : base + _O_HEAD + mh]
        active = tuple(
            lay.upper_names[i] if side[i] > 0 else lay.lower_names[i]
            for i in np.flatnonzero(side).tolist()
        )
        violated: tuple[str, ...] = ()
        detail = ""
        if code == CODE_SCALED:
            bad = st[base + _O_HEAD + mh : base + _O_HEAD + 2 * mh]
            violated = tuple(lay.hard_names[i] for i in np.flatnonzero(bad).tolist())
            detail = (
                f"raw answer broke {', '.join(violated)} (by up to {self._of[1]:.3g}); "
                f"moved toward the feasible anchor by factor {self._of[0]:.6g}"
            )
        braking = (
            "acceleration bound relaxed to brake (a position/velocity row needed it)"
            if st[base + _O_BRAKE]
            else ""
        )
        reason = f"{detail}; {braking}" if detail and braking else detail or braking
        return StepResult(
            x,
            STATUS_OF_CODE[code],
            active,
            violated,
            it,
            0.0,
            (time.perf_counter_ns() - t0) * 1e-3,
            reason,
        )


def _zero(status: Status, reason: str, t0: int, it: int = 0) -> StepResult:
    us = (time.perf_counter_ns() - t0) * 1e-3
    return StepResult(np.zeros(N_DOF), status, (), (), it, 0.0, us, reason)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a
