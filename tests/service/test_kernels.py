"""The compiled per-cycle kernels (service.control.kernels) against their plain-Python
references, bit for bit: the expected responses of the identification, the correction's
smoothing, the backlash offset (both laws, with and without an acceleration limit) and the
motor-following monitor (its verdicts and its state)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.control import kernels
from service.control.compensation import (
    BacklashCompensationParams,
    BacklashCompensator,
    ForceFlank,
)
from service.control.identification import ResponseState
from service.control.safety import MotorFollowingMonitor


def _bits(a: object) -> bytes:
    return np.asarray(a, dtype=np.float64).tobytes()


def _packed(r: ResponseState) -> list[float]:
    return [r.t_s, *r.lag, *r.pos, *r.vel, *r.sw, *r.swd, *r.sz, *r.szd]


@pytest.mark.parametrize("tau_s", [0.0, 0.015])
def test_a_packed_response_advances_as_the_reference_does(tau_s: float) -> None:
    rng = np.random.default_rng(1)
    u = rng.normal(0.0, 30.0, 3)
    ref = ResponseState(u.tolist(), 0.0)
    st = np.zeros(kernels.R_LEN + 5)  # an offset block inside a longer array
    o = 3
    st[:o] = 7.0
    kernels.response_init(st, o, 0.0, u)
    t = 0.0
    for _ in range(3000):
        # Irregular steps (a late cycle, a repeated time), varying ω and ζ.
        t += float(rng.choice([0.002, 0.002, 0.0, 0.0131]))
        u = u + rng.normal(0.0, 0.2, 3)
        w = float(rng.uniform(5.0, 60.0))
        z = float(rng.uniform(0.01, 1.5))
        ref.advance(t, u.tolist(), tau_s, w, z)
        kernels.response_advance(st, o, t, u, tau_s, w, z)
        assert _bits(st[o : o + kernels.R_LEN]) == _bits(_packed(ref))
    assert st[:o].tolist() == [7.0] * o  # nothing outside the block is touched


def _reference_row(
    resp: ResponseState,
    ctl: ResponseState,
    used: list[float],
    t: float,
    u: list[float],
    tau: float,
    w_id: float,
    z_id: float,
    trusted: bool,
    w_nom: float,
    z_nom: float,
    blend_s: float,
) -> list[float]:
    # The estimator's former per-cycle code, on ResponseState objects.
    dt = max(t - ctl.t_s, 0.0)
    resp.advance(t, u, tau, w_id, z_id)
    w_to, z_to = (w_id, z_id) if trusted else (w_nom, z_nom)
    a = 1.0 - math.exp(-dt / blend_s) if blend_s > 0.0 else 1.0
    used[0] += a * (w_to - used[0])
    used[1] += a * (z_to - used[1])
    ctl.advance(t, u, tau, used[0], used[1])
    return [*resp.row(u, tau), *ctl.pos, *ctl.vel]


@pytest.mark.parametrize("blend_s", [0.0, 0.5])
def test_the_identified_prediction_gives_the_references_history_rows(blend_s: float) -> None:
    rng = np.random.default_rng(2)
    tau, w_nom, z_nom = 0.015, 2.0 * math.pi * 3.0, 0.2
    u = rng.normal(0.0, 20.0, 3)
    resp, ctl = ResponseState(u.tolist(), 0.0), ResponseState(u.tolist(), 0.0)
    used = [w_nom, z_nom]
    st = np.zeros(kernels.P_LEN)
    st[kernels.P_W], st[kernels.P_Z] = w_nom, z_nom
    row0 = kernels.predicted_identified(st, True, 0.0, u, tau, 20.0, 0.1, False, w_nom, z_nom, 0.5)
    assert _bits(row0) == _bits([*resp.row(u.tolist(), tau), *ctl.pos, *ctl.vel])
    t = 0.0
    for k in range(3000):
        t += 0.002
        u = u + rng.normal(0.0, 0.3, 3)
        w_id = float(rng.uniform(10.0, 40.0))
        z_id = float(rng.uniform(0.05, 0.6))
        trusted = k % 700 > 350
        want = _reference_row(
            resp, ctl, used, t, u.tolist(), tau, w_id, z_id, trusted, w_nom, z_nom, blend_s
        )
        got = kernels.predicted_identified(
            st, False, t, u, tau, w_id, z_id, trusted, w_nom, z_nom, blend_s
        )
        assert _bits(got) == _bits(want)
        assert _bits(st[kernels.P_W : kernels.P_Z + 1]) == _bits(used)


def test_the_smoothing_kernel_is_the_reference_filter() -> None:
    rng = np.random.default_rng(3)
    w = 2.0 * math.pi * 8.0
    cs, cr = [1.0, -2.0, 3.0], [0.0, 0.0, 0.0]
    sm = np.array([*cs, *cr, 0.0])
    t_prev, t = 0.0, 0.0
    c = np.array(cs)
    for _ in range(2000):
        t += float(rng.choice([0.002, 0.0, 0.009]))
        if rng.random() < 0.1:
            c = c + rng.normal(0.0, 1.0, 3)  # a frame's step of c
        dt = max(t - t_prev, 0.0)
        t_prev = t
        n = max(1, math.ceil(dt * w * 10.0))
        h = dt / n
        cl = c.tolist()
        for _ in range(n):
            for i in range(3):
                cr[i] += h * (w * w * (cl[i] - cs[i]) - 2.0 * w * cr[i])
                cs[i] += h * cr[i]
        kernels.smooth_advance(sm, t, c, w)
        assert _bits(sm) == _bits([*cs, *cr, t])


def _comp_params(law: str, accel: float | None) -> BacklashCompensationParams:
    S = (
        (10.0, -2.0, 0.5, 0.0),
        (-2.0, 9.0, 0.0, 0.3),
        (0.5, 0.0, 11.0, -1.0),
        (0.0, 0.3, -1.0, 8.0),
    )
    force = ForceFlank(S, (0.4, -0.2, 0.1, 0.0), 0.7) if law == "force" else None
    return BacklashCompensationParams(
        width_mm=0.3,
        rate_mm_s=2.0,
        accel_mm_s2=accel,
        force=force,
        widths_mm=(0.3, 0.25, 0.0, 0.4),
    )


@pytest.mark.parametrize("law", ["motion", "force"])
@pytest.mark.parametrize("accel", [None, 200.0])
def test_the_backlash_kernel_gives_the_references_setpoints_and_state(
    law: str, accel: float | None
) -> None:
    rng = np.random.default_rng(4)
    fast = BacklashCompensator(_comp_params(law, accel))
    slow = BacklashCompensator(_comp_params(law, accel))
    m = np.zeros(6)
    moved = 0.0
    for k in range(4000):
        # Reversals of every slider, rests inside the deadband, now and then a jump.
        rates = 0.5 * np.sin(0.003 * k * np.arange(1, 7)) + rng.normal(0.0, 0.02, 6)
        if k % 997 == 0:
            rates = rates * 40.0
        m = m + rates * 0.002
        got = fast.apply(m, rates, 0.002)
        want = slow.apply_reference(m, rates, 0.002)
        assert _bits(got) == _bits(want)
        assert _bits(fast.offset_mm) == _bits(slow.offset_mm)
        assert _bits(fast.direction) == _bits(slow.direction)
        assert _bits(fast._speed) == _bits(slow._speed)
        moved = max(moved, float(np.abs(fast.offset_mm).max()))
    assert moved > 0.1  # the offsets did move


def test_no_play_leaves_the_setpoints_alone() -> None:
    comp = BacklashCompensator(
        BacklashCompensationParams(width_mm=0.0, rate_mm_s=2.0, accel_mm_s2=None, force=None)
    )
    m = np.arange(6.0)
    assert comp.apply(m, np.ones(6), 0.002) is m


def _follow(cycles: int = 3) -> MotorFollowingMonitor:
    return MotorFollowingMonitor(
        0.015, (0.002,) + (0.02,) * 5, 0.05, cycles, (3.0,) + (20.0,) * 5, (30.0,) + (200.0,) * 5
    )


def test_the_following_kernel_gives_the_references_verdicts_and_state() -> None:
    rng = np.random.default_rng(5)
    fast, slow = _follow(), _follow()
    sent = np.zeros(6)
    enc = np.zeros(6)
    verdicts = 0
    for k in range(6000):
        dt = float(rng.choice([0.002, 0.002, 0.004, 0.0]))
        sent = sent + rng.normal(0.0, 0.01, 6)
        # A motor that follows, and now and then one that runs away for a while.
        enc = enc + 0.1 * (sent - enc)
        if k % 1500 > 1400:
            enc[k % 6] -= 0.05
        if k % 2000 == 1999:
            fast.reset()
            slow.reset()
        a = fast.record(dt, sent, enc)
        b = slow.record_reference(dt, sent, enc)
        assert a == b
        verdicts += a is not None
        assert _bits(fast._pred) == _bits(slow._pred)
        assert _bits(fast._vel) == _bits(slow._vel)
        assert fast._runs.tolist() == slow._runs.tolist()
    assert verdicts > 10  # the run-aways were caught, by both


@pytest.mark.parametrize("lead", [(0.0, 0.0), (0.03, 0.002), (0.0, 0.004)])
def test_the_law_kernel_gives_the_references_task_velocity(lead: tuple[float, float]) -> None:
    import dataclasses

    import kinematics
    from service.config import build
    from service.control.controllers import ControlInput, QPController

    P = kinematics.ManipulatorParams()
    D = build.default_parameters()
    law = dataclasses.replace(D.qp_law, lead_s=lead[0], lead2_s2=lead[1])
    ctrl = QPController(P, law, D.weights)
    rows, speed = kinematics.limit_rows(P), kinematics.motor_speed_rows(P)
    rng = np.random.default_rng(6)
    big = small = 0
    for k in range(2000):
        p_d, v_d, p_fb = rng.normal(0, 50, 3), rng.normal(0, 20, 3), rng.normal(0, 50, 3)
        # Errors from 1e-4 mm to tens of mm: the correction's cap on and off.
        p_fb = p_d + (p_fb - p_d) * 10.0 ** rng.uniform(-5, 0)
        a_d = None if k % 5 == 0 else rng.normal(0, 300, 3)
        inp = ControlInput(0.0, 0.002, np.zeros(6), np.zeros(6), p_d, v_d, p_fb, rows, speed, a_d)
        got = ctrl._xdot_ref(inp)
        assert _bits(got) == _bits(ctrl.xdot_reference(inp))
        e = law.gain_1_s * float(np.linalg.norm(p_d - p_fb))
        big += e > 2.0 * law.max_correction_mm_s
        small += e < 0.5 * law.max_correction_mm_s
    assert big > 100 and small > 100  # the cap on and off
    # Input the kernel does not take (float32, a wrong length) goes to the reference.
    f32 = ControlInput(0.0, 0.002, np.zeros(6), np.zeros(6), p_d.astype(np.float32), v_d,
                       p_fb, rows, speed, None)  # fmt: skip
    assert _bits(ctrl._xdot_ref(f32)) == _bits(ctrl.xdot_reference(f32))
    short = ControlInput(0.0, 0.002, np.zeros(6), np.zeros(6), p_d[:2], v_d, p_fb, rows, speed)
    with pytest.raises(IndexError):
        ctrl._xdot_ref(short)


def _numpy_update(
    theta: np.ndarray,
    P: np.ndarray,
    dt: float,
    r: np.ndarray,
    excited: bool,
    s_w: np.ndarray,
    s_z: np.ndarray,
    v: np.ndarray,
    q: np.ndarray,
    noise2: float,
) -> tuple[np.ndarray, np.ndarray, float]:
    # The identifier's former NumPy update (prediction, then correction).
    n = theta.shape[0]
    F = np.eye(n)
    F[3:6, 6:9] = np.eye(3) * dt
    theta = F @ theta
    P = F @ P @ F.T
    H = np.zeros((3, n))
    H[:, 3:6] = np.eye(3)
    if excited:
        H[:, 0], H[:, 1], H[:, 2] = s_w, s_z, -v
    P = P + np.diag(q)
    R = np.eye(3) * noise2
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    if not excited:
        K[:3, :] = 0.0
    theta = theta + K @ r
    I_KH = np.eye(n) - K @ H
    P = I_KH @ P @ I_KH.T + K @ R @ K.T
    r_post = r - H @ (K @ r)
    return theta, P, float(r_post @ r_post)


def test_the_identifier_kernels_give_the_numpy_update() -> None:
    """To rounding: the products are BLAS's in both (and S⁻¹ LAPACK's gesv on the
    identity, as numpy's inv), which on this project's machine gives the same bits (the
    paper's runs are bitwise unchanged); another BLAS build may round differently."""
    rng = np.random.default_rng(7)
    for k in range(500):
        A = rng.normal(size=(9, 9))
        P = A @ A.T + np.eye(9)
        theta = rng.normal(size=9)
        r, s_w, s_z, v = (rng.normal(size=3) for _ in range(4))
        excited = k % 3 != 0
        q = np.abs(rng.normal(size=9)) * 1e-3
        if not excited:
            q[:3] = 0.0
        want = _numpy_update(theta, P, 0.0167, r, excited, s_w, s_z, v, q, 0.05**2)
        th1, P1 = kernels.ekf_predict(theta, P, 0.0167)
        got = kernels.ekf_correct(th1, P1, r + 0.0, excited, s_w, s_z, v, q, 0.05**2)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-15)
        if not excited:
            assert np.array_equal(got[0][:3], th1[:3])  # held: ω, ζ, δ do not move


def test_the_advance_kernel_gives_numpys_step_and_motor_map() -> None:
    """χ + χ̇ dt, M χ and M χ̇ (the loop's motor matrix) as NumPy computes them, also for
    a χ̇ that is a strided view, and three new arrays every call."""
    import kinematics
    from service.config import build
    from service.config.load import load_scenario

    sc = load_scenario("scenarios/paper_closed_100g.toml", [])
    M = build.build_loop(sc, build.open_plant(sc), None).loop.M
    assert M.flags.c_contiguous
    rng = np.random.default_rng(3)
    chi = kinematics.rest_configuration(kinematics.ManipulatorParams())
    for k in range(500):
        wide = rng.normal(size=12) * 10.0 ** rng.uniform(-6.0, 1.0)
        chi_dot = wide[::2] if k % 2 else wide[:6].copy()
        dt = float(rng.choice([0.002, 0.001, 0.0013]))
        c, m, mdot = kernels.advance_and_map(chi, chi_dot, dt, M)
        ref = chi + chi_dot * dt
        assert _bits(c) == _bits(ref)
        assert _bits(m) == _bits(M @ ref)
        assert _bits(mdot) == _bits(M @ chi_dot)
        assert c is not chi and not np.shares_memory(c, chi)
        chi = c
