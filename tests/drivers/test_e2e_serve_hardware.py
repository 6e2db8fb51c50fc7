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
import struct
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("ndicapy")

from service.api.client import ApiError, Client

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "test-token-0123456789abcdef"
# Linux's SO_TIMESTAMPNS (not exported by the socket module): kernel receive times.
_SO_TIMESTAMPNS = 35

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
        # The host's datagrams as the kernel stamped their arrival and as this thread read
        # them (s, wall clock): the board's watchdog sees the reads, so gaps there that
        # are not in the arrivals say that the relay (this process) was held off.
        self.arrivals: list[float] = []
        self.reads: list[float] = []
        self.front.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                try:
                    data, anc, _flags, addr = sock.recvmsg(65536, socket.CMSG_SPACE(16))
                except OSError:
                    continue
                try:
                    if sock is self.front:
                        self._gaps(anc)
                        self.host = addr
                        with self._lock:
                            self.from_host += 1
                        self.back.sendto(data, self.board)
                    elif self.host is not None:
                        self.front.sendto(data, self.host)
                except OSError:
                    pass  # the board is down: the datagram is lost, as on a real LAN

    def _gaps(self, anc: list[tuple[int, int, bytes]]) -> None:
        read_s = time.time()
        arrival_s = read_s
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                sec, nsec = struct.unpack("qq", payload[:16])
                arrival_s = sec + nsec * 1e-9
        self.arrivals.append(arrival_s)
        self.reads.append(read_s)

    def worst_gaps_ms(self, n: int = 3) -> dict[str, list[tuple[float, float]]]:
        """The ``n`` longest gaps between the host's datagrams, as (gap ms, s since the
        first datagram) for their arrivals and for the relay's reads."""
        out: dict[str, list[tuple[float, float]]] = {}
        for name, ts in (("arrival", self.arrivals[:]), ("read", self.reads[:])):
            t = np.asarray(ts)
            if t.size < 2:
                out[name] = []
                continue
            g = np.diff(t)
            top = np.argsort(g)[::-1][:n]
            out[name] = [(round(g[i] * 1e3, 1), round(t[i + 1] - t[0], 2)) for i in top]
        return out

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


def _check_no_timing_fault(
    c: Client, emu: subprocess.Popen[str], ends: dict[str, Any], relay: CountingRelay
) -> None:
    st = c.operating_state()
    reason = st.get("fault_reason") or ""
    if st["state"] == "FAULT" and any(k in reason for k in TIMING_FAULTS):
        raise TimingFault(f"{reason} ({_timing_report(c, emu, ends, relay)})")


def _timing_report(
    c: Client, emu: subprocess.Popen[str], ends: dict[str, Any], relay: CountingRelay
) -> str:
    """Who was held off: the host's loop (its gaps), this process's relay (its reads
    against the arrivals), the emulator (its figures at exit); and what each was granted."""
    stats = c.stats()
    keys = ("gap_us", "worst_recent_gaps", "late_cycles", "skipped_cycles", "realtime")
    host = {k: stats.get(k) for k in keys}
    emu.send_signal(signal.SIGTERM)
    try:
        out, _ = emu.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        emu.kill()
        out, _ = emu.communicate()
    emulator = out.strip().splitlines()[-1] if out.strip() else "(no figures)"
    return (
        f"host: {json.dumps(host)}; relay: {json.dumps(relay.worst_gaps_ms())}; "
        f"emulator: realtime {json.dumps(ends.get('realtime'))}, at exit {emulator}; "
        f"load average {os.getloadavg()}"
    )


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
            _check_no_timing_fault(c, emu, ends, relay)
            raise
        motion = c.move_cp(kind="cube", edge_mm=10.0, limits={"v_max_mm_s": 10.0})
        frames = []
        for msg in c.telemetry(rate_hz=20.0):
            frames.append(msg)
            if len(frames) >= 20:
                break
        _check_no_timing_fault(c, emu, ends, relay)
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
