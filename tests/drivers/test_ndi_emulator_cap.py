"""The Vega emulator serves at most ``max_clients`` connections at once: a flood of
connections is closed at once, costs no thread, and the clients it serves go on."""

from __future__ import annotations

import socket
import time

import pytest
from ndi_source import ClockedSource

from drivers.ndi import VegaEmulator, VegaEmulatorParams

pytestmark = pytest.mark.wallclock


def test_connections_beyond_the_cap_are_closed_and_cost_no_thread() -> None:
    emu = VegaEmulator(ClockedSource(latency_s=0.0), params=VegaEmulatorParams(max_clients=2))
    emu.start()
    held: list[socket.socket] = []
    try:
        for _ in range(2):
            held.append(socket.create_connection(emu.address, timeout=5.0))
        time.sleep(0.2)
        threads = len([t for t in emu._threads if t.is_alive()])
        extra = []
        for _ in range(20):
            s = socket.create_connection(emu.address, timeout=5.0)
            extra.append(s)
        deadline = time.monotonic() + 5.0
        while emu.refused < 20 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert emu.refused == 20
        for s in extra:
            s.settimeout(2.0)
            assert s.recv(16) == b""  # closed by the emulator, unserved
            s.close()
        assert len([t for t in emu._threads if t.is_alive()]) == threads
        # The clients it serves still get answers.
        held[0].sendall(b"APIREV \r")
        held[0].settimeout(5.0)
        assert held[0].recv(64)
    finally:
        for s in held:
            s.close()
        emu.stop()
