"""Run one scenario from Python (no command line), print its error figures, plot its error.

    .venv/bin/python examples/run_scenario.py scenarios/paper_closed_100g.toml out/error.png
    .venv/bin/python examples/run_scenario.py scenarios/paper_closed_0g.toml e.png \\
        --set trajectory.edge_mm=10 --set controller.gain_1_s=8

The scenario is loaded and validated as ``contiq run`` does (``service.config.load``), with
the cube shortened to a 20 mm edge unless ``--set`` says otherwise, and run on the built-in
simulator (``service.runner.run_scenario``). The summary's figures are the error inside the
measuring window (the cube's edges, as the paper measured); the plot shows the whole run.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # a file, no window: this works without a display
import matplotlib.pyplot as plt
import numpy as np

from service.config.load import load_scenario
from service.runner import run_scenario

#: A 20 mm cube instead of the paper's 80 mm: the same vertices' stops, a quarter of the time.
DEFAULT_OVERRIDES = ["trajectory.edge_mm=20"]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scenario", help="scenario TOML file")
    parser.add_argument("png", help="where to write the error plot (PNG)")
    parser.add_argument(
        "--set",
        action="append",
        metavar="PATH=VALUE",
        help=f"override a field (default: {' '.join(DEFAULT_OVERRIDES)})",
    )
    args = parser.parse_args(argv)

    sc = load_scenario(args.scenario, args.set if args.set is not None else DEFAULT_OVERRIDES)
    res = run_scenario(sc)
    summary, trace = res.summary, res.trace

    print(f"{summary['name']}: {summary['controller']} controller, {summary['loop']} loop")
    for kind in ("true", "measured"):
        e = summary["error_mm"][kind]
        print(f"{kind} error (mm): mean {e['mean']:.6f} max {e['max']:.6f} rms {e['rms']:.6f}")
    print(f"hard-limit violations: {sum(summary['violations'].values())}")

    # The true error: the simulator's tip against the reference, every cycle.
    t_s = np.asarray(trace.t_s)
    err_mm = np.linalg.norm(np.asarray(trace.p_true_mm) - np.asarray(trace.p_d_mm), axis=1)
    window = np.asarray(trace.in_window, dtype=bool)
    fig, ax = plt.subplots(figsize=(8, 3.5), layout="constrained")
    ax.plot(t_s, err_mm, lw=0.8, label="true error")
    ax.fill_between(
        t_s, 0.0, err_mm.max(), where=window, color="tab:green", alpha=0.1, label="measured window"
    )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tip error (mm)")
    ax.set_title(f"{summary['name']}: mean {summary['error_mm']['true']['mean']:.3f} mm")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    Path(args.png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.png, dpi=100)
    print(f"plot: {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
