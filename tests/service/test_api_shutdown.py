"""SIGTERM and SIGINT stop the motion, shut the loop and the plant down, and exit 0."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest
from api_harness import start_server

from service.api.client import Client


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_motion_and_exits_0(tmp_path: Path, sig: int) -> None:
    server = start_server(tmp_path)
    try:
        with Client(server.url, token=server.token) as c:
            c.enable(2.0)
            p0 = c.setpoint_cp()
            motion = c.move_point(p0 + np.array([0.0, 0.0, 20.0]), limits={"v_max_mm_s": 5.0})
            time.sleep(0.3)
            assert motion.status()["status"] == "active"
    finally:
        rc = server.stop(sig)
    out = server.output()
    assert rc == 0, out
    # The log has one structured line per event: the move braked by the shutdown.
    assert '"id": 1, "kind": "move_cp", "reason": "service stopping"' in out
    assert '"status": "cancelled"' in out
    assert out.rstrip().endswith("contiq serve: stopped")
