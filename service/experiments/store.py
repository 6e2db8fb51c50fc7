"""The results of a sweep or a search: one SQLite file, one row per point, written at once.

Only the process that drives the sweep writes (workers return their results to it), each
point in its own transaction, in WAL mode so a report can read while the sweep runs. A sweep
killed at any moment keeps every point finished before the kill; the point id (a content
hash of the resolved scenario) is the primary key, so resuming never duplicates a point.

Table ``points``: ``id``, ``idx`` (position in the sweep), ``source`` ("sweep" or
"trial N"), ``status`` ("ok" | "failed"), ``params`` (JSON: the varied values), ``seed``,
``metrics`` (JSON: the run's summary flattened to dotted names), ``error``, ``code_version``,
``wall_s`` (s, the run alone), ``finished_at`` (UTC ISO time), ``scenario`` (JSON: the resolved
scenario data), ``provenance`` (JSON: seed, version {package, git}, scenario_sha256 of the
validated scenario, started_utc; null in rows written before it existed). Table ``meta``:
key → JSON value (the sweep's name, parameters, objectives...).
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RESULTS_FILE = "results.sqlite"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS points (
    id TEXT PRIMARY KEY,
    idx INTEGER NOT NULL,
    source TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('ok', 'failed')),
    params TEXT NOT NULL,
    seed INTEGER NOT NULL,
    metrics TEXT NOT NULL,
    error TEXT,
    code_version TEXT NOT NULL,
    wall_s REAL NOT NULL,
    finished_at TEXT NOT NULL,
    scenario TEXT NOT NULL,
    provenance TEXT
);
"""

#: Columns added after the first release: (name, SQL type), added to an older file on open.
_ADDED_COLUMNS = (("provenance", "TEXT"),)
_COLUMNS = (
    "id, idx, source, status, params, seed, metrics, error, code_version, wall_s, "
    "finished_at, scenario, provenance"
)


@dataclass(frozen=True)
class PointRecord:
    """One finished point, as stored."""

    id: str
    index: int
    source: str
    status: str
    params: dict[str, Any]
    seed: int
    metrics: dict[str, Any]
    error: str | None
    code_version: str
    wall_s: float
    finished_at: str
    scenario: dict[str, Any]
    provenance: dict[str, Any] | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _dumps(v: Any) -> str:
    # NaN is a legitimate metric (no samples); JSON has no NaN, so store it as null.
    return json.dumps(_nan_to_none(v), sort_keys=True, allow_nan=False)


def _nan_to_none(v: Any) -> Any:
    if isinstance(v, float) and v != v:
        return None
    if isinstance(v, float) and v in (float("inf"), float("-inf")):
        return None
    if isinstance(v, dict):
        return {k: _nan_to_none(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_nan_to_none(x) for x in v]
    return v


class ResultStore:
    """``with ResultStore(dir) as store: store.write(rec)``; ``store.records()``."""

    def __init__(self, directory: str | Path, create: bool = True) -> None:
        self.directory = Path(directory)
        self.path = self.directory / RESULTS_FILE
        if not create and not self.path.exists():
            raise FileNotFoundError(f"{self.directory}: no {RESULTS_FILE} (not a results folder)")
        self.directory.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, timeout=30.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        # NORMAL keeps every committed point across a killed process (only a power cut can
        # lose the last ones), at a fraction of FULL's fsync cost.
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_SCHEMA)
        # A results folder from an older contiq: give it the new columns (a resumed sweep
        # writes them; its old rows keep NULL).
        have = {row[1] for row in self._db.execute("PRAGMA table_info(points)")}
        for name, sql_type in _ADDED_COLUMNS:
            if name not in have:
                self._db.execute(f"ALTER TABLE points ADD COLUMN {name} {sql_type}")
        self._db.commit()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._db.close()

    def set_meta(self, key: str, value: Any) -> None:
        with self._db:
            self._db.execute(
                "INSERT INTO meta (key, value) VALUES (?, ?) "
                "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                (key, _dumps(value)),
            )

    def meta(self) -> dict[str, Any]:
        rows = self._db.execute("SELECT key, value FROM meta").fetchall()
        return {k: json.loads(v) for k, v in rows}

    def write(self, rec: PointRecord) -> None:
        """Insert or replace one point (a retried failure replaces its failed row)."""
        with self._db:
            self._db.execute(
                f"INSERT INTO points ({_COLUMNS}) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) "
                "ON CONFLICT(id) DO UPDATE SET idx = excluded.idx, source = excluded.source, "
                "status = excluded.status, params = excluded.params, seed = excluded.seed, "
                "metrics = excluded.metrics, error = excluded.error, "
                "code_version = excluded.code_version, wall_s = excluded.wall_s, "
                "finished_at = excluded.finished_at, scenario = excluded.scenario, "
                "provenance = excluded.provenance",
                (
                    rec.id,
                    rec.index,
                    rec.source,
                    rec.status,
                    _dumps(rec.params),
                    rec.seed,
                    _dumps(rec.metrics),
                    rec.error,
                    rec.code_version,
                    float(rec.wall_s),
                    rec.finished_at,
                    _dumps(rec.scenario),
                    None if rec.provenance is None else _dumps(rec.provenance),
                ),
            )

    def statuses(self) -> dict[str, str]:
        """Point id → status of every stored point."""
        return dict(self._db.execute("SELECT id, status FROM points").fetchall())

    def get(self, point_id: str) -> PointRecord | None:
        row = self._db.execute(
            f"SELECT {_COLUMNS} FROM points WHERE id = ?",
            (point_id,),
        ).fetchone()
        return _record(row) if row is not None else None

    def records(self) -> list[PointRecord]:
        return list(self._iter())

    def _iter(self) -> Iterator[PointRecord]:
        cur = self._db.execute(f"SELECT {_COLUMNS} FROM points ORDER BY idx, id")
        for row in cur:
            yield _record(row)


def _none_to_nan(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k: (float("nan") if v is None else v) for k, v in metrics.items()}


def _record(row: tuple[Any, ...]) -> PointRecord:
    return PointRecord(
        id=row[0],
        index=int(row[1]),
        source=row[2],
        status=row[3],
        params=json.loads(row[4]),
        seed=int(row[5]),
        metrics=_none_to_nan(json.loads(row[6])),
        error=row[7],
        code_version=row[8],
        wall_s=float(row[9]),
        finished_at=row[10],
        scenario=json.loads(row[11]),
        provenance=None if row[12] is None else json.loads(row[12]),
    )
