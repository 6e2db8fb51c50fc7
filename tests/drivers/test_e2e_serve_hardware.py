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
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("ndicapy")

from service.api.client import ApiError, Client

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "test-token-0123456789abcdef"

# A 10 ms cycle and a board watchdog of 6 periods: neither may trip on the pauses of a
# loaded 2-core test machine, which are not what this test is about (the link's loss is).
# At the product's default 20 ms (2 periods here) one cycle held off by 10 ms more tripped
# it: in CI the loop process (SCHED_FIFO, a CPU of its own) once went 32 ms between two
# cycles. Overruns are counted but fault only when a whole window overruns.
WATCHDOG_MS = 60.0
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
HARDWARE = """
[hardware]
board = "udp://127.0.0.1:{board_port}"
tracker = "ndi://127.0.0.1:{vega_port}"
rom = "{rom}"
board_watchdog_ms = {watchdog_ms}
"""

pytestmark = pytest.mark.wallclock


class CountingRelay:
    """UDP between the service (front) and the board (back), in a process of its own
    (udp_relay.py says why): forwards both ways and counts the host's datagrams. It
    outlives the board behind it (a dead port is not an error)."""

    def __init__(self, board: tuple[str, int]) -> None:
        cmd = [sys.executable, str(Path(__file__).with_name("udp_relay.py")), *map(str, board)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        hello = json.loads(self._line())
        self.address = ("127.0.0.1", int(hello["port"]))
        self.realtime = str(hello["realtime"])

    def _line(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        assert line, f"the relay ended (exit code {self.proc.poll()})"
        return line

    def _ask(self, what: str) -> str:
        assert self.proc.stdin is not None
        self.proc.stdin.write(what + "\n")
        self.proc.stdin.flush()
        return self._line()

    def count(self) -> int:
        return int(self._ask("count"))

    def worst_gaps_ms(self) -> dict[str, Any]:
        """The 3 longest gaps between the host's datagrams, as (gap ms, s since the first),
        by the kernel's arrival stamps and by the relay's reads (the board sees the latter:
        a gap in the reads that is not in the arrivals says the relay was held off)."""
        return {**json.loads(self._ask("gaps")), "relay": self.realtime}

    def stop(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def start_emulator(board_port: int = 0, vega_port: int = 0) -> tuple[subprocess.Popen[str], Any]:
    cmd = [sys.executable, "-m", "service.cli", "emulate", "--duration-s", "180"]
    cmd += ["--board-port", str(board_port), "--vega-port", str(vega_port)]
    cmd += ["--watchdog-ms", str(WATCHDOG_MS)]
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
    assert ends["watchdog_ms"] == WATCHDOG_MS, ends
    board_port, vega_port = _port(ends["board"]), _port(ends["tracker"])
    relay = CountingRelay(("127.0.0.1", board_port))
    rom = tmp_path / "base_marker.rom"
    rom.write_bytes(bytes(range(256)) * 2)
    cfg = tmp_path / "hw.toml"
    hardware = HARDWARE.format(
        board_port=relay.address[1], vega_port=vega_port, rom=rom, watchdog_ms=WATCHDOG_MS
    )
    cfg.write_text(SCENARIO + hardware)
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
