"""Test doubles for the experiments: a deterministic run function and a validator.

``fake_run`` is a pure function of the scenario (and of its seed, through a seeded RNG), so a
sweep's stored metrics can be checked against it exactly. Special gains trigger failures:
13 raises, 666 kills the worker process. ``settle_s`` is slept, to make points slow on demand.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from service.config.load import scenario_from_dict
from service.config.scenario import Scenario, format_validation

CRASH_GAIN = 13.0
KILL_GAIN = 666.0


def have_sim() -> bool:
    try:
        import drivers.sim  # noqa: F401
    except ImportError:
        return False
    return True


def validate(data: dict[str, Any], source: str) -> Scenario:
    """The real validator when the simulator is installed; without it, the schema alone (the
    plant and tracker sections are the simulator's to check)."""
    if have_sim():
        return scenario_from_dict(data, source)
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise format_validation(exc, source) from None


def fake_run(sc: Scenario) -> dict[str, Any]:
    gain = sc.controller.gain_1_s
    if gain == CRASH_GAIN:
        raise RuntimeError("boom: unlucky gain")
    if gain == KILL_GAIN:
        os._exit(3)
    if sc.settle_s > 0:
        time.sleep(sc.settle_s)
    accel = sc.limits.accel_max_rad_s2 or 100.0
    noise = float(np.random.default_rng(sc.seed).normal(0.0, 0.01))
    mean = 0.5 + 0.02 * abs(gain - 10.0) + 2.0 / accel + noise
    jerk = 100.0 * gain + 3.0 * accel
    return {
        "name": sc.name,
        "error_mm": {"true": {"mean": mean, "max": 3.0 * mean, "rms": 1.2 * mean}},
        "violations": {"position": 1 if gain > 30.0 else 0, "speed": 0},
        "smoothness": {"cmd_jerk_rms_mm_s3": jerk},
        "state": "ENABLED",
        "faults": [],
        "nan_metric": math.nan,
    }


def write_files(
    tmp: Path, sweep_body: str, base_body: str = 'version = 1\nname = "base"\nsettle_s = 0.0\n'
) -> Path:
    (tmp / "base.toml").write_text(base_body, encoding="utf-8")
    sweep = tmp / "sweep.toml"
    sweep.write_text(sweep_body, encoding="utf-8")
    return sweep


#: A short real run (a 5 mm move to a point, closed loop, 100 g): the base scenario of the
#: sweep tests that run the simulator.
SHORT_POINT_BASE = """version = 1
name = "short"
seed = 0
settle_s = 0.1
[controller]
type = "qp"
loop = "closed"
period_ms = 2.0
[trajectory]
kind = "point"
target_mm = [5.0, 0.0, 195.0]
[plant]
tip_load_g = 100.0
"""
