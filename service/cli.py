"""The ``contiq`` command line."""

from __future__ import annotations

import argparse
import contextlib
import gc
import itertools
import json
import math
import os
import select
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

# Nothing heavy at import (numba's kernels, the simulator): each command imports what it
# needs, so `contiq --help` answers at once and a sweep starts its workers before its own
# imports (service.workers).


def _cmd_vertices(args: argparse.Namespace) -> int:
    """Each vertex of the paper's cube, an in-limit configuration reaching it, the residual."""
    import kinematics

    params = kinematics.ManipulatorParams()
    centre = kinematics.default_cube_center_mm(params)
    rows = []
    chi = kinematics.rest_configuration(params)
    for signs in itertools.product((-1, 1), repeat=3):
        target = centre + 0.5 * args.edge_mm * np.array(signs, dtype=float)
        res = kinematics.solve_ik(params, target, chi)
        psi = kinematics.chi_to_psi(res.chi)
        rows.append(
            {
                "vertex_mm": target.round(3).tolist(),
                "psi": dict(zip(kinematics.PSI_NAMES, psi.round(6).tolist(), strict=True)),
                "residual_mm": res.residual_mm,
                "within_limits": res.within_limits,
            }
        )
    if args.json:
        print(json.dumps({"centre_mm": centre.tolist(), "vertices": rows}, indent=2))
        return 0
    print(f"Paper cube: edge {args.edge_mm:g} mm, centre {centre.round(1).tolist()} mm")
    print(
        f"{'vertex (mm)':>26}  {'φ°':>7} {'d mm':>7} {'θ1°':>6} {'δ1°':>7} {'θ2°':>6} {'δ2°':>7}"
        f"  {'residual mm':>11}  limits"
    )
    for r in rows:
        p = list(r["psi"].values())
        v = ", ".join(f"{x:6.1f}" for x in r["vertex_mm"])
        print(
            f"  ({v})  {np.degrees(p[0]):7.2f} {p[1]:7.2f} {np.degrees(p[2]):6.2f} "
            f"{np.degrees(p[3]):7.2f} {np.degrees(p[4]):6.2f} {np.degrees(p[5]):7.2f}"
            f"  {r['residual_mm']:11.2e}  {'ok' if r['within_limits'] else 'VIOLATED'}"
        )
    return 0


def _print_summary(s: dict[str, Any]) -> None:
    e = s["error_mm"]
    print(
        f"{s['name']}: {s['controller']} controller, {s['loop']} loop, {s['period_ms']:g} ms cycle"
    )
    print(
        f"  true error      mean {e['true']['mean']:.3f}  max {e['true']['max']:.3f}"
        f"  rms {e['true']['rms']:.3f} mm"
    )
    print(
        f"  measured error  mean {e['measured']['mean']:.3f}  max {e['measured']['max']:.3f}"
        f"  rms {e['measured']['rms']:.3f} mm"
    )
    nviol = sum(s["violations"].values())
    print(f"  hard-limit violations {nviol}  {s['violations']}")
    print(f"  QP status {s['qp']['status_counts']}")
    print(
        f"  solve p50/p99 {s['qp']['solve_us']['p50']:.0f}/{s['qp']['solve_us']['p99']:.0f} µs,"
        f" cycle p50/p99 {s['cycle_us']['p50']:.0f}/{s['cycle_us']['p99']:.0f} µs,"
        f" overruns {s['overruns']}"
    )
    print(f"  state {s['state']}, faults {s['faults'] or 'none'}")
    h = s["holds"]
    print(
        f"  held {100 * h['share']:.1f} % of the motion {h['causes'] or ''}, "
        f"limited {100 * s['limited_share']:.1f} %, "
        f"tracker latency max {s['tracker_latency_max_ms']:.0f} ms"
    )
    for name, f in s.get("fixtures", {}).items():
        pen = f["penetration_mm"]
        parts = ", ".join(f"{k} {v:.3f}" for k, v in pen.items() if v is not None)
        line = f"  fixture {name}: penetration (mm) {parts}; bound {f['bound_s']:.2f} s"
        if "off_path_mm" in f:
            op, lag = f["off_path_mm"], f["lag_mm"]
            if op["max"] is not None:
                line += f"; off-path max {op['max']:.3f} mm, lag mean {lag['mean']:.3f} mm"
        elif f["error_off_fixture_mm"]["max"] is not None:
            ef = f["error_off_fixture_mm"]
            line += f"; error off it mean {ef['mean']:.3f} max {ef['max']:.3f} mm"
        print(line)
    for w in s["warnings"]:
        print(f"  warning at {w['t_s']:.2f} s: {w['message']}")
    print(
        f"  simulated {s['duration_s']:.1f} s in {s['wall_s']:.1f} s wall "
        f"({s['sim_speed']:.1f}x real time)"
    )


def _telemetry_overrides(args: argparse.Namespace) -> list[str]:
    """--rrd / --rrd-dir / --spawn / --serve as [telemetry] overrides (JSON-quoted strings
    are valid TOML strings, so any file name survives ``--set`` parsing)."""
    out: list[str] = []
    rrd_dir = getattr(args, "rrd_dir", None)
    if args.rrd and rrd_dir:
        raise ValueError("--rrd and --rrd-dir: give one of them")
    if args.rrd:
        out.append(f"telemetry.rrd={json.dumps(args.rrd)}")
    if rrd_dir:
        out.append(f"telemetry.rrd={json.dumps(rrd_dir.rstrip('/') + '/')}")
    if args.spawn:
        out.append("telemetry.spawn=true")
    if args.serve:
        out.append("telemetry.serve=true")
    return out


def _print_telemetry(t: dict[str, Any]) -> None:
    where = ", ".join(f"{k} {t[k]}" for k in ("rrd", "serve") if k in t)
    print(
        f"  telemetry: {t['logged']}/{t['submitted']} records logged, {t['dropped']} dropped"
        + (f" ({where})" if where else "")
        + (f", logger error: {t['error']}" if "error" in t else "")
    )


def _add_telemetry_args(p: argparse.ArgumentParser, multi: bool) -> None:
    what = "one recording per case: FILE-<case>.rrd" if multi else "a Rerun recording file"
    p.add_argument("--rrd", metavar="FILE", help=f"write telemetry to {what}")
    if multi:
        p.add_argument("--rrd-dir", metavar="DIR", help="one recording per case: DIR/<case>.rrd")
    p.add_argument("--spawn", action="store_true", help="stream telemetry to a new Rerun viewer")
    p.add_argument(
        "--serve",
        action="store_true",
        help="serve telemetry on rerun+http://127.0.0.1:9877/proxy"
        + (" (case i on port 9877 + i)" if multi else ""),
    )


#: The exit codes of ``contiq`` (README.md lists them).
EXIT_DONE = 0
EXIT_INVALID_INPUT = 2
EXIT_DEVICE = 3
EXIT_FAULT = 4
#: Standard output's reader went away (``| head``): 128 + SIGPIPE, as a shell reports a
#: program that the signal ended.
EXIT_PIPE = 141
#: A run stopped by SIGINT / SIGTERM (it braked to rest, held, and printed its summary).
EXIT_SIGNAL = {"SIGINT": 130, "SIGTERM": 143}

#: FAULT reasons that are the devices' failing, not the controller's (service.control.loop).
_DEVICE_FAULTS = ("actuator link:", "tracker:")


@contextlib.contextmanager
def progress_bar(wanted: bool, total: int, desc: str, unit: str) -> Iterator[Any]:
    """A tqdm bar on stderr when ``wanted`` and stderr is a terminal; else a silent stand-in
    (``--json`` output and logs stay clean)."""
    if wanted and sys.stderr.isatty():
        from tqdm import tqdm

        with tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False) as bar:
            yield bar
        return
    yield _NoBar()


class _NoBar:
    n = 0

    def update(self, k: int = 1) -> None:
        self.n += k


def finite_or_none(value: Any) -> Any:
    """``value`` with every non-finite float (NaN, ±inf) replaced by None, recursively: JSON
    has no NaN, and a statistic of no samples is "none", not a number."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    if isinstance(value, np.generic):
        return finite_or_none(value.item())
    return value


def strict_json(value: Any, indent: int | None = 2) -> str:
    """Strict JSON (RFC 8259: no NaN or Infinity tokens)."""
    return json.dumps(finite_or_none(value), indent=indent, allow_nan=False)


def run_exit_code(summary: dict[str, Any]) -> int:
    """0 for a run that did not fault; 3 when it faulted because a device or its link
    failed; 4 for any other FAULT (the controller's monitors stopped it)."""
    if summary.get("interrupted") in EXIT_SIGNAL and summary.get("state") != "FAULT":
        return EXIT_SIGNAL[summary["interrupted"]]
    if summary.get("state") != "FAULT":
        return EXIT_DONE
    reasons = [f["reason"] for f in summary.get("faults", []) if f.get("state") == "FAULT"]
    if reasons and reasons[-1].startswith(_DEVICE_FAULTS):
        return EXIT_DEVICE
    return EXIT_FAULT


def _cmd_run(args: argparse.Namespace) -> int:
    from service.config.load import load_scenario
    from service.runner import run_scenario

    sc = load_scenario(args.scenario, (args.set or []) + _telemetry_overrides(args))
    with progress_bar(not args.json, 100, f"contiq run {sc.name}", "%") as bar:

        def progress(fraction: float) -> None:
            bar.update(round(100 * fraction) - bar.n)

        res = run_scenario(sc, progress=progress)
    if args.json:
        print(strict_json(res.summary))
    else:
        _print_summary(res.summary)
        if "telemetry" in res.summary:
            _print_telemetry(res.summary["telemetry"])
    code = run_exit_code(res.summary)
    if code in EXIT_SIGNAL.values():
        print(
            f"contiq: run interrupted by {res.summary['interrupted']}: braked to rest and "
            f"held (exit {code})",
            file=sys.stderr,
        )
    elif code != EXIT_DONE:
        last = res.summary["faults"][-1]["reason"] if res.summary["faults"] else "FAULT"
        print(f"contiq: run ended in FAULT: {last} (exit {code})", file=sys.stderr)
    return code


def _with_workers(
    start: Callable[[], Any], body: Callable[[Any], int], interrupted: Callable[[int], None]
) -> int:
    """``body(pool)`` with the pool ``start()`` returns (or None), in one scope for the signals
    from the workers' start on: SIGTERM's default action would end this process before any
    cleanup (service.workers.stop_on_signals). An interruption says so through
    ``interrupted(exit code)`` and returns 128 + the signal (130 for ^C); no worker is left
    either way."""
    from service.workers import Interrupted, stop_on_signals

    pool = None
    try:
        with stop_on_signals():
            pool = start()
            return body(pool)
    except KeyboardInterrupt as exc:  # ^C, or Interrupted by SIGINT/SIGTERM
        code = exc.exit_code if isinstance(exc, Interrupted) else 130
        interrupted(code)
        return code
    finally:
        _end_pool(pool)


def _cmd_paper(args: argparse.Namespace) -> int:
    def start() -> Any:
        if args.workers <= 1:
            return None
        from service.workers import new_pool, warm_pool

        pool = new_pool(args.workers)
        warm_pool(pool, args.workers, ("service.paper",))
        return pool

    def interrupted(code: int) -> None:
        print(f"\ncontiq paper: interrupted, no table written (exit {code})", file=sys.stderr)

    return _with_workers(start, lambda pool: _paper(args, pool), interrupted)


def _paper(args: argparse.Namespace, pool: Any) -> int:
    from pathlib import Path

    from service.config.scenario import apply_overrides
    from service.paper import run_paper, table_markdown, write_report

    base = apply_overrides({}, (args.set or []) + _telemetry_overrides(args))

    if not args.json:
        print("contiq paper: 8 cube runs ({paper, qp} x {open, closed} x {0 g, 100 g})", flush=True)
    with progress_bar(not args.json, 8, "contiq paper", "run") as bar:

        def progress(msg: str) -> None:
            if args.json:
                return
            if isinstance(bar, _NoBar):
                print("  " + msg, flush=True)  # not a terminal: one line per finished run
            else:
                bar.write("  " + msg)
            bar.update(1)

        runs, traces = run_paper(workers=args.workers, base=base, progress=progress, pool=pool)
    if args.out:
        path = write_report(runs, traces, Path(args.out))
        if not args.json:
            print(f"report: {path}")
    if args.json:
        print(strict_json({"runs": runs}))
    else:
        print(table_markdown(runs))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from service.bench import (
        format_fixture_bench,
        format_qp_bench,
        run_fixture_bench,
        run_qp_bench,
    )

    if args.what != "qp":
        raise ValueError(f"unknown benchmark {args.what!r} (available: qp)")
    if args.fixtures:
        fx = run_fixture_bench(cycles=args.cycles)
        print(strict_json(fx) if args.json else format_fixture_bench(fx))
        return 0
    result = run_qp_bench(cycles=args.cycles)
    print(strict_json(result) if args.json else format_qp_bench(result))
    return 0


def _started_pool(args: argparse.Namespace) -> Any:
    """For the local executor: its process pool, started now with each worker importing what
    a point needs, so that this process's own imports (the sweep's validation) overlap the
    workers' (service.workers). None for Dask."""
    if args.executor != "local" or args.dask is not None:
        return None
    from service.workers import new_pool, warm_pool

    pool = new_pool(args.workers)
    warm_pool(pool, args.workers)
    return pool


def _end_pool(pool: Any) -> None:
    # After the executor closed it (a no-op then), or when the command failed before it had
    # one (a malformed sweep file): no worker is left behind.
    if pool is not None:
        from service.workers import end_pool

        end_pool(pool, now=True)


def _executor(args: argparse.Namespace, pool: Any = None) -> Any:
    from service.experiments import make_executor

    if args.executor == "dask" and not args.scheduler:
        raise ValueError("--executor dask needs --scheduler tcp://HOST:PORT")
    on_cluster = args.dask not in (None, "local") or args.executor == "dask"
    if on_cluster and args.workers != 1 and getattr(args, "trials", None) is None:
        # An existing cluster runs a sweep's points on the workers it has (contiq tune still
        # uses --workers: the trials asked for at a time).
        print(
            f"contiq: --workers {args.workers} ignored: the cluster's own workers run the "
            "points (--dask local starts a cluster of --workers workers)",
            file=sys.stderr,
        )
    return make_executor(args.executor, args.workers, args.scheduler, args.dask, pool)


def _resume_command(args: argparse.Namespace, out: Any) -> str:
    """The ``contiq sweep`` command line that continues an interrupted sweep."""
    import shlex

    # No folder yet (stopped before the sweep file was read): the default one, as before.
    cmd = ["contiq", "sweep", args.sweep, "--resume"]
    cmd += ["--out", str(out)] if out is not None else []
    if args.executor != "local":
        cmd += ["--executor", args.executor, "--scheduler", args.scheduler]
    elif args.dask not in (None, "local"):
        cmd += ["--dask", args.dask]
    else:
        cmd += ["--dask", "local"] if args.dask == "local" else []
        cmd += ["--workers", str(args.workers)] if args.workers != 1 else []
    cmd += ["--retry-failed"] if args.retry_failed else []
    cmd += ["--no-report"] if args.no_report else []
    return shlex.join(cmd)


def _cmd_sweep(args: argparse.Namespace) -> int:
    out: list[Any] = [args.out]  # the sweep's folder, once known

    def interrupted(code: int) -> None:
        done = f"finished points are in {out[0]}" if out[0] else "no point had started"
        print(f"\ninterrupted: {done}; continue with", flush=True)
        print(f"  {_resume_command(args, out[0])}", flush=True)

    return _with_workers(
        lambda: None if args.dry_run else _started_pool(args),
        lambda pool: _sweep(args, pool, out),
        interrupted,
    )


def _sweep(args: argparse.Namespace, pool: Any, where: list[Any]) -> int:
    from pathlib import Path

    from service.experiments import load_sweep, run_sweep, write_report

    sweep = load_sweep(args.sweep)
    out = Path(args.out or f"out/sweeps/{sweep.name}")
    where[0] = out
    print(f"contiq sweep {sweep.name}: {len(sweep.points)} points -> {out}", flush=True)
    if args.dry_run:
        for p in sweep.points:
            print(f"  {p.id}  seed {p.seed}  {json.dumps(p.values)}")
        return 0
    ex = _executor(args, pool)
    try:
        res = run_sweep(
            sweep,
            out,
            executor=ex,
            resume=args.resume,
            retry_failed=args.retry_failed,
            progress=sys.stderr,
        )
    finally:
        ex.close()
    print(f"  ran {res.ran}, skipped {res.skipped} already done, failed {res.failed}")
    if not args.no_report:
        print(f"report: {write_report(out)}")
    return 0


def _cmd_tune(args: argparse.Namespace) -> int:
    out: list[Any] = [args.out]  # the search's folder, once known

    def interrupted(code: int) -> None:
        done = f"the finished trials are in {out[0]}" if out[0] else "no trial had started"
        print(f"\ninterrupted: {done}", flush=True)

    return _with_workers(
        lambda: _started_pool(args), lambda pool: _tune(args, pool, out), interrupted
    )


def _tune(args: argparse.Namespace, pool: Any, where: list[Any]) -> int:
    import logging
    from pathlib import Path

    from service.experiments import load_sweep, run_tune, write_report

    logging.getLogger("optuna").setLevel(logging.WARNING)
    sweep = load_sweep(args.sweep, search=True)
    out = Path(args.out or f"out/tune/{sweep.name}")
    where[0] = out
    print(f"contiq tune {sweep.name}: {args.trials} trials -> {out}", flush=True)
    ex = _executor(args, pool)
    try:
        res = run_tune(
            sweep,
            out,
            args.trials,
            executor=ex,
            workers=args.workers,
            sampler=args.sampler,
            seed=args.seed,
            progress=sys.stderr,
        )
    finally:
        ex.close()
    print(f"  {res.complete} complete, {res.failed} failed trials; Pareto front:")
    for t in res.pareto:
        vals = ", ".join(f"{v:.4g}" for v in t.values or [])
        print(f"  trial {t.number}: [{vals}]  {json.dumps(t.params)}")
    print(f"report: {write_report(out)}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from service.experiments import write_report

    print(f"report: {write_report(args.dir)}")
    return 0


def _add_executor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="worker processes: the local pool's, or the cluster's with --dask local",
    )
    p.add_argument("--out", default=None, help="results folder")
    p.add_argument(
        "--executor",
        choices=["local", "dask"],
        default="local",
        help="local processes (default) or a Dask cluster (--scheduler)",
    )
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="Dask scheduler")
    p.add_argument(
        "--dask",
        default=None,
        metavar="local|tcp://HOST:PORT",
        help="run on Dask: 'local' starts a LocalCluster of --workers worker processes; "
        "an address uses that running cluster (its own workers)",
    )


def _cmd_serve(args: argparse.Namespace) -> int:
    from service.api.server import serve
    from service.config.serve import load_serve_config

    overrides = list(args.set or [])
    if args.host is not None:
        overrides.append(f"serve.host={json.dumps(args.host)}")
    if args.port is not None:
        overrides.append(f"serve.port={args.port}")
    sc, settings = load_serve_config(args.config, overrides + _telemetry_overrides(args))
    from service.config import build
    from service.telemetry import open_telemetry, params_from_scenario

    sink = open_telemetry(params_from_scenario(sc), build.manipulator_params(sc))
    return serve(sc, settings, telemetry=sink, port_file=args.port_file)


def _cmd_board(args: argparse.Namespace) -> int:
    """Clearing a latched board fault is an explicit command, never a side effect of a run."""
    from service.config.build import clear_board_fault

    print(f"contiq board: {clear_board_fault(args.address)}", flush=True)
    return 0


def _cmd_watch(args: argparse.Namespace) -> int:
    from service.api.watch import watch

    return watch(args.url, rate_hz=args.rate_hz, rrd=args.rrd, seconds=args.seconds)


def _cmd_emulate(args: argparse.Namespace) -> int:
    """Serve the simulator as a motor board (UDP) and a Polaris Vega (TCP) on the wall clock."""
    from service.config.build import build_emulator
    from service.config.load import load_scenario, scenario_from_dict
    from service.rt import GcTimer, emulator_realtime
    from service.workers import stop_on_signals

    wd = args.watchdog_ms
    if wd is not None and not (math.isfinite(wd) and 0.1 <= wd <= 10_000.0):
        raise ValueError(f"--watchdog-ms must be in [0.1, 10000] ms, got {wd!r}")
    sc = load_scenario(args.scenario, args.set or []) if args.scenario else scenario_from_dict({})
    emu = build_emulator(sc, args.host, args.board_port, args.vega_port, args.watchdog_ms)
    grants = emulator_realtime() if args.realtime else ["real time: not asked (--no-realtime)"]
    # The start-up heap (modules, the simulator, ~140 000 objects) out of every collection,
    # before the threads start: a full collection over it would hold the interpreter lock,
    # and with it the board's replies and the plant's steps, for 180-205 ms (measured here,
    # past the host's 100 ms link timeout). A run makes few collections (3 young ones in
    # each bench run), so this is insurance, not a cure; the figures count them.
    gc.collect()
    gc.freeze()
    gc_timer = GcTimer()
    try:
        # SIGTERM too unwinds here (from before the first line: whoever reads it may stop
        # us at once), so the figures below are printed.
        with stop_on_signals():
            emu.start()  # its threads (plant stepper, board, Vega) inherit what was granted
            ends = emu.endpoints
            hello = {
                "board": ends.board,
                "tracker": ends.vega,
                "seed": sc.seed,
                "watchdog_ms": round(emu.core.params.watchdog_s * 1e3, 6),
            }
            print(json.dumps({**hello, "realtime": grants}), flush=True)
            emu.serve(args.duration_s if args.duration_s is not None else float("inf"))
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
        gc_timer.stop()
        print(
            json.dumps(
                {
                    "stopped": {
                        **emu.stats(),
                        "gc": {**gc_timer.summary(), "frozen_objects": gc.get_freeze_count()},
                    }
                }
            ),
            flush=True,
        )
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    """Registration calibration: move through the stations, fit marker ← base, report,
    and with --out write the scenario with the result."""
    from service.config.load import load_scenario
    from service.config.scenario import read_toml
    from service.experiments import tomlwrite
    from service.registration import read_points, run_fiducial_registration, run_registration

    sc = load_scenario(args.scenario, args.set or [])
    if args.points and args.method != "fiducials":
        raise ValueError("--points is for --method fiducials")
    if args.method == "fiducials":
        points = read_points(args.points, len(sc.phantom.fiducials_mm)) if args.points else None
        fit = run_fiducial_registration(sc, points)
    else:
        fit = run_registration(sc)
    report = {"method": args.method, **fit.report()}
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"registration marker ← base: rotation vector {report['marker_from_base_rotvec_rad']}"
            f" rad, translation {report['marker_from_base_mm']} mm"
        )
        print(
            f"residual {report['residual_rms_mm']} mm RMS, {report['residual_max_mm']} mm max "
            f"over {report['stations']} {'divots' if args.method == 'fiducials' else 'stations'}"
            f" (spread {report['spread_mm']} mm, method {args.method})"
        )
    if args.out:
        from pathlib import Path

        data = read_toml(Path(args.scenario))
        rv = report["marker_from_base_rotvec_rad"]
        tv = report["marker_from_base_mm"]
        if sc.hardware is not None:
            data.setdefault("hardware", {})
            data["hardware"]["marker_from_base_rotvec_rad"] = rv
            data["hardware"]["marker_from_base_mm"] = tv
        else:
            data["registration"] = {
                "marker_from_base_rotvec_rad": rv,
                "marker_from_base_mm": tv,
                "residual_rms_mm": report["residual_rms_mm"],
            }
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(tomlwrite.dumps(data), encoding="utf-8")
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from service import __version__

    parser = argparse.ArgumentParser(prog="contiq", description=__doc__)
    parser.add_argument(
        "--version", action="version", version=f"contiq {__version__}", help="print the version"
    )
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", help="what to do (COMMAND --help)"
    )
    p = sub.add_parser("vertices", help="the paper's cube vertices and a configuration for each")
    p.add_argument("--edge-mm", type=float, default=80.0, help="cube edge (mm, default 80)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_vertices)
    p = sub.add_parser("run", help="run one scenario (TOML) on the simulator")
    p.add_argument("scenario", help="scenario TOML file (scenarios/*.toml)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a field")
    _add_telemetry_args(p, multi=False)
    p.set_defaults(func=_cmd_run)
    for name, helptext in (
        ("paper", "the paper's table in simulation, both controllers"),
        ("demo", "the main job on the built-in simulator (contiq paper --out out/paper)"),
    ):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--json", action="store_true", help="print the runs as one JSON object")
        p.add_argument(
            "--out",
            default="out/paper" if name == "demo" else None,
            metavar="DIR",
            help="write the report (markdown, plots) here"
            + (" (default out/paper)" if name == "demo" else ""),
        )
        p.add_argument("--workers", type=int, default=2, help="cases run at once (default 2)")
        p.add_argument(
            "--set", action="append", metavar="PATH=VALUE", help="override a field of every case"
        )
        _add_telemetry_args(p, multi=True)
        p.set_defaults(func=_cmd_paper)
    p = sub.add_parser("bench", help="benchmarks")
    p.add_argument("what", choices=["qp"], help="qp: the per-cycle control step, every method")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--cycles", type=int, default=2000, help="states per case (0, 1, 3, 6 active rows)"
    )
    p.add_argument(
        "--fixtures",
        action="store_true",
        help="the step with 1, 5 and 20 virtual-fixture rows, beside the bare pinv",
    )
    p.set_defaults(func=_cmd_bench)
    p = sub.add_parser("sweep", help="run every point of a sweep file (resumable)")
    p.add_argument("sweep", help="sweep TOML file (scenarios/sweeps/*.toml)")
    _add_executor_args(p)
    p.add_argument("--resume", action="store_true", help="skip the points already in --out")
    p.add_argument("--retry-failed", action="store_true", help="with --resume: rerun failures")
    p.add_argument("--dry-run", action="store_true", help="validate and list the points")
    p.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    p.set_defaults(func=_cmd_sweep)
    p = sub.add_parser("tune", help="Optuna multi-objective search over a sweep file's space")
    p.add_argument("sweep", help="sweep TOML file whose parameters span the search space")
    p.add_argument("--trials", type=int, required=True, help="finished trials to reach")
    _add_executor_args(p)
    p.add_argument(
        "--sampler", choices=["tpe", "nsga2", "random"], default="tpe", help="Optuna's sampler"
    )
    p.add_argument("--seed", type=int, default=None, help="the sampler's seed")
    p.set_defaults(func=_cmd_tune)
    p = sub.add_parser("report", help="markdown report, plots and best.toml of a results folder")
    p.add_argument("dir", help="a results folder of contiq sweep or contiq tune")
    p.set_defaults(func=_cmd_report)
    p = sub.add_parser("serve", help="the long-running control service (HTTP + WebSocket API)")
    p.add_argument("config", nargs="?", help="scenario TOML with an optional [serve] table")
    p.add_argument("--host", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default 8765; 0 picks a free one)")
    p.add_argument("--port-file", help="write {host, port, pid} as JSON here once running")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a field")
    _add_telemetry_args(p, multi=False)
    p.set_defaults(func=_cmd_serve)
    p = sub.add_parser("emulate", help="serve the simulator as the motor board and an NDI Vega")
    p.add_argument("--scenario", help="scenario TOML: manipulator, plant, tracker model, seed")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--vega-port", type=int, default=8765, help="NDI TCP port (0: any free)")
    p.add_argument("--board-port", type=int, default=8766, help="board UDP port (0: any free)")
    p.add_argument("--duration-s", type=float, help="stop after this long (default: until ^C)")
    p.add_argument(
        "--watchdog-ms",
        type=float,
        help="the board's watchdog (ms; default: the scenario's hardware.board_watchdog_ms, "
        "else 20; never shorter than 2 of the host's declared periods)",
    )
    p.add_argument(
        "--no-realtime",
        dest="realtime",
        action="store_false",
        help="do not ask for SCHED_FIFO on the first CPU (asked by default, granted or not)",
    )
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a field")
    p.set_defaults(func=_cmd_emulate)
    p = sub.add_parser("calibrate", help="calibrate the registration marker <- base")
    p.add_argument("what", choices=["registration"], help="registration: marker <- base")
    p.add_argument("scenario", help="scenario TOML (the simulator, or [hardware])")
    p.add_argument(
        "--method",
        choices=["fiducials", "tip"],
        default="fiducials",
        help="fiducials (default): a tracked pointer at the [phantom]'s divots, independent "
        "of the arm's model; tip: the arm's tracked tip against the model at the cube's "
        "vertices (no phantom needed, but the model's own error is fitted as registration)",
    )
    p.add_argument(
        "--points",
        metavar="FILE",
        help="fiducials: the divots as measured (x y z mm, marker frame, one per line, in "
        "[phantom] order); required on hardware, simulated otherwise",
    )
    p.add_argument("--out", help="write the scenario with the result here (may be the same file)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a field")
    p.set_defaults(func=_cmd_calibrate)
    p = sub.add_parser("board", help="the motor board: clear a latched fault")
    p.add_argument("action", choices=["clear-fault"], help="clear-fault: RESET a latched fault")
    p.add_argument("address", help="the board, udp://HOST:PORT")
    p.set_defaults(func=_cmd_board)
    p = sub.add_parser("watch", help="show a running service's telemetry in a Rerun viewer")
    p.add_argument(
        "--url", default="http://127.0.0.1:8765", help="the service (default http://127.0.0.1:8765)"
    )
    p.add_argument(
        "--rate-hz", type=float, default=30.0, help="frames per second to draw (default 30)"
    )
    p.add_argument("--rrd", help="write a recording file instead of spawning a viewer")
    p.add_argument("--seconds", type=float, help="stop after this long (default: until ^C)")
    p.set_defaults(func=_cmd_watch)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        try:
            return int(args.func(args))
        except Exception as exc:
            if isinstance(exc, _device_errors()):  # a device that fails
                print(f"contiq: device error: {exc}", file=sys.stderr)
                return EXIT_DEVICE
            raise
    except _INPUT_OS_ERRORS as exc:  # a file named in the scenario or on the command line
        print(f"contiq: error: {exc}", file=sys.stderr)
        return EXIT_INVALID_INPUT
    except BrokenPipeError as exc:
        if _stdout_closed():  # `contiq ... | head`: the reader has what it wanted
            # Nothing more can reach it, and the interpreter's last flush must not fail.
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return EXIT_PIPE
        print(f"contiq: device error: {exc}", file=sys.stderr)  # a device's socket
        return EXIT_DEVICE
    except OSError as exc:  # sockets, devices: the hardware path
        print(f"contiq: device error: {exc}", file=sys.stderr)
        return EXIT_DEVICE
    except ValueError as exc:
        print(f"contiq: error: {exc}", file=sys.stderr)
        return EXIT_INVALID_INPUT


def _stdout_closed() -> bool:
    """Whether standard output is a pipe whose reader has gone (Linux reports POLLERR on
    the writing end then), as opposed to a device's socket that broke."""
    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in poller.poll(0))
    except (AttributeError, OSError, ValueError):
        return False


_INPUT_OS_ERRORS = (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)


def _device_errors() -> tuple[type[BaseException], ...]:
    """The errors of a device that fails (imported when one is raised: a command that can
    raise them has imported their modules already)."""
    from drivers.interfaces import LinkError
    from service.control.calibration import CalibrationError
    from service.control.registration import RegistrationError

    return (LinkError, CalibrationError, RegistrationError)


if __name__ == "__main__":
    sys.exit(main())
