"""Scenario files: validation names the field; overrides; examples load."""

from pathlib import Path

import pytest

from service.config.load import load_scenario, scenario_from_dict
from service.config.scenario import ScenarioError, apply_overrides, parse_value

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios").glob("*.toml")))
def test_examples_load(path: Path) -> None:
    sc = load_scenario(path)
    assert sc.version == 1


@pytest.mark.parametrize(
    "data,needle",
    [
        ({"controller": {"gain_1_s": -1.0}}, "controller.gain_1_s"),
        ({"controller": {"loop": "sideways"}}, "controller.loop"),
        ({"controller": {"period_ms": 500.0}}, "controller.period_ms"),
        ({"controller": {"solver": "nope"}}, "controller.solver"),
        ({"controller": {"bogus": 1}}, "controller.bogus"),
        ({"trajectory": {"edge_mm": 0.0}}, "trajectory.edge_mm"),
        ({"trajectory": {"kind": "point"}}, "trajectory.target_mm"),
        ({"manipulator": {"L1_mm": -5.0}}, "manipulator.L1_mm"),
        ({"plant": {"no_such_field": 1.0}}, "plant.no_such_field"),
        ({"tracker": {"latency_s": -1.0}}, "tracker.latency_s"),
        ({"limits": {"theta_max_deg": [90.0, 90.0, 90.0]}}, "limits.theta_max_deg"),
        ({"safety": {"stale_hold_ms": 900.0}}, "stale_hold"),
        ({"faults": [{"t_s": 1.0, "kind": "meteor"}]}, "faults.0.kind"),
        ({"version": 2}, "version"),
        ({"estimator": {"cutoff_hz": float("nan")}}, "estimator.cutoff_hz"),
    ],
)
def test_invalid_fields_are_named(data: dict, needle: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ScenarioError, match=needle.replace(".", r"\.")):
        scenario_from_dict(data)


def test_overrides_use_dotted_paths_and_toml_values() -> None:
    data = apply_overrides({}, ["controller.loop=open", "plant.tip_load_g=100", "seed=3"])
    sc = scenario_from_dict(data)
    assert sc.controller.loop == "open" and sc.plant["tip_load_g"] == 100 and sc.seed == 3
    assert parse_value("[1, 2]") == [1, 2] and parse_value("word") == "word"
    with pytest.raises(ScenarioError, match=r"expected path\.to\.field=value"):
        apply_overrides({}, ["controller.loop"])
    with pytest.raises(ScenarioError, match="not a section"):
        apply_overrides({"seed": 1}, ["seed.x=2"])


def test_malformed_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("controller = [unclosed\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "missing.toml")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScenarioError):
        load_scenario(binary)


def test_every_loader_names_the_field_the_same_way(tmp_path: Path) -> None:
    # One formatter behind the scenario, a builder section, the [serve] table and a sweep file:
    # each bad field is a line "dotted.path: reason (got value)".
    from service.config.serve import serve_config_from_dict
    from service.experiments import SweepError
    from service.experiments.spec import parse_sweep

    with pytest.raises(ScenarioError) as scen:
        scenario_from_dict({"controller": {"gain_1_s": -1.0}}, "s.toml")
    with pytest.raises(ScenarioError) as section:
        scenario_from_dict({"plant": {"no_such_field": 1.0}}, "s.toml")
    with pytest.raises(ScenarioError) as serve:
        serve_config_from_dict({"serve": {"port": -3}}, "c.toml")
    with pytest.raises(SweepError) as sweep:
        parse_sweep(
            {"version": 1, "name": "x", "base": "b.toml", "parameters": {"a.b": {"start": 1}}},
            tmp_path / "w.toml",
        )
    assert str(scen.value).startswith("s.toml: invalid scenario:\n  controller.gain_1_s: ")
    assert str(scen.value).endswith("(got -1.0)")
    assert "\n  plant.no_such_field: " in str(section.value)
    assert str(serve.value).startswith("c.toml: invalid config:\n  serve.port: ")
    assert str(serve.value).endswith("(got -3)")
    text = str(sweep.value)
    assert text.startswith(f"{tmp_path / 'w.toml'}: invalid sweep file:\n  parameters.a.b")
    assert "Param" not in text  # the union member's name pydantic adds is not the user's path


def test_validation_message_prefix_drop_and_top_level() -> None:
    from pydantic import BaseModel, ValidationError, model_validator

    from service.config.scenario import validation_message

    class Inner(BaseModel):
        x_mm: float

    class Doc(BaseModel):
        inner: Inner

        @model_validator(mode="after")
        def _whole(self) -> "Doc":
            raise ValueError("the whole document is wrong")

    with pytest.raises(ValidationError) as bad_field:
        Doc.model_validate({"inner": {"x_mm": "wide"}})
    msg = validation_message(bad_field.value, "f.toml: invalid", prefix="sec")
    assert msg.splitlines()[0] == "f.toml: invalid:"
    assert msg.splitlines()[1].startswith("  sec.inner.x_mm: ")
    assert msg.endswith("(got 'wide')")
    dropped = validation_message(bad_field.value, "h", drop=lambda part: part == "inner")
    assert dropped.splitlines()[1].startswith("  x_mm: ")
    with pytest.raises(ValidationError) as whole:
        Doc.model_validate({"inner": {"x_mm": 1.0}})
    assert validation_message(whole.value, "h") == "h:\n  the whole document is wrong"


@pytest.mark.parametrize(
    ("loader", "what"),
    [("scenario", "scenario file"), ("serve", "config file"), ("sweep", "sweep file")],
)
def test_every_loader_reads_toml_the_same_way(tmp_path: Path, loader: str, what: str) -> None:
    from service.config.serve import load_serve_config
    from service.experiments import SweepError, load_sweep

    load = {"scenario": load_scenario, "serve": load_serve_config, "sweep": load_sweep}[loader]
    missing = tmp_path / "missing.toml"
    with pytest.raises((ScenarioError, SweepError), match=f"{missing}: no such {what}"):
        load(missing)
    bad = tmp_path / "bad.toml"
    bad.write_text("a = [unclosed\n")
    with pytest.raises((ScenarioError, SweepError), match=f"{bad}: not valid TOML: "):
        load(bad)
