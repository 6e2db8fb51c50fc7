"""The compiled fast tests of the safety layer agree with the NumPy row tests."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import kinematics
from service.control.compiled import rows_hold, step_keeps_rows

PARAMS = kinematics.ManipulatorParams()
POS = kinematics.limit_rows(PARAMS)
VEL = kinematics.motor_speed_rows(PARAMS)


def _numpy_keeps(chi: np.ndarray, chi_dot: np.ndarray, dt: float) -> bool:
    y1 = POS.A @ chi + (POS.A @ chi_dot) * dt
    v = VEL.A @ chi_dot
    return bool(
        (y1 <= POS.upper).all()
        and (y1 >= POS.lower).all()
        and (v <= VEL.upper).all()
        and (v >= VEL.lower).all()
    )


def _arrays(lo: float, hi: float, n: int) -> st.SearchStrategy[np.ndarray]:
    elements = st.floats(lo, hi, allow_nan=False, allow_subnormal=False)
    return st.lists(elements, min_size=n, max_size=n).map(np.array)


@settings(max_examples=300, deadline=None)
@given(
    phi=st.floats(-3.5, 3.5, allow_subnormal=False),
    d=st.floats(-5.0, 110.0, allow_subnormal=False),
    u=_arrays(-1.0, 1.0, 4),  # times bend
    v=_arrays(-4.0, 4.0, 6),  # N(0, 1) within 4σ, times speed
    bend=st.sampled_from([0.2, 1.0, 1.6]),
    speed=st.sampled_from([0.1, 3.0, 50.0]),
)
def test_fast_tests_agree_with_numpy(
    phi: float, d: float, u: np.ndarray, v: np.ndarray, bend: float, speed: float
) -> None:
    chi = np.array([phi, d, *(u * bend)])
    chi_dot = v * speed
    dt = 0.002
    fast = step_keeps_rows(
        POS.A, POS.lower, POS.upper, VEL.A, VEL.lower, VEL.upper, chi, chi_dot, dt
    )
    assert fast == _numpy_keeps(chi, chi_dot, dt)
    y = POS.A @ chi
    tol = 1e-9
    want = bool((y <= POS.upper + tol).all() and (y >= POS.lower - tol).all())
    assert rows_hold(POS.A, POS.lower, POS.upper, chi, tol) == want
