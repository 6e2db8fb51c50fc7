"""The NDI Polaris Vega driver: a :class:`~drivers.interfaces.Tracker` on ``ndicapi``.

A reader thread owns the connection (``ndicapy.ndiOpenNetwork``) and runs the Combined API
start-up: INIT, VER (the device must report a Polaris Vega), free stale port handles
(PHSR:01 / PHF), PHRQ a handle for the base marker, write its ROM with PVWR (64-byte
chunks through ``ndiCommand``), PINIT, PENA (dynamic), TSTART. Then it polls
``TX:1801`` (transforms + passive strays + out-of-volume tools) at ``poll_hz``.

Each new frame number gives one :class:`~drivers.interfaces.TrackerSample`: the tip
sphere (the passive stray, nearest the previous tip if several) in the base-marker frame,

    p_marker = R_cm⁻¹ (p_camera − t_cm),

with (R_cm, t_cm) the marker's pose reported in the same frame. A MISSING marker or no
stray gives ``valid = False`` and no position; a repeated frame number is not a new
sample. The acquisition time on the loop clock is estimated from the Vega's 60 Hz frame
counter, not from when the reply happened to arrive:

    t_acq(n) = n / rate + min_k (t_rx(k) − k / rate) − latency_s

over the last ``offset_window`` frames (the minimum rejects polling and network delay;
``latency_s`` is the Vega's own processing latency).

Failures: any error (socket, CRC, ERRORxx, timeout) closes the connection and the
supervisor reconnects after ``reconnect_s`` (doubling to ``reconnect_max_s``); while
disconnected :meth:`latest` keeps returning the last sample (same frame number, so the
loop sees the tracker go stale). ``ndicapy`` has no socket timeout over TCP, so a device
that stops answering without closing the connection would block its reader for ever: the
supervisor abandons a reader silent for ``reply_timeout_s`` and starts a new connection.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.interfaces import Clock, LinkError, TrackerSample
from drivers.ndi.combined import quat_to_matrix

Array = NDArray[np.float64]

__all__ = ["NdiTracker", "NdiTrackerParams", "parse_ndi_address"]

ROM_BYTES = 1024
TX_OPTIONS = 0x1801  # 0x0001 transforms, 0x0800 out-of-volume tools, 0x1000 passive strays


def parse_ndi_address(url: str) -> tuple[str, int]:
    """``"ndi://HOST:PORT"`` (port default 8765) → (host, port)."""
    if not isinstance(url, str) or not url.startswith("ndi://"):
        raise ValueError(f"tracker address must look like ndi://HOST[:PORT], got {url!r}")
    rest = url[len("ndi://") :]
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, "8765"
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"tracker address must look like ndi://HOST[:PORT], got {url!r}")
    return host, int(port)


@dataclass(frozen=True)
class NdiTrackerParams:
    """``rom_path`` the base marker's tool definition (.rom) file; ``rate_hz`` the frame
    rate (Hz); ``latency_s`` the tracker's processing latency (s); ``poll_hz`` how often TX
    is sent (Hz); ``offset_window`` frames used for the clock offset; ``reconnect_s`` /
    ``reconnect_max_s`` the reconnect back-off (s); ``reply_timeout_s`` a reader silent
    this long is abandoned (s); ``max_stray_jump_mm`` with several strays, one further than
    this from the previous tip is not taken for the tip (mm)."""

    rom_path: str
    latency_s: float
    rate_hz: float = 60.0
    poll_hz: float = 250.0
    offset_window: int = 120
    reconnect_s: float = 0.2
    reconnect_max_s: float = 2.0
    reply_timeout_s: float = 1.0
    max_stray_jump_mm: float = 20.0

    def __post_init__(self) -> None:
        p = Path(self.rom_path)
        if not p.is_file():
            raise ValueError(f"tracker.rom: no such ROM file {self.rom_path!r}")
        size = p.stat().st_size
        if not 0 < size <= ROM_BYTES:
            raise ValueError(f"tracker.rom: {self.rom_path!r} has {size} bytes (1..1024)")
        for name, lo, hi in (
            ("rate_hz", 1.0, 1000.0),
            ("latency_s", 0.0, 1.0),
            ("poll_hz", 1.0, 2000.0),
            ("reconnect_s", 0.01, 60.0),
            ("reconnect_max_s", 0.01, 600.0),
            ("reply_timeout_s", 0.05, 60.0),
            ("max_stray_jump_mm", 0.0, 1e4),
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"tracker.{name} must be in [{lo}, {hi}], got {v!r}")
        if not (isinstance(self.offset_window, int) and 1 <= self.offset_window <= 10000):
            raise ValueError(
                f"tracker.offset_window must be in [1, 10000], got {self.offset_window!r}"
            )


def _ndicapy() -> Any:
    try:
        import ndicapy
    except ImportError as exc:  # an optional dependency: only hardware runs need it
        raise LinkError("the NDI driver needs the ndicapi package (pip install ndicapi)") from exc
    return ndicapy


class _Reader:
    """One connection's thread; publishes only while it is the tracker's current reader."""

    def __init__(self, owner: NdiTracker, gen: int) -> None:
        self.owner = owner
        self.gen = gen
        self.last_activity = time.monotonic()
        self.thread = threading.Thread(target=self.run, name=f"contiq-ndi-{gen}", daemon=True)

    def current(self) -> bool:
        return self.owner._gen == self.gen and not self.owner._stop.is_set()

    def run(self) -> None:
        nd = self.owner._nd
        dev = None
        try:
            host, port = self.owner.address
            dev = nd.ndiOpenNetwork(host, port)
            if not dev:
                raise LinkError(f"cannot connect to ndi://{host}:{port}")
            handle = self.setup(nd, dev)
            self.owner._on_connected(self.gen)
            period = 1.0 / self.owner.params.poll_hz
            next_t = time.monotonic()
            while self.current():
                nd.ndiCommand(dev, f"TX:{TX_OPTIONS:04X}")
                self.check(nd, dev, "TX")
                self.last_activity = time.monotonic()
                self.owner._on_frame(self.gen, nd, dev, handle)
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    self.owner._stop.wait(delay)
                else:
                    next_t = time.monotonic()
            if not self.owner._stop.is_set():
                return
            try:
                nd.ndiCommand(dev, "TSTOP:")
            except OSError:
                pass  # closing anyway
        except (OSError, LinkError, ValueError) as exc:
            self.owner._on_error(self.gen, f"{type(exc).__name__}: {exc}")
        finally:
            # Each reader owns its device; closing it here, in its own thread, is safe even
            # after the supervisor has abandoned this reader.
            if dev is not None:
                nd.ndiCloseNetwork(dev)

    def check(self, nd: Any, dev: Any, what: str) -> None:
        err = nd.ndiGetError(dev)
        if err != nd.NDI_OKAY:
            raise LinkError(f"{what}: {nd.ndiErrorString(err)} (0x{err:02x})")

    def cmd(self, nd: Any, dev: Any, text: str) -> str:
        reply = str(nd.ndiCommand(dev, text))
        self.check(nd, dev, text.split(":")[0])
        self.last_activity = time.monotonic()
        return reply

    def setup(self, nd: Any, dev: Any) -> int:
        self.cmd(nd, dev, "INIT:")
        ver = self.cmd(nd, dev, "VER:4")
        if "vega" not in ver.lower():
            raise LinkError(f"not a Polaris Vega: VER reported {ver.strip()!r}")
        self.owner.version = ver
        self.cmd(nd, dev, "PHSR:01")
        for i in range(nd.ndiGetPHSRNumberOfHandles(dev)):
            self.cmd(nd, dev, f"PHF:{nd.ndiGetPHSRHandle(dev, i):02X}")
        self.cmd(nd, dev, "PHRQ:*********1****")
        handle = int(nd.ndiGetPHRQHandle(dev))
        rom = self.owner._rom
        for addr in range(0, ROM_BYTES, 64):
            self.cmd(nd, dev, f"PVWR:{handle:02X}{addr:04X}" + rom[addr : addr + 64].hex().upper())
        self.cmd(nd, dev, f"PINIT:{handle:02X}")
        self.cmd(nd, dev, f"PENA:{handle:02X}D")
        self.cmd(nd, dev, "TSTART:")
        return handle


class NdiTracker:
    """Tracker interface of an NDI Polaris Vega (see the module docstring)."""

    def __init__(
        self, host: str, port: int, clock: Clock, params: NdiTrackerParams, start: bool = True
    ) -> None:
        self._nd = _ndicapy()
        self.address = (host, int(port))
        self.clock = clock
        self.params = params
        self._rom = Path(params.rom_path).read_bytes().ljust(ROM_BYTES, b"\0")
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._gen = 0
        self._reader: _Reader | None = None
        self._latest: TrackerSample | None = None
        self._last_frame: int | None = None
        self._last_tip: Array | None = None
        self._offsets: deque[float] = deque(maxlen=params.offset_window)
        self._closed = False
        self.version = ""
        self.connected = threading.Event()
        self.last_error: str | None = None
        self.counts = {"frames": 0, "missing": 0, "connects": 0, "errors": 0, "abandoned": 0}
        self._supervisor = threading.Thread(
            target=self._supervise, name="contiq-ndi-supervisor", daemon=True
        )
        if start:
            self._supervisor.start()

    # --- supervisor ------------------------------------------------------------------------

    def _supervise(self) -> None:
        backoff = self.params.reconnect_s
        while not self._stop.is_set():
            r = self._reader
            if r is not None and r.thread.is_alive():
                if time.monotonic() - r.last_activity > self.params.reply_timeout_s:
                    with self._lock:
                        self.counts["abandoned"] += 1
                        self.last_error = (
                            f"no reply for {self.params.reply_timeout_s:g} s; reconnecting"
                        )
                        self._gen += 1  # the blocked reader can no longer publish
                        self.connected.clear()
                    self._reader = None
                self._stop.wait(0.02)
                continue
            if r is not None:
                # The reader ended (an error): wait, then reconnect.
                self._reader = None
                self._stop.wait(backoff)
                backoff = min(2.0 * backoff, self.params.reconnect_max_s)
                continue
            with self._lock:
                self._gen += 1
                gen = self._gen
            reader = _Reader(self, gen)
            self._reader = reader
            reader.thread.start()
            if self.connected.wait(0.0):
                backoff = self.params.reconnect_s

    def _on_connected(self, gen: int) -> None:
        with self._lock:
            if gen != self._gen:
                return
            self.counts["connects"] += 1
            # A new connection may be a restarted device with a new frame counter.
            self._offsets.clear()
            self._last_frame = None
            self.last_error = None
            self.connected.set()

    def _on_error(self, gen: int, reason: str) -> None:
        with self._lock:
            if gen != self._gen:
                return
            self.counts["errors"] += 1
            self.last_error = reason
            self.connected.clear()

    # --- frames ----------------------------------------------------------------------------

    def _on_frame(self, gen: int, nd: Any, dev: Any, handle: int) -> None:
        t_rx = self.clock.now_s()
        ph = bytes([handle])
        frame = int(nd.ndiGetTXFrame(dev, ph))
        xf = nd.ndiGetTXTransform(dev, ph)
        n_strays = int(nd.ndiGetTXNumberOfPassiveStrays(dev))
        strays = []
        for i in range(n_strays):
            s = nd.ndiGetTXPassiveStray(dev, i)
            if not isinstance(s, str):
                strays.append(np.asarray(s, dtype=float))
        with self._lock:
            if gen != self._gen or frame == self._last_frame:
                return
            self._last_frame = frame
            self._offsets.append(t_rx - frame / self.params.rate_hz)
            t_acq = frame / self.params.rate_hz + min(self._offsets) - self.params.latency_s
            pos = None
            if not isinstance(xf, str) and strays:
                q = np.asarray(xf[0:4], dtype=float)
                t = np.asarray(xf[4:7], dtype=float)
                R = quat_to_matrix(q)
                cand = [R.T @ (s - t) for s in strays]
                if self._last_tip is not None and len(cand) > 1:
                    d = [float(np.linalg.norm(c - self._last_tip)) for c in cand]
                    k = int(np.argmin(d))
                    if d[k] <= self.params.max_stray_jump_mm:
                        pos = cand[k]
                elif len(cand) == 1:
                    pos = cand[0]
            meta = {"strays": float(len(strays)), "rx_s": t_rx}
            if isinstance(xf, str):
                meta["marker_missing"] = 1.0
            if pos is None:
                self.counts["missing"] += 1
                sample = TrackerSample(frame, t_acq, None, False, meta)
            else:
                self._last_tip = pos
                sample = TrackerSample(frame, t_acq, pos, True, meta)
            self.counts["frames"] += 1
            self._latest = sample

    # --- Tracker ---------------------------------------------------------------------------

    def latest(self) -> TrackerSample | None:
        with self._lock:
            if self._closed:
                raise LinkError("NDI tracker is closed")
            return self._latest

    def wait_connected(self, timeout_s: float) -> bool:
        """Block (not in the loop!) until connected and tracking, or ``timeout_s`` passes."""
        return self.connected.wait(timeout_s)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        if self._supervisor.is_alive():
            self._supervisor.join(timeout=2.0)
        r = self._reader
        if r is not None:
            r.thread.join(timeout=1.0)
