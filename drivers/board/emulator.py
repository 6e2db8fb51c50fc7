"""The motor board's firmware rules, and a UDP server that runs them (the RM57 board's stand-in).

:class:`BoardCore` is the board logic with no I/O: it takes datagrams and the board time
and returns the telemetry reply, so its rules are testable exactly. Rules, in order, for
each datagram (docs/protocols/board.md):

1. not a frame (size, CRC32, magic, version) → dropped, ``n_bad_crc`` += 1, no reply;
2. a HELLO (any session) → reply only;
3. session ≠ the board's → dropped, ``n_wrong_session`` += 1 (the reply tells the host
   the current session, so it notices a reboot);
4. seq ≤ the last accepted seq → dropped, ``n_stale`` += 1 (duplicates and reordering);
5. RESET clears the latched fault and holds; in FAULT every other command is refused
   (``n_rejected``);
6. POSITION setpoints must be finite, within each axis's ``[lower, upper]``, and no
   further than ``max_step`` from the current target, else the board latches
   NONFINITE / RANGE / STEP and holds.

Watchdog: while TRACKING, if no valid command arrives within ``watchdog_s`` (a duration,
20 ms by default; never less than 2 of the host's declared periods), the board holds the
motors where they are and latches
WATCHDOG until a RESET. (After a HOLD the motors are held already and it is disarmed.)

:class:`BoardServer` serves a core on UDP (one reply per valid datagram, to its sender)
and ticks the watchdog between datagrams, on the datagrams' arrival times (see there).
"""

from __future__ import annotations

import math
import secrets
import select
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from drivers.board.protocol import (
    NO_SEQ,
    BoardState,
    Command,
    FaultBits,
    FrameError,
    Mode,
    Telemetry,
    decode,
    encode_telemetry,
)
from drivers.interfaces import N_MOTORS

Array = NDArray[np.float64]

__all__ = ["BoardCore", "BoardParams", "BoardServer", "IdealMotors", "MotorBackend"]

_PERIOD_US_RANGE = (100, 1_000_000)

# Linux's SO_TIMESTAMPNS (the socket module does not export it): each datagram carries its
# kernel receive time as a struct timespec (two 64-bit fields on the platforms we run on).
_SO_TIMESTAMPNS = 35
_ANC_SIZE = socket.CMSG_SPACE(16)


def _enable_rx_timestamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram on arrival; whether it will."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _tuple6(name: str, values: tuple[float, ...]) -> tuple[float, ...]:
    if len(values) != N_MOTORS or not all(math.isfinite(float(v)) for v in values):
        raise ValueError(f"{name} must be {N_MOTORS} finite numbers, got {values!r}")
    return tuple(float(v) for v in values)


@dataclass(frozen=True)
class BoardParams:
    """Board limits in motor units (rad for rotation, mm otherwise; see drivers.interfaces).

    ``lower``/``upper`` the per-axis setpoint range; ``max_step`` the largest accepted jump
    of a setpoint from the current target, per axis; ``watchdog_s`` how long (s) without a
    valid command trips the watchdog. A duration, not a count of the host's periods: what
    the motors may go unsupervised is a property of the mechanics, and a host's wake-up
    lateness (p99.9 1.5-3.4 ms measured on a busy 2-core machine) must not trip a 2 ms loop
    that 3 periods (6 ms) did.
    """

    lower: tuple[float, ...] = (-math.pi, 0.0, -10.0, -10.0, -10.0, -10.0)
    upper: tuple[float, ...] = (math.pi, 200.0, 10.0, 10.0, 10.0, 10.0)
    max_step: tuple[float, ...] = (0.2, 5.0, 2.0, 2.0, 2.0, 2.0)
    watchdog_s: float = 0.020

    def __post_init__(self) -> None:
        lo = _tuple6("board.lower", self.lower)
        hi = _tuple6("board.upper", self.upper)
        step = _tuple6("board.max_step", self.max_step)
        for i in range(N_MOTORS):
            if not lo[i] < hi[i]:
                raise ValueError(f"board.lower[{i}] must be < board.upper[{i}], got {lo[i]!r}")
            if not step[i] > 0.0:
                raise ValueError(f"board.max_step[{i}] must be > 0, got {step[i]!r}")
        w = self.watchdog_s
        if not (isinstance(w, (int, float)) and math.isfinite(w) and 1e-4 <= w <= 10.0):
            raise ValueError(f"board.watchdog_s must be in [0.0001, 10] s, got {w!r}")

    @classmethod
    def for_manipulator(
        cls,
        lower: Array,
        upper: Array,
        speed_max: Array,
        max_step_s: float = 0.1,
        watchdog_s: float = 0.020,
    ) -> BoardParams:
        """Ranges as given; ``max_step`` = ``speed_max`` (motor units/s) × ``max_step_s`` (s)."""
        return cls(
            tuple(float(x) for x in lower),
            tuple(float(x) for x in upper),
            tuple(float(v) * max_step_s for v in speed_max),
            float(watchdog_s),
        )


class MotorBackend(Protocol):
    """The motors a board drives: absolute setpoints in, encoder positions out."""

    def command(self, setpoints: Array) -> None: ...

    def positions(self) -> Array: ...


class IdealMotors:
    """Motors that are wherever they were last commanded (for protocol tests)."""

    def __init__(self, initial: Array) -> None:
        self._pos = np.array(initial, dtype=float)
        self.commands = 0

    def command(self, setpoints: Array) -> None:
        self._pos = np.array(setpoints, dtype=float)
        self.commands += 1

    def positions(self) -> Array:
        return self._pos.copy()


def _new_session(previous: int) -> int:
    while True:
        s = secrets.randbits(32)
        if s not in (0, previous):
            return s


@dataclass
class _Counters:
    bad_crc: int = 0
    stale: int = 0
    wrong_session: int = 0
    rejected: int = 0


@dataclass
class BoardCore:
    """The board's rules (see the module docstring); not thread-safe by itself."""

    backend: MotorBackend
    params: BoardParams = field(default_factory=BoardParams)
    session: int = 0
    state: BoardState = BoardState.BOOT
    fault_bits: FaultBits = FaultBits.NONE
    fault_detail: str = ""
    last_seq: int = NO_SEQ
    echo_seq: int = NO_SEQ
    echo_host_time_s: float = 0.0
    tm_seq: int = 0
    period_s: float = 0.02
    last_valid_s: float | None = None
    counters: _Counters = field(default_factory=_Counters)

    def __post_init__(self) -> None:
        if self.session == 0:
            self.session = _new_session(0)
        self.target = self.backend.positions()
        self._lo = np.array(self.params.lower)
        self._hi = np.array(self.params.upper)
        self._step = np.array(self.params.max_step)

    # --- board events ---------------------------------------------------------------------

    def reboot(self) -> None:
        """A power cycle: a new session, BOOT, counters cleared, motors held."""
        self.session = _new_session(self.session)
        self.state = BoardState.BOOT
        self.fault_bits = FaultBits.NONE
        self.fault_detail = ""
        self.last_seq = self.echo_seq = NO_SEQ
        self.echo_host_time_s = 0.0
        self.tm_seq = 0
        self.last_valid_s = None
        self.counters = _Counters()
        self._hold()

    def _hold(self) -> None:
        self.target = self.backend.positions()
        self.backend.command(self.target)

    def _latch(self, bit: FaultBits, detail: str) -> None:
        self.fault_bits |= bit
        self.fault_detail = detail
        self.state = BoardState.FAULT
        self._hold()

    def tick(self, now_s: float) -> None:
        """Run the watchdog at board time ``now_s`` (s)."""
        # Armed only while tracking: after a HOLD (e.g. the host's clean close) the motors are
        # already held and there is nothing left to supervise.
        if self.state is BoardState.TRACKING and self.last_valid_s is not None:
            # Never shorter than 2 declared periods: one late command of a slow host (the
            # paper's 20 ms cycle) is not a dead host.
            limit = max(self.params.watchdog_s, 2.0 * self.period_s)
            if now_s - self.last_valid_s > limit:
                self._latch(
                    FaultBits.WATCHDOG,
                    f"no valid command for {(now_s - self.last_valid_s) * 1e3:.1f} ms "
                    f"(> the watchdog's {limit * 1e3:g} ms)",
                )

    def handle(self, data: bytes, now_s: float) -> bytes | None:
        """Apply one datagram at board time ``now_s``; the telemetry reply, or None."""
        self.tick(now_s)
        try:
            frame = decode(data)
        except FrameError:
            self.counters.bad_crc += 1
            return None
        if not isinstance(frame, Command):
            self.counters.bad_crc += 1
            return None
        self._apply(frame, now_s)
        return encode_telemetry(self.telemetry(now_s))

    def _apply(self, cmd: Command, now_s: float) -> None:
        if cmd.mode is Mode.HELLO:
            return
        if cmd.session != self.session:
            self.counters.wrong_session += 1
            return
        if cmd.seq <= self.last_seq:
            self.counters.stale += 1
            return
        self.last_seq = cmd.seq
        lo_us, hi_us = _PERIOD_US_RANGE
        if not lo_us <= cmd.period_us <= hi_us or not math.isfinite(cmd.host_time_s):
            self.counters.rejected += 1
            return
        if cmd.mode is Mode.RESET:
            self.fault_bits = FaultBits.NONE
            self.fault_detail = ""
            self.state = BoardState.HOLDING
            self._hold()
            self._accepted(cmd, now_s)
            return
        if self.state is BoardState.FAULT:
            self.counters.rejected += 1
            return
        if cmd.mode is Mode.HOLD:
            self.state = BoardState.HOLDING
            self._hold()
            self._accepted(cmd, now_s)
            return
        sp = cmd.setpoints
        if not np.all(np.isfinite(sp)):
            self._latch(FaultBits.NONFINITE, f"non-finite setpoint in command {cmd.seq}")
            return
        out = np.flatnonzero((sp < self._lo) | (sp > self._hi))
        if out.size:
            i = int(out[0])
            self._latch(
                FaultBits.RANGE,
                f"axis {i} setpoint {sp[i]!r} outside [{self._lo[i]!r}, {self._hi[i]!r}]",
            )
            return
        jump = np.abs(sp - self.target)
        big = np.flatnonzero(jump > self._step)
        if big.size:
            i = int(big[0])
            self._latch(FaultBits.STEP, f"axis {i} step {jump[i]!r} > max_step {self._step[i]!r}")
            return
        self.target = sp.copy()
        self.backend.command(self.target)
        self.state = BoardState.TRACKING
        self._accepted(cmd, now_s)

    def _accepted(self, cmd: Command, now_s: float) -> None:
        self.echo_seq = cmd.seq
        self.echo_host_time_s = cmd.host_time_s
        self.period_s = cmd.period_us * 1e-6
        self.last_valid_s = now_s

    def telemetry(self, now_s: float) -> Telemetry:
        self.tm_seq += 1
        c = self.counters
        return Telemetry(
            session=self.session,
            seq=self.tm_seq,
            state=self.state,
            fault_bits=self.fault_bits,
            echo_seq=self.echo_seq,
            rx_seq=self.last_seq,
            board_time_s=now_s,
            echo_host_time_s=self.echo_host_time_s,
            n_bad_crc=c.bad_crc,
            n_stale=c.stale,
            n_wrong_session=c.wrong_session,
            n_rejected=c.rejected,
            positions=self.backend.positions(),
            setpoints=self.target.copy(),
        )


class BoardServer:
    """Serves a :class:`BoardCore` on UDP ``host:port`` (port 0 = ephemeral) in a thread.

    ``time_s`` is the board's clock (s since the server was made, by default). The watchdog
    is ticked at least every ``tick_s`` (s). Thread-safe: :meth:`reboot` and :meth:`core`
    access take the same lock as the serving thread.

    The watchdog runs on when datagrams *arrived*, not on when this thread got round to
    them: a real board stamps a command in its receive interrupt, whereas this server is a
    thread of an ordinary process that the OS (or the interpreter lock) may hold off for
    tens of milliseconds while the host's commands wait, on time, in the socket's queue
    (measured: a datagram 2 ms after its predecessor handled 26 ms late, and the watchdog,
    run on the handling time, latched "no valid command for 28 ms"). So each datagram is
    applied at its kernel receive time (``SO_TIMESTAMPNS`` where the OS has it, else the
    time it is read), and silence is only ever concluded from a queue found empty: the
    idle tick runs at a time taken *before* the read that found nothing, so every command
    that arrived before it has been applied. A host silent for longer than the watchdog
    still trips it, however late this thread runs.
    """

    def __init__(
        self,
        core: BoardCore,
        host: str = "127.0.0.1",
        port: int = 0,
        tick_s: float = 0.0005,
        time_s: Callable[[], float] | None = None,
    ) -> None:
        if not (math.isfinite(tick_s) and 1e-5 <= tick_s <= 0.1):
            raise ValueError(f"tick_s must be in [1e-5, 0.1] s, got {tick_s!r}")
        self.core = core
        self.lock = threading.Lock()
        self.tick_s = float(tick_s)
        t0 = time.perf_counter()
        self.time_s: Callable[[], float] = time_s or (lambda: time.perf_counter() - t0)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.setblocking(False)
        self.kernel_timestamps = _enable_rx_timestamps(self._sock)
        self.address: tuple[str, int] = self._sock.getsockname()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.datagrams = 0
        # The largest delay (s) between a datagram's arrival and its application: what a
        # watchdog run on the handling time would have added to the host's gaps.
        self.max_rx_delay_s = 0.0
        # Board times (s) that bound a queued datagram's arrival from below (see _receive).
        self._last_arrival_s = -math.inf
        self._empty_at_s = -math.inf
        self.error: BaseException | None = None

    def start(self) -> BoardServer:
        if self._thread is not None:
            raise RuntimeError("BoardServer already started")
        self._thread = threading.Thread(target=self._run, name="contiq-board", daemon=True)
        self._thread.start()
        return self

    def _receive(self) -> tuple[bytes, tuple[str, int], float]:
        """The next queued datagram, its sender and its arrival on the board's clock
        (BlockingIOError if the queue is empty)."""
        data, anc, _flags, addr = self._sock.recvmsg(2048, _ANC_SIZE)
        now_s = self.time_s()
        arrived_s = now_s
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                sec, nsec = struct.unpack("qq", payload[:16])
                # The kernel stamps on the wall clock: only the datagram's age is taken
                # from it, and kept within what is known for sure, so that a step of the
                # wall clock cannot move it outside: it came after its predecessor and
                # after the last read that found the queue empty, and before this read.
                # (A fixed window on the age, 1 s once, turned a stall longer than the
                # window into a false "no valid command for 1021 ms".)
                age_s = time.time() - (sec + nsec * 1e-9)
                if math.isfinite(age_s):
                    earliest_s = max(self._last_arrival_s, self._empty_at_s)
                    arrived_s = min(now_s, max(earliest_s, now_s - age_s))
        self._last_arrival_s = arrived_s
        self.max_rx_delay_s = max(self.max_rx_delay_s, now_s - arrived_s)
        return data, addr, arrived_s

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                checked_s = self.time_s()
                try:
                    got = self._receive()
                except BlockingIOError:
                    # Empty at some instant after checked_s: nothing arrived before it.
                    self._empty_at_s = checked_s
                    with self.lock:
                        self.core.tick(checked_s)
                    select.select([self._sock], [], [], self.tick_s)
                    continue
                except OSError:
                    if self._stop.is_set():
                        return
                    continue  # an ICMP error from a vanished host: keep serving
                data, addr, arrived_s = got
                with self.lock:
                    self.datagrams += 1
                    reply = self.core.handle(data, arrived_s)
                if reply is not None:
                    try:
                        self._sock.sendto(reply, addr)
                    except OSError:
                        pass  # the host is gone; the watchdog will hold the motors
        except BaseException as exc:  # surfaced through .error
            self.error = exc

    def reboot(self) -> None:
        with self.lock:
            self.core.reboot()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._sock.close()

    def __enter__(self) -> BoardServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
