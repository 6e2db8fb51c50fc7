"""``contiq paper``: the paper's table in simulation, both controllers side by side.

{open, closed} × {no load, 100 g} for the paper's law (20 ms cycle, eq. 8-12) and ours
(2 ms cycle, the QP), on the same simulated robot (same seed), with the paper's reported
numbers beside them, a markdown report, figures like the paper's Fig. 6 and 7, and the
per-run JSON.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from service.config.load import scenario_from_dict
from service.config.scenario import Scenario
from service.runner import RunResult, run_scenario
from service.telemetry import case_rrd_path
from service.workers import end_pool, new_pool

# The paper's Table (§IV.C): mean and max error in mm.
PAPER_RESULTS: dict[tuple[str, int], tuple[float, float]] = {
    ("open", 0): (4.61, 10.96),
    ("closed", 0): (0.53, 2.53),
    ("open", 100): (16.94, 21.93),
    ("closed", 100): (0.63, 3.75),
}

# The motion calibration every case starts with (as in scenarios/paper_*.toml): rod-stretch
# compensation from the nominal model, and each slider's hysteresis measured with the
# tracker before the run, 80 % of it compensated (service/calibration.py).
PAPER_BASE: dict[str, Any] = {
    "compensation": {"elongation": True, "identify": True, "identify_fraction": 0.8}
}

CASES: list[tuple[str, str, int]] = [
    (c, loop, load) for c in ("paper", "qp") for loop in ("open", "closed") for load in (0, 100)
]


def case_scenario(
    controller: str, loop: str, load_g: int, base: dict[str, Any] | None = None
) -> Scenario:
    """The scenario of one case: the cube at 10 mm/s, the paper's law at 20 ms or ours at
    2 ms, the open-loop backlash estimate at 80 % of the plant's play. A ``telemetry.rrd``
    in ``base`` becomes one file per case (``run.rrd`` → ``run-qp-closed-100g.rrd``, a
    directory ``dir/`` → ``dir/qp-closed-100g.rrd``); ``telemetry.serve`` serves case i on
    ``serve_port + i``."""
    data: dict[str, Any] = json.loads(json.dumps(PAPER_BASE))
    for key, val in json.loads(json.dumps(base or {})).items():
        if isinstance(val, dict) and isinstance(data.get(key), dict):
            data[key].update(val)
        else:
            data[key] = val
    data["name"] = f"{controller}-{loop}-{load_g}g"
    ctrl = data.setdefault("controller", {})
    ctrl["type"] = controller
    ctrl["loop"] = loop
    ctrl.setdefault("period_ms", 20.0 if controller == "paper" else 2.0)
    data.setdefault("plant", {})["tip_load_g"] = float(load_g)
    # As scenarios/paper_*.toml: in closed loop the offset follows where the rod force puts
    # each carriage (the default law), for the load the experimenter hung; the open loop
    # keeps the paper's own calibration, the direction of motion, which docs/plant.md's
    # figures are fitted to.
    comp = data.setdefault("compensation", {})
    if loop == "closed":
        comp.setdefault("load_g", float(load_g))
    else:
        comp.setdefault("law", "motion")
    tel = data.get("telemetry")
    if isinstance(tel, dict):
        # One recording per case: a suffix on the file name, a port per case when served.
        if tel.get("rrd"):
            tel["rrd"] = case_rrd_path(str(tel["rrd"]), data["name"])
        if tel.get("serve") and (controller, loop, load_g) in CASES:
            tel["serve_port"] = int(tel.get("serve_port", 9877)) + CASES.index(
                (controller, loop, load_g)
            )
    return scenario_from_dict(data, data["name"])


def _run_case(args: tuple[str, str, int, dict[str, Any] | None]) -> tuple[dict[str, Any], Any]:
    controller, loop, load, base = args
    res: RunResult = run_scenario(case_scenario(controller, loop, load, base))
    tr = res.trace
    trace = {
        "t_s": np.asarray(tr.t_s),
        "p_d_mm": np.asarray(tr.p_d_mm),
        "p_true_mm": np.asarray(tr.p_true_mm),
        "in_window": np.asarray(tr.in_window),
        "meas_t_s": np.asarray(tr.meas_t_s),
        # The tracker's positions: the paper's Fig. 6 and 7 plot these, not the true tip.
        "meas_mm": np.asarray(tr.meas_mm, dtype=float).reshape(-1, 3),
        "meas_err_mm": np.asarray(tr.meas_err_mm),
    }
    summary = dict(res.summary)
    summary.update({"controller": controller, "loop": loop, "load_g": load})
    return summary, trace


def run_paper(
    workers: int = 2,
    base: dict[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
    pool: ProcessPoolExecutor | None = None,
) -> tuple[list[dict[str, Any]], list[Any]]:
    """Run the eight cases (in a process pool of ``workers``: ``pool`` if one was started
    already, ended here as a pool of its own); summaries and traces."""
    jobs = [(c, loop, load, base) for c, loop, load in CASES]
    if workers <= 1:
        if pool is not None:
            end_pool(pool, now=True)
        out = []
        for j in jobs:
            out.append(_run_case(j))
            if progress:
                progress(f"{j[0]:>5} {j[1]:>6} {j[2]:>3} g done")
        return [o[0] for o in out], [o[1] for o in out]
    results: list[Any] = [None] * len(jobs)
    # The sweeps' pool: spawned workers that ignore ^C and die with their driver; an
    # interruption (^C, or SIGTERM under stop_on_signals) terminates them instead of waiting
    # for the cases they run.
    if pool is None:
        pool = new_pool(workers)
    finished = False
    try:
        # Longest first: our law's 2 ms cases take about 1.6× the paper's 20 ms ones, and
        # started last they leave one worker idle at the end (the order of the results
        # stays the table's).
        order = sorted(range(len(jobs)), key=lambda i: jobs[i][0] != "qp")
        futs = {pool.submit(_run_case, jobs[i]): i for i in order}
        for fut in as_completed(futs):
            i = futs[fut]
            results[i] = fut.result()
            if progress:
                c, loop, load, _ = jobs[i]
                progress(f"{c:>5} {loop:>6} {load:>3} g done")
        finished = True
    finally:
        end_pool(pool, now=not finished)
    return [r[0] for r in results], [r[1] for r in results]


def table_markdown(runs: list[dict[str, Any]]) -> str:
    lines = [
        "| controller | loop | load | mean true (mm) | max true (mm) | mean measured (mm) | "
        "max measured (mm) | paper mean / max (mm) | violations | state |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        e = r["error_mm"]
        pm, px = PAPER_RESULTS[(r["loop"], int(r["load_g"]))]
        nviol = sum(r["violations"].values())
        lines.append(
            f"| {r['controller']} | {r['loop']} | {r['load_g']} g | {e['true']['mean']:.3f} | "
            f"{e['true']['max']:.3f} | {e['measured']['mean']:.3f} | {e['measured']['max']:.3f} | "
            f"{pm} / {px} | {nviol} | {r['state']} |"
        )
    return "\n".join(lines)


def write_report(runs: list[dict[str, Any]], traces: list[Any], out: Path) -> Path:
    """Markdown, figures and JSON into ``out``; returns the markdown path."""
    out.mkdir(parents=True, exist_ok=True)
    for r in runs:
        name = f"{r['controller']}-{r['loop']}-{r['load_g']}g.json"
        (out / name).write_text(json.dumps(r, indent=2) + "\n")
    figs = _figures(runs, traces, out)
    md = ["# contiq paper: the paper's experiment in simulation", ""]
    md.append("Cube 80 mm at 10 mm/s, a stop at every vertex; errors over the cube (the")
    md.append("approach from the home pose excluded). *true*: the simulator's tip against the")
    md.append("reference every servo cycle; *measured*: the tracker's samples against the")
    md.append("reference at their acquisition time, as the paper measured.")
    md.append("")
    md.append(table_markdown(runs))
    md.append("")
    for f in figs:
        md.append(f"![{f.stem}]({f.name})")
        md.append("")
    path = out / "report.md"
    path.write_text("\n".join(md) + "\n")
    return path


def _figures(runs: list[dict[str, Any]], traces: list[Any], out: Path) -> list[Path]:
    paths: list[Path] = []
    for stem, fig in build_figures(runs, traces):
        p = out / f"{stem}.png"
        fig.savefig(p, dpi=110)
        paths.append(p)
    return paths


# The target is drawn last and above everything: under the closed-loop line (which follows it
# within a millimetre) it would otherwise be invisible.
TARGET_ZORDER = 10.0


def _equal_aspect_3d(ax: Any, points_mm: list[np.ndarray]) -> None:
    """Limits at the data's extent and a box in proportion to it: one mm is one mm on every
    axis, so the cube looks like a cube (matplotlib's default box is a unit cube whatever the
    ranges)."""
    pts = np.vstack([p for p in points_mm if len(p)])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    # A flat direction (all points in one plane) still needs a non-zero extent.
    span = np.maximum(hi - lo, 1e-3 * max(float(np.max(hi - lo)), 1.0))
    mid = (lo + hi) / 2.0
    lo, hi = mid - span / 2.0, mid + span / 2.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(float(x) for x in span))


def build_figures(runs: list[dict[str, Any]], traces: list[Any]) -> list[tuple[str, Any]]:
    """One figure per (controller, load) present in ``runs``, as (file stem, Figure): left the
    3-D path (target, and per loop the tracker's measured tip as the paper's Fig. 6 and 7 plot
    it, and the simulator's true tip), right the error against time (true every cycle,
    measured at each tracker frame)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out: list[tuple[str, Any]] = []
    for ctrl in ("paper", "qp"):
        for load in (0, 100):
            cases = [
                (r, tr)
                for r, tr in zip(runs, traces, strict=True)
                if r["controller"] == ctrl and int(r["load_g"]) == load
            ]
            if not cases:
                continue
            fig = Figure(figsize=(11, 4.8))
            FigureCanvasAgg(fig)
            # computed_zorder=False: a 3-D axes otherwise orders artists by depth and ignores
            # zorder, and the target would again disappear under the closed-loop line.
            ax = fig.add_subplot(1, 2, 1, projection="3d", computed_zorder=False)
            ax2 = fig.add_subplot(1, 2, 2)
            shown: list[np.ndarray] = []
            target: np.ndarray | None = None
            for r, tr in cases:
                m = np.asarray(tr["in_window"], dtype=bool)
                if target is None:
                    target = np.asarray(tr["p_d_mm"])[m]
                col = "tab:red" if r["loop"] == "open" else "tab:blue"
                pt = np.asarray(tr["p_true_mm"])[m]
                ax.plot(
                    pt[:, 0], pt[:, 1], pt[:, 2], "-", color=col, lw=0.6, alpha=0.5,
                    label=f"{r['loop']} loop, true tip", zorder=2.0,
                )  # fmt: skip
                pm = np.asarray(tr.get("meas_mm", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
                ax.plot(
                    pm[:, 0], pm[:, 1], pm[:, 2], ".", color=col, ms=1.5,
                    label=f"{r['loop']} loop, measured (tracker)", zorder=3.0,
                )  # fmt: skip
                shown += [pt, pm]
                err = np.linalg.norm(np.asarray(tr["p_true_mm"]) - np.asarray(tr["p_d_mm"]), axis=1)
                t = np.asarray(tr["t_s"])
                ax2.plot(t[m], err[m], "-", color=col, lw=0.6, alpha=0.6,
                         label=f"{r['loop']} loop, true")  # fmt: skip
                ax2.plot(np.asarray(tr["meas_t_s"]), np.asarray(tr["meas_err_mm"]), ".",
                         color=col, ms=2.0, label=f"{r['loop']} loop, measured")  # fmt: skip
            assert target is not None
            ax.plot(
                target[:, 0], target[:, 1], target[:, 2], "-", color="tab:green", lw=1.2,
                label="target", zorder=TARGET_ZORDER,
            )  # fmt: skip
            _equal_aspect_3d(ax, [target, *shown])
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("y (mm)")
            ax.set_zlabel("z (mm)")
            ax.legend(loc="upper left", fontsize=7)
            ax2.set_xlabel("time (s)")
            ax2.set_ylabel("tip error (mm)")
            ax2.set_yscale("log")
            ax2.grid(True, which="both", alpha=0.3)
            ax2.legend(fontsize=7)
            fig.suptitle(f"{ctrl} controller, {load} g at the tip")
            fig.tight_layout()
            out.append((f"fig-{ctrl}-{load}g", fig))
    return out
