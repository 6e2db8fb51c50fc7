"""The controller's elongation compensation assumes the nominal rod mechanics, never the
simulator's true ones: changing the plant's defaults (issue 17's recalibration raised the
rods' true modulus to 55 GPa) must not change what the controller computes."""

import numpy as np

import kinematics
from drivers.sim import ActuationCompensation, PlantParams
from drivers.sim.compensation import NOMINAL_ROD_MECHANICS


def test_the_nominal_compensation_uses_the_nominal_modulus_not_the_plants() -> None:
    params = kinematics.ManipulatorParams()
    assert NOMINAL_ROD_MECHANICS.E_GPa is None  # the nominal 52.5 GPa of ManipulatorParams
    assert PlantParams().E_GPa != params.E_GPa  # the plant's truth differs from it
    default = ActuationCompensation(params).slider_gain
    spelled = ActuationCompensation(
        params, PlantParams(n_sub_arcs=4, anchor_compliance_mm_N=0.025, E_GPa=params.E_GPa)
    ).slider_gain
    np.testing.assert_allclose(default, spelled, rtol=1e-12)
    truth = ActuationCompensation(
        params, PlantParams(n_sub_arcs=4, anchor_compliance_mm_N=0.025)
    ).slider_gain
    assert not np.allclose(default, truth, rtol=1e-6)  # the modulus matters to it
