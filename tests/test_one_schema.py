"""One schema: the scenario's pydantic models (service/config/scenario.py, and the pydantic
parameter models they embed: ManipulatorParams, PlantParams, TrackerParams) are the only
place a default lives. The library's parameter objects that the builder makes from a
scenario state no default for any field the scenario sets; what default they have is an
internal constant of theirs that no scenario section names.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

import pytest
from pydantic import BaseModel

import qp
from drivers.board import BoardLinkParams
from drivers.ndi import NdiTrackerParams
from service.config import build
from service.config.scenario import Scenario
from service.config.serve import ServeSettings
from service.control.calibration import CalibrationParams
from service.control.compensation import BacklashCompensationParams
from service.control.controllers import PaperParams, QPLawParams
from service.control.estimator import EstimatorParams
from service.control.loop import LoopParams
from service.control.safety import SafetyParams

#: Every parameter object the builder fills from a scenario, with the fields that are its
#: own constants (allowed a default: no scenario field sets them).
BUILT_FROM_THE_SCENARIO: dict[type, set[str]] = {
    LoopParams: {"deadlines"},  # set by the builder from the plant (wall clock or not)
    SafetyParams: set(),
    EstimatorParams: {"history_s"},
    BacklashCompensationParams: {"deadband_mm_s", "widths_mm"},  # widths: the calibration's
    QPLawParams: set(),
    PaperParams: set(),
    CalibrationParams: {"amplitude_mm", "speed_mm_s", "moved_mm"},
    qp.Weights: {"chi_rest", "scale", "centering_scale"},  # computed by the builder
    BoardLinkParams: {"hello_interval_s", "reset_on_connect"},
    NdiTrackerParams: {
        "rate_hz",
        "poll_hz",
        "offset_window",
        "reconnect_s",
        "reconnect_max_s",
        "reply_timeout_s",
        "max_stray_jump_mm",
    },
}


def _schema_field_names(model: type[BaseModel], seen: set[type] | None = None) -> set[str]:
    """Every field name of ``model`` and of the models nested in it."""
    seen = set() if seen is None else seen
    if model in seen:
        return set()
    seen.add(model)
    names = set()
    for name, info in model.model_fields.items():
        names.add(name)
        for arg in _types_in(info.annotation):
            if isinstance(arg, type) and issubclass(arg, BaseModel):
                names |= _schema_field_names(arg, seen)
    return names


def _types_in(tp: Any) -> list[Any]:
    out = [tp]
    for a in typing.get_args(tp):
        out += _types_in(a)
    return out


def _defaults(cls: type) -> set[str]:
    return {
        f.name
        for f in dataclasses.fields(cls)
        if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
    }


@pytest.mark.parametrize("cls", list(BUILT_FROM_THE_SCENARIO), ids=lambda c: c.__name__)
def test_no_default_is_stated_twice(cls: type) -> None:
    extra = _defaults(cls) - BUILT_FROM_THE_SCENARIO[cls]
    assert not extra, (
        f"{cls.__name__} states defaults for {sorted(extra)}: they belong in the scenario "
        "schema (service/config/scenario.py) only"
    )


def test_the_internal_constants_are_not_scenario_fields() -> None:
    schema = _schema_field_names(Scenario) | _schema_field_names(ServeSettings)
    for cls, own in BUILT_FROM_THE_SCENARIO.items():
        clash = own & schema
        assert not clash, f"{cls.__name__}.{sorted(clash)} is also a scenario field"


def test_the_builder_fills_every_object_from_the_schema_defaults() -> None:
    """The default objects equal what the schema's defaults say, field by field."""
    d = build.default_parameters()
    sc = Scenario()
    assert d.loop.period_s == sc.controller.period_ms * 1e-3
    assert d.loop.feedback == sc.controller.loop
    assert d.safety.stale_hold_s == sc.safety.stale_hold_ms * 1e-3
    assert d.safety.max_tracking_error_mm == sc.safety.max_tracking_error_mm
    assert d.estimator.cutoff_hz == sc.estimator.cutoff_hz
    assert d.estimator.plant_hz == sc.estimator.plant_hz
    assert d.backlash.rate_mm_s == sc.compensation.rate_mm_s
    assert d.qp_law.gain_1_s == sc.controller.gain_1_s
    assert d.qp_law.solver == sc.controller.solver
    assert d.paper_law.v_lim_mm_s == sc.controller.v_lim_mm_s
    assert d.weights.damping == sc.controller.damping
    assert d.weights.smoothing == sc.controller.smoothing


def test_the_check_itself_sees_a_stated_default() -> None:
    @dataclasses.dataclass(frozen=True)
    class Twice:
        gain_1_s: float = 25.0

    assert _defaults(Twice) == {"gain_1_s"}
    assert "gain_1_s" in _schema_field_names(Scenario)
