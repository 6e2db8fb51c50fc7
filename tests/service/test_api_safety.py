"""What a surgical robot's control service must never do, against a real ``contiq serve``
process on loopback (port 0) with the real client: pause a move without stopping its
clock, loosen a limit beyond what it was configured for, fault silently, let a second
client fight over servo_cp, take strings for coordinates, need the internet for its page.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from api_harness import ServerProcess, start_server
from websockets.sync.client import connect

from service.api.client import ApiError, Client, MotionError
from service.api.server import check_port_file

STALE_S = 0.5


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    # A short move deadline margin, so a move whose clock ran on while paused would FAULT.
    # A stream goes stale after 0.5 s (default 0.1 s): on a busy CI machine the flood
    # below has seen a 0.1 s gap between two applied targets, which released its claim.
    srv = start_server(
        tmp_path_factory.mktemp("srv"),
        (
            "serve.move_timeout_margin_s=0.5",
            "serve.body_timeout_s=1.0",
            f"serve.servo_stale_s={STALE_S}",
        ),
    )
    yield srv
    srv.stop()


@pytest.fixture
def client(server: ServerProcess) -> Iterator[Client]:
    c = Client(server.url, token=server.token)
    yield c
    # Leave the service as the next test expects it: no motion, DISABLED.
    try:
        st = c.operating_state()
        if st["mode"] not in ("hold",):
            c.post("/v1/move_cp/cancel", None)
        c.state_command("disable")
        c.wait_for_state("DISABLED", 5.0)
    finally:
        c.close()


def wait_until(pred: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def test_pause_stops_a_moves_clock_and_resume_finishes_it(client: Client) -> None:
    client.enable(5.0)
    p0 = client.setpoint_cp()
    goal = p0 + np.array([0.0, 0.0, 8.0])
    motion = client.move_point(goal, limits={"v_max_mm_s": 5.0})  # about 2 s
    time.sleep(0.4)
    client.pause()
    st = client.operating_state()
    assert st["mode"] == "paused" and st["busy"]
    assert motion.status()["status"] == "paused"
    # Past the move's duration plus its 0.5 s margin: a running clock would have faulted.
    time.sleep(3.0)
    st = client.operating_state()
    assert st["state"] == "PAUSED", st
    client.resume()
    info = motion.wait(timeout_s=15.0)
    assert info["status"] == "done"
    assert np.allclose(client.setpoint_cp(), goal, atol=1e-6)
    assert not client.operating_state()["busy"]


def test_cancel_while_paused_ends_the_move(client: Client) -> None:
    client.enable(5.0)
    p0 = client.setpoint_cp()
    motion = client.move_point(p0 + np.array([0.0, 0.0, 8.0]), limits={"v_max_mm_s": 5.0})
    time.sleep(0.3)
    client.pause()
    with pytest.raises(ApiError) as busy:
        client.move_point(p0)
    assert busy.value.status == 409
    assert client.post("/v1/move_cp/cancel", None)["status"] == "cancelled"
    with pytest.raises(MotionError) as ended:
        motion.wait(timeout_s=2.0)
    assert ended.value.status == "cancelled"
    st = client.operating_state()
    assert st["mode"] == "hold" and not st["busy"]
    client.resume()
    assert client.operating_state()["state"] == "ENABLED"


def test_live_limits_only_tighten_within_the_configured_ceilings(client: Client) -> None:
    with pytest.raises(ApiError) as exc:
        client.set_constraints(theta_max_deg=[179.0, 90.0])
    assert exc.value.status == 422
    assert "theta_max_deg[0]" in str(exc.value.detail) and "ceiling 90" in str(exc.value.detail)
    with pytest.raises(ApiError) as exc:
        client.set_constraints(max_tracking_error_mm=1000.0)
    assert exc.value.status == 422 and "max_tracking_error_mm" in str(exc.value.detail)
    with pytest.raises(ApiError) as exc:
        client.set_constraints(motor_speed_max=[1.0, 20.0, 1e4, 4.0, 4.0, 4.0])
    assert "motor_speed_max[2]" in str(exc.value.detail)
    tight = client.set_constraints(theta_max_deg=[60.0, 90.0])
    assert tight["theta_max_deg"] == pytest.approx([60.0, 90.0])
    # Back up to the ceiling is allowed; beyond it never.
    back = client.set_constraints(theta_max_deg=[90.0, 90.0])
    assert back["theta_max_deg"] == pytest.approx([90.0, 90.0])


def test_every_state_change_reaches_every_open_stream(client: Client) -> None:
    client.enable(5.0)
    seen: list[dict[str, Any]] = []
    stop = threading.Event()

    def watch() -> None:
        for msg in client.telemetry(rate_hz=50.0):
            if "event" in msg:
                seen.append(msg["event"])
            if stop.is_set():
                return

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    time.sleep(0.3)
    with client.servo_cp() as stream:
        client.pause()
        events = stream.events(timeout_s=1.0)
        assert any(e.get("state") == "PAUSED" for e in events), events
    wait_until(lambda: any(e.get("state") == "PAUSED" for e in seen), 3.0, "telemetry event")
    stop.set()
    th.join(timeout=5.0)
    logged = client.get("/v1/events?since=0")
    assert any(e["kind"] == "state" and e["state"] == "PAUSED" for e in logged)
    client.resume()


def test_servo_has_one_owner_a_rate_and_a_stale_release(client: Client) -> None:
    client.enable(5.0)
    p = client.setpoint_cp()
    first = client.servo_cp()
    with pytest.raises(ApiError) as exc:
        client.servo_cp()
    assert exc.value.status == 409
    assert re.search(r"held by stream \d+ \(127\.0\.0\.1:\d+\)", str(exc.value.detail))
    second = client.servo_cp(takeover=True)
    first.send(p)
    assert any("no longer holds" in e for e in first.errors(timeout_s=1.0))
    first.close()
    # A flood far above servo_max_rate_hz: the excess is dropped and counted, not applied.
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < 1.5:
        second.send(p + np.array([0.0, 0.0, 0.001 * (n % 10)]))
        n += 1
    second.errors(timeout_s=0.3)
    assert second.dropped > 0
    assert client.stats()["servo_targets_dropped"] >= second.dropped
    # Silent for longer than servo_stale_s: the claim is given up, a new client just opens.
    time.sleep(STALE_S + 1.0)
    third = client.servo_cp()
    third.close()
    second.close()


def test_coordinates_are_numbers_and_frames_are_text(client: Client, server: ServerProcess) -> None:
    client.enable(5.0)
    for bad in (["1", "2", "3"], [True, 0.0, 200.0]):
        with pytest.raises(ApiError) as exc:
            client.post("/v1/move_cp", {"kind": "point", "target_mm": bad})
        assert exc.value.status == 422 and "target_mm" in str(exc.value.detail)
    with pytest.raises(ApiError) as exc:
        client.put("/v1/gains", {"gain_1_s": "8"})
    assert exc.value.status == 422
    url = server.url.replace("http", "ws") + "/v1/servo_cp"
    with connect(url, additional_headers={"Authorization": f"Bearer {server.token}"}) as ws:
        ws.recv(timeout=5.0)  # the hello
        ws.send(b'{"position_mm": [0.0, 0.0, 200.0]}')
        deadline = time.monotonic() + 5.0
        while True:
            msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if "error" in msg:
                assert "binary frames" in msg
                break
    assert client.operating_state()["mode"] in ("hold", "servo")


def test_the_api_page_needs_no_outside_host(server: ServerProcess) -> None:
    page = httpx.get(server.url + "/docs", timeout=5.0)
    assert page.status_code == 200
    hosts = re.findall(r"""(?:src|href)=["']?(https?://[^"' >]+)""", page.text)
    assert not hosts, hosts
    for asset in re.findall(r"""(/docs-assets/[^"' >]+)""", page.text):
        r = httpx.get(server.url + asset, timeout=5.0)
        assert r.status_code == 200 and len(r.content) > 100, asset


def test_a_stream_of_bad_moves_never_moves_the_robot(client: Client, tmp_path: Path) -> None:
    """Refused requests change nothing: the setpoint stays put through them."""
    client.enable(5.0)
    p = client.setpoint_cp()
    for body in (
        {"kind": "point", "target_mm": [1e9, 0.0, 0.0]},
        {"kind": "point", "target_mm": ["x", 0, 0]},
        {"kind": "cube", "edge_mm": -1},
        {"kind": "point", "target_mm": [0.0, 0.0, 200.0], "limits": {"v_max_mm_s": 1e9}},
    ):
        with pytest.raises(ApiError):
            client.post("/v1/move_cp", body)
    assert np.allclose(client.setpoint_cp(), p, atol=1e-9)


def test_a_slow_upload_times_out_and_holds_nothing(server: ServerProcess, client: Client) -> None:
    with socket.create_connection(("127.0.0.1", server.port), timeout=10.0) as sock:
        sock.sendall(
            b"PUT /v1/gains HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            + f"Authorization: Bearer {server.token}\r\n".encode()
            + b'Content-Length: 100\r\n\r\n{"gain_1_s": '
        )
        t0 = time.monotonic()
        reply = sock.recv(4096).decode()
        waited = time.monotonic() - t0
    assert reply.startswith("HTTP/1.1 408"), reply
    assert 0.5 < waited < 8.0
    assert client.operating_state()["state"] in ("DISABLED", "ENABLED")


def test_a_port_file_of_a_dead_process_is_stale(tmp_path: Path, capsys: Any) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / "stale.json"
    stale.write_text(json.dumps({"host": "127.0.0.1", "port": 1, "pid": dead.pid}))
    assert check_port_file(stale) is None
    assert f"stale port file of pid {dead.pid}" in capsys.readouterr().err
    alive = tmp_path / "alive.json"
    alive.write_text(json.dumps({"host": "127.0.0.1", "port": 1, "pid": os.getppid()}))
    reason = check_port_file(alive)
    assert reason is not None and str(os.getppid()) in reason
