"""End to end: the service in this process, `contiq emulate` (the simulator served as the
motor board and an NDI Vega) in another, over loopback only, configured by the scenario
file alone."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("ndicapy")

from service.config.load import load_scenario
from service.config.scenario import ScenarioError
from service.runner import run_scenario

ROOT = Path(__file__).resolve().parents[2]

# Three straight moves near the cube centre at 10 mm/s, closed loop: ~10 s. A 10 ms cycle:
# the board's watchdog (3 cycles) must not trip on the pauses of a loaded test process
# (garbage collection, other tests' leftover threads); docs/hardware.md has the 5 ms cube.
SCENARIO = """
version = 1
name = "e2e-waypoints"
seed = 0
settle_s = 0.5

[controller]
type = "qp"
loop = "closed"
period_ms = 10.0

[trajectory]
kind = "waypoints"
waypoints_mm = [[20.0, 0.0, 205.0], [20.0, 20.0, 205.0], [0.0, 20.0, 215.0], [0.0, 0.0, 205.0]]
v_max_mm_s = 10.0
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


def test_closed_loop_over_the_wire_matches_the_in_process_simulation(
    tmp_path: Path, sim_file: Path
) -> None:
    emu = Emulator(sim_file)
    try:
        hw = run_scenario(load_scenario(hardware_file(tmp_path, emu))).summary
    finally:
        emu.kill()
    sim = run_scenario(load_scenario(sim_file)).summary
    assert hw["state"] == "ENABLED" and not hw["faults"], hw["faults"]
    assert sum(hw["violations"].values()) == 0
    m_hw, m_sim = hw["error_mm"]["measured"]["mean"], sim["error_mm"]["measured"]["mean"]
    assert abs(m_hw - m_sim) <= 0.2 * m_sim, (m_hw, m_sim)
    assert hw["hardware"]["tracker_counts"]["frames"] > 500  # 60 Hz over ~10 s
    assert hw["hardware"]["board_counters"]["bad_crc"] == 0


def test_killing_the_emulator_faults_within_a_few_cycles(tmp_path: Path, sim_file: Path) -> None:
    emu = Emulator(sim_file)
    rrd = tmp_path / "run.rrd"
    path = hardware_file(tmp_path, emu, f'\n[telemetry]\nrrd = "{rrd}"\n')
    result: dict[str, Any] = {}

    def run() -> None:
        result["summary"] = run_scenario(load_scenario(path)).summary

    th = threading.Thread(target=run)
    th.start()
    time.sleep(5.0)  # past the approach move, into the measured part
    t_kill = time.perf_counter()
    emu.kill()
    th.join(timeout=30)
    t_end = time.perf_counter()
    assert not th.is_alive()
    s = result["summary"]
    assert s["state"] == "FAULT"
    reason = s["faults"][-1]["reason"]
    assert "actuator link" in reason or "tracker" in reason, reason
    # The run stopped (and stopped commanding) soon after the kill, not at the trajectory end.
    assert t_end - t_kill < 2.0
    assert s["duration_s"] < 7.0
    assert s["error_mm"]["measured"]["mean"] < 5.0  # the part before the kill was measured
    assert rrd.is_file() and rrd.stat().st_size > 0  # the recording is kept
