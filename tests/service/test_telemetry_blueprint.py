"""The default blueprint: one unit per plot, named in its title, and every scalar plotted."""

import re
from pathlib import Path
from typing import Any

import numpy as np
from rerun.chunk import RrdReader

import kinematics
from service import telemetry as tm
from service.api.watch import record_from_frame

# The unit of every scalar entity (docs/telemetry.md, "Entities"): the oracle, written out.
UNITS = {
    "error/true": "mm",
    "error/measured": "mm",
    "error/feedback": "mm",
    "strokes/seg1": "mm",
    "strokes/seg2": "mm",
    "strokes/seg1_limit": "mm",
    "strokes/seg2_limit": "mm",
    "strokes/utilisation": "ratio",
    "config/psi_rad": "rad",
    "config/chi_rad": "rad",
    "config/feed_mm": "mm",
    "motors/rotation_rad": "rad",
    "motors/linear_mm": "mm",
    "timing/qp_solve_us": "µs",
    "timing/loop_compute_us": "µs",
    "timing/period_us": "µs",
    "timing/overruns": "count",
    "qp/active_count": "count",
    "qp/governor_alpha": "ratio",
}


def _frame(**kw: Any) -> dict[str, Any]:
    """A telemetry frame (the server's keys) at rest, with ``kw`` changed."""
    frame: dict[str, Any] = {
        "cycle": 0, "t_s": 0.0, "state": "ENABLED", "p_d_mm": [0.0, 0.0, 100.0],
        "v_d_mm_s": [0.0] * 3, "p_fb_mm": [0.0, 0.0, 100.0], "p_model_mm": [0.0, 0.0, 100.0],
        "p_meas_mm": None, "tracker_frame": 0, "chi": [0.1, 5.0, 0.2, 0.0, 0.0, 0.3],
        "chi_dot": [0.0] * 6, "motors": [0.1, 5.0, 1.0, 0.0, 0.0, 1.0], "qp_status": "OK",
        "active": [], "governor_alpha": 1.0, "governor_limit": None, "solve_us": 0.0,
        "compute_us": 50.0, "overrun": False, "hold_reason": None,
    }  # fmt: skip
    frame.update(kw)
    return frame


def _views(node: Any) -> list[Any]:
    if type(node).__name__ in ("Horizontal", "Vertical", "Tabs", "Grid"):
        kids = node.contents
        return [v for k in kids for v in _views(k)]
    return [node]


def _plotted(view: Any) -> set[str]:
    """The entities a time-series view's ``contents`` rules take ("+ /a/b" exact paths)."""
    out = set()
    for rule in view.contents:
        assert re.fullmatch(r"\+ /[\w/]+", rule), rule  # exact paths only: no wildcard surprises
        out.add(rule[3:])
    return out


def _plots() -> list[Any]:
    bp = tm.default_blueprint()
    return [v for v in _views(bp.root_container) if type(v).__name__ == "TimeSeriesView"]


def test_one_unit_per_plot_named_in_its_title() -> None:
    plots = _plots()
    assert len(plots) >= 10
    for v in plots:
        units = {UNITS[e] for e in _plotted(v)}
        assert len(units) == 1, (v.name, units)
        assert str(v.name).endswith(f"({units.pop()})"), v.name


def test_every_scalar_entity_is_in_exactly_one_plot(tmp_path: Path) -> None:
    plotted = [e for v in _plots() for e in _plotted(v)]
    assert sorted(plotted) == sorted(set(plotted))
    # What the sink really logs (a few records with a tracker sample and a true tip).
    path = tmp_path / "r.rrd"
    P = kinematics.ManipulatorParams()
    with tm.RerunTelemetry(tm.TelemetryParams(rrd_path=str(path)), P) as tel:
        for k in range(3):
            rec = record_from_frame(
                _frame(
                    cycle=k,
                    t_s=k * 0.002,
                    p_meas_mm=[0.0, 0.1, 100.0],
                    tracker_frame=k,
                    solve_us=10.0,
                    overrun=k == 1,
                )
            )
            tel.submit(rec)
            tel.submit_truth(rec, [0.0, 0.0, 100.2])
    scalars = {
        ch.entity_path.lstrip("/")
        for ch in RrdReader(path).stream()
        if not ch.is_static and "Scalars:scalars" in ch.to_record_batch().schema.names
    }
    assert scalars == set(UNITS) == set(plotted)


def test_angles_and_feed_are_split_by_unit(tmp_path: Path) -> None:
    """Ψ/χ plots hold the five angles; d (mm) has its own entity; motors split rad / mm."""
    path = tmp_path / "r.rrd"
    P = kinematics.ManipulatorParams()
    chi = np.array([0.1, 5.0, 0.2, -0.1, 0.05, 0.3])
    motors = np.array([0.1, 5.0, 1.0, -1.0, 0.5, 2.0])
    frame = _frame(chi=chi.tolist(), motors=motors.tolist())
    with tm.RerunTelemetry(tm.TelemetryParams(rrd_path=str(path)), P) as tel:
        tel.submit(record_from_frame(frame))
    got: dict[str, Any] = {}
    names: dict[str, Any] = {}
    for ch in RrdReader(path).stream():
        rb = ch.to_record_batch()
        ent = ch.entity_path.lstrip("/")
        if "Scalars:scalars" in rb.schema.names:
            got[ent] = rb.column("Scalars:scalars").to_pylist()[0]
        if ch.is_static and "SeriesLines:names" in rb.schema.names:
            names[ent] = rb.column("SeriesLines:names").to_pylist()[0]
    psi = kinematics.chi_to_psi(chi)
    np.testing.assert_allclose(got[tm.E_CHI], chi[[0, 2, 3, 4, 5]])
    np.testing.assert_allclose(got[tm.E_PSI], psi[[0, 2, 3, 4, 5]])
    np.testing.assert_allclose(got[tm.E_FEED], [chi[1]])
    np.testing.assert_allclose(got[tm.E_MOTOR_ROT], motors[:1])
    np.testing.assert_allclose(got[tm.E_MOTOR_LIN], motors[1:])
    assert all(n.endswith("_rad") for n in names[tm.E_PSI] + names[tm.E_CHI])
    assert all(n.endswith("(mm)") for n in names[tm.E_MOTOR_LIN])
    assert names[tm.E_MOTOR_ROT] == ["rotation (rad)"]
