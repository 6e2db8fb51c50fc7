"""The true manipulator: manufactured geometry, rod mechanics, statics tracking, dynamics.

:func:`realise_geometry` draws the plant's true geometry around the nominal parameters.
:class:`Plant` owns the transmission, solves the statics of the two segments (an
:class:`~drivers.sim.mechanics.ElasticChain` with K sub-arcs per segment) and lets the
shape follow its equilibrium with second-order dynamics.

Statics tracking (docs/plant.md, "Numerics"): the equilibrium w*(s, φ) as a function of
the four slider outputs s and the stem rotation φ (which turns gravity in the stem frame)
is followed by a tangent predictor, w* ≈ w₀ + S [s - s₀; φ - φ₀] with
S = H⁻¹ [Gᵀ K_ax P, ∂(Jᵀ F)/∂φ] the exact sensitivity at the last anchor, and corrected
every ``corrector_period_s`` by a Newton step with the cached Hessian (refreshed every
``hessian_period_s``). With no external load the energy is quadratic and the predictor
is exact.

Dynamics: the shape w follows w* as ẅ = ω² (w* - w) - 2ζω ẇ, discretised exactly per
step, with ω² from Rayleigh's quotient of the static gravity deflection of the lumped
masses, ω² = g Σ m_j y_j / Σ m_j y_j² (y_j the deflection of mass j along gravity), which
for one dominant mass is k/m with k the tip stiffness along gravity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, types
from numpy.typing import NDArray
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from drivers.sim.mechanics import (
    ChainSpec,
    ElasticChain,
    Forward,
    StaticsNotConverged,
    StaticsResult,
)
from drivers.sim.params import PlantParams
from drivers.sim.transmission import Transmission
from kinematics import ManipulatorParams

Array = NDArray[np.float64]

_G_REF_M_S2 = 9.80665
# A corrector step larger than this (rad) means the prediction was far off (a load step, a
# jump in the command): then the statics are solved to convergence instead. Along a
# 10 mm/s path the predictor drifts ~1e-4 rad per 0.1 s and one step leaves ~1e-5 rad.
_FAR_RAD = 1e-3


@dataclass(frozen=True)
class TrueGeometry:
    """The plant's true values (mm, rad, GPa). ``base_R``/``base_t``: pose of the true
    stem axis in the nominal manipulator base frame; ``slider_zero_mm`` (4,) homing errors
    of the bending sliders; ``backlash_mm`` (4,) their true play widths."""

    L1_mm: float
    Ln_mm: float
    L2_mm: float
    Lg_mm: float
    r1_mm: float
    r2_mm: float
    beta1_rad: Array
    beta2_rad: Array
    E_GPa: float
    rod1_diameter_mm: float
    rod2_diameter_mm: float
    base_R: Array
    base_t: Array
    slider_zero_mm: Array
    backlash_mm: Array


def realise_geometry(
    nominal: ManipulatorParams, plant: PlantParams, rng: np.random.Generator
) -> TrueGeometry:
    """Draw the true geometry: each value uniform within ± its tolerance × error_scale."""
    k = plant.error_scale

    def rel(tol: float) -> float:
        return 1.0 + k * tol * float(rng.uniform(-1.0, 1.0))

    lengths = [nominal.L1_mm, nominal.Ln_mm, nominal.L2_mm, nominal.Lg_mm]
    L1, Ln, L2, Lg = (x * rel(plant.length_tol_rel) for x in lengths)
    r1 = nominal.r1_mm * rel(plant.pitch_tol_rel)
    r2 = nominal.r2_mm * rel(plant.pitch_tol_rel)
    E0 = nominal.E_GPa if plant.E_GPa is None else plant.E_GPa
    E = E0 * rel(plant.E_tol_rel)
    d1 = nominal.rod1_diameter_mm * rel(plant.rod_diameter_tol_rel)
    d2 = nominal.rod2_diameter_mm * rel(plant.rod_diameter_tol_rel)
    b1 = nominal.beta1 + k * plant.rod_angle_tol_rad * rng.uniform(-1, 1, nominal.n_backbones1)
    b2 = nominal.beta2 + k * plant.rod_angle_tol_rad * rng.uniform(-1, 1, nominal.n_backbones2)
    tilt = k * plant.base_tilt_tol_rad * rng.uniform(-1.0, 1.0, 3)
    base_R = Rotation.from_rotvec(tilt).as_matrix()
    base_t = k * plant.base_offset_tol_mm * rng.uniform(-1.0, 1.0, 3)
    zero = k * plant.slider_zero_tol_mm * rng.uniform(-1.0, 1.0, 4)
    backlash = plant.backlash_mm * (1.0 + k * plant.backlash_tol_rel * rng.uniform(-1, 1, 4))
    return TrueGeometry(
        L1_mm=L1,
        Ln_mm=Ln,
        L2_mm=L2,
        Lg_mm=Lg,
        r1_mm=r1,
        r2_mm=r2,
        beta1_rad=b1,
        beta2_rad=b2,
        E_GPa=E,
        rod1_diameter_mm=d1,
        rod2_diameter_mm=d2,
        base_R=base_R,
        base_t=base_t,
        slider_zero_mm=zero,
        backlash_mm=backlash,
    )


def ideal_geometry(nominal: ManipulatorParams, plant: PlantParams) -> TrueGeometry:
    """The nominal values as a :class:`TrueGeometry` (no manufacturing error)."""
    ideal = plant.model_copy(update={"error_scale": 0.0})
    return realise_geometry(nominal, ideal, np.random.default_rng(0))


def slider_map(nominal: ManipulatorParams) -> Array:
    """P (n_rods × 4): rod actuation = P @ slider outputs [seg1_a, seg1_b, seg2_a, seg2_b].

    A rod is clamped to the slider whose pair axis (``motor_beta*_rad``) is closest to its
    nominal division angle, with sign +1 on the first backbone's side and -1 opposite (the
    assembly follows the nominal drawing; a group of rods shares its slider)."""
    n1, n2 = nominal.n_backbones1, nominal.n_backbones2
    P = np.zeros((n1 + n2, 4))
    for off, betas, motors, col in (
        (0, nominal.beta1, nominal.motor_beta1_rad, 0),
        (n1, nominal.beta2, nominal.motor_beta2_rad, 2),
    ):
        for i, b in enumerate(betas):
            c = np.array([math.cos(b - m) for m in motors])
            j = int(np.argmax(np.abs(c)))
            P[off + i, col + j] = math.copysign(1.0, c[j])
    return P


def build_chain(
    nominal: ManipulatorParams, geo: TrueGeometry, plant: PlantParams
) -> tuple[ElasticChain, Array]:
    """The two-segment chain for the true geometry; returns it and the rods' stiffness."""
    K = plant.n_sub_arcs
    n1, n2 = nominal.n_backbones1, nominal.n_backbones2
    E = geo.E_GPa * 1e3  # N/mm²
    A1 = math.pi * geo.rod1_diameter_mm**2 / 4.0
    A2 = math.pi * geo.rod2_diameter_mm**2 / 4.0
    I1 = math.pi * geo.rod1_diameter_mm**4 / 64.0
    I2 = math.pi * geo.rod2_diameter_mm**4 / 64.0
    L_free1 = nominal.stem_length_mm + geo.L1_mm
    L_free2 = nominal.stem_length_mm + geo.L1_mm + geo.Ln_mm + geo.L2_mm
    c = plant.anchor_compliance_mm_N
    k1 = 1.0 / (L_free1 / (E * A1) + c)
    k2 = 1.0 / (L_free2 / (E * A2) + c)
    EI1 = n1 * E * I1 + (n2 * E * I2 if nominal.coupling else 0.0)
    EI2 = n2 * E * I2
    n = 2 * K
    G = np.zeros((n1 + n2, 2 * n))
    for i, b in enumerate(geo.beta1_rad):
        G[i, 0 : 2 * K : 2] = -geo.r1_mm * math.cos(b)
        G[i, 1 : 2 * K : 2] = geo.r1_mm * math.sin(b)
    for i, b in enumerate(geo.beta2_rad):
        row = n1 + i
        G[row, 2 * K :: 2] = -geo.r2_mm * math.cos(b)
        G[row, 2 * K + 1 :: 2] = geo.r2_mm * math.sin(b)
        if nominal.coupling:
            G[row, 0 : 2 * K : 2] = -geo.r2_mm * math.cos(b)
            G[row, 1 : 2 * K : 2] = geo.r2_mm * math.sin(b)
    lengths = np.r_[np.full(K, geo.L1_mm / K), np.full(K, geo.L2_mm / K)]
    gaps = np.zeros(n)
    gaps[K - 1] = geo.Ln_mm
    gaps[-1] = geo.Lg_mm
    spec = ChainSpec(
        arc_length_mm=lengths,
        gap_mm=gaps,
        arc_EI_Nmm2=np.r_[np.full(K, EI1), np.full(K, EI2)],
        G=G,
        k_axial_N_mm=np.r_[np.full(n1, k1), np.full(n2, k2)],
    )
    return ElasticChain(spec), spec.k_axial_N_mm


def torsion_stiffness(
    nominal: ManipulatorParams, geo: TrueGeometry, plant: PlantParams
) -> tuple[float, float]:
    """Torsional stiffness of segment 1 and segment 2 about their axes (N·mm/rad).

    A twist γ of a multi-backbone segment of length L turns each rod about its own axis
    (G J γ / L) and, between two spacer disks h apart that turn by γ h / L relative to each
    other, moves it sideways by r γ h / L as a fixed-guided beam (lateral stiffness
    12 E I / h³, moment arm r): k_t = Σ_rods (G J + 12 E I r² / h²) / L. Segment 1 counts
    its own rods and the segment-2 rods running through it. ``torsion_stiffness_Nmm_rad``
    overrides the formula."""
    if plant.torsion_stiffness_Nmm_rad is not None:
        k1, k2 = plant.torsion_stiffness_Nmm_rad
        return float(k1), float(k2)
    E = geo.E_GPa * 1e3
    G = E / (2.0 * (1.0 + plant.rod_poisson))
    h = plant.spacer_disk_pitch_mm

    def per_rod(d: float, r: float) -> float:
        inertia = math.pi * d**4 / 64.0
        return G * 2.0 * inertia + 12.0 * E * inertia * r * r / (h * h)

    n1, n2 = nominal.n_backbones1, nominal.n_backbones2
    rod2 = per_rod(geo.rod2_diameter_mm, geo.r2_mm)
    seg1 = n1 * per_rod(geo.rod1_diameter_mm, geo.r1_mm) + (n2 * rod2 if nominal.coupling else 0.0)
    return seg1 / geo.L1_mm, n2 * rod2 / geo.L2_mm


def stem_section(plant: PlantParams) -> tuple[float, float]:
    """Bending and torsional stiffness of the stem tube, (E I, G J) in N·mm²."""
    do = plant.stem_outer_diameter_mm
    di = do - 2.0 * plant.stem_wall_mm
    inertia = math.pi * (do**4 - di**4) / 64.0
    E = plant.stem_E_GPa * 1e3
    G = E / (2.0 * (1.0 + plant.stem_poisson))
    return E * inertia, G * 2.0 * inertia


@njit(
    (types.float64, types.float64, types.float64, types.Array(types.float64, 2, "C")),
    cache=True,
)
def _rotation_into(v0: float, v1: float, v2: float, R: Array) -> None:
    """The rotation matrix of the rotation vector (v0, v1, v2) (rad) into ``R`` (3, 3),
    through the unit quaternion q = (sin(θ/2)/θ · v, cos(θ/2)) (a Taylor series of the
    scale below θ = 1e-3), in floats: scipy's ``Rotation.from_rotvec(v).as_matrix()``
    arithmetic, operation for operation (on this project's scipy, the same bits)."""
    angle = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 0.5 - a2 / 48.0 + a2 * a2 / 3840.0
    else:
        scale = math.sin(angle / 2.0) / angle
    x, y, z, w = scale * v0, scale * v1, scale * v2, math.cos(angle / 2.0)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    R[0, 0] = x2 - y2 - z2 + w2
    R[0, 1] = 2.0 * (xy - zw)
    R[0, 2] = 2.0 * (xz + yw)
    R[1, 0] = 2.0 * (xy + zw)
    R[1, 1] = -x2 + y2 - z2 + w2
    R[1, 2] = 2.0 * (yz - xw)
    R[2, 0] = 2.0 * (xz - yw)
    R[2, 1] = 2.0 * (yz + xw)
    R[2, 2] = -x2 - y2 + z2 + w2


def _rotation(rotvec: Array) -> Array:
    """The rotation matrix (3, 3) of a rotation vector (rad): :func:`_rotation_into`."""
    R = np.empty((3, 3))
    _rotation_into(float(rotvec[0]), float(rotvec[1]), float(rotvec[2]), R)
    return R


_C2 = types.Array(types.float64, 2, "C", readonly=True)
_C3 = types.Array(types.float64, 3, "C", readonly=True)
_C1 = types.Array(types.float64, 1, "C", readonly=True)
_W2 = types.Array(types.float64, 2, "C")
_W3 = types.Array(types.float64, 3, "C")
_STATIC_SIG = (
    _C2, _C2, _C3, _C3, types.int64, types.float64, types.float64, types.boolean,
    types.boolean, types.float64, types.float64, types.float64, types.float64, types.float64,
    _W2, _W3, _W2, types.Array(types.int64, 1, "C"),
)  # fmt: skip


@njit(cache=True)
def _loads_about(
    E: Array, P: Array, F: Array, k_from: int, x0: float, x1: float, x2: float, sums: Array
) -> None:
    """The resultant (sums[0:3], N) and the moment about x (sums[3:6], N·mm) of the loads
    of sub-arcs ≥ ``k_from``: the sub-arc ends' first, then the stations', row after row
    (NumPy's reduction order of the reference; p - 0 is p exactly, so the stem's moment
    about the origin takes the same path)."""
    n = E.shape[0]
    first = True
    for which in range(2):
        pts = E if which == 0 else P
        for k in range(k_from, n):
            d0 = pts[k, 0] - x0
            d1 = pts[k, 1] - x1
            d2 = pts[k, 2] - x2
            f0, f1, f2 = F[k, which, 0], F[k, which, 1], F[k, which, 2]
            m0 = d1 * f2 - d2 * f1
            m1 = d2 * f0 - d0 * f2
            m2 = d0 * f1 - d1 * f0
            if first:
                sums[0], sums[1], sums[2], sums[3], sums[4], sums[5] = f0, f1, f2, m0, m1, m2
                first = False
            else:
                sums[0] += f0
                sums[1] += f1
                sums[2] += f2
                sums[3] += m0
                sums[4] += m1
                sums[5] += m2


@njit(_STATIC_SIG, cache=True)
def static_transforms_kernel(
    E: Array,
    P: Array,
    R1: Array,
    F: Array,
    K: int,
    kt0: float,
    kt1: float,
    torsion: bool,
    stem: bool,
    L: float,
    L2: float,
    L3: float,
    EI: float,
    GJ: float,
    c: Array,
    R: Array,
    u: Array,
    kmin: NDArray[np.int64],
) -> int:
    """:meth:`Plant.static_transforms`' arithmetic, compiled: the transforms into ``c``,
    ``R``, ``u`` (3, 3[, 3]) and ``kmin`` (3,); returns how many there are. Points and
    forces in the reference's order (the sub-arc ends, then the stations; sums row after
    row, as NumPy's reduction along the first axis; ``L2``, ``L3`` = L², L³ computed by
    the caller, as Python does), so the same bits (tests/drivers/test_sim_fastpaths.py)."""
    n = E.shape[0]
    count = 0
    sums = np.empty(6)
    any_force = False
    for k in range(n):
        for j in range(2):
            for i in range(3):
                if F[k, j, i] != 0.0:
                    any_force = True
    if not any_force:
        return 0
    if torsion:
        for seg in range(2):
            k0 = K if seg == 0 else 0
            kt = kt1 if seg == 0 else kt0
            kmid = k0 + K // 2
            x0, x1, x2 = E[kmid - 1, 0], E[kmid - 1, 1], E[kmid - 1, 2]
            a0, a1, a2 = R1[kmid - 1, 0, 2], R1[kmid - 1, 1, 2], R1[kmid - 1, 2, 2]
            _loads_about(E, P, F, kmid, x0, x1, x2, sums)
            moment = a0 * sums[3] + a1 * sums[4] + a2 * sums[5]
            q = moment / kt
            c[count, 0], c[count, 1], c[count, 2] = x0, x1, x2
            _rotation_into(a0 * q, a1 * q, a2 * q, R[count])
            u[count, 0], u[count, 1], u[count, 2] = 0.0, 0.0, 0.0
            kmin[count] = kmid
            count += 1
    if stem:
        _loads_about(E, P, F, 0, 0.0, 0.0, 0.0, sums)
        t0, t1, M0, M1, M2 = sums[0], sums[1], sums[3], sums[4], sums[5]
        c[count, 0], c[count, 1], c[count, 2] = 0.0, 0.0, 0.0
        u[count, 0] = t0 * L3 / (3 * EI) + M1 * L2 / (2 * EI)
        u[count, 1] = t1 * L3 / (3 * EI) - M0 * L2 / (2 * EI)
        u[count, 2] = 0.0
        _rotation_into(
            -t1 * L2 / (2 * EI) + M0 * L / EI,
            t0 * L2 / (2 * EI) + M1 * L / EI,
            M2 * L / GJ,
            R[count],
        )
        kmin[count] = -1
        count += 1
    return count


@njit(
    (_C2, _C3, _C2, types.int64, types.Array(types.float64, 1, "A", readonly=True)),
    cache=True,
)
def transforms_tip_correction(c: Array, R: Array, u: Array, count: int, tip: Array) -> Array:
    """The tip's displacement (3,) by the first ``count`` transforms of
    :func:`static_transforms_kernel` (every one moves the tip, the last sub-arc's point):
    :meth:`Plant.apply_transforms` on the tip minus the tip, the 1×3 by 3×3 product BLAS's
    as NumPy's."""
    q = np.empty((1, 3))
    q[0, 0], q[0, 1], q[0, 2] = tip[0], tip[1], tip[2]
    d = np.empty((1, 3))
    for i in range(count):
        for j in range(3):
            d[0, j] = q[0, j] - c[i, j]
        x = np.dot(d, R[i].T)
        for j in range(3):
            q[0, j] = c[i, j] + x[0, j] + u[i, j]
    out = np.empty(3)
    for j in range(3):
        out[j] = q[0, j] - tip[j]
    return out


# The first call's one-time set-up of the BLAS it calls (as mechanics.forward_one's): at
# import, not in the middle of a real-time loop.
transforms_tip_correction(np.zeros((3, 3)), np.zeros((3, 3, 3)), np.zeros((3, 3)), 0, np.zeros(3))


_W1 = types.Array(types.float64, 1, "C")
_GLIDE_SIG = (
    _C1, _C1, types.float64, _C1, _C2, types.boolean, _C1, _C2, types.boolean,
    types.float64, types.float64, types.float64, _C2, _W2, _C1, _C2, _W1, _W1, _W1,
)  # fmt: skip


@njit(_GLIDE_SIG, cache=True)
def glide_kernel(
    out: Array,
    s_star: Array,
    phi_star: float,
    corr0: Array,
    corr_D: Array,
    new_corr: bool,
    w_star: Array,
    S: Array,
    inertia: bool,
    a_feed: float,
    a_rot: float,
    v_rot: float,
    S_inertia: Array,
    Z: Array,
    w_eq_prev: Array,
    Phi: Array,
    corr_out: Array,
    w_eq_out: Array,
    w_dyn_out: Array,
) -> None:
    """A step between correctors (:meth:`Plant.step`'s common case), compiled: with
    d = (sliders - s*, φ - φ*) the tip's correction corr0 + D d (if ``new_corr``), the
    predicted equilibrium w* + S d, the stem's d'Alembert shift (if ``inertia`` and it is
    above 1e-9) and the exact step of the mode, Z ← Φ Z about the new target (in place),
    w_dyn = w_eq + Z₀. The products are BLAS's as NumPy's and the rest the same operations
    in order: the same bits as the Python path (tests/drivers/test_sim_fastpaths.py)."""
    d = np.empty(5)
    d[0] = out[2] - s_star[0]
    d[1] = out[3] - s_star[1]
    d[2] = out[4] - s_star[2]
    d[3] = out[5] - s_star[3]
    d[4] = out[0] - phi_star
    if new_corr:
        cd = np.dot(corr_D, d)
        for i in range(3):
            corr_out[i] = corr0[i] + cd[i]
    n = w_star.shape[0]
    sd = np.dot(S, d)
    for i in range(n):
        w_eq_out[i] = w_star[i] + sd[i]
    if inertia and abs(a_feed) * 1e-3 + abs(a_rot) + v_rot * v_rot > 1e-9:
        acc = np.empty(3)
        acc[0] = a_feed * 1e-3
        acc[1] = a_rot
        acc[2] = v_rot * v_rot
        si = np.dot(S_inertia, acc)
        for i in range(n):
            w_eq_out[i] = w_eq_out[i] + si[i]
    for i in range(n):
        Z[0, i] += w_eq_prev[i] - w_eq_out[i]
    zn = np.dot(Phi, Z)
    for i in range(n):
        Z[0, i] = zn[0, i]
        Z[1, i] = zn[1, i]
        w_dyn_out[i] = w_eq_out[i] + zn[0, i]


@njit((_C1, _C2, _C1, types.boolean, _C1, types.float64, types.float64, _C2, _C1), cache=True)
def chain_tip_world(
    p0: Array,
    J: Array,
    dw: Array,
    linear: bool,
    corr: Array,
    phi: float,
    d: float,
    R: Array,
    t: Array,
) -> Array:
    """:meth:`Plant.world_point` of (p₀ + J dw if ``linear`` else p₀) + corr, compiled:
    R_base (R_z(φ) p + d e_z) + t_base (mm), the product J dw BLAS's as NumPy's and the
    rest the same float operations in order (the same bits)."""
    if linear:
        jd = np.dot(J, dw)
        x = (p0[0] + jd[0]) + corr[0]
        y = (p0[1] + jd[1]) + corr[1]
        z = (p0[2] + jd[2]) + corr[2]
    else:
        x = p0[0] + corr[0]
        y = p0[1] + corr[1]
        z = p0[2] + corr[2]
    c = math.cos(phi)
    s = math.sin(phi)
    q0 = c * x - s * y
    q1 = s * x + c * y
    q2 = z + d
    out = np.empty(3)
    for i in range(3):
        out[i] = R[i, 0] * q0 + R[i, 1] * q1 + R[i, 2] * q2 + t[i]
    return out


# BLAS's one-time set-up at import (as for transforms_tip_correction).
chain_tip_world(
    np.zeros(3), np.zeros((3, 2)), np.zeros(2), True, np.zeros(3), 0.0, 0.0, np.eye(3), np.zeros(3)
)


@njit((_C2, _C1, _C1, _C1, _C1, _C1, _W1, _W1, _W1, _C1), cache=True)
def slider_loads_kernel(
    PtKG: Array,
    w_eq: Array,
    c: Array,
    z: Array,
    out: Array,
    Ks: Array,
    F: Array,
    K: Array,
    yF: Array,
    yb: Array,
) -> None:
    """:meth:`Plant._slider_force` into the transmission's views (its
    ``set_slider_loads``): F_j = (Pᵀ K G w_eq)_j - c_j (s_j + z_j), K ← Ks, yF ← yb; the
    product BLAS's as NumPy's (the same bits)."""
    bw = np.dot(PtKG, w_eq)
    for j in range(4):
        F[j] = bw[j] - c[j] * (out[j + 2] + z[j])
        K[j] = Ks[j]
        yF[j] = yb[j]


def _warm_blas() -> None:
    # The first call of a kernel that calls BLAS sets BLAS up once (numba through scipy's):
    # 15 ms in a real-time process (service.control.kernels._warm_blas says more). The
    # plant steps inside the board emulator's loop: done at import, not in its first step.
    z1, z3 = np.zeros(1), np.zeros(3)
    glide_kernel(
        np.zeros(6), np.zeros(4), 0.0, z3, np.zeros((3, 5)), True, z1, np.zeros((1, 5)), True,
        1.0, 1.0, 1.0, np.zeros((1, 3)), np.zeros((2, 1)), z1, np.eye(2), np.zeros(3),
        np.zeros(1), np.zeros(1),
    )  # fmt: skip
    slider_loads_kernel(
        np.zeros((4, 1)), z1, np.zeros(4), np.zeros(4), np.zeros(6), np.zeros(4),
        np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4),
    )  # fmt: skip


_warm_blas()


def _rot_z(phi: float) -> Array:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def base_pose(geo: TrueGeometry, phi_rad: float, d_mm: float) -> tuple[Array, Array]:
    """World ← chain-base pose (R, t): the true stem axis (``geo.base_R``, ``geo.base_t``)
    turned by the stem rotation φ about its axis and fed by d along it,
    R = R_base R_z(φ), t = t_base + d R_base e_z (mm)."""
    R = geo.base_R @ _rot_z(phi_rad)
    t = geo.base_t + geo.base_R[:, 2] * d_mm
    return R, t


class _SecondOrder:
    """Exact one-step transition of x'' = -ω² x - 2ζω x' (x = w - w*), cached per (ω, dt).

    Several step lengths recur (the full step and the pieces of a step split at a tracker
    acquisition), so a few are kept; the cache is emptied when ω changes (rarely: at a
    Hessian refresh or a load change)."""

    _MAX_CACHED = 32

    def __init__(self, zeta: float) -> None:
        self.zeta = zeta
        self._omega = -1.0
        self._by_dt: dict[float, Array] = {}

    def matrix(self, omega: float, dt: float) -> Array:
        if omega != self._omega:
            self._omega = omega
            self._by_dt.clear()
        phi = self._by_dt.get(dt)
        if phi is None:
            if len(self._by_dt) >= self._MAX_CACHED:
                self._by_dt.clear()
            phi = self._by_dt[dt] = self.compute(omega, dt)
        return phi

    def compute(self, omega: float, dt: float) -> Array:
        """The transition matrix (2×2) for ω (rad/s) over dt (s), without the cache."""
        z = self.zeta
        if z < 1.0:
            wd = omega * math.sqrt(1.0 - z * z)
            e = math.exp(-z * omega * dt)
            c, s = math.cos(wd * dt), math.sin(wd * dt)
            return np.array(
                [
                    e * (c + z * omega / wd * s),
                    e * s / wd,
                    -e * omega * omega / wd * s,
                    e * (c - z * omega / wd * s),
                ]
            ).reshape(2, 2)
        A = np.array([[0.0, 1.0], [-omega * omega, -2.0 * z * omega]])
        return np.ascontiguousarray(expm(A * dt), dtype=float)


class Plant:
    """The true robot's state and physics (no tracker, no interfaces: see robot.py).

    ``t_s`` simulated time; :meth:`step` advances by dt; the tip and shape are read with
    :meth:`tip_mm`, :meth:`backbone_mm`.
    """

    def __init__(
        self,
        nominal: ManipulatorParams,
        params: PlantParams,
        geometry: TrueGeometry,
        initial_motors: Array,
    ) -> None:
        self.nominal = nominal
        self.params = params
        self.geo = geometry
        self.K = params.n_sub_arcs
        self.chain, self.k_axial = build_chain(nominal, geometry, params)
        self.n = self.chain.n
        self.P = slider_map(nominal)
        self.GtKP = self.chain.GtK @ self.P
        speed = (
            nominal.motor_speed_max if params.motor_speed_max is None else params.motor_speed_max
        )
        accel = (
            nominal.motor_accel_rated if params.motor_accel_max is None else params.motor_accel_max
        )
        self.transmission = Transmission(
            initial=initial_motors,
            speed_max=np.asarray(speed, dtype=float),
            accel_max=np.asarray(accel, dtype=float),
            tau_s=params.motor_tau_s,
            backlash_mm=geometry.backlash_mm,
            friction_band_mm=params.friction_band_mm,
            friction_elements=params.friction_elements,
            backlash_model=params.backlash_model,
            guide_friction_N=params.guide_friction_N,
            guide_friction_coeff=params.guide_friction_coeff,
            guide_viscous_N_s_mm=params.guide_viscous_N_s_mm,
            rod_friction_coeff=params.rod_friction_coeff,
        )
        # The rods' action on the sliders is needed by the dead zone and by the
        # load-dependent channel friction only.
        self._slider_loads = params.backlash_model == "dead_zone" or params.rod_friction_coeff > 0.0
        self._slider_views = self.transmission.slider_load_views()
        self._absP = np.abs(self.P)
        # Axial stiffness of each slider's rods (N/mm): what the channel friction strains.
        self._rod_k_slider = (self._absP.T @ self.k_axial).tolist()
        self._G = self.chain.spec.G
        self._PtKG = (self.GtKP).T.copy()
        self._PtKP_diag = (self._absP.T @ self.k_axial).tolist()
        self._zero_list = [float(x) for x in geometry.slider_zero_mm]
        self._PtKP_a = np.array(self._PtKP_diag)
        self._zero_a = np.array(self._zero_list)
        self.torsion_Nmm_rad = torsion_stiffness(nominal, geometry, params)
        self.stem_EI_Nmm2, self.stem_GJ_Nmm2 = stem_section(params)
        # The tip's static correction for the stem's bending and the segments' twist (chain
        # frame, mm), refreshed at every anchor; rebound, never mutated.
        self._corr = np.zeros(3)
        self._corr0 = np.zeros(3)
        self._corr_D = np.zeros((3, 5))
        self._corr_out: list[float] = []
        #: The common step in one compiled call (glide_kernel); False: the general path only
        #: (tests compare the two).
        self.glide = True
        self._t_slow = -math.inf
        self._transforms: list[tuple[int, Array, Array, Array]] = []
        g = np.asarray(params.gravity_dir, dtype=float)
        self._g_dir_base = g / np.linalg.norm(g)
        self._g_dir_stem0 = geometry.base_R.T @ self._g_dir_base
        self.t_s = 0.0
        self._pose: tuple[Array, Array] | None = None
        self.load_g = params.tip_load_g
        # (load g, masses kg (n, 2, 1)) of the last _forces call: they change with the load only.
        self._masses_kg: tuple[float, Array] = (math.nan, np.zeros((0, 2, 1)))
        self._dyn = _SecondOrder(params.damping_ratio)
        # The load on a string: swing α and its rate (2, 3), world frame.
        self._pendulum: Array | None = None
        self._pend_dyn = _SecondOrder(params.pendulum_damping_ratio)
        self._omega_pendulum = math.inf
        if params.tip_load_string_mm > 0.0:
            self._pendulum = np.zeros((2, 3))
            self._omega_pendulum = math.sqrt(
                params.gravity_m_s2 / (params.tip_load_string_mm * 1e-3)
            )
        self._S_inertia = np.zeros((2 * self.n, 3))
        self._F_inertia = np.zeros((3, self.n, 2, 3))
        self._S_tip = np.zeros((2 * self.n, 3))
        # The anchor's load batch: gravity and its φ-derivative (filled in each time), then
        # unit forces along x, y, z at the tip station (the tip Jacobian).
        self._anchor_loads = np.zeros((5, self.n, 2, 3))
        self._anchor_loads[2:, -1, 1, :] = np.eye(3)
        # Plain floats for the per-cycle tip transform (3-vectors: numpy calls cost more
        # than the arithmetic).
        self._base_R_rows = [[float(x) for x in row] for row in geometry.base_R]
        self._base_R = np.ascontiguousarray(geometry.base_R, dtype=np.float64)
        self._base_t = np.ascontiguousarray(geometry.base_t, dtype=np.float64)
        self._base_t_list = [float(x) for x in geometry.base_t]
        lim = params.tip_linearisation_rad
        # The cheap test |dw|₂² ≤ 0.999 lim² implies |dw|_∞ < lim; a tiny lim (whose square
        # underflows) always takes the exact test.
        self._lin_dot_bound = 0.999 * lim * lim if lim > 1e-100 else -1.0
        self._equilibrate()
        if self._slider_loads:
            self._settle()

    # --- loads -----------------------------------------------------------------------

    def _mass_layout_g(self, load_g: float) -> Array:
        """Masses (g) at the sub-arc ends [:, 0] and stations [:, 1]."""
        K, p = self.K, self.params
        m = np.zeros((self.n, 2))
        m[:K, 0] += p.segment1_mass_g / K
        m[K:, 0] += p.segment2_mass_g / K
        # The rigid link's centre of mass is midway: half at each of its ends.
        m[K - 1, 0] += 0.5 * p.link_mass_g
        m[K - 1, 1] += 0.5 * p.link_mass_g
        m[-1, 1] += p.tip_fixture_mass_g + load_g
        return m

    def _forces(self, phi: float, g_m_s2: float | None = None) -> tuple[Array, Array]:
        """Gravity forces (n,2,3) in N in the chain (stem) frame, and their φ-derivative."""
        g = self.params.gravity_m_s2 if g_m_s2 is None else g_m_s2
        gs = _rot_z(-phi) @ self._g_dir_stem0
        if self._masses_kg[0] != self.load_g:
            self._masses_kg = (self.load_g, (self._mass_layout_g(self.load_g) * 1e-3)[..., None])
        m_kg = self._masses_kg[1]
        F = m_kg * (g * gs)
        dgs = np.array([gs[1], -gs[0], 0.0])
        dF = m_kg * (g * dgs)
        return F, dF

    # --- statics ---------------------------------------------------------------------

    def _actuation(self, out: Array) -> Array:
        return self.P @ (out[2:6] + self.geo.slider_zero_mm)

    def _solve(self, out: Array, w0: Array | None, extra: Array | None = None) -> StaticsResult:
        """The statics at outputs ``out`` (plus ``extra`` forces, (n, 2, 3) N); raises
        :class:`StaticsNotConverged` when Newton does not reach its tolerance within
        ``statics_max_iter`` iterations."""
        F, _ = self._forces(float(out[0]))
        if extra is not None:
            F = F + extra
        res = self.chain.solve(
            self._actuation(out), F, w0=w0, max_iter=self.params.statics_max_iter
        )
        if not res.converged:
            raise StaticsNotConverged(
                f"plant statics did not converge at t = {self.t_s:.4f} s after "
                f"{res.iterations} iterations (gradient norm {res.grad_norm:.3g} N·mm/rad; "
                f"load {self.load_g:g} g, sliders {np.round(out[2:6], 4).tolist()} mm)"
            )
        return res

    def _slider_force(self, out: list[float]) -> list[float]:
        """Net rod force on each slider (N, + pushes it toward +) at outputs ``out`` and the
        last static equilibrium: F = -Pᵀ K_ax (P (s + z) - G w_eq) = Pᵀ K G w_eq - c ∘ (s + z)
        (Pᵀ K P = diag(c): every rod is clamped to one slider)."""
        Bw = self._PtKG.dot(self.w_eq).tolist()
        c, z = self._PtKP_diag, self._zero_list
        return [Bw[j] - c[j] * (out[j + 2] + z[j]) for j in range(4)]

    def rod_forces_N(self, w: Array, out: Array | list[float]) -> Array:
        """Axial force of every rod (N, + compressed) at shape ``w`` and outputs ``out``."""
        s = np.asarray(out, dtype=float)[2:6] + self.geo.slider_zero_mm
        return self.k_axial * (self.P.dot(s) - self._G.dot(np.reshape(w, -1)))

    def _push_slider_loads(self) -> None:
        """The rods' loads on the sliders at the transmission's outputs now, given to it:
        ``set_slider_loads(_slider_force(out), Ks)``, compiled (:func:`slider_loads_kernel`,
        the same bits)."""
        F, K, yF, yb = self._slider_views
        slider_loads_kernel(
            self._PtKG, self.w_eq, self._PtKP_a, self._zero_a, self.transmission._out,
            self._Ks_a, F, K, yF, yb,
        )  # fmt: skip

    def _push_rod_loads(self, w: Array, out: Array | list[float]) -> None:
        L = self._absP.T.dot(np.abs(self.rod_forces_N(w, out)))
        self.transmission.set_rod_loads(L.tolist(), self._rod_k_slider)

    def _settle(self) -> None:
        """Start at rest: move the carriages to their quasi-static places in the play
        (fixed point of carriage ↔ statics; the statics follow by the predictor, then one
        converged solve)."""
        tr = self.transmission
        for _ in range(30):
            before = tr.carriage
            self._push_slider_loads()
            tr.settle_carriages()
            self.w_eq = self.predict(tr.output_list())
            if float(np.max(np.abs(tr.carriage - before))) < 1e-9:
                break
        self._equilibrate()
        self.w_dyn = self.w_star.copy()
        self._Z[:] = 0.0
        self.w_eq = self.w_star.copy()

    def _equilibrate(self) -> None:
        """Solve the statics to convergence at the current outputs and re-anchor."""
        out = self.transmission.output()
        w0 = getattr(self, "w_star", None)
        res = self._solve(out, w0)
        self._t_slow = -math.inf
        self.H = res.H
        self.Hinv = np.linalg.inv(res.H)
        self._anchor(res.w, out)
        if not hasattr(self, "w_dyn"):
            self.w_dyn = self.w_star.copy()
            self._Z = np.zeros((2, self.w_dyn.shape[0]))
            self.w_eq = self.w_star.copy()
        else:
            # Keep the shape and its velocity: only the target moves (the tip rings).
            self._Z[0] = self.w_dyn - self.w_star
            self.w_eq = self.w_star.copy()
        self._update_omega()
        self._t_hessian = self.t_s

    def static_transforms(self, fw: Forward, F: Array) -> list[tuple[int, Array, Array, Array]]:
        """The segments' twist and the stem's bending under the forces ``F`` (n, 2, 3) N at
        the shape of ``fw``, as small rigid motions (first order: each turns what lies
        beyond it): a list of (k_min, c, R, u), applied in order to every point of sub-arc
        index ≥ k_min as p ← c + R (p - c) + u (chain frame, mm).

        Twist of segment t: the moment of every load beyond the segment's middle about the
        tangent there, M_t, turns the distal part by M_t / k_t about that tangent, through
        the middle (a twist spread evenly along the segment, applied where it averages).
        Stem: a clamped tube of length L_s; at its free end (the chain base) the loads'
        resultant F and moment M about it give, per bending plane, u = F L³/3EI + M L²/2EI
        and θ = F L²/2EI + M L/EI, and a twist M_z L / GJ: every point moves by u + θ × p.

        The arithmetic is :func:`static_transforms_kernel`'s (compiled)."""
        n, c, R, u, kmin = self._static_arrays(fw, F)
        return [(int(kmin[i]), c[i], R[i], u[i]) for i in range(n)]

    def _static_arrays(
        self, fw: Forward, F: Array
    ) -> tuple[int, Array, Array, Array, NDArray[np.int64]]:
        """:meth:`static_transforms` as the kernel's arrays: (count, c, R, u, k_min)."""
        p = self.params
        c = np.empty((3, 3))
        R = np.empty((3, 3, 3))
        u = np.empty((3, 3))
        kmin = np.empty(3, np.int64)
        if not (p.stem_bending or p.segment_torsion):
            return 0, c, R, u, kmin
        L = self.nominal.stem_length_mm
        kt = self.torsion_Nmm_rad
        count = static_transforms_kernel(
            fw.E[0], fw.P[0], fw.R1[0], F, self.K, float(kt[0]), float(kt[1]),
            p.segment_torsion, p.stem_bending, L, L**2, L**3, self.stem_EI_Nmm2,
            self.stem_GJ_Nmm2, c, R, u, kmin,
        )  # fmt: skip
        return count, c, R, u, kmin

    @staticmethod
    def apply_transforms(
        transforms: list[tuple[int, Array, Array, Array]], pts: Array, idx: Array
    ) -> Array:
        """Points (m, 3) of sub-arc indices ``idx`` (m,) moved by :meth:`static_transforms`."""
        q = np.array(pts, dtype=float)
        for k_min, c, R, u in transforms:
            sel = idx >= k_min
            q[sel] = c + (q[sel] - c) @ R.T + u
        return q

    def _update_corr(self, out: list[float]) -> None:
        """The tip's static correction at outputs ``out``: the anchor's plus D times the
        change of the sliders and of φ since the anchor."""
        if out != self._corr_out:
            self._corr_out = list(out)
            s0 = self.s_star
            d = (
                out[2] - s0[0],
                out[3] - s0[1],
                out[4] - s0[2],
                out[5] - s0[3],
                out[0] - self.phi_star,
            )
            self._corr = self._corr0 + self._corr_D.dot(d)

    def static_correction(self, fw: Forward, F: Array) -> Array:
        """The tip's displacement (chain frame, mm) by :meth:`static_transforms`."""
        n, c, R, u, _ = self._static_arrays(fw, F)
        return transforms_tip_correction(c, R, u, n, fw.P[0, -1])

    def _anchor(self, w: Array, out: Array, w_eval: Array | None = None) -> Array:
        """Set the predictor's anchor at equilibrium ``w`` for outputs ``out``.

        The sensitivity S and the tip linearisation are evaluated at ``w_eval`` (default
        ``w``; the corrector passes its starting point, within a Newton step of ``w``, to
        reuse one forward pass). Returns the energy gradient at ``w_eval``."""
        phi = float(out[0])
        F, dF = self._forces(phi)
        Fb = self._anchor_loads.copy()
        Fb[0], Fb[1] = F, dF
        we = w if w_eval is None else w_eval
        fw = self.chain.forward(we.reshape(1, self.n, 2))
        lg = self.chain.load_gradient(fw, Fb).reshape(5, -1)
        # The correction's derivative along the sliders changes slowly (with the shape and
        # the Hessian): refreshed with the Hessian, and at every converged solve.
        slow = self.t_s - self._t_slow >= self.params.hessian_period_s - 1e-12
        if slow:
            self._t_slow = self.t_s
        if self.params.base_inertia:
            # d'Alembert loads of the stem's motion on every mass, per unit of: feed
            # acceleration (m/s², along the stem axis z), rotation acceleration (rad/s²,
            # tangential m φ̈ e_z × p) and rotation rate squared (centrifugal m φ̇² p_⊥).
            m_kg = self._masses_kg[1]
            pts = np.stack([fw.E[0], fw.P[0]], axis=1) * 1e-3  # (n, 2, 3) m
            Fi = np.zeros((3, self.n, 2, 3))
            Fi[0, :, :, 2] = -m_kg[..., 0]
            Fi[1, :, :, 0] = m_kg[..., 0] * pts[..., 1]
            Fi[1, :, :, 1] = -m_kg[..., 0] * pts[..., 0]
            Fi[2, :, :, 0] = m_kg[..., 0] * pts[..., 0]
            Fi[2, :, :, 1] = m_kg[..., 0] * pts[..., 1]
            # The forward pass of three copies of the shape is three copies of this one's
            # (tests: the batched pass gives the single one's bits).
            fw3 = Forward(
                *(np.repeat(a, 3, axis=0) for a in (fw.R0, fw.R1, fw.E, fw.P, fw.dp, fw.Jr))
            )
            li = self.chain.load_gradient(fw3, Fi).reshape(3, -1)
            self._S_inertia = self.Hinv @ li.T
            self._F_inertia = Fi
        # A tip force's effect on the equilibrium (the pendulum's string), per N.
        self._S_tip = self.Hinv @ lg[2:5].T
        self.w_star = w.reshape(-1).copy()
        self.s_star = [float(x) for x in out[2:6]]
        self._s_star_a = np.array(self.s_star)
        self.phi_star = phi
        self.S = self.Hinv @ np.column_stack([self.GtKP, lg[1]])
        # Each slider's stiffness with the arm relaxing (the diagonal of the Schur
        # complement Pᵀ K P - (Gᵀ K P)ᵀ H⁻¹ Gᵀ K P), N/mm; floored so a degenerate pose
        # cannot divide by zero.
        ks = np.sum(self._absP * self.k_axial[:, None], axis=0) - np.sum(
            self.GtKP * self.S[:, :4], axis=0
        )
        self._Ks = np.maximum(ks, 1e-3).tolist()
        self._Ks_a = np.array(self._Ks)
        if self._slider_loads:
            self._push_rod_loads(w, out)
        n_tr, c_tr, R_tr, u_tr, kmin = self._static_arrays(fw, F)
        self._transforms = [(int(kmin[i]), c_tr[i], R_tr[i], u_tr[i]) for i in range(n_tr)]
        # The tip's correction, exact at the anchor; between anchors it follows the sliders
        # and the stem rotation through its total derivative D (3×5: the shape moving by
        # the predictor's sensitivity S, and φ turning gravity in the chain frame), by
        # finite differences. A staircase at every anchor would show the loop a 10 Hz
        # sawtooth while the stem turns (0.05 mm per anchor at 1 rad/s).
        self._corr0 = transforms_tip_correction(c_tr, R_tr, u_tr, n_tr, fw.P[0, -1])
        if not self._transforms:
            self._corr_D = np.zeros((3, 5))
        else:
            # φ's column every anchor (a turning stem moves the correction fastest); the
            # sliders' with the slow refresh.
            eps = 1e-4
            D = self._corr_D.copy()
            for k in range(5) if slow else (4,):
                wk = we.reshape(-1) + eps * self.S[:, k]
                fk = self.chain.forward(wk.reshape(1, self.n, 2))
                Fk = F if k < 4 else self._forces(phi + eps)[0]
                D[:, k] = (self.static_correction(fk, Fk) - self._corr0) / eps
            self._corr_D = D
        self._corr_out = []
        self._update_corr(list(out))
        self._lin_w = we.reshape(-1).copy()
        self._lin_p = fw.P[0, -1].copy()
        self._lin_J = lg[2:5].copy()
        self._obs_w, self._obs_p, self._obs_J = self._lin_w, self._lin_p, self._lin_J
        self._t_corrector = self.t_s
        a = self._actuation(out)
        return self.chain.H_quad @ we.reshape(-1) - self.chain.GtK @ a - lg[0]

    def _update_omega(self) -> None:
        F, _ = self._forces(self.phi_star, _G_REF_M_S2)
        fw = self.chain.forward(self.w_star.reshape(1, self.n, 2))
        f = self.chain.load_gradient(fw, F[None]).reshape(-1)
        dw = self.Hinv @ f
        scale = 1e-3 / max(float(np.max(np.abs(dw))), 1e-300)
        fw2 = self.chain.forward((self.w_star + scale * dw).reshape(1, self.n, 2))
        gs = _rot_z(-self.phi_star) @ self._g_dir_stem0
        yE = (fw2.E[0] - fw.E[0]) @ gs / scale * 1e-3  # m per unit step
        yP = (fw2.P[0] - fw.P[0]) @ gs / scale * 1e-3
        # The stem's bending and the segments' twist move the tip masses too (the others,
        # own weight near the base, are left with the arm's deflection alone).
        yP = yP.copy()
        yP[-1] += float(self.static_correction(fw, F) @ gs) * 1e-3
        m = self._mass_layout_g(self.load_g) * 1e-3
        num = float(m[:, 0] @ yE + m[:, 1] @ yP)
        den = float(m[:, 0] @ yE**2 + m[:, 1] @ yP**2)
        self.omega = math.sqrt(_G_REF_M_S2 * num / den) if den > 0.0 and num > 0.0 else math.inf

    def _correct(self, out: Array) -> None:
        """Newton step(s) from the predicted equilibrium with the cached Hessian; one
        forward pass gives the gradient, the new sensitivity and the tip linearisation."""
        w_pred = self.predict(out)
        if self.t_s - self._t_hessian >= self.params.hessian_period_s:
            F, _ = self._forces(float(out[0]))
            self.H = self.chain.hessian(w_pred.reshape(self.n, 2), self._actuation(out), F)
            self.Hinv = np.linalg.inv(self.H)
            self._t_hessian = self.t_s
            refresh = True
        else:
            refresh = False
        g = self._anchor(w_pred, out)
        step = self.Hinv @ g
        if float(np.max(np.abs(step))) > _FAR_RAD:
            # Far from the prediction (a sudden change): iterate to convergence.
            self._equilibrate()
            return
        self.w_star = w_pred - step
        if refresh:
            self._update_omega()

    def predict(self, out: Array | list[float]) -> Array:
        """Tangent prediction of the equilibrium (2n,) for transmission outputs ``out``."""
        s0 = self.s_star
        d = np.array(
            [
                out[2] - s0[0],
                out[3] - s0[1],
                out[4] - s0[2],
                out[5] - s0[3],
                out[0] - self.phi_star,
            ]
        )
        return self.w_star + self.S.dot(d)

    def equilibrium_exact(self) -> Array:
        """The converged equilibrium (n, 2) at the current outputs and loads (for
        tests/metrics): gravity, the stem's d'Alembert loads of this step (their
        distribution taken at the last anchor's shape) and the string's pull."""
        tr = self.transmission
        extra = np.zeros((self.n, 2, 3))
        if self.params.base_inertia:
            a_rot, a_feed = tr.base_acceleration
            coeff = (a_feed * 1e-3, a_rot, tr.base_velocity[0] ** 2)
            extra += np.tensordot(coeff, self._F_inertia, axes=1)
        if self._pendulum is not None:
            extra[-1, 1] += self._pendulum_force_chain(tr.output_list()[0])
        return self._solve(tr.output(), self.w_star, extra).w

    # --- time ------------------------------------------------------------------------

    def set_load_g(self, grams: float) -> None:
        if not (math.isfinite(grams) and grams >= 0.0):
            raise ValueError(f"tip_load_g must be finite and >= 0, got {grams!r}")
        self.load_g = float(grams)
        self._equilibrate()

    def step(self, dt_s: float) -> None:
        """Advance the transmission, the statics and the dynamics by ``dt_s``."""
        if dt_s <= 0.0:
            return
        tr = self.transmission
        if self._slider_loads:
            self._push_slider_loads()
        tr.step(dt_s)
        self.t_s += dt_s
        self._pose = None
        out = tr.output_list()
        params = self.params
        omega = self.omega
        if (
            self.glide
            and not params.exact
            and self._pendulum is None
            and not math.isinf(omega)
            and self.t_s - self._t_corrector < params.corrector_period_s - 1e-12
        ):
            # The common step, between correctors, in one compiled call (the same bits as
            # the general path below).
            new_corr = out != self._corr_out
            if new_corr:
                self._corr_out = out
                corr = np.empty(3)
            else:
                corr = self._corr
            n2 = self.w_star.shape[0]
            w_eq, w_dyn = np.empty(n2), np.empty(n2)
            b = tr.base_acceleration
            glide_kernel(
                tr._out, self._s_star_a, self.phi_star, self._corr0, self._corr_D, new_corr,
                self.w_star, self.S, params.base_inertia, b[1], b[0], tr.base_velocity[0],
                self._S_inertia, self._Z, self.w_eq, self._dyn.matrix(omega, dt_s), corr,
                w_eq, w_dyn,
            )  # fmt: skip
            self._corr = corr
            self.w_eq = w_eq
            self.w_dyn = w_dyn
            return
        self._update_corr(out)
        if params.exact:
            self._equilibrate()
            w_eq = self.w_star
        elif self.t_s - self._t_corrector >= params.corrector_period_s - 1e-12:
            self._correct(np.array(out))
            w_eq = self.w_star
        else:
            w_eq = self.predict(out)
        if params.base_inertia:
            a_rot, a_feed = tr.base_acceleration
            v_rot = tr.base_velocity[0]
            # Below ~1e-9 (m/s², rad/s², rad²/s²) the shift is under 1e-9 mm: skipped.
            if abs(a_feed) * 1e-3 + abs(a_rot) + v_rot * v_rot > 1e-9:
                w_eq = w_eq + self._S_inertia.dot([a_feed * 1e-3, a_rot, v_rot * v_rot])
        if self._pendulum is not None:
            w_eq = w_eq + self._S_tip.dot(self._pendulum_force_chain(out[0]))
        omega = self.omega
        if math.isinf(omega):
            self.w_eq = w_eq
            self.w_dyn = w_eq
            return
        # Z = [w - w*; ẇ] relative to the new target, advanced exactly over dt.
        Z = self._Z
        Z[0] += self.w_eq - w_eq
        Z = self._dyn.matrix(omega, dt_s).dot(Z)
        self._Z = Z
        self.w_eq = w_eq
        self.w_dyn = w_eq + Z[0]
        if self._pendulum is not None:
            self._step_pendulum(dt_s, omega, out)

    # --- the hanging tip load ----------------------------------------------------------

    def _pendulum_force_chain(self, phi: float) -> Array:
        """The string's sideways pull on the tip, m g α (N), in the chain frame."""
        R = self.geo.base_R @ _rot_z(phi)
        X = self._pendulum
        if X is None:
            return np.zeros(3)
        return R.T.dot(self.load_g * 1e-3 * self.params.gravity_m_s2 * X[0])

    def _step_pendulum(self, dt_s: float, omega: float, out: list[float]) -> None:
        """Advance the swing α (world, ⊥ gravity, rad) of the load hanging ℓ below the tip:
        ℓ α̈ = -g α - a_pivot,⊥ - 2 ζ_p ω_p ℓ α̇, i.e. α follows α* = -a_pivot,⊥ / g as a
        second-order system at ω_p = √(g/ℓ), integrated exactly over the step with the
        pivot's (the tip's) acceleration of the step: J ẅ from the arm's mode plus the
        feed's."""
        g = self.params.gravity_m_s2
        w_ddot = (
            omega * omega * (self.w_eq - self.w_dyn) - 2.0 * self._dyn.zeta * omega * self._Z[1]
        )
        a_chain = self._lin_J.dot(w_ddot) * 1e-3  # m/s²
        a_chain[2] += self.transmission.base_acceleration[1] * 1e-3
        a = (self.geo.base_R @ _rot_z(out[0])).dot(a_chain)
        gd = self._g_dir_base
        a_perp = a - gd * float(gd @ a)
        target = -a_perp / g
        X = self._pendulum
        assert X is not None
        X[0] = X[0] - target
        X = self._pend_dyn.matrix(self._omega_pendulum, dt_s).dot(X)
        X[0] = X[0] + target
        # Keep the swing perpendicular to gravity (the linearised string).
        X = X - np.outer(X @ gd, gd)
        self._pendulum = X

    @property
    def pendulum_angle_rad(self) -> Array | None:
        """The hanging load's swing α (3,), world frame, rad (None: the load is rigid)."""
        return None if self._pendulum is None else self._pendulum[0].copy()

    @property
    def v_dyn(self) -> Array:
        """Shape velocity ẇ (2n,), rad/s."""
        return self._Z[1].copy()

    # --- outputs ---------------------------------------------------------------------

    def _base_pose(self) -> tuple[Array, Array]:
        """World ← chain-base pose (R, t) for the current rotation and feed (cached)."""
        if self._pose is None:
            out = self.transmission.output_list()
            self._pose = base_pose(self.geo, out[0], out[1])
        return self._pose

    def tip_terms(self, w: Array, observer: bool = False) -> tuple[Array, Array, Array | None]:
        """The tip linearisation valid at shape ``w`` (2n,): (p₀, J, dw) with the tip at
        p₀ + J dw in the chain frame (mm; J in mm/rad), or dw = None when p₀ is exact.

        Re-linearises (one exact forward pass at ``w``) in exact mode or when
        max|w - w_lin| > ``tip_linearisation_rad``. The plant's own evaluations (the
        tracker's frames) keep the new linearisation; an ``observer`` (metrics, telemetry,
        the API's true tip) uses the plant's when it is valid and otherwise a cache of its
        own, so what anybody looks at never changes the plant's later tips. The arrays
        returned are never modified later (a re-linearisation rebinds them), so they can
        be kept to evaluate the tip afterwards."""
        exact = self.params.exact
        dw = w - self._lin_w
        if observer and not exact and not self._far(dw):
            return self._lin_p, self._lin_J, dw
        if observer:
            dw = w - self._obs_w
        if exact or self._far(dw):
            F = np.zeros((3, self.n, 2, 3))
            F[:, -1, 1, :] = np.eye(3)
            fw = self.chain.forward(w.reshape(1, self.n, 2))
            p = fw.P[0, -1].copy()
            J = self.chain.load_gradient(fw, F).reshape(3, -1)
            if observer:
                self._obs_w, self._obs_p, self._obs_J = w.copy(), p, J
            else:
                self._lin_w, self._lin_p, self._lin_J = w.copy(), p, J
            return p, J, None
        if observer:
            return self._obs_p, self._obs_J, dw
        return self._lin_p, self._lin_J, dw

    def _far(self, dw: Array) -> bool:
        """Whether a shape dw (rad) from the linearisation's needs a new one."""
        if float(dw.dot(dw)) <= self._lin_dot_bound:
            # |dw|_∞ ≤ |dw|₂: the dot product settles the common case at a third of the cost.
            return False
        return float(np.abs(dw).max()) > self.params.tip_linearisation_rad

    def tip_world(
        self, p0: Array, J: Array, dw: Array | None, corr: Array, phi_rad: float, d_mm: float
    ) -> Array:
        """The tip of :meth:`tip_terms`' (p₀, J, dw) with the static correction ``corr``, in
        the nominal base frame (mm): :meth:`world_point` of (p₀ + J dw) + corr, compiled
        (:func:`chain_tip_world`, the same bits)."""
        linear = dw is not None
        return chain_tip_world(
            p0, J, dw if dw is not None else p0, linear, corr, phi_rad, d_mm,
            self._base_R, self._base_t,
        )  # fmt: skip

    def world_point(self, phi_rad: float, d_mm: float, p_chain_mm: Array) -> Array:
        """A chain-frame point (3,) in the nominal base frame for stem rotation φ and feed d:
        R_base (R_z(φ) p + d e_z) + t_base (mm), in floats (the pose of :func:`base_pose`
        up to rounding)."""
        x, y, z = p_chain_mm.tolist()
        c, s = math.cos(phi_rad), math.sin(phi_rad)
        q0 = c * x - s * y
        q1 = s * x + c * y
        q2 = z + d_mm
        r0, r1, r2 = self._base_R_rows
        t0, t1, t2 = self._base_t_list
        return np.array(
            [
                r0[0] * q0 + r0[1] * q1 + r0[2] * q2 + t0,
                r1[0] * q0 + r1[1] * q1 + r1[2] * q2 + t1,
                r2[0] * q0 + r2[1] * q1 + r2[2] * q2 + t2,
            ]
        )

    def tip_mm(self) -> Array:
        """True tip (tracked sphere) in the nominal base frame, mm."""
        out = self.transmission._out
        return self.tip_world(*self.tip_terms(self.w_dyn), self._corr, out[0], out[1])

    def tip_static_mm(self) -> Array:
        """Tip at the current static equilibrium (no dynamics), base frame, mm (an
        observer's evaluation: it never changes the plant's linearisation)."""
        out = self.transmission._out
        terms = self.tip_terms(self.w_eq, observer=True)
        return self.tip_world(*terms, self._corr, out[0], out[1])

    def tip_exact_mm(self) -> Array:
        """Tip from the exact forward kinematics of the current shape (no linearisation)."""
        R, t = self._base_pose()
        return R @ (self.chain.stations(self.w_dyn.reshape(self.n, 2))[-1] + self._corr) + t

    def centreline_index(self, n_per_arc: int = 4) -> Array:
        """The sub-arc index of each point of ``chain.centreline`` (-1 for the base)."""
        idx = [-1]
        for k in range(self.n):
            idx += [k] * n_per_arc
            if self.chain.spec.gap_mm[k] > 0.0:
                idx.append(k)
        return np.array(idx)

    def backbone_mm(self, n_per_arc: int = 4) -> Array:
        """Points along the true centreline, base frame, mm (segment-1 base to the tip),
        with the stem's bending and the segments' twist of the last anchor."""
        R, t = self._base_pose()
        pts = self.chain.centreline(self.w_dyn.reshape(self.n, 2), n_per_arc)
        pts = self.apply_transforms(self._transforms, pts, self.centreline_index(n_per_arc))
        return pts @ R.T + t

    def segment_bending(self) -> Array:
        """Sum of the sub-arc bending vectors per segment, [u1x, u1y, u2x, u2y] (rad)."""
        w = self.w_dyn.reshape(self.n, 2)
        return np.r_[w[: self.K].sum(axis=0), w[self.K :].sum(axis=0)]
