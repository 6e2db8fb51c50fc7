"""Sweep files: a base scenario, the parameters to vary, and the objectives.

```toml
version = 1
name = "accel-gain-100g"
base = "../scenarios/paper_closed_100g.toml"   # relative to this file
mode = "grid"                # "grid": every combination; "random": `samples` draws
samples = 20                 # random mode: number of points
sample_seed = 0              # random mode: the sampler's seed
repeats = 2                  # run every point with seeds base, base+1 (or: seeds = [0, 7])
set = ["settle_s=0.5"]       # fixed overrides applied to every point (as `--set`)

[parameters]                 # dotted paths, exactly as `--set` takes them
"controller.gain_1_s" = [4.0, 8.0, 16.0]                                  # a list
"limits.accel_max_rad_s2" = { start = 5.0, stop = 80.0, num = 5, log = true }  # a grid
"plant.tip_load_g" = { low = 0.0, high = 150.0 }                          # a range (random, tune)

[objectives]
minimize = ["error_mm.true.mean", "error_mm.true.max", "smoothness.cmd_jerk_rms_mm_s3"]
max_violations = 0           # feasible: at most this many hard-limit violations, no fault
```

Every point is turned into a Scenario (``apply_overrides`` then ``scenario_from_dict``) when the
file is loaded, so an unknown path or an out-of-range value fails before anything runs, with the
point and the field named.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from service.config.load import scenario_from_dict
from service.config.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    read_toml,
    validation_message,
)
from service.experiments import tomlwrite

SWEEP_VERSION = 1
DEFAULT_OBJECTIVES = ("error_mm.true.mean", "error_mm.true.max", "smoothness.cmd_jerk_rms_mm_s3")

Validator = Callable[[dict[str, Any], str], Scenario]


class SweepError(ValueError):
    """A sweep file that cannot be expanded or whose points do not validate."""


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ValuesParam(_Model):
    """An explicit list of values (numbers, strings, booleans, arrays)."""

    values: list[Any] = Field(min_length=1)

    def grid(self) -> list[Any]:
        return list(self.values)


class GridParam(_Model):
    """``num`` evenly spaced values from ``start`` to ``stop`` (both included); ``log``:
    geometrically spaced (both ends > 0); ``integer``: rounded to integers."""

    start: float
    stop: float
    num: int = Field(ge=1, le=10_000)
    log: bool = False
    integer: bool = False

    @model_validator(mode="after")
    def _check(self) -> GridParam:
        for name in ("start", "stop"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v!r}")
            if self.log and v <= 0.0:
                raise ValueError(f"{name} must be > 0 with log = true, got {v!r}")
        return self

    def grid(self) -> list[Any]:
        if self.num == 1:
            raw = np.array([self.start])
        elif self.log:
            raw = np.geomspace(self.start, self.stop, self.num)
        else:
            raw = np.linspace(self.start, self.stop, self.num)
        if self.integer:
            return _unique_ints(raw)
        return [float(x) for x in raw]


def _unique_ints(raw: np.ndarray) -> list[Any]:
    out: list[Any] = []
    for x in raw:
        i = round(float(x))
        if i not in out:
            out.append(i)
    return out


class RangeParam(_Model):
    """A continuous range ``low`` ≤ x ≤ ``high`` (uniform, or log-uniform with ``log``;
    ``integer`` rounds): sampled in random mode, searched by ``contiq tune``."""

    low: float
    high: float
    log: bool = False
    integer: bool = False

    @model_validator(mode="after")
    def _check(self) -> RangeParam:
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            raise ValueError(f"low and high must be finite, got {self.low!r}, {self.high!r}")
        if not self.low < self.high:
            raise ValueError(f"low must be < high, got {self.low!r} >= {self.high!r}")
        if self.log and self.low <= 0.0:
            raise ValueError(f"low must be > 0 with log = true, got {self.low!r}")
        return self

    def sample(self, rng: np.random.Generator) -> Any:
        if self.log:
            x = math.exp(rng.uniform(math.log(self.low), math.log(self.high)))
        else:
            x = float(rng.uniform(self.low, self.high))
        return round(x) if self.integer else x

    def ends(self) -> list[Any]:
        if self.integer:
            return [math.ceil(self.low), math.floor(self.high)]
        return [float(self.low), float(self.high)]


ParamSpec = ValuesParam | GridParam | RangeParam

_SPEC_KEYS = {"values", "start", "stop", "num", "low", "high", "log", "integer"}


class ObjectivesSpec(_Model):
    """``minimize``: flattened metric names (``error_mm.true.mean`` ...); a point is feasible
    when its run ended without a fault and had at most ``max_violations`` hard-limit
    violations."""

    minimize: list[str] = Field(default_factory=lambda: list(DEFAULT_OBJECTIVES), min_length=1)
    max_violations: int = Field(0, ge=0)


class SweepFile(_Model):
    version: int = SWEEP_VERSION
    name: str = Field(min_length=1)
    base: str = Field(min_length=1)
    mode: Literal["grid", "random"] = "grid"
    samples: int | None = Field(None, ge=1, le=1_000_000)
    sample_seed: int = 0
    seeds: list[int] | None = Field(None, min_length=1)
    repeats: int | None = Field(None, ge=1, le=10_000)
    set: list[str] = Field(default_factory=list)
    parameters: dict[str, ParamSpec] = Field(default_factory=dict)
    objectives: ObjectivesSpec = Field(default_factory=ObjectivesSpec)

    @model_validator(mode="after")
    def _check(self) -> SweepFile:
        if self.version != SWEEP_VERSION:
            raise ValueError(f"unsupported sweep version {self.version} (reads {SWEEP_VERSION})")
        if self.seeds is not None and self.repeats is not None:
            raise ValueError("give seeds or repeats, not both")
        if "seed" in self.parameters and (self.seeds is not None or self.repeats is not None):
            raise ValueError("seed is a varied parameter: seeds/repeats cannot be given too")
        if self.mode == "random" and self.samples is None:
            raise ValueError("mode = 'random' needs samples")
        return self


def _flatten_parameters(raw: Any, prefix: str = "") -> dict[str, Any]:
    """``[parameters]`` with quoted dotted keys or nested tables: both give dotted paths."""
    if not isinstance(raw, dict):
        raise SweepError(f"parameters{'.' + prefix if prefix else ''}: expected a table")
    out: dict[str, Any] = {}
    for k, v in raw.items():
        path = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, list):
            out[path] = {"values": v}
        elif isinstance(v, dict) and (set(v) & _SPEC_KEYS or not v):
            out[path] = v
        elif isinstance(v, dict):
            out.update(_flatten_parameters(v, path))
        else:
            out[path] = {"values": [v]}
    return out


@dataclass(frozen=True)
class Point:
    """One run: ``values`` the varied parameters (dotted path → value), ``seed`` the scenario
    seed, ``data`` the resolved raw scenario, ``id`` a content hash of ``data``."""

    index: int
    id: str
    values: dict[str, Any]
    seed: int
    data: dict[str, Any]


def point_id(data: dict[str, Any]) -> str:
    """A stable id for a resolved scenario: the same content gives the same id, so a resumed
    sweep recognises its finished points even if the sweep file was reordered."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def override(path: str, v: Any) -> str:
    """A ``--set`` item for ``path = v``."""
    return f"{path}={tomlwrite.value(v)}"


def default_validator(data: dict[str, Any], source: str) -> Scenario:
    return scenario_from_dict(data, source)


@dataclass(frozen=True)
class Sweep:
    """A loaded sweep: the file's settings, the base scenario data (with the fixed ``set``
    overrides applied) and every point, all validated."""

    path: Path
    spec: SweepFile
    base_path: Path
    base_data: dict[str, Any]
    points: tuple[Point, ...]

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def parameter_names(self) -> list[str]:
        names = list(self.spec.parameters)
        return names

    @property
    def seeds(self) -> list[int]:
        """The seeds every configuration is repeated with (when seed is not itself varied)."""
        if self.spec.seeds is not None:
            return list(self.spec.seeds)
        base_seed = int(self.base_data.get("seed", 0))
        return [base_seed + k for k in range(self.spec.repeats or 1)]

    def make_point(self, index: int, values: dict[str, Any], seed: int | None) -> Point:
        """Resolve one point: base data, then ``values``, then the seed."""
        items = [override(p, v) for p, v in values.items()]
        if seed is not None and "seed" not in values:
            items.append(override("seed", seed))
        data = apply_overrides(self.base_data, items)
        return Point(index, point_id(data), dict(values), int(data.get("seed", 0)), data)

    def meta(self) -> dict[str, Any]:
        """What a results directory records about the sweep that filled it."""
        return {
            "name": self.name,
            "sweep_path": str(self.path),
            "base_path": str(self.base_path),
            "base_data": self.base_data,
            "spec": self.spec.model_dump(mode="json"),
            "parameters": self.parameter_names,
            "objectives": list(self.spec.objectives.minimize),
            "max_violations": self.spec.objectives.max_violations,
        }


def _configurations(spec: SweepFile, search: bool) -> list[dict[str, Any]]:
    names = list(spec.parameters)
    if search:
        # A search draws its own points: one configuration stands for the space here, and
        # the ends of every range are validated separately.
        first = {
            n: (p.ends()[0] if isinstance(p, RangeParam) else p.grid()[0])
            for n, p in spec.parameters.items()
        }
        return [first]
    if spec.mode == "grid":
        for path, p in spec.parameters.items():
            if isinstance(p, RangeParam):
                raise SweepError(
                    f"parameters.{path}: a low/high range needs mode = 'random' "
                    "(or give start/stop/num or a list for a grid; contiq tune takes ranges)"
                )
        grids = [spec.parameters[n].grid() for n in names]  # type: ignore[union-attr]
        return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*grids)]
    rng = np.random.default_rng(spec.sample_seed)
    out = []
    for _ in range(spec.samples or 0):
        conf: dict[str, Any] = {}
        for n in names:
            p = spec.parameters[n]
            if isinstance(p, RangeParam):
                conf[n] = p.sample(rng)
            else:
                choices = p.grid()
                conf[n] = choices[int(rng.integers(len(choices)))]
        out.append(conf)
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def expand(
    path: Path,
    spec: SweepFile,
    base_path: Path,
    base_data: dict[str, Any],
    validate: Validator = default_validator,
    search: bool = False,
) -> Sweep:
    """Every point of ``spec`` resolved and validated; errors name the point and the field.
    ``search``: the space of a search (one point for it, plus the ends of every range)."""
    sweep = Sweep(path, spec, base_path, base_data, ())
    try:
        confs = [{k: _plain(v) for k, v in c.items()} for c in _configurations(spec, search)]
    except SweepError as exc:
        raise SweepError(f"{path}: {exc}") from None
    seeds: list[int | None] = [None] if "seed" in spec.parameters else list(sweep.seeds)
    points: list[Point] = []
    seen: set[str] = set()
    errors: list[str] = []
    for conf in confs:
        for seed in seeds:
            try:
                pt = sweep.make_point(len(points), conf, seed)
            except ScenarioError as exc:
                errors.append(f"point {conf}: {exc}")
                continue
            if pt.id in seen:
                continue
            seen.add(pt.id)
            points.append(pt)
    # The ends of every range (and grid) too, so a search cannot step outside what validates.
    probes: list[tuple[str, Point]] = [(f"point {p.index} {p.values}", p) for p in points]
    first = confs[0] if confs else {}
    for name, p in spec.parameters.items():
        ends = p.ends() if isinstance(p, RangeParam) else []
        for v in ends:
            conf = {**first, name: v}
            try:
                probes.append((f"{name} = {v!r} (range end)", sweep.make_point(-1, conf, None)))
            except ScenarioError as exc:
                errors.append(f"{name} = {v!r}: {exc}")
    reported: set[str] = set()
    for label, pt in probes:
        try:
            validate(pt.data, f"{path.name}: {label}")
        except ScenarioError as exc:
            key = str(exc).split(":", 2)[-1]
            if key not in reported:
                reported.add(key)
                errors.append(str(exc))
        if len(errors) >= 8:
            break
    if errors:
        raise SweepError(f"{path}: invalid sweep:\n  " + "\n  ".join(errors))
    if not points:
        raise SweepError(f"{path}: the sweep has no points")
    return Sweep(path, spec, base_path, base_data, tuple(points))


def parse_sweep(raw: dict[str, Any], path: Path) -> SweepFile:
    data = dict(raw)
    if "parameters" in data:
        data["parameters"] = _flatten_parameters(data["parameters"])
    try:
        return SweepFile.model_validate(data)
    except ValidationError as exc:
        # A parameter is a union of *Param models; pydantic names the member in the path
        # ("GridParam", "function-after[_check(), GridParam]").
        members = [m.__name__ for m in (ValuesParam, GridParam, RangeParam)]
        message = validation_message(
            exc,
            f"{path}: invalid sweep file",
            drop=lambda part: any(name in part for name in members),
        )
        raise SweepError(message) from None


def load_sweep(
    path: str | Path, validate: Validator = default_validator, search: bool = False
) -> Sweep:
    """Read a sweep file and its base scenario, expand and validate every point (``search``:
    for ``contiq tune``, which draws its own points from the space)."""
    p = Path(path)
    raw = read_toml(p, "sweep file", SweepError)
    spec = parse_sweep(raw, p)
    base_path = (p.parent / spec.base).resolve()
    try:
        base_raw = read_toml(base_path, "scenario file", SweepError)
    except SweepError as exc:
        raise SweepError(f"{p}: base: {exc}") from None
    try:
        base_data = apply_overrides(base_raw, spec.set)
    except ScenarioError as exc:
        raise SweepError(f"{p}: set: {exc}") from None
    return expand(p.resolve(), spec, base_path, base_data, validate, search)
