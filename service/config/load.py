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


#: Scenario fields that name a file to read: a relative path in the file is relative to the
#: scenario file's folder (where its author put it), not to wherever contiq was started.
FILE_FIELDS = (("hardware", "rom"), ("trajectory", "file"))
#: Overrides of these sections do not change what the run is (where its telemetry goes).
_NAME_NEUTRAL = ("telemetry.",)


def resolve_files(data: dict[str, Any], base: Path) -> dict[str, Any]:
    """``data`` with the relative file paths of FILE_FIELDS made relative to ``base``."""
    out = dict(data)
    for section, key in FILE_FIELDS:
        table = out.get(section)
        if isinstance(table, dict) and isinstance(table.get(key), str):
            value = Path(table[key]).expanduser()
            if not value.is_absolute():
                out[section] = {**table, key: str(base / value)}
    return out


def load_scenario(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Read, override and validate a scenario file. File paths in the file are relative to
    its folder; paths given as overrides (typed in a shell) to the working directory. A run
    changed by overrides says so in its name (``name [a.b=v, ...]``) unless one sets it."""
    p = Path(path)
    data = resolve_files(read_toml(p, "scenario file"), p.resolve().parent)
    items = list(overrides or [])
    changed = [o.strip() for o in items if not o.strip().startswith(_NAME_NEUTRAL)]
    if changed and not any(o.partition("=")[0].strip() == "name" for o in changed):
        data["name"] = f"{data.get('name', 'scenario')} [{', '.join(changed)}]"
    return scenario_from_dict(apply_overrides(data, items), str(p))
