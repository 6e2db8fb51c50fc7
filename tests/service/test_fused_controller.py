"""The QP controller's fused step ("fused": one compiled call per cycle) in the servo loop
against the same loop on the reference path (qp.build + the dual backend, the same
method): the same motor commands to 1e-9 and the same statuses, with a gain change in the middle
and rows active for a good part of the run."""

import dataclasses

import numpy as np
import pytest
from ideal_plant import IdealRobot

import kinematics
import trajectories
from service.config import build
from service.control.controllers import QPController
from service.control.loop import LoopParams, ServoLoop

P = kinematics.ManipulatorParams()
D = build.default_parameters()


def _loop(solver: str) -> tuple[ServoLoop, IdealRobot, QPController]:
    robot = IdealRobot(P)
    ctrl = QPController(P, dataclasses.replace(D.qp_law, solver=solver), D.weights)
    loop = ServoLoop(
        P, robot, robot, robot, ctrl, LoopParams(period_s=0.002, feedback="closed"),
        safety=D.safety, estimator=D.estimator, backlash=D.backlash,
    )  # fmt: skip
    return loop, robot, ctrl


def test_the_fused_step_commands_what_the_reference_path_commands() -> None:
    runs = [_loop("fused"), _loop("dual")]
    for loop, _, _ in runs:
        loop.command("enable")
        p0 = loop.model_tip()
        # Beyond the workspace: joint, polygon and stroke rows bind on the way.
        ref = trajectories.line_trajectory(p0, p0 + np.array([150.0, -120.0, 40.0]))
        loop.set_reference(ref)
    start = runs[0][1].motors.copy()
    for t_s, gains in ((0.6, {"damping": 3e-4}), (ref.duration_s + 0.5, {})):
        motors = []
        for loop, robot, ctrl in runs:
            if gains:
                ctrl.set_gains(**gains)
            loop.run_until(t_s)
            motors.append(robot.motors.copy())
        assert np.abs(motors[0] - start).max() > 1.0  # it moved
        np.testing.assert_allclose(motors[0], motors[1], rtol=0, atol=1e-9)
    assert runs[0][0].stats.status_counts["LIMITED"] > 100  # rows were active
    assert runs[0][0].stats.status_counts == runs[1][0].stats.status_counts
    fused = runs[0][2]
    assert fused._fused is not None  # the fused path ran
    assert fused._fused.weights.damping == 3e-4  # and was rebuilt for the new weights


def test_a_new_lead_keeps_the_compiled_step_and_new_weights_rebuild_it() -> None:
    """The adaptive lead changes the law every few frames: that must not rebuild the
    compiled step (its packed constants and its warm start); a new cost weight must."""
    loop, _, ctrl = _loop("fused")
    loop.command("enable")
    p0 = loop.model_tip()
    loop.set_reference(trajectories.line_trajectory(p0, p0 + np.array([20.0, 0.0, 0.0])))
    loop.run_until(0.2)
    fs = ctrl._fused
    assert fs is not None
    weights = ctrl.weights
    ctrl.set_gains(lead_s=0.01, lead2_s2=1e-4)
    assert ctrl.law.lead_s == 0.01 and ctrl.law.lead2_s2 == 1e-4
    assert ctrl.weights is weights
    loop.run_until(0.4)
    assert ctrl._fused is fs
    ctrl.set_gains(damping=2e-4)
    loop.run_until(0.6)
    assert ctrl._fused is not fs and ctrl._fused is not None
    assert ctrl._fused.weights.damping == 2e-4
    with pytest.raises(ValueError, match="lead_s"):
        ctrl.set_gains(lead_s=-1.0)
