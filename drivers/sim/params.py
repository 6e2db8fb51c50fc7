"""Parameters of the simulated plant and of its tracker (frozen, validated pydantic models).

Every field carries its unit in its name. Tolerances (``*_tol*``) are half-widths of the
uniform distributions from which a seeded :class:`SimulatedRobot` draws its true
(manufactured, assembled, calibrated) values around the controller's nominal ones; set
``error_scale = 0`` for an ideal plant. docs/plant.md gives the sources and the reasoning
behind every default.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

__all__ = ["PlantParams", "TrackerParams"]


def _check_finite(value: Any, name: str) -> Any:
    values = value if isinstance(value, (tuple, list)) else (value,)
    for v in values:
        if isinstance(v, (tuple, list)):
            _check_finite(v, name)
        elif isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {value!r}")
    return value


class PlantParams(BaseModel):
    """The physical plant: mechanics, transmission, loads, dynamics, manufacturing error.

    Mechanics: ``n_sub_arcs`` constant-curvature sub-arcs per segment (≥ 4; 10 keeps the
    discretisation error at 100 g under 0.05 mm). Each rod is an axial spring
    k = 1/(L_free/(E A) + ``anchor_compliance_mm_N``) (mm/N); ``E_GPa`` the rods' true
    modulus (55 GPa: the top of nitinol's superelastic 50-55 GPa, where the controller's
    nominal model assumes 52.5), None takes the nominal modulus. Every statics solve must
    converge within ``statics_max_iter`` Newton iterations, or the plant raises
    :class:`~drivers.sim.mechanics.StaticsNotConverged`.

    Stem (``stem_bending``): a clamped tube of the stem's length, ``stem_outer_diameter_mm``
    × ``stem_wall_mm``, modulus ``stem_E_GPa``, Poisson ratio ``stem_poisson``, bending and
    twisting under the arm's loads. Segment torsion (``segment_torsion``): each segment
    twists about its axis by M_t / k_t, with k_t = Σ_rods (G J + 12 E I r² / h²) / L (the
    rods' own torsion and their S-bending between spacer disks ``spacer_disk_pitch_mm``
    apart; ``rod_poisson`` sets G), or ``torsion_stiffness_Nmm_rad`` (segment 1, segment 2)
    given directly.

    Loads (grams; g = ``gravity_m_s2``): ``tip_load_g`` hung at the tracked tip, plus the
    manipulator's own distal weight: ``segment1_mass_g`` and ``segment2_mass_g`` spread
    over the sub-arc ends, ``link_mass_g`` (rigid link, spacer rings) at the segment-2 base,
    ``tip_fixture_mass_g`` (gripper, sphere mount) at the tip. ``gravity_dir`` is a
    direction in the manipulator base frame (normalised; default -y: mounted horizontally).

    Transmission (bending sliders only, motors 2-5): ``backlash_mm`` full play width of each
    slider; ``backlash_model`` "dead_zone" (the carriage is loaded by the rods and crosses
    the play where the rod force changes sign, held by the guide's friction
    ``guide_friction_N`` + ``guide_friction_coeff`` × rod load, with a viscous part
    ``guide_viscous_N_s_mm``) or "play" (the first plant's kinematic play operator);
    ``friction_band_mm`` full width of the rods' channel friction hysteresis at no load (a
    rounded loop from ``friction_elements`` play elements), growing with the rod load by
    ``rod_friction_coeff`` (fraction of the load lost to friction); ``slider_zero_tol_mm``
    homing error. All motors:
    first-order lag ``motor_tau_s``, velocity limit ``motor_speed_max`` (None = nominal) and
    acceleration limit ``motor_accel_max`` (rad/s² for rotation, mm/s² otherwise; None =
    the drives' rating, ``ManipulatorParams.motor_accel_rated``).

    Dynamics: the shape follows its static equilibrium as a second-order system with
    natural frequency √(k/m) (tip stiffness along gravity, Rayleigh moving mass) and
    ``damping_ratio``. With ``base_inertia`` the stem's feed and rotation accelerations load
    every mass (d'Alembert forces), so they drive that mode. ``tip_load_string_mm`` > 0
    hangs the tip load on a string of that length (a pendulum, √(g/ℓ), damping ratio
    ``pendulum_damping_ratio``) instead of fixing it to the tip.

    Manufacturing/calibration: ``length_tol_rel`` (L1, Ln, L2, Lg), ``pitch_tol_rel``
    (r1, r2), ``E_tol_rel``, ``rod_diameter_tol_rel``, ``rod_angle_tol_rad`` (β of each
    rod), ``base_offset_tol_mm`` / ``base_tilt_tol_rad`` (true stem axis vs the nominal
    base frame), ``backlash_tol_rel`` (spread of the backlash widths); all scaled by
    ``error_scale``.

    Numerics: ``max_step_s`` (internal integration step), ``corrector_period_s`` (full
    nonlinear statics correction; between corrections a tangent predictor is used),
    ``hessian_period_s`` (refresh of the load Hessian), ``tip_linearisation_rad``
    (truth/tracker tip from a first-order expansion when the shape moved less than this
    since the last exact evaluation). ``exact = True`` solves the statics to convergence
    at every internal step and evaluates every tip exactly (slow; for tests).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_sub_arcs: int = Field(10, ge=4, le=64)
    statics_max_iter: int = Field(60, ge=1, le=500)
    E_GPa: float | None = Field(55.0, gt=0.0)
    anchor_compliance_mm_N: float = Field(0.003, ge=0.0, le=0.1)
    stem_bending: bool = True
    stem_outer_diameter_mm: float = Field(10.0, gt=0.0, le=30.0)
    stem_wall_mm: float = Field(1.0, gt=0.0, le=15.0)
    stem_E_GPa: float = Field(193.0, gt=0.0, le=500.0)
    stem_poisson: float = Field(0.29, ge=0.0, lt=0.5)
    segment_torsion: bool = True
    spacer_disk_pitch_mm: float = Field(5.0, gt=0.0, le=50.0)
    rod_poisson: float = Field(0.33, ge=0.0, lt=0.5)
    torsion_stiffness_Nmm_rad: tuple[float, float] | None = None

    tip_load_g: float = Field(0.0, ge=0.0)
    segment1_mass_g: float = Field(2.5, ge=0.0)
    segment2_mass_g: float = Field(1.0, ge=0.0)
    link_mass_g: float = Field(2.5, ge=0.0)
    tip_fixture_mass_g: float = Field(2.0, ge=0.0)
    gravity_dir: tuple[float, float, float] = (0.0, -1.0, 0.0)
    gravity_m_s2: float = Field(9.80665, ge=0.0)

    backlash_mm: float = Field(0.3, ge=0.0)
    backlash_tol_rel: float = Field(0.2, ge=0.0, lt=1.0)
    friction_band_mm: float = Field(0.1, ge=0.0)
    friction_elements: int = Field(4, ge=1, le=16)
    backlash_model: Literal["dead_zone", "play"] = "dead_zone"
    guide_friction_N: float = Field(0.3, ge=0.0, le=20.0)
    guide_friction_coeff: float = Field(0.02, ge=0.0, le=0.5)
    guide_viscous_N_s_mm: float = Field(0.002, ge=0.0, le=1.0)
    rod_friction_coeff: float = Field(0.03, ge=0.0, le=0.5)
    slider_zero_tol_mm: float = Field(0.1, ge=0.0)
    motor_tau_s: float = Field(0.015, gt=0.0)
    motor_speed_max: tuple[float, float, float, float, float, float] | None = None
    motor_accel_max: tuple[float, float, float, float, float, float] | None = None

    damping_ratio: float = Field(0.15, gt=0.0, le=2.0)
    base_inertia: bool = True
    tip_load_string_mm: float = Field(0.0, ge=0.0, le=2000.0)
    pendulum_damping_ratio: float = Field(0.02, gt=0.0, le=2.0)

    error_scale: float = Field(1.0, ge=0.0)
    length_tol_rel: float = Field(0.025, ge=0.0, lt=0.2)
    pitch_tol_rel: float = Field(0.025, ge=0.0, lt=0.2)
    E_tol_rel: float = Field(0.03, ge=0.0, lt=0.5)
    rod_diameter_tol_rel: float = Field(0.01, ge=0.0, lt=0.2)
    rod_angle_tol_rad: float = Field(0.005, ge=0.0, lt=0.2)
    base_offset_tol_mm: float = Field(2.0, ge=0.0)
    base_tilt_tol_rad: float = Field(0.003, ge=0.0, lt=0.2)
    phantom_tol_mm: float = Field(0.05, ge=0.0, le=5.0)

    max_step_s: float = Field(0.002, gt=0.0, le=0.02)
    corrector_period_s: float = Field(0.1, gt=0.0)
    hessian_period_s: float = Field(1.0, gt=0.0)
    tip_linearisation_rad: float = Field(1e-3, ge=0.0)
    exact: bool = False

    @field_validator("*", mode="before")
    @classmethod
    def _finite(cls, value: Any, info: Any) -> Any:
        return _check_finite(value, info.field_name)

    @model_validator(mode="after")
    def _consistent(self) -> PlantParams:
        if math.hypot(*self.gravity_dir) < 1e-9:
            raise ValueError(f"gravity_dir must be a non-zero vector, got {self.gravity_dir!r}")
        if self.motor_speed_max is not None and min(self.motor_speed_max) <= 0.0:
            raise ValueError(f"motor_speed_max must be > 0, got {self.motor_speed_max!r}")
        if self.stem_wall_mm * 2.0 >= self.stem_outer_diameter_mm:
            raise ValueError(
                f"stem_wall_mm must be less than half of stem_outer_diameter_mm "
                f"({self.stem_outer_diameter_mm!r}), got {self.stem_wall_mm!r}"
            )
        if self.torsion_stiffness_Nmm_rad is not None and min(self.torsion_stiffness_Nmm_rad) <= 0:
            raise ValueError(
                f"torsion_stiffness_Nmm_rad must be > 0, got {self.torsion_stiffness_Nmm_rad!r}"
            )
        if self.motor_accel_max is not None and min(self.motor_accel_max) <= 0.0:
            raise ValueError(f"motor_accel_max must be > 0, got {self.motor_accel_max!r}")
        return self


class TrackerParams(BaseModel):
    """An NDI Polaris Vega-like optical tracker: one sphere at the tip, a marker on the base.

    ``rate_hz`` frame rate; a frame acquired at t becomes visible at t + ``latency_s``
    (+ uniform jitter of ±``latency_jitter_s``). Positions are the tip sphere in the
    base-marker frame (mm): p_m = T_marker←base · p_base, where the nominal registration
    (``marker_from_base_rotvec_rad``, ``marker_from_base_mm``: rotation vector and
    translation, the values the controller is given) is off from the true one by up to
    ``registration_tol_mm`` / ``registration_tol_rad`` per axis (seeded).

    Errors: white noise of ``noise_rms_mm`` (3-D RMS) plus a smooth spatial bias field of
    ``bias_rms_mm`` (3-D RMS, correlation length ``bias_length_mm``): about 0.12 mm RMS in
    total, the Vega's volumetric accuracy. Missing frames: ``dropout_rate`` (probability
    per frame) and ``occlusion_windows_s`` ((start, end) times); outliers with
    probability ``outlier_rate`` per frame, displaced by 1-2 × ``outlier_mm``.

    Base marker: its orientation is measured with white noise of ``marker_rotation_noise_rad``
    RMS per axis (from its spheres' noise over the marker's size, docs/plant.md), which
    moves the reported tip by δθ × p_m (the lever arm from the marker to the tip).

    Pointer: a tracked pointer's tip resting in a divot is reported like the tip (the
    registration, the bias field, the noise and the marker's orientation noise, frame by
    frame) plus one error per touch of ``pointer_error_mm`` 3-D RMS (the pointer's
    tip calibration and its seating in the divot).

    Time: the tracker's clock runs off the host's by ``clock_offset_s`` plus
    ``clock_drift_ppm`` × t (a frame acquired at t is stamped t + offset + drift·t), with
    Gaussian ``timestamp_jitter_s`` RMS on each stamp; when a frame becomes visible is
    unchanged (host time).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    rate_hz: float = Field(60.0, gt=0.0, le=1000.0)
    phase_s: float = Field(0.0, ge=0.0)
    latency_s: float = Field(0.014, ge=0.0, le=1.0)
    latency_jitter_s: float = Field(0.0005, ge=0.0, le=0.1)
    noise_rms_mm: float = Field(0.07, ge=0.0)
    bias_rms_mm: float = Field(0.10, ge=0.0)
    bias_length_mm: float = Field(150.0, gt=0.0)
    registration_tol_mm: float = Field(0.1, ge=0.0)
    registration_tol_rad: float = Field(0.0005, ge=0.0, lt=0.2)
    marker_from_base_rotvec_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    marker_from_base_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dropout_rate: float = Field(0.0, ge=0.0, le=1.0)
    outlier_rate: float = Field(0.0, ge=0.0, le=1.0)
    outlier_mm: float = Field(3.0, ge=0.0)
    marker_rotation_noise_rad: float = Field(0.0007, ge=0.0, le=0.05)
    pointer_error_mm: float = Field(0.15, ge=0.0, le=10.0)
    clock_offset_s: float = Field(0.001, ge=-1.0, le=1.0)
    clock_drift_ppm: float = Field(20.0, ge=-1000.0, le=1000.0)
    timestamp_jitter_s: float = Field(0.0002, ge=0.0, le=0.01)
    occlusion_windows_s: tuple[tuple[float, float], ...] = ()

    @field_validator("*", mode="before")
    @classmethod
    def _finite(cls, value: Any, info: Any) -> Any:
        return _check_finite(value, info.field_name)

    @model_validator(mode="after")
    def _consistent(self) -> TrackerParams:
        for i, (a, b) in enumerate(self.occlusion_windows_s):
            if not a < b:
                raise ValueError(
                    f"occlusion_windows_s[{i}] must be (start, end) with start < end, "
                    f"got {(a, b)!r}"
                )
        return self
