"""``contiq tune``: Optuna multi-objective search over a sweep file's parameter space.

Every objective of the sweep file is minimised (by default the mean and max true tip error,
mm, and the commanded tip jerk RMS, mm/s³), subject to feasibility: no fault and at most
``max_violations`` hard-limit violations, given to the sampler as Optuna constraints (a
trial's constraint values are ``violations − max_violations`` and the number of faulted runs;
feasible when both ≤ 0). A trial runs the configuration once per seed of the sweep
(``seeds``/``repeats``); its objective is the mean over seeds, or the max for a metric whose
name ends in ``.max``.

Trials live in Optuna's RDB storage (``optuna.sqlite`` in the output folder), and every run is
also written to ``results.sqlite`` like a sweep point, so ``contiq report`` works on a search,
a killed search resumes where it stopped (trials left running are marked failed and the
search goes on to ``trials`` finished ones), and a configuration already run is not run again.

Parameter space: a list is categorical, a grid ``start/stop/num`` is searched continuously
between its ends, a range ``low/high`` as given (``log`` and ``integer`` honoured).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from service.config.scenario import ScenarioError
from service.experiments.execute import (
    Executor,
    LocalExecutor,
    Progress,
    RunFn,
    Task,
    default_run,
    open_results,
)
from service.experiments.spec import (
    GridParam,
    ParamSpec,
    Point,
    RangeParam,
    Sweep,
    SweepError,
    Validator,
    default_validator,
)
from service.experiments.store import PointRecord

OPTUNA_FILE = "optuna.sqlite"
SAMPLERS = ("tpe", "nsga2", "random")


def make_sampler(name: str, seed: int | None) -> Any:
    """Optuna's samplers read the constraints each trial sets (``Trial.set_constraint``)."""
    import optuna

    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed)
    if name == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise ValueError(f"sampler must be one of {SAMPLERS}, got {name!r}")


def suggest(trial: Any, name: str, spec: ParamSpec) -> Any:
    """One parameter value from the trial, by the kind of its spec."""
    if isinstance(spec, RangeParam):
        if spec.integer:
            lo, hi = spec.ends()
            return trial.suggest_int(name, lo, hi, log=spec.log)
        return trial.suggest_float(name, spec.low, spec.high, log=spec.log)
    if isinstance(spec, GridParam) and spec.num > 1 and spec.start != spec.stop:
        lo, hi = min(spec.start, spec.stop), max(spec.start, spec.stop)
        if spec.integer:
            return trial.suggest_int(name, math.ceil(lo), math.floor(hi), log=spec.log)
        return trial.suggest_float(name, lo, hi, log=spec.log)
    choices = spec.grid()
    if len(choices) == 1:
        return choices[0]
    # Optuna's categorical choices must be scalars: arrays travel as their JSON text.
    encoded = [json.dumps(c) if isinstance(c, (list, dict)) else c for c in choices]
    picked = trial.suggest_categorical(name, encoded)
    return choices[encoded.index(picked)]


def aggregate(name: str, values: list[float]) -> float:
    """Over the seeds of a configuration: the max for a ``.max`` metric, else the mean."""
    return max(values) if name.endswith(".max") else sum(values) / len(values)


def _metric(rec: PointRecord, name: str) -> float:
    if name not in rec.metrics:
        known = ", ".join(sorted(k for k, v in rec.metrics.items() if isinstance(v, (int, float))))
        raise SweepError(f"objective {name!r} is not a metric of the runs (metrics: {known})")
    v = rec.metrics[name]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SweepError(f"objective {name!r} is not numeric (got {v!r})")
    return float(v)


@dataclass(frozen=True)
class TrialOutcome:
    number: int
    params: dict[str, Any]
    values: list[float] | None
    feasible: bool
    error: str | None = None


@dataclass
class TuneOutcome:
    out_dir: Path
    trials: int
    complete: int
    failed: int
    pareto: list[TrialOutcome] = field(default_factory=list)


def _evaluate_trial(
    sweep: Sweep, recs: list[PointRecord]
) -> tuple[list[float] | None, list[float], str | None]:
    objectives = sweep.spec.objectives.minimize
    bad = [r for r in recs if not r.ok]
    if bad:
        return None, [1.0, 1.0], bad[0].error
    values = [aggregate(o, [_metric(r, o) for r in recs]) for o in objectives]
    if any(not math.isfinite(v) for v in values):
        return (
            None,
            [1.0, 1.0],
            f"non-finite objective {dict(zip(objectives, values, strict=True))}",
        )
    viol = sum(int(r.metrics.get("violations.total", 0) or 0) for r in recs)
    faulted = sum(1 for r in recs if r.metrics.get("state") == "FAULT")
    return values, [float(viol - sweep.spec.objectives.max_violations), float(faulted)], None


def run_tune(
    sweep: Sweep,
    out_dir: str | Path,
    trials: int,
    *,
    executor: Executor | None = None,
    workers: int = 1,
    sampler: str = "tpe",
    seed: int | None = None,
    run: RunFn = default_run,
    validate: Validator = default_validator,
    progress: IO[str] | None = None,
) -> TuneOutcome:
    """Search until the study holds ``trials`` finished trials, ``workers`` trials at a time."""
    import optuna
    from optuna.trial import TrialState

    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if not sweep.spec.parameters:
        raise SweepError(f"{sweep.path}: no parameters to search")
    out = Path(out_dir)
    store = open_results(out, sweep, "tune", resume=True)
    objectives = sweep.spec.objectives.minimize
    study = optuna.create_study(
        study_name=sweep.name,
        storage=f"sqlite:///{out / OPTUNA_FILE}",
        directions=["minimize"] * len(objectives),
        sampler=make_sampler(sampler, seed),
        load_if_exists=True,
    )
    if study.user_attrs.get("objectives", objectives) != objectives:
        store.close()
        raise SweepError(
            f"{out}: the study minimises {study.user_attrs['objectives']}, "
            f"the sweep file {objectives}: use another --out"
        )
    study.set_user_attr("objectives", objectives)
    _name_metrics(study, objectives)
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.WAITING)):
        study.tell(t.number, state=TrialState.FAIL)  # left running by a killed search
    finished_states = (TrialState.COMPLETE, TrialState.FAIL, TrialState.PRUNED)

    def n_finished() -> int:
        return len(study.get_trials(deepcopy=False, states=finished_states))

    seeds: list[int | None] = [None] if "seed" in sweep.spec.parameters else list(sweep.seeds)
    bar = Progress(trials, min(n_finished(), trials), progress)
    ex = executor if executor is not None else LocalExecutor(workers)
    per_batch = workers if executor is None else max(1, workers)
    try:
        while (done := n_finished()) < trials:
            batch = [study.ask() for _ in range(min(per_batch, trials - done))]
            plan: dict[int, list[Point]] = {}
            errors: dict[int, str] = {}
            for trial in batch:
                values = {n: suggest(trial, n, s) for n, s in sweep.spec.parameters.items()}
                try:
                    plan[trial.number] = [
                        sweep.make_point(trial.number * len(seeds) + k, values, s)
                        for k, s in enumerate(seeds)
                    ]
                except ScenarioError as exc:
                    errors[trial.number] = str(exc)
            results: dict[str, PointRecord] = {}
            tasks: dict[str, Task] = {}
            for number, pts in plan.items():
                for p in pts:
                    cached = store.get(p.id)
                    if cached is not None and cached.ok:
                        results[p.id] = cached
                    elif p.id not in tasks:
                        tasks[p.id] = Task(p, f"trial {number}", run, validate)
            for rec in ex.run(list(tasks.values())):
                store.write(rec)
                results[rec.id] = rec
            for trial in batch:
                if trial.number in errors:
                    trial.set_user_attr("error", errors[trial.number])
                    study.tell(trial, state=TrialState.FAIL)
                    bar.advance(False)
                    continue
                recs = [results[p.id] for p in plan[trial.number]]
                try:
                    vals, cons, err = _evaluate_trial(sweep, recs)
                except SweepError:
                    study.tell(trial, state=TrialState.FAIL)
                    raise
                trial.set_user_attr("constraints", cons)
                trial.set_constraint("violations", cons[0])
                trial.set_constraint("faults", cons[1])
                trial.set_user_attr("point_ids", [r.id for r in recs])
                if vals is None:
                    trial.set_user_attr("error", err or "failed")
                    study.tell(trial, state=TrialState.FAIL)
                else:
                    study.tell(trial, vals)
                bar.advance(vals is not None)
    finally:
        if executor is None:
            ex.close()
        store.close()
    return _outcome(study, out, trials)


def _name_metrics(study: Any, objectives: list[str]) -> None:
    """The objectives' names in the study itself, so Optuna's own tools (the dashboard, its
    plots, ``trials_dataframe``) say ``error_mm.true.mean`` rather than ``values_0``."""
    import warnings

    import optuna

    with warnings.catch_warnings():
        # set_metric_names is marked experimental; the name is all we use of it.
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study.set_metric_names(list(objectives))


# Importances from fewer complete trials than this are noise, not a ranking.
MIN_TRIALS_FOR_IMPORTANCE = 8


def _objective(i: int) -> Callable[[Any], float]:
    """Optuna's plots of one objective of a multi-objective study take it as a target."""

    def target(trial: Any) -> float:
        return float(trial.values[i])

    return target


@dataclass(frozen=True)
class OptunaPlot:
    """One of Optuna's plots for the tune report: its file, or why it was not drawn."""

    title: str
    path: Path | None
    note: str = ""


def optuna_plots(out_dir: Path, study_name: str, plots_dir: Path) -> list[OptunaPlot]:
    """Optuna's optimisation history (one per objective), Pareto front (two or three
    objectives, infeasible trials marked) and parameter importances (one per objective; at
    least two varied parameters and ``MIN_TRIALS_FOR_IMPORTANCE`` complete trials), drawn
    with ``optuna.visualization.matplotlib`` from the study in ``out_dir``."""
    import warnings

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.trial import TrialState

    storage = f"sqlite:///{out_dir / OPTUNA_FILE}"
    study = optuna.load_study(study_name=study_name, storage=storage)
    names = list(study.metric_names or study.user_attrs.get("objectives") or [])
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    varied = sorted({k for t in complete for k in t.distributions})
    out: list[OptunaPlot] = []

    def save(ax: Any, stem: str, title: str) -> None:
        fig = ax.figure
        fig.tight_layout()
        path = plots_dir / f"{stem}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        out.append(OptunaPlot(title, path))

    if not complete:
        return [OptunaPlot("Optuna plots", None, "no complete trial: nothing to plot")]
    # Optuna's matplotlib plots switch the global style to ggplot: rc_context puts it back,
    # so the report's own plots (and a caller's) keep theirs.
    with warnings.catch_warnings(), matplotlib.rc_context():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        # PED-ANOVA ranks what drives a *low* target: every objective here is minimised.
        warnings.filterwarnings("ignore", message="PedAnovaImportanceEvaluator computes")
        vis = optuna.visualization.matplotlib
        for i, name in enumerate(names):
            ax = vis.plot_optimization_history(study, target=_objective(i), target_name=name)
            save(ax, f"optuna_history_{i}", f"optimisation history of {name}")
        if len(names) in (2, 3):
            # Optuna reads the constraints run_tune set on each trial and greys the infeasible.
            ax = vis.plot_pareto_front(study, target_names=names)
            save(ax, "optuna_pareto", "Pareto front (Optuna; infeasible trials marked)")
        else:
            out.append(
                OptunaPlot(
                    "Pareto front", None, f"Optuna plots 2 or 3 objectives, not {len(names)}"
                )
            )
        if len(varied) < 2:
            out.append(
                OptunaPlot(
                    "parameter importances",
                    None,
                    f"needs at least 2 searched parameters, the study has {len(varied)}",
                )
            )
        elif len(complete) < MIN_TRIALS_FOR_IMPORTANCE:
            out.append(
                OptunaPlot(
                    "parameter importances",
                    None,
                    f"needs at least {MIN_TRIALS_FOR_IMPORTANCE} complete trials, "
                    f"the study has {len(complete)}",
                )
            )
        else:
            for i, name in enumerate(names):
                ax = vis.plot_param_importances(study, target=_objective(i), target_name=name)
                save(ax, f"optuna_importance_{i}", f"parameter importances for {name}")
    return out


def _outcome(study: Any, out: Path, trials: int) -> TuneOutcome:
    from optuna.trial import TrialState

    all_trials = study.get_trials(deepcopy=False)
    complete = [t for t in all_trials if t.state == TrialState.COMPLETE]
    failed = [t for t in all_trials if t.state == TrialState.FAIL]
    pareto = [
        TrialOutcome(t.number, dict(t.params), list(t.values), True)
        for t in (study.best_trials if complete else [])
    ]
    return TuneOutcome(out, len(all_trials), len(complete), len(failed), pareto)
