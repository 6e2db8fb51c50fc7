"""The ``contiq paper`` figures, checked through matplotlib's artists on a short run's trace."""

import re
from typing import Any

import numpy as np
import pytest

from service.paper import TARGET_ZORDER, _run_case, build_figures

UNIT = re.compile(r"\((mm|s|mm/s|g)\)$")


@pytest.fixture(scope="module")
def figures() -> list[tuple[str, Any]]:
    # Two short cases of one controller and load (a few seconds of the cube each, no hysteresis
    # identification before them, which alone takes ~17 s of simulated time) make one
    # figure: the same shape as the report's, at a fraction of the cost.
    base = {"max_duration_s": 12.0, "compensation": {"identify": False}}
    cases = [_run_case(("qp", loop, 0, base)) for loop in ("open", "closed")]
    runs = [c[0] for c in cases]
    traces = [c[1] for c in cases]
    for tr in traces:
        # The test is void unless the run reached the cube and the tracker saw it.
        assert np.any(tr["in_window"]) and len(tr["meas_mm"]) > 0
    return build_figures(runs, traces)


def _path_axes(fig: Any) -> Any:
    return next(a for a in fig.axes if a.name == "3d")


def test_one_figure_per_controller_and_load(figures: list[tuple[str, Any]]) -> None:
    assert [stem for stem, _ in figures] == ["fig-qp-0g"]


def test_the_target_is_drawn_on_top(figures: list[tuple[str, Any]]) -> None:
    ax = _path_axes(figures[0][1])
    # A 3-D axes sorting by depth would ignore zorder altogether.
    assert ax.computed_zorder is False
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    target = lines.pop("target")
    assert target.get_zorder() == TARGET_ZORDER
    assert lines and all(ln.get_zorder() < target.get_zorder() for ln in lines.values())
    assert all(c.get_zorder() < target.get_zorder() for c in ax.collections)


def test_the_3d_axes_are_equal(figures: list[tuple[str, Any]]) -> None:
    ax = _path_axes(figures[0][1])
    spans = np.array([np.ptp(ax.get_xlim3d()), np.ptp(ax.get_ylim3d()), np.ptp(ax.get_zlim3d())])
    box = np.asarray(ax.get_box_aspect(), dtype=float)
    # One mm the same length on every axis: the box in proportion to the limits.
    np.testing.assert_allclose(box / box.max(), spans / spans.max(), rtol=1e-9)
    # ... and the limits hold the target (the cube is not a flat line).
    target = next(ln for ln in ax.get_lines() if ln.get_label() == "target")
    xs, ys, zs = target.get_data_3d()
    for v, (lo, hi) in zip(
        (xs, ys, zs), (ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()), strict=True
    ):
        assert lo <= np.min(v) and np.max(v) <= hi
    assert spans.min() > 1.0


def test_true_and_measured_tip_both_plotted(figures: list[tuple[str, Any]]) -> None:
    fig = figures[0][1]
    ax = _path_axes(fig)
    labels = {ln.get_label(): ln for ln in ax.get_lines()}
    for loop in ("open", "closed"):
        true = labels[f"{loop} loop, true tip"]
        meas = labels[f"{loop} loop, measured (tracker)"]
        assert len(true.get_data_3d()[0]) > 0 and len(meas.get_data_3d()[0]) > 0
        # The measured series is the tracker's (fewer samples), not the true tip again.
        assert len(meas.get_data_3d()[0]) < len(true.get_data_3d()[0])
    err_ax = next(a for a in fig.axes if a.name != "3d")
    err_labels = {ln.get_label() for ln in err_ax.get_lines()}
    assert {"open loop, true", "open loop, measured", "closed loop, measured"} <= err_labels


def test_every_axis_label_has_a_unit(figures: list[tuple[str, Any]]) -> None:
    for _, fig in figures:
        for ax in fig.axes:
            labels = [ax.get_xlabel(), ax.get_ylabel()]
            if ax.name == "3d":
                labels.append(ax.get_zlabel())
            for lab in labels:
                assert UNIT.search(lab), f"axis label without a unit: {lab!r}"
