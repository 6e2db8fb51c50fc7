"""The host driver against the board emulator over loopback UDP: the round trip, a lossy
network, a board reboot, host silence and a dead board."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
from board_relay import Impairment, LossyRelay

from drivers.board import (
    BoardCore,
    BoardLink,
    BoardLinkParams,
    BoardParams,
    BoardServer,
    BoardState,
    FaultBits,
    IdealMotors,
    parse_udp_address,
)
from drivers.clock import WallClock
from drivers.interfaces import ActuatorLink, LinkError, MotorState

HOME = np.array([0.0, 60.0, 0.0, 0.0, 0.0, 0.0])

# Host and board run here in real time, as threads of this process, so they share the CPU
# with whatever else the machine is doing; a busy 2-core machine stalls a thread for tens
# of ms now and then (~100 ms seen). Hence a 50 ms command period (the board's watchdog is
# set to 3 periods, 150 ms, here), host timeouts of seconds, and waits that poll for the expected
# event until a generous deadline rather than sleeping a fixed time and hoping. The exact
# watchdog arithmetic is tested on board time in test_board_protocol.py.
PERIOD_S = 0.05
TIMEOUT_S = 2.0  # host side: no telemetry for this long while commanding is a fault
CONNECT_S = 2.0  # how long a handshake may take (s)
DEADLINE_S = 10.0  # for something that must happen; only a failing test waits this long


def ramp(k: int) -> np.ndarray:
    return HOME + 0.002 * k * np.array([0.1, 1.0, 0.5, -0.5, 0.3, -0.3])


@pytest.fixture
def board():
    server = BoardServer(BoardCore(IdealMotors(HOME), BoardParams(watchdog_s=3 * PERIOD_S))).start()
    yield server
    server.stop()


def stream(link: BoardLink, clock: WallClock, n: int, period_s: float, sent: dict) -> list:
    states = []
    t_next = clock.now_s()
    for k in range(1, n + 1):
        states.append(link.read_state())
        sp = ramp(k)
        link.send_setpoints(sp, clock.now_s())
        sent[link._seq] = sp
        t_next += period_s
        clock.sleep_until(t_next)
    return states


def wait_until(pred: Callable[[], bool], timeout_s: float = DEADLINE_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


def wait_fault(link: BoardLink, timeout_s: float = DEADLINE_S) -> str | None:
    wait_until(lambda: link.read_state().fault is not None, timeout_s)
    return link.read_state().fault


def wait_ack(link: BoardLink, seq: int) -> MotorState:
    """The host's reading once the board has answered command ``seq``."""
    assert wait_until(lambda: link.read_state().last_command_seq >= seq), link.read_state()
    return link.read_state()


def test_parse_udp_address() -> None:
    assert parse_udp_address("udp://127.0.0.1:9000") == ("127.0.0.1", 9000)
    for bad in ("127.0.0.1:9000", "udp://host", "udp://:80", "udp://h:0", "udp://h:x"):
        with pytest.raises(ValueError, match="udp://HOST:PORT"):
            parse_udp_address(bad)


@pytest.mark.wallclock
def test_round_trip(board: BoardServer) -> None:
    clock = WallClock()
    link = BoardLink(
        *board.address,
        clock,
        BoardLinkParams(connect_timeout_s=CONNECT_S, period_s=PERIOD_S, timeout_s=TIMEOUT_S),
    )
    assert isinstance(link, ActuatorLink)
    assert link.session == board.core.session
    sent: dict[int, np.ndarray] = {}
    states = stream(link, clock, 20, PERIOD_S, sent)
    last = wait_ack(link, max(sent))
    tracking = board.core.state
    link.close()  # at once: a silence of 3 periods would trip the board's watchdog
    assert tracking is BoardState.TRACKING
    assert last.fault is None
    # Each reading is exactly the setpoint of the command it acknowledges.
    for s in [*states[1:], last]:
        if s.last_command_seq in sent:
            np.testing.assert_array_equal(s.positions, sent[s.last_command_seq])
    assert last.last_command_seq == max(sent)
    link.close()  # idempotent
    # close asks the board to hold, which disarms its watchdog: no fault after the host
    # left, however long it stays away (here two watchdog periods).
    assert wait_until(lambda: board.core.state is not BoardState.TRACKING)
    time.sleep(2 * 3 * PERIOD_S)
    assert board.core.state is BoardState.HOLDING and board.core.fault_bits == FaultBits.NONE
    with pytest.raises(LinkError, match="closed"):
        link.send_setpoints(HOME, 0.0)


@pytest.mark.wallclock
def test_lossy_network() -> None:
    # With ~10 % of commands lost or corrupted and 5 % held back past the next one, runs of
    # 3 missing periods are expected now and then, and a 3-period watchdog would (rightly)
    # trip; this test is about what the protocol does with each datagram, so the board's
    # watchdog is widened here to 20 periods, 0.4 s, which a scheduling stall on a busy
    # machine does not reach either (it is tested on its own below). The period stays
    # 20 ms: the relay holds a reordered datagram back 25 ms, past the next command.
    board = BoardServer(BoardCore(IdealMotors(HOME), BoardParams(watchdog_s=20 * PERIOD_S))).start()
    imp = Impairment(
        loss=0.05, duplicate=0.05, corrupt=0.05, reorder=0.05, delay_s=(0.0, 0.003), reorder_s=0.025
    )
    relay = LossyRelay(board.address, imp, seed=3).start()
    try:
        clock = WallClock()
        host, port = relay.address
        link = BoardLink(
            host,
            port,
            clock,
            BoardLinkParams(
                connect_timeout_s=CONNECT_S,
                period_s=0.02,
                timeout_s=TIMEOUT_S,
                hello_interval_s=0.02,
            ),
        )
        sent: dict[int, np.ndarray] = {}
        states = stream(link, clock, 100, 0.02, sent)
        # The answers to the last commands may still be on their way (or lost: 2 may be).
        states.append(wait_ack(link, max(sent) - 2))
        tracking = board.core.state
        link.close()
        assert tracking is BoardState.TRACKING
        assert all(s.fault is None for s in states), [s.fault for s in states if s.fault][:1]
        seqs = [s.last_command_seq for s in states]
        assert seqs == sorted(seqs)  # reordering never makes the reading go backwards
        for s in states:
            if s.last_command_seq in sent:
                np.testing.assert_array_equal(s.positions, sent[s.last_command_seq])
        assert seqs[-1] >= max(sent) - 2
        c = relay.counts
        assert min(c["lost"], c["duplicated"], c["corrupted"], c["reordered"]) > 0
        board_counts = link.stats.last_board
        assert board_counts["bad_crc"] > 0  # corrupted commands dropped by the board
        assert board_counts["stale"] > 0  # duplicates and late ones dropped
        assert link.stats.bad_frames > 0  # corrupted telemetry dropped by the host
    finally:
        relay.stop()
        board.stop()


@pytest.mark.wallclock
def test_board_reboot_faults_the_host(board: BoardServer) -> None:
    clock = WallClock()
    link = BoardLink(
        *board.address,
        clock,
        BoardLinkParams(connect_timeout_s=CONNECT_S, period_s=PERIOD_S, timeout_s=TIMEOUT_S),
    )
    sent: dict[int, np.ndarray] = {}
    stream(link, clock, 5, PERIOD_S, sent)
    assert wait_ack(link, max(sent)).fault is None
    board.reboot()
    fault = None
    deadline = time.monotonic() + DEADLINE_S
    while fault is None and time.monotonic() < deadline:
        try:
            link.send_setpoints(ramp(6), clock.now_s())
        except LinkError as exc:
            fault = str(exc)
            break
        time.sleep(PERIOD_S)
        fault = link.read_state().fault
    assert fault is not None and "rebooted" in fault
    assert board.core.state is BoardState.BOOT  # the stale-session command was not applied
    assert board.core.counters.wrong_session >= 1
    with pytest.raises(LinkError, match="rebooted"):
        link.send_setpoints(ramp(7), clock.now_s())
    link.close()


@pytest.mark.wallclock
def test_host_silence_trips_the_watchdog_and_holds(board: BoardServer) -> None:
    clock = WallClock()
    link = BoardLink(
        *board.address,
        clock,
        BoardLinkParams(connect_timeout_s=CONNECT_S, period_s=PERIOD_S, timeout_s=TIMEOUT_S),
    )
    sent: dict[int, np.ndarray] = {}
    stream(link, clock, 5, PERIOD_S, sent)
    # Once the last command is answered, the motors are where it put them.
    assert wait_ack(link, max(sent)).fault is None
    core = board.core
    held = sent[max(sent)]
    np.testing.assert_array_equal(core.backend.positions(), held)
    # The host falls silent: after 3 periods the board trips, latches WATCHDOG and holds.
    assert wait_until(lambda: core.state is not BoardState.TRACKING)
    assert core.state is BoardState.FAULT and core.fault_bits == FaultBits.WATCHDOG
    np.testing.assert_array_equal(core.backend.positions(), held)
    # The host learns it from the board's answer to its next command, and stops.
    link.send_setpoints(ramp(6), clock.now_s())
    assert wait_fault(link) == "board fault: watchdog"
    with pytest.raises(LinkError, match="watchdog"):
        link.send_setpoints(ramp(7), clock.now_s())
    np.testing.assert_array_equal(core.backend.positions(), held)
    link.close()
    # The latch persists until an explicit reset: a new link without reset is refused (it
    # learns the board's state in its handshake) ...
    no_reset = BoardLinkParams(
        connect_timeout_s=CONNECT_S, period_s=PERIOD_S, timeout_s=TIMEOUT_S, reset_on_connect=False
    )
    link2 = BoardLink(*board.address, clock, no_reset)
    fault2 = link2.read_state().fault
    assert fault2 is not None and "watchdog" in fault2
    link2.close()
    # ... and a link that resets clears it.
    link3 = BoardLink(
        *board.address,
        clock,
        BoardLinkParams(connect_timeout_s=CONNECT_S, period_s=PERIOD_S, timeout_s=TIMEOUT_S),
    )
    assert link3.read_state().fault is None
    assert board.core.state is BoardState.HOLDING
    link3.close()


@pytest.mark.wallclock
def test_dead_board_faults_within_timeout(board: BoardServer) -> None:
    clock = WallClock()
    link = BoardLink(
        *board.address,
        clock,
        BoardLinkParams(connect_timeout_s=CONNECT_S, period_s=PERIOD_S, timeout_s=0.5),
    )
    sent: dict[int, np.ndarray] = {}
    stream(link, clock, 5, PERIOD_S, sent)
    board.stop()
    t0 = clock.now_s()
    fault = None
    while clock.now_s() - t0 < DEADLINE_S and fault is None:
        try:
            link.send_setpoints(ramp(6), clock.now_s())
            fault = link.read_state().fault
        except LinkError as exc:
            fault = str(exc)
        time.sleep(PERIOD_S)
    assert fault is not None and ("unreachable" in fault or "no telemetry" in fault)
    link.close()


@pytest.mark.wallclock
def test_connect_to_nothing_fails_clearly() -> None:
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(LinkError, match="no reply from board"):
        BoardLink(
            "127.0.0.1",
            port,
            WallClock(),
            BoardLinkParams(period_s=PERIOD_S, timeout_s=TIMEOUT_S, connect_timeout_s=0.2),
        )


@pytest.mark.wallclock
def test_explicit_hold_disarms_the_watchdog_until_the_next_command(board: BoardServer) -> None:
    clock = WallClock()
    link = BoardLink(
        *board.address,
        clock,
        BoardLinkParams(connect_timeout_s=CONNECT_S, period_s=PERIOD_S, timeout_s=TIMEOUT_S),
    )
    sent: dict[int, np.ndarray] = {}
    stream(link, clock, 5, PERIOD_S, sent)
    link.hold()
    wait_ack(link, link._seq)
    time.sleep(4 * 3 * PERIOD_S)  # four watchdog periods of silence, announced
    assert board.core.state is BoardState.HOLDING and board.core.fault_bits == FaultBits.NONE
    # The next command re-arms the watchdog: the board's answer to it says TRACKING ...
    link.send_setpoints(ramp(5), clock.now_s())
    answer = wait_ack(link, link._seq)
    tm = link.telemetry()  # the newest frame: that answer (nothing was sent after it)
    assert tm is not None and tm.echo_seq == answer.last_command_seq == link._seq
    assert tm.state is BoardState.TRACKING and tm.fault_bits == FaultBits.NONE
    # ... and as no command follows it, the silence now trips the watchdog.
    assert wait_until(lambda: board.core.state is not BoardState.TRACKING)
    assert board.core.state is BoardState.FAULT and board.core.fault_bits == FaultBits.WATCHDOG
    link.close()


class _StepClock:
    """The link's loop clock, moved by the test (no sleeping past the timeout)."""

    def __init__(self) -> None:
        self.t = 0.0

    def now_s(self) -> float:
        return self.t

    def sleep_until(self, t_s: float) -> None:
        self.t = max(self.t, t_s)


def test_answers_waiting_in_the_socket_are_not_silence() -> None:
    # The host's receiver thread runs below its loop on the loop's CPU: after the host was
    # held off, the loop checks the link before the receiver has read the board's answers.
    # Those answers, in the socket, mean the board is there: no "no telemetry" fault.
    server = BoardServer(BoardCore(IdealMotors(HOME), BoardParams(watchdog_s=5.0))).start()
    clock = _StepClock()
    link = BoardLink(
        *server.address,
        clock,  # type: ignore[arg-type]
        BoardLinkParams(period_s=PERIOD_S, timeout_s=0.1, connect_timeout_s=CONNECT_S),
    )
    try:
        link._stop.set()  # the receiver stops reading: it is "held off"
        link._thread.join(timeout=DEADLINE_S)
        assert not link._thread.is_alive()
        clock.t += 0.01  # after the handshake's answers
        link.send_setpoints(HOME, clock.now_s())
        assert wait_until(lambda: server.datagrams >= 3)  # HELLO, RESET, this POSITION
        time.sleep(0.05)  # its answer is in our socket by now
        clock.t += 1.0  # ten timeouts later on the loop clock
        state = link.read_state()
        assert state.fault is None, state.fault
        assert link.fault is None
        # An empty socket is not waited on: the caller's cycle goes on at once (the
        # receiver's socket timeout, 20 ms, here 5 s, must not apply to this read).
        link._sock.settimeout(5.0)
        w0 = time.perf_counter()
        with link._lock:
            link._drain()
        assert time.perf_counter() - w0 < 1.0
        # And a board that really is gone still faults within the timeout.
        server.stop()
        with pytest.raises(LinkError, match=r"no telemetry from board|unreachable"):
            for _ in range(3):
                link.send_setpoints(HOME, clock.now_s())
                clock.t += 1.0
    finally:
        link.close()
        server.stop()
