"""A short Optuna search with the deterministic run function: constraints, storage, resume."""

from pathlib import Path

import matplotlib
import optuna
import pytest
from exp_helpers import fake_run, validate, write_files

from service.experiments import ResultStore, SweepError, load_sweep, run_tune, write_report
from service.experiments.execute import LocalExecutor
from service.experiments.tune import MIN_TRIALS_FOR_IMPORTANCE, optuna_plots

SPACE = """version = 1
name = "search"
base = "base.toml"
[parameters]
"controller.gain_1_s" = { low = 2.0, high = 60.0, log = true }
"limits.accel_max_rad_s2" = { start = 10.0, stop = 200.0, num = 5 }
"controller.solver" = ["osqp", "daqp"]
[objectives]
minimize = ["error_mm.true.mean", "smoothness.cmd_jerk_rms_mm_s3"]
"""


def test_search_stores_resumes_and_respects_the_constraint(tmp_path: Path) -> None:
    sweep = load_sweep(write_files(tmp_path, SPACE), validate=validate, search=True)
    out = tmp_path / "o"
    with LocalExecutor(1) as ex:
        res = run_tune(
            sweep, out, 10, executor=ex, sampler="random", seed=3, run=fake_run, validate=validate
        )
        assert res.trials == 10 and res.complete == 10
        res = run_tune(
            sweep, out, 14, executor=ex, sampler="tpe", seed=3, run=fake_run, validate=validate
        )
    assert res.trials == 14
    study = optuna.load_study(study_name="search", storage=f"sqlite:///{out / 'optuna.sqlite'}")
    trials = study.get_trials()
    assert len(trials) == 14
    for t in trials:
        g = t.params["controller.gain_1_s"]
        assert 2.0 <= g <= 60.0 and 10.0 <= t.params["limits.accel_max_rad_s2"] <= 200.0
        # fake_run violates a limit above gain 30: the constraint says so.
        assert (t.user_attrs["constraints"][0] > 0) == (g > 30.0)
    front = {t.number for t in res.pareto}
    assert front and all(trials[n].params["controller.gain_1_s"] <= 30.0 for n in front)
    # Every run is in the results store too, with its trial named.
    with ResultStore(out) as st:
        recs = st.records()
    assert {r.source for r in recs} <= {f"trial {t.number}" for t in trials}
    assert len(recs) >= 13  # identical configurations may share a run
    by_id = {r.id: r for r in recs}
    for t in trials:
        (pid,) = t.user_attrs["point_ids"]
        assert by_id[pid].metrics["error_mm.true.mean"] == pytest.approx(t.values[0])
    text = write_report(out).read_text()
    assert "# tune report: search" in text and (out / "best.toml").exists()


def test_an_unknown_objective_is_named(tmp_path: Path) -> None:
    body = SPACE.replace('"smoothness.cmd_jerk_rms_mm_s3"]', '"no.such.metric"]')
    sweep = load_sweep(write_files(tmp_path, body), validate=validate, search=True)
    with LocalExecutor(1) as ex, pytest.raises(SweepError, match=r"no\.such\.metric"):
        run_tune(
            sweep, tmp_path / "o", 2, executor=ex, sampler="random", run=fake_run, validate=validate
        )


ONE_PARAM = """version = 1
name = "one"
base = "base.toml"
[parameters]
"controller.gain_1_s" = { low = 2.0, high = 60.0, log = true }
[objectives]
minimize = ["error_mm.true.mean", "smoothness.cmd_jerk_rms_mm_s3"]
"""


def _tiny_tune(tmp_path: Path, body: str, trials: int) -> Path:
    sweep = load_sweep(write_files(tmp_path, body), validate=validate, search=True)
    out = tmp_path / "o"
    with LocalExecutor(1) as ex:
        run_tune(
            sweep, out, trials, executor=ex, sampler="random", seed=1, run=fake_run,
            validate=validate,
        )  # fmt: skip
    return out


def test_the_study_names_its_objectives_and_the_report_has_optunas_plots(
    tmp_path: Path,
) -> None:
    out = _tiny_tune(tmp_path, SPACE, MIN_TRIALS_FOR_IMPORTANCE)
    study = optuna.load_study(study_name="search", storage=f"sqlite:///{out / 'optuna.sqlite'}")
    assert study.metric_names == ["error_mm.true.mean", "smoothness.cmd_jerk_rms_mm_s3"]
    text = write_report(out).read_text()
    assert "## Optuna's plots" in text and "not drawn" not in text
    for stem in (
        "optuna_history_0",
        "optuna_history_1",
        "optuna_pareto",
        "optuna_importance_0",
        "optuna_importance_1",
    ):
        png = out / "plots" / f"{stem}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", stem
        assert f"(plots/{stem}.png)" in text
    # The history plots say which objective they show (the study's metric names).
    style = dict(matplotlib.rcParams)
    titles = [p.title for p in optuna_plots(out, "search", tmp_path)]
    # Optuna's ggplot style does not leak into the report's other plots.
    assert dict(matplotlib.rcParams) == style
    assert titles[:2] == [
        "optimisation history of error_mm.true.mean",
        "optimisation history of smoothness.cmd_jerk_rms_mm_s3",
    ]


def test_importances_are_skipped_with_a_note_when_not_computable(tmp_path: Path) -> None:
    # One searched parameter: nothing to rank; few trials: too few to rank.
    out = _tiny_tune(tmp_path, ONE_PARAM, 3)
    text = write_report(out).read_text()
    assert "parameter importances: not drawn (needs at least 2 searched parameters" in text
    assert (out / "plots" / "optuna_pareto.png").exists()
    assert not list((out / "plots").glob("optuna_importance_*"))
    few = tmp_path / "few"
    few.mkdir()
    text2 = write_report(_tiny_tune(few, SPACE, 3)).read_text()
    assert f"needs at least {MIN_TRIALS_FOR_IMPORTANCE} complete trials, the study has 3" in text2
