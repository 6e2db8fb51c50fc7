"""Forward kinematics of the whole manipulator (eq. 6), its frames, shape and Jacobians.

Chain (all transforms are world ← local, world z = feed axis):

    {w} --Rz(φ)--> {s} --translate d ẑ--> {1b} --arc(L1, u1)--> {1e}
        --translate Ln ẑ--> {2b} --arc(L2, u2)--> {2e} --translate Lg ẑ--> tip

as eq. (6) with ^sR_1b = ^1eR_2b = I. Functions ending in ``_chi`` take control
coordinates χ = [φ, d, u1x, u1y, u2x, u2y]; the others take the paper's Ψ = [φ, d, θ1, δ1,
θ2, δ2]. Units: mm and rad.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from kinematics.arc import (
    W_OF_U,
    arc_position,
    arc_rotation,
    left_jacobian,
)
from kinematics.compiled import tip_and_jacobian
from kinematics.coords import check_config, chi_jacobian_of_psi, psi_to_chi
from kinematics.params import ManipulatorParams

Array = NDArray[np.float64]
_Z = np.array([0.0, 0.0, 1.0])


def _rot_z(phi: Array) -> Array:
    c, s = np.cos(phi), np.sin(phi)
    z, o = np.zeros_like(phi), np.ones_like(phi)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def tip_position_chi(params: ManipulatorParams, chi: Array) -> Array:
    """Tip (tracked sphere) position in the world frame, mm. ``chi`` is (6,) or (..., 6)."""
    chi = check_config(chi, "chi")
    if chi.ndim == 1:
        p, _ = tip_and_jacobian(
            params.L1_mm, params.Ln_mm, params.L2_mm, params.Lg_mm, chi, jacobian=False
        )
        return p
    u1, u2 = chi[..., 2:4], chi[..., 4:6]
    R1 = arc_rotation(u1)
    R2 = arc_rotation(u2)
    a2 = arc_position(params.L2_mm, u2) + params.Lg_mm * R2[..., :, 2]
    v1 = a2 + np.array([0.0, 0.0, params.Ln_mm])
    a1 = arc_position(params.L1_mm, u1) + np.einsum("...ij,...j->...i", R1, v1)
    a1[..., 2] += chi[..., 1]
    return np.einsum("...ij,...j->...i", _rot_z(chi[..., 0]), a1)


def tip_rotation_chi(params: ManipulatorParams, chi: Array) -> Array:
    """Orientation of the tip frame (= segment-2 end ring) in the world frame. (..., 3, 3)."""
    chi = check_config(chi, "chi")
    return _rot_z(chi[..., 0]) @ arc_rotation(chi[..., 2:4]) @ arc_rotation(chi[..., 4:6])


def frames_chi(params: ManipulatorParams, chi: Array) -> dict[str, Array]:
    """World poses (4×4) of the named frames: stem, seg1_base, seg1_end, seg2_base,
    seg2_end, tip."""
    chi = check_config(chi, "chi")
    if chi.ndim != 1:
        raise ValueError(f"chi must have shape (6,), got {chi.shape}")

    def pose(R: Array, p: Array) -> Array:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p
        return T

    Rs = _rot_z(chi[0])
    R1 = arc_rotation(chi[2:4])
    R2 = arc_rotation(chi[4:6])
    p_1b = Rs @ np.array([0.0, 0.0, chi[1]])
    R_1e = Rs @ R1
    p_1e = p_1b + Rs @ arc_position(params.L1_mm, chi[2:4])
    p_2b = p_1e + R_1e @ np.array([0.0, 0.0, params.Ln_mm])
    R_2e = R_1e @ R2
    p_2e = p_2b + R_1e @ arc_position(params.L2_mm, chi[4:6])
    p_tip = p_2e + R_2e @ np.array([0.0, 0.0, params.Lg_mm])
    return {
        "stem": pose(Rs, np.zeros(3)),
        "seg1_base": pose(Rs, p_1b),
        "seg1_end": pose(R_1e, p_1e),
        "seg2_base": pose(R_1e, p_2b),
        "seg2_end": pose(R_2e, p_2e),
        "tip": pose(R_2e, p_tip),
    }


def backbone_points_chi(
    params: ManipulatorParams, chi: Array, n_per_segment: int = 16, stem_mm: float = 0.0
) -> Array:
    """Points along the central backbone in the world frame, mm, base to tip.

    ``stem_mm`` > 0 prepends that much of the straight stem behind segment 1. Each segment
    is sampled at ``n_per_segment`` + 1 points (an arc of length σL bends by σu).
    """
    if n_per_segment < 1:
        raise ValueError(f"n_per_segment must be >= 1, got {n_per_segment}")
    F = frames_chi(params, chi)
    sig = np.linspace(0.0, 1.0, n_per_segment + 1)
    chi = np.asarray(chi, dtype=float)
    pts1 = arc_position(sig * params.L1_mm, sig[:, None] * chi[None, 2:4])
    pts2 = arc_position(sig * params.L2_mm, sig[:, None] * chi[None, 4:6])
    T1, T2 = F["seg1_base"], F["seg2_base"]
    seg1 = pts1 @ T1[:3, :3].T + T1[:3, 3]
    seg2 = pts2 @ T2[:3, :3].T + T2[:3, 3]
    parts = []
    if stem_mm > 0.0:
        parts.append((T1[:3, 3] - stem_mm * T1[:3, 2])[None, :])
    parts += [seg1, seg2, F["tip"][None, :3, 3]]
    return np.concatenate(parts, axis=0)


def position_jacobian_chi(params: ManipulatorParams, chi: Array) -> Array:
    """∂p_tip/∂χ (3×6): columns in mm/rad (φ, u) and mm/mm (d).

    φ: ẑ × p; d: ẑ; u1: Rz (∂p1/∂u1 + ∂(R1 v1)/∂u1); u2: Rz R1 (∂p2/∂u2 + ∂(R2 v2)/∂u2),
    with v1, v2 the rest of the chain beyond each arc (evaluated in kinematics.scalar)."""
    return tip_and_position_jacobian_chi(params, chi)[1]


def tip_and_position_jacobian_chi(params: ManipulatorParams, chi: Array) -> tuple[Array, Array]:
    """Tip position (mm) and ∂p/∂χ (3×6) in one pass, for one configuration (6,)."""
    chi = check_config(chi, "chi")
    if chi.ndim != 1:
        raise ValueError(f"chi must have shape (6,), got {chi.shape}")
    p, J = tip_and_jacobian(params.L1_mm, params.Ln_mm, params.L2_mm, params.Lg_mm, chi)
    assert J is not None
    return p, J


def angular_jacobian_chi(params: ManipulatorParams, chi: Array) -> Array:
    """Tip angular velocity (world frame) per χ̇ (3×6), rad/s per unit rate."""
    chi = check_config(chi, "chi")
    Rs = _rot_z(chi[0])
    R1 = arc_rotation(chi[2:4])
    u1, u2 = chi[2:4], chi[4:6]
    J = np.zeros((3, 6))
    J[:, 0] = _Z
    J[:, 2:4] = Rs @ left_jacobian(u1) @ W_OF_U
    J[:, 4:6] = Rs @ R1 @ left_jacobian(u2) @ W_OF_U
    return J


# --- the paper's coordinates Ψ --------------------------------------------------------


def tip_position(params: ManipulatorParams, psi: Array) -> Array:
    """Tip position in the world frame (eq. 6), mm, from Ψ = [φ, d, θ1, δ1, θ2, δ2]."""
    return tip_position_chi(params, psi_to_chi(check_config(psi, "psi")))


def tip_rotation(params: ManipulatorParams, psi: Array) -> Array:
    """Tip orientation (world ← tip) from Ψ."""
    return tip_rotation_chi(params, psi_to_chi(check_config(psi, "psi")))


def frames(params: ManipulatorParams, psi: Array) -> dict[str, Array]:
    """World poses of the named frames from Ψ (see :func:`frames_chi`)."""
    return frames_chi(params, psi_to_chi(check_config(psi, "psi")))


def backbone_points(params: ManipulatorParams, psi: Array, n_per_segment: int = 16) -> Array:
    """Points along the central backbone from Ψ (see :func:`backbone_points_chi`)."""
    return backbone_points_chi(params, psi_to_chi(check_config(psi, "psi")), n_per_segment)


def position_jacobian(params: ManipulatorParams, psi: Array) -> Array:
    """∂p_tip/∂Ψ (3×6): the paper's eq. (3)-(5) composed through eq. (6).

    It loses rank at θ_t = 0, where δ_t has no effect (the column is zero).
    """
    psi = check_config(psi, "psi")
    return position_jacobian_chi(params, psi_to_chi(psi)) @ chi_jacobian_of_psi(psi)


def angular_jacobian(params: ManipulatorParams, psi: Array) -> Array:
    """Tip angular velocity (world frame) per Ψ̇ (3×6)."""
    psi = check_config(psi, "psi")
    return angular_jacobian_chi(params, psi_to_chi(psi)) @ chi_jacobian_of_psi(psi)
