"""Motion calibration: the hysteresis width from a triangle stroke."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import kinematics
from drivers.interfaces import LinkError
from drivers.sim import PlantParams, SimulatedRobot, TrackerParams
from service.control.calibration import (
    CalibrationParams,
    _interp,
    identify_hysteresis,
    width_from_stroke,
)


def _play(cmd: np.ndarray, width: float) -> np.ndarray:
    out = np.empty_like(cmd)
    y = 0.0
    for i, c in enumerate(cmd):
        y = min(max(y, c - width / 2), c + width / 2)
        out[i] = y
    return out


@pytest.mark.parametrize("width", [0.0, 0.1, 0.3, 0.5])
def test_width_from_an_ideal_play_operator(width: float) -> None:
    t = np.linspace(0.0, 4.0, 800)
    cmd = np.interp(t, [0, 1, 3, 4], [0, 0.6, -0.6, 0])
    gain = 12.0
    direction = np.array([0.6, 0.0, 0.8])
    rng = np.random.default_rng(0)
    tip = gain * _play(cmd, width)[:, None] * direction + rng.normal(0, 0.03, (t.size, 3))
    w, g = width_from_stroke(cmd, tip, threshold_mm=0.2)
    assert g == pytest.approx(gain, rel=0.1)
    assert w == pytest.approx(width, abs=0.02)


def test_too_few_samples_give_nan() -> None:
    w, g = width_from_stroke(np.zeros(5), np.zeros((5, 3)), 0.2)
    assert np.isnan(w) and np.isnan(g)


def test_identifies_the_simulated_hysteresis() -> None:
    p = kinematics.ManipulatorParams()
    m0 = kinematics.motors_from_chi(p, kinematics.rest_configuration(p))
    # The play operator (the first plant's law): a play that opens at every reversal, which
    # is what a reversal identifies. With the default dead zone a play the rods preload does
    # not open at a reversal (docs/plant.md), checked at the end.
    # The base marker's orientation noise (≈ 0.2 mm RMS at the tip) is left out too: the
    # calibration's own noise rejection is not what this test is about.
    plant = PlantParams(backlash_model="play", rod_friction_coeff=0.0)
    tracker = TrackerParams(marker_rotation_noise_rad=0.0)
    robot = SimulatedRobot(p, plant, tracker, seed=1, initial_motors=m0)
    res = identify_hysteresis(
        robot.link, robot.tracker, robot.clock, m0, CalibrationParams(period_s=0.002)
    )
    true_play = np.asarray(robot.describe()["backlash_mm"])
    total = true_play + plant.friction_band_mm
    w = np.asarray(res.widths_mm)
    # The measured width lies between the pure play and play + friction band (the rounded
    # friction loop lets the tip start moving before the band is fully crossed).
    assert np.all(w > 0.8 * true_play) and np.all(w < 1.05 * total)
    # It tells the sliders apart: its ordering follows the true widths.
    assert np.corrcoef(w, total)[0, 1] > 0.8
    dz = SimulatedRobot(p, PlantParams(), tracker, seed=1, initial_motors=m0)
    res_dz = identify_hysteresis(
        dz.link, dz.tracker, dz.clock, m0, CalibrationParams(period_s=0.002)
    )
    assert np.all(np.asarray(res_dz.widths_mm) < 0.8 * true_play)
    with pytest.raises(ValueError, match="amplitude_mm"):
        CalibrationParams(period_s=0.002, amplitude_mm=0.0)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.floats(1e-4, 1.0), min_size=2, max_size=40),
    st.lists(st.floats(-2.0, 2.0), min_size=40, max_size=40),
    st.floats(-0.5, 45.0),
)
def test_interp_equals_numpy(steps: list[float], values: list[float], x: float) -> None:
    # The calibration's bisection interpolation must be np.interp exactly (bit for bit), at
    # the knots, between them and outside.
    xs = [float(v) for v in np.cumsum(steps)]
    ys = values[: len(xs)]
    for q in (x, xs[0], xs[-1], xs[len(xs) // 2], xs[0] - 1.0, xs[-1] + 1.0):
        assert _interp(q, xs, ys) == float(np.interp(q, xs, ys))


class _Clock:
    """Simulated time; one ``sleep_until`` (the ``stall_at``-th) returns ``stall_s`` late."""

    def __init__(self, stall_at: int, stall_s: float) -> None:
        self.t = 0.0
        self.sleeps = 0
        self.stall_at = stall_at
        self.stall_s = stall_s

    def now_s(self) -> float:
        return self.t

    def sleep_until(self, t_s: float) -> None:
        self.sleeps += 1
        self.t = max(self.t, t_s) + (self.stall_s if self.sleeps == self.stall_at else 0.0)


class _Link:
    def __init__(self, fail_after: int | None = None) -> None:
        self.sent: list[float] = []
        self.fail_after = fail_after

    def send_setpoints(self, positions: np.ndarray, t_s: float) -> None:
        if self.fail_after is not None and len(self.sent) >= self.fail_after:
            raise LinkError("board fault: watchdog")
        self.sent.append(t_s)


class _NoTracker:
    def latest(self) -> None:
        return None


def test_the_command_streams_worst_gap_is_reported() -> None:
    # The board's watchdog trips on host silence: the calibration times its own command
    # stream (the gap between consecutive commands, and how much of it was a late wake-up)
    # and reports it, in the run's summary and in the error when the link fails.
    prm = CalibrationParams(period_s=0.002)
    clock = _Clock(stall_at=1000, stall_s=0.030)
    link = _Link()
    res = identify_hysteresis(link, _NoTracker(), clock, np.zeros(6), prm)  # type: ignore[arg-type]
    st_ = res.send_timing
    assert st_["commands"] == len(link.sent)
    assert st_["max_gap_ms"] == pytest.approx(32.0)
    assert st_["max_gap_wake_late_ms"] == pytest.approx(30.0)
    assert st_["gaps_over_2_periods"] == 1
    assert st_["max_gap_at"] == "slider 2, command 1000"
    quiet = identify_hysteresis(_Link(), _NoTracker(), _Clock(0, 0.0), np.zeros(6), prm)  # type: ignore[arg-type]
    assert quiet.send_timing["max_gap_ms"] == pytest.approx(2.0)
    assert quiet.send_timing["gaps_over_2_periods"] == 0
    failing = _Link(fail_after=1500)
    with pytest.raises(
        LinkError, match=r"watchdog \(motion calibration: 1501 commands, worst gap 32\.0 ms"
    ):
        identify_hysteresis(failing, _NoTracker(), _Clock(1000, 0.030), np.zeros(6), prm)  # type: ignore[arg-type]
