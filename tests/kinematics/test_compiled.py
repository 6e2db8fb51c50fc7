"""The compiled single-configuration kinematics equals the plain-float reference, bit for bit."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from kinematics import ManipulatorParams, compiled, scalar

P = ManipulatorParams()
ARGS = (P.L1_mm, P.Ln_mm, P.L2_mm, P.Lg_mm)
bend = st.floats(-1.3, 1.3)


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-3.2, 3.2),
    st.floats(0.0, 120.0),
    bend,
    bend,
    bend,
    bend,
    st.sampled_from([1.0, 1e-3, 1e-9, 0.0]),
)
def test_compiled_equals_reference(
    phi: float, d: float, a: float, b: float, c: float, e: float, shrink: float
) -> None:
    # Large bends (closed forms) and tiny ones down to straight (the series branch).
    chi = np.array([phi, d, a * shrink, b * shrink, c, e * shrink])
    p_ref, J_ref = scalar.tip_and_jacobian(*ARGS, chi)
    p, J = compiled.tip_and_jacobian(*ARGS, chi)
    assert J is not None and J_ref is not None
    np.testing.assert_array_equal(p, p_ref)
    np.testing.assert_array_equal(J, J_ref)
    p_only, none = compiled.tip_and_jacobian(*ARGS, chi, jacobian=False)
    assert none is None
    np.testing.assert_array_equal(p_only, p_ref)
