"""Sweeps of real simulator runs (short moves to a point): the CLI on the process pool and
the same points on a Dask LocalCluster give identical metrics for identical seeds."""

import json
import tomllib
from pathlib import Path

import pytest

pytest.importorskip("drivers.sim")

from exp_helpers import SHORT_POINT_BASE as BASE

from service.cli import main
from service.config.load import load_scenario
from service.experiments import DaskExecutor, ResultStore, load_sweep, run_sweep

SWEEP = """version = 1
name = "real"
base = "base.toml"
[parameters]
"controller.gain_1_s" = [6.0, 12.0]
"""

# Deterministic outputs of a run (timing, overruns and speed depend on the machine).
STABLE = ("error_mm.", "violations.", "smoothness.", "qp.status_counts.", "state", "cycles")


def stable(metrics: dict) -> dict:  # type: ignore[type-arg]
    return {k: v for k, v in metrics.items() if k.startswith(STABLE)}


def test_real_sweep_cli_and_dask_agree(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dask.distributed import Client, LocalCluster

    (tmp_path / "base.toml").write_text(BASE)
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(SWEEP)
    out_local = tmp_path / "local"
    assert main(["sweep", str(sweep_file), "--out", str(out_local), "--workers", "1"]) == 0
    assert "report:" in capsys.readouterr().out
    sweep = load_sweep(sweep_file)
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster,
        Client(cluster) as client,
    ):
        run_sweep(sweep, tmp_path / "dask", executor=DaskExecutor(client=client))
    with ResultStore(out_local) as a, ResultStore(tmp_path / "dask") as b:
        ra = {r.id: r for r in a.records()}
        rb = {r.id: r for r in b.records()}
    assert ra.keys() == rb.keys() == {p.id for p in sweep.points}
    for pid in ra:
        assert ra[pid].ok and rb[pid].ok, (ra[pid].error, rb[pid].error)
        sa, sb = stable(ra[pid].metrics), stable(rb[pid].metrics)
        assert sa == sb and "error_mm.true.mean" in sa and sa["cycles"] > 0
        assert sa["smoothness.cmd_jerk_rms_mm_s3"] > 0.0
    # The two gains really differ in outcome, so the comparison above means something.
    means = {
        ra[p.id].params["controller.gain_1_s"]: ra[p.id].metrics["error_mm.true.mean"]
        for p in sweep.points
    }
    assert means[6.0] != means[12.0]
    assert main(["report", str(out_local)]) == 0
    best = out_local / "best.toml"
    sc = load_scenario(best)
    assert sc.controller.gain_1_s in (6.0, 12.0)
    assert json.dumps(tomllib.loads(best.read_text()))
    # Without --resume an existing folder is refused with a clear message.
    assert main(["sweep", str(sweep_file), "--out", str(out_local)]) == 2
    assert "--resume" in capsys.readouterr().err
