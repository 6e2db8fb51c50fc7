"""Motors and bending-slider transmission: lag, velocity/acceleration limits, backlash,
friction hysteresis.

Per motor j (motor coordinates of drivers/interfaces.py) with setpoint s_j:

* a first-order lag, exactly discretised over a step dt: the velocity that would close
  the error with time constant τ, v* = (s - m)(1 - e^{-dt/τ})/dt, clipped to the speed
  limit and to v_prev ± a_max dt (acceleration limit); m ← m + v dt. m is what the
  encoder reads.
* bending sliders only (motors 2-5; the paper: "the backlashes only existed in the
  transmission for the bending motors"): the slider carriage c sits in a play of full width
  b around the motor, c ∈ [m - b/2, m + b/2]. Two laws for where it sits (docs/plant.md,
  "Transmission"):

  - ``"dead_zone"`` (default): the carriage is loaded by the rods. With F the net rod force
    on it (N, + pushes it toward +) and K its stiffness (N/mm, the arm relaxing), it moves
    toward its force-free position only while |F| exceeds the guide's Coulomb friction
    f_g = f₀ + μ_g L (L the rod load it carries, N) plus a viscous part c_v ċ, and a flank
    of the play stops it. Quasi-statically c = m + dz(c_free - m) with dz the dead zone of
    half-width b/2: a preloaded play stays closed through a motor reversal and is crossed
    where the rod force changes sign.
  - ``"play"``: the kinematic play operator c ← clip(c, m - b/2, m + b/2) (the first plant;
    kept for comparison): it opens at every motor reversal whatever the load.

  Then friction hysteresis in the rods' channels as a Prandtl-Ishlinskii operator: the mean
  of ``friction_elements`` play operators of half-widths H·i/N, i = 1..N, with
  H = h/2 + μ_r L / k_r (h the band at no load, μ_r the fraction of the rod load lost to
  channel friction, k_r the axial stiffness of the slider's rods). It models Coulomb
  friction distributed along a rod: the slip front advances gradually after a reversal, so
  the loop has rounded corners, and a steady motion lags by H (N+1)/(2N).

The rod forces come from the plant (:meth:`Transmission.set_slider_loads` every step,
:meth:`Transmission.set_rod_loads` at its anchors), evaluated at the previous step's
equilibrium; within a step the force is corrected linearly for the
carriage's own move (F - K Δc), which makes the update a Newton step toward the force-free
position per slider.

The output (slider positions after backlash and friction, rotation and feed unchanged) is
what drives the rods. The state is one float64 buffer and the step is compiled (numba,
no fast-math: the same IEEE operations, in the same order, as the plain-float step it
replaced, so the same bits); small-array numpy would cost several times more.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numpy.typing import ArrayLike, NDArray

from kinematics.compiled import F8

Array = NDArray[np.float64]


BACKLASH_MODELS = ("dead_zone", "play")


class Transmission:
    """State of the six motors and of the four bending-slider transmissions.

    ``speed_max`` and ``accel_max`` (6,) in motor units per s and per s²; ``backlash_mm``
    (4,) full play widths; ``friction_band_mm`` full hysteresis width at no load;
    ``tau_s`` motor lag. ``backlash_model`` "dead_zone" or "play" (module docstring);
    ``guide_friction_N`` f₀, ``guide_friction_coeff`` μ_g, ``guide_viscous_N_s_mm`` c_v,
    ``rod_friction_coeff`` μ_r. The default is the play law without load-dependent friction.
    """

    def __init__(
        self,
        initial: ArrayLike,
        speed_max: ArrayLike,
        accel_max: ArrayLike,
        tau_s: float,
        backlash_mm: ArrayLike,
        friction_band_mm: float,
        friction_elements: int,
        backlash_model: str = "play",
        guide_friction_N: float = 0.0,
        guide_friction_coeff: float = 0.0,
        guide_viscous_N_s_mm: float = 0.0,
        rod_friction_coeff: float = 0.0,
    ) -> None:
        if backlash_model not in BACKLASH_MODELS:
            raise ValueError(
                f"backlash_model must be one of {BACKLASH_MODELS}, got {backlash_model!r}"
            )
        m0 = [float(x) for x in np.asarray(initial, dtype=float)]
        n = int(friction_elements)
        # The per-step state and constants in one float64 buffer (the compiled step's
        # argument; the attributes below are views of it, layout ``_S_*``).
        self._st = st = np.zeros(_S_LEN)
        self._m = st[_S_M : _S_M + 6]
        self._v = st[_S_V : _S_V + 6]
        self._sp = st[_S_SP : _S_SP + 6]
        self._vmax = st[_S_VMAX : _S_VMAX + 6]
        self._dv = st[_S_DV : _S_DV + 6]
        self._mir_on = st[_S_MIR_ON : _S_MIR_ON + 6]
        self._mir_c = st[_S_MIR_C : _S_MIR_C + 6]
        self._out = st[_S_OUT : _S_OUT + 6]
        self._base = st[_S_BASE : _S_BASE + 4]
        self._yb = st[_S_YB : _S_YB + 4]
        self._half_play = st[_S_HP : _S_HP + 4]
        self._F = st[_S_F : _S_F + 4]
        self._K = st[_S_K : _S_K + 4]
        self._L = st[_S_L : _S_L + 4]
        self._yF = st[_S_YF : _S_YF + 4]
        self._slip_on = st[_S_SLIP_ON : _S_SLIP_ON + 6]
        self._slip_val = st[_S_SLIP_VAL : _S_SLIP_VAL + 6]
        self._m[:] = m0
        self._sp[:] = m0
        self._vmax[:] = [float(x) for x in np.asarray(speed_max, dtype=float)]
        self._amax = [float(x) for x in np.asarray(accel_max, dtype=float)]
        self.tau_s = float(tau_s)
        self._half_play[:] = [0.5 * float(x) for x in np.asarray(backlash_mm, dtype=float)]
        self._yb[:] = m0[2:6]
        self._n = n
        self._h0 = 0.5 * float(friction_band_mm)
        self._fh = [self._h0 * (i + 1) / n for i in range(n)]
        # Per slider, the positions of its n friction play elements.
        self._yf = np.array([[m0[2 + j]] * n for j in range(4)], dtype=float)
        st[_S_INV_N] = 1.0 / n
        self._decay_dt = -1.0
        self._decay = 0.0
        self._out[:] = m0
        # Stem rotation and feed: velocity (rad/s, mm/s) and acceleration over the last step.
        self.base_velocity = [0.0, 0.0]
        self.base_acceleration = [0.0, 0.0]
        self.dead_zone = backlash_model == "dead_zone"
        st[_S_DEAD] = 1.0 if self.dead_zone else 0.0
        st[_S_F0] = float(guide_friction_N)
        st[_S_MU] = float(guide_friction_coeff)
        st[_S_CV] = float(guide_viscous_N_s_mm)
        self._mu_r = float(rod_friction_coeff)
        # Slider loads (set by the plant): net rod force, stiffness, rod load, rod stiffness,
        # and the carriage position at which the force was evaluated.
        self._K[:] = 1.0
        self._kr = [1.0] * 4
        self._yF[:] = self._yb
        # Per slider, the friction elements' half-widths (they grow with the rod load).
        self._fh_j = np.array([list(self._fh) for _ in range(4)], dtype=float)
        # Timed faults (set_reversed, set_slipped): motor j's centre of mirroring, and the
        # frozen output of a slipped slider transmission (also in the buffer, as flags).
        self._mirror: dict[int, float] = {}
        self._slipped: dict[int, float] = {}

    def set_reversed(self, j: int) -> None:
        """From now on motor ``j`` turns the wrong way (a swapped phase or encoder sign):
        it moves to the setpoint mirrored about where it stands, 2 m₀ − s."""
        if not 0 <= j < 6:
            raise ValueError(f"motor index must be in 0..5, got {j!r}")
        self._mirror[j] = float(self._m[j] + self._sp[j])
        self._mir_on[j] = 1.0
        self._mir_c[j] = self._mirror[j]

    def set_slipped(self, j: int) -> None:
        """From now on slider ``j`` (2..5) no longer follows its motor (the transmission
        slipped): the motor and its encoder move, the rods stay where they are."""
        if not 2 <= j < 6:
            raise ValueError(f"slipped transmission: slider index must be in 2..5, got {j!r}")
        self._slipped[j] = float(self._out[j])
        self._slip_on[j] = 1.0
        self._slip_val[j] = self._slipped[j]

    @property
    def m(self) -> Array:
        """Motor (encoder) positions (6,), a new array."""
        return self._m.copy()

    @property
    def setpoint(self) -> Array:
        return self._sp.copy()

    @property
    def carriage(self) -> Array:
        """Slider carriage positions (4,) inside the play (before the rod friction), mm."""
        return self._yb.copy()

    def set_setpoint(self, s: ArrayLike) -> None:
        self._sp[:] = np.asarray(s, dtype=float)

    def set_setpoint_list(self, s: list[float]) -> None:
        """:meth:`set_setpoint` from six Python floats (not checked: the caller has)."""
        self._sp[:] = s

    def set_slider_loads(self, force_N: list[float], stiffness_N_mm: list[float]) -> None:
        """The rods' action on the four sliders now (Python floats, 4 each): net force F (N,
        + toward +) and its stiffness K = -dF/dc > 0 (N/mm). Held until the next call."""
        self._F[:] = force_N
        self._K[:] = stiffness_N_mm
        self._yF[:] = self._yb

    def slider_load_views(self) -> tuple[Array, Array, Array, Array]:
        """The views :meth:`set_slider_loads` writes, (F, K, yF, yb) (4 each), for a compiled
        caller that sets the loads itself (``plant.slider_loads_kernel``): F and K as
        given, yF ← yb."""
        return self._F, self._K, self._yF, self._yb

    def set_rod_loads(self, rod_load_N: list[float], rod_stiffness_N_mm: list[float]) -> None:
        """The rod load L = Σ|f_rod| each slider carries (N) and its rods' axial stiffness
        k_r (N/mm): they set the guide's and the channels' friction. Changes slowly (the
        plant updates it at its anchors)."""
        self._L[:] = rod_load_N
        self._kr = list(rod_stiffness_N_mm)
        if self._mu_r > 0.0:
            n = self._n
            self._fh_j[:] = [
                [(self._h0 + self._mu_r * L / k) * (i + 1) / n for i in range(n)]
                for L, k in zip(self._L.tolist(), self._kr, strict=True)
            ]

    def settle_carriages(self) -> None:
        """Move each carriage to its quasi-static position for the loads given (no time
        passes: no viscous term, no motor motion). Used to start a plant at rest."""
        _settle_kernel(self._st, self._yf, self._fh_j)

    def step(self, dt_s: float) -> None:
        """Advance the motors and the transmission by ``dt_s`` seconds (compiled:
        ``_step_kernel``, the module docstring's laws in plain floats)."""
        if dt_s <= 0.0:
            return
        if dt_s != self._decay_dt:
            self._decay_dt = dt_s
            self._decay = -math.expm1(-dt_s / self.tau_s) / dt_s
            self._dv[:] = [a * dt_s for a in self._amax]
        _step_kernel(self._st, self._yf, self._fh_j, dt_s, self._decay)
        b = self._base.tolist()
        self.base_velocity = b[:2]
        self.base_acceleration = b[2:]

    def output(self) -> Array:
        """Motor-coordinate positions after the transmission (what drives the robot)."""
        return self._out.copy()

    def output_list(self) -> list[float]:
        """:meth:`output` as six Python floats (a new list)."""
        out: list[float] = self._out.tolist()
        return out


# Layout of the state buffer: six per motor, four per slider, then the scalars.
_S_M, _S_V, _S_SP, _S_VMAX, _S_DV, _S_MIR_ON, _S_MIR_C, _S_OUT = 0, 6, 12, 18, 24, 30, 36, 42
_S_BASE, _S_YB, _S_HP, _S_F, _S_K, _S_L, _S_YF = 48, 52, 56, 60, 64, 68, 72
_S_SLIP_ON, _S_SLIP_VAL = 76, 82
_S_INV_N, _S_DEAD, _S_F0, _S_MU, _S_CV = 88, 89, 90, 91, 92
_S_LEN = 93

_BUF = types.Array(types.float64, 1, "C")
_MAT = types.Array(types.float64, 2, "C")


@njit((_BUF, F8), cache=True)
def _carriages(st: Array, dt_s: float) -> None:
    if st[_S_DEAD] != 0.0:
        f0, mu, cv = st[_S_F0], st[_S_MU], st[_S_CV]
        for j in range(4):
            y = st[_S_YB + j]
            k = st[_S_K + j]
            # The force now, corrected for the carriage's move since it was evaluated.
            f = st[_S_F + j] - k * (y - st[_S_YF + j])
            cap = f0 + mu * st[_S_L + j]
            if f > cap or f < -cap:
                excess = f - cap if f > 0.0 else f + cap
                # K (c_free - c) = cap + c_v ċ with ċ = Δc/dt, solved for Δc.
                y += excess / (k + cv / dt_s)
            x = st[_S_M + j + 2]
            b = st[_S_HP + j]
            if y < x - b:
                y = x - b
            elif y > x + b:
                y = x + b
            st[_S_YB + j] = y
    else:
        for j in range(4):
            x = st[_S_M + j + 2]
            b = st[_S_HP + j]
            y = st[_S_YB + j]
            if y < x - b:
                st[_S_YB + j] = x - b
            elif y > x + b:
                st[_S_YB + j] = x + b


@njit((_BUF, _MAT, _MAT), cache=True)
def _friction(st: Array, yf: Array, fh: Array) -> None:
    inv_n = st[_S_INV_N]
    for j in range(4):
        y = st[_S_YB + j]
        acc = 0.0
        for i in range(fh.shape[1]):
            h = fh[j, i]
            z = yf[j, i]
            if z < y - h:
                z = y - h
                yf[j, i] = z
            elif z > y + h:
                z = y + h
                yf[j, i] = z
            acc += z
        st[_S_OUT + j + 2] = acc * inv_n
    for j in range(6):
        if st[_S_SLIP_ON + j] != 0.0:
            st[_S_OUT + j] = st[_S_SLIP_VAL + j]


@njit((_BUF, _MAT, _MAT), cache=True)
def _settle_kernel(st: Array, yf: Array, fh: Array) -> None:
    _carriages(st, math.inf)
    _friction(st, yf, fh)


@njit((_BUF, _MAT, _MAT, F8, F8), cache=True)
def _step_kernel(st: Array, yf: Array, fh: Array, dt_s: float, decay: float) -> None:
    """One step of the motors (the lag, then the speed and acceleration clips; branches
    rather than conditional expressions: a bound is formed only when needed), the
    carriages in the play and the friction elements."""
    v0 = st[_S_V]
    v1 = st[_S_V + 1]
    for j in range(6):
        sj = st[_S_SP + j]
        if st[_S_MIR_ON + j] != 0.0:
            sj = st[_S_MIR_C + j] - sj
        vj = (sj - st[_S_M + j]) * decay
        lim = st[_S_VMAX + j]
        if vj > lim:
            vj = lim
        elif vj < -lim:
            vj = -lim
        dv = st[_S_DV + j]
        vp = st[_S_V + j]
        if vj > vp + dv:
            vj = vp + dv
        elif vj < vp - dv:
            vj = vp - dv
        st[_S_V + j] = vj
        st[_S_M + j] += vj * dt_s
    st[_S_OUT] = st[_S_M]
    st[_S_OUT + 1] = st[_S_M + 1]
    st[_S_BASE] = st[_S_V]
    st[_S_BASE + 1] = st[_S_V + 1]
    st[_S_BASE + 2] = (st[_S_V] - v0) / dt_s
    st[_S_BASE + 3] = (st[_S_V + 1] - v1) / dt_s
    _carriages(st, dt_s)
    _friction(st, yf, fh)
