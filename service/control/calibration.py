"""Motion calibration: identify each bending slider's hysteresis with the tracker.

The paper calibrates its motion in advance and applies the result as compensation. Here
the procedure is run on the robot (simulated or real) through the same interfaces as the
loop: every bending slider in turn makes a slow triangle, +A, −2A, +A, about the start
pose, while the tracker watches the tip. Within a transmission's play and friction band
the slider moves and the tip does not; so after each reversal the tip stays put until the
command has travelled the hysteresis width w:

    w ≈ |c_rev − c_onset| − δ/g

with c_rev the command at the reversal, c_onset the first command at which the tip has
moved back by δ along its direction of motion (δ = ``moved_mm``, a few tracker noise
levels), and g the tip's gain in mm per mm of slider, fitted on the strokes. The two
reversals are averaged. The tip samples are aligned with the commands at their
acquisition time, so the tracker's latency does not bias w.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.interfaces import ActuatorLink, Clock, LinkError, Tracker

Array = NDArray[np.float64]
BENDING = (2, 3, 4, 5)


@dataclass(frozen=True)
class CalibrationParams:
    """``amplitude_mm`` A of the triangle (mm of slider); ``speed_mm_s`` its slope (mm/s);
    ``moved_mm`` δ, tip motion that counts as moving (mm); ``period_s`` command period
    (s; the builder's, from the loop's period)."""

    period_s: float
    amplitude_mm: float = 0.5
    speed_mm_s: float = 0.5
    moved_mm: float = 0.3

    def __post_init__(self) -> None:
        for name in ("amplitude_mm", "speed_mm_s", "moved_mm", "period_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"calibration.{name} must be a finite number > 0, got {v!r}")


class SendGaps:
    """The command stream's timing: the gap between consecutive commands (a board's
    watchdog trips on host silence longer than its 20 ms), the worst and where it was, and
    what it was made of: the wake-up (``sleep_until`` returning late: the OS or the
    interpreter lock held the thread) and the work between waking and the next command
    (the tracker's sample, the bookkeeping)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.sends = 0
        self.max_gap_s = 0.0
        self.max_at: tuple[int, int] = (0, 0)
        self.max_gap_wake_late_s = 0.0
        self.max_wake_late_s = 0.0
        self.max_work_s = 0.0
        self.over_2_periods = 0
        self._last = math.nan
        self._woke = math.nan
        self._late = 0.0

    def woke(self, now: float, target: float) -> None:
        self._woke = now
        self._late = now - target
        if self._late > self.max_wake_late_s:
            self.max_wake_late_s = self._late

    def sent(self, now: float, slider: int, k: int) -> None:
        gap = now - self._last
        if gap > self.max_gap_s:  # False on the first command (NaN)
            self.max_gap_s = gap
            self.max_at = (slider, k)
            self.max_gap_wake_late_s = self._late
        if gap > 2.0 * self.period_s:
            self.over_2_periods += 1
        work = now - self._woke
        if work > self.max_work_s:
            self.max_work_s = work
        self._last = now
        self._woke = math.nan
        self._late = 0.0
        self.sends += 1

    def summary(self) -> dict[str, float | int | str]:
        return {
            "commands": self.sends,
            "period_ms": round(self.period_s * 1e3, 3),
            "max_gap_ms": round(self.max_gap_s * 1e3, 3),
            "max_gap_at": self._where(),
            "max_gap_wake_late_ms": round(self.max_gap_wake_late_s * 1e3, 3),
            "gaps_over_2_periods": self.over_2_periods,
            "max_wake_late_ms": round(self.max_wake_late_s * 1e3, 3),
            "max_work_ms": round(self.max_work_s * 1e3, 3),
        }

    def _where(self) -> str:
        slider, k = self.max_at
        return "back at the start" if slider < 0 else f"slider {slider}, command {k}"

    def describe(self) -> str:
        return (
            f"{self.sends} commands, worst gap {self.max_gap_s * 1e3:.1f} ms at "
            f"{self._where()} (woke {self.max_gap_wake_late_s * 1e3:.1f} ms late); worst "
            f"wake-up {self.max_wake_late_s * 1e3:.1f} ms late, worst work between commands "
            f"{self.max_work_s * 1e3:.1f} ms"
        )


@dataclass(frozen=True)
class HysteresisResult:
    """Per bending slider: the identified width (mm, NaN if it could not be measured), the
    tip gain (mm of tip per mm of slider) and the samples used; the command stream's
    timing (:meth:`SendGaps.summary`)."""

    widths_mm: tuple[float, float, float, float]
    gains: tuple[float, float, float, float]
    samples: tuple[int, int, int, int]
    send_timing: dict[str, float | int | str]


def _triangle(t: float, A: float, T: float) -> float:
    """+A over T, down to −A over 2T, back to 0 over T (period 4T)."""
    if t <= T:
        return A * t / T
    if t <= 3 * T:
        return A - A * (t - T) / T
    return -A + A * (t - 3 * T) / T


def _interp(x: float, xs: list[float], ys: list[float]) -> float:
    """``np.interp(x, xs, ys)`` for increasing ``xs``, by bisection on the lists (the same
    arithmetic; np.interp would convert the whole, growing history at every sample)."""
    j = bisect.bisect_right(xs, x) - 1
    if j < 0:
        return ys[0]
    if j >= len(xs) - 1:
        return ys[-1]
    if xs[j] == x:
        return ys[j]
    slope = (ys[j + 1] - ys[j]) / (xs[j + 1] - xs[j])
    return slope * (x - xs[j]) + ys[j]


def width_from_stroke(cmd: Array, tip: Array, threshold_mm: float) -> tuple[float, float]:
    """Hysteresis width and gain from one slider's triangle: ``cmd`` (n,) commands at the
    samples' acquisition times, ``tip`` (n, 3) tip positions. Pure function (tested alone)."""
    if cmd.size < 20:
        return math.nan, math.nan
    i_top = int(np.argmax(cmd))
    i_bot = int(np.argmin(cmd))
    lo, hi = min(i_top, i_bot), max(i_top, i_bot)

    def fit(a: int, b: int) -> Array | None:
        dc = cmd[a : b + 1] - cmd[a : b + 1].mean()
        dp = tip[a : b + 1] - tip[a : b + 1].mean(axis=0)
        denom = float(dc @ dc)
        return None if denom <= 0.0 or b - a < 5 else (dc @ dp) / denom

    # First the whole down-stroke (its dead start biases the gain low), then only the part
    # after the tip started to move.
    slope = fit(lo, hi)
    widths: list[float] = []
    gain = math.nan
    for _ in range(2):
        if slope is None or float(np.linalg.norm(slope)) < 1e-6:
            return math.nan, math.nan
        gain = float(np.linalg.norm(slope))
        g_dir = slope / gain
        widths = []
        onset_top: int | None = None
        for i_rev, sign in ((i_top, -1.0), (i_bot, 1.0)):
            s = (tip[i_rev:] - tip[i_rev]) @ g_dir * sign
            moved = np.flatnonzero(s > threshold_mm)
            if moved.size == 0:
                continue
            j = i_rev + int(moved[0])
            if i_rev == i_top:
                onset_top = j
            widths.append(max(abs(cmd[i_rev] - cmd[j]) - threshold_mm / gain, 0.0))
        if onset_top is None or onset_top >= i_bot:
            break
        slope = fit(onset_top, i_bot)
    return (float(np.mean(widths)) if widths else math.nan), gain


def identify_hysteresis(
    link: ActuatorLink,
    tracker: Tracker,
    clock: Clock,
    motors0: Array,
    params: CalibrationParams,
    base_from_marker: Array | None = None,
    pause: Callable[[], None] | None = None,
) -> HysteresisResult:
    """Run the triangle on each bending slider about ``motors0`` and measure its width.

    The motors are back at ``motors0`` when this returns. ``base_from_marker`` (4×4) maps
    tracker positions to the manipulator base (identity by default). ``pause`` is called
    right after the last command, before the widths are fitted (a board's HOLD: the
    command stream stops there, and a board left tracking would trip its watchdog).
    """
    prm = params
    Tb = np.eye(4) if base_from_marker is None else np.asarray(base_from_marker, dtype=float)
    # The fits run after the last command: between two sliders the command stream must not
    # stop for as long as a fit takes (a board's watchdog is 20 ms; over the emulators the
    # stream went silent past it twice, 14-17 s into this calibration).
    strokes: list[tuple[Array, Array]] = []
    m0 = np.asarray(motors0, dtype=float)
    gaps = SendGaps(prm.period_s)
    try:
        _strokes(link, tracker, clock, m0, prm, Tb, gaps, strokes)
    except LinkError as exc:
        # Say how the stream went up to the failure (a board's watchdog trips on host
        # silence: was the host silent?).
        raise LinkError(f"{exc} (motion calibration: {gaps.describe()})") from exc
    if pause is not None:
        pause()
    widths, gains, counts = [], [], []
    for cmd_arr, tip_arr in strokes:
        w, g = width_from_stroke(cmd_arr, tip_arr, prm.moved_mm)
        widths.append(w)
        gains.append(g)
        counts.append(len(tip_arr))
    return HysteresisResult(
        (widths[0], widths[1], widths[2], widths[3]),
        (gains[0], gains[1], gains[2], gains[3]),
        (counts[0], counts[1], counts[2], counts[3]),
        gaps.summary(),
    )


def _strokes(
    link: ActuatorLink,
    tracker: Tracker,
    clock: Clock,
    m0: Array,
    prm: CalibrationParams,
    Tb: Array,
    gaps: SendGaps,
    strokes: list[tuple[Array, Array]],
) -> None:
    """The command stream of :func:`identify_hysteresis`: one triangle per bending slider,
    each command timed into ``gaps``; the samples appended to ``strokes``."""
    T = prm.amplitude_mm / prm.speed_mm_s
    for i in BENDING:
        t0 = clock.now_s()
        hist_t: list[float] = []
        hist_c: list[float] = []
        cmd_at: list[float] = []
        tips: list[Array] = []
        last_frame = -1
        n = math.ceil(4 * T / prm.period_s) + int(0.3 / prm.period_s)
        for k in range(n + 1):
            t = t0 + k * prm.period_s
            c = _triangle(min(k * prm.period_s, 4 * T), prm.amplitude_mm, T)
            m = m0.copy()
            m[i] += c
            gaps.sent(clock.now_s(), i, k)
            link.send_setpoints(m, t)
            hist_t.append(t)
            hist_c.append(c)
            clock.sleep_until(t + prm.period_s)
            gaps.woke(clock.now_s(), t + prm.period_s)
            s = tracker.latest()
            if s is None or s.frame == last_frame or not s.valid or s.position_mm is None:
                continue
            last_frame = s.frame
            if s.timestamp_s < t0:
                continue
            p = Tb[:3, :3] @ np.asarray(s.position_mm, dtype=float) + Tb[:3, 3]
            cmd_at.append(_interp(s.timestamp_s, hist_t, hist_c))
            tips.append(p)
        strokes.append((np.asarray(cmd_at), np.asarray(tips)))
    now = clock.now_s()
    gaps.sent(now, -1, 0)
    link.send_setpoints(m0, now)


class CalibrationError(RuntimeError):
    """The motion calibration could not measure what it must (e.g. a blind tracker): the run
    must not start on a compensation of zero that nobody asked for."""


def calibrated_widths(
    link: ActuatorLink,
    tracker: Tracker,
    clock: Clock,
    motors0: Array,
    fraction: float,
    params: CalibrationParams,
    base_from_marker: Array | None = None,
    pause: Callable[[], None] | None = None,
) -> tuple[tuple[float, float, float, float], dict[str, Any]]:
    """Identify the hysteresis and return the widths to compensate (``fraction`` of each)
    with a summary for the run report. Raises :class:`CalibrationError` naming the sliders
    whose width could not be measured (and how many tracker samples each had)."""
    hyst = identify_hysteresis(link, tracker, clock, motors0, params, base_from_marker, pause)
    bad = [k for k, x in enumerate(hyst.widths_mm) if not math.isfinite(x)]
    if bad:
        which = ", ".join(f"slider {BENDING[k]} ({hyst.samples[k]} tracker samples)" for k in bad)
        raise CalibrationError(
            f"motion calibration: no hysteresis width measured for {which}; is the tracker "
            "seeing the tip? The run was stopped before the trajectory"
        )
    w = [fraction * x for x in hyst.widths_mm]
    widths = (w[0], w[1], w[2], w[3])
    report = {
        "identified_mm": [round(float(x), 4) for x in hyst.widths_mm],
        "compensated_mm": [round(float(x), 4) for x in widths],
        "commands": hyst.send_timing,
    }
    return widths, report
