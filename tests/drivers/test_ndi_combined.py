"""The Combined API codec and the emulator's replies, byte for byte."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from drivers.interfaces import TrackerSample
from drivers.ndi.combined import (
    ascii_reply,
    binary_reply,
    crc16,
    fmt_fixed,
    parse_command,
    quat_from_matrix,
    quat_to_matrix,
)
from drivers.ndi.emulator import VegaEmulator, VegaEmulatorParams


def line(text: str) -> bytes:
    raw = text.encode()
    return raw + f"{crc16(raw):04X}".encode() if ":" in text else raw


class Fixed:
    def __init__(self, sample: TrackerSample | None) -> None:
        self.sample = sample

    def latest(self) -> TrackerSample | None:
        return self.sample

    def close(self) -> None:
        pass


_made: list[VegaEmulator] = []


def _emu(src: Fixed) -> VegaEmulator:
    emu = VegaEmulator(src)
    _made.append(emu)
    return emu


@pytest.fixture(autouse=True)
def _close_emulators():
    yield
    while _made:
        _made.pop().stop()


def test_crc16_known_values() -> None:
    assert crc16(b"RESET") == 0xBE6F  # the Vega's reply to a serial break
    assert crc16(b"123456789") == 0xBB3D  # CRC-16/ARC check value
    assert crc16(b"") == 0


def test_binary_framing_residue() -> None:
    body = bytes(range(40))
    out = binary_reply(body)
    assert out[:2] == b"\xc4\xa5" and struct.unpack("<H", out[2:4])[0] == 40
    # header CRC closes the header (residue 0), so a CRC over everything equals the body's
    assert crc16(out[:6]) == 0 and crc16(out[:-2]) == crc16(body)
    assert struct.unpack("<H", out[-2:])[0] == crc16(body)


def test_parse_command() -> None:
    assert parse_command(line("TX:1801")) == ("TX", "1801")
    assert parse_command(b"INIT ") == ("INIT", "")
    assert parse_command(line("INIT:")) == ("INIT", "")
    bad = bytearray(line("TX:1801"))
    bad[3] = ord("9")
    assert parse_command(bytes(bad)) == 0x04
    assert parse_command(b"tx:1801ABCD") == 0x01
    assert parse_command(b"TX:12") == 0x03
    assert parse_command(b"X" * 2000) == 0x02


@settings(max_examples=100, deadline=None)
@given(st.floats(-9999.99, 9999.99, allow_nan=False))
def test_fixed_point_fields(v: float) -> None:
    s = fmt_fixed(v, 6, 1e-2)
    assert len(s) == 7 and s[0] in "+-"
    assert abs(int(s) * 1e-2 - v) <= 0.005 + 1e-9


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4))
def test_quaternion_round_trip(q: list[float]) -> None:
    qa = np.array(q)
    assume(np.linalg.norm(qa) >= 1e-3)  # a quaternion needs a direction to normalise
    R = Rotation.from_quat(np.r_[qa[1:], qa[0]]).as_matrix()
    np.testing.assert_allclose(quat_to_matrix(quat_from_matrix(R)), R, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(qa), R, atol=1e-12)


def test_quaternions_are_scalar_first_with_a_non_negative_scalar() -> None:
    # 90° about z: NDI's (q0, qx, qy, qz) = (cos 45°, 0, 0, sin 45°), not SciPy's scalar-last.
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    h = np.sqrt(0.5)
    np.testing.assert_allclose(quat_from_matrix(Rz), [h, 0.0, 0.0, h], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(np.array([h, 0.0, 0.0, h])), Rz, atol=1e-12)
    # 270° about z has q0 < 0 in one of its two forms; the encoder picks q0 ≥ 0.
    np.testing.assert_allclose(quat_from_matrix(Rz.T), [h, 0.0, 0.0, -h], atol=1e-12)
    # Not normalised on the wire: the matrix is the same.
    np.testing.assert_allclose(quat_to_matrix(np.array([2.0, 0.0, 0.0, 2.0])), Rz, atol=1e-12)


def _ready(emu: VegaEmulator) -> None:
    for cmd in ("INIT:", "PHRQ:*********1****"):
        emu.reply(line(cmd))
    emu.reply(line("PVWR:010000" + "AB" * 64))
    emu.reply(line("PINIT:01"))
    emu.reply(line("PENA:01D"))
    emu.reply(line("TSTART:"))


def _text(reply: bytes) -> str:
    assert reply.endswith(b"\r")
    text, crc = reply[:-5], reply[-5:-1]
    assert int(crc, 16) == crc16(text)
    return text.decode()


def test_tx_reply_layout() -> None:
    p = np.array([12.345, -6.789, 150.0])
    emu = _emu(Fixed(TrackerSample(0x1234, 0.0, p, True)))
    _ready(emu)
    text = _text(emu.reply(line("TX:1801")))
    assert text.startswith("0101+06000+00000+08000+00000+003500-002000-145000+00800")
    head, strays = text.split("\n")
    assert head.endswith("00000031" + "00001234")
    T = VegaEmulatorParams().camera_from_marker()
    cam = T[:3, :3] @ p + T[:3, 3]
    assert strays.startswith("010") and strays.endswith("0000")
    xyz = [int(strays[3 + 7 * i : 10 + 7 * i]) * 0.01 for i in range(3)]
    np.testing.assert_allclose(xyz, cam, atol=0.005 + 1e-9)


def test_missing_marker_and_no_stray() -> None:
    emu = _emu(Fixed(TrackerSample(7, 0.0, None, False)))
    _ready(emu)
    text = _text(emu.reply(line("TX:1801")))
    assert "+06000" in text and text.endswith("000000")  # no strays, status 0000
    emu.set_marker_visible(False)
    text = _text(emu.reply(line("TX:1801")))
    assert text.startswith("0101MISSING0000003100000007\n00")


@pytest.mark.parametrize(
    ("cmd", "code"),
    [
        ("FOO:", "ERROR01"),
        ("TX:1801", "ERROR0C"),  # before TSTART
        ("PINIT:05", "ERROR08"),
        ("PENA:01X", "ERROR09"),
        ("PVWR:01000", "ERROR07"),
    ],
)
def test_error_replies(cmd: str, code: str) -> None:
    emu = _emu(Fixed(None))
    emu.reply(line("INIT:"))
    emu.reply(line("PHRQ:*********1****"))
    emu.reply(line("PVWR:010000" + "AB" * 64))
    emu.reply(line("PINIT:01"))
    assert _text(emu.reply(line(cmd))) == code


def test_pinit_needs_a_rom_and_pena_needs_pinit() -> None:
    emu = _emu(Fixed(None))
    emu.reply(line("INIT:"))
    emu.reply(line("PHRQ:*********1****"))
    assert _text(emu.reply(line("PENA:01D"))) == "ERROR0E"
    assert _text(emu.reply(line("PINIT:01"))) == "ERROR0D"
    assert _text(emu.reply(line("PHSR:00"))) == "0101000"


def test_bx_reply_layout() -> None:
    p = np.array([1.0, 2.0, 3.0])
    emu = _emu(Fixed(TrackerSample(99, 0.0, p, True)))
    _ready(emu)
    out = emu.reply(line("BX:1801"))
    (n,) = struct.unpack("<H", out[2:4])
    body = out[6 : 6 + n]
    assert struct.unpack("<H", out[-2:])[0] == crc16(body)
    assert body[0] == 1 and body[1:3] == b"\x01\x01"
    vals = struct.unpack("<8f", body[3:35])
    np.testing.assert_allclose(vals[:4], (0.6, 0, 0.8, 0), atol=1e-7)
    status, frame = struct.unpack("<II", body[35:43])
    assert (status, frame) == (0x31, 99)
    assert body[43] == 1
    T = VegaEmulatorParams().camera_from_marker()
    np.testing.assert_allclose(
        struct.unpack("<3f", body[45:57]), T[:3, :3] @ p + T[:3, 3], rtol=1e-6
    )


def test_emulator_params_validated() -> None:
    with pytest.raises(ValueError, match="unit quaternion"):
        VegaEmulatorParams(camera_from_marker_quat=(1.0, 1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="camera_from_marker_mm"):
        VegaEmulatorParams(camera_from_marker_mm=(0.0, 0.0, 1e5))


def test_ascii_reply() -> None:
    assert ascii_reply("OKAY") == b"OKAYA896\r"
