"""The servo loop in its own OS process (contiq serve): a killed or hung loop process is a
FAULT through the API; a shutdown signal brakes the robot at once whatever HTTP is doing;
an API flood adds no late cycles to the loop beyond a stated bound; and the channels'
encodings round-trip exactly."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import threading
import time
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from api_harness import start_server

from service.api.client import ApiError, Client, MotionError
from service.api.loop_process import (
    SnapshotDecoder,
    SnapshotEncoder,
    SnapshotSlot,
    decode_record,
    encode_record,
)
from service.config.serve import ServeSettings

EVENT = re.compile(r"contiq serve: \w+ event (\{.*\})$")


def _loop_pid(c: Client) -> int:
    starts = [e for e in c.get("/v1/events") if e["kind"] == "loop_process"]
    assert starts, "the loop process reports itself in the events"
    pid = int(starts[0]["pid"])
    assert pid != os.getpid()
    return pid


def _events(out: str) -> list[dict[str, Any]]:
    found = []
    for line in out.splitlines():
        m = EVENT.search(line)
        if m:
            found.append(json.loads(m.group(1)))
    return found


@pytest.mark.wallclock
def test_a_killed_loop_process_is_a_fault_through_the_api(tmp_path: Path) -> None:
    server = start_server(tmp_path)
    try:
        with Client(server.url, token=server.token) as c:
            c.enable(5.0)
            stats = c.stats()
            assert stats["loop_design"] == "process"
            # What the OS granted or refused is said, one line per request.
            assert {line.split(":")[0] for line in stats["realtime"]} == {
                "scheduling",
                "memory",
                "affinity",
            }
            p0 = c.setpoint_cp()
            move = c.move_point(p0 + np.array([0.0, 0.0, 20.0]), limits={"v_max_mm_s": 5.0})
            pid = _loop_pid(c)
            os.kill(pid, signal.SIGKILL)
            deadline = time.monotonic() + 10.0
            while (st := c.operating_state())["state"] != "FAULT":
                assert time.monotonic() < deadline, st
                time.sleep(0.02)
            assert "loop process exited" in st["fault_reason"]
            assert "-9" in st["fault_reason"]
            assert c.get("/v1/health") == {"ok": False, "loop_alive": False}
            with pytest.raises(MotionError, match="interrupted: the loop process exited"):
                move.wait(timeout_s=5.0)
            with pytest.raises(ApiError) as err:
                c.state_command("enable")
            assert err.value.status == 503 and "loop process exited" in str(err.value.detail)
            faults = [e for e in c.get("/v1/events") if e.get("state") == "FAULT"]
            assert faults and "loop process exited" in faults[-1]["reason"]
    finally:
        rc = server.stop()
    out = server.output()
    assert rc == 1, out  # the service ends with an error: its loop died
    assert "servo loop: the loop process exited unexpectedly" in out


@pytest.mark.wallclock
def test_a_hung_loop_process_is_a_fault_and_is_stopped(tmp_path: Path) -> None:
    server = start_server(tmp_path, sets=("serve.loop_stall_s=0.5",))
    try:
        with Client(server.url, token=server.token) as c:
            c.enable(5.0)
            pid = _loop_pid(c)
            os.kill(pid, signal.SIGSTOP)  # alive, but no cycle any more
            try:
                deadline = time.monotonic() + 10.0
                while (st := c.operating_state())["state"] != "FAULT":
                    assert time.monotonic() < deadline, st
                    time.sleep(0.02)
                assert "hung" in st["fault_reason"]
                # It was killed: it cannot come back commanding the robot.
                deadline = time.monotonic() + 10.0
                while _alive(pid):
                    assert time.monotonic() < deadline, "the hung loop process still exists"
                    time.sleep(0.05)
            finally:
                if _alive(pid):
                    os.kill(pid, signal.SIGKILL)
    finally:
        server.stop()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (killed, not yet reaped) is not running either.
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return fh.read().split(") ")[-1][0] != "Z"
    except OSError:
        return False


@pytest.mark.wallclock
def test_sigterm_brakes_at_once_while_an_upload_holds_the_http_side(tmp_path: Path) -> None:
    server = start_server(tmp_path)
    upload = None
    try:
        with Client(server.url, token=server.token) as c:
            c.enable(5.0)
            p0 = c.setpoint_cp()
            c.move_point(p0 + np.array([0.0, 0.0, 20.0]), limits={"v_max_mm_s": 5.0})
            time.sleep(0.3)
            # A client that never finishes its upload: uvicorn waits for it before it
            # shuts the application down (timeout_graceful_shutdown, 3 s).
            upload = socket.create_connection(("127.0.0.1", server.port))
            upload.sendall(
                b"PUT /v1/gains HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Authorization: Bearer " + server.token.encode() + b"\r\n"
                b"Content-Length: 1000\r\n\r\n{"
            )
            time.sleep(0.2)
            t_loop = c.operating_state()["t_s"]
    finally:
        rc = server.stop(signal.SIGTERM)
        if upload is not None:
            upload.close()
    out = server.output()
    assert rc == 0, out
    evs = _events(out)
    braked = [e for e in evs if e["kind"] == "move_cp" and e.get("status") == "cancelled"]
    assert braked and braked[0]["reason"] == "service stopping", out
    # The brake began well within a second of the signal (on the loop's clock), not after
    # the HTTP side's 3 s wait for the upload.
    assert braked[0]["t_s"] - t_loop < 1.0, (braked[0], t_loop)
    disabled = [e for e in evs if e.get("state") == "DISABLED" and e["t_s"] > t_loop]
    assert disabled, out
    assert "loop process stopped: signal SIGTERM" in out


@pytest.mark.wallclock
def test_an_api_flood_adds_no_late_cycles_to_the_loop(tmp_path: Path) -> None:
    """A 2 ms loop while 4 threads send requests that fail authentication as fast as they
    can, for 4 s: the loop's late cycles (more than half a period late) over that window
    stay within 1 % of its cycles (a generous bound for a quiet machine; the benchmark,
    bench/bench_rt.py, measures the real figures)."""
    server = start_server(tmp_path, sets=("controller.period_ms=2",))
    try:
        with Client(server.url, token=server.token) as c:
            c.enable(5.0)
            time.sleep(0.5)
            before = c.stats()
            stop = threading.Event()
            sent = [0]

            def flood() -> None:
                # No token: every request is refused with 401 by the guard.
                with httpx.Client(base_url=server.url) as bad:
                    while not stop.is_set():
                        if bad.get("/v1/operating_state").status_code == 401:
                            sent[0] += 1

            threads = [threading.Thread(target=flood) for _ in range(4)]
            for t in threads:
                t.start()
            time.sleep(4.0)
            stop.set()
            for t in threads:
                t.join()
            time.sleep(STATS_WAIT_S)
            after = c.stats()
    finally:
        server.stop()
    cycles = after["cycles"] - before["cycles"]
    late = after["late_cycles"] - before["late_cycles"]
    assert sent[0] > 100, sent
    assert cycles > 1000, (before, after)
    assert late <= 0.01 * cycles, (late, cycles, after["lateness_us"], after["gap_us"])


#: The loop process sends its stats every 0.1 s.
STATS_WAIT_S = 0.3


def _snapshot_for_codec() -> Any:
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_engine import lockstep_engine, small_scenario, step

    engine = lockstep_engine(small_scenario())
    step(engine, 5)
    return engine


def test_snapshots_and_records_cross_the_channels_exactly() -> None:
    engine = _snapshot_for_codec()
    snap = engine.snapshot
    rec = snap.record._replace(
        late_us=12.5, p_meas_mm=np.array([1.0, 2.0, 3.0]), identified_hz=3.2, identified_damping=0.2
    )
    back = decode_record(encode_record(rec))
    for name, a, b in zip(rec._fields, rec, back, strict=True):
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            assert a is not None and b is not None, name
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            assert a == b, name
    shm = SharedMemory(create=True, size=64 * 1024)
    try:
        writer, reader = SnapshotSlot(shm), SnapshotSlot(SharedMemory(name=shm.name))
        assert reader.read() is None
        enc, dec = SnapshotEncoder(), SnapshotDecoder()
        assert writer.write(enc.encode(snap))
        got = reader.read()
        assert got is not None and got[0] == 2
        out = dec.decode(got[1])
        assert out.motion == snap.motion and out.constraints == snap.constraints
        assert out.gains == snap.gains and out.mode == snap.mode
        np.testing.assert_array_equal(out.goal_mm, snap.goal_mm)
        np.testing.assert_array_equal(out.record.chi, snap.record.chi)
        assert out.record.state is snap.record.state
        assert not writer.write(b"x" * (64 * 1024))  # too big: refused, counted
        assert writer.too_big == 1
        reader.buf = memoryview(b"")
        reader.shm.close()
    finally:
        writer.buf = memoryview(b"")
        shm.close()
        shm.unlink()
    engine.shutdown()


def test_a_writer_held_off_mid_write_is_waited_for_then_the_last_snapshot_serves() -> None:
    """The loop process held off between its two sequence stores (by a thread of its own
    holding the interpreter lock, or by the machine) must not read as "no cycle yet": the
    start-up waits for the write and keeps it, and a later reader serves that one."""
    import types

    from service.api.engine import CommandError
    from service.api.loop_process import ProcessEngine

    engine = _snapshot_for_codec()
    snap = engine.snapshot
    shm = SharedMemory(create=True, size=64 * 1024)
    writer, reader = SnapshotSlot(shm), SnapshotSlot(SharedMemory(name=shm.name))
    proxy = ProcessEngine.__new__(ProcessEngine)  # the parent's side alone, no process
    proxy._shm, proxy._slot, proxy._dead = reader.shm, reader, None
    proxy._cached, proxy._decoder = None, SnapshotDecoder()
    proxy.proc = types.SimpleNamespace(is_alive=lambda: True)

    def hold_mid_write() -> int:
        seq = writer.seq + 1  # what write() stores first: odd
        struct.pack_into("<Q", writer.buf, 0, seq)
        return seq

    def finish(seq: int) -> None:
        struct.pack_into("<Q", writer.buf, 0, seq + 1)

    try:
        with pytest.raises(CommandError, match="has not run a cycle yet"):
            _ = proxy.snapshot
        assert writer.write(SnapshotEncoder().encode(snap))
        seq = hold_mid_write()
        assert reader.read() is None  # not a consistent copy while the writer is held
        # The start-up waits for the write to end, and keeps it.
        threading.Timer(0.1, finish, args=(seq,)).start()
        t0 = time.monotonic()
        proxy._keep_first_snapshot(5.0)
        assert time.monotonic() - t0 >= 0.09
        got = proxy.snapshot
        assert got.mode == snap.mode
        np.testing.assert_array_equal(got.record.chi, snap.record.chi)
        # Held off again: the snapshot it has serves, at once.
        writer.seq = seq + 1
        hold_mid_write()
        t0 = time.monotonic()
        again = proxy.snapshot
        assert time.monotonic() - t0 < 0.4 and again.mode == snap.mode
    finally:
        reader.buf = memoryview(b"")
        reader.shm.close()
        writer.buf = memoryview(b"")
        shm.close()
        shm.unlink()
        engine.shutdown()


def test_the_process_design_is_the_default() -> None:
    assert ServeSettings().loop_process is True


def test_the_outbox_never_blocks_drops_only_telemetry_and_keeps_order() -> None:
    from service.rt import Outbox, read_frames

    mine, theirs = socket.socketpair()
    box = Outbox(theirs, limit=64 * 1024)
    blob = b"x" * 1000
    # Nobody reads: the socket's buffer fills, then the outbox's; put and flush return at
    # once all the same, telemetry beyond the limit is dropped, the rest is kept.
    t0 = time.perf_counter()
    for k in range(2000):
        box.put(("records", k, blob), droppable=True)
        if k % 100 == 0:
            box.put(("answer", k))
        box.flush()
    assert time.perf_counter() - t0 < 30.0  # (it never waited on the socket)
    assert box.dropped > 0 and box.waiting > 0
    got: list[Any] = []
    reader = threading.Thread(target=read_frames, args=(mine, got.append))
    reader.start()
    box.flush_blocking(10.0)
    assert box.waiting == 0 and not box.chunks
    theirs.close()
    reader.join(10.0)
    mine.close()
    answers = [m[1] for m in got if m[0] == "answer"]
    assert answers == list(range(0, 2000, 100))  # none lost, in order
    records = [m[1] for m in got if m[0] == "records"]
    assert records == sorted(records) and len(records) == 2000 - box.dropped


def test_the_gc_timer_counts_and_times_collections_and_stops() -> None:
    import gc

    from service.rt import GcTimer

    timer = GcTimer()
    try:
        gc.collect()
        gc.collect(0)
        s = timer.summary()
        assert s["collections"][2] >= 1 and s["collections"][0] >= 1
        assert s["max_ms"][2] >= 0.0
    finally:
        timer.stop()
    n = timer.summary()["collections"][2]
    gc.collect()
    assert timer.summary()["collections"][2] == n
    timer.stop()  # twice is harmless
