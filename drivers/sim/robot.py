"""The simulated robot behind the driver interfaces, in lock-step or wall-clock time.

``SimulatedRobot`` owns the true plant and the tracker model and exposes

* ``link``: an :class:`~drivers.interfaces.ActuatorLink` (setpoints in, encoder positions
  out),
* ``tracker``: a :class:`~drivers.interfaces.Tracker` (what an NDI Vega would give),
* ``clock``: a :class:`~drivers.interfaces.Clock` in simulated time, whose
  ``sleep_until(t)`` integrates the plant to t,
* ``truth()``: the true state for metrics, never shown to a controller.

All public methods take one re-entrant lock, so :class:`RealtimeRunner` can advance the
plant to the wall clock from a background thread while a controller uses the link and
the tracker from another.

Seeding: one ``numpy.random.SeedSequence(seed)`` is split into independent streams for the
manufacturing draw and for each tracker component, so the same seed gives the same run.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.interfaces import N_MOTORS, LinkError, MotorState, TrackerSample
from drivers.sim.params import PlantParams, TrackerParams
from drivers.sim.plant import Plant, TrueGeometry, base_pose, realise_geometry
from drivers.sim.tracker import SimTracker
from kinematics import ManipulatorParams

Array = NDArray[np.float64]


class Truth:
    """The true state at ``t_s`` (base frame = the nominal manipulator base frame, mm).

    A snapshot evaluated on first access (later steps of the plant do not change it):
    ``tip_mm`` the tracked sphere; ``tip_static_mm`` where the tip would be at static
    equilibrium (the difference is the ringing); ``motors_encoder`` what the encoders read;
    ``motors_actual`` after the transmission (sliders after backlash and friction);
    ``bending_rad`` [u1x, u1y, u2x, u2y], the sum of each segment's sub-arc bending
    vectors; ``shape_rad`` (n_arcs, 2) the sub-arc bending vectors; ``backbone_mm`` (N, 3)
    the true centreline from the segment-1 base to the tip; ``tip_load_g``.
    """

    __slots__ = (
        "__dict__",
        "_corr",
        "_m",
        "_out",
        "_plant",
        "_tip",
        "_tip_mm",
        "_transforms",
        "_w",
        "_weq",
        "t_s",
        "tip_load_g",
    )

    def __init__(self, plant: Plant, t_s: float) -> None:
        self._plant = plant
        self.t_s = t_s
        self.tip_load_g = plant.load_g
        # The plant rebinds (never mutates) these arrays each step: references suffice.
        self._w = plant.w_dyn
        self._weq = plant.w_eq
        # An observer's linearisation: taking a snapshot (or not) never changes the plant's
        # later tips, nor the tracker's frames.
        self._tip = plant.tip_terms(plant.w_dyn, observer=True)
        self._corr = plant._corr
        self._transforms = plant._transforms
        self._m = plant.transmission._m.tolist()
        self._out = list(plant.transmission.output_list())
        self._tip_mm: Array | None = None

    @property
    def tip_mm(self) -> Array:
        # Cached by hand: read every cycle by the runner, where functools.cached_property's
        # per-instance lock would cost more than the tip itself.
        if self._tip_mm is None:
            self._tip_mm = self._plant.tip_world(*self._tip, self._corr, self._out[0], self._out[1])
        return self._tip_mm

    @cached_property
    def _pose(self) -> tuple[Array, Array]:
        return base_pose(self._plant.geo, self._out[0], self._out[1])

    @cached_property
    def motors_encoder(self) -> Array:
        return np.array(self._m)

    @cached_property
    def motors_actual(self) -> Array:
        return np.array(self._out)

    @cached_property
    def shape_rad(self) -> Array:
        return self._w.reshape(-1, 2)

    @cached_property
    def bending_rad(self) -> Array:
        K = self._plant.K
        w = self.shape_rad
        return np.r_[w[:K].sum(axis=0), w[K:].sum(axis=0)]

    @cached_property
    def tip_static_mm(self) -> Array:
        R, t = self._pose
        p = self._plant.chain.stations(self._weq.reshape(-1, 2))[-1] + self._corr
        return R @ p + t

    @cached_property
    def backbone_mm(self) -> Array:
        R, t = self._pose
        plant = self._plant
        pts = plant.apply_transforms(
            self._transforms, plant.chain.centreline(self.shape_rad), plant.centreline_index()
        )
        return pts @ R.T + t


def _as_motor_vector(values: ArrayLike, name: str) -> Array:
    arr = np.asarray(values, dtype=float)
    if arr.shape != (N_MOTORS,):
        raise ValueError(f"{name} must have shape ({N_MOTORS},), got {arr.shape}")
    return arr


def _all_within_1e300(values: list[float]) -> bool:
    """Whether every value lies strictly within ±1e300 (False for NaN or ±inf)."""
    for v in values:
        if not -1e300 < v < 1e300:
            return False
    return True


class SimLink:
    """ActuatorLink of the simulator. A non-finite setpoint latches a fault (as a motor
    board would) and is not applied; after :meth:`close` every call raises LinkError."""

    def __init__(self, robot: SimulatedRobot) -> None:
        self._robot = robot
        self._closed = False
        self._fault: str | None = None
        self._seq = -1

    def send_setpoints(self, positions: NDArray[np.float64], t_s: float) -> None:
        if self._closed:
            raise LinkError("simulated link is closed")
        arr = _as_motor_vector(positions, "positions")
        vals = arr.tolist()
        with self._robot.lock:
            # A setpoint whose sum is not finite latches the fault. Six values each within
            # ±1e300 always have a finite sum, which settles the common case without numpy.
            if not _all_within_1e300(vals) and not math.isfinite(float(arr.sum())):
                self._fault = f"non-finite setpoint {vals!r} at t = {t_s!r} s"
                return
            self._robot.plant.transmission.set_setpoint_list(vals)
            self._seq += 1

    def read_state(self) -> MotorState:
        if self._closed:
            raise LinkError("simulated link is closed")
        with self._robot.lock:
            return MotorState(
                positions=self._robot.plant.transmission.m,
                timestamp_s=self._robot.t_s,
                fault=self._fault,
                last_command_seq=self._seq,
            )

    def close(self) -> None:
        self._closed = True


class SimTrackerLink:
    """Tracker interface of the simulator (the newest visible frame)."""

    def __init__(self, robot: SimulatedRobot) -> None:
        self._robot = robot
        self._closed = False

    @property
    def marker_from_base_nominal(self) -> Array:
        """The registration the controller is given (4×4, marker ← base)."""
        return self._robot.tracker_model.marker_from_base_nominal.copy()

    def latest(self) -> TrackerSample | None:
        if self._closed:
            raise LinkError("simulated tracker is closed")
        with self._robot.lock:
            return self._robot.tracker_model.latest()

    def close(self) -> None:
        self._closed = True


class SimClock:
    """Lock-step simulated time: ``sleep_until(t)`` integrates the plant to t."""

    def __init__(self, robot: SimulatedRobot) -> None:
        self._robot = robot

    def now_s(self) -> float:
        return self._robot.t_s

    def sleep_until(self, t_s: float) -> None:
        self._robot.advance_to(t_s)


class SimulatedRobot:
    """The plant + tracker behind the driver interfaces (see the module docstring).

    ``nominal`` are the controller's parameters; the true plant differs from them as drawn
    from ``plant``'s tolerances with ``seed``. ``initial_motors`` (6,) motor coordinates,
    default the straight pose at the home feed. The plant starts at rest in equilibrium.
    """

    def __init__(
        self,
        nominal: ManipulatorParams,
        plant: PlantParams | None = None,
        tracker: TrackerParams | None = None,
        seed: int = 0,
        initial_motors: ArrayLike | None = None,
    ) -> None:
        plant = PlantParams() if plant is None else plant
        tracker = TrackerParams() if tracker is None else tracker
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.nominal = nominal
        self.plant_params = plant
        self.tracker_params = tracker
        self.seed = int(seed)
        if initial_motors is None:
            m0 = np.array([0.0, nominal.d_home_mm, 0.0, 0.0, 0.0, 0.0])
        else:
            m0 = _as_motor_vector(initial_motors, "initial_motors")
            if not np.all(np.isfinite(m0)):
                raise ValueError(f"initial_motors must be finite, got {m0.tolist()!r}")
        s_geo, s_tracker = np.random.SeedSequence(self.seed).spawn(2)
        self.geometry: TrueGeometry = realise_geometry(nominal, plant, np.random.default_rng(s_geo))
        self.lock = threading.RLock()
        self.plant = Plant(nominal, plant, self.geometry, m0)
        self.tracker_model = SimTracker(tracker, s_tracker)
        self.t_s = 0.0
        self.link = SimLink(self)
        self.tracker = SimTrackerLink(self)
        self.clock = SimClock(self)
        self._acquire_due()

    # --- time ------------------------------------------------------------------------

    def _acquire_due(self) -> None:
        tm = self.tracker_model
        while tm.next_acquisition_s() <= self.t_s + 1e-12:
            tm.acquire(tm.next_acquisition_s(), self.plant.tip_mm())
        tm.deliver(self.t_s)

    def advance_to(self, t_s: float) -> None:
        """Integrate the plant (and the tracker) to time ``t_s`` (no-op if in the past)."""
        if not math.isfinite(t_s):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        with self.lock:
            dt_max = self.plant_params.max_step_s
            tm = self.tracker_model
            plant = self.plant
            now = self.t_s
            while now < t_s - 1e-12:
                t_acq = tm.next_acquisition_s()
                t_next = min(t_s, now + dt_max, t_acq)
                if t_next - now < 1e-9:
                    t_next = min(t_s, now + dt_max)
                plant.step(t_next - now)
                self.t_s = plant.t_s = now = t_next
                if t_acq <= now + 1e-12:
                    self._acquire_due()
                else:  # what _acquire_due does when no frame is due
                    tm.deliver(now)
            self.t_s = max(now, t_s)

    # --- registration phantom --------------------------------------------------------

    def touch_fiducials(self, drawing_mm: ArrayLike, hold_s: float) -> Array:
        """A tracked pointer held ``hold_s`` s in each divot of a registration phantom
        whose drawing puts the divots at ``drawing_mm`` (N×3, base frame, mm): the
        averaged pointer positions in the base-marker frame (N×3, mm). The divots lie
        within ``phantom_tol_mm`` per axis of the drawing (drawn once per seed and
        drawing, from a stream of their own). The arm does not move."""
        pts = np.asarray(drawing_mm, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise ValueError(f"drawing_mm must be N×3 finite values, got shape {pts.shape}")
        s_phantom = np.random.SeedSequence(self.seed).spawn(3)[2]
        rng = np.random.default_rng(s_phantom)
        tol = self.plant_params.phantom_tol_mm
        true = pts + tol * rng.uniform(-1.0, 1.0, pts.shape)
        with self.lock:
            return np.array([self.tracker_model.pointer_mm(f, hold_s) for f in true])

    # --- truth and faults ------------------------------------------------------------

    def truth(self) -> Truth:
        """The true state now (for metrics and telemetry; never for a controller)."""
        with self.lock:
            return Truth(self.plant, self.t_s)

    def set_tip_load_g(self, grams: float) -> None:
        """Hang (or remove) a tip mass now, in grams; the tip then rings toward its new
        equilibrium."""
        with self.lock:
            self.plant.set_load_g(float(grams))

    def set_tracker_latency_s(self, latency_s: float) -> None:
        if not (math.isfinite(latency_s) and 0.0 <= latency_s <= 1.0):
            raise ValueError(f"latency_s must be in [0, 1] s, got {latency_s!r}")
        with self.lock:
            self.tracker_model.latency_s = float(latency_s)

    def set_tracker_occluded(self, occluded: bool) -> None:
        with self.lock:
            self.tracker_model.occluded = bool(occluded)

    def set_tracker_outlier_rate(self, rate: float) -> None:
        if not (math.isfinite(rate) and 0.0 <= rate <= 1.0):
            raise ValueError(f"outlier rate must be in [0, 1], got {rate!r}")
        with self.lock:
            self.tracker_model.outlier_rate = float(rate)

    def set_motor_reversed(self, motor: int) -> None:
        """Timed fault: motor ``motor`` (0-5) turns the wrong way from now on."""
        with self.lock:
            self.plant.transmission.set_reversed(int(motor))

    def set_transmission_slipped(self, slider: int) -> None:
        """Timed fault: slider ``slider`` (2-5)'s transmission slips from now on (the motor
        turns, the rods stay)."""
        with self.lock:
            self.plant.transmission.set_slipped(int(slider))

    def describe(self) -> dict[str, Any]:
        """The true (drawn) parameters as plain numbers, for logs and reports."""
        g = self.geometry
        return {
            "L1_mm": g.L1_mm,
            "Ln_mm": g.Ln_mm,
            "L2_mm": g.L2_mm,
            "Lg_mm": g.Lg_mm,
            "r1_mm": g.r1_mm,
            "r2_mm": g.r2_mm,
            "E_GPa": g.E_GPa,
            "base_offset_mm": g.base_t.tolist(),
            "backlash_mm": g.backlash_mm.tolist(),
            "slider_zero_mm": g.slider_zero_mm.tolist(),
            "rod_stiffness_N_mm": sorted(set(np.round(self.plant.k_axial, 3).tolist())),
            "natural_frequency_hz": self.plant.omega / (2.0 * math.pi),
        }


class _RealtimeClock:
    def __init__(self, runner: RealtimeRunner) -> None:
        self._runner = runner

    def now_s(self) -> float:
        return self._runner.wall_s()

    def sleep_until(self, t_s: float) -> None:
        while True:
            remaining = t_s - self.now_s()
            if remaining <= 0.0:
                return
            time.sleep(max(remaining - 0.0003, 0.0) if remaining > 0.0005 else 0.0)


class RealtimeRunner:
    """Steps a :class:`SimulatedRobot` to the wall clock at ``rate_hz`` in a thread.

    Use ``runner.clock`` (wall time, zero at :meth:`start`, offset by the robot's time
    then) as the loop's clock; the robot's link and tracker are thread-safe. :meth:`stop`
    joins the thread; the runner is also a context manager.
    """

    def __init__(
        self,
        robot: SimulatedRobot,
        rate_hz: float = 500.0,
        around_step: Callable[[], None] | None = None,
    ) -> None:
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 10000.0):
            raise ValueError(f"rate_hz must be in [1, 10000], got {rate_hz!r}")
        self.robot = robot
        # Called by the stepping thread before and after each step (an emulator's mailbox).
        self.around_step = around_step
        self.period_s = 1.0 / rate_hz
        self.clock = _RealtimeClock(self)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0_wall = 0.0
        self._t0_sim = robot.t_s
        self.error: BaseException | None = None
        self.overruns = 0

    def wall_s(self) -> float:
        return self._t0_sim + (time.perf_counter() - self._t0_wall)

    def start(self) -> RealtimeRunner:
        if self._thread is not None:
            raise RuntimeError("RealtimeRunner already started")
        self._t0_sim = self.robot.t_s
        self._t0_wall = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name="contiq-sim", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        next_t = self.wall_s()
        try:
            around = self.around_step
            while not self._stop.is_set():
                if around is not None:
                    around()
                self.robot.advance_to(self.wall_s())
                if around is not None:
                    around()
                next_t += self.period_s
                delay = next_t - self.wall_s()
                if delay > 0.0:
                    self._stop.wait(delay)
                else:
                    self.overruns += 1
                    next_t = self.wall_s()
        except BaseException as exc:  # surfaced to the owner through .error
            self.error = exc

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def __enter__(self) -> RealtimeRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
