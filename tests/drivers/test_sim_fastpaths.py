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


def _plain_rotation(rotvec: np.ndarray) -> np.ndarray:
    """The plant's rotation as it was written in Python floats before it was compiled."""
    v0, v1, v2 = (float(c) for c in rotvec)
    angle = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 0.5 - a2 / 48 + a2 * a2 / 3840
    else:
        scale = math.sin(angle / 2) / angle
    x, y, z, w = scale * v0, scale * v1, scale * v2, math.cos(angle / 2)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array(
        [
            [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
            [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
            [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2],
        ]
    )


def _plain_static_transforms(plant: Any, fw: Any, F: np.ndarray) -> list[Any]:
    """Plant.static_transforms as it was written in NumPy before it was compiled."""
    from drivers.sim.mechanics import cross3

    p = plant.params
    out: list[Any] = []
    if not (p.stem_bending or p.segment_torsion) or not np.any(F):
        return out
    E, P, R1 = fw.E[0], fw.P[0], fw.R1[0]
    pts = np.concatenate([E, P])
    f = np.concatenate([F[:, 0], F[:, 1]])
    idx = np.r_[np.arange(plant.n), np.arange(plant.n)]
    zero = np.zeros(3)
    if p.segment_torsion:
        K = plant.K
        for k0, kt in ((K, plant.torsion_Nmm_rad[1]), (0, plant.torsion_Nmm_rad[0])):
            kmid = k0 + K // 2
            x_mid = E[kmid - 1]
            axis = R1[kmid - 1][:, 2]
            far = idx >= kmid
            moment = float(axis @ cross3(pts[far] - x_mid, f[far]).sum(axis=0))
            out.append((kmid, x_mid.copy(), _plain_rotation(axis * (moment / kt)), zero))
    if p.stem_bending:
        L = plant.nominal.stem_length_mm
        EI, GJ = plant.stem_EI_Nmm2, plant.stem_GJ_Nmm2
        Ft = f.sum(axis=0)
        M = cross3(pts, f).sum(axis=0)
        u = np.array(
            [
                Ft[0] * L**3 / (3 * EI) + M[1] * L**2 / (2 * EI),
                Ft[1] * L**3 / (3 * EI) - M[0] * L**2 / (2 * EI),
                0.0,
            ]
        )
        theta = np.array(
            [
                -Ft[1] * L**2 / (2 * EI) + M[0] * L / EI,
                Ft[0] * L**2 / (2 * EI) + M[1] * L / EI,
                M[2] * L / GJ,
            ]
        )
        out.append((-1, zero, _plain_rotation(theta), u))
    return out


@pytest.mark.parametrize(
    "flags",
    [
        {},
        {"stem_bending": False},
        {"segment_torsion": False},
        {"stem_bending": False, "segment_torsion": False},
    ],
)
def test_compiled_static_transforms_are_the_numpy_ones_to_the_bit(flags: dict[str, bool]) -> None:
    """The statics' twist and stem bending (compiled) and the tip's correction by them
    against the NumPy transcription, on random shapes, stem angles, tip loads (none, and
    zero forces) and the series branch of the rotation (tiny forces)."""
    robot = SimulatedRobot(NOMINAL, PlantParams(tip_load_g=100.0, **flags), seed=4)
    plant = robot.plant
    rng = np.random.default_rng(11)
    n_tr = 0
    for k in range(60):
        w = rng.normal(size=(1, plant.n, 2)) * (0.3 if k % 3 else 0.02)
        fw = plant.chain.forward(w)
        F, _ = plant._forces(float(rng.uniform(-3.0, 3.0)))
        F = F * (10.0 ** rng.uniform(-9.0, 1.0)) if k % 4 else F
        if k == 5:
            F = np.zeros_like(F)
        ref = _plain_static_transforms(plant, fw, F)
        got = plant.static_transforms(fw, F)
        assert len(got) == len(ref)
        n_tr += len(got)
        for (k1, c1, R1, u1), (k2, c2, R2, u2) in zip(got, ref, strict=True):
            assert k1 == k2
            for a, b in ((c1, c2), (R1, R2), (u1, u2)):
                assert np.array_equal(a, b) and a.shape == b.shape
        tip = fw.P[0, -1]
        plain = plant.apply_transforms(ref, tip[None], np.array([plant.n - 1]))[0] - tip
        assert np.array_equal(plant.static_correction(fw, F), plain)
    if not flags:
        assert n_tr == 59 * 3  # all three transforms, but with zero forces


@pytest.mark.parametrize("scale", [1e-5, 0.05, 0.6])
def test_compiled_load_gradient_is_the_numpy_one_to_the_bit(scale: float) -> None:
    """ElasticChain.load_gradient (compiled) against load_gradient_reference (NumPy) for one
    shape and many loads (the anchor's, the tip Jacobian's), a batch of shapes (the
    Hessian's, with broadcast loads) and one load for many shapes."""
    from drivers.sim.mechanics import load_gradient_reference

    chain = SimulatedRobot(NOMINAL, seed=0).plant.chain
    rng = np.random.default_rng(int(scale * 1e6) + 7)
    for k in range(40):
        n_shapes, n_loads = [(1, 1), (1, 5), (1, 3), (6, 6), (4, 1)][k % 5]
        fw = chain.forward(rng.normal(size=(n_shapes, chain.n, 2)) * scale)
        F = rng.normal(size=(n_loads, chain.n, 2, 3)) * 10.0 ** rng.uniform(-4.0, 1.0)
        F[:, rng.integers(chain.n)] = 0.0
        if n_shapes == n_loads and k % 2:
            F = np.broadcast_to(F[:1], F.shape)
        ref = load_gradient_reference(fw, F)
        got = chain.load_gradient(fw, F)
        assert got.shape == ref.shape == (max(n_shapes, n_loads), chain.n, 2)
        assert np.array_equal(got, ref)


@pytest.mark.parametrize("load_g", [0.0, 100.0])
@pytest.mark.parametrize("base_inertia", [True, False])
def test_compiled_common_step_is_the_general_one_to_the_bit(
    load_g: float, base_inertia: bool
) -> None:
    """Plant.step between correctors (glide_kernel) against the general path on the same
    plant and motion: a loaded reversal with a load change mid-way, steps split at tracker
    frames; the shape, its target, its velocity, the tip correction and the tracked tip
    equal at every step."""
    plant_params = PlantParams(tip_load_g=load_g, base_inertia=base_inertia)
    a, b = (SimulatedRobot(NOMINAL, plant_params, seed=5) for _ in range(2))
    b.plant.glide = False
    n = 400
    seen = 0
    for i in range(n):
        frames = []
        for robot in (a, b):
            _drive(robot, i, n)
            frames.append(robot.tracker.latest())
        pa, pb = a.plant, b.plant
        for name in ("w_dyn", "w_eq", "_corr", "_Z", "w_star"):
            assert np.array_equal(getattr(pa, name), getattr(pb, name)), (i, name)
        assert np.array_equal(a.truth().tip_mm, b.truth().tip_mm)
        fa, fb = frames
        if fa is None or fb is None:
            assert fa is fb
            continue
        assert (fa.position_mm is None) == (fb.position_mm is None)
        if fa.position_mm is not None and fb.position_mm is not None:
            assert np.array_equal(fa.position_mm, fb.position_mm)
            seen += 1
    assert seen > 300


def test_compiled_world_tip_is_world_point_of_the_linear_tip_to_the_bit() -> None:
    """Plant.tip_world (compiled) against world_point((p0 + J dw) + corr) on random
    linearisations, shapes, stem angles and feeds, and for an exact tip (no dw)."""
    plant = SimulatedRobot(NOMINAL, PlantParams(tip_load_g=100.0), seed=6).plant
    rng = np.random.default_rng(12)
    for k in range(300):
        p0 = rng.normal(size=3) * 100.0
        J = np.ascontiguousarray(rng.normal(size=(3, 2 * plant.n)) * 50.0)
        dw = rng.normal(size=2 * plant.n) * 10.0 ** rng.uniform(-8.0, -2.0)
        corr = rng.normal(size=3) * 0.1
        phi, d = float(rng.uniform(-3.2, 3.2)), float(rng.uniform(0.0, 120.0))
        lin = None if k % 7 == 0 else dw
        ref = plant.world_point(phi, d, (p0 if lin is None else p0 + J.dot(lin)) + corr)
        assert np.array_equal(plant.tip_world(p0, J, lin, corr, phi, d), ref)


def test_compiled_slider_loads_are_the_python_ones_to_the_bit() -> None:
    """The rods' loads on the sliders written by slider_loads_kernel (Plant._push_slider_loads)
    against set_slider_loads(_slider_force(out), Ks), along a loaded motion."""
    a, b = (SimulatedRobot(NOMINAL, PlantParams(tip_load_g=100.0), seed=9) for _ in range(2))
    n = 120
    for i in range(n):
        for robot in (a, b):
            _drive(robot, i, n)
        pa, pb = a.plant, b.plant
        assert np.array_equal(pa.w_eq, pb.w_eq) and np.array_equal(pa._Ks_a, pb._Ks)
        pa._push_slider_loads()
        pb.transmission.set_slider_loads(pb._slider_force(pb.transmission.output_list()), pb._Ks)
        assert _bits_of(pa.transmission._st) == _bits_of(pb.transmission._st)
        assert np.abs(pa.transmission._F).max() > 0.0


def _bits_of(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).tobytes()
