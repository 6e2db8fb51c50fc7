"""A stalled logger thread: the loop keeps its pace, telemetry is dropped and counted."""

import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from ideal_plant import IdealRobot
from rerun.chunk import RrdReader

import kinematics
from service import telemetry as tm
from service.config import build
from service.control.controllers import QPController
from service.control.loop import CycleRecord, LoopParams, ServoLoop
from service.control.state import OperatingState
from service.telemetry import RerunTelemetry, TelemetryParams

D = build.default_parameters()
PARTS = {"safety": D.safety, "estimator": D.estimator, "backlash": D.backlash}

P = kinematics.ManipulatorParams()


class StalledTelemetry(RerunTelemetry):
    """The logger thread blocks on its first batch until ``gate`` is set, as a slow disk or
    a stuck viewer connection would block it."""

    def __init__(self, *args: object, **kw: object) -> None:
        self.gate = threading.Event()
        self.stalled = threading.Event()
        self.max_queued = 0
        super().__init__(*args, **kw)  # type: ignore[arg-type]

    def _log_records(self, records: Sequence[CycleRecord]) -> None:
        self.stalled.set()
        self.gate.wait(timeout=30.0)
        super()._log_records(records)

    def submit(self, record: CycleRecord) -> None:
        super().submit(record)
        self.max_queued = max(self.max_queued, len(self._records))


@pytest.mark.wallclock  # times submit() on the wall clock
def test_a_full_queue_drops_telemetry_never_control(tmp_path: Path) -> None:
    path = tmp_path / "stalled.rrd"
    tel = StalledTelemetry(TelemetryParams(rrd_path=str(path), queue_size=50), P)
    robot = IdealRobot(P)
    ctrl = QPController(P, D.qp_law, D.weights)
    loop = ServoLoop(
        P, robot, robot, robot, ctrl, LoopParams(0.002, "closed"), telemetry=tel, **PARTS
    )
    loop.command("enable")
    # Let the logger take a first batch and stall on it.
    loop.run_until(0.01)
    assert tel.stalled.wait(timeout=10.0)
    submit_s: list[float] = []
    for _ in range(400):
        rec = loop.run_cycle()
        # run_cycle submitted already; time one more submit of the same record directly.
        w = time.perf_counter()
        tel.submit(rec)
        submit_s.append(time.perf_counter() - w)
        robot.sleep_until(robot.t + 0.002)
    assert loop.stats.cycles >= 405
    assert tel.max_queued == 50  # bounded: never more than queue_size waiting
    dropped_while_stalled = tel.dropped
    assert dropped_while_stalled == 2 * 400 - 50
    # A blocking submit would wait for the gate (30 s); a dropping one returns at once.
    assert max(submit_s) < 1.0
    tel.gate.set()
    tel.close()
    c = tel.counts()
    assert c["submitted"] == c["logged"] + c["dropped"]
    assert c["dropped"] == dropped_while_stalled
    rows = sum(
        ch.num_rows
        for ch in RrdReader(path).stream()
        if ch.entity_path == "/" + tm.E_TIP_MODEL and not ch.is_static
    )
    assert rows == c["logged"]


def test_truth_queue_is_bounded_too(tmp_path: Path) -> None:
    tel = StalledTelemetry(TelemetryParams(rrd_path=str(tmp_path / "t.rrd"), queue_size=10), P)
    rec = CycleRecord(
        0,
        0.0,
        OperatingState.DISABLED,
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        None,
        -1,
        np.zeros(6),
        np.zeros(6),
        np.zeros(6),
        "IDLE",
        (),
        1.0,
        None,
        0.0,
        1.0,
        False,
        None,
    )
    tel.submit(rec)  # gives the logger its stalling batch
    assert tel.stalled.wait(timeout=10.0)
    for _ in range(30):
        tel.submit_truth(rec, np.ones(3))
    assert tel.truth_dropped == 20
    tel.gate.set()
    tel.close()
    assert tel.counts()["truth_logged"] == 10
