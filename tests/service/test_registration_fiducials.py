"""Registration by fiducials: a tracked pointer at the divots of a registration phantom,
fitted point to point against the phantom's drawing (independent of the arm's model), on
the simulator and from a file of measured points (hardware)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.sim.tracker import registration_matrix
from service.cli import main
from service.config import build, load
from service.config.scenario import ScenarioError
from service.control.registration import RegistrationError
from service.registration import PointsInputError, read_points, run_fiducial_registration

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "paper_closed_0g.toml"
CUBE = np.array(
    [[x, y, 205.0 + z] for x in (-40, 0, 40) for y in (-40, 0, 40) for z in (-40, 0, 40)],
    dtype=float,
)


def _error_at_cube_mm(T_true: np.ndarray, T_assumed: np.ndarray) -> np.ndarray:
    """How far a controller assuming T_assumed puts each cube point the tracker sees."""
    q = CUBE @ T_true[:3, :3].T + T_true[:3, 3]
    back = (q - T_assumed[:3, 3]) @ T_assumed[:3, :3]
    return np.asarray(np.linalg.norm(back - CUBE, axis=1))


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_the_phantom_finds_the_true_registration_whatever_the_arms_own_error(
    seed: int,
) -> None:
    """3 mm of registration error and the arm's manufacturing error at scale 3 (its stem up
    to 6 mm off the base frame, which a fit against the model would take for registration):
    the fiducial fit is within 0.3 mm of the true registration everywhere on the cube, where
    the nominal one is off by more than a millimetre."""
    sets = [f"seed={seed}", "tracker.registration_tol_mm=1.7321", "plant.error_scale=3"]
    sc = load.load_scenario(SCENARIO, sets)
    fit = run_fiducial_registration(sc)
    _, robot, _ = build.simulated_robot(sc)
    T_true = robot.tracker_model.marker_from_base_true
    T_nom = robot.tracker_model.marker_from_base_nominal
    assert np.linalg.norm(robot.geometry.base_t) > 1.0  # the stem is off: a trap for the tip fit
    assert _error_at_cube_mm(T_true, T_nom).mean() > 1.0
    err = _error_at_cube_mm(T_true, fit.marker_from_base)
    assert err.max() < 0.3, err.max()
    assert fit.residual_rms_mm < 0.5


def test_a_flat_phantom_is_enough_and_a_line_of_divots_is_refused() -> None:
    """Divots on one plate (a plane) fix the rotation; on one line they do not."""
    plate = [[-60.0, -40.0, 205.0], [60.0, -40.0, 205.0], [60.0, 40.0, 205.0],
             [-60.0, 40.0, 205.0], [0.0, 0.0, 205.0]]  # fmt: skip
    sets = ["seed=3", "tracker.registration_tol_mm=1.7321", f"phantom.fiducials_mm={plate}"]
    sc = load.load_scenario(SCENARIO, sets)
    fit = run_fiducial_registration(sc)
    _, robot, _ = build.simulated_robot(sc)
    err = _error_at_cube_mm(robot.tracker_model.marker_from_base_true, fit.marker_from_base)
    assert err.max() < 0.5, err.max()
    line = [[x, 0.0, 205.0] for x in (-60.0, -20.0, 20.0, 60.0)]
    sc_line = load.load_scenario(SCENARIO, [f"phantom.fiducials_mm={line}"])
    with pytest.raises(RegistrationError, match="not all on one line"):
        run_fiducial_registration(sc_line)


def test_touching_the_phantom_changes_no_other_draw_of_the_simulator() -> None:
    """The pointer and the phantom have random streams of their own: a run is the same
    whether or not the registration was measured on its robot first; and the divots are the
    same on every touch of one seed (the phantom is machined once)."""
    sc = load.load_scenario(SCENARIO, ["seed=5"])
    _, a, _ = build.simulated_robot(sc)
    _, b, _ = build.simulated_robot(sc)
    drawing = np.asarray(sc.phantom.fiducials_mm)
    first = a.touch_fiducials(drawing, 1.0)
    again = a.touch_fiducials(drawing, 1.0)
    # Same divots, fresh touches: the difference is the seating and the noise only.
    assert 0.0 < float(np.abs(first - again).max()) < 1.0
    a.advance_to(0.5)
    b.advance_to(0.5)
    sa, sb = a.tracker.latest(), b.tracker.latest()
    assert sa is not None and sb is not None
    assert sa.frame == sb.frame
    np.testing.assert_array_equal(sa.position_mm, sb.position_mm)


def test_measured_points_from_a_file_are_fitted_and_written_to_the_hardware_profile(
    tmp_path: Path,
) -> None:
    """On hardware the pointer's measurements come from a file (one divot per line, in the
    phantom's order); the fit is written to [hardware]; without the file the command says
    what to give and exits with the input error code, moving nothing."""
    rom = tmp_path / "base_marker.rom"
    rom.write_bytes(bytes(range(256)) * 2)
    hw = tmp_path / "hw.toml"
    hw.write_text(
        SCENARIO.read_text(encoding="utf-8")
        + '\n[hardware]\nboard = "udp://127.0.0.1:9"\ntracker = "ndi://127.0.0.1:9"\n'
        + f'rom = "{rom}"\nconnect_timeout_s = 0.3\n',
        encoding="utf-8",
    )
    sc = load.load_scenario(hw, [])
    drawing = np.asarray(sc.phantom.fiducials_mm)
    rv, t = np.array([0.004, -0.003, 0.01]), np.array([12.0, -7.5, 3.25])
    T = registration_matrix(rv, t)
    measured = drawing @ T[:3, :3].T + T[:3, 3]
    pts = tmp_path / "divots.txt"
    pts.write_text(
        "# x y z mm, marker frame\n"
        + "\n".join(", ".join(f"{v:.6f}" for v in p) + "  # divot" for p in measured)
        + "\n",
        encoding="utf-8",
    )
    out = tmp_path / "registered.toml"
    argv = ["calibrate", "registration", str(hw), "--points", str(pts), "--out", str(out)]
    assert main([*argv, "--json"]) == 0
    data = load.read_toml(out)
    np.testing.assert_allclose(data["hardware"]["marker_from_base_mm"], t, atol=1e-3)
    np.testing.assert_allclose(data["hardware"]["marker_from_base_rotvec_rad"], rv, atol=1e-6)
    assert main(["calibrate", "registration", str(hw)]) == 2
    tip_with_points = ["--method", "tip", "--points", str(pts)]
    assert main(["calibrate", "registration", str(hw), *tip_with_points]) == 2


def test_the_cli_reports_the_method_and_the_divots(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate", "registration", str(SCENARIO), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["method"] == "fiducials"
    assert rep["stations"] == 8
    R = Rotation.from_rotvec(rep["marker_from_base_rotvec_rad"])
    assert R.magnitude() < 0.01


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 2 3\n4 5\n", "line 2: needs 3 values"),
        ("1 2 3\n4 five 6\n", "line 2: not a number"),
        ("1 2 3\nnan 2 3\n", "line 2: non-finite"),
        ("1 2 3\n4 5 6\n", "2 divots measured, the phantom"),
    ],
)
def test_a_malformed_points_file_is_refused_by_line(tmp_path: Path, text: str, match: str) -> None:
    f = tmp_path / "p.txt"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(PointsInputError, match=match):
        read_points(f, 8)


def test_a_missing_points_file_names_itself(tmp_path: Path) -> None:
    with pytest.raises(PointsInputError, match="cannot read"):
        read_points(tmp_path / "absent.txt", 8)


@pytest.mark.parametrize(
    ("value", "match"),
    [
        ("[[0,0,0],[1,0,0],[0,1,0]]", "at least 4 divots"),
        ("[[0,0,0],[1,0,0],[0,1,0],[0,0]]", "divot 3 must have 3 values"),
        ("[[0,0,0],[1,0,0],[0,1,0],[0,0,nan]]", "divot 3 must be finite"),
    ],
)
def test_the_phantom_drawing_is_validated_by_name(value: str, match: str) -> None:
    with pytest.raises(ScenarioError, match=match) as info:
        load.load_scenario(SCENARIO, [f"phantom.fiducials_mm={value}"])
    assert "phantom.fiducials_mm" in str(info.value)
