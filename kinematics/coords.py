"""The paper's coordinates Ψ and the control coordinates χ, and input checks.

Ψ = [φ, d, θ1, δ1, θ2, δ2] (rad, mm, rad, rad, rad, rad), as printed in the paper.
χ = [φ, d, u1x, u1y, u2x, u2y] with u_t = θ_t (cos δ_t, sin δ_t) (rad).

χ is smooth where Ψ is not: at θ_t = 0 every δ_t gives the same shape, so the paper's
Jacobian loses rank there, while in χ the straight pose is an ordinary point.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

PSI_NAMES = ("phi_rad", "d_mm", "theta1_rad", "delta1_rad", "theta2_rad", "delta2_rad")
CHI_NAMES = ("phi_rad", "d_mm", "u1x_rad", "u1y_rad", "u2x_rad", "u2y_rad")
# Motor coordinates (kinematics.motor_matrix): rotation rad, feed mm, sliders mm.
MOTOR_NAMES = ("rotation", "feed", "seg1_a", "seg1_b", "seg2_a", "seg2_b")


class InvalidConfiguration(ValueError):
    """A configuration with the wrong shape or a non-finite entry."""


def check_config(x: ArrayLike, name: str) -> Array:
    """``x`` as a float array of shape (..., 6), or InvalidConfiguration naming the entry."""
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != 6:
        raise InvalidConfiguration(f"{name} must have shape (6,) or (..., 6), got {arr.shape}")
    # One reduction is the fast path (NaN/inf propagate into the sum; of plain floats for a
    # single configuration, where numpy's reduction costs more); an overflowing sum of
    # finite values falls through to the exact check.
    if math.isfinite(sum(arr.tolist()) if arr.ndim == 1 else float(arr.sum())):
        return arr
    if not np.all(np.isfinite(arr)):
        names = {"psi": PSI_NAMES, "motors": MOTOR_NAMES}.get(name, CHI_NAMES)
        bad = sorted({int(i) for i in np.argwhere(~np.isfinite(arr))[:, -1]})
        raise InvalidConfiguration(
            f"{name} has non-finite entries: " + ", ".join(f"{names[i]}" for i in bad)
        )
    return arr


def psi_to_chi(psi: ArrayLike) -> Array:
    """Ψ → χ: u_t = θ_t (cos δ_t, sin δ_t)."""
    psi = check_config(psi, "psi")
    chi = np.array(psi, dtype=float, copy=True)
    for k in (2, 4):
        th, de = psi[..., k], psi[..., k + 1]
        chi[..., k] = th * np.cos(de)
        chi[..., k + 1] = th * np.sin(de)
    return chi


def chi_to_psi(chi: ArrayLike) -> Array:
    """χ → Ψ with θ_t ≥ 0 and δ_t in (-π, π]; δ_t = 0 for a straight segment."""
    chi = check_config(chi, "chi")
    psi = np.array(chi, dtype=float, copy=True)
    for k in (2, 4):
        ux, uy = chi[..., k], chi[..., k + 1]
        psi[..., k] = np.hypot(ux, uy)
        psi[..., k + 1] = np.arctan2(uy, ux)
    return psi


def chi_jacobian_of_psi(psi: Array) -> Array:
    """∂χ/∂Ψ (6×6): identity for φ, d; [[cos δ, -θ sin δ], [sin δ, θ cos δ]] per segment."""
    psi = check_config(psi, "psi")
    D = np.eye(6)
    for k in (2, 4):
        th, de = psi[k], psi[k + 1]
        D[k : k + 2, k : k + 2] = [[np.cos(de), -th * np.sin(de)], [np.sin(de), th * np.cos(de)]]
    return D
