"""Registration calibration: the transform base marker ← manipulator base, from the
tracked tip against the model.

The arm is moved through a set of configurations χ_k (or recorded ones are given); at each,
once the tip has settled, the tracker's samples of the tip (marker frame) are averaged,
y_k, and the model gives the tip in the base frame, x_k = FK(χ_k). The transform is the
rigid (R, t) that minimises Σ ‖R x_k + t − y_k‖²: first in closed form
(``scipy.spatial.transform.Rotation.align_vectors`` on the centred point sets, the Kabsch
solution), then refined by ``scipy.optimize.least_squares`` on (rotation vector, t) with a
soft-L1 loss, so one bad station (an occluded or disturbed average) pulls less than in the
closed form.

Conditioning: the rotation is determined by the spread of the stations. They must span
three dimensions (not all on a plane or a line): the smallest singular value of the centred
model points, σ_min, sets how well (a tracker error ε moves the rotation by about ε/σ_min
rad). The default stations are the eight vertices of the paper's cube (80 mm: σ_min ≈
80 mm, so 0.1 mm of tracker error is ~1 mrad); a fit with σ_min below ``min_spread_mm`` is
refused. Everything the model does not know ends up in the fit: a tip load's sag (≈ 15 mm
at 100 g, varying with the pose) would be taken for a translation and rotation, so the
calibration is made with the tip unloaded (and the model's own geometric error, of the
order of a millimetre, sets the residual's floor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

import kinematics
from drivers.interfaces import ActuatorLink, Clock, Tracker
from kinematics import ManipulatorParams

Array = NDArray[np.float64]


class RegistrationError(RuntimeError):
    """The registration could not be measured or fitted (the message says why)."""


@dataclass(frozen=True)
class RegistrationFit:
    """``marker_from_base`` (4×4), the rotation vector (rad) and translation (mm) it
    stands for, the residual per station (mm) and the stations' spread σ_min (mm)."""

    marker_from_base: Array
    rotvec_rad: Array
    translation_mm: Array
    residual_mm: Array
    spread_mm: float

    @property
    def residual_rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.residual_mm**2)))

    def report(self) -> dict[str, object]:
        return {
            "marker_from_base_rotvec_rad": [round(float(v), 7) for v in self.rotvec_rad],
            "marker_from_base_mm": [round(float(v), 4) for v in self.translation_mm],
            "residual_rms_mm": round(self.residual_rms_mm, 4),
            "residual_max_mm": round(float(self.residual_mm.max()), 4),
            "stations": len(self.residual_mm),
            "spread_mm": round(self.spread_mm, 2),
        }


def fit_registration(
    base_mm: Array,
    marker_mm: Array,
    min_spread_mm: float = 10.0,
    prior: tuple[Array, float] | None = None,
    noise_mm: float = 1.0,
    planar_ok: bool = False,
) -> RegistrationFit:
    """(R, t) with marker ≈ R base + t from matched points (N×3 each, N ≥ 4).

    ``prior`` (rotation vector, σ rad): the rotation is pulled toward a known mounting
    (the nominal one) with that standard deviation, against station residuals of
    ``noise_mm``; the translation is free. The model's own geometric error (a millimetre
    or more, pose dependent) would otherwise be taken for a rotation (seen on the
    simulator at an error scale of 2: tens of mrad about z, worse than the nominal).

    ``planar_ok``: points on a plane are enough (three not on a line fix a rotation; a
    phantom's divots on one plate), so the spread refused is the second-thinnest one."""
    x = np.asarray(base_mm, dtype=float)
    y = np.asarray(marker_mm, dtype=float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 4:
        raise RegistrationError(
            f"registration needs N >= 4 matched points (N×3), got {x.shape} and {y.shape}"
        )
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise RegistrationError("registration: non-finite points")
    xc, yc = x.mean(axis=0), y.mean(axis=0)
    sv = np.linalg.svd(x - xc, compute_uv=False)
    spread = float(sv[-1])
    if planar_ok and float(sv[-2]) < min_spread_mm:
        raise RegistrationError(
            f"registration: the points span {float(sv[-2]):.2f} mm across their line "
            f"(< {min_spread_mm:g} mm): the rotation about it is not determined; use points "
            "that are not all on one line"
        )
    if not planar_ok and spread < min_spread_mm:
        raise RegistrationError(
            f"registration: the stations span {spread:.2f} mm in their thinnest direction "
            f"(< {min_spread_mm:g} mm): the rotation is not determined; use stations that "
            "span three dimensions"
        )
    rot, _ = Rotation.align_vectors(y - yc, x - xc)
    t0 = yc - rot.apply(xc)

    def stations(z: Array) -> Array:
        r = Rotation.from_rotvec(z[:3])
        out: Array = (r.apply(x) + z[3:] - y).ravel()
        return out

    def residual(z: Array) -> Array:
        if prior is None:
            return stations(z)
        rv0, sigma = prior
        pull = (z[:3] - np.asarray(rv0, dtype=float)) / sigma * noise_mm
        return np.concatenate([stations(z), pull])

    z0 = np.concatenate([rot.as_rotvec(), t0])
    if prior is not None:
        z0[:3] = np.asarray(prior[0], dtype=float)
        z0[3:] = yc - Rotation.from_rotvec(z0[:3]).apply(xc)
    # Imported here: scipy.optimize takes 50-80 ms to import, and every contiq command (and
    # every sweep worker) imports this module for its error class.
    from scipy.optimize import least_squares

    sol = least_squares(residual, z0, loss="soft_l1", f_scale=0.5)
    rv, t = sol.x[:3], sol.x[3:]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rv).as_matrix()
    T[:3, 3] = t
    res = np.linalg.norm(stations(sol.x).reshape(-1, 3), axis=1)
    return RegistrationFit(T, rv, t, res, spread)


def cube_stations(
    params: ManipulatorParams, edge_mm: float = 80.0, start_chi: Array | None = None
) -> list[Array]:
    """The eight vertices of the paper's cube as configurations (IK from the rest pose):
    well spread in three dimensions, inside the limits."""
    centre = kinematics.default_cube_center_mm(params)
    chi = kinematics.rest_configuration(params) if start_chi is None else start_chi
    out = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                target = centre + 0.5 * edge_mm * np.array([sx, sy, sz], dtype=float)
                res = kinematics.solve_ik(params, target, chi)
                if not res.within_limits:
                    raise RegistrationError(f"registration station {target.tolist()} unreachable")
                out.append(np.asarray(res.chi, dtype=float))
    return out


@dataclass(frozen=True)
class StationParams:
    """``move_s`` the move between stations (s, a smoothstep in motor space), ``settle_s``
    the wait for the tip to come to rest (s), ``hold_s`` how long samples are averaged (s),
    ``period_s`` the command period (s)."""

    period_s: float
    move_s: float = 3.0
    settle_s: float = 1.5
    hold_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("period_s", "move_s", "settle_s", "hold_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"registration.{name} must be a finite number > 0, got {v!r}")


def measure_stations(
    link: ActuatorLink,
    tracker: Tracker,
    clock: Clock,
    motor_matrix: Array,
    stations: list[Array],
    params: StationParams,
) -> tuple[Array, Array]:
    """Move through ``stations`` (configurations χ; the motors m = M χ) and return the
    chi at each and the averaged tracker tip (marker frame) there (N×6, N×3). Raises
    RegistrationError when a station got no valid sample."""
    M = np.asarray(motor_matrix, dtype=float)
    m_prev = np.asarray(link.read_state().positions, dtype=float)
    t = clock.now_s()
    chis, tips = [], []
    for k, chi in enumerate(stations):
        m_goal = M @ np.asarray(chi, dtype=float)
        t0 = t
        while t < t0 + params.move_s + params.settle_s - 1e-12:
            s = min(max((t - t0) / params.move_s, 0.0), 1.0)
            s = s * s * (3.0 - 2.0 * s)  # smoothstep: no velocity jump at either end
            link.send_setpoints(m_prev + s * (m_goal - m_prev), t)
            t += params.period_s
            clock.sleep_until(t)
        seen: dict[int, Array] = {}
        t1 = t
        while t < t1 + params.hold_s - 1e-12:
            link.send_setpoints(m_goal, t)
            smp = tracker.latest()
            if (
                smp is not None
                and smp.valid
                and smp.position_mm is not None
                and smp.timestamp_s >= t1
            ):
                seen[smp.frame] = np.asarray(smp.position_mm, dtype=float)
            t += params.period_s
            clock.sleep_until(t)
        if not seen:
            raise RegistrationError(f"registration station {k}: no valid tracker sample")
        chis.append(np.asarray(chi, dtype=float))
        tips.append(np.median(np.array(list(seen.values())), axis=0))
        m_prev = m_goal
    return np.array(chis), np.array(tips)


def calibrate_registration(
    params: ManipulatorParams,
    link: ActuatorLink,
    tracker: Tracker,
    clock: Clock,
    motor_matrix: Array,
    station_params: StationParams,
    stations: list[Array] | None = None,
) -> RegistrationFit:
    """Measure the stations (the cube's vertices by default) and fit the registration."""
    chis, tips = measure_stations(
        link,
        tracker,
        clock,
        motor_matrix,
        cube_stations(params) if stations is None else stations,
        station_params,
    )
    base = np.array([kinematics.tip_position_chi(params, c) for c in chis])
    return fit_registration(base, tips)
