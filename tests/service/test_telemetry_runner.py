"""Telemetry through the runner on the simulator, and the command-line / paper wiring."""

from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from service import telemetry as tm
from service.cli import _telemetry_overrides, build_parser
from service.config.load import scenario_from_dict
from service.paper import case_scenario
from service.runner import run_scenario


def _rows(path: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    for ch in RrdReader(path).stream():
        if not ch.is_static:
            key = ch.entity_path.lstrip("/")
            out[key] = out.get(key, 0) + ch.num_rows
    return out


def test_a_scenario_run_writes_its_recording(tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    sc = scenario_from_dict(
        {
            "name": "short",
            "settle_s": 0.1,
            "controller": {"type": "qp", "loop": "closed", "period_ms": 2.0},
            "trajectory": {"kind": "point", "target_mm": [2.0, 0.0, 186.0]},
            "plant": {"tip_load_g": 100.0},
            "telemetry": {"rrd": str(path)},
        }
    )
    res = run_scenario(sc)
    t = res.summary["telemetry"]
    assert t["dropped"] == 0 and t["logged"] == t["submitted"] == res.summary["cycles"]
    assert t["truth_logged"] == len(res.trace.t_s) > 0
    rows = _rows(path)
    assert rows[tm.E_TIP_MODEL] == res.summary["cycles"]
    assert rows[tm.E_TIP_TRUE] == rows[tm.E_ERROR_TRUE] == len(res.trace.t_s)
    assert rows[tm.E_BACKBONE_TRUE] > 0 and rows[tm.E_TIP_MEASURED] > 0
    assert res.summary["telemetry"]["rrd"] == str(path)


def test_no_telemetry_section_no_key() -> None:
    sc = scenario_from_dict(
        {
            "name": "quiet",
            "settle_s": 0.0,
            "max_duration_s": 0.3,
            "trajectory": {"kind": "point", "target_mm": [1.0, 0.0, 186.0]},
        }
    )
    assert "telemetry" not in run_scenario(sc).summary


def test_paper_cases_get_one_recording_each(tmp_path: Path) -> None:
    base = {"telemetry": {"rrd": str(tmp_path / "paper.rrd"), "serve": True}}
    a = case_scenario("qp", "closed", 100, base)
    b = case_scenario("paper", "open", 0, base)
    assert a.telemetry.rrd == str(tmp_path / "paper-qp-closed-100g.rrd")
    assert b.telemetry.rrd == str(tmp_path / "paper-paper-open-0g.rrd")
    assert a.telemetry.serve_port != b.telemetry.serve_port
    d = case_scenario("qp", "open", 0, {"telemetry": {"rrd": str(tmp_path) + "/"}})
    assert d.telemetry.rrd == str(tmp_path / "qp-open-0g.rrd")


def test_cli_flags_become_telemetry_overrides() -> None:
    args = build_parser().parse_args(["run", "x.toml", "--rrd", "out dir/r.rrd", "--spawn"])
    assert _telemetry_overrides(args) == ['telemetry.rrd="out dir/r.rrd"', "telemetry.spawn=true"]
    args = build_parser().parse_args(["paper", "--rrd-dir", "out/rrd", "--serve"])
    assert _telemetry_overrides(args) == ['telemetry.rrd="out/rrd/"', "telemetry.serve=true"]
    args = build_parser().parse_args(["paper", "--rrd", "a.rrd", "--rrd-dir", "b"])
    with pytest.raises(ValueError, match="--rrd-dir"):
        _telemetry_overrides(args)
