"""An unmodified third-party client, scikit-surgerynditracker in vega mode, against the
emulator (run in its own process, as a real Vega would be: ndicapi's ndiPVWRFromFile holds
the GIL while it waits for the reply, so an in-process server could never answer it)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ndicapy")
nditracker = pytest.importorskip("sksurgerynditracker.nditracker")

from drivers.ndi.combined import quat_to_matrix  # noqa: E402
from drivers.ndi.emulator import VegaEmulatorParams  # noqa: E402

# The emulator's 60 Hz frame counter runs on the wall clock (the client must see it advance).
pytestmark = pytest.mark.wallclock

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]

CHILD = """
import sys
sys.path[:0] = [{root!r}, {here!r}]
from ndi_source import ClockedSource
from drivers.ndi.emulator import VegaEmulator, VegaEmulatorParams
emu = VegaEmulator(ClockedSource(), params=VegaEmulatorParams(freeze_tag={tag!r})).start()
print(emu.address[1], flush=True)
sys.stdin.read()  # until the test closes our stdin
emu.stop()
"""


@pytest.fixture
def no_ping_needed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The client pings the address before connecting; this machine may have no ping binary.
    shim = tmp_path / "bin" / "ping"
    shim.parent.mkdir()
    shim.write_text("#!/bin/sh\nexit 0\n")
    shim.chmod(0o755)
    monkeypatch.setenv("PATH", f"{shim.parent}{os.pathsep}{os.environ.get('PATH', '')}")


@pytest.mark.parametrize(("tag", "reply"), [("Polaris Vega 008", "TX"), ("Polaris Vega 009", "BX")])
def test_scikit_surgery_nditracker_tracks_the_base_marker(
    tag: str, reply: str, tmp_path: Path, no_ping_needed: None
) -> None:
    rom = tmp_path / "base_marker.rom"
    rom.write_bytes(bytes(range(256)) * 2)
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD.format(root=str(ROOT), here=str(HERE), tag=tag)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None
        port = int(child.stdout.readline())
        tracker = nditracker.NDITracker(
            {
                "tracker type": "vega",
                "ip address": "127.0.0.1",
                "port": port,
                "romfiles": [str(rom)],
            }
        )
        assert tracker._capture_string.startswith(reply)
        tracker.start_tracking()
        frames = []
        for _ in range(5):
            handles, _, frame_numbers, tracking, quality = tracker.get_frame()
            frames.append(frame_numbers[0])
            assert handles == [1]
            T = np.asarray(tracking[0])
            p = VegaEmulatorParams()
            np.testing.assert_allclose(T[:3, 3], p.camera_from_marker_mm, atol=1e-4)
            np.testing.assert_allclose(
                T[:3, :3], quat_to_matrix(np.asarray(p.camera_from_marker_quat)), atol=1e-6
            )
            assert quality[0] == pytest.approx(p.marker_rms_mm, abs=1e-6)
            time.sleep(0.03)
        assert frames == sorted(frames) and frames[-1] > frames[0]  # the 60 Hz counter runs
        tracker.stop_tracking()
        tracker.close()
    finally:
        if child.stdin is not None:
            child.stdin.close()
        child.wait(timeout=10)
