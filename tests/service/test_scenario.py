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
