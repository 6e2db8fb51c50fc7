"""Every compiled kernel has one signature, fixed at import: inputs that are read-only,
transposed or writable never trigger a compilation inside a running loop."""

from __future__ import annotations

import numpy as np

import kinematics
import qp
from kinematics import compiled as kc
from qp import compiled as qc
from service.config import build
from service.control import compiled as sc
from service.control.safety import govern, violations

KERNELS = (
    kc.tip_and_jacobian_kernel,
    qc.build_kernel,
    qc.check_kernel,
    sc.step_keeps_rows,
    sc.rows_hold,
)


def _readonly(a: np.ndarray) -> np.ndarray:
    b = np.array(a)
    b.setflags(write=False)
    return b


def test_kernels_compile_once_for_every_array_kind() -> None:
    params = kinematics.ManipulatorParams()
    pos = kinematics.limit_rows(params)
    vel = kinematics.motor_speed_rows(params)
    chi = np.array([0.1, 40.0, 0.2, -0.1, 0.3, 0.05])
    for variant in (np.array, _readonly, lambda a: np.asfortranarray(a)):
        rows = kinematics.LinearRows(
            pos.names, variant(pos.A), variant(pos.lower), variant(pos.upper)
        )
        speed = kinematics.LinearRows(
            vel.names, variant(vel.A), variant(vel.lower), variant(vel.upper)
        )
        c = variant(chi)
        p, J = kinematics.tip_and_position_jacobian_chi(params, c)
        limits = qp.StepLimits(
            position=qp.Rows.of(rows), velocity=qp.Rows.of(speed), accel_max=(1.0,) * 6
        )
        problem = qp.build(
            variant(J.T).T,
            p * 0.0 + 1.0,
            c,
            np.zeros(6),
            0.002,
            limits,
            build.default_parameters().weights,
        )
        res = qp.make_solver("daqp").solve(problem)
        g = govern(c, variant(res.chi_dot), 0.002, rows, speed)
        violations(c, c + g.chi_dot * 0.002, rows)
    for k in KERNELS:
        assert len(k.signatures) == 1, (k.__name__, k.signatures)


def test_the_cycles_kernels_have_their_one_signature_after_a_closed_loop_run() -> None:
    """The estimator's, compensation's, monitors', law's and simulator's kernels (explicit
    signatures: a call that does not match raises instead of compiling) after a closed loop
    on the simulator with frames, identification, the force law and the motor-following
    monitor: still one signature each, so nothing compiled during the run."""
    from drivers.sim import mechanics, transmission
    from drivers.sim import plant as sim_plant
    from service.config.load import load_scenario
    from service.control import kernels

    sc_ = load_scenario("scenarios/paper_closed_100g.toml", [])
    plant = build.open_plant(sc_)
    lp = build.build_loop(sc_, plant, None).loop
    lp.command("enable")
    lp.start_schedule()
    for _ in range(400):
        lp.run_cycle()
        lp.wait_next()
    assert lp.estimator.ident is not None and lp.estimator.ident.updates > 0
    for k in (
        kernels.predicted_identified,
        kernels.smooth_advance,
        kernels.backlash_apply,
        kernels.following_record,
        kernels.step_is_clean,
        kernels.qp_law_xdot,
        kernels.advance_and_map,
        kernels.ekf_predict,
        kernels.ekf_correct,
        mechanics.forward_one,
        mechanics.load_gradient_kernel,
        transmission._step_kernel,
        transmission._settle_kernel,
        sim_plant.static_transforms_kernel,
        sim_plant.transforms_tip_correction,
        sim_plant._rotation_into,
        sim_plant.glide_kernel,
        sim_plant.chain_tip_world,
        sim_plant.slider_loads_kernel,
    ):
        assert len(k.signatures) == 1, (k.__name__, k.signatures)
        assert not k._can_compile, k.__name__  # an explicit signature: never compiles again
