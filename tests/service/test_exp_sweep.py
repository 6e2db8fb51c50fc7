"""Sweeps end to end with a deterministic run function: process pool, Dask, failures,
resume after a kill, the report."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
import tomllib
from pathlib import Path

import pytest
from exp_helpers import CRASH_GAIN, KILL_GAIN, fake_run, validate, write_files

from service.experiments import (
    DaskExecutor,
    LocalExecutor,
    ResultStore,
    SweepError,
    flatten_metrics,
    load_sweep,
    run_sweep,
    write_report,
)

HERE = Path(__file__).parent

GRID = """version = 1
name = "grid"
base = "base.toml"
repeats = 2
[parameters]
"controller.gain_1_s" = [4.0, 10.0, 40.0]
"limits.accel_max_rad_s2" = [20.0, 80.0]
[objectives]
minimize = ["error_mm.true.mean", "smoothness.cmd_jerk_rms_mm_s3"]
"""


def expected(sweep):  # type: ignore[no-untyped-def]
    return {
        p.id: flatten_metrics(fake_run(validate(p.data, "t")))
        for p in sweep.points
        if p.values["controller.gain_1_s"] not in (CRASH_GAIN, KILL_GAIN)
    }


def same_metrics(a: dict, b: dict) -> bool:  # type: ignore[type-arg]
    def eq(x: object, y: object) -> bool:
        return x == y or (isinstance(x, float) and isinstance(y, float) and x != x and y != y)

    return a.keys() == b.keys() and all(eq(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def pool() -> LocalExecutor:
    ex = LocalExecutor(2)
    yield ex  # type: ignore[misc]
    ex.close()


def test_grid_on_the_process_pool_and_on_dask_give_identical_metrics(
    tmp_path: Path, pool: LocalExecutor
) -> None:
    from dask.distributed import Client, LocalCluster

    sweep = load_sweep(write_files(tmp_path, GRID), validate=validate)
    assert len(sweep.points) == 12
    out_a = tmp_path / "local"
    res = run_sweep(sweep, out_a, executor=pool, run=fake_run, validate=validate)
    assert (res.total, res.ran, res.skipped, res.failed) == (12, 12, 0, 0)
    with (
        LocalCluster(
            n_workers=3, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster,
        Client(cluster) as client,
    ):
        out_b = tmp_path / "dask"
        run_sweep(
            sweep, out_b, executor=DaskExecutor(client=client), run=fake_run, validate=validate
        )
    want = expected(sweep)
    with ResultStore(out_a) as a, ResultStore(out_b) as b:
        ra = {r.id: r for r in a.records()}
        rb = {r.id: r for r in b.records()}
        meta = a.meta()
    assert ra.keys() == rb.keys() == want.keys()
    for pid, r in ra.items():
        assert r.ok and rb[pid].ok
        assert same_metrics(r.metrics, want[pid]) and same_metrics(rb[pid].metrics, want[pid])
        assert r.seed == rb[pid].seed
        assert r.params == {
            "controller.gain_1_s": r.scenario["controller"]["gain_1_s"],
            "limits.accel_max_rad_s2": r.scenario["limits"]["accel_max_rad_s2"],
        }
        assert r.code_version and r.wall_s >= 0.0
    assert ra[sweep.points[0].id].metrics["violations.total"] == 0
    assert ra[sweep.points[-1].id].metrics["violations.total"] == 1  # gain 40 > 30
    assert meta["name"] == "grid" and meta["kind"] == "sweep"
    assert meta["parameters"] == ["controller.gain_1_s", "limits.accel_max_rad_s2"]
    # The store is SQLite in WAL mode, one row per point.
    db = sqlite3.connect(out_a / "results.sqlite")
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert db.execute("SELECT COUNT(*), COUNT(DISTINCT id) FROM points").fetchone() == (12, 12)


def test_a_crashing_point_is_recorded_and_the_sweep_goes_on(
    tmp_path: Path, pool: LocalExecutor
) -> None:
    body = GRID.replace("[4.0, 10.0, 40.0]", f"[4.0, {CRASH_GAIN}, {KILL_GAIN}, 10.0]")
    body = body.replace("repeats = 2\n", "")
    sweep = load_sweep(write_files(tmp_path, body), validate=validate)
    res = run_sweep(sweep, tmp_path / "o", executor=pool, run=fake_run, validate=validate)
    assert (res.ran, res.failed) == (8, 4)
    with ResultStore(tmp_path / "o") as st:
        recs = st.records()
    by_gain: dict[float, list] = {}  # type: ignore[type-arg]
    for r in recs:
        by_gain.setdefault(r.params["controller.gain_1_s"], []).append(r)
    assert all(not r.ok and "boom: unlucky gain" in (r.error or "") for r in by_gain[CRASH_GAIN])
    assert all(not r.ok and "worker process died" in (r.error or "") for r in by_gain[KILL_GAIN])
    assert all(r.ok for g in (4.0, 10.0) for r in by_gain[g])
    # A point whose worker died still has its provenance (made in the driving process).
    assert all(
        r.provenance is not None
        and r.provenance["seed"] == r.seed
        and len(r.provenance["scenario_sha256"]) == 64
        for r in recs
    )
    # Failed points are done: a resume skips them unless asked to retry.
    again = run_sweep(
        sweep, tmp_path / "o", executor=pool, resume=True, run=fake_run, validate=validate
    )
    assert (again.ran, again.skipped) == (0, 8)
    retry = run_sweep(
        sweep,
        tmp_path / "o",
        executor=pool,
        resume=True,
        retry_failed=True,
        run=fake_run,
        validate=validate,
    )
    assert (retry.ran, retry.failed) == (4, 4)


def test_an_existing_results_folder_needs_resume(tmp_path: Path, pool: LocalExecutor) -> None:
    sweep = load_sweep(write_files(tmp_path, GRID), validate=validate)
    run_sweep(sweep, tmp_path / "o", executor=pool, run=fake_run, validate=validate)
    with pytest.raises(SweepError, match="--resume"):
        run_sweep(sweep, tmp_path / "o", executor=pool, run=fake_run, validate=validate)
    other = load_sweep(write_files(tmp_path, GRID.replace('"grid"', '"other"')), validate=validate)
    with pytest.raises(SweepError, match="not the sweep 'other'"):
        run_sweep(other, tmp_path / "o", executor=pool, resume=True, run=fake_run)


KILLED = """
import sys
sys.path.insert(0, {here!r})
from exp_helpers import fake_run, validate
from service.experiments import load_sweep, run_sweep
sweep = load_sweep({sweep!r}, validate=validate)
run_sweep(sweep, {out!r}, workers=1, run=fake_run, validate=validate)
"""


@pytest.mark.wallclock  # the sweep is killed while it runs: 3 points in, 9 × 0.15 s to go
def test_resume_after_a_killed_sweep_loses_and_duplicates_nothing(tmp_path: Path) -> None:
    body = GRID.replace("repeats = 2\n", 'repeats = 2\nset = ["settle_s=0.15"]\n')
    sweep_file = write_files(tmp_path, body)
    out = tmp_path / "o"
    code = KILLED.format(here=str(HERE), sweep=str(sweep_file), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], start_new_session=True)
    db = out / "results.sqlite"
    t0 = time.monotonic()
    n = 0
    try:
        while time.monotonic() - t0 < 60:
            if db.exists():
                try:
                    c = sqlite3.connect(db, timeout=5)
                    n = c.execute("SELECT COUNT(*) FROM points").fetchone()[0]
                    c.close()
                except sqlite3.OperationalError:
                    n = 0
                if n >= 3:
                    break
            assert proc.poll() is None, "the sweep ended before it could be killed"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its pool worker, mid-sweep
        proc.wait()
    assert 3 <= n < 12
    with ResultStore(out) as st:
        before = {r.id: r for r in st.records()}
    assert 3 <= len(before) < 12
    sweep = load_sweep(sweep_file, validate=validate)
    res = run_sweep(sweep, out, workers=1, resume=True, run=fake_run, validate=validate)
    assert res.skipped == len(before) and res.ran == 12 - len(before)
    with ResultStore(out) as st:
        after = {r.id: r for r in st.records()}
    assert after.keys() == {p.id for p in sweep.points}
    for pid, r in before.items():
        assert after[pid].finished_at == r.finished_at  # not rerun
    want = expected(sweep)
    assert all(same_metrics(r.metrics, want[pid]) for pid, r in after.items())
    c = sqlite3.connect(db)
    assert c.execute("SELECT COUNT(*) FROM points").fetchone()[0] == 12


def test_report_tables_plots_and_best_scenario(tmp_path: Path, pool: LocalExecutor) -> None:
    body = GRID.replace(
        '"controller.gain_1_s" = [4.0, 10.0, 40.0]',
        f'"controller.gain_1_s" = [4.0, 10.0, 40.0, {CRASH_GAIN}]',
    )
    sweep = load_sweep(write_files(tmp_path, body), validate=validate)
    out = tmp_path / "o"
    run_sweep(sweep, out, executor=pool, run=fake_run, validate=validate)
    report = write_report(out)
    text = report.read_text()
    assert "## Best configuration per objective" in text
    assert "## Failed points" in text and "boom: unlucky gain" in text
    assert text.count("\n| ") >= 16  # every point has a row
    for name in (
        "vs_controller_gain_1_s.png",
        "vs_limits_accel_max_rad_s2.png",
        "pareto_error_mm_true_mean_vs_smoothness_cmd_jerk_rms_mm_s3.png",
    ):
        png = out / "plots" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The best feasible configuration for the mean error, computed by hand from fake_run:
    # gain 40 violates, gain 13 fails; mean over the two seeds, lowest wins.
    want = expected(sweep)
    confs: dict[tuple, list] = {}  # type: ignore[type-arg]
    for p in sweep.points:
        g, a = p.values["controller.gain_1_s"], p.values["limits.accel_max_rad_s2"]
        if g in (40.0, CRASH_GAIN):
            continue
        confs.setdefault((g, a), []).append(want[p.id]["error_mm.true.mean"])
    g, a = min(confs, key=lambda k: sum(confs[k]) / len(confs[k]))
    best = tomllib.loads((out / "best.toml").read_text())
    assert best["controller"]["gain_1_s"] == g and best["limits"]["accel_max_rad_s2"] == a
    assert best["name"] == "grid-best"
    validate(best, "best.toml")
    assert json.dumps(best)  # plain data, ready to run
