"""Online identification of the tip's response to commands, from normal motion.

Method: an extended Kalman filter on the parameters of a small continuous-time model (a
recursive prediction-error method). The model, per Cartesian axis i, is the one the
estimator's Smith predictor already uses:

    l' = (u − l)/τ                       actuator lag (τ nominal, not identified)
    x'' = ω² (l − x) − 2 ζ ω x'          the tip as a spring-mass driven by the lagged command
    y(t_k) = x(t_k − δ) + s + noise      a tracker frame, acquired at t_k

u is the model tip FK(χ_cmd) (known every cycle, without noise), y the tracker's position
in the base frame. The parameters θ = (ω, ζ, δ, s_x, s_y, s_z): natural frequency (rad/s),
damping ratio, a delay between the frame's timestamp and the tip it shows (s; clock offset
or an unmodelled transport delay), and the static offset of the tip from the model (mm: the
sag under the load plus the geometric model error; it varies slowly with the pose, so it is
a random walk with a larger step than the dynamics).

Assumptions: one mode dominates the tip's response and it is the same along the three
axes (the plant's shape follows its static equilibrium through one second-order system);
the command's own motion is the excitation (no test signal is injected); the noise on y is
white with ``noise_mm`` RMS per axis (the tracker's specification; a smooth bias field is
absorbed by s).

Per frame, the parameter sensitivities S_ω = ∂x/∂ω, S_ζ = ∂x/∂ζ (integrated alongside x by
the sensitivity equations) and ∂y/∂δ = −x'(t_k − δ) form the measurement Jacobian; the
update is the Kalman filter's on θ. What excites ω and ζ is the command's acceleration
(the corners of a path; a constant-speed edge shows a delay and an offset, which are then
indistinguishable). **Excitation check**: when the change of y that a 10 % change of ω or
0.05 of ζ would make stays below ``excite_fraction`` × noise, the dynamics parameters are
held (neither updated nor given process noise) and only the offsets follow.

Trust: the identified model is used once it has had ``min_excited`` excited frames, its
standard deviations are below ``trust_rel_omega`` (relative) and ``trust_zeta``, it is not
on a bound, and the recent residuals (an exponentially weighted RMS) are below
``trust_residual`` × noise. Otherwise the controller falls back (see estimator.py). A jump of
the model error (the estimator re-synced: a load was added) re-opens the dynamics'
uncertainty, so the model is re-identified and not trusted until it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.control.kernels import ekf_correct, ekf_predict

Array = NDArray[np.float64]

#: Bounds of the identified parameters (outside them the model is not believed).
OMEGA_BOUNDS_RAD_S = (2.0 * math.pi * 0.5, 2.0 * math.pi * 40.0)
ZETA_BOUNDS = (0.01, 2.0)
DELAY_BOUNDS_S = (-0.03, 0.06)
#: An estimate within this share of a bound (relative for ω and ζ, of the range for the
#: delay, whose bounds straddle 0) counts as on it: not trusted.
BOUND_MARGIN = 0.1


def _inside(value: float, bounds: tuple[float, float], margin: float) -> bool:
    lo, hi = bounds
    pad = margin * (hi - lo)
    return lo + pad < value < hi - pad


@dataclass(frozen=True)
class IdentificationParams:
    """``noise_mm`` tracker noise per axis (mm RMS, the specification); process noise per
    frame: ``q_omega_rel`` (relative step of ω), ``q_zeta``, ``q_delay_s``, ``q_offset_mm``,
    ``q_offset_rate_mm_s`` (the offsets are an integrated random walk: a hysteresis step at
    a reversal is a ramp of the offset, not dynamics);
    initial standard deviations ``p0_omega_rel``, ``p0_zeta``, ``p0_delay_s``;
    ``excite_fraction`` (see the module docstring); trust: ``min_excited`` frames,
    ``trust_rel_omega``, ``trust_zeta``, ``trust_residual`` (× noise), residual RMS time
    constant ``residual_tau_s`` (s). No defaults here: the scenario schema is the one place
    they live."""

    noise_mm: float
    q_omega_rel: float
    q_zeta: float
    q_delay_s: float
    q_offset_mm: float
    q_offset_rate_mm_s: float
    p0_omega_rel: float
    p0_zeta: float
    p0_delay_s: float
    excite_fraction: float
    min_excited: int
    trust_rel_omega: float
    trust_zeta: float
    trust_residual: float
    residual_tau_s: float

    def __post_init__(self) -> None:
        for name in (
            "noise_mm",
            "p0_omega_rel",
            "p0_zeta",
            "p0_delay_s",
            "excite_fraction",
            "trust_rel_omega",
            "trust_zeta",
            "trust_residual",
            "residual_tau_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"estimator.id_{name} must be a finite number > 0, got {v!r}")
        for name in ("q_omega_rel", "q_zeta", "q_delay_s", "q_offset_mm", "q_offset_rate_mm_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"estimator.id_{name} must be a finite number >= 0, got {v!r}")
        if self.min_excited < 1:
            raise ValueError(f"estimator.id_min_excited must be >= 1, got {self.min_excited!r}")


class ResponseState:
    """The expected response x of the model (per axis: lag, position, velocity and the two
    sensitivities with their rates), advanced every cycle with the current ω, ζ."""

    __slots__ = ("lag", "pos", "sw", "swd", "sz", "szd", "t_s", "vel")

    def __init__(self, u: list[float], t_s: float) -> None:
        self.lag = list(u)
        self.pos = list(u)
        self.vel = [0.0, 0.0, 0.0]
        self.sw = [0.0, 0.0, 0.0]
        self.swd = [0.0, 0.0, 0.0]
        self.sz = [0.0, 0.0, 0.0]
        self.szd = [0.0, 0.0, 0.0]
        self.t_s = t_s

    def advance(self, t_s: float, u: list[float], tau_s: float, w: float, zeta: float) -> None:
        dt = max(t_s - self.t_s, 0.0)
        self.t_s = t_s
        lag = self.lag
        if tau_s > 0.0:
            k = 1.0 - math.exp(-dt / tau_s)
            for i in range(3):
                lag[i] += k * (u[i] - lag[i])
        else:
            lag[:] = u
        # Semi-implicit Euler in sub-steps of at most 1/(20 ω), as the estimator's.
        n = max(1, math.ceil(dt * w * 20.0))
        h = dt / n
        ww = w * w
        cz = 2.0 * zeta * w
        pos, vel, sw, swd, sz, szd = self.pos, self.vel, self.sw, self.swd, self.sz, self.szd
        for _ in range(n):
            for i in range(3):
                e = lag[i] - pos[i]
                acc = ww * e - cz * vel[i]
                # ∂/∂ω and ∂/∂ζ of the equation of motion (the sensitivity equations).
                aw = 2.0 * w * e - ww * sw[i] - 2.0 * zeta * vel[i] - cz * swd[i]
                az = -ww * sz[i] - 2.0 * w * vel[i] - cz * szd[i]
                vel[i] += h * acc
                pos[i] += h * vel[i]
                swd[i] += h * aw
                sw[i] += h * swd[i]
                szd[i] += h * az
                sz[i] += h * szd[i]

    def row(self, u: list[float], tau_s: float) -> list[float]:
        """lag, pos, vel, S_ω, S_ζ and the lag's rate (18 numbers) for the history."""
        if tau_s > 0.0:
            rate = [(u[i] - self.lag[i]) / tau_s for i in range(3)]
        else:
            rate = [0.0, 0.0, 0.0]
        return [*self.lag, *self.pos, *self.vel, *self.sw, *self.sz, *rate]


#: θ = (ω, ζ, δ, s (3), ṡ (3)).
N_THETA = 9


class TipIdentifier:
    """The Kalman filter on θ = (ω, ζ, δ, s_x, s_y, s_z) (see the module docstring)."""

    def __init__(self, params: IdentificationParams, omega0: float, zeta0: float) -> None:
        self.params = params
        self.omega0 = float(omega0)
        self.zeta0 = float(zeta0)
        self.theta = np.zeros(N_THETA)
        self.theta[:2] = omega0, zeta0
        self.P = np.diag(
            [
                (params.p0_omega_rel * omega0) ** 2,
                params.p0_zeta**2,
                params.p0_delay_s**2,
                *([1e4] * 3),
                *([1.0] * 3),
            ]
        )
        self._rate_prev: Array | None = None
        self.offset_synced = False
        self.updates = 0
        self.excited = 0
        self.excited_since_jump = 0
        self.held = 0
        self.residual_ms = params.noise_mm**2 * 3.0
        self._t_last: float | None = None
        self._trusted = False

    @property
    def omega(self) -> float:
        return float(self.theta[0])

    @property
    def zeta(self) -> float:
        return float(self.theta[1])

    @property
    def delay_s(self) -> float:
        return float(self.theta[2])

    @property
    def offset_mm(self) -> Array:
        return self.theta[3:6].copy()

    def sigma(self) -> Array:
        return np.sqrt(np.maximum(np.diag(self.P), 0.0))

    def reopen(self) -> None:
        """The model error jumped (a load was added or removed): the dynamics may have
        changed with it. Re-open their uncertainty and re-sync the offsets."""
        p = self.params
        self.P[:3, :] = 0.0
        self.P[:, :3] = 0.0
        self.P[0, 0] = (p.p0_omega_rel * self.theta[0]) ** 2
        self.P[1, 1] = p.p0_zeta**2
        self.P[2, 2] = p.p0_delay_s**2
        self.offset_synced = False
        self.excited_since_jump = 0
        self._trusted = False

    def update(
        self,
        t_s: float,
        y_mm: Array,
        x_mm: Array,
        v_mm_s: Array,
        s_w: Array,
        s_z: Array,
        lag_rate_mm_s: Array,
    ) -> None:
        """Fold in one frame: ``y_mm`` measured at ``t_s``; the expected response x, its
        rate, the sensitivities and the lagged command's rate at ``t_s − δ``."""
        p = self.params
        dt = 0.0 if self._t_last is None else max(t_s - self._t_last, 0.0)
        # Predict: the offsets drift at their rate (compiled: kernels.ekf_predict).
        self.theta, self.P = ekf_predict(self.theta, self.P, dt)
        r = np.asarray(y_mm, dtype=float) - x_mm - self.theta[3:6]
        rate = np.asarray(lag_rate_mm_s, dtype=float)
        acc = None if self._rate_prev is None or dt <= 0.0 else (rate - self._rate_prev) / dt
        self._rate_prev = rate
        if not self.offset_synced:
            # The first frame sets the offsets (their prior is uninformative anyway).
            self.theta[3:6] += r
            self.theta[6:9] = 0.0
            self.P[3:, :] = 0.0
            self.P[:, 3:] = 0.0
            self.P[3:6, 3:6] = np.eye(3) * p.noise_mm**2
            self.P[6:9, 6:9] = np.eye(3) * p.q_offset_rate_mm_s**2
            self.offset_synced = True
            self._t_last = t_s
            return
        # Excitation from the command alone (not from the current estimate, which could
        # lock itself out): the lagged command's acceleration against the nominal
        # response, a/ω₀² (the size of the dynamic deflection it causes) vs the noise.
        excite = 0.0 if acc is None else float(np.linalg.norm(acc)) / self.omega0**2
        excited = excite > p.excite_fraction * p.noise_mm
        w = self.theta[0]
        if excited:
            q = np.array([(p.q_omega_rel * w) ** 2, p.q_zeta**2, p.q_delay_s**2,
                          *([p.q_offset_mm**2] * 3), *([p.q_offset_rate_mm_s**2] * 3)])  # fmt: skip
            self.excited += 1
            self.excited_since_jump += 1
        else:
            q = np.array([0.0, 0.0, 0.0, *([p.q_offset_mm**2] * 3),
                          *([p.q_offset_rate_mm_s**2] * 3)])  # fmt: skip
            self.held += 1
        # The update, H = [S_ω S_ζ −ẋ I 0] (excited) or [0 0 0 I 0] with the dynamics' gain
        # rows zeroed (held: they neither move nor take information from this frame), and
        # P in Joseph form (symmetric and positive definite with the held rows); compiled:
        # kernels.ekf_correct.
        self.theta, self.P, r_post2 = ekf_correct(
            self.theta, self.P, r, excited, np.asarray(s_w, dtype=float),
            np.asarray(s_z, dtype=float), np.asarray(v_mm_s, dtype=float), q, p.noise_mm**2,
        )  # fmt: skip
        self.theta[0] = min(max(self.theta[0], OMEGA_BOUNDS_RAD_S[0]), OMEGA_BOUNDS_RAD_S[1])
        self.theta[1] = min(max(self.theta[1], ZETA_BOUNDS[0]), ZETA_BOUNDS[1])
        self.theta[2] = min(max(self.theta[2], DELAY_BOUNDS_S[0]), DELAY_BOUNDS_S[1])
        # The residual after the update, per axis, weighted over residual_tau_s.
        self._t_last = t_s
        a = 1.0 - math.exp(-dt / p.residual_tau_s)
        self.residual_ms += a * (float(r_post2) - self.residual_ms)
        self.updates += 1
        self._trusted = self._trust()

    def _trust(self) -> bool:
        p = self.params
        sig = self.sigma()
        w, z, d = self.theta[:3]
        # Pressed against a bound (within BOUND_MARGIN of it), not only on it: the clip
        # puts the estimate at the bound and the next update nudges it just inside, and a
        # value there is the bound's, not the plant's (measured: trusted at 0.502 Hz on the
        # unloaded arm, whose mode is far above the path's excitation).
        m = BOUND_MARGIN
        on_bound = (
            not OMEGA_BOUNDS_RAD_S[0] * (1.0 + m) < w < OMEGA_BOUNDS_RAD_S[1] / (1.0 + m)
            or not ZETA_BOUNDS[0] * (1.0 + m) < z < ZETA_BOUNDS[1] / (1.0 + m)
            or not _inside(d, DELAY_BOUNDS_S, m)
        )
        return bool(
            self.excited_since_jump >= p.min_excited
            and sig[0] < p.trust_rel_omega * w
            and sig[1] < p.trust_zeta
            and not on_bound
            and math.sqrt(self.residual_ms / 3.0) < p.trust_residual * p.noise_mm
        )

    @property
    def trusted(self) -> bool:
        return self._trusted

    def report(self) -> dict[str, float | bool | int | list[float]]:
        """The identified values, their standard deviations and the counters."""
        sig = self.sigma()
        return {
            "natural_frequency_hz": round(self.omega / (2.0 * math.pi), 4),
            "natural_frequency_sd_hz": round(float(sig[0]) / (2.0 * math.pi), 4),
            "damping_ratio": round(self.zeta, 4),
            "damping_ratio_sd": round(float(sig[1]), 4),
            "delay_ms": round(self.delay_s * 1e3, 3),
            "delay_sd_ms": round(float(sig[2]) * 1e3, 3),
            "static_offset_mm": [round(float(v), 4) for v in self.theta[3:6]],
            "residual_rms_mm": round(math.sqrt(self.residual_ms / 3.0), 4),
            "frames": self.updates,
            "excited_frames": self.excited,
            "excited_since_jump": self.excited_since_jump,
            "held_frames": self.held,
            "trusted": self._trusted,
        }


def lead_terms(omega_rad_s: float, zeta: float, tau_s: float) -> tuple[float, float]:
    """The lead of QPLawParams for a response (ω_n, ζ) behind an actuator lag τ:
    T1 = τ + 2ζ/ω_n and T2 = 2ζτ/ω_n + 1/ω_n² (ω_n = 0: no spring-mass, T1 = τ)."""
    if omega_rad_s <= 0.0:
        return tau_s, 0.0
    w = omega_rad_s
    return tau_s + 2.0 * zeta / w, 2.0 * zeta * tau_s / w + 1.0 / (w * w)
