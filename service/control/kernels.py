"""Compiled (numba) per-cycle arithmetic of the estimator, the backlash compensation and the
motor-following monitor.

Each kernel does exactly the operations of the plain-Python code it replaces, in the same
order, on packed float64 state arrays; compiled without fast-math, every product, sum,
``exp`` and ``sqrt`` is the same IEEE operation, so the results agree to the last bit
(tests/service/test_kernels.py holds each kernel to its Python reference, which stays:
``identification.ResponseState``, ``compensation.apply_reference``,
``safety.MotorFollowingMonitor.record_reference``). Why compiled: these are loops over three
or six plain floats that run on every 2 ms cycle, where the interpreter's cost (~15-25 µs a
cycle for the three) was most of the loop's compute.

Python's ``min``/``max`` are written out as the branches they are (``max(a, b)`` is ``b if
b > a else a``), so even the sign of a zero is the same.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numpy.typing import NDArray

from kinematics.compiled import F8, MATRIX, VECTOR
from service.control.compiled import rows_hold

Array = NDArray[np.float64]

_WVEC = types.Array(types.float64, 1, "C")
_WMAT = types.Array(types.float64, 2, "C")
_IVEC = types.Array(types.int64, 1, "C")
_B = types.boolean

#: Layout of one expected response (``ResponseState``) in a packed array: the time, then
#: lag, position, velocity, S_ω, Ṡ_ω, S_ζ, Ṡ_ζ (three each).
R_T, R_LAG, R_POS, R_VEL, R_SW, R_SWD, R_SZ, R_SZD = 0, 1, 4, 7, 10, 13, 16, 19
R_LEN = 22
#: The estimator's identified-response state: the identified response, the response of the
#: model in use, and that model's ω (rad/s) and ζ.
P_RESP, P_CTL, P_W, P_Z = 0, R_LEN, 2 * R_LEN, 2 * R_LEN + 1
P_LEN = 2 * R_LEN + 2


@njit(cache=True)
def _pmax(a: float, b: float) -> float:
    # Python's max(a, b): the first unless the second is larger.
    return b if b > a else a


@njit(cache=True)
def _pmin(a: float, b: float) -> float:
    return b if b < a else a


@njit(cache=True)
def response_init(st: Array, o: int, t_s: float, u: Array) -> None:
    """``ResponseState(u, t_s)`` into ``st[o : o + R_LEN]``."""
    st[o + R_T] = t_s
    for i in range(3):
        st[o + R_LAG + i] = u[i]
        st[o + R_POS + i] = u[i]
        st[o + R_VEL + i] = 0.0
        st[o + R_SW + i] = 0.0
        st[o + R_SWD + i] = 0.0
        st[o + R_SZ + i] = 0.0
        st[o + R_SZD + i] = 0.0


@njit(cache=True)
def response_advance(
    st: Array, o: int, t_s: float, u: Array, tau_s: float, w: float, zeta: float
) -> None:
    """``ResponseState.advance`` on the packed response at ``st[o:]``."""
    dt = _pmax(t_s - st[o + R_T], 0.0)
    st[o + R_T] = t_s
    if tau_s > 0.0:
        k = 1.0 - math.exp(-dt / tau_s)
        for i in range(3):
            st[o + R_LAG + i] += k * (u[i] - st[o + R_LAG + i])
    else:
        for i in range(3):
            st[o + R_LAG + i] = u[i]
    n = max(1, math.ceil(dt * w * 20.0))
    h = dt / n
    ww = w * w
    cz = 2.0 * zeta * w
    for _ in range(n):
        for i in range(3):
            lag = st[o + R_LAG + i]
            pos = st[o + R_POS + i]
            vel = st[o + R_VEL + i]
            sw = st[o + R_SW + i]
            swd = st[o + R_SWD + i]
            sz = st[o + R_SZ + i]
            szd = st[o + R_SZD + i]
            e = lag - pos
            acc = ww * e - cz * vel
            aw = 2.0 * w * e - ww * sw - 2.0 * zeta * vel - cz * swd
            az = -ww * sz - 2.0 * w * vel - cz * szd
            vel += h * acc
            pos += h * vel
            swd += h * aw
            sw += h * swd
            szd += h * az
            sz += h * szd
            st[o + R_POS + i] = pos
            st[o + R_VEL + i] = vel
            st[o + R_SW + i] = sw
            st[o + R_SWD + i] = swd
            st[o + R_SZ + i] = sz
            st[o + R_SZD + i] = szd


@njit((_WVEC, _B, F8, VECTOR, F8, F8, F8, _B, F8, F8, F8), cache=True)
def predicted_identified(
    st: Array,
    init: bool,
    t_s: float,
    u: Array,
    tau_s: float,
    w_id: float,
    z_id: float,
    trusted: bool,
    w_nom: float,
    z_nom: float,
    blend_s: float,
) -> Array:
    """One cycle of ``TipEstimator._predicted_identified`` on the packed state ``st``
    (``P_LEN``): advance the identified response (ω, ζ = ``w_id``, ``z_id``), move the
    model in use toward the identified one (``trusted``) or the nominal one (``w_nom``,
    ``z_nom``) over ``blend_s``, advance its response, and return the history row (24:
    lag, x, ẋ, S_ω, S_ζ, the lag's rate; the model in use's position and rate). ``init``:
    start both responses at ``u`` instead."""
    if init:
        response_init(st, P_RESP, t_s, u)
        response_init(st, P_CTL, t_s, u)
    else:
        dt = _pmax(t_s - st[P_CTL + R_T], 0.0)
        response_advance(st, P_RESP, t_s, u, tau_s, w_id, z_id)
        if trusted:
            w_to, z_to = w_id, z_id
        else:
            w_to, z_to = w_nom, z_nom
        a = 1.0 - math.exp(-dt / blend_s) if blend_s > 0.0 else 1.0
        st[P_W] += a * (w_to - st[P_W])
        st[P_Z] += a * (z_to - st[P_Z])
        response_advance(st, P_CTL, t_s, u, tau_s, st[P_W], st[P_Z])
    row = np.empty(24)
    for i in range(3):
        row[i] = st[P_RESP + R_LAG + i]
        row[3 + i] = st[P_RESP + R_POS + i]
        row[6 + i] = st[P_RESP + R_VEL + i]
        row[9 + i] = st[P_RESP + R_SW + i]
        row[12 + i] = st[P_RESP + R_SZ + i]
        row[15 + i] = (u[i] - st[P_RESP + R_LAG + i]) / tau_s if tau_s > 0.0 else 0.0
        row[18 + i] = st[P_CTL + R_POS + i]
        row[21 + i] = st[P_CTL + R_VEL + i]
    return row


#: The smoothing filter's state: the applied correction (3), its rate (3), the time.
S_C, S_RATE, S_T = 0, 3, 6
S_LEN = 7


@njit((_WVEC, F8, VECTOR, F8), cache=True)
def smooth_advance(sm: Array, t_s: float, c: Array, w: float) -> None:
    """``TipEstimator._smooth`` after its first call: carry the applied correction
    ``sm[S_C:]`` toward ``c`` through the critically damped filter of ω_s = ``w`` (rad/s)."""
    dt = _pmax(t_s - sm[S_T], 0.0)
    sm[S_T] = t_s
    n = max(1, math.ceil(dt * w * 10.0))
    h = dt / n
    for _ in range(n):
        for i in range(3):
            sm[S_RATE + i] += h * (w * w * (c[i] - sm[S_C + i]) - 2.0 * w * sm[S_RATE + i])
            sm[S_C + i] += h * sm[S_RATE + i]


@njit((VECTOR, VECTOR, F8, _WVEC, _WVEC, _WVEC, VECTOR, F8, F8, F8, F8, VECTOR), cache=True)
def backlash_apply(
    motors: Array,
    rates: Array,
    dt_s: float,
    direction: Array,
    offset: Array,
    speed: Array,
    widths: Array,
    rate: float,
    accel: float,
    band: float,
    share: float,
    flank_rows: Array,
) -> Array:
    """``BacklashCompensator.apply`` on its state (``direction``, ``offset``, ``speed``,
    6 each, updated in place); ``accel`` NaN for no acceleration limit; ``flank_rows`` the
    force law's 4×5 affine rows flattened (empty for the law "motion"). Returns the motor
    setpoints with the offsets added."""
    step = rate * dt_s
    has_accel = not math.isnan(accel)
    dv = accel * dt_s if has_accel else 0.0
    has_flank = flank_rows.shape[0] > 0
    m2, m3, m4, m5 = motors[2], motors[3], motors[4], motors[5]
    for k in range(4):
        i = 2 + k
        if rates[i] > band:
            direction[i] = 1.0
        elif rates[i] < -band:
            direction[i] = -1.0
        half = 0.5 * widths[k]
        if not has_flank:
            target = half * direction[i]
        else:
            r = 5 * k
            flank = (
                flank_rows[r] * m2
                + flank_rows[r + 1] * m3
                + flank_rows[r + 2] * m4
                + flank_rows[r + 3] * m5
                - flank_rows[r + 4]
            )
            sit = _pmin(_pmax(flank, -half), half)
            target = share * sit + (1.0 - share) * half * direction[i]
        if not has_accel:
            offset[i] += _pmin(_pmax(target - offset[i], -step), step)
            continue
        e = target - offset[i]
        n = 0.5 * (math.sqrt(1.0 + 8.0 * abs(e) / (dv * dt_s)) - 1.0)
        v_stop = _pmin(rate, n * dv)
        v_want = v_stop if e > 0.0 else -v_stop
        v_arrive = e / dt_s
        if abs(v_arrive - speed[i]) <= dv and abs(v_arrive) <= dv:
            offset[i] = target
            speed[i] = 0.0
            continue
        v = speed[i] + _pmin(_pmax(v_want - speed[i], -dv), dv)
        offset[i] += v * dt_s
        speed[i] = v
    out = np.empty(6)
    for i in range(6):
        out[i] = motors[i] + offset[i]
    return out


@njit(
    (_WVEC, _WVEC, _IVEC, VECTOR, VECTOR, VECTOR, F8, types.int64, F8, F8, VECTOR, VECTOR,
     _WVEC),
    cache=True,
)  # fmt: skip
def following_record(
    pred: Array,
    vel: Array,
    runs: NDArray[np.int64],
    tol: Array,
    vmaxs: Array,
    amaxs: Array,
    lag: float,
    cycles: int,
    dt_s: float,
    decay: float,
    sent: Array,
    enc: Array,
    worst: Array,
) -> int:
    """``MotorFollowingMonitor.record``'s per-motor loop on its state (``pred``, ``vel``,
    ``runs``, updated in place). Returns the worst failing motor (-1: none) and writes its
    excess and allowance into ``worst[0:2]``."""
    j_worst = -1
    e_worst = 0.0
    a_worst = 0.0
    for j in range(sent.shape[0]):
        sj = sent[j]
        p = pred[j]
        v = (sj - p) * decay
        vmax = vmaxs[j]
        if v > vmax:
            v = vmax
        elif v < -vmax:
            v = -vmax
        dv = amaxs[j] * dt_s
        vp = vel[j]
        if v > vp + dv:
            v = vp + dv
        elif v < vp - dv:
            v = vp - dv
        vel[j] = v
        p += v * dt_s
        pred[j] = p
        e = abs(sj - enc[j]) - abs(sj - p)
        allowed = tol[j] + lag * abs(v)
        if e > allowed:
            runs[j] += 1
            if runs[j] >= cycles and (j_worst < 0 or e > e_worst):
                j_worst, e_worst, a_worst = j, e, allowed
        elif runs[j]:
            runs[j] = 0
    worst[0] = e_worst
    worst[1] = a_worst
    return j_worst


@njit((MATRIX, VECTOR, VECTOR, VECTOR, F8, VECTOR, VECTOR, VECTOR), cache=True)
def step_is_clean(
    A: Array,
    lower: Array,
    upper: Array,
    chi: Array,
    tol: float,
    motors: Array,
    sent: Array,
    step_max: Array,
) -> bool:
    """The loop's common case after a step, in one call: every position row holds at χ
    within ``tol`` (``compiled.rows_hold``) and every motor moves by at most ``step_max``
    from what was sent (|m − m_sent| ≤ step_max). False sends the caller to its exact
    count (``safety.violations`` and the speed excess), which decides as before."""
    if not rows_hold(A, lower, upper, chi, tol):
        return False
    for i in range(motors.shape[0]):
        if not abs(motors[i] - sent[i]) <= step_max[i]:
            return False
    return True


_CMAT = types.Array(types.float64, 2, "C", readonly=True)


@njit((VECTOR, VECTOR, F8, _CMAT), cache=True)
def advance_and_map(
    chi: Array, chi_dot: Array, dt_s: float, M: Array
) -> tuple[Array, Array, Array]:
    """The loop's χ ← χ + χ̇ dt and its motor map, in one call: (χ + χ̇ dt, M (χ + χ̇ dt),
    M χ̇), each a new array; the products BLAS's, as NumPy's ``M @ v``."""
    n = chi.shape[0]
    c = np.empty(n)
    v = np.empty(n)
    for i in range(n):
        c[i] = chi[i] + chi_dot[i] * dt_s
        v[i] = chi_dot[i]
    return c, np.dot(M, c), np.dot(M, v)


@njit((VECTOR, VECTOR, VECTOR, VECTOR, _B, F8, F8, F8, F8), cache=True)
def qp_law_xdot(
    p_d: Array,
    v_d: Array,
    a_d: Array,
    p_fb: Array,
    lead_on: bool,
    lead_s: float,
    lead2_s2: float,
    gain_1_s: float,
    max_correction_mm_s: float,
) -> Array:
    """The QP law's task velocity (``QPController.step``, its reference in
    ``QPController.xdot_reference``): with ``lead_on``, p_ref = p_d + T1 ṗ_d + T2 p̈_d and
    v_ref = ṗ_d + T1 p̈_d (else p_d, ṗ_d); ẋ_ref = v_ref + K (p_ref − p̂), the feedback term
    capped at ``max_correction_mm_s`` in norm (mm/s). ValueError unless all are 3-vectors."""
    if not (p_d.shape[0] == 3 and v_d.shape[0] == 3 and a_d.shape[0] == 3 and p_fb.shape[0] == 3):
        raise ValueError("qp_law_xdot takes 3-vectors")
    p_ref = np.empty(3)
    v_ref = np.empty(3)
    for i in range(3):
        if lead_on:
            p_ref[i] = p_d[i] + lead_s * v_d[i] + lead2_s2 * a_d[i]
            v_ref[i] = v_d[i] + lead_s * a_d[i]
        else:
            p_ref[i] = p_d[i]
            v_ref[i] = v_d[i]
    fb = np.empty(3)
    for i in range(3):
        fb[i] = gain_1_s * (p_ref[i] - p_fb[i])
    n = math.sqrt(fb[0] * fb[0] + fb[1] * fb[1] + fb[2] * fb[2])
    if n > max_correction_mm_s:
        f = max_correction_mm_s / n
        for i in range(3):
            fb[i] = fb[i] * f
    out = np.empty(3)
    for i in range(3):
        out[i] = v_ref[i] + fb[i]
    return out


#: The identifier's state size (θ = ω, ζ, δ, s (3), ṡ (3)).
N_THETA = 9


# θ, P and r are the identifier's own C-ordered arrays: the products run in BLAS.
@njit((_WVEC, _WMAT, F8), cache=True)
def ekf_predict(theta: Array, P: Array, dt_s: float) -> tuple[Array, Array]:
    """The identifier's prediction (``TipIdentifier.update``): the offsets drift at their
    rate over ``dt_s``, θ ← F θ, P ← F P Fᵀ. New arrays."""
    F = np.eye(N_THETA)
    F[3:6, 6:9] = np.eye(3) * dt_s
    return F @ theta, F @ P @ F.T


@njit((_WVEC, _WMAT, _WVEC, _B, VECTOR, VECTOR, VECTOR, VECTOR, F8), cache=True)
def ekf_correct(
    theta: Array,
    P: Array,
    r: Array,
    excited: bool,
    s_w: Array,
    s_z: Array,
    v: Array,
    q: Array,
    noise2: float,
) -> tuple[Array, Array, float]:
    """The identifier's correction (``TipIdentifier.update``): H = [S_ω S_ζ −ẋ I 0] when
    ``excited``, else [0 0 0 I 0] with the dynamics' gain rows zeroed (held); P + diag(q),
    the Kalman gain, θ + K r and the Joseph form of P. Returns the new θ and P and the
    post-update residual's square norm. The inverse of S is LAPACK's ``gesv`` on the
    identity, as numpy's ``inv`` computes it (the same bits)."""
    H = np.zeros((3, N_THETA))
    H[:, 3:6] = np.eye(3)
    if excited:
        H[:, 0] = s_w
        H[:, 1] = s_z
        H[:, 2] = -v
    P = P + np.diag(q)
    R = np.eye(3) * noise2
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.solve(S, np.eye(3))
    if not excited:
        K[:3, :] = 0.0
    th = theta + K @ r
    I_KH = np.eye(N_THETA) - K @ H
    P_new = I_KH @ P @ I_KH.T + K @ R @ K.T
    r_post = r - H @ (K @ r)
    return th, P_new, float(r_post @ r_post)


def _warm_blas() -> None:
    # The first call of these kernels in a process does a one-time set-up of the BLAS and
    # LAPACK they call (scipy's, through numba): measured 15 ms in the real-time loop
    # process (SCHED_FIFO, locked memory) against 0.7 ms in a plain one, and the board's
    # watchdog is three periods. Done here, at import, before any loop runs.
    theta, P = ekf_predict(np.zeros(N_THETA), np.eye(N_THETA), 0.01)
    z = np.zeros(3)
    ekf_correct(theta, P, z, True, z, z, z, np.zeros(N_THETA), 1.0)
    advance_and_map(np.zeros(6), np.zeros(6), 0.002, np.eye(6))


_warm_blas()
