"""The simulated plant: transmission, loads, dynamics, numerics shortcuts."""

from __future__ import annotations

import math

import numpy as np
import pytest

import kinematics
from drivers.sim import ActuationCompensation, PlantParams, SimulatedRobot
from drivers.sim.transmission import Transmission

NOMINAL = kinematics.ManipulatorParams()
IDEAL = PlantParams(
    error_scale=0.0,
    backlash_mm=0.0,
    friction_band_mm=0.0,
    segment1_mass_g=0.0,
    segment2_mass_g=0.0,
    link_mass_g=0.0,
    tip_fixture_mass_g=0.0,
)
CHI = np.array([0.2, 50.0, 0.4, -0.3, 0.2, 0.3])


def _hold(robot: SimulatedRobot, motors: np.ndarray, duration_s: float) -> None:
    robot.link.send_setpoints(motors, robot.clock.now_s())
    robot.clock.sleep_until(robot.clock.now_s() + duration_s)


def _transmission(**kw: object) -> Transmission:
    args: dict[str, object] = {
        "initial": np.zeros(6),
        "speed_max": np.full(6, 100.0),
        "accel_max": np.full(6, 1e6),
        "tau_s": 0.001,
        "backlash_mm": np.full(4, 0.2),
        "friction_band_mm": 0.0,
        "friction_elements": 4,
    }
    args.update(kw)
    return Transmission(**args)  # type: ignore[arg-type]


def _move(tr: Transmission, target: float, t_s: float = 0.5, dt: float = 0.001) -> None:
    sp = np.zeros(6)
    sp[2:] = target
    tr.set_setpoint(sp)
    for _ in range(int(t_s / dt)):
        tr.step(dt)


def test_backlash_play_operator() -> None:
    tr = _transmission()
    _move(tr, 1.0)
    assert tr.output()[2] == pytest.approx(1.0 - 0.1, abs=1e-6)
    _move(tr, 0.85)  # reversal smaller than the play: the output does not move
    assert tr.output()[2] == pytest.approx(0.9, abs=1e-6)
    _move(tr, 0.0)
    assert tr.output()[2] == pytest.approx(0.1, abs=1e-6)
    assert tr.output()[0] == pytest.approx(0.0) and tr.m[2] == pytest.approx(0.0, abs=1e-9)


def test_friction_hysteresis_is_rounded_with_the_stated_lag() -> None:
    h, n = 0.12, 4
    tr = _transmission(backlash_mm=np.zeros(4), friction_band_mm=h, friction_elements=n)
    _move(tr, 1.0)
    assert 1.0 - tr.output()[3] == pytest.approx(h * (n + 1) / (4 * n), abs=1e-9)
    # After a small reversal the output has moved, but by less than the input (rounded loop).
    before = tr.output()[3]
    _move(tr, 0.95)
    moved = before - tr.output()[3]
    assert 0.0 < moved < 0.05


def test_motor_speed_acceleration_and_lag() -> None:
    tr = _transmission(speed_max=np.full(6, 4.0), accel_max=np.full(6, 100.0), tau_s=0.015)
    sp = np.full(6, 10.0)
    tr.set_setpoint(sp)
    prev = tr.m.copy()
    v_prev = np.zeros(6)
    dt = 0.001
    for _ in range(200):
        tr.step(dt)
        v = (tr.m - prev) / dt
        assert np.all(np.abs(v) <= 4.0 + 1e-9)
        assert np.all(np.abs(v - v_prev) <= 100.0 * dt + 1e-9)
        prev, v_prev = tr.m.copy(), v
    # First-order lag for a small step: 63 % after τ.
    tr2 = _transmission(tau_s=0.015)
    tr2.set_setpoint(np.full(6, 0.01))
    for _ in range(15):
        tr2.step(0.001)
    assert tr2.m[0] == pytest.approx(0.01 * (1 - math.exp(-1)), rel=1e-6)


def test_compensated_ideal_plant_reaches_the_nominal_tip() -> None:
    chi = CHI
    comp = ActuationCompensation(NOMINAL, IDEAL)
    m = comp.apply(kinematics.motors_from_chi(NOMINAL, chi))
    robot = SimulatedRobot(NOMINAL, IDEAL, initial_motors=m)
    target = kinematics.tip_position_chi(NOMINAL, chi)
    err = np.linalg.norm(robot.truth().tip_mm - target)
    # Only the rod groups' spread (one slider per group of 4) remains.
    assert err < 0.3
    # Without the compensation the rods' compliance costs millimetres.
    raw = SimulatedRobot(NOMINAL, IDEAL, initial_motors=kinematics.motors_from_chi(NOMINAL, chi))
    assert np.linalg.norm(raw.truth().tip_mm - target) > 3.0


def test_tip_load_sags_along_gravity_by_a_plausible_amount() -> None:
    m = kinematics.motors_from_chi(NOMINAL, CHI)
    r0 = SimulatedRobot(NOMINAL, PlantParams(), initial_motors=m)
    r1 = SimulatedRobot(NOMINAL, PlantParams(tip_load_g=100.0), initial_motors=m)
    sag = r1.truth().tip_mm - r0.truth().tip_mm
    assert 8.0 < np.linalg.norm(sag) < 30.0
    assert -sag[1] / np.linalg.norm(sag) > 0.9  # gravity is -y
    # Load-dependent, non-constant curvature: segment-1 sub-arcs now differ.
    w = r1.truth().shape_rad[: r1.plant.K]
    assert np.abs(w - w.mean(axis=0)).max() > 1e-3
    # Gravity direction is configurable.
    rz = SimulatedRobot(NOMINAL, PlantParams(tip_load_g=100.0, gravity_dir=(1, 0, 0)))
    r0z = SimulatedRobot(NOMINAL, PlantParams(gravity_dir=(1, 0, 0)))
    sz = rz.truth().tip_mm - r0z.truth().tip_mm
    assert sz[0] / np.linalg.norm(sz) > 0.9


def test_loaded_tip_rings_at_a_few_hertz_and_decays() -> None:
    robot = SimulatedRobot(NOMINAL, PlantParams(damping_ratio=0.1))
    robot.set_tip_load_g(100.0)
    f_model = robot.plant.omega / (2 * math.pi)
    assert 2.0 < f_model < 10.0
    dt, ys = 0.001, []
    for _ in range(1500):
        robot.clock.sleep_until(robot.clock.now_s() + dt)
        tr = robot.truth()
        ys.append(tr.tip_mm[1] - tr.tip_static_mm[1])
    y = np.array(ys)
    crossings = np.nonzero(np.diff(np.sign(y)) != 0)[0]
    f_meas = (len(crossings) - 1) / (2 * (crossings[-1] - crossings[0]) * dt)
    assert f_meas == pytest.approx(f_model, rel=0.05)
    assert np.abs(y[:200]).max() > 5.0  # overshoot of a dropped 100 g weight
    assert np.abs(y[-200:]).max() < 0.3 * np.abs(y[:200]).max()


def test_predictor_corrector_and_tip_linearisation_errors_are_small() -> None:
    """The shortcuts (tangent predictor + periodic Newton corrector, linearised tip) against
    the exact statics and forward kinematics, along a loaded 3 s motion."""
    m0 = kinematics.motors_from_chi(NOMINAL, kinematics.rest_configuration(NOMINAL))
    m1 = kinematics.motors_from_chi(NOMINAL, CHI)
    robot = SimulatedRobot(NOMINAL, PlantParams(tip_load_g=100.0), initial_motors=m0)
    pl = robot.plant
    worst, worst_lin = 0.0, 0.0
    for i in range(1500):
        s = min(i / 1000, 1.0)
        robot.link.send_setpoints(m0 + (m1 - m0) * (3 * s * s - 2 * s**3), robot.clock.now_s())
        robot.clock.sleep_until((i + 1) * 0.002)
        if i % 37 == 0:
            w_exact = pl.equilibrium_exact()
            tip_exact = pl.chain.stations(w_exact)[-1]
            tip_fast = pl.chain.stations(pl.w_eq.reshape(pl.n, 2))[-1]
            worst = max(worst, float(np.linalg.norm(tip_fast - tip_exact)))
            worst_lin = max(
                worst_lin, float(np.linalg.norm(robot.truth().tip_mm - pl.tip_exact_mm()))
            )
    assert worst < 0.05
    assert worst_lin < 0.01


def test_manufacturing_errors_are_seeded_and_bounded() -> None:
    a = SimulatedRobot(NOMINAL, seed=3).describe()
    b = SimulatedRobot(NOMINAL, seed=3).describe()
    c = SimulatedRobot(NOMINAL, seed=4).describe()
    assert a == b and a != c
    p = PlantParams()
    assert abs(a["L1_mm"] / NOMINAL.L1_mm - 1) <= p.length_tol_rel
    assert p.E_GPa is not None  # the true modulus, drawn around (not the nominal's)
    assert abs(a["E_GPa"] / p.E_GPa - 1) <= p.E_tol_rel
    assert max(abs(x) for x in a["base_offset_mm"]) <= p.base_offset_tol_mm
    ideal = SimulatedRobot(NOMINAL, PlantParams(error_scale=0.0), seed=3).describe()
    assert ideal["L1_mm"] == NOMINAL.L1_mm and ideal["base_offset_mm"] == [0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("backlash_mm", -0.1),
        ("n_sub_arcs", 2),
        ("damping_ratio", 0.0),
        ("gravity_dir", (0.0, 0.0, 0.0)),
        ("E_GPa", float("nan")),
        ("motor_tau_s", -1.0),
    ],
)
def test_invalid_plant_params_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        PlantParams(**{field: value})


def test_bad_load_and_time_raise_clear_errors() -> None:
    robot = SimulatedRobot(NOMINAL)
    with pytest.raises(ValueError, match="tip_load_g"):
        robot.set_tip_load_g(float("nan"))
    with pytest.raises(ValueError, match="t_s"):
        robot.advance_to(float("inf"))
    with pytest.raises(ValueError, match="initial_motors"):
        SimulatedRobot(NOMINAL, initial_motors=np.zeros(5))


# --- issue 17: the dead zone, load-dependent friction, convergence, discretisation --------


def _spring_sweep(tr: Transmission, path: np.ndarray, K: float, c_free: float) -> np.ndarray:
    """Drive every slider's motor along ``path`` with a linear rod spring on each carriage,
    F = -K (c - c_free), fed back every 1 ms step; returns the outputs (len(path), 4)."""
    out = []
    for x in path:
        sp = np.zeros(6)
        sp[2:] = x
        tr.set_setpoint(sp)
        c = tr.output()[2:]
        tr.set_slider_loads((-K * (c - c_free)).tolist(), [K] * 4)
        tr.step(0.001)
        out.append(tr.output()[2:])
    return np.array(out)


def test_dead_zone_is_the_closed_form_and_keeps_a_preloaded_play_closed() -> None:
    """A carriage on a linear spring in a play of width b sits, quasi-statically, at
    clip(c_free, m - b/2, m + b/2) (the dead zone): through a reversal far from c_free it
    follows the motor at once, where the play operator loses b of motion."""
    b, K, c_free = 0.2, 50.0, 0.3
    up = np.linspace(-1.0, 1.0, 4001)
    path = np.r_[up, up[::-1]]
    tr = _transmission(backlash_mm=np.full(4, b), tau_s=1e-4, backlash_model="dead_zone")
    got = _spring_sweep(tr, path, K, c_free)
    m = np.array([tr_m for tr_m in path])
    # The motor lags its setpoint by ~τ·v (a few nm here); compare with the encoder path.
    expected = np.clip(c_free, m - b / 2, m + b / 2)
    assert np.abs(got[200:, 0] - expected[200:]).max() < 1e-3
    # Just after the reversal at m = 1 (preloaded): the output moves with the motor.
    i = len(up)
    assert got[i + 100, 0] - got[i, 0] == pytest.approx(path[i + 100] - path[i], abs=2e-3)
    play = _transmission(backlash_mm=np.full(4, b), tau_s=1e-4, backlash_model="play")
    got_play = _spring_sweep(play, path, K, c_free)
    assert abs(got_play[i + 100, 0] - got_play[i, 0]) < 1e-9  # lost motion


def test_dead_zone_guide_friction_holds_within_its_force_band() -> None:
    """With Coulomb guide friction f₀ + μ L the carriage stops as soon as |F| ≤ f₀ + μ L: in
    the dead zone it rests within c_free ± (f₀ + μ L)/K, on the side it came from."""
    b, K, c_free, f0, mu, L = 0.4, 40.0, 0.0, 0.5, 0.05, 20.0
    tr = _transmission(
        backlash_mm=np.full(4, b),
        tau_s=1e-4,
        backlash_model="dead_zone",
        guide_friction_N=f0,
        guide_friction_coeff=mu,
    )
    tr.set_rod_loads([L] * 4, [1.0] * 4)
    band = (f0 + mu * L) / K
    for target, side in ((1.0, -1.0), (0.1, -1.0), (-1.0, 1.0), (-0.1, 1.0)):
        for _ in range(1000):
            sp = np.zeros(6)
            sp[2:] = target
            tr.set_setpoint(sp)
            c = tr.output()[2:]
            tr.set_slider_loads((-K * (c - c_free)).tolist(), [K] * 4)
            tr.step(0.001)
        c = tr.output()[2]
        if abs(target - c_free) < b / 2:
            # Inside the dead zone: held by friction where the spring force fell to the band.
            assert c == pytest.approx(c_free - side * band, abs=1e-6)
        else:
            assert c == pytest.approx(target + side * b / 2, abs=1e-6)


def test_channel_friction_band_grows_with_the_rod_load() -> None:
    """The steady lag of the rod-channel friction is H (N+1)/(2N) with
    H = h/2 + μ_r L / k_r: twice the load, the predicted extra lag."""
    h, n, mu, kr = 0.1, 4, 0.05, 50.0
    lags = []
    for L in (0.0, 20.0, 40.0):
        tr = _transmission(
            backlash_mm=np.zeros(4),
            friction_band_mm=h,
            friction_elements=n,
            rod_friction_coeff=mu,
        )
        tr.set_rod_loads([L] * 4, [kr] * 4)
        _move(tr, 1.0)
        lags.append(1.0 - tr.output()[2])
    for L, lag in zip((0.0, 20.0, 40.0), lags, strict=True):
        H = h / 2 + mu * L / kr
        assert lag == pytest.approx(H * (n + 1) / (2 * n), abs=1e-9)


def test_plant_dead_zone_rests_where_an_independent_solve_finds_no_rod_force() -> None:
    """In the plant, a carriage inside its play rests where the net rod force vanishes
    (friction off) and one at a flank is pushed into it; the forces are recomputed here
    from a fresh converged solve of the chain, not from the transmission's updates."""
    p = IDEAL.model_copy(
        update={
            "tip_load_g": 100.0,
            "backlash_mm": 0.6,
            "backlash_tol_rel": 0.0,
            "backlash_model": "dead_zone",
            "guide_friction_N": 0.0,
            "guide_friction_coeff": 0.0,
            "guide_viscous_N_s_mm": 0.0,
            "rod_friction_coeff": 0.0,
        }
    )
    m0 = kinematics.motors_from_chi(NOMINAL, CHI)
    robot = SimulatedRobot(NOMINAL, p, initial_motors=m0)
    pl = robot.plant

    def rod_forces_on_sliders() -> tuple[np.ndarray, np.ndarray]:
        out = pl.transmission.output()
        w = pl.equilibrium_exact().reshape(-1)
        a = pl.P @ (out[2:6] + pl.geo.slider_zero_mm)
        return -(pl.P.T @ (pl.k_axial * (a - pl.chain.spec.G @ w))), out

    _hold(robot, m0, 1.0)
    F, out = rod_forces_on_sliders()
    # Put motors 2 and 4 where their carriages would be force-free (a linear estimate): the
    # carriages then float inside the play; motors 3 and 5 stay (carriages at a flank).
    target = m0.copy()
    target[[2, 4]] = out[[2, 4]] + F[[0, 2]] / np.array(pl._Ks)[[0, 2]]
    _hold(robot, target, 1.5)
    F, out = rod_forces_on_sliders()
    motor = pl.transmission.m[2:6]
    rel = out[2:6] - motor
    inside = np.abs(np.abs(rel) - 0.3) > 1e-6
    assert inside.any() and (~inside).any()
    assert np.all(np.abs(F[inside]) < 0.02)
    # At a flank the rods push the carriage against it (the force points outward).
    assert np.all(F[~inside] * rel[~inside] > 0.0)
    assert np.all(np.abs(F[~inside]) > 0.5)


def test_statics_that_do_not_converge_raise() -> None:
    from drivers.sim.mechanics import StaticsNotConverged

    with pytest.raises(StaticsNotConverged, match="did not converge"):
        SimulatedRobot(NOMINAL, PlantParams(tip_load_g=500.0, statics_max_iter=1))


@pytest.mark.parametrize(
    "chi",
    [np.array([0.2, 50.0, 0.6, -0.4, 0.5, 0.6]), np.array([1.0, 60.0, 0.9, 0.3, -0.8, 0.2])],
)
def test_default_discretisation_is_within_0_05_mm_of_the_converged_tip_at_100g(
    chi: np.ndarray,
) -> None:
    """The default sub-arcs against a converged reference: Richardson's extrapolation of
    32 and 16 sub-arcs (second order: t₃₂ + (t₃₂ - t₁₆)/3), which agrees with that of 48
    and 32 within ~1e-3 mm."""
    from drivers.sim.plant import Plant, ideal_geometry

    def tip(K: int | None) -> np.ndarray:
        kw = {} if K is None else {"n_sub_arcs": K}
        pp = PlantParams(tip_load_g=100.0, error_scale=0.0, **kw)  # type: ignore[arg-type]
        m = kinematics.motors_from_chi(NOMINAL, chi)
        pl = Plant(NOMINAL, pp, ideal_geometry(NOMINAL, pp), m)
        return pl.chain.stations(pl.equilibrium_exact())[-1]

    t16, t32 = tip(16), tip(32)
    ref = t32 + (t32 - t16) / 3.0
    assert float(np.linalg.norm(tip(None) - ref)) <= 0.05
    assert float(np.linalg.norm(tip(4) - ref)) > 0.15  # the first plant's 4 were not


# --- issue 17: the stem's bending and the segments' twist ------------------------------------

ONLY_TIP = IDEAL.model_copy(update={"tip_load_g": 100.0})


def test_stem_bending_matches_a_numerically_integrated_cantilever() -> None:
    """Straight arm, 100 g at the tip, gravity -y: the stem (clamped tube, length L) with a
    rigid arm of reach a beyond it deflects the load point by ∫∫ P (L + a - x)/EI dx² plus
    a times its end slope; integrated here by the trapezoidal rule, not by the formula."""
    p = ONLY_TIP.model_copy(update={"segment_torsion": False})
    robot = SimulatedRobot(NOMINAL, p)
    pl = robot.plant
    tip = pl.chain.stations(pl.w_star.reshape(pl.n, 2))[-1]
    L, a = NOMINAL.stem_length_mm, float(tip[2])
    P = 0.1 * p.gravity_m_s2
    x = np.linspace(0.0, L, 20001)
    kappa = P * (L + a - x) / pl.stem_EI_Nmm2
    slope = np.r_[0.0, np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(x))]
    defl = np.r_[0.0, np.cumsum(0.5 * (slope[1:] + slope[:-1]) * np.diff(x))]
    expected = defl[-1] + a * slope[-1]
    assert pl._corr[1] == pytest.approx(-expected, rel=2e-3)
    assert 0.5 < expected < 3.0  # a 10 × 1 mm steel tube of 380 mm: ~1 mm at 100 g
    do, di = p.stem_outer_diameter_mm, p.stem_outer_diameter_mm - 2 * p.stem_wall_mm
    assert pl.stem_EI_Nmm2 == pytest.approx(193e3 * math.pi * (do**4 - di**4) / 64)


def test_torsional_stiffness_from_rod_twist_and_s_bending_between_disks() -> None:
    """k_t = Σ (G J + k_lat r² h)/L (a twist γ shifts a rod by r γ h / L between two
    disks), with the lateral stiffness k_lat of a rod between two disks taken from a
    numerical solution of E I y⁗ = 0, fixed-guided over h (scipy's boundary-value
    solver), not from 12 E I / h³."""
    from scipy.integrate import solve_bvp

    from drivers.sim.plant import ideal_geometry, torsion_stiffness

    p = PlantParams(error_scale=0.0)
    geo = ideal_geometry(NOMINAL, p)
    E = geo.E_GPa * 1e3
    G = E / (2 * (1 + p.rod_poisson))
    h = p.spacer_disk_pitch_mm

    def lateral_stiffness(d: float) -> float:
        EI = E * math.pi * d**4 / 64
        xs = np.linspace(0.0, h, 50)

        def rhs(_x: np.ndarray, y: np.ndarray) -> np.ndarray:
            return np.vstack([y[1], y[2], y[3], np.zeros_like(y[0])])

        def bc(ya: np.ndarray, yb: np.ndarray) -> np.ndarray:
            return np.array([ya[0], ya[1], yb[0] - 1.0, yb[1]])

        sol = solve_bvp(rhs, bc, xs, np.zeros((4, xs.size)))
        assert sol.success
        return abs(EI * float(sol.sol(h)[3]))  # shear force for a unit displacement

    def rod(d: float, r: float) -> float:
        J = math.pi * d**4 / 32
        return G * J + lateral_stiffness(d) * r * r * h

    k1 = (4 * rod(geo.rod1_diameter_mm, geo.r1_mm) + 16 * rod(geo.rod2_diameter_mm, geo.r2_mm)) / (
        geo.L1_mm
    )
    k2 = 16 * rod(geo.rod2_diameter_mm, geo.r2_mm) / geo.L2_mm
    got = torsion_stiffness(NOMINAL, geo, p)
    assert got[0] == pytest.approx(k1, rel=1e-3)
    assert got[1] == pytest.approx(k2, rel=1e-3)
    assert 300.0 <= got[0] <= 1000.0  # the range the referee's estimate spans


def test_segment_twist_moves_the_loaded_tip_sideways_by_m_over_k() -> None:
    """Segment 1 bent, 100 g at the tip: the twist turns the distal part about segment 1's
    mid tangent t through x_mid by γ = t · ((p - x_mid) × F) / k_t, computed here from the
    plant's forward kinematics (segment 2 made rigid in torsion, the stem off)."""
    k1 = 450.0
    p = ONLY_TIP.model_copy(update={"stem_bending": False, "torsion_stiffness_Nmm_rad": (k1, 1e12)})
    chi = np.array([0.0, 50.0, 0.8, 0.0, 0.3, 1.2])
    robot = SimulatedRobot(NOMINAL, p, initial_motors=kinematics.motors_from_chi(NOMINAL, chi))
    pl = robot.plant
    fw = pl.chain.forward(pl.w_star.reshape(1, pl.n, 2))
    K = pl.K
    x_mid, t = fw.E[0, K // 2 - 1], fw.R1[0, K // 2 - 1][:, 2]
    tip = fw.P[0, -1]
    F = 0.1 * p.gravity_m_s2 * np.array([0.0, -1.0, 0.0])  # straight stem frame = base frame
    gamma = float(t @ np.cross(tip - x_mid, F)) / k1
    from scipy.spatial.transform import Rotation

    expected = x_mid + Rotation.from_rotvec(gamma * t).apply(tip - x_mid) - tip
    assert np.allclose(pl._corr, expected, atol=1e-9)
    # Mostly sideways: the tip turns about an axis, so it moves across its lever arm.
    assert abs(float(np.dot(expected, tip - x_mid))) < 0.1 * np.linalg.norm(
        expected
    ) * np.linalg.norm(tip - x_mid)
    assert 0.3 < float(np.linalg.norm(expected)) < 3.0


# --- issue 17: base accelerations and the hanging load ----------------------------------------

BENT = np.array([0.3, 60.0, 0.8, 0.4, -0.6, 0.5])


def test_feed_acceleration_shift_matches_a_solve_with_the_dalembert_load() -> None:
    """A feed acceleration a along the stem is, in the stem's frame, a load -m a e_z on
    every mass: the plant's linear sensitivity against a full nonlinear solve with those
    loads built here from the mass layout."""
    p = PlantParams(tip_load_g=100.0, error_scale=0.0, stem_bending=False, segment_torsion=False)
    robot = SimulatedRobot(NOMINAL, p, initial_motors=kinematics.motors_from_chi(NOMINAL, BENT))
    pl = robot.plant
    a = 0.5  # m/s², the feed motor's 500 mm/s²
    masses_kg = pl._mass_layout_g(pl.load_g) * 1e-3
    F, _ = pl._forces(pl.phi_star)
    F_acc = F.copy()
    F_acc[..., 2] -= masses_kg * a
    out = pl.transmission.output()
    w_ref = pl.chain.solve(pl._actuation(out), F_acc, w0=pl.w_star).w
    w_lin = pl.w_star + pl._S_inertia[:, 0] * a
    tip_ref = pl.chain.stations(w_ref)[-1]
    tip_lin = pl.chain.stations(w_lin.reshape(pl.n, 2))[-1]
    tip_0 = pl.chain.stations(pl.w_star.reshape(pl.n, 2))[-1]
    assert float(np.linalg.norm(tip_ref - tip_0)) > 0.1  # it matters at a bent pose
    assert float(np.linalg.norm(tip_lin - tip_ref)) < 0.01 * float(np.linalg.norm(tip_ref - tip_0))


def test_a_feed_move_rings_the_arm_at_its_mode_and_nothing_without_base_inertia() -> None:
    m = kinematics.motors_from_chi(NOMINAL, BENT)
    ring = {}
    for inertia in (True, False):
        p = PlantParams(tip_load_g=100.0, error_scale=0.0, base_inertia=inertia)
        robot = SimulatedRobot(NOMINAL, p, initial_motors=m)
        # Let the start-up settle first (the carriages settling in their play move the
        # static tip by ~0.01 mm at t = 0, decaying with the arm's mode): only the feed
        # move's ring is measured.
        t0 = 1.0
        robot.link.send_setpoints(m, 0.0)
        robot.clock.sleep_until(t0)
        target = m.copy()
        target[1] += 5.0
        robot.link.send_setpoints(target, t0)
        dev = []
        for i in range(800):
            robot.clock.sleep_until(t0 + (i + 1) * 0.002)
            t = robot.truth()
            dev.append(t.tip_mm - t.tip_static_mm)
        d = np.array(dev)
        ring[inertia] = float(np.linalg.norm(d, axis=1).max())
        if inertia:
            # After the move (~0.3 s), the ring's frequency is the mode's.
            y = d[250:, np.argmax(np.abs(d[250:]).max(axis=0))]
            crossings = np.nonzero(np.diff(np.sign(y)) != 0)[0]
            f = (len(crossings) - 1) / (2 * (crossings[-1] - crossings[0]) * 0.002)
            assert f == pytest.approx(robot.plant.omega / (2 * math.pi), rel=0.05)
    assert ring[True] > 0.15
    assert ring[False] < 0.01


def test_hanging_load_swings_at_the_pendulum_frequency_of_its_compliant_pivot() -> None:
    """A load on a string ℓ below a pivot of lateral stiffness k swings at
    ω² = g / (ℓ + m g / k) (the pivot gives way by m g α / k); k is taken here from two
    full solves with a small sideways tip force."""
    ell, load = 500.0, 20.0
    p = PlantParams(
        tip_load_g=load,
        error_scale=0.0,
        tip_load_string_mm=ell,
        stem_bending=False,
        segment_torsion=False,
    )
    robot = SimulatedRobot(NOMINAL, p)
    pl = robot.plant
    F, _ = pl._forces(0.0)
    dF = F.copy()
    dF[-1, 1, 0] += 0.01  # N along x
    a = pl._actuation(pl.transmission.output())
    x0 = pl.chain.stations(pl.chain.solve(a, F, w0=pl.w_star).w)[-1][0]
    x1 = pl.chain.stations(pl.chain.solve(a, dF, w0=pl.w_star).w)[-1][0]
    k_N_mm = 0.01 / (x1 - x0)
    g = p.gravity_m_s2
    f_expected = math.sqrt(g / ((ell + load * 1e-3 * g / k_N_mm) * 1e-3)) / (2 * math.pi)
    assert pl._pendulum is not None
    pl._pendulum[0] = np.array([0.02, 0.0, 0.0])  # released from a 20 mrad swing along x
    alpha = []
    for i in range(3000):
        robot.clock.sleep_until((i + 1) * 0.002)
        alpha.append(pl.pendulum_angle_rad[0])  # type: ignore[index]
    y = np.array(alpha)
    crossings = np.nonzero(np.diff(np.sign(y)) != 0)[0]
    f = (len(crossings) - 1) / (2 * (crossings[-1] - crossings[0]) * 0.002)
    assert f == pytest.approx(f_expected, rel=0.03)
    # The string's pull moves the tip sideways while it swings.
    assert abs(y).max() > 0.01


def test_a_stem_rotation_sets_a_hanging_load_swinging() -> None:
    p = PlantParams(tip_load_g=100.0, error_scale=0.0, tip_load_string_mm=60.0)
    m = kinematics.motors_from_chi(NOMINAL, BENT)
    robot = SimulatedRobot(NOMINAL, p, initial_motors=m)
    target = m.copy()
    target[0] += 0.3
    robot.link.send_setpoints(target, 0.0)
    swing = 0.0
    for i in range(500):
        robot.clock.sleep_until((i + 1) * 0.002)
        swing = max(swing, float(np.linalg.norm(robot.plant.pendulum_angle_rad)))
    assert swing > 1e-3


def test_stem_correction_follows_the_stem_rotation_without_jumps_at_the_anchors() -> None:
    """The stem's sag stays along gravity while the stem turns: its chain-frame correction
    follows φ between anchors, so the world-frame correction changes smoothly (a
    staircase every corrector period would be a sawtooth the loop sees)."""
    p = PlantParams(tip_load_g=100.0, error_scale=0.0)
    m = kinematics.motors_from_chi(NOMINAL, BENT)
    robot = SimulatedRobot(NOMINAL, p, initial_motors=m)
    pl = robot.plant
    target = m.copy()
    target[0] += 1.0  # the stem turns 1 rad (at its speed limit)
    robot.link.send_setpoints(target, 0.0)
    world = []
    for i in range(1000):
        robot.clock.sleep_until((i + 1) * 0.002)
        phi = pl.transmission.output_list()[0]
        world.append(pl.geo.base_R @ _rot_z_for_test(phi) @ pl._corr)
    w = np.array(world)
    steps = np.linalg.norm(np.diff(w, axis=0), axis=1)
    assert np.linalg.norm(w[-1] - w[0]) > 0.05  # the correction does change along the turn
    assert np.percentile(steps, 99) < 0.02 and steps.max() < 0.1


def _rot_z_for_test(phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
