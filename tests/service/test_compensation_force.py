"""The force law of the backlash offset: the flank of the play follows the sign of the
nominal rod force on the slider, not the direction of motion."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from pydantic import ValidationError

from drivers.sim.compensation import ActuationCompensation
from drivers.sim.params import PlantParams
from drivers.sim.plant import Plant, ideal_geometry
from service.config.build import compensation_params, default_parameters
from service.config.scenario import Scenario
from service.control.compensation import (
    BacklashCompensationParams,
    BacklashCompensator,
    ForceFlank,
)

DT = 0.002
# A diagonal stiffness (10 N/mm per slider) makes the expected force obvious: F = -10 x.
DIAG = ((10.0, 0.0, 0.0, 0.0), (0.0, 10.0, 0.0, 0.0), (0.0, 0.0, 10.0, 0.0), (0.0, 0.0, 0.0, 10.0))


def _params(
    law: str = "force", share: float = 1.0, gravity: float = 0.0
) -> BacklashCompensationParams:
    force = ForceFlank(DIAG, (gravity, 0.0, 0.0, 0.0), share) if law == "force" else None
    return BacklashCompensationParams(width_mm=0.4, rate_mm_s=1e3, accel_mm_s2=None, force=force)


def _run(comp: BacklashCompensator, path: list[float]) -> NDArray[np.float64]:
    """Slider 1 (motor 2) along ``path`` (mm); the offset on it after each step (mm)."""
    out = []
    prev = path[0]
    for x in path:
        m = np.zeros(6)
        m[2] = x
        rates = np.zeros(6)
        rates[2] = (x - prev) / DT
        prev = x
        out.append(float(comp.apply(m, rates, DT)[2] - x))
    return np.array(out)


def test_a_reversal_under_preload_keeps_the_flank() -> None:
    # Out to +2 mm and back to +1 mm: the rods pull the slider toward 0 all the way
    # (F = -10 N/mm × x), so the carriage rests on the + side of the motor: +w/2.
    path = list(np.linspace(0.0, 2.0, 200)) + list(np.linspace(2.0, 1.0, 100))
    force = _run(BacklashCompensator(_params("force")), path)
    motion = _run(BacklashCompensator(_params("motion")), path)
    assert force[199] == pytest.approx(0.2) and force[-1] == pytest.approx(0.2)
    assert motion[199] == pytest.approx(0.2) and motion[-1] == pytest.approx(-0.2)


def test_the_play_is_crossed_where_the_force_changes_sign() -> None:
    # F = -10 x: the carriage sits at c - m = clip(x, -w/2, w/2), a ramp through x = 0
    # over the force range S w (here 4 N), the same in both directions of motion.
    x = np.linspace(-1.0, 1.0, 401)
    up = _run(BacklashCompensator(_params("force")), list(x))
    down = _run(BacklashCompensator(_params("force")), list(x[::-1]))[::-1]
    assert np.allclose(up, np.clip(x, -0.2, 0.2), atol=1e-9)
    assert np.allclose(down, up, atol=1e-9)
    # Gravity's 10 N toward + moves the crossing to x = 1 mm.
    shifted = _run(BacklashCompensator(_params("force", gravity=10.0)), list(x + 1.0))
    assert np.allclose(shifted, np.clip(x, -0.2, 0.2), atol=1e-9)


def test_the_friction_share_follows_the_motion() -> None:
    # φ = 0.75: at +1 mm coming back, 0.75 × 0.2 (the force's flank) - 0.25 × 0.2.
    path = list(np.linspace(0.0, 2.0, 200)) + list(np.linspace(2.0, 1.0, 100))
    off = _run(BacklashCompensator(_params("force", share=0.75)), path)
    assert off[199] == pytest.approx(0.2) and off[-1] == pytest.approx(0.1)


def test_the_force_law_is_validated_and_names_its_field() -> None:
    with pytest.raises(ValueError, match=r"force\.stiffness_N_mm"):
        ForceFlank(((1.0, 0.0, 0.0, 0.0),) * 3, (0.0,) * 4, 0.5)
    with pytest.raises(ValueError, match=r"force\.stiffness_N_mm"):
        ForceFlank(tuple((float("nan"),) * 4 for _ in range(4)), (0.0,) * 4, 0.5)
    with pytest.raises(ValueError, match=r"force\.share"):
        _params("force", share=1.5)
    with pytest.raises(ValueError, match=r"force\.gravity_force_N"):
        _params("force", gravity=float("inf"))
    with pytest.raises(ValidationError, match="load_g"):
        Scenario.model_validate({"compensation": {"law": "force", "load_g": -1.0}})
    with pytest.raises(ValidationError, match="law"):
        Scenario.model_validate({"compensation": {"law": "sign"}})


def test_the_scenario_builds_the_nominal_stiffness() -> None:
    sc = Scenario.model_validate({"compensation": {"law": "force", "backlash_mm": 0.2}})
    force = compensation_params(sc).force
    assert force is not None and force.share == sc.compensation.force_share
    S = np.array(force.stiffness_N_mm)
    assert S.shape == (4, 4) and np.allclose(S, S.T, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(S) > 0.0)  # a relaxed arm still resists every slider
    assert Scenario().compensation.law == "force"
    # No offset, nothing to place: the model is not built.
    assert compensation_params(Scenario()).force is None
    motion = Scenario.model_validate({"compensation": {"law": "motion", "backlash_mm": 0.2}})
    assert compensation_params(motion).force is None
    # The announced load adds its weight on the sliders it hangs from (gravity along -y).
    loaded = Scenario.model_validate(
        {"compensation": {"law": "force", "load_g": 100.0, "backlash_mm": 0.2}}
    )
    heavy = compensation_params(loaded).force
    assert heavy is not None
    g0, g100 = np.array(force.gravity_force_N), np.array(heavy.gravity_force_N)
    assert g100[1] - g0[1] > 10.0 and abs(g100[0] - g0[0]) < 1e-6


def test_the_nominal_forces_have_the_plants_sign_at_no_load() -> None:
    nom = default_parameters().manipulator
    comp = ActuationCompensation(nom)
    pp = PlantParams(error_scale=0.0, tip_load_g=0.0)
    geo = ideal_geometry(nom, pp)
    rng = np.random.default_rng(3)
    for _ in range(3):
        m = np.zeros(6)
        m[2:6] = rng.uniform(-3.0, 3.0, 4)
        plant = Plant(nom, pp, geo, m)
        for _ in range(500):
            plant.step(0.002)
        true = np.array(plant._slider_force(plant.transmission.output_list()))
        est = comp.slider_forces_N(m[2:6])
        big = np.abs(true) > 5.0
        assert np.all(np.sign(est[big]) == np.sign(true[big])), (est, true)
        # The nominal rod mechanics are not the plant's (modulus, sub-arcs): within 30 %.
        assert np.allclose(est[big], true[big], rtol=0.3), (est, true)


def test_a_run_with_the_force_law_keeps_every_limit_and_beats_the_motion_law_under_load() -> None:
    from service import runner
    from service.config import load

    # Out along x and part of the way back: the bending sliders reverse while the rods and
    # the 200 g keep their transmissions preloaded (the plant's dead zone does not open).
    line = [[0.0, 0.0, 200.0], [35.0, 0.0, 200.0], [10.0, 0.0, 200.0], [10.0, 25.0, 200.0]]

    def run(law: str) -> dict[str, Any]:
        data = {
            "controller": {"loop": "closed"},
            "plant": {"tip_load_g": 200.0},
            "compensation": {"identify": True, "law": law, "load_g": 200.0},
            "trajectory": {"kind": "waypoints", "waypoints_mm": line, "v_max_mm_s": 10.0},
        }
        summary = runner.run_scenario(load.scenario_from_dict(data, law)).summary
        assert summary["state"] == "ENABLED"
        return summary

    force, motion = run("force"), run("motion")
    assert sum(force["violations"].values()) == 0, force["violations"]
    assert force["smoothness"]["cmd_motor_accel_over_cycles"] == 0
    f, m = force["error_mm"]["true"]["mean"], motion["error_mm"]["true"]["mean"]
    # Measured 0.72 against 1.97 mm: the motion law steps the preloaded transmissions at
    # every reversal and the loop hunts.
    assert f < 0.6 * m, (f, m)
