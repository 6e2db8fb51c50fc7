"""What a servo loop in its own OS process needs, whoever runs it (``contiq serve``'s loop
process, a hardware ``contiq run``): real-time requests to the OS, a non-blocking channel to
the parent process, a telemetry sink that batches records into it, and garbage collection
kept out of the cycle. No numerics here and nothing the core imports."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import logging
import os
import pickle
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from service.control.loop import CycleRecord
from service.control.state import OperatingState

#: The loop → parent channel: telemetry records beyond this many bytes waiting are dropped.
OUTBOX_LIMIT_BYTES = 2 * 1024 * 1024
#: Telemetry records are sent in batches of at most this many cycles.
RECORD_BATCH = 10
#: Idle-time garbage collection: the young generation every this many cycles, the middle
#: one every GC_MID_EVERY, the old one every GC_OLD_EVERY (only with half a period to spare).
GC_YOUNG_EVERY = 20
GC_MID_EVERY = 1000
GC_OLD_EVERY = 30000

_FRAME = struct.Struct("<I")
_NAN3 = np.full(3, np.nan)
_NAN6 = np.full(6, np.nan)


def encode_record(r: CycleRecord) -> tuple[Any, ...]:
    vecs = np.concatenate(
        (
            r.p_d_mm,
            r.v_d_mm_s,
            r.p_model_mm,
            r.p_fb_mm,
            r.chi,
            r.chi_dot,
            r.motors,
            _NAN3 if r.p_meas_mm is None else r.p_meas_mm,
            _NAN6 if r.motors_measured is None else r.motors_measured,
        )
    ).astype(np.float64, copy=False)
    return (
        r.cycle,
        r.t_s,
        r.state.value,
        r.tracker_frame,
        r.qp_status,
        r.active,
        float(r.governor_alpha),
        r.governor_limit,
        float(r.solve_us),
        float(r.compute_us),
        bool(r.overrun),
        r.hold_reason,
        float(r.late_us),
        r.p_meas_mm is not None,
        r.motors_measured is not None,
        vecs.tobytes(),
        float(r.identified_hz),
        float(r.identified_damping),
    )


def decode_record(t: tuple[Any, ...]) -> CycleRecord:
    (cyc, t_s, state, frame, status, active, alpha, limit, solve, compute, over, hold, late) = t[
        :13
    ]
    has_meas, has_mm, raw, ident_hz, ident_zeta = t[13], t[14], t[15], t[16], t[17]
    v = np.frombuffer(raw, dtype=np.float64)
    return CycleRecord(
        cyc,
        t_s,
        OperatingState(state),
        v[0:3],
        v[3:6],
        v[6:9],
        v[9:12],
        v[30:33] if has_meas else None,
        frame,
        v[12:18],
        v[18:24],
        v[24:30],
        status,
        tuple(active),
        alpha,
        limit,
        solve,
        compute,
        over,
        hold,
        v[33:39] if has_mm else None,
        late,
        ident_hz,
        ident_zeta,
    )


class Outbox:
    """Length-prefixed pickles into a non-blocking socket: :meth:`put` never waits, and
    :meth:`flush` sends what the socket takes now and keeps the rest for the next cycle.
    A droppable message (telemetry) that would grow the waiting bytes beyond ``limit`` is
    dropped and counted. The waiting messages are a queue of chunks, not one growing
    buffer: sending part of a large buffer would move the rest in memory every cycle (and,
    under ``mlockall``, fault in a new locked buffer at every growth)."""

    def __init__(self, sock: socket.socket, limit: int = OUTBOX_LIMIT_BYTES) -> None:
        sock.setblocking(False)
        self.sock = sock
        self.limit = limit
        self.chunks: deque[bytes] = deque()
        self.offset = 0  # bytes of chunks[0] already sent
        self.waiting = 0  # bytes not yet sent
        self.dropped = 0
        self.broken = False

    def put(self, msg: Any, droppable: bool = False) -> bool:
        data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
        if droppable and self.waiting + len(data) > self.limit:
            self.dropped += 1
            return False
        chunk = _FRAME.pack(len(data)) + data
        self.chunks.append(chunk)
        self.waiting += len(chunk)
        return True

    def flush(self) -> None:
        while self.chunks and not self.broken:
            head = self.chunks[0]
            try:
                n = self.sock.send(memoryview(head)[self.offset :])
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.broken = True  # the parent is gone: the command pipe's EOF stops us
                return
            self.offset += n
            self.waiting -= n
            if self.offset < len(head):
                return  # the socket is full
            self.chunks.popleft()
            self.offset = 0

    def flush_blocking(self, timeout_s: float) -> None:
        """At the end: wait (up to ``timeout_s``) until everything is sent."""
        deadline = time.monotonic() + timeout_s
        while self.chunks and not self.broken and time.monotonic() < deadline:
            self.flush()
            if self.chunks:
                time.sleep(0.001)


def read_frames(sock: socket.socket, on_message: Callable[[Any], None]) -> None:
    """The parent's reader: every message in order until the socket closes."""
    buf = bytearray()
    while True:
        try:
            chunk = sock.recv(1 << 16)
        except OSError:
            return
        if not chunk:
            return
        buf += chunk
        while len(buf) >= _FRAME.size:
            (n,) = _FRAME.unpack_from(buf, 0)
            if len(buf) < _FRAME.size + n:
                break
            msg = pickle.loads(bytes(buf[_FRAME.size : _FRAME.size + n]))
            del buf[: _FRAME.size + n]
            on_message(msg)


class OutboxLog(logging.Handler):
    """The loop process's log lines go to the parent, which writes them (no I/O here)."""

    def __init__(self, outbox: Outbox) -> None:
        super().__init__()
        self.outbox = outbox

    def emit(self, record: logging.LogRecord) -> None:
        with contextlib.suppress(Exception):
            self.outbox.put(("log", record.levelno, record.getMessage()))


class RecordBatcher:
    """The loop's telemetry sink in the loop process: records go to the parent in batches
    (the parent's Rerun logger encodes them); never blocks, drops when the channel is full."""

    def __init__(self, outbox: Outbox) -> None:
        self.outbox = outbox
        self.batch: list[tuple[Any, ...]] = []

    def submit(self, record: CycleRecord) -> None:
        self.batch.append(encode_record(record))
        if len(self.batch) >= RECORD_BATCH:
            self.send()

    def send(self) -> None:
        if self.batch:
            self.outbox.put(("records", self.batch), droppable=True)
            self.batch = []


def request_realtime(cpu: int | None, priority: int) -> list[str]:
    """Ask for SCHED_FIFO, locked memory and (with SCHED_FIFO, or when ``cpu`` is given) a
    CPU of our own, for the calling thread (Linux applies scheduling class and affinity per
    thread; threads started later inherit them); one line per request saying what the OS
    did. A pinned process that the
    OS does not also run first cannot escape a busy core, so without real-time scheduling
    the loop is left to the scheduler's migration unless a CPU was asked for explicitly."""
    out: list[str] = []
    fifo = False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = True
        out.append(f"scheduling: SCHED_FIFO priority {priority} granted")
    except (PermissionError, OSError, AttributeError) as exc:
        out.append(f"scheduling: SCHED_FIFO refused ({exc}); running SCHED_OTHER")
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        mcl_current, mcl_future = 1, 2
        if libc.mlockall(mcl_current | mcl_future) == 0:
            out.append("memory: mlockall granted")
        else:
            out.append(f"memory: mlockall refused ({os.strerror(ctypes.get_errno())})")
    except (OSError, AttributeError) as exc:
        out.append(f"memory: mlockall unavailable ({exc})")
    try:
        cpus = sorted(os.sched_getaffinity(0))
        if cpu is None and not fifo:
            out.append(f"affinity: not pinned (no real-time scheduling); CPUs {cpus}")
        else:
            target = cpus[-1] if cpu is None else cpu
            os.sched_setaffinity(0, {target})
            # The process's other threads (the simulator's stepper, the devices' readers)
            # go to the same CPU, real-time one priority below the loop: they run while the
            # loop sleeps, the loop preempts them, and none of them, holding the
            # interpreter lock, can be parked behind another process's task or hold it in
            # parallel with the cycle from the other CPU (both were clearly worse when
            # tried, idle at 2 ms on the busy machine).
            me = threading.current_thread()
            others = [t.native_id for t in threading.enumerate() if t is not me]
            for tid in others:
                if tid is None:
                    continue
                with contextlib.suppress(OSError):
                    os.sched_setaffinity(tid, {target})
                    if fifo:
                        os.sched_setscheduler(
                            tid, os.SCHED_FIFO, os.sched_param(max(1, priority - 1))
                        )
            out.append(f"affinity: pinned to CPU {target} (with {len(others)} other threads)")
    except (OSError, AttributeError, ValueError) as exc:
        out.append(f"affinity: refused ({exc})")
    return out


#: ``contiq emulate``'s SCHED_FIFO priority: below a loop's (ServeSettings.loop_rt_priority,
#: 50 by default), so where both share a CPU the loop under test still preempts its devices.
EMULATOR_RT_PRIORITY = 40


def emulator_realtime(priority: int = EMULATOR_RT_PRIORITY) -> list[str]:
    """Real time for ``contiq emulate``, asked for by its main thread before its threads
    start (they inherit it): a short interpreter switch interval, SCHED_FIFO and, on a
    machine of more than one CPU, the first CPU (a hardware run's loop pins itself to the
    last). Measured before this on the busy 2-core machine, in the normal class: the
    emulator's board thread read a datagram up to 38.7 ms after it arrived, and its plant
    stepper was held off up to 27.5 ms. One line per request, as :func:`request_realtime`.
    """
    interval_s = 0.0005
    sys.setswitchinterval(interval_s)
    out = [f"interpreter: switch interval {interval_s * 1e3:g} ms"]
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    cpu = cpus[0] if len(cpus) > 1 else None
    out += request_realtime(cpu, priority)
    if cpu is not None and os.sched_getscheduler(0) != os.SCHED_FIFO:
        # Pinned in the normal class it could not escape a busy CPU: let it migrate.
        os.sched_setaffinity(0, cpus)
        out[-1] = f"affinity: not pinned (no real-time scheduling); CPUs {cpus}"
    return out


class GcTimer:
    """Times the interpreter's garbage collections (``gc.callbacks``): how many of each
    generation and the longest. A collection holds the interpreter lock for as long as it
    takes, every thread of the process waits: in ``contiq emulate`` a full collection
    over its start-up heap (~140 000 objects) took 180-205 ms, longer than the host's
    100 ms link timeout. :meth:`stop` removes the callback."""

    def __init__(self) -> None:
        self.counts = [0, 0, 0]
        self.max_s = [0.0, 0.0, 0.0]
        self._t0 = 0.0
        gc.callbacks.append(self._on)

    def _on(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        g = int(info.get("generation", 2))
        dt = time.perf_counter() - self._t0
        self.counts[g] += 1
        if dt > self.max_s[g]:
            self.max_s[g] = dt

    def summary(self) -> dict[str, Any]:
        return {
            "collections": list(self.counts),
            "max_ms": [round(x * 1e3, 3) for x in self.max_s],
        }

    def stop(self) -> None:
        with contextlib.suppress(ValueError):
            gc.callbacks.remove(self._on)


def freeze_gc() -> None:
    """After warm-up: what exists now is kept for good (out of every collection), and the
    collector runs only when the loop calls :func:`idle_gc`, between cycles."""
    gc.collect()
    gc.freeze()
    gc.disable()


def idle_gc(cycles: int, slack_s: float, period_s: float) -> None:
    """Collect in idle time: every GC_YOUNG_EVERY cycles, with half a period to spare."""
    if cycles % GC_YOUNG_EVERY == 0 and slack_s > 0.5 * period_s:
        old = cycles % GC_OLD_EVERY == 0
        gc.collect(2 if old else 1 if cycles % GC_MID_EVERY == 0 else 0)


class RemoteRunSink(RecordBatcher):
    """The telemetry sink of a hardware ``contiq run`` in its loop process: the records, the
    state changes, the registration and the reference go to the parent, whose Rerun
    recording logs them (the parent's ``RerunTelemetry`` gets the same calls)."""

    def __init__(self, outbox: Outbox) -> None:
        super().__init__(outbox)
        self._history: list[Any] | None = None
        self._seen = 0

    def attach(self, loop: Any) -> None:
        self._history = loop.state.history
        self._seen = len(loop.state.history)
        self.outbox.put(
            ("attach", np.asarray(loop.registration), float(loop.loop.period_s), loop.fixtures)
        )

    def submit(self, record: CycleRecord) -> None:
        hist = self._history
        if hist is not None and len(hist) != self._seen:
            lines = []
            for ev in hist[self._seen :]:
                level = "WARN" if ev.refused else _LEVELS.get(ev.state, "INFO")
                text = f"{ev.state.value}: {ev.reason}" if ev.reason else ev.state.value
                lines.append((float(ev.t_s), text, level))
            self._seen = len(hist)
            self.outbox.put(("events", lines))
        super().submit(record)

    def log_registration(self, marker_from_base: Any) -> None:
        self.outbox.put(("registration", np.asarray(marker_from_base, dtype=float)))

    def log_reference(self, ref: Any) -> None:
        self.outbox.put(("reference", ref))

    def submit_truth(self, record: CycleRecord, tip_mm: Any, shape: Any = None) -> None:
        """No truth on hardware (the simulator runs in lock-step, in one process)."""

    def drain(self, timeout_s: float = 10.0) -> bool:
        self.send()
        return True

    def counts(self) -> dict[str, Any]:
        return {"dropped_in_loop_process": self.outbox.dropped}


_LEVELS = {OperatingState.FAULT: "ERROR", OperatingState.PAUSED: "WARN"}
