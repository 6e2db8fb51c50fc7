"""The backlash compensation's offset with an acceleration bound: its speed never changes by
more than a·dt in a cycle, it never exceeds the rate, and it still arrives at ±w/2. Without
the bound a reversal makes its speed jump (the figure that made the bound necessary); and
the run summary reports the commanded motor accelerations against the motors' ratings."""

from typing import Any

import numpy as np
import pytest

from service.control.compensation import BacklashCompensationParams, BacklashCompensator

DT = 0.002
WIDTH = 0.24


def _offsets(accel: float | None, n: int = 600) -> np.ndarray:
    comp = BacklashCompensator(
        BacklashCompensationParams(width_mm=WIDTH, rate_mm_s=2.0, accel_mm_s2=accel, force=None)
    )
    motors = np.zeros(6)
    out = []
    for k in range(n):
        # slider 2 moves +, then reverses at 0.4 s, and again at 0.5 s (a short reversal)
        sign = 1.0 if k < 200 or k >= 250 else -1.0
        rates = np.array([0.0, 0.0, sign * 1.0, 0.0, 0.0, 0.0])
        out.append(comp.apply(motors, rates, DT)[2])
    return np.array(out)


@pytest.mark.parametrize("accel", [25.0, 50.0, 200.0])
def test_the_offset_accelerates_within_its_bound_and_arrives(accel: float) -> None:
    o = _offsets(accel)
    speed = np.diff(o) / DT
    acc = np.diff(o, n=2) / DT**2
    assert np.abs(acc).max() <= accel * (1 + 1e-9)
    assert np.abs(speed).max() <= 2.0 + 1e-9
    assert o[199] == pytest.approx(0.5 * WIDTH)  # arrived before the reversal
    assert o[-1] == pytest.approx(0.5 * WIDTH)  # and back after the short one
    assert o[249] < 0.5 * WIDTH - 0.05  # the short reversal did move it


def test_without_the_bound_a_reversal_makes_the_offset_speed_jump() -> None:
    acc = np.abs(np.diff(_offsets(None), n=2)) / DT**2
    assert acc.max() == pytest.approx(2 * 2.0 / DT, rel=1e-6)  # +2 → −2 mm/s in one cycle


def test_the_bound_is_validated() -> None:
    with pytest.raises(ValueError, match="accel_mm_s2"):
        BacklashCompensationParams(
            width_mm=0.2, rate_mm_s=2.0, accel_mm_s2=float("nan"), force=None
        )
    from service.config import load
    from service.config.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=r"compensation\.accel_mm_s2"):
        load.scenario_from_dict({"compensation": {"accel_mm_s2": -1.0}})
    from service.config.build import compensation_params

    assert compensation_params(load.scenario_from_dict({})).accel_mm_s2 == 100.0
    off = load.scenario_from_dict({"compensation": {"accel_mm_s2": 0.0}})
    assert compensation_params(off).accel_mm_s2 is None  # 0: the speed may step


def test_the_summary_counts_motor_accelerations_above_the_rating() -> None:
    from service.runner import RunTrace, smoothness

    tr = RunTrace()
    for k in range(10):
        m = np.zeros(6)
        m[3] = 0.5 * 300.0 * (k * DT) ** 2 if k >= 5 else 0.0  # 300 mm/s² from cycle 5 on
        tr.p_cmd_mm.append(np.zeros(3))
        tr.motors_cmd.append(m)
        tr.in_window.append(True)
    s = smoothness(tr, DT, np.array([20.0, 500.0, 200.0, 200.0, 200.0, 200.0]))
    assert s["cmd_motor_accel_ratio_max"] > 1.5  # the switch-on cycle and the 300 mm/s²
    assert s["cmd_motor_accel_over_cycles"] >= 4
    assert s["cmd_motor_accel_max"][0] == 0.0


def test_the_derived_acceleration_box_keeps_every_motor_within_its_budget() -> None:
    import kinematics

    params = kinematics.ManipulatorParams()
    budget = np.array([19.0, 475.0, 90.0, 90.0, 90.0, 90.0])
    box = kinematics.chi_accel_box(params, budget)
    M = kinematics.motor_matrix(params)
    # The worst χ̈ in the box for motor k has the signs of row k: every corner is covered.
    worst = np.abs(M) @ box
    assert (worst <= budget * (1 + 1e-12)).all()
    # and it is tight on at least one motor per coordinate group (not needlessly small)
    assert np.isclose(worst, budget).any()
    assert box[1] == pytest.approx(475.0)  # the feed moves alone: exact
    with pytest.raises(ValueError, match="motor_budget"):
        kinematics.chi_accel_box(params, np.array([1.0, 1.0, 1.0, 1.0, 1.0, -1.0]))


def test_a_loaded_run_commands_no_motor_above_its_rating_at_the_defaults() -> None:
    from service import runner
    from service.config import load

    line = [[0.0, 0.0, 190.0], [30.0, 0.0, 190.0], [30.0, 30.0, 200.0], [0.0, 0.0, 190.0]]

    def run(extra: dict[str, Any]) -> dict[str, Any]:
        data = {
            "controller": {"loop": "closed"},
            "plant": {"tip_load_g": 100.0},
            "compensation": {"identify": True, **extra.get("compensation", {})},
            "limits": extra.get("limits", {}),
            "trajectory": {"kind": "waypoints", "waypoints_mm": line, "v_max_mm_s": 10.0},
        }
        summary = runner.run_scenario(load.scenario_from_dict(data, "accel")).summary
        assert summary["state"] == "ENABLED"
        return dict(summary["smoothness"])

    s = run({})
    assert s["cmd_motor_accel_over_cycles"] == 0, s
    assert s["cmd_motor_accel_ratio_max"] <= 1.0
    # The same run with the offset stepping and no derived bound: the sliders are commanded
    # at several times their rating (what the defaults prevent).
    old = run({"compensation": {"accel_mm_s2": 0.0}, "limits": {"accel_from_motors": False}})
    assert old["cmd_motor_accel_over_cycles"] > 0
    assert old["cmd_motor_accel_ratio_max"] > 2.0


def test_the_offset_bound_must_leave_the_controller_some_acceleration() -> None:
    from service.config import build, load
    from service.config.scenario import ScenarioError

    sc = load.scenario_from_dict({"compensation": {"identify": True, "accel_mm_s2": 190.0}})
    with pytest.raises(ScenarioError, match=r"compensation\.accel_mm_s2 = 190"):
        build.accel_limits(sc, build.manipulator_params(sc))
