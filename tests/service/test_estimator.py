"""Latency-aligned correction of the model by tracker samples."""

import dataclasses
import math

import numpy as np
import pytest

from drivers.interfaces import TrackerSample
from service.config import build
from service.control.compensation import BacklashCompensationParams, BacklashCompensator
from service.control.estimator import TipEstimator

D = build.default_parameters()
# The estimator compared with the model itself (no expected tip response): what these tests
# check is the alignment in time and the gating, not the response model (so the plain filter:
# no identification, no smoothing, each tested in test_identification.py).
BASE = dataclasses.replace(
    D.estimator, plant_hz=0.0, actuator_tau_s=0.0, identification=None, smooth_hz=0.0
)


def _run(est: TipEstimator, bias: np.ndarray, latency_s: float, t_end: float) -> None:
    """Model moves at 10 mm/s along x; truth = model + bias; frames at 60 Hz, delayed."""
    dt = 0.002
    frame = 0
    for i in range(int(t_end / dt)):
        t = i * dt
        est.record_model(t, np.array([10.0 * t, 0.0, 0.0]))
        t_acq = math.floor((t - latency_s) * 60.0) / 60.0
        if t_acq >= 0 and round(t_acq * 60) > frame - 1:
            frame = round(t_acq * 60) + 1
            p = np.array([10.0 * t_acq, 0.0, 0.0]) + bias
            est.add_sample(TrackerSample(frame, t_acq, p, True))


def test_converges_to_the_bias_despite_latency_and_motion() -> None:
    est = TipEstimator(dataclasses.replace(BASE, cutoff_hz=5.0))
    bias = np.array([0.5, -1.2, 0.3])
    _run(est, bias, latency_s=0.014, t_end=1.0)
    # Without alignment to the acquisition time, 14 ms at 10 mm/s would leave 0.14 mm.
    assert np.allclose(est.correction_mm, bias, atol=1e-6)
    p = np.array([20.0, 0.0, 0.0])
    assert np.allclose(est.estimate(p), p + bias, atol=1e-6)


def test_rejects_outliers_and_missing_frames() -> None:
    est = TipEstimator(dataclasses.replace(BASE, gate_mm=2.0))
    for i in range(10):
        est.record_model(i * 0.01, np.zeros(3))
    assert est.add_sample(TrackerSample(1, 0.0, np.array([0.1, 0, 0]), True)) == "used"
    assert est.add_sample(TrackerSample(1, 0.0, np.array([0.1, 0, 0]), True)) == "old"
    assert est.add_sample(TrackerSample(2, 0.01, np.array([9.0, 0, 0]), True)) == "outlier"
    assert est.add_sample(TrackerSample(3, 0.02, None, False)) == "invalid"
    bad = np.array([math.nan, 0, 0])
    assert est.add_sample(TrackerSample(4, 0.03, bad, True)) == "invalid"
    assert np.allclose(est.correction_mm, [0.1, 0, 0])
    assert est.outliers == 1


def test_persistent_jump_resyncs() -> None:
    est = TipEstimator(dataclasses.replace(BASE, gate_mm=1.0, gate_reset_after=3))
    for i in range(20):
        est.record_model(i * 0.01, np.zeros(3))
    est.add_sample(TrackerSample(1, 0.0, np.zeros(3), True))
    results = [
        est.add_sample(TrackerSample(2 + j, 0.01 * (j + 1), np.array([0, -5.0, 0]), True))
        for j in range(3)
    ]
    assert results == ["outlier", "outlier", "resync"]
    assert np.allclose(est.correction_mm, [0, -5.0, 0])


def test_estimator_params_validate() -> None:
    with pytest.raises(ValueError, match="cutoff_hz"):
        dataclasses.replace(BASE, cutoff_hz=0.0)


def test_backlash_offset_slews_within_its_rate() -> None:
    comp = BacklashCompensator(
        BacklashCompensationParams(width_mm=0.2, rate_mm_s=1.0, accel_mm_s2=None, force=None)
    )
    dt = 0.002
    rates = np.array([0, 0, 1.0, -1.0, 0, 0])
    prev = np.zeros(6)
    for _ in range(200):
        out = comp.apply(np.zeros(6), rates, dt)
        assert np.all(np.abs(out - prev) <= 1.0 * dt + 1e-15)
        prev = out
    assert np.allclose(out, [0, 0, 0.1, -0.1, 0, 0])
    # Below the deadband the direction is kept.
    out = comp.apply(np.zeros(6), np.zeros(6), dt)
    assert np.allclose(out, [0, 0, 0.1, -0.1, 0, 0])


def _rejections(est: TipEstimator, errors: np.ndarray, t0: float = 0.21) -> list[str]:
    return [
        est.add_sample(TrackerSample(10 + k, t0 + k / 60.0, e, True)) for k, e in enumerate(errors)
    ]


def _synced_at_zero(**over: float) -> TipEstimator:
    est = TipEstimator(dataclasses.replace(BASE, gate_mm=3.0, gate_reset_after=6, **over))
    for i in range(200):
        est.record_model(i * 0.002, np.zeros(3))
    assert est.add_sample(TrackerSample(1, 0.2, np.zeros(3), True)) == "used"
    return est


def test_a_burst_of_outliers_is_never_synced_onto() -> None:
    # 100 % outliers, 3-6 mm in random directions (the simulator's): before, the sixth
    # rejection in a row re-synced the filter onto whichever outlier came last.
    rng = np.random.default_rng(1)
    d = rng.normal(size=(20, 3))
    d *= (rng.uniform(3.0, 6.0, size=20) / np.linalg.norm(d, axis=1))[:, None]
    est = _synced_at_zero()
    assert _rejections(est, d) == ["outlier"] * 20
    assert np.allclose(est.correction_mm, 0.0)
    assert est.rejected_in_row == 20


def test_a_real_jump_resyncs_even_while_the_tip_rings() -> None:
    # A load hung at the tip: the error drops by 10 mm and swings ±4 mm at 2.5 Hz.
    t = np.arange(8) / 60.0
    sag = np.zeros((8, 3))
    sag[:, 1] = -10.0 + 4.0 * np.cos(2 * np.pi * 2.5 * t)
    est = _synced_at_zero()
    assert _rejections(est, sag) == ["outlier"] * 5 + ["resync", "used", "used"]
    assert est.correction_mm[1] < -5.0
