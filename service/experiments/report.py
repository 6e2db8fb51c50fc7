"""``contiq report DIR``: a markdown summary, PNG plots and the best configuration.

Points that differ only by their seed form one *configuration*; a configuration's objective is
the mean over its seeds (the max for a ``.max`` metric). A configuration is *feasible* when
every one of its runs finished, none faulted, and their hard-limit violations add up to at
most ``max_violations``. The report gives the best feasible configuration per objective, the
Pareto front (feasible configurations no other feasible one beats on every objective), a table
of every point and the failures with their errors, plots of each metric against each varied
parameter (``plots/vs_<parameter>.png``) and of the first objective against each other one
(``plots/pareto_<a>_vs_<b>.png``), and writes the best configuration for the first objective as
a ready-to-run scenario, ``best.toml`` (``contiq run DIR/best.toml``).
"""

from __future__ import annotations

import json
import math
import re
import textwrap
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.experiments import tomlwrite
from service.experiments.spec import DEFAULT_OBJECTIVES
from service.experiments.store import PointRecord, ResultStore
from service.experiments.tune import OPTUNA_FILE, aggregate, optuna_plots

REPORT_FILE = "report.md"
BEST_FILE = "best.toml"


@dataclass(frozen=True)
class Configuration:
    """The points of one set of varied values (all seeds)."""

    params: dict[str, Any]
    records: tuple[PointRecord, ...]
    values: dict[str, float]  # objective → aggregated value (NaN if not computable)
    violations: int
    faulted: int
    failed: int
    feasible: bool

    @property
    def ids(self) -> list[str]:
        return [r.id for r in self.records]


def _num(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return float("nan")
    return float(v)


def configurations(
    records: list[PointRecord], objectives: list[str], max_violations: int
) -> list[Configuration]:
    groups: dict[str, list[PointRecord]] = {}
    for r in records:
        groups.setdefault(json.dumps(r.params, sort_keys=True), []).append(r)
    out = []
    for recs in groups.values():
        ok = [r for r in recs if r.ok]
        failed = len(recs) - len(ok)
        values = {}
        for o in objectives:
            xs = [_num(r.metrics.get(o)) for r in ok]
            values[o] = aggregate(o, xs) if xs and all(math.isfinite(x) for x in xs) else math.nan
        viol = sum(int(_num(r.metrics.get("violations.total", 0)) or 0) for r in ok)
        faulted = sum(1 for r in ok if r.metrics.get("state") == "FAULT")
        feasible = (
            bool(ok)
            and failed == 0
            and faulted == 0
            and viol <= max_violations
            and all(math.isfinite(v) for v in values.values())
        )
        recs_sorted = tuple(sorted(recs, key=lambda r: (r.seed, r.index)))
        out.append(
            Configuration(recs[0].params, recs_sorted, values, viol, faulted, failed, feasible)
        )
    return out


def pareto_front(confs: list[Configuration], objectives: list[str]) -> list[Configuration]:
    """Feasible configurations not dominated (≤ on every objective, < on one) by another."""
    feas = [c for c in confs if c.feasible]

    def dominates(a: Configuration, b: Configuration) -> bool:
        av = [a.values[o] for o in objectives]
        bv = [b.values[o] for o in objectives]
        return all(x <= y for x, y in zip(av, bv, strict=True)) and any(
            x < y for x, y in zip(av, bv, strict=True)
        )

    return [c for c in feas if not any(dominates(o, c) for o in feas if o is not c)]


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return "–" if not math.isfinite(v) else f"{v:.4g}"
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_")


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [_row(header), _row(["---"] * len(header)), *(_row(r) for r in rows)]


def _axis_values(values: list[Any]) -> tuple[list[float], list[str] | None]:
    """Numeric values as they are; anything else as category positions with labels."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return [float(v) for v in values], None
    labels: list[str] = []
    for v in values:
        if _fmt(v) not in labels:
            labels.append(_fmt(v))
    return [float(labels.index(_fmt(v))) for v in values], labels


# Readable names of the metrics and parameters a sweep usually plots; anything else gets its
# dotted name in words with the unit its name ends in (the code's units-in-names convention).
LABELS: dict[str, str] = {
    "error_mm.true.mean": "mean true tip error (mm)",
    "error_mm.true.max": "max true tip error (mm)",
    "error_mm.true.rms": "RMS true tip error (mm)",
    "error_mm.true.p95": "95th-percentile true tip error (mm)",
    "error_mm.measured.mean": "mean measured tip error (mm)",
    "error_mm.measured.max": "max measured tip error (mm)",
    "smoothness.cmd_jerk_rms_mm_s3": "RMS commanded jerk (mm/s³)",
    "violations.total": "hard-limit violations (count)",
    "faults.count": "faults (count)",
    "controller.gain_1_s": "controller gain (1/s)",
    "controller.period_ms": "servo period (ms)",
    "limits.accel_max_rad_s2": "max joint acceleration (rad/s²)",
    "limits.speed_max_rad_s": "max joint speed (rad/s)",
    "seed": "seed (–)",
}

# Name suffix → unit, longest first so ``_mm_s3`` is not read as ``_s3``.
_UNITS: list[tuple[str, str]] = [
    ("_mm_s3", "mm/s³"),
    ("_mm_s2", "mm/s²"),
    ("_mm_s", "mm/s"),
    ("_rad_s2", "rad/s²"),
    ("_rad_s", "rad/s"),
    ("_1_s", "1/s"),
    ("_rad", "rad"),
    ("_deg", "°"),
    ("_mm", "mm"),
    ("_ms", "ms"),
    ("_us", "µs"),
    ("_hz", "Hz"),
    ("_g", "g"),
    ("_s", "s"),
]


def readable(name: str) -> str:
    """An axis label with its unit for a dotted metric or parameter name."""
    if name in LABELS:
        return LABELS[name]
    unit = ""
    words: list[str] = []
    for part in name.split("."):
        for suffix, u in _UNITS:
            if not unit and part.lower().endswith(suffix) and len(part) > len(suffix):
                part, unit = part[: -len(suffix)], u
                break
        words.append(part.replace("_", " "))
    if not unit and name.split(".")[-1] in ("count", "total"):
        unit = "count"
    return " ".join(words) + f" ({unit or '–'})"


def _wrap(title: str, width: int = 55) -> str:
    return "\n".join(textwrap.wrap(title, width))


def log_parameters(meta: dict[str, Any]) -> set[str]:
    """Parameters the sweep file spaces logarithmically (``log = true``)."""
    spec = meta.get("spec") or {}
    params = spec.get("parameters") or {}
    return {k for k, v in params.items() if isinstance(v, dict) and v.get("log") is True}


def conf_label(params: dict[str, Any], names: list[str]) -> str:
    """A short label of a configuration's varied values, in the sweep's parameter order."""
    return ", ".join(f"{_short(n)}={_fmt(params.get(n))}" for n in names)


def _short(name: str) -> str:
    """The last part of a dotted name without its unit suffix (``accel_max``), for labels
    that sit beside a point."""
    last = name.rsplit(".", 1)[-1]
    for suffix, _ in _UNITS:
        if last.lower().endswith(suffix) and len(last) > len(suffix):
            return last[: -len(suffix)]
    return last


def parameter_figure(
    param: str,
    records: list[PointRecord],
    metrics: list[str],
    feasible: set[str],
    params: list[str],
    log_params: set[str],
) -> Any:
    """Each metric against ``param``, one point per run; coloured by the next varied
    parameter (so each point names its configuration), crosses for infeasible runs, a log x
    axis when the sweep spaced ``param`` logarithmically."""
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullFormatter

    ok = [r for r in records if r.ok and param in r.params]
    xs, labels = _axis_values([r.params[param] for r in ok])
    others = [p for p in params if p != param]
    colour_by = others[0] if others else None
    cvals: list[float] = []
    clabels: list[str] | None = None
    if colour_by is not None:
        cvals, clabels = _axis_values([r.params.get(colour_by) for r in ok])
    norm: Any = None
    if colour_by is not None and clabels is None and cvals:
        lo, hi = min(cvals), max(cvals)
        if colour_by in log_params and lo > 0:
            norm = LogNorm(lo, hi if hi > lo else lo * 10.0)
        else:
            norm = Normalize(lo, hi if hi > lo else lo + 1.0)
    cmap = colormaps["viridis"]
    fig = Figure(figsize=(6.5, 2.4 * len(metrics)), layout="constrained")
    FigureCanvasAgg(fig)
    mappable: Any = None
    for i, m in enumerate(metrics):
        ax = fig.add_subplot(len(metrics), 1, i + 1)
        for good, marker, label in ((True, "o", "feasible"), (False, "x", "infeasible")):
            idx = [
                k
                for k, r in enumerate(ok)
                if (r.id in feasible) == good and math.isfinite(_num(r.metrics.get(m)))
            ]
            if not idx:
                continue
            px = [xs[k] for k in idx]
            py = [_num(ok[k].metrics.get(m)) for k in idx]
            if colour_by is None:
                ax.scatter(px, py, s=18, marker=marker, color="tab:blue", label=label)
            elif clabels is not None:
                # Categories: one colour each, named in the legend.
                for j, cl in enumerate(clabels):
                    sel = [n for n, k in enumerate(idx) if cvals[k] == j]
                    if sel:
                        ax.scatter(
                            [px[n] for n in sel],
                            [py[n] for n in sel],
                            s=18,
                            marker=marker,
                            color=cmap(j / max(len(clabels) - 1, 1)),
                            label=f"{_short(colour_by)}={cl}" + ("" if good else " (infeasible)"),
                        )
            else:
                sc = ax.scatter(
                    px,
                    py,
                    s=22,
                    marker=marker,
                    c=[cvals[k] for k in idx],
                    cmap=cmap,
                    norm=norm,
                    label=label,
                )
                mappable = mappable or sc
        ax.set_ylabel(_wrap(readable(m), 28), fontsize=8)
        if labels is not None:
            ax.set_xticks(range(len(labels)), labels)
        elif param in log_params:
            ax.set_xscale("log")
            # Ticks at the grid's own values: the default log ticks label the minor
            # decades too and overlap.
            ticks = sorted(set(xs))
            ax.set_xticks(ticks, [_fmt(t) for t in ticks])
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(alpha=0.3, which="both")
        if i == 0:
            failed = sum(1 for r in records if not r.ok)
            ax.set_title(
                _wrap(
                    f"metrics against {readable(param)}" + (f" ({failed} failed)" if failed else "")
                ),
                fontsize=9,
            )
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    if mappable is not None and colour_by is not None:
        fig.colorbar(mappable, ax=fig.axes, label=readable(colour_by), shrink=0.6)
    fig.axes[len(metrics) - 1].set_xlabel(readable(param))
    return fig


def pareto_figure(confs: list[Configuration], a: str, b: str, params: list[str]) -> tuple[Any, int]:
    """Objective ``a`` against ``b`` over the feasible configurations, each labelled with its
    varied values, and the front over these two objectives; returns (figure, front size)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    feas = [c for c in confs if c.feasible]
    front = pareto_front(feas, [a, b])
    fig = Figure(figsize=(7.0, 5.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.scatter(
        [c.values[a] for c in feas],
        [c.values[b] for c in feas],
        s=18,
        color="tab:gray",
        label="feasible configurations",
    )
    for c in feas:
        ax.annotate(
            conf_label(c.params, params),
            (c.values[a], c.values[b]),
            xytext=(4, 3),
            textcoords="offset points",
            fontsize=6,
        )
    front_sorted = sorted(front, key=lambda c: c.values[a])
    ax.plot(
        [c.values[a] for c in front_sorted],
        [c.values[b] for c in front_sorted],
        "o-",
        color="tab:orange",
        label=f"Pareto front over these two ({len(front)})",
    )
    ax.set_xlabel(readable(a))
    ax.set_ylabel(readable(b))
    ax.set_title(_wrap(f"{readable(a)} against {readable(b)}"), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig, len(front)


def write_best(path: Path, conf: Configuration, name: str, objective: str) -> Path:
    """The configuration's scenario (its lowest seed) as TOML, checked to read back equal.
    The header states both the figures over every seed and that one run of this file
    reproduces its own seed's point, not the mean."""
    raw = dict(conf.records[0].scenario)
    raw["name"] = f"{name}-best"
    first = [k for k in ("version", "name", "seed") if k in raw]
    data: dict[str, Any] = {k: raw[k] for k in first}
    data.update((k, v) for k, v in raw.items() if k not in first)
    rec = conf.records[0]
    seeds = sorted({r.seed for r in conf.records})
    header = (
        f"Best configuration of {name} for {objective} (contiq report).\n"
        f"Varied values: {json.dumps(conf.params, sort_keys=True)}\n"
        f"Over seeds {', '.join(map(str, seeds))} (mean; max for .max metrics):\n"
        + "\n".join(f"  {o} = {_fmt(v)}" for o, v in conf.values.items())
        + f"\nThis file runs seed {rec.seed} only (point {rec.id}), which gave:\n"
        + "\n".join(f"  {o} = {_fmt(rec.metrics.get(o))}" for o in conf.values)
        + f"\npoints: {', '.join(conf.ids)}"
    )
    text = tomlwrite.dumps(data, header)
    if tomllib.loads(text) != json.loads(json.dumps(data)):
        raise ValueError(f"{path}: the written TOML does not read back as the scenario")
    path.write_text(text, encoding="utf-8")
    return path


def write_report(out_dir: str | Path) -> Path:
    """Write ``report.md``, ``plots/`` and ``best.toml`` in ``out_dir``; return the report."""
    out = Path(out_dir)
    with ResultStore(out, create=False) as store:
        meta = store.meta()
        records = store.records()
    name = str(meta.get("name", out.name))
    objectives = list(meta.get("objectives") or DEFAULT_OBJECTIVES)
    params = list(meta.get("parameters") or sorted({k for r in records for k in r.params}))
    max_viol = int(meta.get("max_violations", 0))
    confs = configurations(records, objectives, max_viol)
    feasible_ids = {i for c in confs if c.feasible for i in c.ids}
    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    metrics = [*objectives, "violations.total"]
    ok = [r for r in records if r.ok]
    failed = [r for r in records if not r.ok]
    versions = sorted({r.code_version for r in records})

    lines = [f"# {meta.get('kind', 'sweep')} report: {name}", ""]
    lines += [
        f"- base scenario: `{meta.get('base_path', '?')}`",
        f"- sweep file: `{meta.get('sweep_path', '?')}`",
        f"- code version: {', '.join(versions) or meta.get('code_version', '?')}",
        f"- points: {len(records)} ({len(ok)} ok, {len(failed)} failed), "
        f"{len(confs)} configurations, {sum(c.feasible for c in confs)} feasible",
        "- objectives (minimised; mean over seeds, max for `.max`): "
        + ", ".join(f"`{o}`" for o in objectives),
        f"- feasible: every run finished, no fault, at most {max_viol} hard-limit violations",
        "",
    ]
    best: dict[str, Configuration] = {}
    for o in objectives:
        cands = [c for c in confs if c.feasible]
        if cands:
            best[o] = min(cands, key=lambda c: c.values[o])
    lines += ["## Best configuration per objective", ""]
    if best:
        header = ["objective", "best", *params, *[o for o in objectives], "seeds", "points"]
        rows = [
            [
                f"`{o}`",
                _fmt(c.values[o]),
                *[_fmt(c.params.get(p)) for p in params],
                *[_fmt(c.values[x]) for x in objectives],
                str(len(c.records)),
                " ".join(c.ids),
            ]
            for o, c in best.items()
        ]
        lines += _table(header, rows)
    else:
        lines.append("No feasible configuration.")
    lines.append("")
    front = pareto_front(confs, objectives)
    lines += [f"## Pareto front ({len(front)} configurations)", ""]
    if front:
        rows = [
            [*[_fmt(c.params.get(p)) for p in params], *[_fmt(c.values[o]) for o in objectives]]
            for c in sorted(front, key=lambda c: c.values[objectives[0]])
        ]
        lines += _table([*params, *objectives], rows)
    lines.append("")
    if objectives[0] in best:
        bp = write_best(out / BEST_FILE, best[objectives[0]], name, objectives[0])
        bc = best[objectives[0]]
        seeds = sorted({r.seed for r in bc.records})
        lines += [
            f"## Best configuration for `{objectives[0]}`",
            "",
            f"Written to `{bp.name}`; run it with `contiq run {bp}`. It runs seed "
            f"{bc.records[0].seed} only (point `{bc.records[0].id}`: "
            f"`{objectives[0]}` = {_fmt(bc.records[0].metrics.get(objectives[0]))}); the "
            f"value above, {_fmt(bc.values[objectives[0]])}, is the "
            f"{'max' if objectives[0].endswith('.max') else 'mean'} over seeds "
            f"{', '.join(map(str, seeds))}.",
            "",
        ]
    lines += ["## Plots", ""]
    logp = log_parameters(meta)
    for p in params:
        f = plots / f"vs_{_slug(p)}.png"
        parameter_figure(p, records, metrics, feasible_ids, params, logp).savefig(f, dpi=90)
        lines.append(f"![metrics against {p}](plots/{f.name})")
    for o in objectives[1:]:
        f = plots / f"pareto_{_slug(objectives[0])}_vs_{_slug(o)}.png"
        fig, n2 = pareto_figure(confs, objectives[0], o, params)
        fig.savefig(f, dpi=90)
        lines += ["", f"![{objectives[0]} against {o}](plots/{f.name})", ""]
        if n2 != len(front):
            # The two fronts answer different questions; without this the plot looks as if
            # it lost configurations.
            lines.append(
                f"This plot's front has {n2} configuration{'s' * (n2 != 1)}, the table's "
                f"{len(front)}: the table's front is over all {len(objectives)} objectives, "
                f"the plot's over `{objectives[0]}` and `{o}` only. A configuration beaten on "
                "these two can still be on the full front by being better on another."
            )
    if meta.get("kind") == "tune" and (out / OPTUNA_FILE).exists():
        lines += ["", "## Optuna's plots", ""]
        for op in optuna_plots(out, name, plots):
            if op.path is None:
                lines.append(f"- {op.title}: not drawn ({op.note}).")
            else:
                lines.append(f"![{op.title}](plots/{op.path.name})")
    lines += ["", "## Every point", ""]
    rows = []
    for r in records:
        rows.append(
            [
                r.id,
                r.status,
                *[_fmt(r.params.get(p)) for p in params],
                str(r.seed),
                *[_fmt(r.metrics.get(m)) for m in metrics],
                _fmt(r.metrics.get("state", "")),
                f"{r.wall_s:.2f}",
                "yes" if r.id in feasible_ids else "no",
            ]
        )
    lines += _table(
        ["id", "status", *params, "seed", *metrics, "state", "wall s", "feasible"], rows
    )
    if failed:
        lines += ["", "## Failed points", ""]
        lines += _table(
            ["id", *params, "seed", "error"],
            [
                [r.id, *[_fmt(r.params.get(p)) for p in params], str(r.seed), r.error or ""]
                for r in failed
            ],
        )
    path = out / REPORT_FILE
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
