"""Run one scenario and summarise it (``contiq run``): on the built-in simulator in
lock-step, or on the devices of its [hardware] section on the wall clock. The loop comes
from the one builder (service.config.build), as it does for ``contiq serve``."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import pickle
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.board.link import LinkStats
from drivers.interfaces import LinkError
from service.api.motion import StopReference
from service.config import build
from service.config.scenario import FaultEvent, Scenario
from service.config.serve import ServeSettings
from service.control.controllers import QPController
from service.control.loop import CycleRecord, ServoLoop, TelemetrySink
from service.control.state import OperatingState
from service.fixture_metrics import FixtureMeter
from service.provenance import provenance, utc_now
from service.rt import (
    GcTimer,
    Outbox,
    RemoteRunSink,
    decode_record,
    freeze_gc,
    idle_gc,
    read_frames,
    request_realtime,
)
from service.telemetry import RerunTelemetry, open_telemetry, params_from_scenario

Array = NDArray[np.float64]

#: After a signal's brake reaches rest, the loop holds this long before the run ends (s).
BRAKE_SETTLE_S = 0.1


class _Interrupt:
    """SIGTERM and SIGINT during a run: noted (the loop brakes to rest, holds and ends with
    its summary), installed only in the main thread and restored afterwards."""

    def __init__(self) -> None:
        self.signum: int | None = None

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}

        def note(signum: int, frame: object) -> None:
            self.signum = signum

        for s in old:
            signal.signal(s, note)
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)


#: How long the loop watches the tracker before enabling (s): in lock-step simulation, and
#: on the wall clock (the devices' first frames and the link's handshake settle).
SYNC_S = 0.1
SYNC_HW_S = 0.3


def _stats(values: list[float] | Array) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"mean": float("nan"), "max": float("nan"), "rms": float("nan")}
    return {
        "mean": float(a.mean()),
        "max": float(a.max()),
        "rms": float(np.sqrt(np.mean(a**2))),
    }


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else 0.0


@dataclass
class RunTrace:
    """Per-cycle and per-frame arrays of one run, for reports and figures (mm, s)."""

    t_s: list[float] = field(default_factory=list)
    p_d_mm: list[Array] = field(default_factory=list)
    p_true_mm: list[Array] = field(default_factory=list)
    in_window: list[bool] = field(default_factory=list)
    meas_t_s: list[float] = field(default_factory=list)
    meas_mm: list[Array] = field(default_factory=list)
    meas_err_mm: list[float] = field(default_factory=list)
    segment_label: list[str] = field(default_factory=list)
    p_cmd_mm: list[Array] = field(default_factory=list)  # model tip of the commanded χ
    motors_cmd: list[Array] = field(default_factory=list)  # the motor setpoints sent


@dataclass
class RunResult:
    summary: dict[str, Any]
    trace: RunTrace


def _apply_fault(robot: Any, loop: ServoLoop, ev: FaultEvent, t: float) -> None:
    if ev.kind == "load":
        assert ev.value is not None  # the schema requires it
        robot.set_tip_load_g(float(ev.value))
    elif ev.kind == "latency":
        assert ev.value is not None
        robot.set_tracker_latency_s(float(ev.value) * 1e-3)
    elif ev.kind == "tracker_dropout":
        robot.set_tracker_occluded(True)
    elif ev.kind == "tracker_outliers":
        assert ev.value is not None
        robot.set_tracker_outlier_rate(float(ev.value))
    elif ev.kind == "link_loss":
        robot.link.close()
    elif ev.kind == "motor_reversed":
        assert ev.value is not None
        robot.set_motor_reversed(int(ev.value))
    elif ev.kind == "transmission_slip":
        assert ev.value is not None
        robot.set_transmission_slipped(int(ev.value))


def _end_fault(robot: Any, ev: FaultEvent) -> None:
    if ev.kind == "tracker_dropout":
        robot.set_tracker_occluded(False)
    elif ev.kind == "tracker_outliers":
        robot.set_tracker_outlier_rate(0.0)


def run_scenario(
    sc: Scenario,
    telemetry: TelemetrySink | None = None,
    progress: Callable[[float], None] | None = None,
) -> RunResult:
    """Build the simulator and the loop from ``sc``, run the trajectory, measure.

    ``telemetry``: a sink for the cycle records; when None and the scenario's
    ``[telemetry]`` section asks for a sink, a Rerun recording is opened for this run and
    closed (drained, flushed) at its end, also when the run fails. The summary then has a
    ``telemetry`` key (records submitted, logged, dropped). Its ``provenance`` names the
    seed, the code version, the validated scenario's hash and the start time."""
    started_utc = utc_now()
    res = _run_with_telemetry(sc, telemetry, progress)
    res.summary["provenance"] = provenance(sc, started_utc)
    return res


def _run_with_telemetry(
    sc: Scenario,
    telemetry: TelemetrySink | None,
    progress: Callable[[float], None] | None,
) -> RunResult:
    if telemetry is None:
        own = open_telemetry(params_from_scenario(sc), build.manipulator_params(sc))
        if own is not None:
            with own:
                res = _run(sc, own, progress)
            res.summary["telemetry"] = own.counts()
            return res
    return _run(sc, telemetry, progress)


def _run(
    sc: Scenario,
    telemetry: TelemetrySink | None,
    progress: Callable[[float], None] | None,
) -> RunResult:
    if sc.hardware is not None:
        # On the wall clock the loop runs in its own process, beside nothing else; a
        # lock-step simulation needs none (nothing shares its time, and it stays
        # deterministic in this process).
        return _run_in_process(sc, telemetry, progress)
    plant = build.open_plant(sc)
    try:
        return _run_on(sc, plant, telemetry, progress)
    finally:
        plant.close()


def _run_in_process(
    sc: Scenario,
    telemetry: TelemetrySink | None,
    progress: Callable[[float], None] | None,
) -> RunResult:
    """A hardware run in a spawned loop process: its records, state changes and reference
    come back for the Rerun recording here, SIGTERM/SIGINT are handed to it at once (it
    brakes to rest and ends with its summary), and its result is returned as from an
    in-process run. A loop process that dies is an error naming its exit code."""
    ctx = mp.get_context("spawn")
    mine, theirs = socket.socketpair()
    proc = ctx.Process(
        target=_run_child,
        args=(sc, theirs, telemetry is not None, progress is not None),
        name="contiq-loop",
        daemon=True,
    )
    proc.start()
    theirs.close()
    got: dict[str, Any] = {}

    def on_message(msg: Any) -> None:
        kind = msg[0]
        if kind == "records" and telemetry is not None:
            for t in msg[1]:
                telemetry.submit(decode_record(t))
        elif kind in ("attach", "registration", "reference", "events"):
            _remote_telemetry(telemetry, msg)
        elif kind == "progress" and progress is not None:
            progress(float(msg[1]))
        elif kind == "log":
            print(f"contiq run: {msg[2]}", file=sys.stderr)
        elif kind in ("result", "error"):
            got[kind] = msg[1]

    def forward(signum: int, frame: object) -> None:
        with contextlib.suppress(OSError):
            if proc.pid is not None:
                os.kill(proc.pid, signum)

    main = threading.current_thread() is threading.main_thread()
    old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)} if main else {}
    for s in old:
        signal.signal(s, forward)
    try:
        read_frames(mine, on_message)
        proc.join()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        mine.close()
        if proc.is_alive():
            proc.kill()
            proc.join()
    if "error" in got:
        raise got["error"]
    if "result" not in got:
        raise RuntimeError(f"the loop process died (exit code {proc.exitcode})")
    res: RunResult = got["result"]
    if isinstance(telemetry, RerunTelemetry):
        telemetry.drain()
        res.summary["telemetry"] = {**res.summary.get("telemetry", {}), **telemetry.counts()}
    return res


def _remote_telemetry(telemetry: Any, msg: Any) -> None:
    kind = msg[0]
    if kind == "attach" and hasattr(telemetry, "attach_remote"):
        telemetry.attach_remote(msg[1], msg[2], msg[3])
    elif kind == "registration" and hasattr(telemetry, "log_registration"):
        telemetry.log_registration(msg[1])
    elif kind == "reference" and hasattr(telemetry, "log_reference"):
        telemetry.log_reference(msg[1])
    elif kind == "events" and hasattr(telemetry, "log_event"):
        for t_s, text, level in msg[1]:
            telemetry.log_event(t_s, text, level)


def _run_child(
    sc: Scenario, sock: socket.socket, with_telemetry: bool, with_progress: bool
) -> None:
    """The loop process of a hardware run: real time asked for (and said), the devices
    opened here, the run, its result (or its error) sent back."""
    outbox = Outbox(sock)
    settings = ServeSettings()
    # The link's and the tracker's reader threads share this interpreter: hand the lock
    # over often (the default 5 ms would hold the loop off for a whole interval).
    sys.setswitchinterval(settings.switch_interval_s)
    grants: list[str] = []
    gc_timer: list[GcTimer] = []
    sink = RemoteRunSink(outbox) if with_telemetry else None

    def prog(x: float) -> None:
        outbox.put(("progress", x))

    def setup(loop: ServoLoop) -> None:
        # Built and warmed up: the collector and the channel work only in idle time. The
        # full collection before the freeze pauses the command stream (tens of ms) after
        # a motion calibration left the board tracking: hold first, the next command
        # resumes (else the board's watchdog trips).
        plant.hold()
        freeze_gc()
        # From here every collection is the loop's own idle-time one: timed for the summary.
        gc_timer.append(GcTimer())
        cycles = [0]

        def idle(slack_s: float) -> None:
            cycles[0] += 1
            idle_gc(cycles[0], slack_s, loop.loop.period_s)
            outbox.flush()

        loop.on_idle = idle

    try:
        plant = build.open_plant(sc)
        # Real time for this (the loop's) thread only after the devices' reader threads
        # exist (open_plant starts them: started from a real-time thread they would inherit
        # its priority and CPU), and before the build: a motion calibration there commands
        # the board at the loop's period for ~17 s, and in the normal class it was silent
        # for 23.6 ms once on the busy machine, past the board's 20 ms watchdog. The
        # collector out of it as well (a collection would stop the stream for as long as it
        # takes); the calibration's garbage is freed by reference counting meanwhile.
        freeze_gc()
        grants.extend(request_realtime(settings.loop_cpu, settings.loop_rt_priority))
        try:
            res = _run_on(sc, plant, sink, prog if with_progress else None, setup)
        finally:
            plant.close()
        res.summary["loop_process"] = {"pid": os.getpid(), "realtime": grants}
        if gc_timer:
            res.summary["loop_process"]["gc"] = gc_timer[0].summary()
        outbox.put(("result", res))
    except BaseException as exc:
        try:
            pickle.dumps(exc)
            err: BaseException = exc
        except Exception:
            err = RuntimeError(f"{type(exc).__name__}: {exc}")
        outbox.put(("error", err))
    outbox.flush_blocking(30.0)


def _run_on(
    sc: Scenario,
    plant: build.Plant,
    telemetry: TelemetrySink | None,
    progress: Callable[[float], None] | None,
    setup: Callable[[ServoLoop], None] | None = None,
) -> RunResult:
    """One run on ``plant``: the simulator in lock-step (truth and timed faults) or the
    devices of [hardware] on the wall clock (no truth: ``error_mm.true`` is NaN and the
    measured error, the tracker against the reference at each frame's acquisition time, is
    the accuracy figure). A link or tracker failure faults the loop; the run then ends and
    its summary and recording are kept."""
    robot = plant.robot
    # From before the build: the motion calibration runs there on the same clock, so its
    # simulated time and its wall time both count in `sim_speed`.
    wall0 = time.perf_counter()
    built = build.build_loop(sc, plant, telemetry)
    loop, params = built.loop, built.params
    if setup is not None:
        setup(loop)
    rerun_sink = telemetry if isinstance(telemetry, (RerunTelemetry, RemoteRunSink)) else None
    if rerun_sink is not None:
        rerun_sink.attach(loop)
        if robot is not None:
            rerun_sink.log_registration(plant.registration)
    trace = RunTrace()
    # Watch the tracker for a moment before enabling, so a closed loop starts from where the
    # tip really is (a loaded tip sags by many millimetres from the model's straight pose).
    loop.run_until(plant.clock.now_s() + (SYNC_HW_S if plant.realtime else SYNC_S))
    if plant.realtime and loop.state.state is not OperatingState.FAULT:
        # Planning and logging the reference pauses the command stream for longer than the
        # board's watchdog allows: hold explicitly; the loop's next command resumes.
        plant.hold()
    auto_hz = None
    if (
        sc.controller.loop == "closed"
        and sc.estimator.plant_hz_auto
        and sc.estimator.plant_hz > 0.0
        and loop.estimator.samples_used > 0
    ):
        # The static sag tells the loaded tip's natural frequency: ω_n ≈ √(g/δ).
        auto_hz = build.natural_frequency_from_sag_hz(
            loop.estimator.correction_mm, sc.estimator.gravity_dir
        )
        loop.set_plant_model(auto_hz)
        if isinstance(built.controller, QPController) and sc.controller.lead:
            t1, t2 = build.lead_terms(
                auto_hz, sc.estimator.plant_damping, sc.estimator.actuator_tau_s
            )
            built.controller.set_gains(lead_s=t1, lead2_s2=t2)
    ref = build.make_reference(sc, params, loop.feedback_tip())
    if rerun_sink is not None:
        rerun_sink.log_reference(ref)
    segment_at = getattr(ref, "segment_at", None)
    pending = sorted(sc.faults, key=lambda e: e.t_s)
    active: list[tuple[float, FaultEvent]] = []
    last_frame = -1

    braking = False  # after SIGTERM / SIGINT: the brake is not part of the statistics
    meter = (
        FixtureMeter(loop.fixtures, loop.loop.period_s)
        if loop.fixtures is not None and robot is not None
        else None
    )

    def on_record(rec: CycleRecord) -> None:
        nonlocal last_frame
        if robot is not None:
            t_ref = rec.t_s - loop.reference_t0_s
            label = segment_at(t_ref) if segment_at is not None else None
            in_window = label is None or label.kind != "approach"
            trace.t_s.append(rec.t_s)
            trace.p_d_mm.append(rec.p_d_mm)
            truth = robot.truth()
            trace.p_true_mm.append(np.asarray(truth.tip_mm, dtype=float))
            if rerun_sink is not None:
                rerun_sink.submit_truth(rec, truth.tip_mm, lambda: truth.backbone_mm)
            trace.p_cmd_mm.append(rec.p_model_mm)
            trace.motors_cmd.append(rec.motors)
            # The statistics are over the motion proper: a paused or faulted stretch is
            # not tracking (the reference runs on while the robot stands).
            trace.in_window.append(
                bool(in_window)
                and t_ref <= ref.duration_s
                and rec.state is OperatingState.ENABLED
                and not braking
            )
            trace.segment_label.append(label.label if label is not None else "")
            if meter is not None:
                meter.observe(
                    rec,
                    np.asarray(truth.tip_mm, dtype=float),
                    lambda: truth.backbone_mm,
                    trace.in_window[-1],
                    rec.state is OperatingState.ENABLED and not braking,
                )
        sample = loop.last_meas
        if sample is not None and sample.frame != last_frame and sample.position_mm is not None:
            last_frame = sample.frame
            t_then = sample.timestamp_s - loop.reference_t0_s
            lab = segment_at(t_then) if segment_at is not None else None
            if (
                (lab is None or lab.kind != "approach")
                and 0.0 <= t_then <= ref.duration_s
                and rec.state is OperatingState.ENABLED
                and not braking
            ):
                p_d_then, _, _ = ref.sample(t_then)
                trace.meas_t_s.append(sample.timestamp_s)
                trace.meas_mm.append(np.asarray(sample.position_mm, dtype=float))
                trace.meas_err_mm.append(float(np.linalg.norm(sample.position_mm - p_d_then)))

    loop.on_record = on_record
    if loop.state.state is not OperatingState.FAULT:
        loop.command("enable")
    loop.set_reference(ref)
    t_end = min(loop.reference_t0_s + ref.duration_s + sc.settle_s, sc.max_duration_s)
    clock = plant.clock
    # The loop keeps the schedule (and counts late and skipped cycles against it).
    t_next = loop.start_schedule()
    next_progress = 0.0
    interrupted = _Interrupt()
    with interrupted.installed():
        while t_next < t_end - 1e-12 and loop.state.state is not OperatingState.FAULT:
            now = clock.now_s()
            if interrupted.signum is not None and not braking:
                # SIGTERM / SIGINT: brake to rest along the path from this cycle on, then
                # hold and end with the summary (never just stop commanding mid-motion).
                braking = True
                p_b, v_b, a_b = loop.reference.sample(now - loop.reference_t0_s)
                stop = StopReference(
                    p_b, v_b, a_b, sc.trajectory.a_max_mm_s2, sc.trajectory.j_max_mm_s3
                )
                loop.set_reference(stop)
                t_end = now + stop.duration_s + BRAKE_SETTLE_S
            if braking:
                loop.run_cycle()
                t_next = loop.wait_next()
                continue
            if robot is not None:
                # [[faults]] t_s counts from the trajectory's start (the loop enabled), not from
                # the clock's zero: a motion calibration before it takes ~17 s.
                t_traj = now - loop.reference_t0_s
                while pending and pending[0].t_s <= t_traj:
                    ev = pending.pop(0)
                    _apply_fault(robot, loop, ev, now)
                    if ev.duration_s is not None:
                        active.append((now + ev.duration_s, ev))
                for item in [a for a in active if a[0] <= now]:
                    _end_fault(robot, item[1])
                    active.remove(item)
            loop.run_cycle()
            if loop.state.state is OperatingState.FAULT:
                break
            if progress is not None and now >= next_progress:
                progress(min(1.0, now / t_end))
                next_progress = now + 1.0
            # After a stall the missed slots are skipped and counted, never run in a burst.
            t_next = loop.wait_next()
    if braking and loop.state.state is not OperatingState.FAULT:
        plant.hold()
    wall = time.perf_counter() - wall0
    close_error: str | None = None
    try:
        plant.close()
    except (LinkError, OSError) as exc:
        # The run has happened: a device that fails to close must not lose its summary.
        close_error = f"closing the devices failed: {exc}"
    summary = summarise(sc, loop, trace, clock.now_s(), wall)
    if interrupted.signum is not None:
        summary["interrupted"] = signal.Signals(interrupted.signum).name
    if close_error is not None:
        summary["close_error"] = close_error
    # The origin of [[faults]] t_s and of the trace's reference time (clock time, s).
    summary["trajectory_t0_s"] = round(loop.reference_t0_s, 6)
    if robot is not None:
        # Faults the run ended before (a FAULT stopped it, or the start pose made the plan
        # shorter than validated): said, not dropped silently.
        index = {id(ev): i for i, ev in enumerate(sc.faults)}
        for ev in pending:
            summary["warnings"].append(
                {
                    "t_s": round(clock.now_s(), 4),
                    "message": f"faults.{index[id(ev)]} ({ev.kind} at {ev.t_s:g} s) not applied: "
                    "the run ended before it",
                }
            )
    if meter is not None:
        summary["fixtures"] = meter.summary()
    if built.calibration is not None:
        summary["calibration"] = built.calibration
    if auto_hz is not None:
        summary["estimator_plant_hz"] = round(auto_hz, 3)
    if loop.estimator.ident is not None:
        summary["identification"] = loop.estimator.ident.report()
        if loop.estimator.params.hunt_rate_mm_s > 0.0:
            since = loop.estimator.hunting_since_s
            summary["identification"]["hunting_since_s"] = (
                None if since is None else round(since, 3)
            )
    if plant.hardware is not None and sc.hardware is not None:
        link, tracker = plant.link, plant.tracker
        link_stats = getattr(link, "stats", None)
        if not isinstance(link_stats, LinkStats):
            link_stats = None
        summary["hardware"] = {
            "board": sc.hardware.board,
            "tracker": sc.hardware.tracker,
            "board_counters": dict(getattr(getattr(link, "stats", None), "last_board", {})),
            # The gaps between the board's POSITION commands as sent (calibration and loop;
            # t_s on the loop clock, the trajectory began at trajectory_t0_s): the board's
            # watchdog trips on one longer than hardware.board_watchdog_ms.
            "board_commands": link_stats.command_gaps() if link_stats is not None else {},
            "tracker_counts": dict(getattr(tracker, "counts", {})),
        }
    if rerun_sink is not None:
        rerun_sink.drain()
        summary["telemetry"] = rerun_sink.counts()
    return RunResult(summary, trace)


def smoothness(
    trace: RunTrace, period_s: float, motor_accel_rated: Array | None = None
) -> dict[str, Any]:
    """How smooth the command was, over the measured window (the approach move excluded),
    from one sample per cycle (period T):

    * the model tip of the commanded configuration p_k: commanded tip jerk ‖Δ³p‖/T³ (RMS,
      mm/s³) and acceleration ‖Δ²p‖/T² (max, mm/s²);
    * the motor setpoints sent m_k (compensation included): each motor's largest
      |Δ²m|/T² (rad/s², mm/s²), and with ``motor_accel_rated`` (the same units) the largest
      ratio to its rating and the cycles on which any motor's exceeded it.
    """
    nan = float("nan")
    out: dict[str, Any] = {"cmd_jerk_rms_mm_s3": nan, "cmd_accel_max_mm_s2": nan}
    p = np.asarray(trace.p_cmd_mm, dtype=float)
    mask = np.asarray(trace.in_window, dtype=bool)
    if len(p) < 4:
        return out
    jm = mask[3:] & mask[:-3]
    am = mask[2:] & mask[:-2]
    jerk = (np.linalg.norm(np.diff(p, n=3, axis=0), axis=1) / period_s**3)[jm]
    acc = (np.linalg.norm(np.diff(p, n=2, axis=0), axis=1) / period_s**2)[am]
    if jerk.size == 0 or acc.size == 0:
        return out
    out["cmd_jerk_rms_mm_s3"] = float(np.sqrt(np.mean(jerk**2)))
    out["cmd_accel_max_mm_s2"] = float(acc.max())
    if len(trace.motors_cmd) == len(p):
        m_acc = np.abs(np.diff(np.asarray(trace.motors_cmd, dtype=float), n=2, axis=0))[am]
        m_acc /= period_s**2
        out["cmd_motor_accel_max"] = [round(float(a), 3) for a in m_acc.max(axis=0)]
        if motor_accel_rated is not None:
            ratio = m_acc / np.asarray(motor_accel_rated, dtype=float)
            out["cmd_motor_accel_ratio_max"] = float(ratio.max())
            # (a bound met exactly, in floating point, is not above the rating)
            out["cmd_motor_accel_over_cycles"] = int((ratio.max(axis=1) > 1.0 + 1e-9).sum())
    return out


def _share(n: int, total: int) -> float:
    return round(n / total, 6) if total else 0.0


def holds_summary(loop: ServoLoop) -> dict[str, Any]:
    """Holds as a share of the ENABLED cycles, with their causes (cycles each)."""
    st = loop.stats
    n = sum(st.holds.values())
    return {
        "share": _share(n, st.enabled_cycles),
        "cycles": n,
        "causes": dict(sorted(st.holds.items())),
    }


def summarise(
    sc: Scenario, loop: ServoLoop, trace: RunTrace, sim_s: float, wall_s: float
) -> dict[str, Any]:
    mask = np.asarray(trace.in_window, dtype=bool)
    if trace.t_s:
        err = np.linalg.norm(np.asarray(trace.p_true_mm) - np.asarray(trace.p_d_mm), axis=1)
        # Only the motion proper: with no such cycle (paused during the approach) there is no
        # statistic, not one over the calibration and the standstill.
        err_w = err[mask]
    else:
        err_w = np.zeros(0)
    st = loop.stats
    faults = [
        {"t_s": round(ev.t_s, 4), "state": ev.state.value, "reason": ev.reason}
        for ev in loop.state.history
        if ev.state in (OperatingState.FAULT, OperatingState.PAUSED) and not ev.refused
    ]
    return {
        "name": sc.name,
        "controller": sc.controller.type,
        "loop": sc.controller.loop,
        "period_ms": sc.controller.period_ms,
        "error_mm": {"true": _stats(err_w), "measured": _stats(trace.meas_err_mm)},
        "violations": {k: int(v) for k, v in sorted(st.violations.items())},
        "smoothness": smoothness(
            trace, sc.controller.period_ms * 1e-3, np.asarray(loop.params.motor_accel_rated)
        ),
        "qp": {
            "status_counts": dict(sorted(st.status_counts.items())),
            "solve_us": {"p50": _pct(st.solve_us, 50), "p99": _pct(st.solve_us, 99)},
        },
        "cycle_us": {"p50": _pct(st.compute_us, 50), "p99": _pct(st.compute_us, 99)},
        "cycles": st.cycles,
        "enabled_cycles": st.enabled_cycles,
        "overruns": st.overruns,
        # Lateness against the schedule, gaps between cycles, late and skipped cycles (on
        # the wall clock; a lock-step run is never late).
        "timing": loop.timing.summary(loop.clock.now_s()),
        "holds": holds_summary(loop),
        "limited_share": _share(st.enabled_status.get("LIMITED", 0), st.enabled_cycles),
        "tracker_latency_max_ms": round(st.max_latency_ms, 3),
        "warnings": [{"t_s": round(t, 4), "message": m} for t, m in st.warnings],
        "tracker": dict(st.tracker_events),
        "state": loop.state.state.value,
        "faults": faults,
        # Every state change of the run, with its reason (as the service streams them).
        "events": [
            {"t_s": round(ev.t_s, 4), "state": ev.state.value, "reason": ev.reason}
            for ev in loop.state.history
            if not ev.refused
        ],
        "duration_s": float(sim_s),
        "wall_s": float(wall_s),
        "sim_speed": float(sim_s / wall_s) if wall_s > 0 else float("inf"),
    }
