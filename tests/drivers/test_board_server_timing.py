"""The board emulator's watchdog runs on when commands arrived, not on when its thread got to
them: a stalled server does not trip on a host that kept sending, and a host that really
went silent for longer than the watchdog trips it, stalled server or not.

The stall is made by holding the server's lock (what its thread must take to apply a
datagram), as the interpreter lock or the OS scheduler hold it off in ``contiq emulate``.
The host is a raw UDP socket in this process; wall-clock margins are wide (a busy 2-core
machine stalls a thread for ~100 ms now and then): a 0.3 s watchdog, commands every 20 ms,
stalls of 1.5 s (longer than the [0, 1] s window on a datagram's age that once made the
stalled server trip), and a real silence of 1.5 s. Last, the emulator's mailbox between the board
thread and the simulator (no wall clock).
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from drivers.board import BoardCore, BoardParams, BoardServer, BoardState, IdealMotors
from drivers.board.protocol import Command, Mode, Telemetry, decode, encode_command
from drivers.emulate import LinkBackend
from drivers.interfaces import MotorState

HOME = np.array([0.0, 60.0, 0.0, 0.0, 0.0, 0.0])
WATCHDOG_S = 0.3
PERIOD_S = 0.02
STALL_S = 1.5
DEADLINE_S = 10.0


class Host:
    """Sends POSITION commands of the server's session, one every PERIOD_S."""

    def __init__(self, server: BoardServer, period_s: float = PERIOD_S) -> None:
        self.period_s = period_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(DEADLINE_S)
        self.addr = server.address
        self.session = server.core.session
        self.seq = 0
        self.max_gap_s = 0.0
        self._last = 0.0

    def send(self) -> None:
        self.seq += 1
        now = time.perf_counter()
        if self._last:
            self.max_gap_s = max(self.max_gap_s, now - self._last)
        self._last = now
        cmd = Command(self.session, self.seq, Mode.POSITION, int(self.period_s * 1e6), now, HOME)
        self.sock.sendto(encode_command(cmd), self.addr)

    def stream(self, duration_s: float) -> None:
        t_end = time.perf_counter() + duration_s
        while time.perf_counter() < t_end:
            self.send()
            time.sleep(self.period_s)

    def pause(self, duration_s: float) -> None:
        time.sleep(duration_s)
        self._last = 0.0  # the announced silence is not a gap of the stream

    def last_reply(self) -> Telemetry:
        """Read replies until the one to the newest command."""
        while True:
            tm = decode(self.sock.recv(2048))
            assert isinstance(tm, Telemetry)
            if tm.rx_seq >= self.seq:
                return tm

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def server():
    srv = BoardServer(BoardCore(IdealMotors(HOME), BoardParams(watchdog_s=WATCHDOG_S))).start()
    yield srv
    srv.stop()


@pytest.mark.wallclock
def test_a_stalled_server_does_not_trip_on_a_host_that_kept_sending(server: BoardServer) -> None:
    if not server.kernel_timestamps:
        pytest.skip("no kernel receive timestamps on this OS: arrival = read time")
    host = Host(server)
    host.stream(0.2)
    assert host.last_reply().state is BoardState.TRACKING
    with server.lock:  # the serving thread is held off; the commands queue, on time
        host.stream(STALL_S)
    tm = host.last_reply()
    if host.max_gap_s > WATCHDOG_S:
        pytest.skip(f"this host itself went {host.max_gap_s:.3f} s between commands")
    assert tm.state is BoardState.TRACKING, server.core.fault_detail
    assert tm.echo_seq == host.seq
    # The server did see the stall: what a watchdog on the handling time would have added.
    assert server.max_rx_delay_s > 0.5 * STALL_S
    host.close()


@pytest.mark.wallclock
def test_a_real_silence_trips_the_watchdog_even_through_a_stall(server: BoardServer) -> None:
    host = Host(server)
    host.stream(0.2)
    assert host.last_reply().state is BoardState.TRACKING
    with server.lock:  # stalled across the silence: no idle tick can run meanwhile
        host.pause(STALL_S)  # the host says nothing for > 3 watchdogs
        host.send()  # ... then speaks again, before the server runs
    tm = host.last_reply()
    assert tm.state is BoardState.FAULT
    assert "no valid command for" in server.core.fault_detail


@pytest.mark.wallclock
def test_a_real_silence_trips_the_default_20_ms_watchdog() -> None:
    # The default board, a 2 ms host that stops: the board latches on its own (idle ticks).
    srv = BoardServer(BoardCore(IdealMotors(HOME), BoardParams())).start()
    try:
        assert srv.core.params.watchdog_s == 0.020
        host = Host(srv, period_s=0.002)  # 2 periods (4 ms) < the 20 ms: the duration rules
        host.send()
        assert host.last_reply().state is BoardState.TRACKING
        t_end = time.monotonic() + DEADLINE_S
        while srv.core.state is not BoardState.FAULT and time.monotonic() < t_end:
            time.sleep(0.01)
        assert srv.core.state is BoardState.FAULT
        detail = srv.core.fault_detail
        assert "> the watchdog's 20 ms" in detail
        host.close()
    finally:
        srv.stop()


class RecordingLink:
    """An ActuatorLink that records what reaches it (as the simulator's would)."""

    def __init__(self) -> None:
        self.sent: list[np.ndarray] = []
        self.pos = HOME.copy()
        self.reads = 0

    def send_setpoints(self, positions: np.ndarray, t_s: float) -> None:
        self.sent.append(np.array(positions))
        self.pos = np.array(positions)

    def read_state(self) -> MotorState:
        self.reads += 1
        return MotorState(self.pos.copy(), 1.0, None, len(self.sent) - 1)

    def close(self) -> None:
        pass


class FixedClock:
    def now_s(self) -> float:
        return 1.0

    def sleep_until(self, t_s: float) -> None:
        pass


def test_the_mailbox_keeps_the_board_off_the_simulator_and_loses_no_newest_setpoint() -> None:
    link = RecordingLink()
    backend = LinkBackend(link, FixedClock(), mailbox=True)
    reads0 = link.reads
    a, b = HOME + 0.1, HOME + 0.2
    backend.command(a)
    backend.command(b)
    assert link.sent == [] and link.reads == reads0  # the board thread never reached it
    np.testing.assert_array_equal(backend.positions(), HOME)  # as of the last sync
    backend.sync()  # the stepper: the newest setpoints go to the motors, once
    assert len(link.sent) == 1
    np.testing.assert_array_equal(link.sent[0], b)
    np.testing.assert_array_equal(backend.positions(), b)
    backend.sync()
    assert len(link.sent) == 1  # nothing new: nothing re-sent
    backend.command(a)
    backend.sync()
    np.testing.assert_array_equal(link.sent[-1], a)
    # Without the mailbox every call goes through at once.
    direct = LinkBackend(link, FixedClock())
    direct.command(b)
    np.testing.assert_array_equal(link.sent[-1], b)
