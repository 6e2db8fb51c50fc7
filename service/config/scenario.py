"""Scenarios: one TOML file describing one experiment, validated with errors naming the field.

```toml
version = 1
name = "paper-cube-closed-100g"
seed = 0                    # the plant's and tracker's random streams
settle_s = 1.0              # run this long after the trajectory ends (s)

[manipulator]               # any kinematics.ManipulatorParams field (mm, rad)
[limits]                    # theta_max_deg, stroke_max_mm, n_sides, accel_max_...
[controller]                # type = "qp" | "paper", loop = "open" | "closed", period_ms, gains
[estimator]                 # closed-loop correction filter: cutoff_hz, gate_mm
[compensation]              # open-loop backlash estimate: backlash_mm
[trajectory]                # kind = "cube" | "waypoints" | "point", limits in mm/s, mm/s², mm/s³
[plant]                     # drivers.sim.PlantParams fields (load_g, backlash, errors, ...)
[tracker]                   # drivers.sim.TrackerParams fields (latency, noise, dropouts, ...)
[safety]                    # service.control.safety.SafetyParams fields
[[faults]]                  # timed events: t_s, kind, value / duration_s
[[fixtures]]                # virtual fixtures: name, kind, side, geometry (mm), points, margin_mm
[telemetry]                 # rrd = "run.rrd", spawn = false, serve = false
[hardware]                  # board = "udp://HOST:PORT", tracker = "ndi://HOST:PORT", rom
```

Every value has a unit in its name or its docstring; docs/scenarios.md lists them all.
Command-line overrides use the same dotted paths (``--set controller.loop=open``).
"""

from __future__ import annotations

import itertools
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

import qp
import qp.fixtures

SCHEMA_VERSION = 1


class ScenarioError(ValueError):
    """A scenario that cannot be loaded or run; the message names the field."""


class _Section(BaseModel):
    # strict: a string is never a number ("0" for a seed is a typo, not a zero) and a
    # number never a bool; integers are still accepted where a float is meant.
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    @field_validator("*", mode="before")
    @classmethod
    def _finite(cls, v: Any, info: Any) -> Any:
        vals = v if isinstance(v, (list, tuple)) else [v]
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x):
                raise ValueError(f"must be finite, got {x!r}")
        return v


class LimitsSection(_Section):
    """Hard limits (override the manipulator's). ``theta_max_deg`` per segment (deg, one
    value for both or two); ``stroke_max_mm`` per segment (mm); ``n_sides`` of the polygon
    inscribed in |u| ≤ θ_max; ``accel_max_rad_s2``/``accel_max_mm_s2``: a bound on
    |χ̇ − χ̇_prev|/dt for the bending and rotation (rad/s²) and feed (mm/s²) coordinates;
    unset, with ``accel_from_motors`` (the default) the QP law's bound is derived from the
    motors' rated accelerations (``ManipulatorParams.motor_accel_rated``, 95 % of it, less
    the backlash offset's ``compensation.accel_mm_s2`` on the sliders:
    ``kinematics.chi_accel_box``), so its commands stay within every motor's rating."""

    theta_max_deg: float | list[float] | None = None
    stroke_max_mm: list[float] | None = None
    n_sides: int = Field(16, ge=4, le=64)
    accel_max_rad_s2: float | None = Field(None, gt=0.0)
    accel_max_mm_s2: float | None = Field(None, gt=0.0)
    accel_from_motors: bool = True


class ControllerSection(_Section):
    """``type``: "qp" (ours) or "paper" (eq. 8-12); ``loop``: "open" or "closed";
    ``period_ms`` servo cycle (ms); qp: ``gain_1_s`` feedback gain K (1/s),
    ``max_correction_mm_s`` (mm/s), ``solver``, ``damping`` λ ((mm/s)² per (unit/s)²),
    ``smoothing`` μ, ``task_weight`` (1/(mm/s)²), ``centering`` c (weight of the pull of φ
    and the bending toward straight, per (rad/s)²) at ``centering_rate_per_s`` (1/s),
    ``lead`` (closed loop: command ahead by the expected tip response of [estimator]);
    paper: ``v_lim_mm_s`` (mm/s),
    ``threshold_mm`` (mm), ``pinv_damping`` λ, ``pinv_epsilon`` ε, ``feed_length_mm`` (mm of
    feed that J⁺ counts like one radian; 0 = unweighted)."""

    type: Literal["qp", "paper"] = "qp"
    loop: Literal["open", "closed"] = "closed"
    period_ms: float = Field(2.0, ge=0.1, le=100.0)
    gain_1_s: float = Field(25.0, gt=0.0, le=1000.0)
    max_correction_mm_s: float = Field(20.0, gt=0.0)
    solver: str = qp.DEFAULT_SOLVER
    damping: float = Field(1e-4, ge=0.0)
    smoothing: float = Field(1e-3, ge=0.0)
    task_weight: float = Field(1.0, gt=0.0)
    lead: bool = True
    centering: float = Field(1e-2, ge=0.0)
    centering_rate_per_s: float = Field(1.0, gt=0.0)
    v_lim_mm_s: float = Field(15.0, gt=0.0, le=1000.0)
    threshold_mm: float = Field(0.1, gt=0.0)
    pinv_damping: float = Field(1e-4, gt=0.0)
    pinv_epsilon: float = Field(1e-3, gt=0.0)
    feed_length_mm: float = Field(100.0, ge=0.0, le=10000.0)


class EstimatorSection(_Section):
    """Closed-loop correction filter: ``cutoff_hz`` (Hz), ``gate_mm`` outlier gate (mm);
    the expected tip response the measurement is compared with: ``plant_hz`` natural
    frequency (Hz, 0 = none), ``plant_damping`` ζ, ``actuator_tau_s`` motor lag (s);
    ``plant_hz_auto``: estimate it instead from the tip's static sag along ``gravity_dir``
    (the mounting; base frame) seen before the run, ω_n ≈ √(g/δ) (a spring-mass under
    gravity), within 1-20 Hz.

    ``identify``: identify the response online instead (ω_n, ζ, a delay and the static
    offset, from the commands and the tracker during the motion; an extended Kalman filter,
    service/control/identification.py), starting from ``plant_hz``/``plant_damping``;
    the lead and the Smith predictor use the identified model once it is trusted, and until
    then (or when it is lost) the fallback ``id_fallback``: "nominal" (the nominal
    ``plant_hz``/``plant_damping`` response, its lead and ``cutoff_hz``, as without
    identification) or "none" (the correction filter at ``fallback_cutoff_hz`` (Hz) against
    the lagged model, no lead); with "nominal" the model in use moves between the nominal
    and the trusted identified one through a first-order filter of ``id_blend_s`` (s).
    ``id_*``: the filter's
    tracker noise ``id_noise_mm`` (mm RMS per axis), process noise per frame
    (``id_q_omega_rel`` relative, ``id_q_zeta``, ``id_q_delay_ms`` ms, ``id_q_offset_mm``
    mm, ``id_q_offset_rate_mm_s`` mm/s), initial spread (``id_p0_omega_rel``,
    ``id_p0_zeta``, ``id_p0_delay_ms``; the delay is held at 0 by default, trusting the
    frames' timestamps: identified it trades off against ζ), the
    excitation threshold ``id_excite_fraction`` (× noise), and trust (``id_min_excited``
    frames, ``id_trust_rel_omega``, ``id_trust_zeta``, ``id_trust_residual`` × noise
    over ``id_residual_tau_s`` s). ``smooth_hz`` (Hz): the correction reaches the estimate
    through a critically damped second-order filter of this bandwidth (0: at once).
    ``hunt_rate_mm_s`` (mm/s; 0 = off): the hunting guard. When the smoothed correction's
    rate, RMS over ``hunt_window_s`` (s), exceeds it, the loop is taken to hunt around a
    lead it should not have, and from then on runs the "none" fallback (no lead, the
    correction at ``fallback_cutoff_hz`` against the lagged model); it looks from one window
    after the first sync and after every re-sync (a load). It acts only with ``identify``
    and ``smooth_hz`` > 0 on the QP law in closed loop (otherwise there is nothing to watch
    or switch, and it is off)."""

    cutoff_hz: float = Field(15.0, gt=0.0, le=1000.0)
    gate_mm: float = Field(3.0, gt=0.0)
    gate_reset_after: int = Field(6, ge=1)
    plant_hz: float = Field(3.5, ge=0.0, le=1000.0)
    plant_hz_auto: bool = False
    gravity_dir: list[float] = Field(default_factory=lambda: [0.0, -1.0, 0.0])
    plant_damping: float = Field(0.15, gt=0.0, le=5.0)
    actuator_tau_s: float = Field(0.015, ge=0.0, le=1.0)
    identify: bool = True
    fallback_cutoff_hz: float = Field(0.5, gt=0.0, le=1000.0)
    id_fallback: Literal["nominal", "none"] = "nominal"
    id_blend_s: float = Field(0.5, ge=0.0, le=600.0)
    smooth_hz: float = Field(20.0, ge=0.0, le=1000.0)
    hunt_rate_mm_s: float = Field(20.0, ge=0.0, le=10_000.0)
    hunt_window_s: float = Field(5.0, gt=0.0, le=600.0)
    id_noise_mm: float = Field(0.1, gt=0.0, le=10.0)
    id_q_omega_rel: float = Field(0.005, ge=0.0, le=1.0)
    id_q_zeta: float = Field(0.002, ge=0.0, le=1.0)
    id_q_delay_ms: float = Field(0.0, ge=0.0, le=100.0)
    id_q_offset_mm: float = Field(0.01, ge=0.0, le=10.0)
    id_q_offset_rate_mm_s: float = Field(1.0, ge=0.0, le=1000.0)
    id_p0_omega_rel: float = Field(0.5, gt=0.0, le=10.0)
    id_p0_zeta: float = Field(0.1, gt=0.0, le=10.0)
    id_p0_delay_ms: float = Field(0.001, gt=0.0, le=1000.0)
    id_excite_fraction: float = Field(0.5, gt=0.0, le=100.0)
    id_min_excited: int = Field(30, ge=1)
    id_trust_rel_omega: float = Field(0.1, gt=0.0, le=10.0)
    id_trust_zeta: float = Field(0.05, gt=0.0, le=10.0)
    id_trust_residual: float = Field(3.0, gt=0.0, le=1000.0)
    id_residual_tau_s: float = Field(1.0, gt=0.0, le=600.0)


class CompensationSection(_Section):
    """The motion calibration a real controller applies (the paper, §III.A): ``elongation``
    pre-stretches the bending sliders by the nominal model of the rods' axial compliance
    (drivers.sim.ActuationCompensation; nominal parameters only, so it is approximate on
    the true robot); ``backlash_mm`` the estimated play per bending slider (mm; 0
    disables), ``rate_mm_s`` how fast its offset may slew (mm/s), ``accel_mm_s2`` how fast
    that slew may start and stop (mm/s²; 0: at once); ``identify``: measure
    each slider's hysteresis with the tracker before the run (service.control.calibration) and
    compensate ``identify_fraction`` of it instead of ``backlash_mm``. ``law``: which flank
    of the play the offset assumes, "motion" (the direction of motion) or "force" (where
    the nominal model's rod force puts the carriage, for a tip load of ``load_g``, g, the
    load the experimenter says is hung: the controller's assumption, not the plant's; with
    ``force_share`` of the width following the force and the rest, the friction, the
    motion; service.control.compensation)."""

    elongation: bool = True
    backlash_mm: float = Field(0.0, ge=0.0, le=5.0)
    rate_mm_s: float = Field(2.0, gt=0.0)
    accel_mm_s2: float = Field(100.0, ge=0.0)
    identify: bool = False
    identify_fraction: float = Field(0.8, gt=0.0, le=1.0)
    law: Literal["motion", "force"] = "force"
    load_g: float = Field(0.0, ge=0.0, le=2000.0)
    force_share: float = Field(0.75, ge=0.0, le=1.0)

    @property
    def backlash_on(self) -> bool:
        """Whether a backlash offset is compensated (identified or given)."""
        return self.identify or self.backlash_mm > 0.0


class TrajectorySection(_Section):
    """``kind``: "cube" (the paper's), "waypoints" (a polyline) or "point" (a line to a point).
    ``edge_mm`` (mm), ``center_mm`` (mm, default on the feed axis), ``order`` (vertex indices),
    ``dwell_s`` (s), ``v_max_mm_s`` (mm/s), ``a_max_mm_s2`` (mm/s²), ``j_max_mm_s3`` (mm/s³),
    ``waypoints_mm`` or ``file`` (TOML/CSV) for waypoints, ``target_mm`` for a point."""

    kind: Literal["cube", "waypoints", "point"] = "cube"
    edge_mm: float = Field(80.0, gt=0.0, le=500.0)
    center_mm: list[float] | None = None
    order: list[int] | None = None
    dwell_s: float = Field(0.0, ge=0.0)
    v_max_mm_s: float = Field(10.0, gt=0.0, le=500.0)
    a_max_mm_s2: float = Field(100.0, gt=0.0)
    j_max_mm_s3: float = Field(1000.0, gt=0.0)
    waypoints_mm: list[list[float]] | None = None
    file: str | None = None
    target_mm: list[float] | None = None


class SafetySection(_Section):
    """See service.control.safety.SafetyParams: ``stale_hold_ms``, ``stale_fault_ms`` (ms),
    ``stale_action`` ("pause" | "fault"), ``max_tracking_error_mm`` (mm), overrun window;
    the hold monitor: ``hold_max_ms`` (ms) one hold at most this long, ``hold_duty_max``
    (0-1) of the last ``hold_window_s`` (s) held at most; ``tracker_latency_max_ms`` (ms)
    capture-to-loop latency of the tracker's frames; ``solver_error_fault_count`` (cycles)
    failed controller steps in a row → FAULT. The tracking error faults above
    ``max_tracking_error_mm`` only when it has not fallen over ``tracking_error_grace_ms``
    (ms) above it, at once above ``tracking_error_hard_mm`` (mm); a runaway (the tip not
    making the commanded motion: a reversed motor, a slipped transmission) faults when over
    ``runaway_window_ms`` (ms; 0 = off) the model moved ``runaway_min_motion_mm`` (mm) and
    the tip fell behind or went against it by ``runaway_min_mm`` (mm) and 0.8 of the motion;
    a motor that does not follow its setpoints (its encoder off the motors' nominal
    response to what was sent, a lag of [estimator] ``actuator_tau_s`` held to the motors'
    rated speed and acceleration, by more than ``motor_following_mm`` (mm;
    ``motor_following_rad`` rad for the rotation) plus ``motor_following_lag_ms`` (ms) of
    its speed, on ``motor_following_cycles`` readings in a row; 0 = off) faults."""

    stale_hold_ms: float = Field(50.0, gt=0.0)
    stale_fault_ms: float = Field(500.0, gt=0.0)
    stale_action: Literal["pause", "fault"] = "pause"
    max_tracking_error_mm: float = Field(15.0, gt=0.0)
    overrun_window: int = Field(50, ge=1)
    overrun_fault_count: int = Field(10, ge=1)
    hold_max_ms: float = Field(500.0, gt=0.0)
    hold_window_s: float = Field(2.0, gt=0.0, le=600.0)
    hold_duty_max: float = Field(0.5, gt=0.0, le=1.0)
    tracker_latency_max_ms: float = Field(40.0, gt=0.0)
    solver_error_fault_count: int = Field(25, ge=1)
    tracking_error_grace_ms: float = Field(200.0, ge=0.0, le=10_000.0)
    tracking_error_hard_mm: float = Field(45.0, gt=0.0)
    runaway_window_ms: float = Field(0.0, ge=0.0, le=10_000.0)
    runaway_min_motion_mm: float = Field(0.3, ge=0.0)
    runaway_min_mm: float = Field(1.0, ge=0.0)
    motor_following_mm: float = Field(0.02, gt=0.0, le=100.0)
    motor_following_rad: float = Field(0.002, gt=0.0, le=1.0)
    motor_following_lag_ms: float = Field(50.0, gt=0.0, le=1000.0)
    motor_following_cycles: int = Field(3, ge=0, le=10_000)


FaultKind = Literal[
    "tracker_dropout",
    "tracker_outliers",
    "load",
    "latency",
    "link_loss",
    "motor_reversed",
    "transmission_slip",
]


#: What each fault kind takes: (needs ``value``, its range and unit, needs ``duration_s``).
FAULT_FIELDS: dict[str, tuple[tuple[float, float, str] | None, bool]] = {
    "tracker_dropout": (None, True),
    "tracker_outliers": ((0.0, 1.0, "rate per frame"), True),
    "load": ((0.0, 2000.0, "g"), False),
    "latency": ((0.0, 1000.0, "ms"), False),
    "link_loss": (None, False),
    "motor_reversed": ((0.0, 5.0, "motor index"), False),
    "transmission_slip": ((2.0, 5.0, "slider motor index"), False),
}


class FaultEvent(_Section):
    """A timed event at ``t_s`` (s after the trajectory starts, i.e. after the loop is
    enabled; a motion calibration and the tracker sync before it do not count):
    "tracker_dropout" for ``duration_s``; "tracker_outliers" at rate ``value`` (0-1) for
    ``duration_s``; "load": tip mass ``value`` g (0-2000) from then on; "latency": tracker
    latency ``value`` ms (0-1000) from then on; "link_loss": the actuator link dies;
    "motor_reversed": motor ``value`` (0-5, an integer) turns the wrong way from then on;
    "transmission_slip": slider ``value`` (2-5)'s transmission slips from then on (its
    motor turns, its rods stay)."""

    t_s: float = Field(ge=0.0)
    kind: FaultKind
    value: float | None = None
    duration_s: float | None = Field(None, gt=0.0)

    @model_validator(mode="after")
    def _fields_of_the_kind(self) -> FaultEvent:
        value_range, needs_duration = FAULT_FIELDS[self.kind]
        if value_range is None and self.value is not None:
            raise ValueError(f"value: a {self.kind!r} fault takes no value, got {self.value!r}")
        if value_range is not None:
            lo, hi, unit = value_range
            if self.value is None:
                raise ValueError(f"value: a {self.kind!r} fault needs a value ({unit})")
            if not lo <= self.value <= hi:
                raise ValueError(
                    f"value: a {self.kind!r} fault's value must be in [{lo:g}, {hi:g}] {unit}, "
                    f"got {self.value!r}"
                )
        if self.kind in ("motor_reversed", "transmission_slip") and self.value is not None:
            if self.value != int(self.value):
                raise ValueError(f"value: a {self.kind!r} fault's motor index must be an integer")
        if needs_duration and self.duration_s is None:
            raise ValueError(f"duration_s: a {self.kind!r} fault needs a duration (s)")
        if not needs_duration and self.duration_s is not None:
            raise ValueError(
                f"duration_s: a {self.kind!r} fault is a step, it takes no duration "
                f"(got {self.duration_s!r})"
            )
        return self


class FixtureSection(_Section):
    """One virtual fixture (qp.fixtures, docs/fixtures.md): ``name`` (unique, no ':');
    ``kind``: "half_space" (``point_mm`` and ``normal`` into the forbidden side), "box"
    (``center_mm``, ``half_size_mm``), "polytope" (``normals`` and ``offsets_mm``: the
    region N p ≤ b, mm), "sphere" (``center_mm``, ``radius_mm``) or "tube" (``path_mm``, a
    polyline of ≥ 2 points, ``radius_mm``, ``n_sides`` of the inscribed polygon); ``side``
    "forbidden" or "safe" (box, polytope, sphere; a half_space is forbidden, a tube safe);
    ``points``: body points or groups ("tip", "seg1", "gap", "seg2", "backbone", or names
    like "seg1_4"); ``margin_mm``: the rows keep this far from the boundary (mm; 0.25 mm
    covers the backbone between its samples, kinematics/body.py); ``ramp_s`` its margin-ramp
    time (s; none: the joint rows' 50 ms). Geometry in the base frame, mm."""

    name: str = Field(min_length=1, max_length=64)
    kind: Literal["half_space", "box", "polytope", "sphere", "tube"]
    side: Literal["forbidden", "safe"] | None = None
    points: str | list[str] = "tip"
    margin_mm: float = Field(0.25, ge=0.0, le=50.0)
    point_mm: list[float] | None = Field(None, min_length=3, max_length=3)
    normal: list[float] | None = Field(None, min_length=3, max_length=3)
    center_mm: list[float] | None = Field(None, min_length=3, max_length=3)
    half_size_mm: list[float] | None = Field(None, min_length=3, max_length=3)
    radius_mm: float | None = Field(None, gt=0.0, le=1000.0)
    normals: list[list[float]] | None = Field(None, min_length=1, max_length=32)
    offsets_mm: list[float] | None = Field(None, min_length=1, max_length=32)
    path_mm: list[list[float]] | None = Field(None, min_length=2, max_length=1000)
    n_sides: int = Field(8, ge=3, le=64)
    ramp_s: float | None = Field(None, gt=0.0, le=10.0)

    @model_validator(mode="after")
    def _geometry(self) -> FixtureSection:
        self.to_fixture()  # every geometric check, with the field named
        return self

    def to_fixture(self) -> qp.fixtures.Fixture:
        """The qp fixture this section describes (ValueError names the field)."""
        F = qp.fixtures.Fixture
        pts = self.points if isinstance(self.points, str) else tuple(self.points)
        if self.kind in ("half_space", "tube"):
            need = "forbidden" if self.kind == "half_space" else "safe"
            if self.side not in (None, need):
                raise ValueError(f"side: a {self.kind} is always {need}")
            side = need
        elif self.side is None:
            raise ValueError(f"side: a {self.kind} needs side = 'forbidden' or 'safe'")
        else:
            side = self.side
        if self.kind == "box":
            if self.center_mm is None or self.half_size_mm is None:
                raise ValueError("center_mm: a box needs center_mm and half_size_mm")
            return F.box(
                self.name,
                side,  # type: ignore[arg-type]
                pts,  # type: ignore[arg-type]
                self.center_mm,
                self.half_size_mm,
                self.margin_mm,
                self.ramp_s,
            )
        return F(
            self.name,
            self.kind,
            side,  # type: ignore[arg-type]
            pts,  # type: ignore[arg-type]
            self.margin_mm,
            self.n_sides,
            self.ramp_s,
            point_mm=None if self.point_mm is None else tuple(self.point_mm),
            normal=None if self.normal is None else tuple(self.normal),
            normals=None if self.normals is None else tuple(tuple(n) for n in self.normals),
            offsets_mm=None if self.offsets_mm is None else tuple(self.offsets_mm),
            center_mm=None if self.center_mm is None else tuple(self.center_mm),
            radius_mm=self.radius_mm,
            path_mm=None if self.path_mm is None else tuple(tuple(p) for p in self.path_mm),
        )


def check_fixture_names(fixtures: list[FixtureSection]) -> None:
    """Fixture names are unique (a row's name says which fixture bound)."""
    names = [f.name for f in fixtures]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"fixtures: names must be unique, repeated {dup}")


class TelemetrySection(_Section):
    """``rrd``: write a recording to this file; ``spawn``: open a viewer; ``serve``: serve a
    stream for a viewer to connect to (``serve_port``, on localhost); ``shape_rate_hz`` (Hz)
    the rate of the backbone shapes; ``queue_size`` (records) the bound of the queue
    between the loop and the logger thread (docs/telemetry.md)."""

    rrd: str | None = None
    spawn: bool = False
    serve: bool = False
    spawn_port: int = Field(9876, ge=1, le=65535)
    serve_port: int = Field(9877, ge=1, le=65535)
    shape_rate_hz: float = Field(10.0, gt=0.0, le=1000.0)
    queue_size: int = Field(8192, ge=1)


class HardwareSection(_Section):
    """Run on hardware (or on ``contiq emulate``) instead of the built-in simulator.
    ``board`` the motor board, ``"udp://HOST:PORT"``; ``tracker`` the NDI Vega,
    ``"ndi://HOST[:PORT]"`` (port 8765 by default; required for a closed loop); ``rom``
    the base marker's tool definition file (path, relative to the working directory);
    ``link_timeout_ms`` no board telemetry for this long → FAULT (ms);
    ``connect_timeout_s`` how long to wait for both devices at start-up (s);
    ``tracker_latency_ms`` the Vega's processing latency (ms); ``board_watchdog_ms`` how long
    the board goes without a command before it holds the motors and latches WATCHDOG (ms;
    the board never makes it shorter than 2 declared servo periods; well above the host's
    worst wake-up lateness: a 2 ms loop on a busy machine was seen 1.5-3.4 ms late at
    p99.9, which the old 3-period watchdog of 6 ms tripped on); ``marker_from_base_rotvec_rad``
    / ``marker_from_base_mm`` the registration marker ← manipulator base (rotation vector,
    rad; translation, mm), by default the [tracker] section's nominal values."""

    board: str
    tracker: str | None = None
    rom: str | None = None
    link_timeout_ms: float = Field(100.0, gt=0.0, le=10_000.0)
    connect_timeout_s: float = Field(5.0, gt=0.0, le=600.0)
    tracker_latency_ms: float = Field(14.0, ge=0.0, le=1000.0)
    board_watchdog_ms: float = Field(20.0, ge=0.1, le=10_000.0)
    marker_from_base_rotvec_rad: list[float] | None = None
    marker_from_base_mm: list[float] | None = None


class RegistrationSection(_Section):
    """The registration the controller assumes on the simulator, marker ← manipulator base
    (``contiq calibrate registration`` writes it; on hardware it goes to [hardware]):
    ``marker_from_base_rotvec_rad`` rotation vector (rad), ``marker_from_base_mm``
    translation (mm); ``residual_rms_mm`` the fit's residual (mm, for the record)."""

    marker_from_base_rotvec_rad: list[float]
    marker_from_base_mm: list[float]
    residual_rms_mm: float | None = None

    @field_validator("marker_from_base_rotvec_rad", "marker_from_base_mm")
    @classmethod
    def _three(cls, v: list[float]) -> list[float]:
        if len(v) != 3:
            raise ValueError(f"must have 3 values, got {len(v)}")
        return v


def _phantom_drawing() -> list[list[float]]:
    # The eight corners of a 100 mm cube around the paper's cube centre (0, 0, 205) mm:
    # the divots span the work volume, so a tracker error ε turns the fit by ~ε/100 mm
    # rad and moves the registration at the tip by about as much as at a divot.
    return [
        [sx * 50.0, sy * 50.0, 205.0 + sz * 50.0]
        for sx in (-1.0, 1.0)
        for sy in (-1.0, 1.0)
        for sz in (-1.0, 1.0)
    ]


class PhantomSection(_Section):
    """The registration phantom for ``contiq calibrate registration --method fiducials``: a
    rigid part seated on the base's dowel pins, with divots at ``fiducials_mm`` (N×3, the
    base frame, mm, N ≥ 4, from its drawing) that a tracked pointer touches in turn, held
    ``hold_s`` s in each (s). Default: the corners of a 100 mm cube around the cube centre."""

    fiducials_mm: list[list[float]] = Field(default_factory=_phantom_drawing)
    hold_s: float = Field(1.0, gt=0.0, le=60.0)

    @field_validator("fiducials_mm")
    @classmethod
    def _points(cls, v: list[list[float]]) -> list[list[float]]:
        if len(v) < 4:
            raise ValueError(f"needs at least 4 divots, got {len(v)}")
        for i, p in enumerate(v):
            if len(p) != 3:
                raise ValueError(f"divot {i} must have 3 values (x, y, z mm), got {len(p)}")
            if not all(math.isfinite(x) for x in p):
                raise ValueError(f"divot {i} must be finite, got {p!r}")
        return v


class Scenario(_Section):
    version: int = SCHEMA_VERSION
    name: str = "scenario"
    seed: int = 0
    settle_s: float = Field(1.0, ge=0.0, le=600.0)
    max_duration_s: float = Field(900.0, gt=0.0)
    manipulator: dict[str, Any] = Field(default_factory=dict)
    limits: LimitsSection = Field(default_factory=LimitsSection)
    controller: ControllerSection = Field(default_factory=ControllerSection)
    estimator: EstimatorSection = Field(default_factory=EstimatorSection)
    compensation: CompensationSection = Field(default_factory=CompensationSection)
    trajectory: TrajectorySection = Field(default_factory=TrajectorySection)
    plant: dict[str, Any] = Field(default_factory=dict)
    tracker: dict[str, Any] = Field(default_factory=dict)
    safety: SafetySection = Field(default_factory=SafetySection)
    faults: list[FaultEvent] = Field(default_factory=list)
    fixtures: list[FixtureSection] = Field(default_factory=list, max_length=32)
    telemetry: TelemetrySection = Field(default_factory=TelemetrySection)
    hardware: HardwareSection | None = None
    registration: RegistrationSection | None = None
    phantom: PhantomSection = Field(default_factory=PhantomSection)

    @model_validator(mode="after")
    def _faults_apart(self) -> Scenario:
        """Two faults of one kind must not overlap: the end of one would cancel the other
        (dropouts, outlier bursts), or two steps at one time leave the outcome to the order."""
        by_kind: dict[str, list[tuple[float, float, int]]] = {}
        for i, ev in enumerate(self.faults):
            end = ev.t_s + (ev.duration_s or 0.0)
            by_kind.setdefault(ev.kind, []).append((ev.t_s, end, i))
        for kind, spans in by_kind.items():
            spans.sort()
            for (t0, e0, i0), (t1, _, i1) in itertools.pairwise(spans):
                if t1 < e0 or t1 == t0:
                    raise ValueError(
                        f"faults[{i1}] ({kind} at {t1:g} s) overlaps faults[{i0}] "
                        f"({kind} {t0:g}-{e0:g} s): faults of one kind must not overlap"
                    )
        return self

    @model_validator(mode="after")
    def _fixture_names(self) -> Scenario:
        check_fixture_names(self.fixtures)
        return self

    @field_validator("version")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != SCHEMA_VERSION:
            raise ValueError(
                f"unsupported scenario version {v} (this contiq reads {SCHEMA_VERSION})"
            )
        return v


def validation_message(
    exc: ValidationError,
    heading: str,
    prefix: str = "",
    drop: Callable[[str], bool] | None = None,
    secrets: tuple[str, ...] = (),
) -> str:
    """``heading:`` and one indented line per error, ``a.b.c: msg (got x)``: the field's
    dotted path (after ``prefix``, the section the validated model is), the reason, the value.

    ``drop`` leaves location parts out (pydantic appends a union member's name to the path,
    which the user never wrote). An error of the whole document has no path: its reason alone
    (its input would be the whole document). The input of a field named in ``secrets`` (a
    token) is never shown.
    """
    lines = []
    for err in exc.errors():
        loc = [str(p) for p in err["loc"]]
        if drop is not None:
            loc = [p for p in loc if not drop(p)]
        msg = str(err["msg"]).removeprefix("Value error, ")
        # A section's own check names the field it refused ("value: ..."): add it to the
        # path, so the message points at faults.2.value, not at faults.2.
        head, sep, rest = msg.partition(": ")
        if sep and head.isidentifier() and err["type"] == "value_error":
            loc.append(head)
            msg = rest
        path = ".".join([prefix, *loc] if prefix else loc)
        if not path:
            lines.append(msg)
            continue
        # Our own checks quote the value they refused; a whole section's input is noise.
        hidden = err["type"] == "value_error" or (bool(loc) and loc[0] in secrets)
        got = "" if hidden else f" (got {err.get('input')!r})"
        lines.append(f"{path}: {msg}{got}")
    return f"{heading}:\n  " + "\n  ".join(lines)


def format_validation(exc: ValidationError, source: str) -> ScenarioError:
    """A scenario's validation error, naming every bad field."""
    return ScenarioError(validation_message(exc, f"{source}: invalid scenario"))


def read_toml(
    path: Path, what: str = "scenario file", error: type[ValueError] = ScenarioError
) -> dict[str, Any]:
    """The TOML document at ``path``; a missing or malformed file raises ``error`` naming the
    file (``what`` says which kind was asked for)."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None


def parse_value(text: str) -> Any:
    """A ``--set`` value as TOML (numbers, booleans, strings, arrays); bare words are strings."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``path.to.field=value`` overrides to raw scenario data (a deep copy)."""
    import copy

    out = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ScenarioError(f"--set {item!r}: expected path.to.field=value")
        path, _, raw = item.partition("=")
        keys = [k for k in path.strip().split(".") if k]
        if not keys:
            raise ScenarioError(f"--set {item!r}: empty field path")
        node = out
        for k in keys[:-1]:
            nxt = node.setdefault(k, {})
            if not isinstance(nxt, dict):
                raise ScenarioError(f"--set {item!r}: {k} is not a section")
            node = nxt
        node[keys[-1]] = parse_value(raw.strip())
    return out
