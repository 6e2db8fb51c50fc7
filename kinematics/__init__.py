"""The manipulator model: pure functions of parameters and configurations, no I/O.

Paper coordinates Ψ = [φ, d, θ1, δ1, θ2, δ2]; control coordinates χ = [φ, d, u1x, u1y,
u2x, u2y] with u_t = θ_t (cos δ_t, sin δ_t). Millimetres and radians throughout.
See docs/kinematics.md for the equations and the paper-equation ↔ function map.
"""

from kinematics.actuation import (
    actuation_matrix,
    backbone_displacements,
    backbone_displacements_chi,
    chi_from_motors,
    motor_matrix,
    motors_from_chi,
)
from kinematics.coords import (
    CHI_NAMES,
    PSI_NAMES,
    InvalidConfiguration,
    chi_jacobian_of_psi,
    chi_to_psi,
    psi_to_chi,
)
from kinematics.forward import (
    angular_jacobian,
    angular_jacobian_chi,
    backbone_points,
    backbone_points_chi,
    frames,
    frames_chi,
    position_jacobian,
    position_jacobian_chi,
    tip_and_position_jacobian_chi,
    tip_position,
    tip_position_chi,
    tip_rotation,
    tip_rotation_chi,
)
from kinematics.ik import IKResult, rest_configuration, solve_ik
from kinematics.limits import LinearRows, chi_accel_box, limit_rows, motor_speed_rows
from kinematics.params import ManipulatorParams
from kinematics.workspace import default_cube_center_mm

__all__ = [
    "CHI_NAMES",
    "PSI_NAMES",
    "IKResult",
    "InvalidConfiguration",
    "LinearRows",
    "ManipulatorParams",
    "actuation_matrix",
    "angular_jacobian",
    "angular_jacobian_chi",
    "backbone_displacements",
    "backbone_displacements_chi",
    "backbone_points",
    "backbone_points_chi",
    "chi_accel_box",
    "chi_from_motors",
    "chi_jacobian_of_psi",
    "chi_to_psi",
    "default_cube_center_mm",
    "frames",
    "frames_chi",
    "limit_rows",
    "motor_matrix",
    "motor_speed_rows",
    "motors_from_chi",
    "position_jacobian",
    "position_jacobian_chi",
    "psi_to_chi",
    "rest_configuration",
    "solve_ik",
    "tip_and_position_jacobian_chi",
    "tip_position",
    "tip_position_chi",
    "tip_rotation",
    "tip_rotation_chi",
]
