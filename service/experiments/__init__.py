"""Constraint-tuning experiments: sweeps, search and reports (``contiq sweep|tune|report``).

```python
from service.experiments import load_sweep, run_sweep, run_tune, write_report

sweep = load_sweep("scenarios/sweeps/accel_gain_100g.toml")   # every point validated
run_sweep(sweep, "out/sweeps/accel-gain", workers=2)           # results.sqlite, resumable
write_report("out/sweeps/accel-gain")                          # report.md, plots/, best.toml
```

``run`` (a ``Scenario -> summary dict`` function) and ``validate`` are injectable; by default a
point is validated with ``service.config.scenario.scenario_from_dict`` and run with
``service.runner.run_scenario``. docs/experiments.md has the file format and the CLI.
"""

from service.experiments.execute import (
    DaskExecutor,
    LocalExecutor,
    Progress,
    SweepOutcome,
    Task,
    code_version,
    default_run,
    evaluate,
    flatten_metrics,
    make_executor,
    run_sweep,
)
from service.experiments.report import Configuration, configurations, pareto_front, write_report
from service.experiments.spec import (
    DEFAULT_OBJECTIVES,
    Point,
    Sweep,
    SweepError,
    SweepFile,
    default_validator,
    load_sweep,
    parse_sweep,
)
from service.experiments.store import PointRecord, ResultStore
from service.experiments.tune import TuneOutcome, run_tune

__all__ = [
    "DEFAULT_OBJECTIVES",
    "Configuration",
    "DaskExecutor",
    "LocalExecutor",
    "Point",
    "PointRecord",
    "Progress",
    "ResultStore",
    "Sweep",
    "SweepError",
    "SweepFile",
    "SweepOutcome",
    "Task",
    "TuneOutcome",
    "code_version",
    "configurations",
    "default_run",
    "default_validator",
    "evaluate",
    "flatten_metrics",
    "load_sweep",
    "make_executor",
    "pareto_front",
    "parse_sweep",
    "run_sweep",
    "run_tune",
    "write_report",
]
