"""The motor-following monitor: a motor whose encoder leaves the nominal lag of its
setpoints (a reversed motor, a stuck one) faults; one that follows, a late reading within
the allowed lateness, or the monitor off, does not; and on the simulator a reversed slider
in the middle of a motion FAULTs the loop at the defaults within 100 ms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service import runner
from service.config import load
from service.control.safety import MotorFollowingMonitor

DT = 0.002
TAU = 0.015
TOL = (0.002,) + (0.02,) * 5


def _monitor(lag_s: float, cycles: int, accel: float = 1e9) -> MotorFollowingMonitor:
    return MotorFollowingMonitor(TAU, TOL, lag_s, cycles, (1e9,) * 6, (accel,) * 6)


def _lagged(setpoints: np.ndarray, m0: np.ndarray) -> np.ndarray:
    """A first-order lag of TAU driven by each setpoint for DT (what the sim's motor does)."""
    a = -math.expm1(-DT / TAU)
    out, m = [], m0.copy()
    for s in setpoints:
        m = m + a * (s - m)
        out.append(m.copy())
    return np.array(out)


def _ramp(speed: np.ndarray, n: int) -> np.ndarray:
    return np.array([speed * DT * (k + 1) for k in range(n)])


def _run(mon: MotorFollowingMonitor, sent: np.ndarray, enc: np.ndarray) -> tuple[int, str] | None:
    mon.record(0.0, sent[0], enc[0])
    for k in range(1, len(sent)):
        why = mon.record(DT, sent[k - 1], enc[k])
        if why is not None:
            return k, why
    return None


SPEED = np.array([0.5, 10.0, 0.4, -0.4, 0.3, -0.3])  # rad/s, mm/s


def test_a_motor_that_follows_its_lag_is_never_faulted_even_read_late() -> None:
    sent = _ramp(SPEED, 500)
    enc = _lagged(sent, np.zeros(6))
    assert _run(_monitor(0.05, 3), sent, enc) is None
    # Read 20 ms late (10 cycles): the allowed lateness (50 ms of speed) covers it.
    late = np.vstack([np.repeat(enc[:1], 10, axis=0), enc[:-10]])
    assert _run(_monitor(0.05, 3), sent, late) is None
    # ... and without that allowance it would not.
    assert _run(_monitor(1e-4, 3), sent, late) is not None


@pytest.mark.parametrize("j", [0, 1, 3])
def test_a_reversed_motor_faults_naming_it_and_its_unit(j: int) -> None:
    """Motor j turns the wrong way from cycle 100 (it moves to its setpoint mirrored about
    where it stood, as the simulator's fault does)."""
    sent = _ramp(SPEED, 400)
    enc = _lagged(sent, np.zeros(6))
    a = -math.expm1(-DT / TAU)
    m = enc[99, j]
    mirror = enc[99, j] + sent[99, j]
    for k in range(100, 400):
        m = m + a * ((mirror - sent[k - 1, j]) - m)
        enc[k, j] = m
    hit = _run(_monitor(0.05, 3), sent, enc)
    assert hit is not None
    k, why = hit
    assert k > 100
    assert f"motor {j} does not follow" in why
    assert ("rad" if j == 0 else "mm") in why
    # Within (tol + lag·v) / (2 v) of the reversal, plus the cycles in a row and the lag's
    # own start: the error grows at twice the motor's speed.
    v = abs(SPEED[j])
    bound_s = (TOL[j] + 0.05 * v) / (2.0 * v) + 3 * DT + 3 * TAU
    assert (k - 100) * DT <= bound_s, ((k - 100) * DT, bound_s)


def test_a_stuck_motor_faults_and_cycles_zero_turns_the_monitor_off() -> None:
    sent = _ramp(SPEED, 300)
    enc = _lagged(sent, np.zeros(6))
    enc[150:, 4] = enc[150, 4]
    hit = _run(_monitor(0.05, 3), sent, enc)
    assert hit is not None and "motor 4" in hit[1]
    assert _run(_monitor(0.05, 0), sent, enc) is None


def test_a_motor_held_to_its_rated_acceleration_is_not_a_fault() -> None:
    """A setpoint step the motor can only follow at its rated acceleration (the paper's
    law commands such steps): the expected response is held to the same rating, so the
    lag behind the setpoint is expected, not a fault; without the rating it would be."""
    a_max, a = 200.0, -math.expm1(-DT / TAU)
    sent = np.zeros((200, 6))
    sent[10:, 3] = 1.0
    enc, m, v = np.zeros((200, 6)), 0.0, 0.0
    for k in range(1, 200):
        want = (sent[k - 1, 3] - m) * a / DT
        v = min(max(want, v - a_max * DT), v + a_max * DT)
        m += v * DT
        enc[k, 3] = m
    assert _run(_monitor(0.05, 3, accel=a_max), sent, enc) is None
    assert _run(_monitor(0.05, 3), sent, enc) is not None


def test_reset_restarts_the_expectation_from_the_encoders() -> None:
    mon = _monitor(0.05, 3)
    mon.record(0.0, np.zeros(6), np.zeros(6))
    mon.reset()
    # After a reset the first reading is taken as it is, wherever the motors stand.
    assert mon.record(DT, np.zeros(6), np.full(6, 5.0)) is None
    assert mon.record(DT, np.full(6, 5.0), np.full(6, 5.0)) is None


@pytest.mark.parametrize("motor", [1, 2, 4, 5])
def test_a_reversed_motor_in_mid_motion_faults_the_loop_within_100_ms(motor: int) -> None:
    """On the simulator at the defaults: a lateral line at 10 mm/s (the feed at ~1 mm/s,
    sliders 2, 4 and 5 at 0.4-0.7 mm/s 1.5 s into it), motor ``motor`` reversed then. The
    loop FAULTs on that motor within 100 ms (40-66 ms measured), before the reversal has
    moved the tip by half a millimetre more than it was off just before. (A motor nearly
    at rest is seen later, as its error grows at twice its speed: docs/control.md.)"""
    sc = load.scenario_from_dict(
        {
            "controller": {"loop": "closed"},
            "trajectory": {"kind": "waypoints", "waypoints_mm": [[0.0, 0.0, 200.0],
                                                                 [30.0, 30.0, 200.0]],
                           "v_max_mm_s": 10.0},
            "faults": [{"t_s": 1.5, "kind": "motor_reversed", "value": float(motor)}],
            "settle_s": 0.5,
        },
        "reversed",
    )  # fmt: skip
    res = runner.run_scenario(sc)
    s = res.summary
    assert s["state"] == "FAULT"
    fault = s["faults"][0]
    assert f"motor {motor} does not follow" in fault["reason"], fault
    t_fault = fault["t_s"] - s["trajectory_t0_s"]
    assert 1.5 < t_fault <= 1.6, t_fault
    t = np.asarray(res.trace.t_s) - s["trajectory_t0_s"]
    err = np.linalg.norm(np.asarray(res.trace.p_true_mm) - np.asarray(res.trace.p_d_mm), axis=1)
    before = err[(t > 1.3) & (t <= 1.5)].max()
    assert err[(t > 1.5) & (t <= t_fault)].max() < before + 0.5
