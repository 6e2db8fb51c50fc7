"""Registration calibration: the fit on synthetic points, its refusal of a flat set, and
`contiq calibrate registration` on the simulator (writes [registration], which the next
run's plant uses)."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import kinematics
from service.cli import main
from service.config import build, load
from service.control.registration import RegistrationError, cube_stations, fit_registration


def test_the_fit_recovers_a_known_transform_and_shrugs_off_one_bad_station() -> None:
    rng = np.random.default_rng(3)
    P = kinematics.ManipulatorParams()
    base = np.array([kinematics.tip_position_chi(P, c) for c in cube_stations(P)])
    rv = np.array([0.01, -0.02, 0.005])
    t = np.array([2.0, -1.0, 3.0])
    marker = Rotation.from_rotvec(rv).apply(base) + t + rng.normal(0.0, 0.05, base.shape)
    fit = fit_registration(base, marker)
    np.testing.assert_allclose(fit.rotvec_rad, rv, atol=2e-3)
    np.testing.assert_allclose(fit.translation_mm, t, atol=0.3)
    assert fit.residual_rms_mm < 0.1
    assert fit.spread_mm > 70.0
    marker[3] += [0.0, 0.0, 5.0]  # one station disturbed by 5 mm
    robust = fit_registration(base, marker)
    np.testing.assert_allclose(robust.translation_mm, t, atol=0.8)
    assert robust.residual_mm.argmax() == 3


def test_a_flat_set_of_stations_is_refused() -> None:
    base = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [0.0, 50.0, 0.0], [50.0, 50.0, 0.0]])
    with pytest.raises(RegistrationError, match="thinnest direction"):
        fit_registration(base, base)
    with pytest.raises(RegistrationError, match="N >= 4"):
        fit_registration(base[:3], base[:3])


def test_calibrate_registration_by_the_tip_on_the_simulator_writes_the_scenario(
    tmp_path: Path,
) -> None:
    """`contiq calibrate registration` on an unloaded simulator with 3 mm of registration
    error: it visits the stations, reports a residual (the model's own geometric error, of
    the order of a millimetre: a rigid transform cannot absorb it) and writes [registration],
    which the next plant of that scenario assumes instead of the nominal."""
    src = Path(__file__).resolve().parents[2] / "scenarios" / "paper_closed_0g.toml"
    out = tmp_path / "registered.toml"
    sets = ["--set", "tracker.registration_tol_mm=1.7321", "--set", "seed=11"]
    argv = ["calibrate", "registration", str(src), "--method", "tip", "--out", str(out), *sets]
    assert main(argv) == 0
    sc = load.load_scenario(out, ["tracker.registration_tol_mm=1.7321", "seed=11"])
    assert sc.registration is not None
    assert sc.registration.residual_rms_mm is not None and sc.registration.residual_rms_mm < 2.0
    _, robot, _ = build.simulated_robot(sc)
    T_nom = robot.tracker_model.marker_from_base_nominal
    fitted = np.asarray(sc.registration.marker_from_base_mm)
    plant = build.open_plant(sc)
    try:
        T_fit = plant.registration
        np.testing.assert_allclose(T_fit[:3, 3], fitted)
    finally:
        plant.close()
    assert not np.allclose(T_fit, T_nom)


def test_the_rotation_prior_keeps_a_pose_dependent_model_error_out_of_the_rotation() -> None:
    """Stations whose model is off by a pose-dependent millimetre (a shrink of the lateral
    reach, as an unmodelled stiffness gives): unregularised, the fit turns to absorb it;
    with the 2 mrad prior toward the nominal mounting it turns by less than half as much,
    and the translation is still found."""
    P = kinematics.ManipulatorParams()
    base = np.array([kinematics.tip_position_chi(P, c) for c in cube_stations(P)])
    t = np.array([1.0, -2.0, 0.5])
    centre = base.mean(axis=0)
    bent = base.copy()
    bent[:, 0] = centre[0] + 0.97 * (base[:, 0] - centre[0]) + 0.1 * (base[:, 1] - centre[1])
    marker = bent + t
    free = fit_registration(base, marker)
    held = fit_registration(base, marker, prior=(np.zeros(3), 0.002))
    assert np.linalg.norm(free.rotvec_rad) > 0.02
    assert np.linalg.norm(held.rotvec_rad) < 0.5 * np.linalg.norm(free.rotvec_rad)
    np.testing.assert_allclose(held.translation_mm, t, atol=0.5)
