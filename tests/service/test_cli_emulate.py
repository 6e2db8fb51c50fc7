"""`contiq emulate` says what real time it got in its first line and, stopped by SIGTERM,
prints what it saw (the board's datagrams and their longest wait in the socket's queue)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("realtime", [True, False])
def test_emulate_reports_its_grants_and_its_figures_on_sigterm(realtime: bool) -> None:
    cmd = [sys.executable, "-m", "service.cli", "emulate", "--board-port", "0"]
    cmd += ["--vega-port", "0", "--duration-s", "60"] + ([] if realtime else ["--no-realtime"])
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        hello = json.loads(proc.stdout.readline())
        assert hello["board"].startswith("udp://") and hello["tracker"].startswith("ndi://")
        grants = " | ".join(hello["realtime"])
        if realtime:
            # Granted or refused, it is said (the machine decides which).
            assert "interpreter: switch interval 0.5 ms" in grants
            assert "SCHED_FIFO" in grants
        else:
            assert grants == "real time: not asked (--no-realtime)"
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    stopped = [json.loads(x)["stopped"] for x in rest.splitlines() if x.startswith('{"stopped"')]
    assert len(stopped) == 1
    s = stopped[0]
    assert s["datagrams"] == 0 and s["board_state"] == "BOOT" and s["board_fault"] == ""
    assert s["max_rx_delay_ms"] == 0.0
    # Its start-up heap is out of the collector's reach: a full collection over it held the
    # interpreter lock (the board's replies with it) for 180-205 ms, past the host's 100 ms
    # link timeout. The collections it did run are counted and timed.
    assert s["gc"]["frozen_objects"] > 10_000
    # Granted SCHED_FIFO, its serving threads run above the plant's stepper (at one FIFO
    # priority a busy step held the board's datagrams in the queue until it slept).
    if "SCHED_FIFO priority 40 granted" in " | ".join(hello["realtime"]):
        assert s["thread_priorities"] == {"board": 42, "vega": 41}
    else:
        assert s["thread_priorities"] == {}
    assert len(s["gc"]["collections"]) == 3 and len(s["gc"]["max_ms"]) == 3
