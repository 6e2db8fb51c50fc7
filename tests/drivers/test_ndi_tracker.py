"""The NDI driver (ndicapi) against the Vega emulator over loopback TCP."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ndi_source import ClockedSource, tip_mm

pytest.importorskip("ndicapy")

from drivers.clock import WallClock
from drivers.interfaces import LinkError, Tracker
from drivers.ndi import (
    NdiTracker,
    NdiTrackerParams,
    VegaEmulator,
    VegaEmulatorParams,
    parse_ndi_address,
)
from drivers.ndi.combined import ascii_reply


@pytest.fixture
def rom(tmp_path: Path) -> str:
    p = tmp_path / "base_marker.rom"
    p.write_bytes(bytes(range(256)) * 3)
    return str(p)


# These tests run the driver against the emulator in real time, in this process: on a busy
# machine a thread can be off the CPU for tens of ms, so waits poll for what must happen
# until a deadline of seconds (only a failing test waits that long).
DEADLINE_S = 10.0


def wait_for(pred: Any, timeout_s: float = DEADLINE_S) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.005)
    return False


def collect(tr: NdiTracker, duration_s: float, at_least: int = 0) -> list[Any]:
    """Each new sample, for ``duration_s`` and until there are ``at_least`` of them."""
    out, last = [], None
    t0 = time.monotonic()
    while time.monotonic() - t0 < duration_s or (
        len(out) < at_least and time.monotonic() - t0 < DEADLINE_S
    ):
        s = tr.latest()
        if s is not None and (last is None or s.frame != last):
            out.append(s)
            last = s.frame
        time.sleep(0.002)
    return out


def latest(tr: NdiTracker) -> Any:
    s = tr.latest()
    assert s is not None
    return s


def test_parse_ndi_address() -> None:
    assert parse_ndi_address("ndi://10.0.0.5") == ("10.0.0.5", 8765)
    assert parse_ndi_address("ndi://127.0.0.1:9000") == ("127.0.0.1", 9000)
    for bad in ("tcp://h:1", "ndi://", "ndi://h:0", "ndi://h:x"):
        with pytest.raises(ValueError, match="ndi://HOST"):
            parse_ndi_address(bad)


def test_params_validated(rom: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such ROM"):
        NdiTrackerParams(latency_s=0.014, rom_path=str(tmp_path / "nope.rom"))
    big = tmp_path / "big.rom"
    big.write_bytes(b"x" * 2000)
    with pytest.raises(ValueError, match="2000 bytes"):
        NdiTrackerParams(latency_s=0.014, rom_path=str(big))
    with pytest.raises(ValueError, match="poll_hz"):
        NdiTrackerParams(latency_s=0.014, rom_path=rom, poll_hz=0.0)


@pytest.mark.wallclock
def test_samples_in_marker_frame_with_frame_times(rom: str) -> None:
    src = ClockedSource(latency_s=0.014)
    clock = WallClock()
    emu = VegaEmulator(src).start()
    tr = NdiTracker(*emu.address, clock, NdiTrackerParams(latency_s=0.014, rom_path=rom))
    try:
        assert isinstance(tr, Tracker)
        assert tr.wait_connected(DEADLINE_S), tr.last_error
        assert "Vega" in tr.version
        samples = collect(tr, 0.6, at_least=25)  # ~36 frames at 60 Hz in 0.6 s
        assert len(samples) >= 25
        frames = [s.frame for s in samples]
        assert frames == sorted(set(frames))  # each frame once, in order
        for s in samples:
            assert s.valid and s.position_mm is not None
            # TX carries 0.01 mm; the marker pose is exact in the format
            np.testing.assert_allclose(s.position_mm, tip_mm(s.frame), atol=0.0051 * 3**0.5)
        # Acquisition times follow the frame counter: 1/60 s apart, except when the clock
        # offset (a running minimum over arrivals) improves, which only moves them earlier
        # by less than a polling period (after the first few frames after connecting).
        dt = np.diff([s.timestamp_s for s in samples[5:]]) / np.diff(frames[5:])
        assert np.all(dt <= 1 / 60 + 1e-9) and np.all(dt >= 1 / 60 - 0.008)
        assert np.mean(np.abs(dt - 1 / 60) < 1e-9) >= 0.7
        # ... and sit one latency before arrival (polling adds at most a few ms).
        lag = np.array([s.meta["rx_s"] - s.timestamp_s for s in samples])
        assert np.all(lag >= 0.014 - 0.002)
        assert np.median(lag) < 0.014 + 0.010
        assert emu.commands["PVWR"] == 16 and emu.commands["PENA"] == 1
    finally:
        tr.close()
        emu.stop()
    with pytest.raises(LinkError, match="closed"):
        tr.latest()


@pytest.mark.wallclock
def test_missing_stray_and_missing_marker_are_invalid(rom: str) -> None:
    src = ClockedSource()
    emu = VegaEmulator(src).start()
    tr = NdiTracker(*emu.address, WallClock(), NdiTrackerParams(latency_s=0.014, rom_path=rom))
    try:
        assert tr.wait_connected(DEADLINE_S), tr.last_error
        assert wait_for(lambda: (s := tr.latest()) is not None and s.valid)
        src.occluded.set()
        assert wait_for(lambda: not latest(tr).valid)
        s = latest(tr)
        assert s.position_mm is None and s.meta["strays"] == 0
        src.occluded.clear()
        assert wait_for(lambda: latest(tr).valid)
        emu.set_marker_visible(False)
        assert wait_for(lambda: not latest(tr).valid)
        assert latest(tr).meta.get("marker_missing") == 1.0
    finally:
        tr.close()
        emu.stop()


@pytest.mark.wallclock
def test_reconnects_after_the_tracker_restarts(rom: str) -> None:
    src = ClockedSource()
    emu = VegaEmulator(src).start()
    host, port = emu.address
    tr = NdiTracker(
        host, port, WallClock(), NdiTrackerParams(latency_s=0.014, rom_path=rom, reconnect_s=0.05)
    )
    try:
        assert tr.wait_connected(DEADLINE_S)
        assert wait_for(lambda: tr.latest() is not None)
        emu.stop()
        assert wait_for(lambda: not tr.connected.is_set())
        assert tr.last_error is not None
        frozen = tr.latest()
        assert frozen is not None
        time.sleep(0.1)
        assert tr.latest() is frozen  # no new frames while disconnected
        emu2 = VegaEmulator(src, host, port).start()
        try:
            assert wait_for(lambda: tr.connected.is_set()), tr.last_error
            assert wait_for(lambda: latest(tr).frame > frozen.frame)
            assert tr.counts["connects"] == 2
        finally:
            emu2.stop()
    finally:
        tr.close()


@pytest.mark.wallclock
def test_wrong_device_is_refused(rom: str) -> None:
    emu = VegaEmulator(ClockedSource(), params=VegaEmulatorParams()).start()
    emu._cmd_ver = lambda args: ascii_reply("Aurora\n")  # type: ignore[method-assign]
    tr = NdiTracker(*emu.address, WallClock(), NdiTrackerParams(latency_s=0.014, rom_path=rom))
    try:
        assert wait_for(lambda: tr.last_error is not None)
        assert "not a Polaris Vega" in str(tr.last_error)
        assert not tr.connected.is_set()
    finally:
        tr.close()
        emu.stop()
