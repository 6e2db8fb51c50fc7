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
from drivers.sim.plant import build_chain, ideal_geometry, slider_map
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

    def apply(self, motors: ArrayLike) -> Array:
        """Compensated motor command (6,) (or (..., 6)) for a nominal one."""
        m = np.array(motors, dtype=float)
        m[..., 2:6] = m[..., 2:6] @ self.slider_gain.T
        return m
