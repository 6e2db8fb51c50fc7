"""contiq bench qp: every method on the same states, binned by the active rows they have."""

from __future__ import annotations

import numpy as np

import kinematics
import qp
from service.bench import (
    ACTIVE_CASES,
    CYCLE_S,
    _bare_pinv,
    _limits,
    _weights,
    bench_states,
    format_qp_bench,
    run_qp_bench,
)


def test_each_case_has_states_with_that_many_active_rows() -> None:
    params = kinematics.ManipulatorParams()
    states = bench_states(15, seed=1, params=params)
    solver = qp.make_solver(qp.DEFAULT_SOLVER)
    for k in ACTIVE_CASES:
        assert len(states[k]) == 15, k
        for st in states[k]:
            _, J = kinematics.tip_and_position_jacobian_chi(params, st.chi)
            pr = qp.build(
                J, st.xdot_ref_mm_s, st.chi, st.chi_dot_prev, CYCLE_S, _limits(params), _weights()
            )
            assert len(solver.solve(pr).active) == k


def test_the_bare_pinv_floor_is_the_damped_pseudoinverse() -> None:
    J = np.array([[1.0, 0, 0, 0, 0, 0], [0, 2.0, 0, 0, 0, 0], [0, 0, 0, 0.5, 0, 0]])
    x = _bare_pinv(J, np.array([1.0, 1.0, 1.0]))
    lam = 1e-4
    assert np.allclose(x[[0, 1, 3]], [1 / (1 + lam), 2 / (4 + lam), 0.5 / (0.25 + lam)])
    assert np.all(x[[2, 4, 5]] == 0.0)


def test_the_report_has_every_method_in_every_case() -> None:
    res = run_qp_bench(cycles=10, backends=("daqp",))
    assert set(res["cases"]) == {str(k) for k in ACTIVE_CASES}
    for case in res["cases"].values():
        assert case["n"] == 10
        names = {"bare_pinv", "qp+pinv", "pink_mink", "daqp", "fused_split", "fused", "fk+map"}
        assert set(case["methods"]) == names
        assert case["methods"]["bare_pinv"]["ratio_p50_to_bare_pinv"] == 1.0
    assert "6 active rows" in format_qp_bench(res)
