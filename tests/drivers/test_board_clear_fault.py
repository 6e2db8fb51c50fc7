"""A fault the board latched is cleared only by the operator's explicit command
(``contiq board clear-fault``), never as a side effect of the next run's connection."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.board import BoardCore, BoardParams, BoardServer, BoardState, FaultBits, IdealMotors
from service.cli import main
from service.config import build

pytestmark = pytest.mark.wallclock

HOME = np.array([0.0, 60.0, 0.0, 0.0, 0.0, 0.0])


def test_a_latched_fault_stays_until_the_explicit_clear(capsys: pytest.CaptureFixture[str]) -> None:
    core = BoardCore(IdealMotors(HOME), BoardParams())
    server = BoardServer(core).start()
    try:
        host, port = server.address
        address = f"udp://{host}:{port}"
        assert main(["board", "clear-fault", address]) == 0
        assert "no fault latched" in capsys.readouterr().out
        # The board latches a watchdog fault (as when an earlier host vanished mid-motion).
        with server.lock:
            core.state = BoardState.FAULT
            core.fault_bits = FaultBits.WATCHDOG
        # What a run's connection does: it learns of the fault and does not clear it.
        cfg = build.HardwareConfig((host, port), None, None, 0.5, 2.0, 0.014, np.eye(4))
        link = build._board_link(cfg, build.WallClock(), 0.01)
        fault = link.read_state().fault
        link.close()
        assert fault is not None and "watchdog" in fault
        assert core.state is BoardState.FAULT
        # The operator's command clears it, and says what it cleared.
        assert main(["board", "clear-fault", address]) == 0
        out = capsys.readouterr().out
        assert "cleared board fault: watchdog" in out
        deadline = time.monotonic() + 5.0
        while core.state is BoardState.FAULT and time.monotonic() < deadline:
            time.sleep(0.01)
        assert core.state is not BoardState.FAULT
    finally:
        server.stop()
