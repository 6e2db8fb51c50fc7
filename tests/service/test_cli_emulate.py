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
        assert hello["watchdog_ms"] == 20.0  # hardware.board_watchdog_ms's default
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


def test_emulate_takes_the_boards_watchdog_and_refuses_a_bad_one() -> None:
    base = [sys.executable, "-m", "service.cli", "emulate", "--board-port", "0"]
    base += ["--vega-port", "0", "--duration-s", "60", "--no-realtime"]
    proc = subprocess.Popen(
        [*base, "--watchdog-ms", "60"], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        assert json.loads(proc.stdout.readline())["watchdog_ms"] == 60.0
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    for bad in ("nan", "0", "-5", "1e9"):
        r = subprocess.run([*base, "--watchdog-ms", bad], cwd=ROOT, capture_output=True, text=True)
        assert r.returncode == 2, (bad, r.stdout, r.stderr)
        assert "--watchdog-ms must be in [0.1, 10000] ms" in r.stderr, r.stderr
        assert r.stdout == ""  # nothing served
