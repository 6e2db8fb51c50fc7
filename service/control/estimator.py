"""Tip estimation for closed loop: the model, corrected by latency-aligned tracker samples.

The tracker reports where the tip *was* when the frame was acquired (``timestamp_s``),
about 14 ms before the sample reaches the loop, and only at 60 Hz. The model tip
p_model(t) = FK(χ_cmd(t)) is known every cycle and without delay. So the estimator keeps a
short history of p_model, and for every new valid sample forms the innovation against the
model *at the acquisition time*:

    c ← c + α (p_meas(t_k) − p_model(t_k) − c),   α = 1 − exp(−2π f_c Δt_k)

a first-order low-pass (cut-off f_c Hz, Δt_k the time since the previous accepted sample)
of the model's error.

The tip does not follow a command at once: the motors lag (τ_a) and a loaded tip is a
lightly damped spring-mass of a few hertz (docs/plant.md). Compared with the raw model,
that lag would show up in c at the resonance and close a loop around it, which a
feedback gain K above about 2 ζ ω_n destabilises. So the comparison is made against the
model *as the tip is expected to show it*: p_pred is FK(χ_cmd) passed through the
expected actuator lag and spring-mass (``actuator_tau_s``, ``plant_hz``, ``plant_damping``;
``plant_hz = 0`` compares with the raw model), a Smith-predictor arrangement. c then holds
only the slowly varying model error (the sag under load, calibration error), and the
estimate p̂ = FK(χ_cmd) + c is free of the tip's own dynamics.

The estimate p̂(t) = p_model(t) + c responds to commands at once (the model part) and to
model error with the filter's lag, so the servo may run faster than the tracker and the
tracker's latency does not enter the feedback loop. A sample whose
innovation exceeds ``gate_mm`` is rejected as an outlier (counted). When
``gate_reset_after`` consecutive samples are rejected *and agree with each other*, the model
error itself jumped (a load was added) and the estimator re-syncs onto the newest sample.
They agree when the rejected samples' model errors p_meas − p_model (the model's own motion
taken out) lie on one smooth curve: a quadratic in time fitted to them leaves no residual
above ``gate_mm``/2. A tip that really moved to a new offset gives such a run, its ringing
included (a 20 mm swing at 2.5 Hz over six 60 Hz frames leaves at most 0.25 mm); a burst of
outliers, displaced at random by 3-6 mm, does not (none of 2000 simulated bursts passed).
A run that does not agree is never taken: no sample is accepted, the tracker goes stale and
the loop's stale monitor holds and then pauses (the reason names the outliers), instead of
following them.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.interfaces import TrackerSample
from service.control import kernels
from service.control.identification import IdentificationParams, TipIdentifier

Array = NDArray[np.float64]


@dataclass(frozen=True)
class EstimatorParams:
    """``cutoff_hz`` f_c of the correction filter; ``gate_mm`` outlier gate on the
    innovation; ``gate_reset_after`` consecutive rejections that force a re-sync;
    ``history_s`` how far back model positions are kept (must exceed the latency);
    ``plant_hz``, ``plant_damping``, ``actuator_tau_s`` the expected tip response (with
    ``identification``, its starting point: see service/control/identification.py);
    ``fallback`` what the controller uses while the identified model is not trusted:
    "nominal" (the nominal response ``plant_hz``/``plant_damping``, its lead and
    ``cutoff_hz``, as without identification) or "none" (no lead, the correction filter at
    ``fallback_cutoff_hz`` against the lagged model); ``blend_s`` (s, "nominal" only): the
    model in use moves toward the identified one (trusted) or the nominal one (not) through
    a first-order filter of this time constant, so neither a switch of trust nor a swing of
    the estimate is a step of the lead; ``smooth_hz`` the bandwidth of the
    critically damped second-order filter through which the correction reaches the
    estimate (0: none), so a tracker frame's step is not passed on as a step of the command;
    ``hunt_rate_mm_s`` (mm/s, 0 = off) and ``hunt_window_s`` (s) the hunting guard: when the
    smoothed correction's rate, RMS over the window (an exponential mean of its square), is
    above the rate, the estimator latches the "none" fallback (no lead, ``fallback_cutoff_hz``,
    the lagged model), whatever ``fallback`` and trust say; it looks from one window after
    the first sync and after every re-sync (the smoothing's own transient is not hunting),
    and only with identification and smoothing (without them it is off).

    The fields the scenario sets have no default here: the schema ([estimator]) is the one
    place they live. ``history_s`` is the estimator's own constant."""

    cutoff_hz: float
    gate_mm: float
    gate_reset_after: int
    plant_hz: float
    plant_damping: float
    actuator_tau_s: float
    identification: IdentificationParams | None
    fallback_cutoff_hz: float
    smooth_hz: float
    fallback: str
    blend_s: float
    hunt_rate_mm_s: float
    hunt_window_s: float
    history_s: float = 0.25

    def __post_init__(self) -> None:
        for name in ("cutoff_hz", "gate_mm", "history_s", "plant_damping", "fallback_cutoff_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"estimator.{name} must be a finite number > 0, got {v!r}")
        for name in ("plant_hz", "actuator_tau_s", "smooth_hz", "blend_s", "hunt_rate_mm_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"estimator.{name} must be a finite number >= 0, got {v!r}")
        if self.identification is not None and self.plant_hz <= 0.0:
            raise ValueError(
                f"estimator.identify needs a starting estimator.plant_hz > 0, got {self.plant_hz!r}"
            )
        if not (math.isfinite(self.hunt_window_s) and self.hunt_window_s > 0.0):
            raise ValueError(
                f"estimator.hunt_window_s must be a finite number > 0, got {self.hunt_window_s!r}"
            )
        if self.fallback not in ("nominal", "none"):
            raise ValueError(
                f"estimator.id_fallback must be 'nominal' or 'none', got {self.fallback!r}"
            )
        if self.gate_reset_after < 1:
            raise ValueError(
                f"estimator.gate_reset_after must be >= 1, got {self.gate_reset_after!r}"
            )


@dataclass
class TipEstimator:
    params: EstimatorParams
    correction_mm: Array = field(default_factory=lambda: np.zeros(3))
    samples_used: int = 0
    outliers: int = 0
    last_sample_t_s: float = -math.inf
    last_frame: int = -1
    _history: deque[tuple[float, Array]] = field(default_factory=deque)
    _rejected_in_row: int = 0
    # (acquisition time, model error) of the rejected samples since the last accepted one.
    _rejected: list[tuple[float, Array]] = field(default_factory=list)
    _synced: bool = False
    # The expected response's state per axis (mm, mm, mm/s), plain floats: three numbers each.
    _lag: list[float] | None = None
    _pos: list[float] | None = None
    _vel: list[float] | None = None
    _t_prev: float | None = None
    # With identification: the identifier; the response it is fitted on and, beside it, the
    # response of the model in use ("nominal" fallback: the nominal model blended toward the
    # identified one while that is trusted) and that model (rad/s, ζ), packed for the
    # compiled kernel (service.control.kernels: the ``P_*`` layout of two
    # ``ResponseState``s); started by the first cycle.
    ident: TipIdentifier | None = None
    _pk: Array = field(default_factory=lambda: np.zeros(kernels.P_LEN))
    _pk_started: bool = False
    # The correction as the estimate uses it (smooth_hz > 0), its rate and the time, packed
    # (kernels.S_*); started by the first synced cycle.
    _sm: Array = field(default_factory=lambda: np.zeros(kernels.S_LEN))
    _sm_on: bool = False
    #: (acquisition time, expected tip, measured tip) of the newest frame compared.
    last_pair: tuple[float, Array, Array] | None = None
    # The hunting guard: the mean square of the correction's rate ((mm/s)²), and since when
    # (loop time, s) the "none" fallback is latched (None: not hunting).
    _hunt_ms: float = 0.0
    _t_hunt: float | None = None
    # After a sync or re-sync the smoothing carries c to its new value, a rate that is not
    # hunting: the guard looks only from one window later.
    _hunt_after_s: float = math.inf
    hunting_since_s: float | None = None

    def __post_init__(self) -> None:
        idp = self.params.identification
        if idp is not None:
            self.ident = TipIdentifier(
                idp, 2.0 * math.pi * self.params.plant_hz, self.params.plant_damping
            )
        self._pk[kernels.P_W] = 2.0 * math.pi * self.params.plant_hz
        self._pk[kernels.P_Z] = self.params.plant_damping

    @property
    def trusted(self) -> bool:
        """The identified model is in use (False without identification, or while it
        cannot be trusted: the fallback)."""
        return self.ident is not None and self.ident.trusted

    def model_response(self) -> tuple[float, float]:
        """(ω_n rad/s, ζ) of the expected response in use: the identified one when trusted,
        else the nominal (without identification) or none, ω = 0 (the fallback)."""
        if self.ident is None:
            return 2.0 * math.pi * self.params.plant_hz, self.params.plant_damping
        if self.hunting_since_s is not None:
            return 0.0, 0.0
        if self.params.fallback == "nominal":
            return float(self._pk[kernels.P_W]), float(self._pk[kernels.P_Z])
        if self.ident.trusted:
            return self.ident.omega, self.ident.zeta
        return 0.0, 0.0

    def _ref_slice(self, trusted: bool) -> slice:
        """Where in a history row the reference of the model in use is: the response of
        the blended model ("nominal" fallback), else the identified response (trusted) or
        the lagged model (the "none" fallback, or hunting)."""
        if self.hunting_since_s is not None:
            return slice(0, 3)
        if self.params.fallback == "nominal":
            return slice(18, 21)
        return slice(3, 6) if trusted else slice(0, 3)

    def predicted(self, t_s: float, p_model_mm: Array) -> Array:
        """Advance the expected tip response to the model input up to ``t_s``."""
        u = np.asarray(p_model_mm, dtype=float)
        if self.ident is not None:
            return self._predicted_identified(t_s, u)
        uu = u.tolist()
        if self._lag is None or self._pos is None or self._vel is None or self._t_prev is None:
            self._lag, self._pos, self._vel = list(uu), list(uu), [0.0, 0.0, 0.0]
            self._t_prev = t_s
            return u.copy()
        dt = max(t_s - self._t_prev, 0.0)
        self._t_prev = t_s
        prm = self.params
        # Plain floats per axis (the same IEEE operations as on arrays, in the same order):
        # numpy's per-call overhead on 3-vectors would be most of this method's cost.
        lag = self._lag
        if prm.actuator_tau_s > 0.0:
            k = 1.0 - math.exp(-dt / prm.actuator_tau_s)
            lag = [lag[i] + k * (uu[i] - lag[i]) for i in range(3)]
        else:
            lag = uu
        self._lag = lag
        if prm.plant_hz <= 0.0:
            self._pos = list(lag)
            return np.array(lag)
        w = 2.0 * math.pi * prm.plant_hz
        # Semi-implicit Euler in sub-steps of at most 1/(20 ω) for accuracy at any rate.
        n = max(1, math.ceil(dt * w * 20.0))
        h = dt / n
        pos = self._pos
        vel = self._vel
        ww = w * w
        cz = 2.0 * prm.plant_damping * w
        for _ in range(n):
            for i in range(3):
                acc = ww * (lag[i] - pos[i]) - cz * vel[i]
                vel[i] = vel[i] + h * acc
                pos[i] = pos[i] + h * vel[i]
        return np.array(pos)

    def _predicted_identified(self, t_s: float, u: Array) -> Array:
        """The response with the identifier's current ω, ζ, and its sensitivities: the
        history row (lag, x, x', S_ω, S_ζ, the lag's rate; then the nominal response's
        position and rate: 24 numbers). The arithmetic is ``ResponseState``'s (the
        reference), compiled: ``kernels.predicted_identified``."""
        assert self.ident is not None
        prm = self.params
        ident = self.ident
        row: Array = kernels.predicted_identified(
            self._pk,
            not self._pk_started,
            t_s,
            u,
            prm.actuator_tau_s,
            ident.omega,
            ident.zeta,
            ident.trusted,
            2.0 * math.pi * prm.plant_hz,
            prm.plant_damping,
            prm.blend_s,
        )
        self._pk_started = True
        return row

    def record_model(self, t_s: float, p_model_mm: Array) -> None:
        """Remember the (expected response to the) model tip at loop time ``t_s``; call once
        per cycle."""
        self._history.append((t_s, self.predicted(t_s, p_model_mm)))
        while self._history and self._history[0][0] < t_s - self.params.history_s:
            self._history.popleft()
        if self.params.smooth_hz > 0.0:
            self._smooth(t_s)
            if (
                self.params.hunt_rate_mm_s > 0.0
                and self.ident is not None
                and self.hunting_since_s is None
            ):
                self._watch_hunting(t_s)

    def _watch_hunting(self, t_s: float) -> None:
        """Fold the correction's rate into its windowed mean square; latch the "none"
        fallback when its root is above ``hunt_rate_mm_s``. The reference changes to the
        lagged model, and c takes the difference at once (no transient)."""
        if self._t_hunt is None or not self._synced or t_s < self._hunt_after_s:
            self._t_hunt = t_s
            self._hunt_ms = 0.0
            return
        dt = max(t_s - self._t_hunt, 0.0)
        self._t_hunt = t_s
        r0, r1, r2 = self._sm[kernels.S_RATE : kernels.S_RATE + 3].tolist()
        k = 1.0 - math.exp(-dt / self.params.hunt_window_s)
        self._hunt_ms += k * (r0 * r0 + r1 * r1 + r2 * r2 - self._hunt_ms)
        if self._hunt_ms <= self.params.hunt_rate_mm_s**2:
            return
        assert self.ident is not None  # the caller watches only with identification
        old = self._ref_slice(self.ident.trusted)
        self.hunting_since_s = t_s
        self._rebase_correction(t_s, old)

    def _smooth(self, t_s: float) -> None:
        """Carry the applied correction toward c through a critically damped second-order
        filter (ω_s = 2π smooth_hz): a new frame's step of c becomes an S-curve, so the
        command's acceleration stays continuous."""
        sm = self._sm
        if not self._sm_on or not self._synced:
            sm[kernels.S_C : kernels.S_C + 3] = self.correction_mm
            sm[kernels.S_RATE : kernels.S_RATE + 3] = 0.0
            sm[kernels.S_T] = t_s
            self._sm_on = True
            return
        kernels.smooth_advance(sm, t_s, self.correction_mm, 2.0 * math.pi * self.params.smooth_hz)

    def _reference_at(self, t_s: float) -> Array | None:
        """What a frame acquired at ``t_s`` is compared with: the expected response in
        use, at t_s − δ with identification (x when the identified model is trusted, the
        nominal response or the lagged model in the fallback)."""
        if self.ident is None:
            return self.model_at(t_s)
        row = self._row_at(t_s - self.ident.delay_s)
        if row is None:
            return None
        return row[self._ref_slice(self.ident.trusted)]

    def _row_at(self, t_s: float) -> Array | None:
        """The history row at ``t_s``, extrapolated along its rates past the newest entry
        (a negative delay looks into the future of the frame; clamping there would make the
        delay invisible to the fit, and it would drift)."""
        row = self.model_at(t_s)
        if row is None or not self._history:
            return row
        ahead = t_s - self._history[-1][0]
        if ahead <= 0.0:
            return row
        out = row.copy()
        out[0:3] += ahead * row[15:18]
        out[3:6] += ahead * row[6:9]
        if len(row) > 18:
            out[18:21] += ahead * row[21:24]
        return out

    def model_at(self, t_s: float) -> Array | None:
        """The model tip at ``t_s`` by linear interpolation of the history (None if out of
        range)."""
        h = self._history
        if not h or t_s < h[0][0] - 1e-9:
            return None
        if t_s >= h[-1][0]:
            return h[-1][1]
        # Newest first: the sample is usually only a few cycles old.
        for i in range(len(h) - 1, 0, -1):
            t0, p0 = h[i - 1]
            t1, p1 = h[i]
            if t0 <= t_s <= t1:
                w = 0.0 if t1 == t0 else (t_s - t0) / (t1 - t0)
                return p0 + w * (p1 - p0)
        return h[0][1]

    def add_sample(self, sample: TrackerSample) -> str:
        """Fold in a tracker sample; returns what happened: "used", "outlier", "resync",
        "old" (not a new frame), "invalid" (missing or non-finite), "no-history"."""
        if sample.frame <= self.last_frame:
            return "old"
        self.last_frame = sample.frame
        p = sample.position_mm
        if not sample.valid or p is None or not np.all(np.isfinite(p)):
            return "invalid"
        p_model = self._reference_at(sample.timestamp_s)
        if p_model is None:
            return "no-history"
        # For the runaway monitor: what the commands should have shown, and what was seen.
        self.last_pair = (sample.timestamp_s, p_model, np.asarray(p, dtype=float))
        measured = np.asarray(p, dtype=float) - p_model
        if not self._synced:
            self.correction_mm = measured
            self._synced = True
            self._hunt_after_s = sample.timestamp_s + self.params.hunt_window_s
            self._identify(sample.timestamp_s, p)
            self._accept(sample.timestamp_s)
            return "used"
        innovation = measured - self.correction_mm
        if float(np.linalg.norm(innovation)) > self.params.gate_mm:
            self._rejected_in_row += 1
            self.outliers += 1
            n = self.params.gate_reset_after
            self._rejected.append((sample.timestamp_s, measured))
            del self._rejected[:-n]
            if len(self._rejected) >= n and self._rejected_agree():
                self.correction_mm = measured
                self._hunt_after_s = sample.timestamp_s + self.params.hunt_window_s
                if self.ident is not None:
                    self.ident.reopen()
                self._identify(sample.timestamp_s, p)
                self._accept(sample.timestamp_s)
                return "resync"
            return "outlier"
        dt = sample.timestamp_s - self.last_sample_t_s
        cutoff = self.params.cutoff_hz
        if self.hunting_since_s is not None or (
            self.ident is not None and not self.ident.trusted and self.params.fallback == "none"
        ):
            cutoff = self.params.fallback_cutoff_hz
        alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff * max(dt, 0.0))
        self.correction_mm = self.correction_mm + alpha * innovation
        self._identify(sample.timestamp_s, p)
        self._accept(sample.timestamp_s)
        return "used"

    def _identify(self, t_s: float, p_mm: Array) -> None:
        """Fold an accepted frame into the identifier (the response at t_s − δ)."""
        if self.ident is None:
            return
        was = self.ident.trusted
        row = self._row_at(t_s - self.ident.delay_s)
        if row is None:
            return
        self.ident.update(
            t_s,
            np.asarray(p_mm, dtype=float),
            row[3:6],
            row[6:9],
            row[9:12],
            row[12:15],
            row[15:18],
        )
        if self.ident.trusted != was:
            self._rebase_correction(t_s, self._ref_slice(was))

    def _rebase_correction(self, t_s: float, old: slice) -> None:
        """The comparison moved from the reference at ``old`` (a history row's slice) to the
        one in use now: c takes the difference at once (p_meas − reference is what it
        filters), so the estimate has no transient."""
        assert self.ident is not None
        row = self._row_at(t_s - self.ident.delay_s)
        if row is not None:
            new = row[self._ref_slice(self.ident.trusted)]
            self.correction_mm = self.correction_mm + (row[old] - new)

    @property
    def rejected_in_row(self) -> int:
        """Samples rejected since the last accepted one."""
        return self._rejected_in_row

    def _rejected_agree(self) -> bool:
        """The rejected run lies on one smooth curve (see the module docstring): the
        residuals of a least-squares polynomial in time (quadratic, lower for short runs so
        that one degree of freedom is left to judge by) stay within ``gate_mm``/2."""
        n = len(self._rejected)
        if n < 2:
            return True  # gate_reset_after = 1: every rejection re-syncs, as configured
        t = np.array([tk for tk, _ in self._rejected])
        y = np.array([mk for _, mk in self._rejected])
        deg = min(2, n - 2)
        V = np.vander(t - t[-1], deg + 1)
        coef, *_ = np.linalg.lstsq(V, y, rcond=None)
        residual = np.linalg.norm(y - V @ coef, axis=1)
        return bool(residual.max() <= 0.5 * self.params.gate_mm)

    def _accept(self, t_s: float) -> None:
        self._rejected_in_row = 0
        self._rejected.clear()
        self.samples_used += 1
        self.last_sample_t_s = t_s

    def correction_rate_mm_s(self) -> Array | None:
        """How fast the applied correction moves the estimate by itself (mm/s), with no
        command: the smoothing filter's rate when ``smooth_hz`` > 0; None without smoothing
        (c is then constant between frames and steps at a frame, a jump with no rate)."""
        if self.params.smooth_hz > 0.0 and self._sm_on:
            return self._sm[kernels.S_RATE : kernels.S_RATE + 3].copy()
        return None

    def estimate(self, p_model_mm: Array) -> Array:
        """p̂ = p_model + c (c through the smoothing filter when ``smooth_hz`` > 0)."""
        if self.params.smooth_hz > 0.0 and self._sm_on:
            return np.asarray(p_model_mm, dtype=float) + self._sm[kernels.S_C : kernels.S_C + 3]
        return np.asarray(p_model_mm, dtype=float) + self.correction_mm
