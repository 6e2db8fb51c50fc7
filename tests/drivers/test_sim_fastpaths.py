"""The simulator's per-cycle shortcuts give what the plain computations give."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from scipy.linalg import expm

import kinematics
from drivers.sim import PlantParams, SimulatedRobot, TrackerParams
from drivers.sim.plant import _SecondOrder, base_pose
from drivers.sim.transmission import Transmission

NOMINAL = kinematics.ManipulatorParams()
CHI = np.array([0.2, 50.0, 0.4, -0.3, 0.2, 0.3])


def _drive(robot: SimulatedRobot, i: int, n: int) -> None:
    """Cycle i of n of a loaded motion with a reversal of the bending sliders."""
    m0 = kinematics.motors_from_chi(NOMINAL, kinematics.rest_configuration(NOMINAL))
    m1 = kinematics.motors_from_chi(NOMINAL, CHI)
    s = math.sin(math.pi * i / n)
    robot.link.send_setpoints(m0 + (m1 - m0) * s, robot.clock.now_s())
    if i == n // 3:
        robot.set_tip_load_g(0.0)
    robot.clock.sleep_until((i + 1) * 0.002)


def _plain_transition(zeta: float, omega: float, dt: float) -> np.ndarray:
    A = np.array([[0.0, 1.0], [-omega * omega, -2.0 * zeta * omega]])
    return np.asarray(expm(A * dt))


@pytest.mark.parametrize("zeta", [0.15, 0.7, 1.0, 1.5])
def test_cached_transition_matrix_equals_the_fresh_one(zeta: float) -> None:
    dyn = _SecondOrder(zeta)
    cases = [(30.0, 0.002), (30.0, 0.002), (30.0, 0.0013), (31.5, 0.0013), (30.0, 0.002)]
    for omega, dt in [*cases, (5.0, 0.01), (200.0, 0.002), (5.0, 0.01)]:
        got = dyn.matrix(omega, dt)
        assert np.array_equal(got, dyn.compute(omega, dt))
        assert np.allclose(got, _plain_transition(zeta, omega, dt), rtol=1e-9, atol=1e-12)


def test_lazy_truth_keeps_the_state_at_its_time() -> None:
    """A truth read after further steps equals one read at once on a twin robot."""
    lazy = SimulatedRobot(NOMINAL, PlantParams(tip_load_g=100.0), seed=2)
    eager = SimulatedRobot(NOMINAL, PlantParams(tip_load_g=100.0), seed=2)
    n = 300
    kept = []
    for i in range(n):
        _drive(lazy, i, n)
        _drive(eager, i, n)
        if i % 50 == 7:
            e = eager.truth()
            now = (e.tip_mm, e.tip_static_mm, e.motors_actual, e.motors_encoder, e.backbone_mm)
            kept.append((lazy.truth(), now))
    assert len(kept) == 6
    for tr, (tip, tip_static, actual, encoder, backbone) in kept:
        assert np.array_equal(tr.tip_mm, tip)
        assert np.array_equal(tr.tip_static_mm, tip_static)
        assert np.array_equal(tr.motors_actual, actual)
        assert np.array_equal(tr.motors_encoder, encoder)
        assert np.array_equal(tr.backbone_mm, backbone)
    assert not np.array_equal(kept[0][0].tip_mm, kept[-1][0].tip_mm)


def test_reading_the_truth_tip_or_not_gives_the_same_run() -> None:
    """The tip re-linearisation a truth triggers happens when truth() is called, so the
    tracker's frames do not depend on whether the caller reads truth.tip_mm."""
    reader = SimulatedRobot(NOMINAL, PlantParams(tip_load_g=100.0), seed=1)
    skipper = SimulatedRobot(NOMINAL, PlantParams(tip_load_g=100.0), seed=1)
    n = 400
    relinearised = 0
    frames_r: list[np.ndarray] = []
    frames_s: list[np.ndarray] = []
    for i in range(n):
        _drive(reader, i, n)
        _drive(skipper, i, n)
        reader.truth().tip_mm  # noqa: B018 (read for its side effect on the plant)
        tr = skipper.truth()
        relinearised += tr._tip[2] is None
        for robot, frames in ((reader, frames_r), (skipper, frames_s)):
            s = robot.tracker.latest()
            if s is not None and s.position_mm is not None:
                frames.append(np.r_[s.frame, s.timestamp_s, s.position_mm])
    assert relinearised > 0
    assert len(frames_r) > 100
    assert np.array_equal(np.array(frames_r), np.array(frames_s))
    assert np.array_equal(reader.truth().tip_mm, skipper.truth().tip_mm)


def test_tip_linearisation_test_agrees_with_the_max_norm() -> None:
    robot = SimulatedRobot(NOMINAL, PlantParams(tip_load_g=50.0))
    pl = robot.plant
    lim = pl.params.tip_linearisation_rad
    base = (pl._lin_w, pl._lin_p, pl._lin_J)
    rng = np.random.default_rng(5)
    nn = base[0].shape[0]
    for scale in (0.1, 0.5, 0.9, 0.9995, 1.0, 1.0005, 1.5, 3.0):
        for spread in ("one", "all"):
            if spread == "one":
                dw = np.zeros(nn)
                dw[rng.integers(nn)] = scale * lim * rng.choice([-1.0, 1.0])
            else:
                # Every entry near the limit: the 2-norm is 4x the max norm.
                dw = scale * lim * rng.choice([-1.0, 1.0], nn) * rng.uniform(0.98, 1.0, nn)
                dw[0] = scale * lim
            pl._lin_w, pl._lin_p, pl._lin_J = base
            w = base[0] + dw
            dw = w - base[0]
            p0, J, got = pl.tip_terms(w)
            relinearised = got is None
            assert relinearised == (float(np.abs(dw).max()) > lim), (scale, spread)
            if relinearised:
                exact = pl.chain.stations(w.reshape(pl.n, 2))[-1]
                assert np.allclose(p0, exact, atol=1e-12)
            else:
                assert got is not None and np.array_equal(got, dw)
                assert p0 is base[1] and J is base[2]


def test_world_point_matches_the_base_pose() -> None:
    robot = SimulatedRobot(NOMINAL, seed=4)
    pl = robot.plant
    rng = np.random.default_rng(0)
    for _ in range(50):
        phi, d = rng.uniform(-3.0, 3.0), rng.uniform(0.0, 150.0)
        p = rng.uniform(-50.0, 150.0, 3)
        R, t = base_pose(pl.geo, phi, d)
        assert np.allclose(pl.world_point(phi, d, p), R @ p + t, rtol=0.0, atol=1e-12)


def _reference_transmission(
    steps: list[tuple[np.ndarray, float]], backlash: np.ndarray, band: float, n_el: int
) -> np.ndarray:
    """The operator of drivers/sim/transmission.py written out plainly."""
    m = np.zeros(6)
    v = np.zeros(6)
    vmax, amax, tau = np.full(6, 20.0), np.full(6, 300.0), 0.01
    yb = np.zeros(4)
    yf = np.zeros((n_el, 4))
    h = 0.5 * band * np.arange(1, n_el + 1) / n_el
    out = []
    for sp, dt in steps:
        vs = (sp - m) * (-math.expm1(-dt / tau) / dt)
        vs = np.clip(np.clip(vs, -vmax, vmax), v - amax * dt, v + amax * dt)
        v = vs
        m = m + vs * dt
        yb = np.clip(yb, m[2:] - backlash / 2, m[2:] + backlash / 2)
        for i in range(n_el):
            yf[i] = np.clip(yf[i], yb - h[i], yb + h[i])
        out.append(np.r_[m[:2], yf.mean(axis=0)])
    return np.array(out)


def test_transmission_matches_the_plain_operator_with_varying_steps() -> None:
    backlash = np.array([0.2, 0.25, 0.3, 0.22])
    tr = Transmission(
        initial=np.zeros(6),
        speed_max=np.full(6, 20.0),
        accel_max=np.full(6, 300.0),
        tau_s=0.01,
        backlash_mm=backlash,
        friction_band_mm=0.15,
        friction_elements=4,
    )
    rng = np.random.default_rng(3)
    steps = []
    got = []
    for k in range(600):
        # Reversals every 50 steps; the step length changes (the cached dt-terms must).
        sp = np.full(6, 1.0 if (k // 50) % 2 == 0 else -0.5) * rng.uniform(0.5, 1.0, 6)
        dt = (0.002, 0.0013, 0.002, 0.0005)[k % 4] if k > 300 else 0.002
        steps.append((sp, dt))
        tr.set_setpoint(sp)
        tr.step(dt)
        got.append(tr.output())
    ref = _reference_transmission(steps, backlash, 0.15, 4)
    assert np.allclose(np.array(got), ref, rtol=0.0, atol=1e-12)
    assert np.ptp(ref[:, 2]) > 0.5


def test_tracker_acquisition_times_follow_the_phase_and_rate() -> None:
    tp = TrackerParams(rate_hz=70.0, phase_s=0.0031)
    robot = SimulatedRobot(NOMINAL, tracker=tp)
    for k in range(1, 40):
        robot.clock.sleep_until(k * 0.0017)
        tm = robot.tracker_model
        assert tm.next_acquisition_s() == tp.phase_s + tm.frame / tp.rate_hz
        assert tm.next_acquisition_s() > robot.t_s
    assert robot.tracker_model.frame == math.floor((39 * 0.0017 - 0.0031) * 70.0) + 1


@pytest.mark.parametrize("scale", [0.0, 1e-5, 1e-3, 0.1, 0.5, 2.0])
def test_single_shape_forward_equals_the_batched_one_to_the_bit(scale: float) -> None:
    """B = 1 takes the compiled path (``mechanics.forward_one``: the per-arc terms in
    floats, including the series branch of the arc functions below θ = 1e-3, the 3×3
    products in BLAS); it must give the batched results exactly."""
    chain = SimulatedRobot(NOMINAL, seed=0).plant.chain
    rng = np.random.default_rng(int(scale * 1e6) + 1)
    ws = rng.normal(size=(8, chain.n, 2)) * scale
    ws[1, ::2] = 0.0
    batch = chain.forward(ws)
    for b in range(ws.shape[0]):
        one = chain.forward(ws[b : b + 1])
        for name in ("R0", "R1", "E", "P", "dp", "Jr"):
            assert np.array_equal(getattr(one, name)[0], getattr(batch, name)[b]), name
        for mine, theirs in zip(
            chain._local_one(ws[b : b + 1]), chain._local_batch(ws), strict=True
        ):
            assert np.array_equal(mine[0], theirs[b])


def test_cross_product_matches_the_definition() -> None:
    from drivers.sim.mechanics import cross3 as _cross

    rng = np.random.default_rng(2)
    u, v = rng.normal(size=(1, 8, 3)), rng.normal(size=(5, 8, 3))
    got = _cross(u, v)
    assert got.shape == (5, 8, 3)
    assert np.allclose(got, np.cross(u, v), rtol=0.0, atol=1e-15)
    assert np.allclose(_cross(v, u), -got, rtol=0.0, atol=1e-15)


@pytest.mark.parametrize(
    ("values", "faults"),
    [
        ([0.0, 50.0, 0.1, -0.2, 0.3, 0.0], False),
        ([1e301, -1e301, 1e301, -1e301, 0.0, 0.0], False),  # large, finite sum
        ([1e308, 1e308, 0.0, 0.0, 0.0, 0.0], True),  # the sum overflows
        ([0.0, math.nan, 0.0, 0.0, 0.0, 0.0], True),
        ([0.0, 0.0, 0.0, -math.inf, 0.0, 0.0], True),
    ],
)
def test_setpoint_fault_rule_is_the_sum_test(values: list[float], faults: bool) -> None:
    robot = SimulatedRobot(NOMINAL)
    with np.errstate(over="ignore"):
        assert faults == (not math.isfinite(float(np.sum(values))))
        robot.link.send_setpoints(np.array(values), 0.0)
    state = robot.link.read_state()
    assert (state.fault is not None) == faults
    assert state.last_command_seq == (-1 if faults else 0)
    if not faults:
        assert robot.plant.transmission.setpoint.tolist() == values


def test_the_plants_rotation_is_scipys_from_rotvec() -> None:
    """The plant's plain-float rotation matrix against scipy's (the arithmetic it follows),
    from 1e-12 rad, through the Taylor series' switch at 1e-3 rad, to 3 rad."""
    from scipy.spatial.transform import Rotation

    from drivers.sim.plant import _rotation

    rng = np.random.default_rng(8)
    for k in range(3000):
        v = rng.normal(size=3)
        v *= 10.0 ** rng.uniform(-12.0, 0.5) / np.linalg.norm(v)
        if k % 50 == 0:
            v *= 1e-3 / np.linalg.norm(v)  # at the switch
        R = _rotation(v)
        np.testing.assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), rtol=0, atol=4e-16)
        np.testing.assert_allclose(R @ R.T, np.eye(3), rtol=0, atol=2e-15)
    assert np.array_equal(_rotation(np.zeros(3)), np.eye(3))


def _plain_step(
    st: dict[str, Any],
    dt: float,
    decay: float,
    dv: list[float],
    mirror: dict[int, float],
    slipped: dict[int, float],
) -> None:
    # The transmission's step as it was in plain Python floats (before it was compiled).
    m, v, sp, vmax = st["m"], st["v"], st["sp"], st["vmax"]
    for j in range(6):
        sj = sp[j] if j not in mirror else mirror[j] - sp[j]
        vj = (sj - m[j]) * decay
        vj = min(max(vj, -vmax[j]), vmax[j]) if abs(vj) > vmax[j] else vj
        if vj > v[j] + dv[j]:
            vj = v[j] + dv[j]
        elif vj < v[j] - dv[j]:
            vj = v[j] - dv[j]
        v[j] = vj
        m[j] += vj * dt
    out, yb = st["out"], st["yb"]
    out[0], out[1] = m[0], m[1]
    for j in range(4):
        y = yb[j]
        f = st["F"][j] - st["K"][j] * (y - st["yF"][j])
        cap = st["f0"] + st["mu"] * st["L"][j]
        if f > cap or f < -cap:
            y += (f - cap if f > 0.0 else f + cap) / (st["K"][j] + st["cv"] / dt)
        b = st["hp"][j]
        y = min(max(y, m[j + 2] - b), m[j + 2] + b)
        yb[j] = y
        acc = 0.0
        e = st["yf"][j]
        for i, h in enumerate(st["fh"][j]):
            if e[i] < y - h:
                e[i] = y - h
            elif e[i] > y + h:
                e[i] = y + h
            acc += e[i]
        out[j + 2] = acc * (1.0 / len(e))
    for j, frozen in slipped.items():
        out[j] = frozen


def test_the_compiled_dead_zone_step_gives_the_plain_steps_bits() -> None:
    """The dead-zone law with guide friction and its viscous term, rod loads that change,
    a reversed motor and a slipped slider: every output, motor and carriage to the bit."""
    hp = [0.1, 0.125, 0.15, 0.11]
    tr = Transmission(
        initial=np.zeros(6), speed_max=np.full(6, 20.0), accel_max=np.full(6, 300.0),
        tau_s=0.01, backlash_mm=np.array(hp) * 2.0, friction_band_mm=0.15, friction_elements=5,
        backlash_model="dead_zone", guide_friction_N=0.3, guide_friction_coeff=0.05,
        guide_viscous_N_s_mm=0.02, rod_friction_coeff=0.01,
    )  # fmt: skip
    st: dict[str, Any] = {
        "m": [0.0] * 6, "v": [0.0] * 6, "sp": [0.0] * 6, "vmax": [20.0] * 6, "out": [0.0] * 6,
        "yb": [0.0] * 4, "hp": hp, "F": [0.0] * 4, "K": [1.0] * 4, "yF": [0.0] * 4,
        "L": [0.0] * 4, "f0": 0.3, "mu": 0.05, "cv": 0.02,
        "yf": [[0.0] * 5 for _ in range(4)], "fh": [[0.075 * (i + 1) / 5 for i in range(5)]] * 4,
    }  # fmt: skip
    mirror: dict[int, float] = {}
    slipped: dict[int, float] = {}
    rng = np.random.default_rng(9)
    dt = 0.002
    decay = -math.expm1(-dt / 0.01) / dt
    dv = [300.0 * dt] * 6
    for k in range(3000):
        sp = (np.sin(0.004 * k * np.arange(1, 7)) * 2.0).tolist()
        tr.set_setpoint_list(sp)
        st["sp"] = list(sp)
        if k % 100 == 0:
            F = rng.normal(0.0, 2.0, 4).tolist()
            K = rng.uniform(2.0, 20.0, 4).tolist()
            tr.set_slider_loads(F, K)
            st["F"], st["K"], st["yF"] = F, K, list(st["yb"])
        if k % 700 == 0:
            L = rng.uniform(0.0, 30.0, 4).tolist()
            tr.set_rod_loads(L, [40.0] * 4)
            st["L"] = L
            st["fh"] = [[(0.075 + 0.01 * Lj / 40.0) * (i + 1) / 5 for i in range(5)] for Lj in L]
        if k == 1200:
            tr.set_reversed(4)
            mirror[4] = st["m"][4] + st["sp"][4]
        if k == 2000:
            tr.set_slipped(3)
            slipped[3] = st["out"][3]
        tr.step(dt)
        _plain_step(st, dt, decay, dv, mirror, slipped)
        assert tr.output_list() == st["out"]
        assert tr.m.tolist() == st["m"] and tr.carriage.tolist() == st["yb"]
    assert np.ptp(np.array(tr.output_list())[2:]) > 0.1
