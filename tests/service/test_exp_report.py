"""The sweep report's plots and text, checked through matplotlib's artists on a fake sweep."""

import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from exp_helpers import fake_run, validate, write_files

from service.experiments import ResultStore, load_sweep, run_sweep, write_report
from service.experiments.report import (
    configurations,
    log_parameters,
    parameter_figure,
    pareto_figure,
    pareto_front,
    readable,
)

LOGGRID = """version = 1
name = "loggrid"
base = "base.toml"
repeats = 2
[parameters]
"controller.gain_1_s" = [4.0, 10.0, 40.0]
"limits.accel_max_rad_s2" = { start = 5.0, stop = 80.0, num = 3, log = true }
[objectives]
minimize = ["error_mm.true.mean", "smoothness.cmd_jerk_rms_mm_s3"]
max_violations = 100
"""

UNIT = re.compile(r"\([^()]+\)$")
PARAMS = ["controller.gain_1_s", "limits.accel_max_rad_s2"]


@pytest.fixture(scope="module")
def done(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("rep")
    sweep = load_sweep(write_files(tmp, LOGGRID), validate=validate)
    out = tmp / "o"
    run_sweep(sweep, out, workers=1, run=fake_run, validate=validate)
    write_report(out)
    return out


def _stored(out: Path) -> tuple[dict[str, Any], list[Any]]:
    with ResultStore(out, create=False) as st:
        return st.meta(), st.records()


def test_readable_labels_carry_units() -> None:
    assert readable("error_mm.true.mean") == "mean true tip error (mm)"
    assert readable("smoothness.cmd_jerk_rms_mm_s3").endswith("(mm/s³)")
    # Unknown names: words and the unit their name ends in, not the raw dotted name.
    assert readable("qp.solve_time_us.p99") == "qp solve time p99 (µs)"
    assert readable("plant.tip_load_g") == "plant tip load (g)"


def test_parameter_plot_labels_log_axis_and_colours(done: Path) -> None:
    meta, records = _stored(done)
    logp = log_parameters(meta)
    assert logp == {"limits.accel_max_rad_s2"}
    ids = {r.id for r in records}
    metrics = ["error_mm.true.mean", "violations.total"]
    fig_acc = parameter_figure("limits.accel_max_rad_s2", records, metrics, ids, PARAMS, logp)
    fig_gain = parameter_figure("controller.gain_1_s", records, metrics, ids, PARAMS, logp)
    plots_acc = [a for a in fig_acc.axes if a.get_label() != "<colorbar>"]
    plots_gain = [a for a in fig_gain.axes if a.get_label() != "<colorbar>"]
    # A geometric grid on a log axis; the listed values on a linear one.
    assert all(a.get_xscale() == "log" for a in plots_acc)
    assert all(a.get_xscale() == "linear" for a in plots_gain)
    for plots in (plots_acc, plots_gain):
        labels = [a.get_ylabel().replace("\n", " ") for a in plots] + [plots[-1].get_xlabel()]
        for lab in labels:
            assert UNIT.search(lab) and "." not in lab.split("(")[0], lab
    # Points coloured by the other parameter: the colour array is the gain of each run,
    # and the colour bar names it.
    coll = plots_acc[0].collections[0]
    gains = sorted({float(v) for v in coll.get_array()})
    assert gains == [4.0, 10.0, 40.0]
    bars = [a for a in fig_acc.axes if a.get_label() == "<colorbar>"]
    assert bars and bars[0].get_ylabel() == readable("controller.gain_1_s")


def test_pareto_plot_title_fits_and_points_are_labelled(done: Path) -> None:
    meta, records = _stored(done)
    confs = configurations(records, list(meta["objectives"]), 100)
    a, b = meta["objectives"]
    fig, n_front = pareto_figure(confs, a, b, PARAMS)
    ax = fig.axes[0]
    assert n_front == len(pareto_front(confs, [a, b]))
    # One label per feasible configuration, naming its values.
    texts = [t.get_text() for t in ax.texts]
    assert len(texts) == sum(c.feasible for c in confs) == 9
    assert "gain=4, accel_max=5" in texts
    assert UNIT.search(ax.get_xlabel()) and UNIT.search(ax.get_ylabel())
    # The title is drawn inside the figure, not cut off at its edges.
    fig.canvas.draw()
    title = ax.title.get_window_extent()
    box = fig.bbox
    assert box.x0 <= title.x0 and title.x1 <= box.x1 and title.y1 <= box.y1


def test_report_explains_a_smaller_two_objective_front(tmp_path: Path) -> None:
    # A third objective that rewards high gain: configurations beaten on (error, jerk) stay
    # on the three-objective front, so the 2-D plot shows fewer than the table.
    body = LOGGRID.replace(
        'minimize = ["error_mm.true.mean", "smoothness.cmd_jerk_rms_mm_s3"]',
        'minimize = ["error_mm.true.mean", "smoothness.cmd_jerk_rms_mm_s3", "neg_gain"]',
    )
    sweep = load_sweep(write_files(tmp_path, body), validate=validate)
    out = tmp_path / "o"
    run_sweep(sweep, out, workers=1, run=fake_run_neg_gain, validate=validate)
    text = write_report(out).read_text()
    meta, records = _stored(out)
    confs = configurations(records, list(meta["objectives"]), 100)
    full = len(pareto_front(confs, list(meta["objectives"])))
    two = len(pareto_front(confs, list(meta["objectives"][:2])))
    assert two < full
    assert f"This plot's front has {two} configuration" in text
    assert f"the table's {full}: the table's front is over all 3 objectives" in text


def test_best_toml_says_which_seed_it_runs(done: Path) -> None:
    text = (done / "best.toml").read_text()
    best = tomllib.loads(text)
    assert f"This file runs seed {best['seed']} only" in text
    assert "Over seeds 0, 1 (mean" in text
    report = (done / "report.md").read_text()
    assert f"It runs seed {best['seed']} only" in report and "mean over seeds 0, 1" in report


def fake_run_neg_gain(sc: Any) -> dict[str, Any]:
    out = fake_run(sc)
    out["neg_gain"] = -sc.controller.gain_1_s
    return out
