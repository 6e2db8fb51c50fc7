"""A Polaris Vega emulator: the Combined API subset over TCP, fed by a tracker model.

It serves INIT, VER, PHSR, PHF, PHRQ, PVWR, PINIT, PENA, TSTART, TSTOP, TX and BX with
CRC16 framing (:mod:`drivers.ndi.combined`), and ERRORxx replies for malformed, unknown or
out-of-order commands. One rigid body is tracked: the base marker, reported on the first
enabled port handle at a fixed pose ``camera ← marker`` (the marker's ROM is stored, not
interpreted). The tip sphere is reported as the single passive stray (TX/BX reply option
0x1000) at ``camera ← marker · p``, where p is the newest frame of ``source`` (a
:class:`~drivers.interfaces.Tracker` giving positions in the base-marker frame, e.g. the
simulator's tracker model with its noise, latency and dropouts). The frame number is the
source's frame counter; a frame without a position has no stray; :meth:`set_marker_visible`
makes the base marker MISSING.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.interfaces import Tracker, TrackerSample
from drivers.ndi.combined import (
    ERRORS,
    PORT_ENABLED,
    PORT_INITIALIZED,
    PORT_OCCUPIED,
    ascii_reply,
    binary_reply,
    fmt_fixed,
    parse_command,
    quat_to_matrix,
)

Array = NDArray[np.float64]

__all__ = ["VegaEmulator", "VegaEmulatorParams"]

ROM_BYTES = 1024
OPT_TRANSFORMS = 0x0001
OPT_PASSIVE_STRAYS = 0x1000
BX_VALID, BX_MISSING, BX_DISABLED = 0x01, 0x02, 0x04


@dataclass(frozen=True)
class VegaEmulatorParams:
    """``camera_from_marker_quat`` (q0, qx, qy, qz) and ``camera_from_marker_mm`` the fixed
    pose of the base marker in the camera frame (mm). The defaults are exactly representable
    in the TX format (quaternion to 10⁻⁴, position to 10⁻² mm), so reporting the pose costs
    no accuracy. ``marker_rms_mm`` the fit error reported with it; ``freeze_tag`` the
    firmware tag VER reports; ``max_clients`` connections served at once (a real Vega
    takes a few; more are closed at once, so a flood of connections costs no threads)."""

    camera_from_marker_quat: tuple[float, float, float, float] = (0.6, 0.0, 0.8, 0.0)
    camera_from_marker_mm: tuple[float, float, float] = (35.0, -20.0, -1450.0)
    marker_rms_mm: float = 0.08
    freeze_tag: str = "Polaris Vega 008"
    max_clients: int = 8

    def __post_init__(self) -> None:
        q = np.asarray(self.camera_from_marker_quat, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1) > 1e-9:
            raise ValueError(f"camera_from_marker_quat must be a unit quaternion, got {q!r}")
        t = np.asarray(self.camera_from_marker_mm, dtype=float)
        if t.shape != (3,) or not np.all(np.isfinite(t)) or np.any(np.abs(t) > 9999.0):
            raise ValueError(f"camera_from_marker_mm must be 3 finite values (mm), got {t!r}")
        if not (math.isfinite(self.marker_rms_mm) and 0.0 <= self.marker_rms_mm < 9.0):
            raise ValueError(f"marker_rms_mm must be in [0, 9) mm, got {self.marker_rms_mm!r}")

    def camera_from_marker(self) -> Array:
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(np.asarray(self.camera_from_marker_quat))
        T[:3, 3] = self.camera_from_marker_mm
        return T


@dataclass
class _Handle:
    rom: bytearray = field(default_factory=lambda: bytearray(ROM_BYTES))
    rom_written: bool = False
    initialized: bool = False
    enabled: bool = False

    def status(self) -> int:
        s = PORT_OCCUPIED if self.rom_written else 0
        if self.initialized:
            s |= PORT_INITIALIZED
        if self.enabled:
            s |= PORT_ENABLED
        return s


class VegaEmulator:
    """TCP server on ``host:port`` (port 0 = ephemeral); see the module docstring."""

    def __init__(
        self,
        source: Tracker,
        host: str = "127.0.0.1",
        port: int = 0,
        params: VegaEmulatorParams | None = None,
    ) -> None:
        self.source = source
        self.params = params or VegaEmulatorParams()
        self._T = self.params.camera_from_marker()
        self._lock = threading.Lock()
        self._initialized = False
        self._tracking = False
        self._handles: dict[int, _Handle] = {}
        self._marker_visible = True
        self.commands: dict[str, int] = {}
        self.errors = 0
        self.refused = 0  # connections closed at once: max_clients were being served
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind((host, port))
        self._srv.listen(4)
        self._srv.settimeout(0.1)
        self.address: tuple[str, int] = self._srv.getsockname()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: list[socket.socket] = []

    # --- control ---------------------------------------------------------------------------

    def set_marker_visible(self, visible: bool) -> None:
        with self._lock:
            self._marker_visible = bool(visible)

    def start(self) -> VegaEmulator:
        t = threading.Thread(target=self._accept, name="contiq-vega", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for c in list(self._conns):
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for t in self._threads:
            t.join(timeout=2.0)
        self._srv.close()

    def __enter__(self) -> VegaEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- serving ---------------------------------------------------------------------------

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if len(self._conns) >= self.params.max_clients:
                self.refused += 1
                conn.close()
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(0.1)
            self._conns.append(conn)
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            t.start()
            # Finished threads are dropped, so a long run of short connections does not grow.
            self._threads = [th for th in self._threads if th.is_alive()]
            self._threads.append(t)

    def _serve(self, conn: socket.socket) -> None:
        buf = b""
        try:
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(4096)
                except TimeoutError:
                    continue
                if not chunk:
                    return
                buf += chunk
                while b"\r" in buf:
                    line, _, buf = buf.partition(b"\r")
                    conn.sendall(self.reply(line))
                if len(buf) > 4096:
                    buf = b""
                    conn.sendall(self._error("too_long"))
        except OSError:
            return
        finally:
            if conn in self._conns:
                self._conns.remove(conn)
            conn.close()

    def _error(self, name: str) -> bytes:
        self.errors += 1
        return ascii_reply(f"ERROR{ERRORS[name]:02X}")

    def reply(self, line: bytes) -> bytes:
        """The reply bytes to one command line (without its CR)."""
        parsed = parse_command(line)
        if isinstance(parsed, int):
            self.errors += 1
            return ascii_reply(f"ERROR{parsed:02X}")
        name, args = parsed
        self.commands[name] = self.commands.get(name, 0) + 1
        handler = getattr(self, f"_cmd_{name.lower()}", None)
        if handler is None:
            return self._error("invalid_command")
        with self._lock:
            out: bytes = handler(args.strip())
        return out

    # --- commands (called with the lock held) -------------------------------------------------

    def _cmd_init(self, args: str) -> bytes:
        self._initialized = True
        self._tracking = False
        self._handles.clear()
        return ascii_reply("OKAY")

    def _cmd_ver(self, args: str) -> bytes:
        if args not in ("", "0", "4", "5"):
            return self._error("bad_params")
        text = (
            "Polaris Vega Control Firmware\n"
            "NDI S/N: EMULATOR (contiq)\n"
            f"Freeze Tag: {self.params.freeze_tag}\n"
            "Characterization Date: none (emulated)\n"
        )
        return ascii_reply(text)

    def _handle_arg(self, args: str) -> tuple[int, _Handle] | bytes:
        if len(args) < 2:
            return self._error("bad_params")
        try:
            h = int(args[:2], 16)
        except ValueError:
            return self._error("bad_params")
        if h not in self._handles:
            return self._error("bad_handle")
        return h, self._handles[h]

    def _cmd_phsr(self, args: str) -> bytes:
        opt = args or "00"
        if opt not in ("00", "01", "02", "03", "04"):
            return self._error("bad_params")
        sel = []
        for h, st in sorted(self._handles.items()):
            if (
                opt == "00"
                or (opt == "02" and st.rom_written and not st.initialized)
                or (opt == "03" and st.initialized and not st.enabled)
                or (opt == "04" and st.enabled)
            ):
                sel.append(f"{h:02X}{st.status():03X}")
        return ascii_reply(f"{len(sel):02X}" + "".join(sel))

    def _cmd_phf(self, args: str) -> bytes:
        got = self._handle_arg(args)
        if isinstance(got, bytes):
            return got
        del self._handles[got[0]]
        return ascii_reply("OKAY")

    def _cmd_phrq(self, args: str) -> bytes:
        if not self._initialized:
            return self._error("system_not_initialized")
        h = 1
        while h in self._handles:
            h += 1
        if h > 0xFF:
            return self._error("bad_handle")
        self._handles[h] = _Handle()
        return ascii_reply(f"{h:02X}")

    def _cmd_pvwr(self, args: str) -> bytes:
        if len(args) != 2 + 4 + 128:
            return self._error("bad_params")
        got = self._handle_arg(args)
        if isinstance(got, bytes):
            return got
        try:
            addr = int(args[2:6], 16)
            data = bytes.fromhex(args[6:])
        except ValueError:
            return self._error("bad_params")
        if addr % 64 or addr + 64 > ROM_BYTES:
            return self._error("bad_params")
        st = got[1]
        st.rom[addr : addr + 64] = data
        st.rom_written = True
        return ascii_reply("OKAY")

    def _cmd_pinit(self, args: str) -> bytes:
        got = self._handle_arg(args)
        if isinstance(got, bytes):
            return got
        st = got[1]
        if not st.rom_written or not any(st.rom):
            return self._error("no_tool")
        st.initialized = True
        return ascii_reply("OKAY")

    def _cmd_pena(self, args: str) -> bytes:
        got = self._handle_arg(args)
        if isinstance(got, bytes):
            return got
        if len(args) != 3 or args[2] not in "SDB":
            return self._error("bad_priority")
        st = got[1]
        if not st.initialized:
            return self._error("not_initialized")
        st.enabled = True
        return ascii_reply("OKAY")

    def _cmd_tstart(self, args: str) -> bytes:
        if not self._initialized:
            return self._error("system_not_initialized")
        self._tracking = True
        return ascii_reply("OKAY")

    def _cmd_tstop(self, args: str) -> bytes:
        self._tracking = False
        return ascii_reply("OKAY")

    def _frame(self, args: str) -> tuple[int, TrackerSample | None, list[int]] | bytes:
        if not self._tracking:
            return self._error("bad_mode")
        try:
            opt = int(args, 16) if args else OPT_TRANSFORMS
        except ValueError:
            return self._error("bad_params")
        sample = self.source.latest()
        enabled = [h for h, st in sorted(self._handles.items()) if st.enabled]
        return opt, sample, enabled

    def _stray_mm(self, sample: TrackerSample | None) -> Array | None:
        if sample is None or not sample.valid or sample.position_mm is None:
            return None
        if not self._marker_visible:
            return None
        p = np.asarray(sample.position_mm, dtype=float)
        if not np.all(np.isfinite(p)):
            return None
        return self._T[:3, :3] @ p + self._T[:3, 3]

    def _cmd_tx(self, args: str) -> bytes:
        got = self._frame(args)
        if isinstance(got, bytes):
            return got
        opt, sample, enabled = got
        frame = 0 if sample is None else int(sample.frame) & 0xFFFFFFFF
        parts = [f"{len(enabled):02X}"]
        for i, h in enumerate(enabled):
            status = self._handles[h].status()
            parts.append(f"{h:02X}")
            if opt & OPT_TRANSFORMS:
                if i == 0 and self._marker_visible:
                    q = self.params.camera_from_marker_quat
                    t = self.params.camera_from_marker_mm
                    parts.append(
                        "".join(fmt_fixed(v, 5, 1e-4) for v in q)
                        + "".join(fmt_fixed(v, 6, 1e-2) for v in t)
                        + fmt_fixed(self.params.marker_rms_mm, 5, 1e-4)
                    )
                else:
                    parts.append("MISSING")
                parts.append(f"{status:08X}{frame:08X}")
            parts.append("\n")
        if opt & OPT_PASSIVE_STRAYS:
            p = self._stray_mm(sample)
            if p is None:
                parts.append("00")
            else:
                parts.append("01" + "0" + "".join(fmt_fixed(v, 6, 1e-2) for v in p))
        parts.append("0000")
        return ascii_reply("".join(parts))

    def _cmd_bx(self, args: str) -> bytes:
        got = self._frame(args)
        if isinstance(got, bytes):
            return got
        opt, sample, enabled = got
        frame = 0 if sample is None else int(sample.frame) & 0xFFFFFFFF
        body = bytearray(struct.pack("<B", len(enabled)))
        for i, h in enumerate(enabled):
            visible = i == 0 and self._marker_visible
            body += struct.pack("<BB", h, BX_VALID if visible else BX_MISSING)
            if opt & OPT_TRANSFORMS:
                if visible:
                    q = self.params.camera_from_marker_quat
                    t = self.params.camera_from_marker_mm
                    body += struct.pack("<8f", *q, *t, self.params.marker_rms_mm)
                body += struct.pack("<II", self._handles[h].status(), frame)
        if opt & OPT_PASSIVE_STRAYS:
            p = self._stray_mm(sample)
            if p is None:
                body += b"\x00"
            else:
                body += struct.pack("<BB3f", 1, 0, *p)
        body += struct.pack("<H", 0)
        return binary_reply(bytes(body))
