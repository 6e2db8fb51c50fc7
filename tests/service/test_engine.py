"""The service's engine in this process, on the simulator in lock-step: the caller runs each
cycle (Engine.cycle) and advances the simulated clock, so every test is deterministic and
needs no wall clock. The engine is built by the one builder, as ``contiq run``'s loop."""

from __future__ import annotations

import math
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import kinematics
from service.api.engine import CommandError, Engine
from service.api.models import ConstraintsUpdate, GainsUpdate, MoveCpRequest
from service.config import build
from service.config.load import load_scenario, scenario_from_dict
from service.config.scenario import Scenario
from service.config.serve import ServeSettings
from service.control.loop import CycleRecord
from service.control.state import OperatingState
from service.runner import SYNC_S, run_scenario

ROOT = Path(__file__).resolve().parents[2]


class Recorder:
    """A telemetry sink that keeps every cycle record."""

    def __init__(self) -> None:
        self.records: list[CycleRecord] = []

    def submit(self, record: CycleRecord) -> None:
        self.records.append(record)


def lockstep_engine(sc: Scenario, telemetry: Any = None) -> Engine:
    return Engine(sc, ServeSettings(), build.open_plant(sc), telemetry)


def step(engine: Engine, n: int = 1) -> CycleRecord:
    rec = engine.cycle()
    for _ in range(n - 1):
        engine.plant.clock.sleep_until(engine.plant.clock.now_s() + engine.period_s)
        rec = engine.cycle()
    engine.plant.clock.sleep_until(engine.plant.clock.now_s() + engine.period_s)
    return rec


def answer(engine: Engine, fut: Future[Any]) -> Any:
    """Run the cycle that applies a submitted command and return its answer."""
    step(engine)
    return fut.result(timeout=0)


def small_scenario(**over: Any) -> Scenario:
    data: dict[str, Any] = {"name": "engine", "compensation": {"identify": False}}
    data.update(over)
    return scenario_from_dict(data, plan=False)  # as the service loads its config


def test_run_and_the_service_send_the_same_motor_commands() -> None:
    """The same scenario (the paper's loaded closed-loop cube, motion calibration included)
    run by ``contiq run`` and by the service in lock-step: the same motor commands, cycle
    by cycle, over the first 10 s of the cube."""
    sc = load_scenario(ROOT / "scenarios" / "paper_closed_100g.toml", ["max_duration_s=40"])
    ran = Recorder()
    run_scenario(sc, telemetry=ran)

    served = Recorder()
    engine = lockstep_engine(sc, served)
    clock = engine.plant.clock
    # contiq run's start: watch the tracker for SYNC_S, then enable and start the cube from
    # where the tip is estimated to be.
    t_end = clock.now_s() + SYNC_S
    t_next = clock.now_s()
    while t_next < t_end - 1e-12:
        engine.cycle()
        t_next += engine.period_s
        clock.sleep_until(t_next)
    ref = build.make_reference(sc, engine.params, engine.loop.feedback_tip())
    start = engine.loop.feedback_tip()
    goal, _, _ = ref.sample(ref.duration_s)
    tr = sc.trajectory
    plan = engine_plan(ref, start, goal, tr.a_max_mm_s2, tr.j_max_mm_s3)
    enabled = engine.submit("state", "enable")
    moved = engine.submit("move", plan)
    n = round((SYNC_S + 10.0) / engine.period_s)
    while len(served.records) < n:
        engine.cycle()
        t_next += engine.period_s
        clock.sleep_until(t_next)
    assert enabled.result(timeout=0).state == "ENABLED"
    assert moved.result(timeout=0).status == "active"
    a = np.array([r.motors for r in ran.records[:n]])
    b = np.array([r.motors for r in served.records[:n]])
    assert len(a) == n
    moving = np.ptp(a, axis=0)
    assert moving[1] > 1.0 and moving[2:].max() > 0.1  # the cube really moved the motors
    assert np.max(np.abs(a - b)) <= 1e-9
    engine.shutdown()


def engine_plan(ref: Any, start: Any, goal: Any, a: float, j: float) -> Any:
    from service.api.engine import PlannedMove

    return PlannedMove("cube", ref, np.asarray(start), np.asarray(goal), a, j, 10.0, 0.0)


def test_the_service_applies_the_scenario_actuation_compensation() -> None:
    sc = small_scenario()
    engine = lockstep_engine(sc)
    G = build.actuation_gain(sc, engine.params)
    assert G is not None and not np.allclose(G, np.eye(6))
    assert np.allclose(engine.loop.M, G @ kinematics.motor_matrix(engine.params))
    off = lockstep_engine(small_scenario(compensation={"identify": False, "elongation": False}))
    assert np.allclose(off.loop.M, kinematics.motor_matrix(off.params))
    engine.shutdown()
    off.shutdown()


def test_enable_holds_and_a_point_move_ends_done_at_its_goal() -> None:
    engine = lockstep_engine(small_scenario())
    step(engine, 50)
    assert answer(engine, engine.submit("state", "enable")).state == "ENABLED"
    before = engine.snapshot.record.motors.copy()
    step(engine, 100)
    # Enabling never moves the robot: the hold keeps the motors where they were.
    assert np.max(np.abs(engine.snapshot.record.motors - before)) < 0.05
    target = engine.snapshot.record.p_d_mm + np.array([3.0, 0.0, 0.0])
    plan = engine.plan_move(MoveCpRequest(kind="point", target_mm=target.tolist()))
    info = answer(engine, engine.submit("move", plan))
    assert info.status == "active" and engine.snapshot.busy
    step(engine, round((plan.reference.duration_s + 0.2) / engine.period_s))
    snap = engine.snapshot
    assert snap.motion is not None and snap.motion.status == "done"
    assert snap.mode == "hold" and not snap.busy
    assert np.allclose(snap.record.p_d_mm, target, atol=1e-6)
    engine.shutdown()


def test_gains_change_through_the_controller_and_unknown_ones_are_refused() -> None:
    engine = lockstep_engine(small_scenario())
    step(engine)
    gains = answer(engine, engine.submit("gains", GainsUpdate(gain_1_s=8.0, damping=2e-4)))
    assert gains.values["gain_1_s"] == 8.0 and gains.version == 1
    ctrl: Any = engine.controller
    assert ctrl.law.gain_1_s == 8.0 and ctrl.weights.damping == 2e-4
    with pytest.raises(CommandError) as exc:
        answer(engine, engine.submit("gains", GainsUpdate(v_lim_mm_s=5.0)))
    assert exc.value.status == 422 and "v_lim_mm_s" in exc.value.reason
    assert ctrl.law.gain_1_s == 8.0  # a refused change changes nothing
    engine.shutdown()


def test_tightened_constraints_reach_the_qp_and_the_check_and_hold_in_motion() -> None:
    engine = lockstep_engine(small_scenario())
    step(engine, 50)
    answer(engine, engine.submit("state", "enable"))
    # A move planned under the configured limits, that needs more bending than 20°/30°...
    target = engine.snapshot.record.p_d_mm + np.array([40.0, 25.0, -20.0])
    plan_m = engine.plan_move(MoveCpRequest(kind="point", target_mm=target.tolist()))
    answer(engine, engine.submit("move", plan_m))
    # ...and the limits tightened live while it runs: the rest of the move is limited.
    speed = [0.5, 20.0, 1.0, 1.0, 1.0, 1.0]
    plan = engine.plan_constraints(
        ConstraintsUpdate(theta_max_deg=[20.0, 30.0], motor_speed_max=speed)
    )
    state = answer(engine, engine.submit("constraints", plan))
    assert state.theta_max_deg == pytest.approx([20.0, 30.0]) and state.version == 1
    loop = engine.loop
    assert loop.params.theta_max_rad == pytest.approx((math.radians(20), math.radians(30)))
    # The controller's QP and the loop's speed check follow the new limits.
    ctrl: Any = engine.controller
    assert ctrl._limits_of == (loop.position_rows, loop.velocity_rows)
    assert np.allclose(
        loop.velocity_rows.upper[2:], 1.0 - loop.compensator.params.reserved_speed_mm_s
    )
    # A new move that the tightened limits cannot reach is refused before it starts.
    with pytest.raises(CommandError, match="unreachable"):
        engine.plan_move(MoveCpRequest(kind="point", target_mm=target.tolist()))
    worst_theta = [0.0, 0.0]
    motors_prev = engine.snapshot.record.motors
    worst_speed = 0.0
    for _ in range(round(3.0 / engine.period_s)):
        rec = step(engine)
        chi = rec.chi
        worst_theta = [
            max(worst_theta[0], math.hypot(chi[2], chi[3])),
            max(worst_theta[1], math.hypot(chi[4], chi[5])),
        ]
        ratio = np.abs(rec.motors - motors_prev) / engine.period_s / np.asarray(speed)
        worst_speed = max(worst_speed, float(ratio.max()))
        motors_prev = rec.motors
    assert worst_theta[0] <= math.radians(20) + 1e-9
    assert worst_theta[1] <= math.radians(30) + 1e-9
    assert worst_speed <= 1.0 + 1e-6
    assert sum(loop.stats.violations.values()) == 0
    assert max(worst_theta) > math.radians(15.0)  # it really went toward the limit
    engine.shutdown()


def test_a_lost_simulated_link_faults_and_cannot_be_cleared_into_motion() -> None:
    engine = lockstep_engine(small_scenario())
    step(engine, 10)
    answer(engine, engine.submit("state", "enable"))
    engine.plant.link.close()
    step(engine, 2)
    snap = engine.snapshot
    assert snap.record.state is OperatingState.FAULT
    assert "actuator link" in (snap.fault_reason or "")
    with pytest.raises(CommandError) as exc:
        answer(engine, engine.submit("state", "disable"))
    assert exc.value.status == 409 and "cannot be reconnected" in exc.value.reason
    step(engine, 2)
    assert engine.snapshot.record.state is OperatingState.FAULT
    engine.shutdown()


def test_a_move_the_limits_cannot_reach_is_refused_before_anything_moves() -> None:
    wide = lockstep_engine(small_scenario())
    step(wide)
    wide.plan_move(MoveCpRequest(kind="cube", edge_mm=80.0))  # the paper's cube: reachable
    tight = lockstep_engine(small_scenario(limits={"theta_max_deg": 20.0}))
    step(tight)
    before = tight.snapshot.record.motors.copy()
    with pytest.raises(CommandError) as exc:
        tight.plan_move(MoveCpRequest(kind="cube", edge_mm=80.0))
    assert exc.value.status == 422 and "unreachable" in exc.value.reason
    assert "limits in force" in exc.value.reason
    step(tight, 10)
    assert np.array_equal(tight.snapshot.record.motors, before)
    wide.shutdown()
    tight.shutdown()
