"""bench/load_step.py's recovery time and bench/hunt_rate.py's windowed RMS."""

from __future__ import annotations

import numpy as np
from bench_modules import load_bench


def test_the_recovery_is_the_start_of_the_first_quiet_second() -> None:
    mod = load_bench("load_step")
    t = np.arange(0.0, 6.0, 0.01)
    # Falls below 0.5 mm at 1 s, rings back above it at 1.5 s, quiet from 2 s on.
    err = np.where(t < 1.0, 10.0, 0.1)
    err[(t >= 1.5) & (t < 2.0)] = 0.8
    rec = mod.recovery_s(t, err, 0.0, 0.5, 1.0)
    assert abs(rec - 1.99) < 1e-9  # the last cycle above it, at 1.99 s
    # Never quiet for a second before the run ends: None.
    assert mod.recovery_s(t, np.where(t < 5.5, 10.0, 0.1), 0.0, 0.5, 1.0) is None


def test_the_hunting_rate_is_the_windowed_rms_of_the_rate() -> None:
    mod = load_bench("hunt_rate")
    t = np.arange(0.0, 20.0, 0.002)
    rate = 10.0 * np.sqrt(2.0) * np.sin(2 * np.pi * 3.0 * t)  # RMS 10 mm/s
    rms = mod.windowed_rms(t, rate, 2.0)
    assert abs(rms[-1] - 10.0) < 0.5  # after ten windows, the RMS (the sine's ripple left)
    assert rms[0] == 0.0
