"""End to end: the service in this process, `contiq emulate` (the simulator served as the
motor board and an NDI Vega) in another, over loopback only, configured by the scenario
file alone."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("ndicapy")

from service.config.load import load_scenario
from service.config.scenario import ScenarioError
from service.runner import run_scenario

ROOT = Path(__file__).resolve().parents[2]

# Three straight moves near the cube centre at 10 mm/s, closed loop: ~10 s, at the paper's
# 20 ms cycle (docs/hardware.md has the 5 ms cube). Both processes run in real time: on a
# busy 2-core machine the service or the emulator is now and then off the CPU for 30-100 ms
# (measured with two busy loops running: the tracking error over the wire stayed within 5 %
# of the in-process run's; what failed was the board's watchdog, 3 cycles without a
# command, in about one run in three at the old 10 ms cycle and one in six at 20 ms). A run
# that ends in such a timing fault says the machine was busy, not that the loop is wrong:
# it is run again on a fresh emulator, up to ATTEMPTS runs; any other fault fails at once.
SCENARIO = """
version = 1
name = "e2e-waypoints"
seed = 0
settle_s = 0.5

[controller]
type = "qp"
loop = "closed"
period_ms = 20.0

[trajectory]
kind = "waypoints"
waypoints_mm = [[20.0, 0.0, 205.0], [20.0, 20.0, 205.0], [0.0, 20.0, 215.0], [0.0, 0.0, 205.0]]
v_max_mm_s = 10.0

# The fixed nominal model: what this compares is the path over the wire, and with online
# identification the run is sensitive to the last bit of every timestamp (measured: 0.443
# over the wire against 0.329 mm in process, and 0.342 against 0.434 with smooth_hz = 0,
# whether the identified model became trusted differing between the two).
[estimator]
identify = false
"""


class Emulator:
    def __init__(self, scenario: Path) -> None:
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "service.cli",
                "emulate",
                "--scenario",
                str(scenario),
                "--vega-port",
                "0",
                "--board-port",
                "0",
                "--duration-s",
                "120",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        self.endpoints: dict[str, Any] = json.loads(line)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)


ATTEMPTS = 3
TIMING_FAULTS = (
    "board fault: watchdog",  # the board heard no command for 3 cycles
    "no telemetry from board",  # the service heard nothing for the link timeout
    "sustained deadline overruns",
    "tracker stale",
)


def hardware_file(tmp: Path, emu: Emulator, extra: str = "") -> Path:
    rom = tmp / "base_marker.rom"
    rom.write_bytes(bytes(range(256)) * 2)
    p = tmp / "hw.toml"
    p.write_text(
        SCENARIO
        + extra
        + f'\n[hardware]\nboard = "{emu.endpoints["board"]}"\n'
        + f'tracker = "{emu.endpoints["tracker"]}"\nrom = "{rom}"\n'
    )
    return p


@pytest.fixture
def sim_file(tmp_path: Path) -> Path:
    p = tmp_path / "sim.toml"
    p.write_text(SCENARIO)
    return p


def test_hardware_section_validated(tmp_path: Path, sim_file: Path) -> None:
    base = SCENARIO + '\n[hardware]\nboard = "udp://127.0.0.1:9"\n'
    bad = tmp_path / "bad.toml"
    bad.write_text(base.replace("udp://127.0.0.1:9", "tcp://x"))
    with pytest.raises(ScenarioError, match=r"hardware\.board"):
        load_scenario(bad)
    bad.write_text(base)  # closed loop, no tracker
    with pytest.raises(ScenarioError, match=r"hardware\.tracker"):
        load_scenario(bad)
    bad.write_text(base + 'tracker = "ndi://127.0.0.1:1"\nrom = "/nonexistent.rom"\n')
    with pytest.raises(ScenarioError, match=r"hardware\.rom"):
        load_scenario(bad)


def run_over_the_wire(tmp_path: Path, sim_file: Path) -> dict[str, Any]:
    """The scenario against a fresh `contiq emulate`, again (up to ATTEMPTS runs in all)
    only while a run ends in a timing fault."""
    timing: list[list[str]] = []
    for _ in range(ATTEMPTS):
        emu = Emulator(sim_file)
        try:
            hw = run_scenario(load_scenario(hardware_file(tmp_path, emu))).summary
        finally:
            emu.kill()
        reasons = [str(f["reason"]) for f in hw["faults"]]
        if not any(t in r for r in reasons for t in TIMING_FAULTS):
            return hw
        timing.append(reasons)
        warnings.warn(
            f"run over the wire ended in a timing fault, run again: {reasons}", stacklevel=1
        )
    pytest.fail(f"every run over the wire ended in a timing fault (machine too busy?): {timing}")


@pytest.mark.wallclock
def test_closed_loop_over_the_wire_matches_the_in_process_simulation(
    tmp_path: Path, sim_file: Path
) -> None:
    hw = run_over_the_wire(tmp_path, sim_file)
    sim = run_scenario(load_scenario(sim_file)).summary
    assert hw["state"] == "ENABLED" and not hw["faults"], hw["faults"]
    assert sum(hw["violations"].values()) == 0
    m_hw, m_sim = hw["error_mm"]["measured"]["mean"], sim["error_mm"]["measured"]["mean"]
    assert abs(m_hw - m_sim) <= 0.2 * m_sim, (m_hw, m_sim)
    assert hw["hardware"]["tracker_counts"]["frames"] > 500  # 60 Hz over ~10 s
    assert hw["hardware"]["board_counters"]["bad_crc"] == 0
    # The wall-clock run had its loop in a process of its own (and said what the OS
    # granted it); the lock-step simulation ran here, in one process.
    assert hw["loop_process"]["pid"] != os.getpid()
    assert {r.split(":")[0] for r in hw["loop_process"]["realtime"]} == {
        "scheduling",
        "memory",
        "affinity",
    }
    assert "loop_process" not in sim
    # Its timing is in the summary: every slot either ran or was counted as skipped.
    t = hw["timing"]
    assert t["cycles"] == hw["cycles"] and t["period_us"] == 20_000.0


def kill_mid_run(tmp: Path, sim_file: Path) -> tuple[dict[str, Any], bool, float, float]:
    """Start a run against a fresh emulator, kill the emulator some 5 s into the run (40 %
    of its planned time, by its progress: the loop process takes a few seconds to start
    before that): (the summary, whether the run was still going when killed, wall times of
    the kill and of the run's end)."""
    emu = Emulator(sim_file)
    path = hardware_file(tmp, emu, f'\n[telemetry]\nrrd = "{tmp / "run.rrd"}"\n')
    result: dict[str, Any] = {}
    into = threading.Event()

    def progress(x: float) -> None:
        if x >= 0.4:
            into.set()

    def run() -> None:
        try:
            result["summary"] = run_scenario(load_scenario(path), progress=progress).summary
        finally:
            into.set()

    th = threading.Thread(target=run)
    th.start()
    into.wait(timeout=60.0)  # past the approach move, into the measured part
    running = th.is_alive()
    t_kill = time.perf_counter()
    emu.kill()
    th.join(timeout=60)
    t_end = time.perf_counter()
    assert not th.is_alive()
    return result["summary"], running, t_kill, t_end


@pytest.mark.wallclock
def test_killing_the_emulator_faults_within_a_few_cycles(tmp_path: Path, sim_file: Path) -> None:
    for attempt in range(ATTEMPTS):
        tmp = tmp_path / str(attempt)
        tmp.mkdir()
        s, running, t_kill, t_end = kill_mid_run(tmp, sim_file)
        if running:
            break
        # It ended before the kill: only a timing fault may have ended it. (With the rrd
        # recording on, the service's loop stalls for 50-100 ms now and then even on an idle
        # machine, past the board's 3-cycle watchdog: measured, 4 of 11 ten-second runs with
        # the recording ended so, none without it.)
        reasons = [str(f["reason"]) for f in s["faults"]]
        assert any(t in r for r in reasons for t in TIMING_FAULTS), s["faults"]
        warnings.warn(
            f"ended in a timing fault before the kill, run again: {reasons}", stacklevel=1
        )
    else:
        pytest.fail("every run ended in a timing fault before the kill (machine too busy?)")
    rrd = tmp / "run.rrd"
    assert s["state"] == "FAULT"
    reason = s["faults"][-1]["reason"]
    assert "actuator link" in reason or "tracker" in reason, reason
    # The run stopped (and stopped commanding) soon after the kill, not at the trajectory end
    # (some 5 s later): in run time within 2 s of it, and the run was over (its recording
    # closed) within 3 s of wall time.
    assert t_end - t_kill < 3.0
    assert s["duration_s"] < 7.0
    assert s["error_mm"]["measured"]["mean"] < 5.0  # the part before the kill was measured
    assert rrd.is_file() and rrd.stat().st_size > 0  # the recording is kept
