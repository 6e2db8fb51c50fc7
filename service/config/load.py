"""Loading a scenario: read the TOML, apply ``--set`` overrides, validate the schema and
then every section the builder turns into parameter objects, so that a bad value fails at
load time with its dotted path (before anything is built or moved)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import ValidationError

from service.config.build import check_sections
from service.config.scenario import Scenario, apply_overrides, format_validation, read_toml


def scenario_from_dict(
    data: dict[str, Any], source: str = "scenario", *, plan: bool = True
) -> Scenario:
    """Validate raw data; errors name every bad field with its dotted path. ``plan``:
    also plan the scenario's trajectory and faults (False for the service's config)."""
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise format_validation(exc, source) from None
    # Validate the sections owned by other packages now, so a bad field fails before a run.
    check_sections(sc, source, plan=plan)
    return sc


def load_scenario(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Read, override and validate a scenario file."""
    p = Path(path)
    data = read_toml(p, "scenario file")
    return scenario_from_dict(apply_overrides(data, overrides or []), str(p))
