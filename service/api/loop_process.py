"""The servo loop in its own OS process, and the server process's proxy of it.

``contiq serve`` (and a hardware ``contiq run``) start the loop in a child process with the
'spawn' context: a fresh interpreter that builds its own plant and loop with the one builder
from the validated scenario, and runs the service's :class:`~service.api.engine.Engine`
(command application, the state machine, motion, events) and nothing else: no HTTP, no
JSON, no Rerun encoding. The server's threads and the telemetry logger live in the parent
and share no interpreter lock with the loop.

Channels (docs/architecture.md says why these):

* commands, parent → loop: a ``multiprocessing`` pipe the loop polls with ``poll(0)`` once
  per cycle (never waits on it). Moves and constraint changes are planned in the parent
  (the IK reachability checks are the expensive part); only the planned result crosses.
* state, loop → parent: one shared-memory slot with a sequence number (a seqlock): the
  loop writes the newest snapshot every cycle without waiting for anybody; a reader copies
  it and retries if the number changed meanwhile. Readers never hold the writer.
* everything else, loop → parent (command answers, events, the tuning log, log lines,
  timing stats, telemetry records): one socket the loop writes *non-blocking* into a
  bounded buffer. Telemetry records are dropped (and counted) when the buffer is full;
  the rest is small and rare and is kept until the parent reads it.

The loop process asks for a real-time scheduling class (SCHED_FIFO), locked memory
(``mlockall``) and, when real-time scheduling was granted, a CPU of its own; it says what
was granted and what refused in its events and its log, and runs on either way. After
start-up it freezes the objects it built out of the garbage collector, disables automatic
collection and collects the young generations itself in idle time between cycles.

A loop process that dies or stops cycling for ``serve.loop_stall_s`` is a FAULT the service
reports (operating_state FAULT with the reason, commands 503); a hung one is killed, so it
cannot come back commanding (on hardware the board's watchdog holds the motors meanwhile).
SIGTERM/SIGINT reach the loop process directly (the parent forwards them at once): it
brakes to rest from its next cycle, disables and exits, whatever the HTTP side is doing.
"""

from __future__ import annotations

import contextlib
import logging
import marshal
import multiprocessing as mp
import os
import pickle
import signal
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np
from numpy.typing import NDArray

import kinematics
from service.api.engine import (
    EVENTS_KEPT,
    CommandError,
    Engine,
    MovePlanner,
    Snapshot,
)
from service.api.models import Stats, TuningEvent
from service.config import build
from service.config.scenario import Scenario
from service.config.serve import ServeSettings
from service.control.safety import SafetyParams
from service.control.state import OperatingState
from service.rt import (
    Outbox,
    OutboxLog,
    RecordBatcher,
    decode_record,
    encode_record,
    freeze_gc,
    idle_gc,
    read_frames,
    request_realtime,
)

Array = NDArray[np.float64]
log = logging.getLogger("contiq.api")

#: Bytes of the shared snapshot slot (a snapshot is ~1-2 kB; the move's info and the
#: constraints are the variable part).
SNAPSHOT_BYTES = 256 * 1024
#: How often (s) the loop process sends its timing statistics.
STATS_EVERY_S = 0.1
#: How long (s) a stopping loop brakes at most before it disables regardless.
BRAKE_MAX_S = 5.0

_SEQ = struct.Struct("<QQ")


class LoopProcessError(OSError):
    """The loop process could not start (its plant, devices or calibration failed)."""


# --- the snapshot slot (a seqlock in shared memory) ---------------------------------------


class SnapshotSlot:
    """One writer, many readers, no lock: the writer makes the sequence number odd, writes,
    makes it even; a reader that saw an odd number or a change retries. (CPython writes
    the header and the data as separate stores in program order; on x86 they become
    visible in that order too.)"""

    def __init__(self, shm: SharedMemory) -> None:
        self.shm = shm
        buf = shm.buf
        assert buf is not None
        self.buf: memoryview = buf
        self.capacity = len(buf) - _SEQ.size
        self.seq = 0
        self.too_big = 0

    def write(self, data: bytes) -> bool:
        n = len(data)
        if n > self.capacity:
            self.too_big += 1
            return False
        buf = self.buf
        self.seq += 1
        struct.pack_into("<Q", buf, 0, self.seq)
        struct.pack_into("<Q", buf, 8, n)
        buf[_SEQ.size : _SEQ.size + n] = data
        self.seq += 1
        struct.pack_into("<Q", buf, 0, self.seq)
        return True

    def read(self) -> tuple[int, bytes] | None:
        """(sequence number, data) of a consistent copy; None before the first write, or if
        the writer stayed mid-write through 1000 quick retries (held off, by another of its
        threads or by the machine: the caller falls back on the copy it has)."""
        buf = self.buf
        if len(buf) < _SEQ.size:  # released (the service is shutting down)
            return None
        for _ in range(1000):
            s1, n = _SEQ.unpack_from(buf, 0)
            if s1 == 0:
                return None
            if s1 & 1 or n > self.capacity:
                time.sleep(0)
                continue
            data = bytes(buf[_SEQ.size : _SEQ.size + n])
            if struct.unpack_from("<Q", buf, 0)[0] == s1:
                return s1, data
        return None


# --- snapshot encoding (fast: marshal of plain values, arrays as bytes) -------------------

_NAN3 = np.full(3, np.nan)


class SnapshotEncoder:
    """Encodes snapshots, pickling the pydantic parts (motion, constraints, gains) only when
    they change (they are immutable: a change is a new object)."""

    def __init__(self) -> None:
        self._cache: dict[str, tuple[Any, bytes]] = {}

    def _blob(self, name: str, obj: Any) -> bytes:
        hit = self._cache.get(name)
        if hit is not None and hit[0] is obj:
            return hit[1]
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        self._cache[name] = (obj, data)
        return data

    def encode(self, s: Snapshot) -> bytes:
        extra = np.concatenate(
            (
                s.goal_mm,
                _NAN3 if s.last_meas_mm is None else s.last_meas_mm,
                _NAN3 if s.true_tip_mm is None else s.true_tip_mm,
            )
        ).astype(np.float64, copy=False)
        return marshal.dumps(
            (
                encode_record(s.record),
                s.busy,
                s.homed,
                s.fault_reason,
                s.mode,
                self._blob("motion", s.motion),
                self._blob("constraints", s.constraints),
                s.constraints_version,
                self._blob("gains", s.gains),
                s.stream_id,
                s.stream_status,
                s.last_meas_mm is not None,
                s.true_tip_mm is not None,
                extra.tobytes(),
            )
        )


class SnapshotDecoder:
    def __init__(self) -> None:
        self._cache: dict[str, tuple[bytes, Any]] = {}

    def _obj(self, name: str, data: bytes) -> Any:
        hit = self._cache.get(name)
        if hit is not None and hit[0] == data:
            return hit[1]
        obj = pickle.loads(data)
        self._cache[name] = (data, obj)
        return obj

    def decode(self, data: bytes) -> Snapshot:
        t = marshal.loads(data)
        extra = np.frombuffer(t[13], dtype=np.float64)
        return Snapshot(
            record=decode_record(t[0]),
            busy=t[1],
            homed=t[2],
            fault_reason=t[3],
            mode=t[4],
            goal_mm=extra[0:3],
            motion=self._obj("motion", t[5]),
            constraints=self._obj("constraints", t[6]),
            constraints_version=t[7],
            gains=self._obj("gains", t[8]),
            stream_id=t[9],
            stream_status=t[10],
            last_meas_mm=extra[3:6] if t[11] else None,
            true_tip_mm=extra[6:9] if t[12] else None,
        )


# --- the loop process -----------------------------------------------------------------------


def _child_main(
    sc: Scenario,
    settings: ServeSettings,
    cmd_conn: Connection,
    out_sock: socket.socket,
    shm_name: str,
    with_telemetry: bool,
) -> None:
    stop_signal: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        stop_signal.append(signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # The simulated plant's own thread shares this interpreter: hand the lock over often
    # (the default 5 ms would let it hold a 2 ms loop off for a whole interval).
    sys.setswitchinterval(settings.switch_interval_s)
    outbox = Outbox(out_sock)
    log = logging.getLogger("contiq.api")
    log.handlers = [OutboxLog(outbox)]
    log.propagate = False
    log.setLevel(logging.INFO)
    shm = SharedMemory(name=shm_name)
    slot = SnapshotSlot(shm)
    try:
        sink = RecordBatcher(outbox) if with_telemetry else None
        try:
            engine = Engine(sc, settings, None, sink)
        except BaseException as exc:
            outbox.put(("error", f"{exc}"))
            outbox.flush_blocking(5.0)
            return
        # Asked for by this (the loop's) thread only, after the plant's own threads (the
        # simulator's stepper, the devices' readers) exist: they keep the normal class and
        # are then moved to its CPU one real-time priority below (request_realtime). A
        # simulator thread of equal real-time priority on the same CPU was seen to hold
        # the loop off for tens of ms (FIFO does not preempt an equal priority).
        grants = request_realtime(settings.loop_cpu, settings.loop_rt_priority)
        engine.design = "process"
        engine.realtime = grants
        for line in grants:
            log.info("loop process %d: %s", os.getpid(), line)
        engine._event("loop_process", pid=os.getpid(), realtime=grants)
        outbox.put(
            (
                "init",
                {
                    "params": engine.params,
                    "safety": engine.loop.safety,
                    "n_sides": engine.n_sides,
                    "period_s": engine.period_s,
                    "feedback_source": engine.feedback_source,
                    "M": engine.loop.M,
                    "ceilings": engine.ceilings,
                    "workspace_center_mm": engine.workspace_center_mm,
                    "registration": engine.loop.registration,
                    "pid": os.getpid(),
                    "realtime": grants,
                },
            )
        )
        _child_loop(engine, cmd_conn, outbox, slot, sink, stop_signal)
    finally:
        slot.buf = memoryview(b"")  # release the export before closing the mapping
        shm.close()


def _child_loop(
    engine: Engine,
    cmd_conn: Connection,
    outbox: Outbox,
    slot: SnapshotSlot,
    sink: RecordBatcher | None,
    stop_signal: list[int],
) -> None:
    loop = engine.loop
    clock = engine.plant.clock
    period = engine.period_s
    enc = SnapshotEncoder()
    answers: list[tuple[Any, ...]] = []
    sent_event = 0
    tuning_seen: TuningEvent | None = None
    next_stats = 0.0
    stopping: str | None = None
    brake_until = 0.0
    disabled = False

    def answer_to(req_id: int) -> Callable[[Future[Any]], None]:
        def done(fut: Future[Any]) -> None:
            exc = fut.exception()
            if exc is None:
                answers.append(("answer", req_id, True, fut.result()))
            elif isinstance(exc, CommandError):
                answers.append(("answer", req_id, False, (exc.status, exc.reason)))
            else:
                answers.append(("answer", req_id, False, (500, str(exc))))

        return done

    # Warmed up (the builder ran the loop's numerics once). The full collection before the
    # freeze pauses the command stream (tens of ms): hold first (a board left tracking by
    # a motion calibration would trip its watchdog); the first cycle's command resumes.
    engine.plant.hold()
    freeze_gc()
    loop.start_schedule()
    cycles = 0
    try:
        while True:
            # 1. commands (never waiting); a closed pipe means the parent is gone: stop.
            try:
                while cmd_conn.poll(0):
                    msg = cmd_conn.recv()
                    if msg[0] == "cmd":
                        _, req_id, kind, payload = msg
                        fut: Future[Any] | None = None
                        if req_id is not None:
                            fut = Future()
                            fut.add_done_callback(answer_to(req_id))
                        engine.enqueue(kind, payload, fut)
                    elif msg[0] == "stop" and stopping is None:
                        stopping = str(msg[1])
            except (EOFError, OSError):
                if stopping is None:
                    stopping = "the server process is gone"
            if stop_signal and stopping is None:
                stopping = f"signal {signal.Signals(stop_signal[0]).name}"
            if stopping is not None and brake_until == 0.0:
                # Brake to rest from this very cycle (halt is applied before it runs).
                engine.enqueue("halt", None, None)
                brake_until = clock.now_s() + BRAKE_MAX_S
                log.info("loop process: stopping (%s): braking to rest", stopping)
            elif stopping is not None and not disabled:
                if engine._mode == "hold" or clock.now_s() > brake_until:
                    engine.enqueue("state", "disable", None)
                    disabled = True
            elif disabled:
                break
            # 2. the cycle
            engine.cycle()
            cycles += 1
            slot.write(enc.encode(engine.snapshot))
            # 3. what the parent should know, in order: events and tuning before answers
            if engine.last_event_seq != sent_event:
                new = engine.events_since(sent_event)
                sent_event = engine.last_event_seq
                outbox.put(("events", new))
            if engine._tuning and engine._tuning[-1] is not tuning_seen:
                tuning_seen = engine._tuning[-1]
                outbox.put(("tuning", list(engine._tuning)))
            if answers:
                for a in answers:
                    outbox.put(a)
                answers.clear()
            now = clock.now_s()
            if now >= next_stats and loop.next_slot_s() - now > 0.5 * period:
                # Only with time to spare: the histograms' percentiles cost ~0.1-0.3 ms.
                next_stats = now + STATS_EVERY_S
                st = engine.stats().model_copy(update={"telemetry_dropped": outbox.dropped})
                outbox.put(("stats", st))
                if sink is not None:
                    sink.send()
            outbox.flush()
            # 4. garbage collection only in idle time, never inside a cycle
            idle_gc(cycles, loop.next_slot_s() - clock.now_s(), period)
            loop.wait_next()
    finally:
        if sink is not None:
            sink.send()
        st = engine.stats().model_copy(update={"telemetry_dropped": outbox.dropped})
        outbox.put(("stats", st))
        if engine.last_event_seq != sent_event:
            outbox.put(("events", engine.events_since(sent_event)))
        try:
            engine.plant.close()
        finally:
            outbox.put(("stopped", stopping or "ended"))
            outbox.flush_blocking(2.0)


# --- the server process's proxy -------------------------------------------------------------


class ProcessEngine(MovePlanner):
    """What the server talks to when the loop runs in its own process: the same interface
    as :class:`Engine` (submit → Future, post, snapshot, stats, events, planning), with the
    loop behind the channels above. Construction starts the loop process and waits until
    it has built its plant and loop (raises :class:`LoopProcessError` if it could not)."""

    period_s: float
    feedback_source: str
    registration: Array
    realtime: list[str]
    pid: int
    _M: Array
    _safety: SafetyParams

    def __init__(self, sc: Scenario, settings: ServeSettings, telemetry: Any = None) -> None:
        self.scenario = sc
        self.settings = settings
        self.telemetry = telemetry
        self.design = "process"
        self.error: BaseException | None = None
        self._lock = threading.Lock()
        self._pending: dict[int, Future[Any]] = {}
        self._next_req = 1
        self._events: deque[dict[str, Any]] = deque(maxlen=EVENTS_KEPT)
        self._event_seq = 0
        self._tuning: list[TuningEvent] = []
        self._stats: Stats | None = None
        self._dead: str | None = None
        self._stopping = False
        self._stopped = threading.Event()
        self._init: dict[str, Any] | None = None
        self._init_error: str | None = None
        self._ready = threading.Event()
        self._decoder = SnapshotDecoder()
        self._cached: tuple[int, Snapshot] | None = None
        self._last_seq = 0
        self._last_seq_t = time.monotonic()
        self._shm = SharedMemory(create=True, size=SNAPSHOT_BYTES)
        self._slot = SnapshotSlot(self._shm)
        ctx = mp.get_context("spawn")
        cmd_recv, self._cmd = ctx.Pipe(duplex=False)
        parent_sock, child_sock = socket.socketpair()
        self._sock = parent_sock
        self.proc = ctx.Process(
            target=_child_main,
            args=(sc, settings, cmd_recv, child_sock, self._shm.name, telemetry is not None),
            name="contiq-loop",
            daemon=True,
        )
        self.proc.start()
        cmd_recv.close()
        child_sock.close()
        self._reader = threading.Thread(target=self._read, name="contiq-loop-reader", daemon=True)
        self._reader.start()
        deadline = time.monotonic() + settings.loop_start_timeout_s
        while not self._ready.wait(0.05):
            if self._init_error is not None or not self.proc.is_alive():
                break
            if time.monotonic() > deadline:
                break
        if self._init is None:
            why = self._init_error or (
                f"the loop process exited (code {self.proc.exitcode})"
                if not self.proc.is_alive()
                else f"the loop process did not start in {settings.loop_start_timeout_s:g} s"
            )
            self._terminate()
            raise LoopProcessError(why)
        init = self._init
        self.params = init["params"]
        self._safety = init["safety"]
        self.n_sides = int(init["n_sides"])
        self.period_s = float(init["period_s"])
        self.feedback_source = str(init["feedback_source"])
        self._M = np.asarray(init["M"], dtype=float)
        self.ceilings = init["ceilings"]
        self.workspace_center_mm = np.asarray(init["workspace_center_mm"], dtype=float)
        self.registration = np.asarray(init["registration"], dtype=float)
        self.realtime = list(init["realtime"])
        self.pid = int(init["pid"])
        self._monitor: threading.Thread | None = None

    # --- lifecycle -------------------------------------------------------------------------

    def start(self, timeout_s: float = 10.0) -> None:
        """Wait for the loop's first snapshot, then watch the process (dead or hung →
        FAULT)."""
        self._keep_first_snapshot(timeout_s)
        self._last_seq_t = time.monotonic()
        self._monitor = threading.Thread(target=self._watch, name="contiq-loop-watch", daemon=True)
        self._monitor.start()

    def _keep_first_snapshot(self, timeout_s: float) -> None:
        """Wait for the loop's first consistent snapshot and keep it: every request the
        server answers comes after this, so a reader that finds the writer mid-write
        always has a snapshot to fall back on (with none, that read as "no cycle yet")."""
        deadline = time.monotonic() + timeout_s
        while (got := self._slot.read()) is None:
            if self._dead is not None or not self.proc.is_alive():
                raise RuntimeError(f"the servo loop failed: {self._dead or 'exited'}")
            if time.monotonic() > deadline:
                raise RuntimeError("the servo loop did not start")
            time.sleep(0.01)
        self._cached = (got[0], self._decoder.decode(got[1]))

    def forward_signal(self, signum: int) -> None:
        """Hand a shutdown signal straight to the loop process (it brakes from its next
        cycle, whatever this process is busy with)."""
        self._stopping = True
        with contextlib.suppress(ProcessLookupError, OSError):
            if self.proc.pid is not None and self.proc.is_alive():
                os.kill(self.proc.pid, signum)

    def shutdown(self, stop_timeout_s: float = 3.0) -> None:
        """Ask the loop to brake to rest, disable and exit; wait for it; release the
        channels; flush telemetry. Idempotent."""
        self._stopping = True
        if self.proc.is_alive():
            with contextlib.suppress(OSError, ValueError), self._lock:
                self._cmd.send(("stop", "service stopping"))
            self.proc.join(BRAKE_MAX_S + stop_timeout_s)
        self._terminate()
        for name in ("flush", "close"):
            fn = getattr(self.telemetry, name, None)
            if callable(fn):
                fn()

    def _terminate(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2.0)
        self._reader.join(2.0)
        with contextlib.suppress(OSError):
            self._sock.close()
        with contextlib.suppress(OSError):
            self._cmd.close()
        self._slot.buf = memoryview(b"")
        with contextlib.suppress(OSError, BufferError):
            self._shm.close()
        with contextlib.suppress(OSError, FileNotFoundError):
            self._shm.unlink()
        self._fail_pending(self._dead or "the servo loop stopped")

    @property
    def alive(self) -> bool:
        return self._dead is None and self.proc.is_alive()

    # --- the channels ------------------------------------------------------------------------

    def _read(self) -> None:
        read_frames(self._sock, self._on_message)
        # The socket closed: the loop process has ended (or died).
        self._stopped.set()

    def _on_message(self, msg: Any) -> None:
        kind = msg[0]
        if kind == "answer":
            _, req_id, ok, value = msg
            with self._lock:
                fut = self._pending.pop(req_id, None)
            if fut is not None and not fut.done():
                if ok:
                    fut.set_result(value)
                else:
                    fut.set_exception(CommandError(int(value[0]), str(value[1])))
        elif kind == "events":
            for ev in msg[1]:
                self._events.append(ev)
                self._event_seq = max(self._event_seq, int(ev["seq"]))
                self._telemetry_event(ev)
        elif kind == "records":
            sink = self.telemetry
            if sink is not None:
                for t in msg[1]:
                    sink.submit(decode_record(t))
        elif kind == "stats":
            self._stats = msg[1]
        elif kind == "tuning":
            self._tuning = list(msg[1])
        elif kind == "log":
            log.log(int(msg[1]), "%s", msg[2])
        elif kind == "init":
            self._init = msg[1]
            self._ready.set()
        elif kind == "error":
            self._init_error = str(msg[1])
            self._ready.set()
        elif kind == "stopped":
            log.info("loop process stopped: %s", msg[1])

    def _telemetry_event(self, ev: dict[str, Any]) -> None:
        fn = getattr(self.telemetry, "log_event", None)
        if not callable(fn) or ev.get("kind") != "state":
            return
        state = str(ev.get("state"))
        level = {"FAULT": "ERROR", "PAUSED": "WARN"}.get(state, "INFO")
        reason = ev.get("reason")
        fn(float(ev["t_s"]), f"{state}: {reason}" if reason else state, level)

    def _watch(self) -> None:
        """A dead loop process, or one that stopped cycling, is a FAULT (a hung one is
        killed: it must not come back commanding while the service reports FAULT)."""
        while self._dead is None:
            time.sleep(0.02)
            if self._stopping:
                return
            if not self.proc.is_alive():
                code = self.proc.exitcode
                self._die(f"the loop process exited unexpectedly (exit code {code})")
                return
            got = self._slot.read()
            now = time.monotonic()
            if got is not None and got[0] != self._last_seq:
                self._last_seq, self._last_seq_t = got[0], now
            elif now - self._last_seq_t > self.settings.loop_stall_s:
                stalled = now - self._last_seq_t
                self._die(f"the loop process is hung (no cycle for {stalled:.2f} s); stopped it")
                with contextlib.suppress(OSError):
                    self.proc.kill()
                return

    def _die(self, reason: str) -> None:
        self._dead = reason
        self.error = RuntimeError(reason)
        self._event_seq += 1
        snap = self._cached[1] if self._cached is not None else None
        ev = {
            "seq": self._event_seq,
            "t_s": round(snap.record.t_s, 6) if snap is not None else 0.0,
            "kind": "state",
            "state": "FAULT",
            "reason": reason,
        }
        self._events.append(ev)
        self._telemetry_event(ev)
        log.error("servo loop: %s", reason)
        self._fail_pending(reason)

    def _fail_pending(self, reason: str) -> None:
        with self._lock:
            pending = list(self._pending.values())
            self._pending.clear()
        for fut in pending:
            if not fut.done():
                fut.set_exception(CommandError(503, f"the servo loop is not running: {reason}"))

    # --- the API side ----------------------------------------------------------------------

    def submit(self, kind: str, payload: Any) -> Future[Any]:
        fut: Future[Any] = Future()
        if not self.alive:
            why = self._dead or "stopped"
            fut.set_exception(CommandError(503, f"the servo loop is not running: {why}"))
            return fut
        if kind == "reset_stats":

            def fresh(f: Future[Any]) -> None:
                if f.exception() is None:
                    self._stats = f.result()

            fut.add_done_callback(fresh)
        if kind == "fixtures":
            upd = payload

            def redraw(f: Future[Any]) -> None:
                # The Rerun sink lives in this process: it draws what the loop now enforces.
                draw = getattr(self.telemetry, "log_fixtures", None)
                if f.exception() is None and callable(draw):
                    draw(build.fixture_set(list(upd.fixtures), self.params))

            fut.add_done_callback(redraw)
        if kind == "constraints":
            plan = payload

            def adopt(f: Future[Any]) -> None:
                # The planner's model follows the limits the loop now enforces.
                if f.exception() is None:
                    self.params = plan.params

            fut.add_done_callback(adopt)
        with self._lock:
            req = self._next_req
            self._next_req += 1
            self._pending[req] = fut
            try:
                self._cmd.send(("cmd", req, kind, payload))
            except (OSError, ValueError) as exc:
                self._pending.pop(req, None)
                fut.set_exception(CommandError(503, f"the servo loop is not running: {exc}"))
        return fut

    def post(self, kind: str, payload: Any) -> None:
        if not self.alive:
            return
        with contextlib.suppress(OSError, ValueError), self._lock:
            self._cmd.send(("cmd", None, kind, payload))

    @property
    def snapshot(self) -> Snapshot:
        got = self._slot.read() if self._shm is not None else None
        cached = self._cached
        if got is None:
            if cached is None:
                raise CommandError(503, "the servo loop has not run a cycle yet")
            snap = cached[1]
        elif cached is not None and cached[0] == got[0]:
            snap = cached[1]
        else:
            snap = self._decoder.decode(got[1])
            self._cached = (got[0], snap)
        if self._dead is not None:
            return self._faulted(snap, self._dead)
        return snap

    @staticmethod
    def _faulted(snap: Snapshot, reason: str) -> Snapshot:
        """The last snapshot as the API must show it once the loop is gone: FAULT."""
        motion = snap.motion
        if motion is not None and motion.status in ("active", "paused"):
            motion = motion.model_copy(update={"status": "interrupted", "reason": reason})
        return Snapshot(
            record=snap.record._replace(state=OperatingState.FAULT),
            busy=False,
            homed=snap.homed,
            fault_reason=reason,
            mode="hold",
            goal_mm=snap.goal_mm,
            motion=motion,
            constraints=snap.constraints,
            constraints_version=snap.constraints_version,
            gains=snap.gains,
            stream_id=None,
            stream_status=None,
            last_meas_mm=snap.last_meas_mm,
            true_tip_mm=snap.true_tip_mm,
        )

    def _safety_now(self) -> SafetyParams:
        return self._safety

    def chi_from_motors(self, motors: Array | None) -> Array | None:
        if motors is None:
            return None
        out: Array = np.linalg.solve(self._M, np.asarray(motors, dtype=float))
        return out

    def stream_holder(self, sid: int) -> bool:
        return self.alive and self.snapshot.stream_id == sid

    def stats(self) -> Stats:
        st = self._stats
        if st is None:
            raise CommandError(503, "the servo loop has not reported yet")
        return st

    def tuning_log(self) -> list[TuningEvent]:
        return list(self._tuning)

    def events_since(self, seq: int) -> list[dict[str, Any]]:
        return [e for e in list(self._events) if e["seq"] > seq]

    @property
    def last_event_seq(self) -> int:
        return self._event_seq

    def backbone_mm(self, chi: Array) -> Array:
        out: Array = kinematics.backbone_points_chi(self.params, chi)
        return out


ServiceEngine = Engine | ProcessEngine
