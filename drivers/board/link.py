"""The host side of the motor-board protocol: an :class:`~drivers.interfaces.ActuatorLink`.

:class:`BoardLink` opens a connected UDP socket to the board, learns the board's session
with a HELLO (retried until ``connect_timeout_s``), optionally RESETs a latched fault
(the operator's explicit reset at start-up), then sends one POSITION command per
:meth:`send_setpoints`. A receiver thread keeps the newest telemetry (by the board's own
telemetry sequence, so reordered and duplicated datagrams never go backwards) and
timestamps it on the loop clock.

Faults latch (the link is then unusable; make a new one after the operator's reset):
the board reports FAULT (its fault bits are named), the board's session changes (it
rebooted: its targets and watchdog state are gone), no telemetry for ``timeout_s`` while
commands are outstanding, or the board is unreachable (an ICMP port-unreachable on the
connected socket). After a fault, :meth:`send_setpoints` raises
:class:`~drivers.interfaces.LinkError` and sends nothing.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.board.protocol import (
    NO_SEQ,
    BoardState,
    Command,
    FrameError,
    Mode,
    Telemetry,
    decode,
    encode_command,
    fault_names,
)
from drivers.interfaces import N_MOTORS, Clock, LinkError, MotorState

Array = NDArray[np.float64]

__all__ = ["BoardLink", "BoardLinkParams", "parse_udp_address"]


def parse_udp_address(url: str) -> tuple[str, int]:
    """``"udp://HOST:PORT"`` → (host, port); ValueError naming the URL otherwise."""
    if not isinstance(url, str) or not url.startswith("udp://"):
        raise ValueError(f"board address must look like udp://HOST:PORT, got {url!r}")
    host, sep, port = url[len("udp://") :].rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"board address must look like udp://HOST:PORT, got {url!r}")
    return host, int(port)


@dataclass(frozen=True)
class BoardLinkParams:
    """``period_s`` the host's command period (s), sent to the board to scale its watchdog;
    ``timeout_s`` no telemetry for this long → fault (s); ``connect_timeout_s`` how long the
    HELLO handshake may take (s); ``hello_interval_s`` its retry interval (s);
    ``reset_on_connect`` send a RESET after the handshake (clears a fault latched before
    this host connected)."""

    period_s: float
    timeout_s: float
    connect_timeout_s: float
    hello_interval_s: float = 0.05
    reset_on_connect: bool = True

    def __post_init__(self) -> None:
        for name in ("period_s", "timeout_s", "connect_timeout_s", "hello_interval_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"board.{name} must be a positive number of seconds, got {v!r}")
        if not 1e-4 <= self.period_s <= 1.0:
            raise ValueError(f"board.period_s must be in [1e-4, 1] s, got {self.period_s!r}")


#: How many of the longest gaps between POSITION commands :class:`LinkStats` keeps.
WORST_COMMAND_GAPS = 5


@dataclass
class LinkStats:
    """Counters of the link, and the gaps between consecutive POSITION commands while the
    board tracks (a HOLD or RESET in between ends the stretch: the board's watchdog is
    disarmed then). That gap, as the host sent it, is what the board's watchdog sees, less
    the wire's jitter: the loop's own gap statistic is between cycle starts, and a stall
    inside a cycle before its command adds to the next one."""

    sent: int = 0
    received: int = 0
    bad_frames: int = 0
    old_telemetry: int = 0
    last_board: dict[str, int] = field(default_factory=dict)
    positions: int = 0
    max_command_gap_s: float = 0.0
    #: (gap s, loop-clock time s of the command that ended it), longest first
    worst_command_gaps: list[tuple[float, float]] = field(default_factory=list)
    _last_position_s: float | None = None

    def position_sent(self, t_s: float) -> None:
        self.positions += 1
        prev = self._last_position_s
        self._last_position_s = t_s
        if prev is None:
            return
        gap = t_s - prev
        worst = self.worst_command_gaps
        if len(worst) < WORST_COMMAND_GAPS or gap > worst[-1][0]:
            worst.append((gap, t_s))
            worst.sort(key=lambda x: -x[0])
            del worst[WORST_COMMAND_GAPS:]
            self.max_command_gap_s = worst[0][0]

    def stream_paused(self) -> None:
        self._last_position_s = None

    def command_gaps(self) -> dict[str, object]:
        """The POSITION stream's gaps for a summary (ms)."""
        return {
            "position_commands": self.positions,
            "max_gap_ms": round(self.max_command_gap_s * 1e3, 3),
            "worst_gaps": [
                {"gap_ms": round(g * 1e3, 3), "t_s": round(t, 4)}
                for g, t in self.worst_command_gaps
            ],
        }


class BoardLink:
    """ActuatorLink over the board protocol (see the module docstring)."""

    def __init__(
        self,
        host: str,
        port: int,
        clock: Clock,
        params: BoardLinkParams,
    ) -> None:
        self.params = params
        self.clock = clock
        self.address = (host, int(port))
        self.stats = LinkStats()
        self._lock = threading.Lock()
        self._new = threading.Condition(self._lock)
        self._fault: str | None = None
        self._closed = False
        self._seq = NO_SEQ
        self._session: int | None = None
        self._tm: Telemetry | None = None
        self._t_rx = -math.inf
        self._t_tx = -math.inf  # loop-clock time of the oldest command not yet answered
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.connect(self.address)
        except OSError as exc:
            self._sock.close()
            raise LinkError(f"cannot reach board at udp://{host}:{port}: {exc}") from None
        self._sock.settimeout(0.02)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._rx, name="contiq-board-rx", daemon=True)
        self._thread.start()
        try:
            self._handshake()
        except BaseException:
            self.close()
            raise

    # --- connection ------------------------------------------------------------------------

    def _send(self, mode: Mode, setpoints: Array, t_s: float) -> None:
        # Caller holds the lock (the receiver thread updates _t_rx under it).
        session = 0 if self._session is None else self._session
        if mode is not Mode.HELLO:
            self._seq += 1
        cmd = Command(
            session=session,
            seq=self._seq,
            mode=mode,
            period_us=round(self.params.period_s * 1e6),
            host_time_s=float(t_s),
            setpoints=setpoints,
        )
        if self._t_tx <= self._t_rx:
            # Before sending: the reply may be in before send() returns.
            self._t_tx = self.clock.now_s()
        self._sock.send(encode_command(cmd))
        self.stats.sent += 1
        if mode is Mode.POSITION:
            self.stats.position_sent(self.clock.now_s())
        else:
            self.stats.stream_paused()

    def _wait_telemetry(
        self, pred: Callable[[Telemetry], bool], timeout_s: float
    ) -> Telemetry | None:
        # Handshake waits use the wall clock: they happen before any loop runs.
        deadline = time.monotonic() + timeout_s
        with self._new:
            while True:
                tm = self._tm
                if tm is not None and pred(tm):
                    return tm
                remaining = deadline - time.monotonic()
                if remaining <= 0.0 or self._fault is not None:
                    return None
                self._new.wait(min(remaining, 0.01))

    def _handshake(self) -> None:
        p = self.params
        deadline = time.monotonic() + p.connect_timeout_s
        tm: Telemetry | None = None
        while tm is None and time.monotonic() < deadline:
            try:
                with self._lock:
                    self._send(Mode.HELLO, np.zeros(N_MOTORS), self.clock.now_s())
            except OSError:
                pass  # the board may not be listening yet; retry until the deadline
            tm = self._wait_telemetry(lambda t: True, p.hello_interval_s)
        if tm is None:
            host, port = self.address
            raise LinkError(
                f"no reply from board at udp://{host}:{port} within {p.connect_timeout_s:g} s"
            )
        with self._lock:
            self._session = tm.session
            self._seq = tm.rx_seq  # continue after anything an earlier host sent
            self._fault = None  # an ICMP error before the board was up is not a fault
            if tm.state is BoardState.FAULT and not p.reset_on_connect:
                self._latch(f"board fault: {fault_names(tm.fault_bits)} (reset required)")
        if p.reset_on_connect:
            with self._lock:
                self._send(Mode.RESET, tm.positions, self.clock.now_s())
                seq = self._seq
            if self._wait_telemetry(lambda t: t.echo_seq >= seq, p.connect_timeout_s) is None:
                raise LinkError(f"board did not acknowledge RESET: {self._fault or 'no reply'}")
            with self._lock:
                if self._fault is not None:
                    raise LinkError(self._fault)

    # --- receiver -------------------------------------------------------------------------

    def _latch(self, reason: str) -> None:
        # Caller holds the lock.
        if self._fault is None:
            self._fault = reason

    def _rx(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(2048)
            except TimeoutError:
                continue
            except ConnectionRefusedError:
                with self._new:
                    if self._session is not None:
                        self._latch("board unreachable (ICMP port unreachable)")
                    self._new.notify_all()
                continue
            except OSError:
                return  # the socket was closed
            t_rx = self.clock.now_s()
            with self._new:
                self._take(data, t_rx)

    def _take(self, data: bytes, t_rx: float) -> None:
        """Count and fold in one datagram received at ``t_rx``; the caller holds ``_new``."""
        try:
            frame = decode(data)
        except FrameError:
            self.stats.bad_frames += 1
            return
        if not isinstance(frame, Telemetry):
            self.stats.bad_frames += 1
            return
        self.stats.received += 1
        self._on_telemetry(frame, t_rx)
        self._new.notify_all()

    def _on_telemetry(self, tm: Telemetry, t_rx: float) -> None:
        if self._session is not None and tm.session != self._session:
            self._latch(
                f"board rebooted or was replaced (session {self._session:08x} → "
                f"{tm.session:08x}); its targets are lost, reset required"
            )
            return
        if self._tm is not None and tm.session == self._tm.session and tm.seq <= self._tm.seq:
            self.stats.old_telemetry += 1
            return
        self._tm = tm
        self._t_rx = t_rx
        self.stats.last_board = {
            "bad_crc": tm.n_bad_crc,
            "stale": tm.n_stale,
            "wrong_session": tm.n_wrong_session,
            "rejected": tm.n_rejected,
        }
        if tm.state is BoardState.FAULT and self._session is not None:
            self._latch(f"board fault: {fault_names(tm.fault_bits)}")

    # --- ActuatorLink ---------------------------------------------------------------------

    @property
    def session(self) -> int | None:
        return self._session

    @property
    def fault(self) -> str | None:
        return self._fault

    def send_setpoints(self, positions: NDArray[np.float64], t_s: float) -> None:
        arr = np.asarray(positions, dtype=float)
        if arr.shape != (N_MOTORS,):
            raise ValueError(f"positions must have shape ({N_MOTORS},), got {arr.shape}")
        with self._lock:
            if self._closed:
                raise LinkError("board link is closed")
            self._check_timeout()
            if self._fault is not None:
                raise LinkError(self._fault)
            try:
                self._send(Mode.POSITION, arr, t_s)
            except OSError as exc:
                self._latch(f"board unreachable: {exc}")
                raise LinkError(self._fault or str(exc)) from None

    def hold(self) -> None:
        """Ask the board to hold where it is (this disarms its watchdog until the next
        POSITION command): for pauses of the command stream the owner knows about, e.g.
        planning a trajectory between the loop's cycles."""
        with self._lock:
            if self._closed:
                raise LinkError("board link is closed")
            if self._fault is not None:
                raise LinkError(self._fault)
            positions = self._tm.positions if self._tm is not None else np.zeros(N_MOTORS)
            try:
                self._send(Mode.HOLD, positions, self.clock.now_s())
            except OSError as exc:
                self._latch(f"board unreachable: {exc}")
                raise LinkError(self._fault or str(exc)) from None

    def _drain(self) -> None:
        """Read what the socket holds now, in the caller's thread (caller holds the lock).
        After the host itself was held off (its receiver thread shares the loop's CPU one
        priority below it, so the loop runs first when both wake), the board's answers may
        be sitting in the socket unread: a board that answered is not silent."""
        # os.read on the descriptor, not sock.recv: a socket with a timeout (the receiver's
        # 20 ms) polls for that long before any recv, MSG_DONTWAIT or not, so an empty
        # queue would stall the caller's cycle 20 ms; the descriptor itself is
        # non-blocking (CPython's timeout mode), so this returns at once.
        fd = self._sock.fileno()
        while True:
            try:
                data = os.read(fd, 2048)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                if self._session is not None:
                    self._latch("board unreachable (ICMP port unreachable)")
                return
            except OSError:
                return  # closed: the receiver reports it
            self._take(data, self.clock.now_s())

    def _check_timeout(self) -> None:
        # The board answers commands; silence only counts while we are commanding (an idle
        # host before its loop starts gets no telemetry and is not faulted for it).
        if self._t_tx <= self._t_rx:
            return
        age = self.clock.now_s() - self._t_tx
        if age > self.params.timeout_s:
            self._drain()
            if self._t_tx <= self._t_rx:
                return
            age = self.clock.now_s() - self._t_tx
        if age > self.params.timeout_s:
            self._latch(
                f"no telemetry from board for {age * 1e3:.0f} ms of commanding "
                f"(> {self.params.timeout_s * 1e3:.0f} ms)"
            )

    def read_state(self) -> MotorState:
        with self._lock:
            if self._closed:
                raise LinkError("board link is closed")
            self._check_timeout()
            tm = self._tm
            if tm is None:
                raise LinkError("no telemetry from board yet")
            return MotorState(
                positions=tm.positions.copy(),
                timestamp_s=self._t_rx,
                fault=self._fault,
                last_command_seq=tm.echo_seq,
            )

    def telemetry(self) -> Telemetry | None:
        """The newest board telemetry frame (for diagnostics)."""
        with self._lock:
            return self._tm

    def close(self) -> None:
        """Ask the board to hold (best effort, if healthy), stop the receiver, close."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._fault is None and self._tm is not None:
                try:
                    self._send(Mode.HOLD, self._tm.positions, self.clock.now_s())
                except OSError:
                    pass  # closing anyway; the board's watchdog holds the motors
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._sock.close()
