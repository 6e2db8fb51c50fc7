"""End to end: docs/fixtures.md's scenario 1 (the loaded cube with a forbidden plane 10 mm
inside its +x face) through ``contiq run``'s runner on the simulator, over its first 45 s
(the +x face is reached at about 30 s). The commanded estimate never crosses the plane;
the true tip, loaded and seen through the tracker, goes past it by less than the tracking
error away from the plane."""

from __future__ import annotations

from pathlib import Path

from service.config.load import load_scenario
from service.runner import run_scenario

ROOT = Path(__file__).resolve().parents[2]


def test_scenario_1_keeps_the_body_behind_the_plane() -> None:
    sc = load_scenario(
        ROOT / "scenarios" / "fixtures" / "plane_cube_100g.toml", ["max_duration_s=45"]
    )
    s = run_scenario(sc).summary
    assert s["state"] == "ENABLED", s["faults"]
    f = s["fixtures"]["plane"]
    assert f["bound_s"] > 1.0  # it did bind
    pen = f["penetration_mm"]
    assert pen["commanded_estimate"] <= 0.01
    # The true tip and backbone are held only as well as the estimate tracks them: past the
    # plane by no more than the largest tracking error seen away from it, and (measured
    # 0.596 / 0.613 mm in these 45 s on the second recalibration, 0.864 / 0.872 mm on the
    # first, 0.45 before it, when this was checked against the mean error) not by much more
    # than that.
    for key in ("true_tip", "true_backbone"):
        assert pen[key] <= f["error_off_fixture_mm"]["max"], key
        assert pen[key] <= 1.5, key
    assert sum(s["violations"].values()) == 0
