"""``contiq sweep --dask local`` (a LocalCluster of --workers processes) and ``--dask ADDRESS``
(a running cluster, on loopback here), with short real simulator runs."""

import os
from pathlib import Path

import pytest

pytest.importorskip("drivers.sim")

from exp_helpers import SHORT_POINT_BASE as BASE

from service.cli import _executor, _resume_command, build_parser, main
from service.experiments import DaskExecutor, ResultStore, load_sweep

SWEEP = """version = 1
name = "tiny"
base = "base.toml"
[parameters]
"controller.gain_1_s" = [6.0, 12.0]
"""


def _files(tmp_path: Path) -> Path:
    (tmp_path / "base.toml").write_text(BASE)
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(SWEEP)
    return sweep


def _stored(out: Path) -> dict[str, object]:
    with ResultStore(out) as st:
        return {r.id: r for r in st.records()}


def test_dask_local_starts_a_cluster_of_workers_processes(tmp_path: Path) -> None:
    sweep = _files(tmp_path)
    args = build_parser().parse_args(["sweep", str(sweep), "--dask", "local", "--workers", "2"])
    ex = _executor(args)
    try:
        assert isinstance(ex, DaskExecutor)
        assert len(ex.client.scheduler_info()["workers"]) == 2
        # Worker processes, not threads of this one: a run is CPU-bound under the GIL.
        pids = set(ex.client.run(os.getpid).values())
        assert len(pids) == 2 and os.getpid() not in pids
    finally:
        ex.close()
    assert ex.cluster.status.name == "closed"
    resume = _resume_command(args, tmp_path / "o")
    assert "--dask local --workers 2" in resume


def test_sweep_dask_local_runs_every_point(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sweep = _files(tmp_path)
    out = tmp_path / "o"
    argv = ["sweep", str(sweep), "--out", str(out), "--dask", "local", "--workers", "2"]
    assert main(argv) == 0
    assert "report:" in capsys.readouterr().out
    recs = _stored(out)
    assert recs.keys() == {p.id for p in load_sweep(sweep).points}
    assert all(r.ok and r.metrics["cycles"] > 0 for r in recs.values())  # type: ignore[attr-defined]


@pytest.mark.parametrize("how", [["--dask"], ["--executor", "dask", "--scheduler"]])
def test_sweep_on_a_running_cluster_by_address(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], how: list[str]
) -> None:
    # --dask ADDRESS, and the older --executor dask --scheduler ADDRESS it does not replace.
    from dask.distributed import LocalCluster

    sweep = _files(tmp_path)
    out = tmp_path / "o"
    with LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=False,
        host="127.0.0.1",
        protocol="tcp://",
        scheduler_port=0,
        dashboard_address=None,
    ) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        argv = ["sweep", str(sweep), "--out", str(out), *how, addr, "--workers", "3"]
        assert main(argv) == 0
        # The points ran on this cluster's scheduler, not on a local pool.
        assert "evaluate" in cluster.scheduler.task_prefixes
    err = capsys.readouterr().err
    assert "--workers 3 ignored" in err
    recs = _stored(out)
    assert len(recs) == 2 and all(r.ok for r in recs.values())  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--dask", "local", "--executor", "dask", "--scheduler", "tcp://x:1"], "give one"),
        (["--dask", "somewhere"], "'local' or a scheduler address"),
    ],
)
def test_bad_dask_options_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    sweep = _files(tmp_path)
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "o"), *extra]) == 2
    assert message in capsys.readouterr().err
