"""Encoding of the NDI Combined API subset a Polaris Vega client uses (docs/protocols/ndi.md).

Framing, as NDI specifies it and ndicapi implements it:

* a command is ASCII ``NAME:ARGS`` followed by a CRC16 as 4 upper-case hex digits and a
  carriage return (``TX:1801xxxx\\r``); the ``NAME ARGS\\r`` form (space, no CRC) is
  accepted too;
* an ASCII reply is its text, a CRC16 over that text as 4 hex digits, and ``\\r``;
* a binary (BX) reply is ``C4 A5``, the body length (u16 LE), a CRC16 of those 4 bytes
  (u16 LE), the body, and a CRC16 of the body (u16 LE);
* the CRC is CRC-16/ARC: polynomial x¹⁶ + x¹⁵ + x² + 1 (0x8005, bit-reflected 0xA001),
  initial value 0, no final xor; ``crc16(b"RESET") == 0xBE6F``.

TX number formats (``ndicapi`` reads them with fixed widths): quaternion components and
the RMS error as a sign and 5 digits × 10⁻⁴; positions as a sign and 6 digits × 10⁻² mm.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

__all__ = [
    "ERRORS",
    "PORT_ENABLED",
    "PORT_INITIALIZED",
    "PORT_OCCUPIED",
    "ascii_reply",
    "binary_reply",
    "crc16",
    "fmt_fixed",
    "parse_command",
    "quat_from_matrix",
    "quat_to_matrix",
]

# Error codes of the replies ERRORxx (NDI API guide; ndicapi's ndiErrorString).
ERRORS = {
    "invalid_command": 0x01,
    "too_long": 0x02,
    "too_short": 0x03,
    "bad_crc": 0x04,
    "bad_params": 0x07,
    "bad_handle": 0x08,
    "bad_priority": 0x09,
    "bad_mode": 0x0C,
    "no_tool": 0x0D,
    "not_initialized": 0x0E,
    "not_enabled": 0x0F,
    "system_not_initialized": 0x10,
}

# Port status bits (TX port status, PHSR status).
PORT_OCCUPIED = 0x001
PORT_INITIALIZED = 0x010
PORT_ENABLED = 0x020

MAX_COMMAND_BYTES = 1024


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        c = byte
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


_TABLE = _crc_table()


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16/ARC of ``data`` (continuing from ``crc``)."""
    for b in data:
        crc = (crc >> 8) ^ _TABLE[(crc ^ b) & 0xFF]
    return crc


def ascii_reply(text: str) -> bytes:
    """``text`` + its CRC16 (4 hex digits) + CR."""
    raw = text.encode("ascii")
    return raw + f"{crc16(raw):04X}\r".encode("ascii")


def binary_reply(body: bytes) -> bytes:
    """The BX framing of ``body``: start sequence, length, header CRC, body, body CRC."""
    if len(body) > 0xFFFF:
        raise ValueError(f"binary reply body too long ({len(body)} bytes)")
    head = b"\xc4\xa5" + struct.pack("<H", len(body))
    return head + struct.pack("<H", crc16(head)) + body + struct.pack("<H", crc16(body))


def parse_command(line: bytes) -> tuple[str, str] | int:
    """A command line without its CR → (NAME, ARGS), or an error code from :data:`ERRORS`."""
    if len(line) > MAX_COMMAND_BYTES:
        return ERRORS["too_long"]
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        return ERRORS["invalid_command"]
    n = 0
    while n < len(text) and (text[n].isupper() or text[n].isdigit()):
        n += 1
    name = text[:n]
    if not name:
        return ERRORS["invalid_command"]
    rest = text[n:]
    if rest.startswith(":"):
        if len(rest) < 5:
            return ERRORS["too_short"]
        body, crc_hex = text[:-4], rest[-4:]
        try:
            crc = int(crc_hex, 16)
        except ValueError:
            return ERRORS["bad_crc"]
        if crc16(body.encode("ascii")) != crc:
            return ERRORS["bad_crc"]
        return name, rest[1:-4]
    if rest.startswith(" ") or rest == "":
        return name, rest[1:]
    return ERRORS["invalid_command"]


def fmt_fixed(value: float, digits: int, scale: float) -> str:
    """A sign and ``digits`` digits of round(value / scale), clamped to the field."""
    if not math.isfinite(value):
        raise ValueError(f"cannot encode non-finite value {value!r}")
    n = round(value / scale)
    top = 10**digits - 1
    n = max(-top, min(top, n))
    return f"{'-' if n < 0 else '+'}{abs(n):0{digits}d}"


def quat_from_matrix(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit quaternion (q0, qx, qy, qz), q0 ≥ 0, of a rotation matrix.

    NDI sends the scalar first; SciPy's ``as_quat`` puts it last, hence the reorder. The
    sign is fixed to q0 ≥ 0 (q and -q are the same rotation) so that a pose encodes one way.
    """
    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0.0 else q


def quat_to_matrix(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrix of a quaternion (q0, qx, qy, qz), scalar first as NDI sends it.

    SciPy normalises the quaternion (and refuses a zero one).
    """
    w, x, y, z = np.asarray(q, dtype=float)
    matrix: NDArray[np.float64] = Rotation.from_quat([x, y, z, w]).as_matrix()
    return matrix
