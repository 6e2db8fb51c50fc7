"""The service's settings: the [serve] table, the token's sources, clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.config.scenario import ScenarioError
from service.config.serve import ServeSettings, load_serve_config, resolve_token


@pytest.mark.parametrize(
    "override, field",
    [
        ("serve.port=70000", "serve.port"),
        ("serve.workspace_radius_mm=-1", "serve.workspace_radius_mm"),
        ("serve.unknown=1", "serve.unknown"),
        ("serve.plant='hardware'", "serve.plant"),
    ],
)
def test_bad_serve_fields_are_named(override: str, field: str) -> None:
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        load_serve_config(None, [override])


def test_serve_table_in_a_file(tmp_path: Path) -> None:
    cfg = tmp_path / "serve.toml"
    cfg.write_text('[serve]\nport = "x"\n', encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"serve\.port"):
        load_serve_config(cfg)
    with pytest.raises(ScenarioError, match="no such config file"):
        load_serve_config(tmp_path / "missing.toml")


def test_defaults_bind_loopback() -> None:
    s = ServeSettings()
    assert s.host == "127.0.0.1" and not s.read_open


def test_token_sources() -> None:
    env_token = "e" * 20
    cfg_token = "c" * 20
    assert resolve_token(ServeSettings(token=cfg_token), {"CONTIQ_TOKEN": env_token}) == (
        env_token,
        "environment",
    )
    assert resolve_token(ServeSettings(token=cfg_token), {}) == (cfg_token, "config")
    generated, source = resolve_token(ServeSettings(), {})
    assert source == "generated" and len(generated) >= 16
    assert resolve_token(ServeSettings(), {})[0] != generated
    with pytest.raises(ValueError, match="16"):
        resolve_token(ServeSettings(), {"CONTIQ_TOKEN": "weak"})


def test_the_token_is_refused_on_the_command_line_and_never_echoed(tmp_path: Path) -> None:
    secret = "s3cret-token-on-the-command-line"
    with pytest.raises(ScenarioError, match="not accepted on the command line") as exc:
        load_serve_config(None, [f"serve.token='{secret}'"])
    assert secret not in str(exc.value)
    # A token too short, from the config or the environment: named, never printed.
    cfg = tmp_path / "weak.toml"
    cfg.write_text('[serve]\ntoken = "weak-secret"\n', encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"serve\.token") as exc:
        load_serve_config(cfg)
    assert "weak-secret" not in str(exc.value)
    with pytest.raises(ScenarioError, match="CONTIQ_TOKEN") as exc:
        resolve_token(ServeSettings(), {"CONTIQ_TOKEN": "weak secret"})
    assert "weak secret" not in str(exc.value)


def test_the_service_config_does_not_plan_the_scenario_trajectory() -> None:
    """contiq run refuses a cube its limits cannot reach; the service, which plans each
    move as it comes against the limits in force, accepts the same limits."""
    from service.config.load import scenario_from_dict

    with pytest.raises(ScenarioError, match="out of reach"):
        scenario_from_dict({"limits": {"theta_max_deg": 20.0}})
    sc, _ = load_serve_config(None, ["limits.theta_max_deg=20.0"])
    assert sc.limits.theta_max_deg == 20.0
