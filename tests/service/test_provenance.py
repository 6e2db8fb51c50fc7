"""Provenance: every contiq run summary and every sweep row says which seed, code, scenario
and start time produced it."""

import hashlib
import json
import sqlite3
import subprocess
from collections.abc import Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from exp_helpers import CRASH_GAIN, fake_run, validate, write_files

import service
from service import provenance as prov
from service.config.load import scenario_from_dict
from service.experiments import PointRecord, ResultStore, load_sweep, run_sweep
from service.experiments.execute import Task, evaluate

ROOT = Path(__file__).resolve().parents[2]


def _git_describe() -> str | None:
    if not (ROOT / ".git").exists():
        return None
    out = subprocess.run(
        ["git", "-C", str(ROOT), "describe", "--always", "--dirty"],
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip()


def _sha(data: dict[str, Any]) -> str:
    text = json.dumps(
        scenario_from_dict(data).model_dump(mode="json"), sort_keys=True, separators=(",", ":")
    )
    return hashlib.sha256(text.encode()).hexdigest()


def test_the_run_summary_names_seed_code_scenario_and_start() -> None:
    from service.runner import run_scenario

    data = {"seed": 7, "settle_s": 0.0, "trajectory": {"edge_mm": 2.0}}
    before = datetime.now(UTC)
    summary = run_scenario(scenario_from_dict(data)).summary
    after = datetime.now(UTC)
    p = summary["provenance"]
    assert p["seed"] == 7
    assert p["version"] == {"package": service.__version__, "git": _git_describe()}
    assert p["scenario_sha256"] == _sha(data)
    started = datetime.fromisoformat(p["started_utc"])
    assert started.utcoffset() is not None and started.utcoffset().total_seconds() == 0
    assert before.replace(microsecond=before.microsecond // 1000 * 1000) <= started <= after
    assert started < after - (after - before) / 2  # taken at the start, not at the end
    json.dumps(summary, allow_nan=True)  # still one JSON object (contiq run --json)


def test_the_scenario_hash_is_of_the_validated_scenario() -> None:
    base = {"controller": {"gain_1_s": 8.0}}
    sc = scenario_from_dict(base)
    # An absent field and its default written out are the same experiment...
    default_seed = {**base, "seed": sc.seed}
    assert prov.scenario_sha256(scenario_from_dict(default_seed)) == prov.scenario_sha256(sc)
    # ...a changed value is not.
    other = scenario_from_dict({"controller": {"gain_1_s": 9.0}})
    assert prov.scenario_sha256(other) != prov.scenario_sha256(sc)
    assert prov.scenario_sha256(sc) == _sha(base)


def test_no_git_checkout_gives_no_git_version(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(prov, "_ROOT", tmp_path)
    prov.git_describe.cache_clear()
    try:
        assert prov.git_describe() is None
        assert prov.version_info() == {"package": service.__version__, "git": None}
    finally:
        prov.git_describe.cache_clear()


class Serial:
    """The executor protocol in this process (evaluate is what a worker calls)."""

    def run(self, tasks: Sequence[Task]) -> Iterator[PointRecord]:
        return (evaluate(t) for t in tasks)

    def close(self) -> None: ...


def run_with_own_provenance(sc: Any) -> dict[str, Any]:
    # contiq run's summary carries a provenance of its own; a sweep keeps it out of metrics.
    return {**fake_run(sc), "provenance": {"seed": -1}}


SWEEP = f"""version = 1
name = "prov"
base = "base.toml"
repeats = 2
[parameters]
"controller.gain_1_s" = [4.0, {CRASH_GAIN}]
"""


def test_every_sweep_row_has_its_provenance(tmp_path: Path) -> None:
    sweep = load_sweep(write_files(tmp_path, SWEEP), validate=validate)
    out = tmp_path / "o"
    run_sweep(sweep, out, executor=Serial(), run=run_with_own_provenance, validate=validate)
    with ResultStore(out) as st:
        rows = {r.id: r for r in st.records()}
    assert len(rows) == 4 and sum(not r.ok for r in rows.values()) == 2
    for p in sweep.points:
        r = rows[p.id]
        assert r.provenance is not None, r
        assert r.provenance["seed"] == p.seed
        assert r.provenance["scenario_sha256"] == _sha(p.data)
        assert r.provenance["version"]["package"] == service.__version__
        assert r.provenance["started_utc"][:19] <= r.finished_at[:19]
        assert not any(k.startswith("provenance") for k in r.metrics)
    assert len({r.provenance["seed"] for r in rows.values() if r.provenance}) == 2  # repeats


def test_an_older_results_file_gains_the_column(tmp_path: Path) -> None:
    # The schema before provenance, with one row in it.
    db = sqlite3.connect(tmp_path / "results.sqlite")
    db.executescript(
        "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);"
        "CREATE TABLE points (id TEXT PRIMARY KEY, idx INTEGER NOT NULL, source TEXT NOT NULL,"
        " status TEXT NOT NULL, params TEXT NOT NULL, seed INTEGER NOT NULL,"
        " metrics TEXT NOT NULL, error TEXT, code_version TEXT NOT NULL, wall_s REAL NOT NULL,"
        " finished_at TEXT NOT NULL, scenario TEXT NOT NULL);"
        "INSERT INTO points VALUES ('old', 0, 'sweep', 'ok', '{}', 0, '{}', NULL, '0.1.0',"
        " 1.0, '2026-12-14T00:00:00+00:00', '{}');"
    )
    db.commit()
    db.close()
    new = PointRecord(
        "new", 1, "sweep", "ok", {}, 3, {"m": 1.0}, None, "v", 0.5, "t", {}, {"seed": 3}
    )
    with ResultStore(tmp_path) as st:
        old = st.get("old")
        assert old is not None and old.provenance is None
        st.write(new)
    with ResultStore(tmp_path) as st:
        assert st.get("new") == new
