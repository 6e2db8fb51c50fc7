"""Telemetry recordings written from the servo loop, read back with rerun's own reader."""

import importlib.util
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ideal_plant import IdealRobot
from rerun.chunk import RrdReader

import kinematics
import trajectories
from service import telemetry as tm
from service.config import build
from service.control.controllers import QPController
from service.control.loop import CycleRecord, LoopParams, ServoLoop
from service.telemetry import RerunTelemetry, TelemetryParams

D = build.default_parameters()
PARTS = {"safety": D.safety, "estimator": D.estimator, "backlash": D.backlash}

P = kinematics.ManipulatorParams()


def _loop(robot: IdealRobot, tel: RerunTelemetry | None) -> ServoLoop:
    ctrl = QPController(P, D.qp_law, D.weights)
    return ServoLoop(
        P, robot, robot, robot, ctrl, LoopParams(0.002, "closed"), telemetry=tel, **PARTS
    )


def _read(path: Path) -> dict[str, list[Any]]:
    """Temporal chunks by entity path (leading '/' removed)."""
    out: dict[str, list[Any]] = defaultdict(list)
    for ch in RrdReader(path).stream():
        key = ch.entity_path.lstrip("/") + ("#static" if ch.is_static else "")
        out[key].append(ch)
    return out


def _rows(chunks: list[Any]) -> int:
    return sum(c.num_rows for c in chunks)


def _column(chunks: list[Any], name: str) -> list[Any]:
    """One value per row (a component column holds a list of instances per row)."""
    vals: list[Any] = []
    for c in chunks:
        vals += c.to_record_batch().column(name).to_pylist()
    return vals


def _texts(chunks: list[Any], name: str) -> list[str]:
    return [t for row in _column(chunks, name) for t in row]


def _sorted_by_cycle(chunks: list[Any], name: str) -> list[Any]:
    pairs: list[tuple[int, Any]] = []
    for c in chunks:
        rb = c.to_record_batch()
        pairs += zip(rb.column("cycle").to_pylist(), rb.column(name).to_pylist(), strict=True)
    return [v for _, v in sorted(pairs, key=lambda p: p[0])]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One short closed-loop run (a 5 mm line) with truth, then a link fault."""
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    robot = IdealRobot(P, offset_mm=np.array([1.0, -0.5, 0.3]))
    params = TelemetryParams(rrd_path=str(path), shape_rate_hz=25.0, path_samples=200)
    records: list[CycleRecord] = []
    truth: list[np.ndarray] = []
    with RerunTelemetry(params, P) as tel:
        loop = _loop(robot, tel)
        tel.attach(loop)

        def on_record(rec: CycleRecord) -> None:
            records.append(rec)
            tip = robot.true_tip()
            truth.append(tip)
            chi_true = kinematics.chi_from_motors(P, robot.motors)
            tel.submit_truth(rec, tip, lambda: kinematics.backbone_points_chi(P, chi_true))

        loop.on_record = on_record
        loop.command("enable")
        p0 = loop.model_tip()
        ref = trajectories.line_trajectory(p0, p0 + np.array([3.0, 0.0, 3.0]))
        loop.set_reference(ref)
        tel.log_reference(ref)
        loop.run_until(ref.duration_s + 0.2)
        robot.fault = "encoder lost"
        loop.run_until(robot.t + 0.01)
    return {
        "chunks": _read(path),
        "records": records,
        "truth": truth,
        "ref": ref,
        "counts": tel.counts(),
        "path": path,
    }


def test_every_entity_is_there_with_its_archetype(recorded: dict[str, Any]) -> None:
    ch = recorded["chunks"]
    expect = {
        tm.E_TARGET_POINT: "Points3D:positions",
        tm.E_TIP_TRUE: "Points3D:positions",
        tm.E_TIP_MEASURED: "Points3D:positions",
        tm.E_TIP_MODEL: "Points3D:positions",
        tm.E_TIP_FEEDBACK: "Points3D:positions",
        tm.E_BACKBONE_MODEL: "LineStrips3D:strips",
        tm.E_BACKBONE_TRUE: "LineStrips3D:strips",
        tm.E_TRAIL_TRUE: "LineStrips3D:strips",
        tm.E_TRAIL_MEASURED: "LineStrips3D:strips",
        tm.E_PSI: "Scalars:scalars",
        tm.E_CHI: "Scalars:scalars",
        tm.E_FEED: "Scalars:scalars",
        tm.E_MOTOR_ROT: "Scalars:scalars",
        tm.E_MOTOR_LIN: "Scalars:scalars",
        tm.E_STROKE_SEG[0]: "Scalars:scalars",
        tm.E_STROKE_SEG[1]: "Scalars:scalars",
        tm.E_STROKE_LIMIT[0]: "Scalars:scalars",
        tm.E_STROKE_LIMIT[1]: "Scalars:scalars",
        tm.E_STROKE_USE: "Scalars:scalars",
        tm.E_ERROR_TRUE: "Scalars:scalars",
        tm.E_ERROR_MEASURED: "Scalars:scalars",
        tm.E_ERROR_FEEDBACK: "Scalars:scalars",
        tm.E_QP_SOLVE: "Scalars:scalars",
        tm.E_LOOP_COMPUTE: "Scalars:scalars",
        tm.E_LOOP_PERIOD: "Scalars:scalars",
        tm.E_OVERRUNS: "Scalars:scalars",
        tm.E_QP_ACTIVE: "Scalars:scalars",
        tm.E_QP_ALPHA: "Scalars:scalars",
        tm.E_QP_STATUS: "TextLog:text",
        tm.E_EVENTS: "TextLog:text",
    }
    for entity, column in expect.items():
        assert entity in ch, entity
        for c in ch[entity]:
            assert column in c.to_record_batch().schema.names, (entity, column)
            assert set(c.timeline_names) >= {tm.TIMELINE_TIME, tm.TIMELINE_CYCLE}
    statics = {
        tm.E_TARGET_PATH: "LineStrips3D:strips",
        tm.E_BASE_MARKER: "Transform3D:translation",
        tm.E_STROKE_SEG[1]: "SeriesLines:names",
    }
    for entity, column in statics.items():
        names = [n for c in ch[entity + "#static"] for n in c.to_record_batch().schema.names]
        assert column in names, (entity, column)
    # The default layout framed on the straight manipulator, then reframed on the path.
    assert len(RrdReader(recorded["path"]).blueprints()) == 2


def test_row_counts_follow_cycles_frames_and_the_shape_rate(recorded: dict[str, Any]) -> None:
    ch, recs = recorded["chunks"], recorded["records"]
    n = len(recs)
    assert recorded["counts"]["submitted"] == n == recorded["counts"]["logged"]
    assert recorded["counts"]["dropped"] == 0
    for entity in (tm.E_TARGET_POINT, tm.E_TIP_MODEL, tm.E_CHI, tm.E_STROKE_SEG[1], tm.E_TIP_TRUE):
        assert _rows(ch[entity]) == n, entity
    n_meas = sum(r.p_meas_mm is not None for r in recs)
    assert n_meas > 0
    assert _rows(ch[tm.E_TIP_MEASURED]) == n_meas == _rows(ch[tm.E_ERROR_MEASURED])
    assert _rows(ch[tm.E_QP_SOLVE]) == sum(r.solve_us > 0 for r in recs)
    # Shapes: the first cycle, then the first cycle at least 1/25 s after the previous one.
    due, next_t = 0, -math.inf
    for r in recs:
        if r.t_s >= next_t:
            due += 1
            next_t = r.t_s + 1.0 / 25.0
    assert _rows(ch[tm.E_BACKBONE_MODEL]) == due == _rows(ch[tm.E_BACKBONE_TRUE])
    assert due < n / 10


def test_values_are_what_the_loop_decided(recorded: dict[str, Any]) -> None:
    ch, recs, truth = recorded["chunks"], recorded["records"], recorded["truth"]
    p_d = np.array([r.p_d_mm for r in recs])
    err = np.array([v[0] for v in _sorted_by_cycle(ch[tm.E_ERROR_TRUE], "Scalars:scalars")])
    np.testing.assert_allclose(err, np.linalg.norm(np.array(truth) - p_d, axis=1), atol=1e-9)
    q = np.array(_sorted_by_cycle(ch[tm.E_STROKE_SEG[1]], "Scalars:scalars"))
    assert q.shape == (len(recs), 16)
    A = kinematics.actuation_matrix(P)
    np.testing.assert_allclose(q, np.array([A[4:20] @ r.chi for r in recs]), atol=1e-9)
    assert np.max(np.abs(q)) > 1e-3  # the line bends segment 2: a flat zero would pass vacuously
    psi = np.array(_sorted_by_cycle(ch[tm.E_PSI], "Scalars:scalars"))
    angles = [0, 2, 3, 4, 5]  # d (mm) is config/feed_mm
    chi = np.array([r.chi for r in recs])
    np.testing.assert_allclose(psi, kinematics.chi_to_psi(chi)[:, angles])
    feed = np.array(_sorted_by_cycle(ch[tm.E_FEED], "Scalars:scalars"))
    np.testing.assert_allclose(feed[:, 0], chi[:, 1])
    meas = [r for r in recs if r.p_meas_mm is not None]
    frames = _column(ch[tm.E_TIP_MEASURED], tm.TIMELINE_FRAME)
    assert sorted(frames) == [r.tracker_frame for r in meas]
    lim = _column(ch[tm.E_STROKE_LIMIT[0]], "Scalars:scalars")
    assert lim[0] == [P.stroke_max_mm[0], -P.stroke_max_mm[0]]


def test_target_path_spans_the_reference(recorded: dict[str, Any]) -> None:
    ref = recorded["ref"]
    strips = _column(recorded["chunks"][tm.E_TARGET_PATH + "#static"], "LineStrips3D:strips")
    assert len(strips) == 1 and len(strips[0]) == 1
    pts = np.array(strips[0][0])
    assert pts.shape == (200, 3)
    np.testing.assert_allclose(pts[0], ref.sample(0.0)[0], atol=1e-5)
    np.testing.assert_allclose(pts[-1], ref.sample(ref.duration_s)[0], atol=1e-5)


def test_state_changes_and_faults_are_text_logs(recorded: dict[str, Any]) -> None:
    ch = recorded["chunks"][tm.E_EVENTS]
    texts = _texts(ch, "TextLog:text")
    levels = _texts(ch, "TextLog:level")
    assert any(t.startswith("ENABLED") for t in texts)
    faults = [t for t, lv in zip(texts, levels, strict=True) if lv == "ERROR"]
    assert len(faults) == 1 and "encoder lost" in faults[0]


def test_close_after_an_exception_keeps_everything(tmp_path: Path) -> None:
    path = tmp_path / "crash.rrd"
    robot = IdealRobot(P)
    with pytest.raises(RuntimeError, match="boom"):
        with RerunTelemetry(TelemetryParams(rrd_path=str(path)), P) as tel:
            loop = _loop(robot, tel)
            loop.run_until(0.1)
            raise RuntimeError("boom")
    ch = _read(path)
    assert _rows(ch[tm.E_TIP_MODEL]) == loop.stats.cycles == tel.counts()["logged"]
    assert any(
        "run aborted: RuntimeError: boom" in t for t in _texts(ch[tm.E_EVENTS], "TextLog:text")
    )


def test_off_by_default_starts_nothing_and_imports_no_rerun() -> None:
    assert tm.open_telemetry(TelemetryParams(), P) is None
    # The runner needs the simulator (branch sim); without it the loop and CLI still count.
    runner = "service.runner, " if importlib.util.find_spec("drivers.sim") else ""
    code = (
        "import sys, service.cli, service.control.loop, kinematics;"
        f"import {runner}service.telemetry as t;"
        "assert t.open_telemetry(t.TelemetryParams(), kinematics.ManipulatorParams()) is None;"
        "assert 'rerun' not in sys.modules, 'rerun imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[2])


def test_params_are_validated() -> None:
    with pytest.raises(ValueError, match="queue_size"):
        TelemetryParams(rrd_path="x.rrd", queue_size=0)
    with pytest.raises(ValueError, match="shape_rate_hz"):
        TelemetryParams(rrd_path="x.rrd", shape_rate_hz=float("nan"))
    with pytest.raises(ValueError, match="serve_port"):
        TelemetryParams(serve=True, serve_port=70000)
    with pytest.raises(ValueError, match="no sink"):
        RerunTelemetry(TelemetryParams(), P)
    tel = RerunTelemetry(TelemetryParams(rrd_path=None, serve=True, serve_port=19877), P)
    with tel, pytest.raises(ValueError, match="registration"):
        tel.log_registration(np.full((4, 4), np.nan))
    assert tel.serve_uri is not None and "19877" in tel.serve_uri


def test_case_paths(tmp_path: Path) -> None:
    assert tm.case_rrd_path("out/run.rrd", "qp-closed-0g") == "out/run-qp-closed-0g.rrd"
    assert tm.case_rrd_path("out/run", "a") == "out/run-a.rrd"
    assert tm.case_rrd_path("out/", "a") == str(Path("out") / "a.rrd")
    assert tm.case_rrd_path(str(tmp_path), "a") == str(tmp_path / "a.rrd")


def test_tip_trails_follow_the_tips_at_the_shape_rate(recorded: dict[str, Any]) -> None:
    ch, recs, truth = recorded["chunks"], recorded["records"], recorded["truth"]
    by_cycle = {r.cycle: tip for r, tip in zip(recs, truth, strict=True)}
    meas_by_cycle = {r.cycle: r.p_meas_mm for r in recs if r.p_meas_mm is not None}
    for ent, tips in ((tm.E_TRAIL_TRUE, by_cycle), (tm.E_TRAIL_MEASURED, meas_by_cycle)):
        pairs = []
        for c in ch[ent]:
            rb = c.to_record_batch()
            pairs += zip(
                rb.column("cycle").to_pylist(),
                rb.column("LineStrips3D:strips").to_pylist(),
                strict=True,
            )
        pairs.sort(key=lambda p: p[0])
        assert len(pairs) >= 5, ent
        t_of = {r.cycle: r.t_s for r in recs}
        # One strip per 1/25 s of the tip's samples, each ending at the tip of its cycle and
        # growing (the run is shorter than the 5 s trail).
        gaps = np.diff([t_of[c] for c, _ in pairs])
        assert gaps.min() >= 1.0 / 25.0 - 1e-9, ent
        sizes = [len(s[0]) for _, s in pairs]
        assert sizes == sorted(sizes) and sizes[-1] > sizes[0], ent
        for cyc, strips in pairs:
            np.testing.assert_allclose(strips[0][-1], tips[cyc], atol=1e-5)
    # The run is shorter than the trail: the last true strip reaches back to the first sample.
    cyc, strips = _cols(ch[tm.E_TRAIL_TRUE])
    last = np.array(strips[int(np.argmax(cyc))][0])
    np.testing.assert_allclose(last[0], truth[0], atol=1e-5)


def _cols(chunks: list[Any]) -> tuple[list[int], list[Any]]:
    cyc: list[int] = []
    strips: list[Any] = []
    for c in chunks:
        rb = c.to_record_batch()
        cyc += rb.column("cycle").to_pylist()
        strips += rb.column("LineStrips3D:strips").to_pylist()
    return cyc, strips


def test_a_trail_keeps_the_last_window_only() -> None:
    t = np.arange(0.0, 3.0, 0.002)
    p = np.stack([t, np.zeros_like(t), np.zeros_like(t)], axis=1)
    trail = tm._Trail(window_s=1.0, period_s=0.1, max_points=100)
    due = trail.add(t[:700], p[:700]) + [(i + 700, s) for i, s in trail.add(t[700:], p[700:])]
    rows = [i for i, _ in due]
    assert rows[0] == 0
    np.testing.assert_allclose(np.diff(t[rows]), 0.1, atol=0.0021)
    for i, strip in due:
        x = strip[:, 0]
        assert x[-1] == t[i]  # ends at the sample it is logged at
        assert x[0] >= t[i] - 1.0 - 1e-9  # nothing older than the window
        if t[i] > 1.1:
            assert x[0] <= t[i] - 1.0 + 0.011  # and the whole window (one spacing of slack)
        assert len(strip) <= 102
        assert np.all(np.diff(x) > 0)
