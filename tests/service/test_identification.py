"""Online identification of the tip response (service/control/identification.py) and the
estimator's fallback and smoothing around it, on a synthetic plant of known ω, ζ."""

import dataclasses
import math

import numpy as np
import pytest

from drivers.interfaces import TrackerSample
from service.config import build, load
from service.control.estimator import TipEstimator
from service.control.identification import ResponseState, lead_terms

SC = load.scenario_from_dict({"estimator": {"identify": True, "smooth_hz": 20.0}}, "test")
PARAMS = build.estimator_params(SC)
TAU_S = PARAMS.actuator_tau_s
NOMINAL = (2 * math.pi * PARAMS.plant_hz, PARAMS.plant_damping)


def _drive(
    est: TipEstimator,
    u_of_t,  # type: ignore[no-untyped-def]
    omega: float,
    zeta: float,
    t_end: float,
    noise_mm: float = 0.05,
    offset_mm: np.ndarray | None = None,
    seed: int = 0,
) -> None:
    """The estimator's model input u(t) every 2 ms; the "true" tip is u through the lag and
    the spring-mass (ω, ζ) plus an offset; frames at 60 Hz with white noise, no latency."""
    rng = np.random.default_rng(seed)
    off = np.array([0.5, -8.0, 3.0]) if offset_mm is None else offset_mm
    truth = ResponseState(u_of_t(0.0).tolist(), 0.0)
    dt = 0.002
    frame = 0
    for i in range(int(t_end / dt)):
        t = i * dt
        u = u_of_t(t)
        truth.advance(t, u.tolist(), TAU_S, omega, zeta)
        est.record_model(t, u)
        if t * 60.0 >= frame:
            y = np.array(truth.pos) + off + rng.normal(0.0, noise_mm, 3)
            est.add_sample(TrackerSample(frame, t, y, True))
            frame += 1


def _cube_like(t: float) -> np.ndarray:
    """Back-and-forth motion of two frequencies on two axes (accelerations up to
    ~300 mm/s², like the corners of a path), faded in over the first second so that it
    starts from rest as a run does. (Started at 63 mm/s instead, the plant rings by 3 mm
    before the first frame and the filter's first steps can lock onto a wrong, faster
    mode: measured 11-16 Hz for a 2.7-3 Hz plant, not trusted.)"""
    s = min(t, 1.0)
    fade = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
    return np.array(
        [
            20.0 * math.sin(2 * math.pi * 0.5 * t) * fade,
            5.0 * math.sin(2 * math.pi * 1.3 * t) * fade,
            200.0 + 3.0 * math.sin(2 * math.pi * 0.9 * t) * fade,
        ]
    )


@pytest.mark.parametrize(("f_hz", "zeta"), [(2.74, 0.15), (4.88, 0.08), (3.59, 0.05)])
def test_converges_from_the_nominal_model_to_the_plant(f_hz: float, zeta: float) -> None:
    est = TipEstimator(PARAMS)
    assert est.ident is not None and not est.trusted
    assert est.model_response() == NOMINAL  # the (nominal) fallback until trusted
    _drive(est, _cube_like, 2 * math.pi * f_hz, zeta, 20.0)
    rep = est.ident.report()
    assert rep["trusted"] is True
    # Lightly damped plants come out biased high (measured: 5.37 Hz for 4.88 Hz at ζ 0.08).
    assert rep["natural_frequency_hz"] == pytest.approx(f_hz, rel=0.12)
    assert rep["damping_ratio"] == pytest.approx(zeta, abs=0.03)
    assert abs(rep["delay_ms"]) < 3.0
    np.testing.assert_allclose(rep["static_offset_mm"], [0.5, -8.0, 3.0], atol=0.1)
    w, _ = est.model_response()
    assert w == pytest.approx(2 * math.pi * f_hz, rel=0.12)


def test_holds_the_dynamics_when_the_motion_does_not_excite_them() -> None:
    """A constant-speed line has no acceleration: after the start from rest (a few frames)
    the dynamics are held (neither updated nor given process noise) and the model is never
    trusted; the offsets still follow."""
    est = TipEstimator(PARAMS)
    assert est.ident is not None

    def line(t: float) -> np.ndarray:
        return np.array([10.0 * t, 0.0, 200.0])

    _drive(est, line, 2 * math.pi * 2.0, 0.3, 5.0)
    assert est.ident.excited <= 3 and est.ident.held > 250
    np.testing.assert_allclose(est.ident.offset_mm[1:], [-8.0, 3.0], atol=0.1)


def test_the_fallback_filter_and_a_jump_reopen_the_identification() -> None:
    est = TipEstimator(PARAMS)
    _drive(est, _cube_like, 2 * math.pi * 3.0, 0.15, 20.0)
    assert est.trusted
    assert est.ident is not None
    used = est.model_response()
    assert used[0] == pytest.approx(2 * math.pi * 3.0, rel=0.12)
    est.ident.reopen()
    assert not est.trusted and est.ident.excited_since_jump == 0
    # The model in use does not step back to the nominal one: it blends there (blend_s).
    assert est.model_response() == used
    u = _cube_like(20.0)
    for i in range(1, int(5 * PARAMS.blend_s / 0.002)):
        est.record_model(20.0 + i * 0.002, u)
    np.testing.assert_allclose(est.model_response(), NOMINAL, rtol=0.01)
    none = TipEstimator(dataclasses.replace(PARAMS, fallback="none"))
    assert none.model_response() == (0.0, 0.0)


def test_the_nominal_fallback_compares_with_the_nominal_response() -> None:
    """Until the identified model is trusted, the "nominal" fallback is the estimator
    without identification: the same reference for every frame (the nominal spring-mass
    response, to rounding), so the same correction; "none" compares with the lagged model
    (no spring-mass) and filters at ``fallback_cutoff_hz``."""
    ident = TipEstimator(PARAMS)
    plain = TipEstimator(dataclasses.replace(PARAMS, identification=None))
    none = TipEstimator(dataclasses.replace(PARAMS, fallback="none"))
    rng = np.random.default_rng(3)
    frame = 0
    # 0.48 s of 2 ms cycles, frames at 60 Hz, 30 ms old: fewer than id_min_excited (30)
    # frames, so the identification cannot be trusted yet.
    for i in range(240):
        t = i * 0.002
        u = _cube_like(t)
        for est in (ident, plain, none):
            est.record_model(t, u)
        if t * 60.0 >= frame + 2 and t > 0.03:
            y = _cube_like(t - 0.03) + np.array([0.2, -1.0, 0.4]) + rng.normal(0, 0.05, 3)
            for est in (ident, plain, none):
                assert est.add_sample(TrackerSample(frame, t - 0.03, y, True)) == "used"
            frame += 1
            assert ident.ident is not None and not ident.trusted
            np.testing.assert_allclose(ident.correction_mm, plain.correction_mm, rtol=0, atol=1e-6)
    assert frame > 20
    # The lagged model lags the spring-mass response differently: another correction.
    assert float(np.linalg.norm(none.correction_mm - plain.correction_mm)) > 1e-3


def test_a_trusted_switch_moves_the_reference_without_a_jump_of_the_estimate() -> None:
    """When the identification becomes trusted, the correction takes the difference
    between the nominal and the identified reference at once: p_model + c, what the frame
    is compared with, does not jump."""
    est = TipEstimator(PARAMS)
    rng = np.random.default_rng(0)
    truth = ResponseState(_cube_like(0.0).tolist(), 0.0)
    frame, switched = 0, False
    for i in range(10000):
        t = i * 0.002
        u = _cube_like(t)
        truth.advance(t, u.tolist(), TAU_S, 2 * math.pi * 3.0, 0.15)
        est.record_model(t, u)
        if t * 60.0 >= frame:
            before = est.trusted
            ref = est._reference_at(t)
            c0 = est.correction_mm.copy()
            y = np.array(truth.pos) + rng.normal(0.0, 0.05, 3)
            est.add_sample(TrackerSample(frame, t, y, True))
            frame += 1
            if est.trusted and not before:
                switched = True
                ref_new = est._reference_at(t)
                assert ref is not None and ref_new is not None
                # What the estimate compares with (ref + c) moved by the filter's step only.
                step = (ref_new + est.correction_mm) - (ref + c0)
                innovation = y - ref - c0
                assert float(np.linalg.norm(step)) <= float(np.linalg.norm(innovation)) + 1e-9
                break
    assert switched


def test_the_correction_reaches_the_estimate_as_a_smooth_curve() -> None:
    """A step of the model error (a frame after a re-sync) is not a step of the estimate:
    through the smoothing filter (20 Hz) the estimate starts at zero speed (the first 2 ms
    cycle moves it by under 5 % of the step), moves by at most 10 % per cycle and has
    arrived within 1 % after 0.4 s."""
    p = dataclasses.replace(PARAMS, identification=None)
    est = TipEstimator(p)
    u = np.array([0.0, 0.0, 200.0])
    est.record_model(0.0, u)
    est.add_sample(TrackerSample(0, 0.0, u.copy(), True))
    est.record_model(0.002, u)
    est.correction_mm = np.array([0.0, -5.0, 0.0])  # the error jumped by 5 mm
    prev = est.estimate(u)
    steps = []
    for i in range(2, 200):
        est.record_model(i * 0.002, u)
        now = est.estimate(u)
        steps.append(float(np.linalg.norm(now - prev)))
        prev = now
    assert steps[0] < 0.05 * 5.0
    assert max(steps) < 0.1 * 5.0
    assert est.estimate(u)[1] == pytest.approx(-5.0, abs=0.05)


def test_lead_terms_match_the_builder() -> None:
    assert lead_terms(2 * math.pi * 3.5, 0.15, 0.015) == build.lead_terms(3.5, 0.15, 0.015)
    assert lead_terms(0.0, 0.15, 0.015) == (0.015, 0.0)


def test_bad_identification_fields_are_named() -> None:
    from service.config.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=r"estimator\.identify"):
        load.scenario_from_dict({"estimator": {"identify": True, "plant_hz": 0.0}}, "x")
    with pytest.raises(ScenarioError, match="id_noise_mm"):
        load.scenario_from_dict({"estimator": {"id_noise_mm": -1.0}}, "x")


def test_an_estimate_pressed_against_its_bound_is_not_trusted() -> None:
    """The clip puts ω at its bound and the next update nudges it just inside: such a value
    is the bound's, not the plant's. On the simulator's unloaded arm a 0.502 Hz estimate
    (floor 0.5 Hz) was trusted, and the lead it drove tripled the error."""
    from service.control.identification import OMEGA_BOUNDS_RAD_S

    est = TipEstimator(PARAMS)
    _drive(est, _cube_like, 2 * math.pi * 3.0, 0.15, 20.0)
    ident = est.ident
    assert ident is not None and est.trusted
    w = float(ident.theta[0])
    ident.theta[0] = OMEGA_BOUNDS_RAD_S[0] * 1.004
    assert not ident._trust()
    ident.theta[0] = OMEGA_BOUNDS_RAD_S[1] / 1.004
    assert not ident._trust()
    ident.theta[0] = w
    assert ident._trust()


def _hunt(est: TipEstimator, amp_mm: float, t_end: float) -> None:
    """The model at rest; the frames oscillate around it at 3 Hz by ``amp_mm`` (what a loop
    hunting across its lead shows), with 0.05 mm of noise."""
    rng = np.random.default_rng(5)
    u = np.array([0.0, 0.0, 200.0])
    frame = 0
    for i in range(int(t_end / 0.002)):
        t = i * 0.002
        est.record_model(t, u)
        if t * 60.0 >= frame:
            y = u + np.array([amp_mm * math.sin(2 * math.pi * 3.0 * t), 0.0, 0.0])
            est.add_sample(TrackerSample(frame, t, y + rng.normal(0.0, 0.05, 3), True))
            frame += 1


def test_the_hunting_guard_latches_the_no_lead_fallback() -> None:
    guarded = dataclasses.replace(PARAMS, hunt_rate_mm_s=20.0, hunt_window_s=1.0)
    est = TipEstimator(guarded)
    _hunt(est, 2.0, 5.0)  # the correction follows a 3 Hz, 2 mm swing: ~26 mm/s RMS
    assert est.hunting_since_s is not None
    # Not before one window after the first sync (the smoothing's own transient).
    assert est.hunting_since_s >= 1.0
    assert est.model_response() == (0.0, 0.0)  # no lead
    assert est._ref_slice(est.trusted) == slice(0, 3)  # the lagged model
    quiet = TipEstimator(guarded)
    _hunt(quiet, 0.2, 5.0)  # a tenth of it: ~2.6 mm/s RMS, no hunting
    assert quiet.hunting_since_s is None
    assert quiet.model_response() == NOMINAL
    off = TipEstimator(dataclasses.replace(PARAMS, hunt_rate_mm_s=0.0))
    _hunt(off, 2.0, 5.0)
    assert off.hunting_since_s is None
    # Without identification there is no fallback to switch: off whatever the rate says.
    plain = TipEstimator(dataclasses.replace(guarded, identification=None))
    _hunt(plain, 2.0, 5.0)
    assert plain.hunting_since_s is None


def test_the_hunting_guard_is_validated_and_names_its_field() -> None:
    with pytest.raises(ValueError, match="hunt_rate_mm_s"):
        dataclasses.replace(PARAMS, hunt_rate_mm_s=-1.0)
    with pytest.raises(ValueError, match="hunt_window_s"):
        dataclasses.replace(PARAMS, hunt_window_s=float("nan"))
    # The schema's default: on, at 20 mm/s over 5 s (docs/control.md).
    assert (PARAMS.hunt_rate_mm_s, PARAMS.hunt_window_s) == (20.0, 5.0)
