"""Model-based actuation compensation: what a calibrated open-loop controller pre-applies.

The rods are axially compliant, so at no load a segment commanded to the arc u bends
less: its rods must hold the bending moment of every rod bending with it (and segment 2's
moment runs through segment 1). In the plant's linear no-load statics,
w*(s) = (Gᵀ K G + K_b)⁻¹ Gᵀ K P s. The compensation finds the slider positions s that
make the *nominal* plant model (nominal geometry, nominal E and rod compliance, no load)
reach the constant-curvature arcs of u exactly in the least-squares sense,

    Gᵀ K P s = (Gᵀ K G + K_b) w_cc(u)   ⇒   s = T u   (T: 4×4, least squares),

and maps nominal slider commands s_nom = M_b u (M_b the bending block of
``kinematics.motor_matrix``) to s_cmd = T M_b⁻¹ s_nom. This is the elongation
compensation of Xu & Simaan (ICRA 2006, the paper's ref. [6]); it is imperfect on the true
plant (manufacturing error, unknown load), as on the real robot.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

import kinematics
from drivers.sim.params import PlantParams
from drivers.sim.plant import Plant, build_chain, ideal_geometry, slider_map
from kinematics import ManipulatorParams

Array = NDArray[np.float64]

#: The rod mechanics a controller assumes when it is given none: the design estimate of the
#: first plant (issue 5: 4 sub-arcs, 0.025 mm/N of anchor compliance per rod). Deliberately
#: not ``PlantParams()``: the simulator's defaults are its true values, which a controller
#: must not learn (issue 17 changed them; the controller's assumption stayed). Every field
#: the compensation reads is spelled out: E_GPa None is the nominal modulus of
#: ManipulatorParams (52.5 GPa), not the plant's true one.
NOMINAL_ROD_MECHANICS = PlantParams(n_sub_arcs=4, anchor_compliance_mm_N=0.025, E_GPa=None)


class ActuationCompensation:
    """Linear elongation compensation of the bending sliders from the nominal model.

    ``plant`` supplies the assumed rod mechanics (E, anchor compliance, sub-arcs), by
    default :data:`NOMINAL_ROD_MECHANICS`; its tolerances are ignored (the controller only
    knows nominal values).
    """

    def __init__(self, nominal: ManipulatorParams, plant: PlantParams | None = None) -> None:
        plant = NOMINAL_ROD_MECHANICS if plant is None else plant
        self.nominal = nominal
        self.mechanics = plant
        geo = ideal_geometry(nominal, plant)
        chain, _ = build_chain(nominal, geo, plant)
        K = plant.n_sub_arcs
        P = slider_map(nominal)
        lhs = chain.GtK @ P
        # w_cc(u): every sub-arc of segment t carries u_t / K.
        Wcc = np.zeros((2 * chain.n, 4))
        for k in range(chain.n):
            t = 0 if k < K else 1
            Wcc[2 * k, 2 * t] = 1.0 / K
            Wcc[2 * k + 1, 2 * t + 1] = 1.0 / K
        rhs = chain.H_quad @ Wcc
        T_u, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
        M_b = kinematics.motor_matrix(nominal)[2:6, 2:6]
        self.slider_gain = T_u @ np.linalg.inv(M_b)
        # The sliders' stiffness with the arm relaxing: at no load the equilibrium is
        # w = H⁻¹ Gᵀ K P s, so the net rod force on the sliders is F = Pᵀ K G w − Pᵀ K P s
        # = −S s with S = Pᵀ K P − (Gᵀ K P)ᵀ H⁻¹ Gᵀ K P (the Schur complement; N/mm).
        k_axial = np.asarray(chain.spec.k_axial_N_mm, dtype=float)
        PtKP = P.T @ (k_axial[:, None] * P)
        self.slider_stiffness_N_mm = PtKP - lhs.T @ np.linalg.solve(chain.H_quad, lhs)

    def gravity_slider_forces_N(self, tip_load_g: float, gravity_dir: tuple[float, ...]) -> Array:
        """The net rod force on each bending slider (N) of the straight arm carrying its own
        nominal weight and ``tip_load_g`` (g) along ``gravity_dir`` (base frame): what
        gravity adds to :meth:`slider_forces_N` (its change with the pose is neglected). From
        the nominal plant model's equilibrium (no play, no friction)."""
        g = tuple(float(x) for x in gravity_dir)
        mech = self.mechanics.model_copy(
            update={
                "tip_load_g": float(tip_load_g),
                "gravity_dir": g,
                "backlash_mm": 0.0,
                "friction_band_mm": 0.0,
                "rod_friction_coeff": 0.0,
                "guide_friction_N": 0.0,
                "guide_friction_coeff": 0.0,
            }
        )
        plant = Plant(self.nominal, mech, ideal_geometry(self.nominal, mech), np.zeros(6))
        return np.array(plant._slider_force(plant.transmission.output_list()))

    def slider_forces_N(self, sliders_mm: ArrayLike) -> Array:
        """The nominal model's net rod force on each bending slider (N, + pushes it toward
        +) at slider positions ``sliders_mm`` (4,) from the homed zero, at no load."""
        return -(self.slider_stiffness_N_mm @ np.asarray(sliders_mm, dtype=float))

    def apply(self, motors: ArrayLike) -> Array:
        """Compensated motor command (6,) (or (..., 6)) for a nominal one."""
        m = np.array(motors, dtype=float)
        m[..., 2:6] = m[..., 2:6] @ self.slider_gain.T
        return m
