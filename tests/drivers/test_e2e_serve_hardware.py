"""End to end: ``contiq serve`` with a ``[hardware]`` section drives the emulated devices
(``contiq emulate``: the simulator served as the motor board and an NDI Vega), over
loopback only, through a counting UDP relay in front of the board.

Serve, enable, a cube move with telemetry; kill the board emulator by its pid: FAULT with
the reason, and nothing more is sent to the board; start it again: the fault stays until
the operator's explicit command, which reconnects; then enable works.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("ndicapy")

from service.api.client import ApiError, Client

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "test-token-0123456789abcdef"

# A 10 ms cycle: the board's watchdog (3 declared periods) must not trip on the pauses of a
# loaded 2-core test machine; overruns are counted but fault only when a whole window
# overruns.
SCENARIO = """
version = 1
name = "e2e-serve-hardware"
seed = 0

[controller]
type = "qp"
loop = "closed"
period_ms = 10.0

[safety]
overrun_window = 50
overrun_fault_count = 50
"""

pytestmark = pytest.mark.wallclock


class CountingRelay:
    """UDP between the service (front) and the board (back): forwards both ways and counts
    the host's datagrams. It outlives the board behind it (a dead port is not an error)."""

    def __init__(self, board: tuple[str, int]) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.board = board
        self.address = self.front.getsockname()
        self.host: tuple[str, int] | None = None
        self.from_host = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65536)
                except OSError:
                    continue
                try:
                    if sock is self.front:
                        self.host = addr
                        with self._lock:
                            self.from_host += 1
                        self.back.sendto(data, self.board)
                    elif self.host is not None:
                        self.front.sendto(data, self.host)
                except OSError:
                    pass  # the board is down: the datagram is lost, as on a real LAN

    def count(self) -> int:
        with self._lock:
            return self.from_host

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.front.close()
        self.back.close()


def start_emulator(board_port: int = 0, vega_port: int = 0) -> tuple[subprocess.Popen[str], Any]:
    cmd = [sys.executable, "-m", "service.cli", "emulate", "--duration-s", "180"]
    cmd += ["--board-port", str(board_port), "--vega-port", str(vega_port)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    return proc, json.loads(proc.stdout.readline())


def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


#: Faults that say the shared machine stalled a process (not what this test is about): an
#: attempt that meets one before the kill is repeated, up to ATTEMPTS in all.
TIMING_FAULTS = ("watchdog", "no telemetry", "sustained deadline overruns", "tracker stale")
ATTEMPTS = 3


class TimingFault(Exception):
    """The service faulted on a timing fault before the test killed the board."""


def test_serve_drives_the_hardware_faults_on_link_loss_and_recovers_on_command(
    tmp_path: Path,
) -> None:
    for attempt in range(ATTEMPTS):
        try:
            _attempt(tmp_path / f"attempt{attempt}")
            return
        except TimingFault as exc:
            warnings.warn(f"attempt {attempt + 1}: {exc}; repeated", stacklevel=1)
    pytest.fail(f"every one of {ATTEMPTS} attempts met a timing fault before the kill")


def _check_no_timing_fault(c: Client) -> None:
    st = c.operating_state()
    reason = st.get("fault_reason") or ""
    if st["state"] == "FAULT" and any(k in reason for k in TIMING_FAULTS):
        raise TimingFault(reason)


def _attempt(tmp_path: Path) -> None:
    tmp_path.mkdir(parents=True)
    emu, ends = start_emulator()
    board_port, vega_port = _port(ends["board"]), _port(ends["tracker"])
    relay = CountingRelay(("127.0.0.1", board_port))
    rom = tmp_path / "base_marker.rom"
    rom.write_bytes(bytes(range(256)) * 2)
    cfg = tmp_path / "hw.toml"
    cfg.write_text(
        SCENARIO
        + f'\n[hardware]\nboard = "udp://127.0.0.1:{relay.address[1]}"\n'
        + f'tracker = "ndi://127.0.0.1:{vega_port}"\nrom = "{rom}"\n'
    )
    port_file = tmp_path / "port.json"
    env = dict(os.environ, CONTIQ_TOKEN=TOKEN)
    server = subprocess.Popen(
        [
            *(sys.executable, "-m", "service.cli", "serve", str(cfg)),
            *("--port", "0", "--port-file", str(port_file)),
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    emu2: subprocess.Popen[str] | None = None
    try:
        deadline = time.monotonic() + 60.0
        while not port_file.exists():
            assert server.poll() is None, server.communicate()[0]
            assert time.monotonic() < deadline, "the service did not start"
            time.sleep(0.05)
        url = f"http://127.0.0.1:{json.loads(port_file.read_text())['port']}"
        c = Client(url, token=TOKEN)
        assert relay.count() > 0  # the service talks to the board: no built-in simulator

        try:
            c.enable(timeout_s=10.0)
        except ApiError:
            _check_no_timing_fault(c)
            raise
        motion = c.move_cp(kind="cube", edge_mm=10.0, limits={"v_max_mm_s": 10.0})
        frames = []
        for msg in c.telemetry(rate_hz=20.0):
            frames.append(msg)
            if len(frames) >= 20:
                break
        _check_no_timing_fault(c)
        assert motion.status()["status"] == "active", motion.status()
        assert c.operating_state()["state"] == "ENABLED"
        moved = c.measured_cp()
        assert len(frames) == 20

        # Kill the board (and the tracker) by its pid.
        t_kill = time.monotonic()
        os.kill(emu.pid, signal.SIGKILL)
        emu.wait(timeout=10)
        while True:
            st = c.operating_state()
            if st["state"] == "FAULT":
                break
            assert time.monotonic() - t_kill < 5.0, st
            time.sleep(0.01)
        t_fault = time.monotonic() - t_kill
        print(f"FAULT seen {t_fault:.3f} s after the kill: {st['fault_reason']}")
        assert st["fault_reason"], st
        assert "actuator link" in st["fault_reason"] or "tracker" in st["fault_reason"]
        # Budget: the link's 100 ms timeout plus a busy machine's scheduling and polling.
        assert t_fault < 1.0, t_fault
        sent = relay.count()
        time.sleep(0.5)
        assert relay.count() == sent, "commands were sent after the FAULT"
        assert motion.status()["status"] != "active"

        # The board comes back on the same ports: the fault stays until the operator says.
        emu2, _ = start_emulator(board_port, vega_port)
        time.sleep(1.5)
        assert c.operating_state()["state"] == "FAULT"
        assert relay.count() == sent
        c.disable(timeout_s=15.0)
        assert relay.count() > sent  # the explicit command reconnected the board
        c.enable(timeout_s=10.0)
        assert c.operating_state()["state"] == "ENABLED"
        assert moved.shape == (3,)
    finally:
        if server.poll() is None:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(timeout=20)
            except subprocess.TimeoutExpired:
                server.kill()
        for p in (emu, emu2):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        relay.stop()
