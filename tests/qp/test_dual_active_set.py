"""The compiled dual active-set solver against DAQP and the KKT conditions, cold and warm."""

from __future__ import annotations

import daqp
import numpy as np
import pytest
from scipy.optimize import nnls
from test_qp_backends import _random_problem, _reference

from qp import Status, make_solver
from qp.dual_active_set import INFEASIBLE, NOT_POSITIVE_DEFINITE, OK, solve_dual

COLD = np.zeros(0, dtype=np.int64)


def _random_qp(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    m_g = int(rng.integers(0, 20))
    J = rng.normal(size=(3, 6))
    # As ill-conditioned as the step's P: a rank-3 task term plus a weak regulariser.
    P = J.T @ J * rng.uniform(1, 100) + np.diag(10 ** rng.uniform(-5, 0, 6))
    q = rng.normal(size=6) * rng.uniform(0.1, 100)
    A = np.vstack([np.eye(6), rng.normal(size=(m_g, 6))])
    lo = -rng.uniform(0, 2, size=6 + m_g)
    up = rng.uniform(0, 2, size=6 + m_g)
    lo[rng.random(6 + m_g) < 0.2] = -np.inf
    return P, q, A, lo, up


def _daqp(
    P: np.ndarray, q: np.ndarray, A: np.ndarray, lo: np.ndarray, up: np.ndarray
) -> np.ndarray:
    lo_f = np.where(np.isfinite(lo), lo, -1e30)
    x, _, flag, _ = daqp.solve(
        P, q, np.ascontiguousarray(A[6:]), up.copy(), lo_f, np.zeros(len(up), dtype=np.int32),
        primal_tol=1e-12,
    )  # fmt: skip
    assert flag >= 1
    return np.asarray(x)


def test_cold_and_warm_solves_agree_with_daqp_on_ill_conditioned_problems() -> None:
    rng = np.random.default_rng(0)
    active = 0
    for _ in range(600):
        P, q, A, lo, up = _random_qp(rng)
        x, status, _, ws = solve_dual(P, q, A, lo, up, COLD, 200, 1e-11)
        assert status == OK
        ref = _daqp(P, q, A, lo, up)
        np.testing.assert_allclose(x, ref, rtol=0, atol=1e-8 * max(1.0, np.abs(ref).max()))
        active += len(ws)
        # Every row of the working set holds with equality, on its side.
        for code in ws:
            r = abs(code) - 1
            side = up[r] if code > 0 else lo[r]
            assert A[r] @ x == pytest.approx(side, abs=1e-8 * max(1.0, abs(side)))
        # Warm from its own answer: the same point.
        xw, sw, _, _ = solve_dual(P, q, A, lo, up, ws, 200, 1e-11)
        assert sw == OK
        np.testing.assert_allclose(xw, x, rtol=0, atol=1e-8 * max(1.0, np.abs(x).max()))
    assert active > 1000  # the draws do make rows active (most problems bind several)


def test_a_warm_start_from_any_set_still_finds_the_solution() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        P, q, A, lo, up = _random_qp(rng)
        m = A.shape[0]
        # Garbage codes: out of range, zero, infinite sides, duplicates, wrong sides.
        warm = rng.integers(-m - 3, m + 4, size=int(rng.integers(0, 12))).astype(np.int64)
        x, status, _, _ = solve_dual(P, q, A, lo, up, warm, 200, 1e-11)
        assert status == OK
        ref = _daqp(P, q, A, lo, up)
        np.testing.assert_allclose(x, ref, rtol=0, atol=1e-8 * max(1.0, np.abs(ref).max()))


def test_degenerate_rows_equalities_and_infeasibility() -> None:
    P = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    q = -np.array([10.0, 10, 10, 10, 10, 10])
    box = np.eye(6)
    # The same row three times (one scaled) and an equality row x0 + x1 = 1.
    A = np.vstack([box, box[0], 2 * box[0], [1.0, 1, 0, 0, 0, 0]])
    lo = np.concatenate([-np.ones(6) * 5, [-np.inf, -np.inf, 1.0]])
    up = np.concatenate([np.ones(6) * 5, [1.0, 2.0, 1.0]])
    x, status, _, _ = solve_dual(P, q, A, lo, up, COLD, 200, 1e-11)
    assert status == OK
    np.testing.assert_allclose(x, _daqp(P, q, A, lo, up), atol=1e-10)
    assert x[0] + x[1] == pytest.approx(1.0, abs=1e-12) and x[0] <= 1.0 + 1e-12
    # x0 ≤ −1 and x0 ≥ 1 cannot both hold.
    A2 = np.vstack([box, box[0], box[0]])
    lo2 = np.concatenate([-np.ones(6) * 5, [-np.inf, 1.0]])
    up2 = np.concatenate([np.ones(6) * 5, [-1.0, np.inf]])
    _, status2, _, _ = solve_dual(P, q, A2, lo2, up2, COLD, 200, 1e-11)
    assert status2 == INFEASIBLE
    _, status3, _, _ = solve_dual(-P, q, A, lo, up, COLD, 200, 1e-11)
    assert status3 == NOT_POSITIVE_DEFINITE


def test_the_dual_backend_follows_a_sequence_of_step_problems_warm() -> None:
    # The loop's case: one persistent solver over changing problems (the warm set from the
    # previous cycle, limits alternating), exact against the certified reference.
    solver = make_solver("dual")
    limited = 0
    for seed in range(80):
        p = _random_problem(seed, accel=seed % 3 == 0)
        res = solver.solve(p)
        assert res.status in (Status.OK, Status.LIMITED), res
        np.testing.assert_allclose(res.chi_dot, _reference(p), atol=1e-8)
        limited += res.status is Status.LIMITED
    assert limited > 10


# A step QP of a forbidden box over all 21 body points (a Hypothesis example of
# test_qp_fixtures, χ = (−1, 40, 0.329, 0.180, 0, 0), dt = 1 ms, acceleration box on): the
# coordinate box, then the general rows. With segment 2 straight, the fixture rows of the
# segment-1 points (rows 37–39 of A) act only on χ̇₀, χ̇₂, χ̇₃; 37 and 39 are nearly
# antiparallel, and at the optimum rows 0, 37, 38 and 39 are tight together: four rows in a
# 3-D subspace, a degenerate vertex. DAQP refuses it (exitflag −1, also widened), and its
# fallback (OSQP, then refine_active_set) stops at a feasible point 0.01 rad/s off in χ̇₄.
_DEG_P = np.array(
    [
        [
            1492.5008626991666,
            0.0,
            1908.1005555821525,
            -3492.7546387858374,
            463.03823493186496,
            -847.5858037261844,
        ],
        [
            0.0,
            1.00000011,
            -29.546268752217454,
            -16.141200184930177,
            -8.035859610634992,
            -4.390010113325049,
        ],
        [
            1908.1005555821525,
            -29.546268752217454,
            10874.068497855775,
            142.4739756583358,
            2604.643381028468,
            15.911812680499452,
        ],
        [
            -3492.7546387858374,
            -16.141200184930177,
            142.4739756583358,
            10691.10552238972,
            15.911812680499423,
            2584.2096661719097,
        ],
        [
            463.03823493186496,
            -8.035859610634992,
            2604.643381028468,
            15.911812680499423,
            625.0111,
            9.947598300641403e-14,
        ],
        [
            -847.5858037261844,
            -4.390010113325049,
            15.911812680499452,
            2584.2096661719097,
            9.947598300641403e-14,
            625.0110999999999,
        ],
    ]
)
_DEG_Q = np.array(
    [
        -38.5459794803786,
        -3.0,
        33.22393708290042,
        135.2476918211882,
        10.707869420397842,
        34.26572271958559,
    ]
)
# Rows 6–48 of A (rows 0–5 are the identity).
_DEG_G = np.array(
    [
        [0.0, 0.0, 1.0, 0.4142135623730951, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.9999999999999999, 0.0, 0.0],
        [0.0, 0.0, 0.41421356237309515, 1.0, 0.0, 0.0],
        [0.0, 0.0, 0.41421356237309503, -1.0, 0.0, 0.0],
        [0.0, 0.0, 0.9999999999999999, -1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, -0.4142135623730952, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0, 0.4142135623730951],
        [0.0, 0.0, 0.0, 0.0, 1.0, 0.9999999999999999],
        [0.0, 0.0, 0.0, 0.0, 0.41421356237309515, 1.0],
        [0.0, 0.0, 0.0, 0.0, 0.41421356237309503, -1.0],
        [0.0, 0.0, 0.0, 0.0, 0.9999999999999999, -1.0],
        [0.0, 0.0, 0.0, 0.0, 1.0, -0.4142135623730952],
        [0.0, 0.0, 1.0, -0.5095254494944287, 1.0, -0.5095254494944287],
        [0.0, 0.0, 1.0, -0.809784033195007, 1.0, -0.809784033195007],
        [0.0, 0.0, 0.8097840331950072, -1.0, 0.8097840331950072, -1.0],
        [0.0, 0.0, 0.5095254494944289, -1.0, 0.5095254494944289, -1.0],
        [0.0, 0.0, 0.5095254494944287, 1.0, 0.5095254494944287, 1.0],
        [0.0, 0.0, 0.8097840331950068, 1.0, 0.8097840331950068, 1.0],
        [0.0, 0.0, 1.0, 0.809784033195007, 1.0, 0.809784033195007],
        [0.0, 0.0, 1.0, 0.5095254494944289, 1.0, 0.5095254494944289],
        [0.0, 0.0, 1.0, -0.9999999999999999, 1.0, -0.9999999999999999],
        [0.0, 0.0, 0.9999999999999999, 1.0, 0.9999999999999999, 1.0],
        [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, -0.017136518531681234, -0.009361722741111715, 0.0, 0.0],
        [0.0, 1.0, -0.13700179549433342, -0.07484442199162414, 0.0, 0.0],
        [0.0, 1.0, -0.4618731445312646, -0.2523224488494108, 0.0, 0.0],
        [0.0, 1.0, -1.093126477445047, -0.5971777163424014, 0.0, 0.0],
        [0.0, 1.0, -2.130789318255691, -1.1640555098956369, 0.0, 0.0],
        [0.0, 1.0, -3.673098263042827, -2.006622726541199, 0.0, 0.0],
        [0.0, 1.0, -5.816062347218684, -3.177329341372287, 0.0, 0.0],
        [0.0, 1.0, -8.653033764566473, -4.7271738902850515, 0.0, 0.0],
        [-1.1782273595832988, 0.0, 36.36037498935113, 23.443984511677222, 0.0, 0.0],
        [-1.3077728283597958, 0.0, 40.26751361771028, 25.97210747246996, 0.0, 0.0],
        [1.437318297136292, 0.0, -44.174652246069435, -28.5002304332627, 0.0, 0.0],
        [0.0, -1.0, 15.081721453074467, 8.23918198094509, 0.0, 0.0],
        [0.0, -1.0, 16.688893375201467, 9.117184003610102, 0.0, 0.0],
        [0.0, -1.0, 18.29606529732846, 9.99518602627511, 0.0, 0.0],
        [0.0, -1.0, 19.903237219455463, 10.87318804894012, 0.2008964902658748, 0.10975025283312623],
        [0.0, -1.0, 21.51040914158246, 11.75119007160513, 0.8035859610634992, 0.4390010113325049],
        [0.0, -1.0, 23.11758106370946, 12.629192094270142, 1.8080684123928732, 0.987752275498136],
        [0.0, -1.0, 24.724752985836457, 13.507194116935151, 3.214343844253997, 1.7560040453300196],
        [0.0, -1.0, 27.13551086902695, 14.824197150932665, 5.625101727444495, 3.0730070793275344],
        [0.0, -1.0, 29.546268752217454, 16.141200184930177, 8.035859610634992, 4.390010113325049],
    ]
)
_DEG_LO = np.array(
    [
        -0.02,
        -0.4,
        -0.02,
        -0.02,
        -0.02,
        -0.02,
        -41.4222231391293,
        -53.752702636713124,
        -39.67296075697729,
        -32.48157767791423,
        -46.56131955765008,
        -38.443454735561005,
        -33.35096972316735,
        -43.5751418830038,
        -33.35096972316737,
        -33.35096972316736,
        -43.57514188300381,
        -33.35096972316736,
        -46.31741129715693,
        -51.32789731691772,
        -49.39196275843437,
        -41.32557676123821,
        -48.51695984030125,
        -56.58334583749739,
        -57.151364510931735,
        -49.98160399300316,
        -2.095131203515696,
        -2.095131203515696,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
    ]
)
_DEG_UP = np.array(
    [
        0.02,
        0.4,
        0.02,
        0.02,
        0.02,
        0.02,
        25.27971630720542,
        33.397581129294494,
        27.02897868935745,
        34.220361768420496,
        40.58896420835753,
        28.258484710773725,
        33.35096972316736,
        43.57514188300381,
        33.35096972316736,
        33.35096972316736,
        43.5751418830038,
        33.35096972316737,
        36.81786556464756,
        43.98762608257613,
        45.92356064105951,
        41.809700100566296,
        34.61831702150323,
        38.73217756199646,
        38.16415888856214,
        33.153672868801344,
        2.095131203515696,
        2.095131203515696,
        1628.864315149599,
        1428.9375492908928,
        1229.4499952114106,
        1030.839899802127,
        833.5435822972474,
        637.9944757404835,
        444.62217479189746,
        253.85149196714934,
        66.10152438246274,
        0.0,
        0.0,
        0.0,
        66.10152438246303,
        159.15228657369425,
        252.20304876492605,
        345.2538109561573,
        438.3045731473885,
        531.3553353386203,
        624.4060975298515,
        763.9822408166987,
        903.5583841035458,
    ]
)
# The point DAQP's fallback returned (feasible, not optimal: ∂f/∂χ̇₄ = 6.25 with no row
# acting on χ̇₄ active).
_DEG_FALLBACK = np.array(
    [0.02, 0.4, -0.0035956915395574853, 0.006581869214218077, -0.001985015165078949, -0.02]
)


def _assert_kkt(
    P: np.ndarray, q: np.ndarray, A: np.ndarray, lo: np.ndarray, up: np.ndarray, x: np.ndarray
) -> np.ndarray:
    """x is the minimiser: every row met (1e-10 of its terms), and P x + q + Σ λᵢ sᵢ aᵢ = 0
    with λ ≥ 0 over the rows at their bounds (sᵢ = +1 upper, −1 lower) — a KKT point of
    a strictly convex QP. Returns the signed normals of those rows."""
    ax = A @ x
    scale = 1.0 + np.abs(A * x).sum(axis=1)
    assert (ax - up <= 1e-10 * scale).all() and (lo - ax <= 1e-10 * scale).all()
    g = P @ x + q
    at_up = np.flatnonzero(np.isfinite(up) & (up - ax <= 1e-9 * scale))
    at_lo = np.flatnonzero(np.isfinite(lo) & (ax - lo <= 1e-9 * scale))
    N = np.vstack([A[at_up], -A[at_lo]])
    lam, resid = nnls(N.T, -g)
    assert (lam >= 0).all()
    assert resid <= 1e-9 * np.abs(g).max(), resid / np.abs(g).max()
    return N


def test_a_degenerate_vertex_of_fixture_rows_is_solved_to_its_kkt_point() -> None:
    P, q = _DEG_P, _DEG_Q
    A = np.vstack([np.eye(6), _DEG_G])
    lo, up = _DEG_LO, _DEG_UP
    assert np.linalg.eigvalsh(P).min() > 1e-3  # positive definite: the minimiser is unique
    x, status, _, ws = solve_dual(P, q, A, lo, up, COLD, 200, 1e-11)
    assert status == OK
    N = _assert_kkt(P, q, A, lo, up, x)
    # χ̇₄ is the coordinate minimiser given the others (no row at its bound acts on it).
    g = P @ x + q
    assert (N[:, 4] == 0).all() and abs(g[4]) <= 1e-9 * np.abs(q).max()
    # The objective is below the fallback's by ½ P₄₄ Δχ̇₄² ≈ 0.031 (both feasible).
    f = 0.5 * x @ P @ x + q @ x
    fb = _DEG_FALLBACK
    assert (A @ fb - up <= 1e-12).all() and (lo - A @ fb <= 1e-12).all()
    assert f < 0.5 * fb @ P @ fb + q @ fb - 0.03
    np.testing.assert_allclose(x[4], -0.011989427986, atol=1e-9)
    # Warm from its own working set: the same point.
    xw, sw, _, _ = solve_dual(P, q, A, lo, up, ws, 200, 1e-11)
    assert sw == OK
    np.testing.assert_allclose(xw, x, rtol=0, atol=1e-9)


# Another fixture step QP (Hypothesis, a forbidden box over the body, segment 1 at 0.42 rad,
# the acceleration box relaxed to brake). On the way the dual adds a row whose normal lies
# within ~1e-6 of the working set's span: the step along dz = −(I − Π)m_p is then long
# (viol / ‖dz‖²) and its round-off part in the span moved the other rows of W off their
# sides by ~1e-7 of their terms, inward. The answer was a point 2.8e-6 off the minimiser in
# χ̇₂ at a cost 0.018 higher (λ ≈ 6e3 on those rows): feasible, so nothing refused it.
# DAQP refuses this problem too (exitflag −1); _DRIFT_REF is its fallback's answer,
# refined by the primal active set (a KKT point).
_DRIFT_P = np.array(
    [
        [
            1848.4206251670955,
            0.0,
            1599.1309321238716,
            -3463.154500717032,
            349.9373995634078,
            -625.9225287596769,
        ],
        [
            0.0,
            1.00000011,
            -32.57534018503539,
            -19.75513283859197,
            -9.238973375812767,
            -18.842828595128235,
        ],
        [
            1599.1309321238716,
            -32.57534018503539,
            7952.169338992613,
            319.51628101169126,
            1754.6101865026674,
            -143.43879506245867,
        ],
        [
            -3463.154500717032,
            -19.75513283859197,
            319.51628101169126,
            8175.217738511229,
            85.26392402749583,
            1440.2913896200698,
        ],
        [
            349.9373995634078,
            -9.238973375812767,
            1754.6101865026674,
            85.26392402749583,
            392.12205040908316,
            10.506899643079095,
        ],
        [
            -625.9225287596769,
            -18.842828595128235,
            -143.43879506245867,
            1440.2913896200698,
            10.506899643079095,
            575.4689049975797,
        ],
    ]
)
_DRIFT_Q = np.array(
    [
        1169.0779726749101,
        50.39946198460041,
        -6315.270042724507,
        -5944.16983100175,
        -1432.2796505784206,
        -1122.8490622053466,
    ]
)
# Rows 6–48 of A (rows 0–5 are the identity).
_DRIFT_G = np.array(
    [
        [0.0, 0.0, 1.0, 0.4142135623730951, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.9999999999999999, 0.0, 0.0],
        [0.0, 0.0, 0.41421356237309515, 1.0, 0.0, 0.0],
        [-0.0, -0.0, 0.41421356237309503, -1.0, -0.0, -0.0],
        [-0.0, -0.0, 0.9999999999999999, -1.0, -0.0, -0.0],
        [-0.0, -0.0, 1.0, -0.4142135623730952, -0.0, -0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0, 0.4142135623730951],
        [0.0, 0.0, 0.0, 0.0, 1.0, 0.9999999999999999],
        [0.0, 0.0, 0.0, 0.0, 0.41421356237309515, 1.0],
        [-0.0, -0.0, -0.0, -0.0, 0.41421356237309503, -1.0],
        [-0.0, -0.0, -0.0, -0.0, 0.9999999999999999, -1.0],
        [-0.0, -0.0, -0.0, -0.0, 1.0, -0.4142135623730952],
        [-0.0, -0.0, 1.0, -0.5095254494944287, 1.0, -0.5095254494944287],
        [-0.0, -0.0, 1.0, -0.809784033195007, 1.0, -0.809784033195007],
        [-0.0, -0.0, 0.8097840331950072, -1.0, 0.8097840331950072, -1.0],
        [-0.0, -0.0, 0.5095254494944289, -1.0, 0.5095254494944289, -1.0],
        [0.0, 0.0, 0.5095254494944287, 1.0, 0.5095254494944287, 1.0],
        [0.0, 0.0, 0.8097840331950068, 1.0, 0.8097840331950068, 1.0],
        [0.0, 0.0, 1.0, 0.809784033195007, 1.0, 0.809784033195007],
        [0.0, 0.0, 1.0, 0.5095254494944289, 1.0, 0.5095254494944289],
        [-0.0, -0.0, 1.0, -0.9999999999999999, 1.0, -0.9999999999999999],
        [0.0, 0.0, 0.9999999999999999, 1.0, 0.9999999999999999, 1.0],
        [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.02194003664269082, -0.003628417482899286, 0.0, 0.0],
        [0.0, -1.0, 0.17537025054431565, -0.02900252599475068, 0.0, 0.0],
        [0.0, -1.0, 0.5910312930974833, -0.0977440608573418, 0.0, 0.0],
        [0.0, -1.0, 1.3981679678136443, -0.23122737582732686, 0.0, 0.0],
        [0.0, -1.0, 2.7237893038384953, -0.4504570749235346, 0.0, 0.0],
        [0.0, -1.0, 4.69193819237429, -0.7759472257565843, 0.0, 0.0],
        [0.0, -1.0, 7.422973717040584, -1.2276026721671278, 0.0, 0.0],
        [0.0, -1.0, 11.032869260947145, -1.8246029559982113, 0.0, 0.0],
        [0.0, -1.0, 13.076244064293505, -2.1625338802406655, 0.0, 0.0],
        [0.0, -1.0, 15.119618867639865, -2.5004648044831197, 0.0, 0.0],
        [0.0, -1.0, 17.162993670986225, -2.8383957287255743, 0.0, 0.0],
        [0.0, -1.0, 19.206368474332585, -3.1763266529680285, 0.0, 0.0],
        [0.0, -1.0, 21.249743277678945, -3.5142575772104827, 0.0, 0.0],
        [0.0, -1.0, 23.293118081025305, -3.852188501452937, 0.0, 0.0],
        [
            0.0,
            -1.0,
            25.350312751420965,
            -3.405198059717888,
            0.26016370386822973,
            0.08036826366752489,
        ],
        [
            0.0,
            -1.0,
            27.291326684710498,
            -1.4469994420636403,
            1.0405383638094174,
            0.7878958882973344,
        ],
        [0.0, -1.0, 28.912938542041054, 1.8173868011703802, 2.296803364412864, 2.70298793890242],
        [0.0, -1.0, 30.04536791787587, 6.046184172914632, 3.9272508804310475, 6.147226160480521],
        [0.0, -1.0, 31.310354051455626, 12.900658505753302, 6.583112128121907, 12.495027377804377],
        [0.0, -1.0, 32.57534018503539, 19.75513283859197, 9.238973375812767, 18.842828595128235],
    ]
)
_DRIFT_LO = np.array(
    [
        0.0,
        -1.1831058752325203,
        -0.04616784852142949,
        -0.12258629514464645,
        -0.04,
        -0.04,
        -41.20105207754362,
        -50.608808116034226,
        -35.44799354874841,
        -38.23541254278743,
        -53.396227110073255,
        -42.355638828890974,
        -45.58567849582978,
        -71.01551324052748,
        -59.92280628086914,
        -8.007426858766726,
        -19.10013381842508,
        -24.081624243449873,
        -38.96172274749791,
        -37.676300107228414,
        -31.118787717269495,
        -22.053084656158727,
        -71.18104508422209,
        -80.24674814533286,
        -77.45933804531028,
        -63.993668867351424,
        -2.095131203515696,
        -2.095131203515696,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
        -np.inf,
    ]
)
_DRIFT_UP = np.array(
    [
        0.17010370556190266,
        0.4168941247674798,
        0.033832151478570514,
        0.0,
        0.04,
        0.04,
        25.500887368791094,
        36.541475649973385,
        31.253945897586327,
        28.466526903547297,
        33.754056655934356,
        24.34630061744376,
        21.116260950504934,
        16.13477052548014,
        6.779133165465593,
        58.69451258756799,
        68.05014994758254,
        42.620315202884875,
        44.17355411430659,
        57.63922329226544,
        64.19673568222439,
        61.08219220564578,
        11.954231777582388,
        15.068775254160991,
        17.856185354183587,
        19.141607994453082,
        2.095131203515696,
        2.095131203515696,
        0.0,
        0.0,
        97.94841382881316,
        296.1461921998179,
        492.6416040838697,
        686.874746857387,
        878.2921641053704,
        1066.348422664325,
        1250.5076668033782,
        1341.5250763544962,
        1432.5424859056145,
        1523.5598954567322,
        1614.57730500785,
        1705.5947145589685,
        1796.6121241100861,
        1886.747172056981,
        1968.8681778785453,
        2034.3771915730915,
        2076.415514580236,
        2119.3202914844474,
        2162.2250683886587,
    ]
)
_DRIFT_REF = np.array(
    [
        2.8609027806599826e-17,
        -7.062728669637322e-17,
        2.095109044845478e-15,
        -2.8553993498031675e-18,
        0.039999999999999994,
        0.04,
    ]
)


def test_rows_nearly_in_the_working_sets_span_do_not_move_it_off_its_sides() -> None:
    P, q = _DRIFT_P, _DRIFT_Q
    A = np.vstack([np.eye(6), _DRIFT_G])
    lo, up = _DRIFT_LO, _DRIFT_UP
    _assert_kkt(P, q, A, lo, up, _DRIFT_REF)  # the reference is the minimiser
    x, status, _, ws = solve_dual(P, q, A, lo, up, COLD, 200, 1e-11)
    assert status == OK
    _assert_kkt(P, q, A, lo, up, x)
    np.testing.assert_allclose(x, _DRIFT_REF, rtol=0, atol=1e-9)
    # Every row of the working set at its side.
    for code in ws:
        r = abs(code) - 1
        side = up[r] if code > 0 else lo[r]
        assert abs(A[r] @ x - side) <= 1e-11 * (1.0 + np.abs(A[r] * x).sum())
