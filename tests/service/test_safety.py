"""The limit governor never lets a command leave a limit; the monitors' thresholds."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import kinematics as k
from service.config import build
from service.control.safety import (
    OverrunMonitor,
    first_non_finite,
    govern,
    violations,
)

P = k.ManipulatorParams()
ROWS = k.limit_rows(P)
SPEED = k.motor_speed_rows(P)


def _arrays(lo: float, hi: float, n: int) -> st.SearchStrategy[np.ndarray]:
    elements = st.floats(lo, hi, allow_nan=False, allow_subnormal=False)
    return st.lists(elements, min_size=n, max_size=n).map(np.array)


# Hypothesis draws rates as small as 1e-308 too: np.where evaluates both of its branches,
# so dividing by them overflows in the branch that is thrown away.
@pytest.mark.filterwarnings("ignore:overflow encountered in divide:RuntimeWarning")
@settings(max_examples=300, deadline=None)
@given(
    phi=st.floats(-3.3, 3.3, allow_subnormal=False),
    d=st.floats(-10.0, 210.0, allow_subnormal=False),
    u=_arrays(-1.0, 1.0, 4),  # times θ_max · scale
    v=_arrays(-4.0, 4.0, 6),  # N(0, 1) within 4σ
    speed=st.floats(0.0, 1.0, allow_subnormal=False),
    dt=st.floats(0.0005, 0.02),
    scale=st.floats(0.5, 1.1),
)
def test_governed_step_never_leaves_a_limit(
    phi: float, d: float, u: np.ndarray, v: np.ndarray, speed: float, dt: float, scale: float
) -> None:
    th = np.array(P.theta_max_rad) * scale
    chi = np.array([phi, d, *(u[:2] * th[0]), *(u[2:] * th[1])])
    # Up to 100x normal speeds in every coordinate.
    chi_dot = v * np.array([10, 2000, 50, 50, 50, 50]) * speed
    g = govern(chi, chi_dot, dt, ROWS, SPEED)
    nxt = chi + g.chi_dot * dt
    before = ROWS.residual(chi)
    after = ROWS.residual(nxt)
    # A satisfied row stays satisfied; a violated one does not get worse.
    assert np.all(after <= np.maximum(before, 0.0) + 1e-9)
    assert np.all(SPEED.residual(g.chi_dot) <= 1e-9)
    assert 0.0 <= g.alpha <= 1.0
    assert violations(chi, nxt, ROWS) == {"phi": 0, "d": 0, "bend": 0, "stroke": 0}


def test_governor_names_the_limiting_row() -> None:
    chi = np.array([0.0, 199.9, 0.0, 0.0, 0.0, 0.0])
    g = govern(chi, np.array([0.0, 10.0, 0, 0, 0, 0]), 0.02, ROWS, SPEED)
    assert g.limiting == "d" and g.alpha == pytest.approx(0.5, rel=1e-6)
    g = govern(chi, np.array([5.0, 0.0, 0, 0, 0, 0]), 0.002, ROWS, SPEED)
    assert g.limiting == "speed_rotation" and g.alpha == pytest.approx(0.2, rel=1e-6)


def test_governor_passes_a_free_step_unchanged() -> None:
    chi = np.array([0.1, 50.0, 0.2, 0.1, -0.1, 0.3])
    v = np.array([0.1, 5.0, 0.1, 0.1, 0.1, 0.1])
    g = govern(chi, v, 0.002, ROWS, SPEED)
    assert g.alpha == 1.0 and g.limiting is None and np.array_equal(g.chi_dot, v)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_governor_zeroes_non_finite(bad: float) -> None:
    g = govern(np.zeros(6), np.array([0, bad, 0, 0, 0, 0]), 0.002, ROWS, SPEED)
    assert g.alpha == 0.0 and np.all(g.chi_dot == 0) and g.limiting == "non-finite input"


def test_violations_counts_by_kind() -> None:
    chi = np.array([0.0, 50.0, 0.0, 0.0, 0.0, 0.0])
    out = violations(chi, np.array([4.0, 250.0, 2.0, 0.0, 0.0, 0.0]), ROWS)
    assert out["phi"] == 1 and out["d"] == 1 and out["bend"] > 0 and out["stroke"] > 0


def test_first_non_finite() -> None:
    assert first_non_finite(a=np.zeros(3), b=None, c=1.0) is None
    assert first_non_finite(a=np.zeros(3), b=np.array([1.0, math.nan])) == "b"


def test_safety_params_validate() -> None:
    with pytest.raises(ValueError, match="stale_hold_s"):
        dataclasses.replace(build.default_parameters().safety, stale_hold_s=1.0, stale_fault_s=0.5)
    with pytest.raises(ValueError, match="stale_action"):
        dataclasses.replace(build.default_parameters().safety, stale_action="ignore")


def test_overrun_monitor_window() -> None:
    m = OverrunMonitor(window=10, fault_count=3)
    assert not any(m.record(i % 5 == 0) for i in range(10))  # 2 in any window of 10
    assert not m.record(True)
    assert m.record(True)
    assert m.total == 4
