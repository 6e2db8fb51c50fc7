"""An NDI Polaris Vega-like optical tracker fed by the plant's true tip.

Frame n is acquired at t_n = phase + n / rate on the loop clock and becomes visible at
t_n + latency (+ jitter, kept monotone). Its position is the tip sphere in the base-marker
frame,

    p_m = q + δθ × q,   q = R_true p_base + t_true + b(p_base) + ν,

with the true registration (R_true, t_true) = nominal ∘ seeded error, a smooth spatial
bias field b (a sum of ``_N_BIAS`` random plane waves of wavelength ~``bias_length_mm``,
scaled to ``bias_rms_mm`` 3-D RMS), white noise ν (``noise_rms_mm`` 3-D RMS) and the base
marker's orientation noise δθ (white, ``marker_rotation_noise_rad`` per axis) acting
through the lever arm q from the marker to the tip (the tip seen from a marker that
appears turned by δθ). Occluded
or dropped frames are sent with ``valid = False`` and no position (the Vega keeps its frame
counter running); outliers are displaced by 1-2 × ``outlier_mm`` in a random direction.

``timestamp_s`` is the acquisition time on the tracker's clock as the host maps it:
t_n + offset + drift · t_n + jitter (the host cannot tell the tracker's clock from its own;
the visibility time, when the host receives the frame, is host time).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from drivers.interfaces import TrackerSample
from drivers.sim.params import TrackerParams

Array = NDArray[np.float64]

_N_BIAS = 8


def registration_matrix(rotvec_rad: Array, translation_mm: Array) -> Array:
    """4×4 homogeneous transform marker ← base from a rotation vector and a translation."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(rotvec_rad, dtype=float)).as_matrix()
    T[:3, 3] = np.asarray(translation_mm, dtype=float)
    return T


def marker_to_base_mm(marker_from_base: Array, p_marker_mm: Array) -> Array:
    """Map a tracker position (base-marker frame) into the manipulator base frame, mm."""
    R, t = marker_from_base[:3, :3], marker_from_base[:3, 3]
    return R.T @ (np.asarray(p_marker_mm, dtype=float) - t)


class SimTracker:
    """Frame generation and delivery. :meth:`acquire` is called by the robot at each
    acquisition time with the true tip; :meth:`latest` is the interface method."""

    def __init__(self, params: TrackerParams, seed_seq: np.random.SeedSequence) -> None:
        self.params = params
        s_reg, s_bias, s_noise, s_event, s_jit, s_rot, s_ts = seed_seq.spawn(7)
        reg_rng = np.random.default_rng(s_reg)
        self.marker_from_base_nominal = registration_matrix(
            np.asarray(params.marker_from_base_rotvec_rad), np.asarray(params.marker_from_base_mm)
        )
        err = registration_matrix(
            params.registration_tol_rad * reg_rng.uniform(-1.0, 1.0, 3),
            params.registration_tol_mm * reg_rng.uniform(-1.0, 1.0, 3),
        )
        self.marker_from_base_true = self.marker_from_base_nominal @ err
        # Contiguous copies for the per-frame transform (same products as the 4×4 slices).
        self._R_true = np.ascontiguousarray(self.marker_from_base_true[:3, :3])
        self._t_true = self.marker_from_base_true[:3, 3].copy()
        self._noise_sigma_mm = params.noise_rms_mm / math.sqrt(3.0)
        bias_rng = np.random.default_rng(s_bias)
        k_dir = bias_rng.normal(size=(_N_BIAS, 3))
        k_dir /= np.linalg.norm(k_dir, axis=1, keepdims=True)
        k_mag = 2.0 * math.pi / params.bias_length_mm * bias_rng.uniform(0.5, 1.5, _N_BIAS)
        self._bias_k = k_dir * k_mag[:, None]
        self._bias_phase = bias_rng.uniform(0.0, 2.0 * math.pi, _N_BIAS)
        amp = bias_rng.normal(size=(_N_BIAS, 3))
        # E|Σ A_j cos(k_j·p + φ_j)|² = Σ |A_j|² / 2 over the random phases.
        norm = math.sqrt(float(np.sum(amp * amp)) / 2.0)
        self._bias_amp = amp * (params.bias_rms_mm / norm) if norm > 0.0 else amp * 0.0
        self._noise_rng = np.random.default_rng(s_noise)
        self._event_rng = np.random.default_rng(s_event)
        self._jitter_rng = np.random.default_rng(s_jit)
        # Separate streams, so turning these on leaves every other random draw unchanged.
        self._rot_rng = np.random.default_rng(s_rot)
        self._stamp_rng = np.random.default_rng(s_ts)
        # Spawned after the others, so the pointer leaves every earlier stream unchanged.
        (s_ptr,) = seed_seq.spawn(1)
        self._pointer_rng = np.random.default_rng(s_ptr)
        self.latency_s = params.latency_s
        self.outlier_rate = params.outlier_rate
        self.occluded = False
        self.frame = 0
        self._next_acquisition_s = params.phase_s
        self._pending: deque[tuple[float, TrackerSample]] = deque()
        self._latest: TrackerSample | None = None
        self._last_visible = -math.inf
        self.closed = False

    def next_acquisition_s(self) -> float:
        """When frame number ``self.frame`` is acquired, s (phase + frame / rate)."""
        return self._next_acquisition_s

    def bias_mm(self, p_base_mm: Array) -> Array:
        """The smooth spatial bias at a base-frame position, mm."""
        ph = self._bias_k.dot(p_base_mm) + self._bias_phase
        return np.cos(ph).dot(self._bias_amp)

    def pointer_mm(self, p_base_mm: Array, hold_s: float) -> Array:
        """A tracked pointer's tip held at the base-frame point ``p_base_mm`` for
        ``hold_s`` s: the mean of its frames in the base-marker frame (mm), each frame
        reported as the tip's (registration, bias, noise, marker orientation noise) plus
        one seating error per touch (``pointer_error_mm`` 3-D RMS)."""
        p = self.params
        if not (math.isfinite(hold_s) and hold_s > 0.0):
            raise ValueError(f"hold_s must be a finite number > 0, got {hold_s!r}")
        f = np.asarray(p_base_mm, dtype=float)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ValueError(f"p_base_mm must be 3 finite values, got {p_base_mm!r}")
        rng = self._pointer_rng
        n = max(1, round(hold_s * p.rate_hz))
        seat = rng.normal(scale=p.pointer_error_mm / math.sqrt(3.0), size=3)
        q = self._R_true.dot(f) + self._t_true + self.bias_mm(f) + seat
        frames = q + rng.normal(scale=self._noise_sigma_mm, size=(n, 3))
        if p.marker_rotation_noise_rad > 0.0:
            d_theta = rng.normal(scale=p.marker_rotation_noise_rad, size=(n, 3))
            frames = frames + np.cross(d_theta, frames)
        out: Array = frames.mean(axis=0)
        return out

    def _is_occluded(self, t_s: float) -> bool:
        if self.occluded:
            return True
        if not self.params.occlusion_windows_s:
            return False
        return any(a <= t_s < b for a, b in self.params.occlusion_windows_s)

    def acquire(self, t_s: float, tip_base_mm: Array) -> None:
        """Make frame number ``self.frame`` acquired at ``t_s`` from the true tip."""
        p = self.params
        ev = self._event_rng.random(3)
        missing = self._is_occluded(t_s) or ev[0] < p.dropout_rate
        meta: dict[str, float] = {}
        stamp = t_s + p.clock_offset_s + p.clock_drift_ppm * 1e-6 * t_s
        if p.timestamp_jitter_s > 0.0:
            stamp += p.timestamp_jitter_s * float(self._stamp_rng.normal())
        if missing:
            sample = TrackerSample(
                frame=self.frame, timestamp_s=stamp, position_mm=None, valid=False
            )
        else:
            pos = self._R_true.dot(tip_base_mm) + self._t_true + self.bias_mm(tip_base_mm)
            pos = pos + self._noise_rng.normal(scale=self._noise_sigma_mm, size=3)
            if p.marker_rotation_noise_rad > 0.0:
                # The marker appears turned by δθ: a point p_m it reports moves by δθ × p_m
                # (first order; δθ ~ 1 mrad).
                d_theta = self._rot_rng.normal(scale=p.marker_rotation_noise_rad, size=3)
                # δθ × p in plain floats (np.cross's products and differences, its cost
                # mostly call overhead on one 3-vector).
                d0, d1, d2 = d_theta.tolist()
                p0, p1, p2 = pos.tolist()
                pos = pos + np.array([d1 * p2 - d2 * p1, d2 * p0 - d0 * p2, d0 * p1 - d1 * p0])
            if ev[1] < self.outlier_rate:
                d = self._event_rng.normal(size=3)
                d /= np.linalg.norm(d)
                pos = pos + d * p.outlier_mm * (1.0 + ev[2])
                meta["outlier"] = 1.0
            sample = TrackerSample(frame=self.frame, timestamp_s=stamp, position_mm=pos, valid=True)
            sample.meta.update(meta)
        jitter = p.latency_jitter_s * float(self._jitter_rng.uniform(-1.0, 1.0))
        visible = max(t_s + max(self.latency_s + jitter, 0.0), self._last_visible)
        self._last_visible = visible
        self._pending.append((visible, sample))
        self.frame += 1
        self._next_acquisition_s = p.phase_s + self.frame / p.rate_hz

    def deliver(self, now_s: float) -> None:
        """Move every frame visible at ``now_s`` to the latest slot."""
        while self._pending and self._pending[0][0] <= now_s + 1e-12:
            self._latest = self._pending.popleft()[1]

    def latest(self) -> TrackerSample | None:
        return self._latest
