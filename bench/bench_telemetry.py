"""The cost of Rerun telemetry on the servo loop at a 2 ms cycle, on the wall clock.

Usage: .venv/bin/python bench/bench_telemetry.py [--block-s 2] [--blocks 8] [--json]
       [--flush-s 0.25] [--shape-hz 10]

One process, one ServoLoop (the QP controller, closed loop) following the paper's cube on
an ideal plant (motors reach their setpoints, a 60 Hz tracker with 14 ms latency) paced by
the wall clock at 2 ms. Blocks alternate telemetry off / on (a .rrd file in a temporary
directory, the true tip and shape submitted every cycle as the runner does), so drifts in
the machine's load hit both alike. After each block the loop runs 0.4 s more, untimed,
with telemetry off, while the logger finishes that block's last batch (at most one flush
interval of the block's logging work falls there).

Reported per mode, µs, p50 / p99, and the on/off ratios: the loop's compute time per cycle
(``CycleRecord.compute_us``, wall time, what ``contiq run`` reports as cycle_us; on a
shared machine its p99 is mostly preemption by other processes), the control thread's CPU
time per cycle (``time.thread_time``: the work the loop itself does, submit included,
blind to preemption and to waiting for the GIL) and the wake-up lateness (how late each
cycle started after its deadline: where waiting for the GIL held by the logger shows).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import kinematics
import trajectories
from drivers.clock import WallClock
from drivers.interfaces import MotorState, TrackerSample
from service.config import build
from service.control.controllers import QPController
from service.control.loop import CycleRecord, LoopParams, ServoLoop
from service.telemetry import RerunTelemetry, TelemetryParams

D = build.default_parameters()

Array = NDArray[np.float64]
PERIOD_S = 0.002


class IdealPlant:
    """ActuatorLink and Tracker on the wall clock: motors follow at once; the tracker's frame
    k (60 Hz) sees the tip as of the newest setpoint before it, 14 ms later."""

    def __init__(self, params: kinematics.ManipulatorParams, clock: WallClock) -> None:
        self.params = params
        self.clock = clock
        self.motors = kinematics.motors_from_chi(params, kinematics.rest_configuration(params))
        self.history: list[tuple[float, Array]] = [(0.0, self.tip())]

    def tip(self) -> Array:
        chi = kinematics.chi_from_motors(self.params, self.motors)
        return kinematics.tip_position_chi(self.params, chi)

    def send_setpoints(self, positions: Array, t_s: float) -> None:
        self.motors = np.array(positions, dtype=float)
        self.history.append((t_s, self.tip()))
        del self.history[:-64]

    def read_state(self) -> MotorState:
        return MotorState(self.motors.copy(), self.clock.now_s())

    def close(self) -> None:
        self.history.clear()

    def latest(self) -> TrackerSample | None:
        frame = int((self.clock.now_s() - 0.014) * 60.0)
        if frame < 0:
            return None
        t_acq = frame / 60.0
        pos = self.history[0][1]
        for t, p in self.history:
            if t <= t_acq:
                pos = p
        return TrackerSample(frame, t_acq, pos.copy(), True)


def run(
    block_s: float, blocks: int, tel_params: TelemetryParams, settle_s: float = 0.4
) -> dict[str, Any]:
    params = kinematics.ManipulatorParams()
    clock = WallClock()
    plant = IdealPlant(params, clock)
    ctrl = QPController(params, D.qp_law, D.weights)
    loop = ServoLoop(
        params,
        plant,
        plant,
        clock,
        ctrl,
        LoopParams(PERIOD_S, "closed"),
        safety=D.safety,
        estimator=D.estimator,
        backlash=D.backlash,
    )
    tmp = tempfile.TemporaryDirectory()
    tel = RerunTelemetry(
        dataclasses.replace(tel_params, rrd_path=str(Path(tmp.name) / "bench.rrd")), params
    )
    tel.attach(loop)

    def on_record(rec: CycleRecord) -> None:
        # The runner reads the truth every cycle whether telemetry is on or not (its trace
        # needs it); so does this one, so that only the telemetry differs between modes.
        chi_true = kinematics.chi_from_motors(params, plant.motors)
        if loop.telemetry is not None:
            tel.submit_truth(
                rec, plant.history[-1][1], lambda: kinematics.backbone_points_chi(params, chi_true)
            )

    loop.on_record = on_record
    loop.command("enable")
    ref = trajectories.cube_trajectory(start_mm=loop.model_tip())
    loop.set_reference(ref)
    tel.log_reference(ref)
    compute: dict[str, list[float]] = {"off": [], "on": []}
    late: dict[str, list[float]] = {"off": [], "on": []}
    cpu: dict[str, list[float]] = {"off": [], "on": []}
    for b in range(2 * blocks):
        mode = "off" if b % 2 == 0 else "on"
        loop.telemetry = tel if mode == "on" else None
        t_next = clock.now_s()
        t_end = t_next + block_s
        while t_next < t_end:
            late[mode].append((clock.now_s() - t_next) * 1e6)
            c0 = time.thread_time_ns()
            rec = loop.run_cycle()
            cpu[mode].append((time.thread_time_ns() - c0) * 1e-3)
            compute[mode].append(rec.compute_us)
            t_next += PERIOD_S
            clock.sleep_until(t_next)
        # Untimed settle with telemetry off: the logger finishes the block's last batch
        # while the loop keeps its pace, so the next block starts from a quiet logger.
        loop.telemetry = None
        t_end = t_next + settle_s
        while t_next < t_end:
            loop.run_cycle()
            t_next += PERIOD_S
            clock.sleep_until(t_next)
        tel.drain()
    tel.close()
    counts = tel.counts()
    tmp.cleanup()

    def pct(v: list[float]) -> dict[str, float]:
        a = np.asarray(v)
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}

    out: dict[str, Any] = {"period_ms": PERIOD_S * 1e3, "block_s": block_s, "blocks": blocks}
    for mode in ("off", "on"):
        out[mode] = {
            "cycles": len(compute[mode]),
            "compute_us": pct(compute[mode]),
            "cpu_us": pct(cpu[mode]),
            "late_us": pct(late[mode]),
        }
    for what in ("compute_us", "cpu_us", "late_us"):
        for q in ("p50", "p99"):
            off = out["off"][what][q]
            out.setdefault("ratio", {})[f"{what}_{q}"] = out["on"][what][q] / off if off else None
    out["telemetry"] = counts
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--block-s", type=float, default=2.0, help="seconds per block")
    ap.add_argument("--blocks", type=int, default=8, help="blocks per mode")
    ap.add_argument("--flush-s", type=float, default=TelemetryParams.flush_interval_s)
    ap.add_argument("--shape-hz", type=float, default=TelemetryParams.shape_rate_hz)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    w = time.perf_counter()
    tp = TelemetryParams(
        rrd_path="unused.rrd", flush_interval_s=args.flush_s, shape_rate_hz=args.shape_hz
    )
    res = run(args.block_s, args.blocks, tp)
    res["wall_s"] = time.perf_counter() - w
    if args.json:
        print(json.dumps(res, indent=2))
        return
    print(f"2 ms loop, {args.blocks} x {args.block_s:g} s per mode, alternating off/on")
    for mode in ("off", "on"):
        m = res[mode]
        print(
            f"  telemetry {mode:3s}: {m['cycles']:6d} cycles  compute p50 "
            f"{m['compute_us']['p50']:7.1f} p99 {m['compute_us']['p99']:7.1f} µs  cpu p50 "
            f"{m['cpu_us']['p50']:6.1f} p99 {m['cpu_us']['p99']:7.1f} µs  late p50 "
            f"{m['late_us']['p50']:7.1f} p99 {m['late_us']['p99']:7.1f} µs"
        )
    r = res["ratio"]
    print(
        f"  on/off: compute p50 {r['compute_us_p50']:.3f} p99 {r['compute_us_p99']:.3f}, "
        f"cpu p50 {r['cpu_us_p50']:.3f} p99 {r['cpu_us_p99']:.3f}, "
        f"late p50 {r['late_us_p50']:.3f} p99 {r['late_us_p99']:.3f}"
    )
    print(f"  telemetry counts {res['telemetry']}")


if __name__ == "__main__":
    main()
