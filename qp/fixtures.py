"""Virtual fixtures: task-space regions for the tip and backbone points, as QP rate rows.

A fixture keeps body points (``kinematics.body``: the tip, samples of segment 1, the gap,
segment 2) out of a forbidden region or inside a safe one. Each cycle every (fixture,
point) pair gives linear rows on χ̇ from the point's position p (mm) and Jacobian J
(3×6): a region boundary linearised at p, ``g·J χ̇ ≤ max(h − g·p − margin, 0)/τ`` with
τ = max(margin_time_s, dt), the same margin ramp as the joint rows (the distance to the
boundary decays at most like exp(−t/τ)). A point already beyond its boundary gets bound 0:
no further motion in, any motion out; zero velocity meets every row, so the QP stays
feasible. How each kind is linearised:

* ``half_space`` (forbidden side ``n·(p − p0) > 0``): the plane itself, exact.
* ``polytope`` forbidden (the polytope ``N p ≤ b``): one row per point, against the face
  the point is farthest outside of (the most separating face: its outside half-space lies
  wholly outside the polytope, so the row is conservative); inside, the least deep face.
* ``polytope`` safe: one row per face and point (the polytope is the intersection), exact.
* ``sphere`` forbidden: the tangent plane at the sphere point nearest p (its far side lies
  wholly outside the sphere: conservative), iterated every cycle.
* ``sphere`` safe: the tangent plane at the surface point toward p, iterated every cycle;
  it contains the sphere, so tangential motion may leave the sphere by second order,
  (v dt)²/(2R) per cycle, which the next cycle's plane takes back (use margin_mm).
* ``tube`` (safe; the guidance fixture): within ``radius_mm`` of a polyline, along-path
  motion free. Against the polyline segment nearest p, ``n_sides`` rows: the regular
  polygon inscribed in the tube's circle (faces at r cos(π/n) from the axis) in the plane
  normal to the segment, so every point the rows allow is inside the tube; beyond the
  path's ends the tube continues as the end segments' cylinders.

Positions are of the controller's own estimate of the body: the model's points shifted by
the feedback correction (feedback tip − model tip, zero in open loop) scaled by the
point's arc fraction from the segment-1 base (the base does not move; the tip moves by the
whole correction). What is guaranteed is for that estimate: the commanded estimate never
enters a forbidden region beyond the linearisation's second-order term. The estimate also
moves by itself when its correction changes: a smoothed correction's rate is taken out of
each row's bound (``FixtureSet.rows``), a correction that steps at tracker frames cannot
be (a jump has no rate), so fixtures want a smoothed correction (docs/fixtures.md). The
true robot deviates from the estimate by the estimator's error (load dynamics, tracker
delay).

Pure numerics, no I/O, no state beyond the frozen geometry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from kinematics.body import arc_fraction, body_points_and_jacobians_chi, resolve_points
from kinematics.params import ManipulatorParams

FloatArray = NDArray[np.float64]
Kind = Literal["half_space", "polytope", "sphere", "tube"]
Side = Literal["forbidden", "safe"]

#: The prefix of every fixture row's name (``fix:<fixture>:<point>[:<face>]``).
ROW_PREFIX = "fix:"


def _vec3(value: Sequence[float] | FloatArray, name: str) -> FloatArray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name}: must be 3 finite numbers, got {value!r}")
    return a


def _unit(value: Sequence[float] | FloatArray, name: str) -> FloatArray:
    a = _vec3(value, name)
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        raise ValueError(f"{name}: must not be zero, got {value!r}")
    return a / n


def _perp_basis(t: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors normal to t and to each other (fixed per segment, so the tube's
    polygon does not turn from cycle to cycle)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(t, helper)
    b1 /= np.linalg.norm(b1)
    return b1, np.cross(t, b1)


@dataclass(frozen=True, eq=False)
class Fixture:
    """One region for a set of body points, validated (ValueError names the field).

    kind: "half_space" (``point_mm``, ``normal`` pointing into the forbidden side),
    "polytope" (``normals`` (f, 3) and ``offsets_mm`` (f,): the polytope N p ≤ b; a box is
    made by ``Fixture.box``), "sphere" (``center_mm``, ``radius_mm``) or "tube" (``path_mm``
    (n ≥ 2, 3), ``radius_mm``, ``n_sides``). side: "forbidden" or "safe" (a half_space is
    forbidden, a tube safe). points: body point names or groups (kinematics.body).
    margin_mm ≥ 0: the rows keep that far from the boundary. n_sides: a tube's polygon
    (ignored by the other kinds). ramp_s: this fixture's
    margin-ramp time τ (s), None for the joint rows' (a slower approach lets a loaded,
    springy tip follow the commanded body without overshooting it).
    """

    name: str
    kind: Kind
    side: Side
    points: tuple[str, ...]
    margin_mm: float
    n_sides: int
    ramp_s: float | None
    # The geometry of the kind; the fields another kind uses stay None (not given).
    point_mm: tuple[float, ...] | None = None
    normal: tuple[float, ...] | None = None
    normals: tuple[tuple[float, ...], ...] | None = None
    offsets_mm: tuple[float, ...] | None = None
    center_mm: tuple[float, ...] | None = None
    radius_mm: float | None = None
    path_mm: tuple[tuple[float, ...], ...] | None = None
    _geo: dict[str, FloatArray] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name and ":" not in self.name):
            raise ValueError(f"name: must be a non-empty string without ':', got {self.name!r}")
        object.__setattr__(self, "points", resolve_points(self.points))
        if self.ramp_s is not None and not (math.isfinite(self.ramp_s) and self.ramp_s > 0.0):
            raise ValueError(f"ramp_s: must be finite and > 0, got {self.ramp_s!r}")
        if not (math.isfinite(self.margin_mm) and self.margin_mm >= 0.0):
            raise ValueError(f"margin_mm: must be finite and >= 0, got {self.margin_mm!r}")
        g = self._geo
        if self.kind == "half_space":
            if self.side != "forbidden":
                raise ValueError("side: a half_space is the forbidden side of its plane")
            if self.point_mm is None or self.normal is None:
                raise ValueError("point_mm: a half_space needs point_mm and normal")
            n = _unit(self.normal, "normal")
            g["N"] = n[None, :]
            g["b"] = np.array([float(n @ _vec3(self.point_mm, "point_mm"))])
        elif self.kind == "polytope":
            if self.normals is None or self.offsets_mm is None:
                raise ValueError("normals: a polytope needs normals and offsets_mm")
            if len(self.normals) < 1 or len(self.normals) != len(self.offsets_mm):
                raise ValueError(
                    f"offsets_mm: {len(self.offsets_mm)} offsets for {len(self.normals)} normals"
                )
            N = np.array([_vec3(v, f"normals[{i}]") for i, v in enumerate(self.normals)])
            b = np.asarray(self.offsets_mm, dtype=np.float64)
            if not np.isfinite(b).all():
                raise ValueError(f"offsets_mm: must be finite, got {self.offsets_mm!r}")
            norms = np.linalg.norm(N, axis=1)
            if (norms < 1e-9).any():
                raise ValueError("normals: a face normal is zero")
            g["N"], g["b"] = N / norms[:, None], b / norms
        elif self.kind == "sphere":
            if self.center_mm is None or self.radius_mm is None:
                raise ValueError("center_mm: a sphere needs center_mm and radius_mm")
            g["c"] = _vec3(self.center_mm, "center_mm")
            g["z"] = np.array([0.0, 0.0, 1.0])
            self._positive_radius()
        elif self.kind == "tube":
            if self.side != "safe":
                raise ValueError("side: a tube is a safe region (guidance)")
            if self.path_mm is None or len(self.path_mm) < 2:
                raise ValueError("path_mm: a tube needs at least 2 path points")
            self._positive_radius()
            if not 3 <= self.n_sides <= 64:
                raise ValueError(f"n_sides: must be in [3, 64], got {self.n_sides!r}")
            pts = np.array([_vec3(v, f"path_mm[{i}]") for i, v in enumerate(self.path_mm)])
            seg = np.diff(pts, axis=0)
            lens = np.linalg.norm(seg, axis=1)
            if (lens < 1e-6).any():
                raise ValueError("path_mm: two consecutive path points coincide")
            T = seg / lens[:, None]
            B = [_perp_basis(t) for t in T]
            g["a"], g["T"], g["len"] = pts[:-1], T, lens
            g["B1"] = np.array([b[0] for b in B])
            g["B2"] = np.array([b[1] for b in B])
            ang = 2.0 * math.pi * np.arange(self.n_sides) / self.n_sides
            cs, sn = np.cos(ang), np.sin(ang)
            # Face normals of the inscribed polygon in the plane normal to each segment.
            g["M"] = (
                cs[None, :, None] * g["B1"][:, None, :] + sn[None, :, None] * g["B2"][:, None, :]
            )
        else:
            raise ValueError(
                f"kind must be half_space, polytope, sphere or tube, got {self.kind!r}"
            )
        if self.side not in ("forbidden", "safe"):
            raise ValueError(f"side must be 'forbidden' or 'safe', got {self.side!r}")

    def _positive_radius(self) -> None:
        r = self.radius_mm
        if r is None or not (math.isfinite(r) and r > 0.0):
            raise ValueError(f"radius_mm: must be finite and > 0, got {r!r}")
        if self.kind == "tube" or self.side == "safe":
            reach = r * math.cos(math.pi / self.n_sides) if self.kind == "tube" else r
            if self.margin_mm >= reach:
                raise ValueError(f"margin_mm: {self.margin_mm} leaves nothing of the {r} mm radius")

    @staticmethod
    def box(
        name: str,
        side: Side,
        points: tuple[str, ...],
        center_mm: Sequence[float],
        half_size_mm: Sequence[float],
        margin_mm: float,
        ramp_s: float | None,
    ) -> Fixture:
        """An axis-aligned box (a polytope of 6 faces)."""
        c = _vec3(center_mm, "center_mm")
        h = _vec3(half_size_mm, "half_size_mm")
        if (h <= 0).any():
            raise ValueError(f"half_size_mm: must be > 0, got {half_size_mm!r}")
        eye = np.eye(3)
        normals = tuple(tuple(float(v) for v in s * eye[i]) for i in range(3) for s in (1, -1))
        offsets = tuple(float(s * c[i] + h[i]) for i in range(3) for s in (1, -1))
        return Fixture(
            name,
            "polytope",
            side,
            points,
            margin_mm,
            8,
            ramp_s,
            normals=normals,
            offsets_mm=offsets,
        )

    @property
    def definition(self) -> tuple[object, ...]:
        """Everything that defines the fixture, comparable (a live change keeps a fixture
        whose definition is unchanged)."""
        return (
            self.kind,
            self.side,
            self.points,
            float(self.margin_mm),
            self.point_mm,
            self.normal,
            self.normals,
            self.offsets_mm,
            self.center_mm,
            self.radius_mm,
            self.path_mm,
            self.n_sides,
            self.ramp_s,
        )

    @property
    def faces_per_point(self) -> int:
        """Rows per body point."""
        if self.kind == "tube":
            return self.n_sides
        if self.kind == "polytope" and self.side == "safe":
            return int(self._geo["N"].shape[0])
        return 1

    def row_names(self) -> tuple[str, ...]:
        f = self.faces_per_point
        if f == 1:
            return tuple(f"{ROW_PREFIX}{self.name}:{p}" for p in self.points)
        return tuple(f"{ROW_PREFIX}{self.name}:{p}:{k}" for p in self.points for k in range(f))

    def signed_distance_mm(self, P: FloatArray) -> FloatArray:
        """Per point (k, 3) its clearance from the region's boundary on the allowed side (mm;
        negative: the penetration). Exact for half-spaces, spheres and tubes (the
        distance from the nearest segment's line, ``off_path_mm``); for a
        polytope the largest face distance (exact inside, a lower bound of the distance
        outside)."""
        P = np.atleast_2d(np.asarray(P, dtype=np.float64))
        g = self._geo
        if self.kind in ("half_space", "polytope"):
            s = P @ g["N"].T - g["b"]  # > 0 outside face i
            if self.kind == "half_space":
                return np.asarray(-s[:, 0])
            return np.asarray(s.max(axis=1) if self.side == "forbidden" else -s.max(axis=1))
        if self.kind == "sphere":
            assert self.radius_mm is not None
            r = np.linalg.norm(P - g["c"], axis=1)
            return np.asarray(
                r - self.radius_mm if self.side == "forbidden" else self.radius_mm - r
            )
        assert self.radius_mm is not None
        return np.asarray(self.radius_mm - self.off_path_mm(P))

    def off_path_mm(self, P: FloatArray) -> FloatArray:
        """A tube's off-path error per point (k,): the distance from the line of the
        nearest path segment (what the rows bound; beyond the path's ends the tube is the
        end segment's cylinder), mm."""
        g = self._geo
        P = np.atleast_2d(np.asarray(P, dtype=np.float64))
        _, j, _ = self.path_distance_mm(P)
        e = P - g["a"][j]
        e = e - np.einsum("ki,ki->k", e, g["T"][j])[:, None] * g["T"][j]
        return np.asarray(np.linalg.norm(e, axis=1))

    def path_distance_mm(self, P: FloatArray) -> tuple[FloatArray, NDArray[np.intp], FloatArray]:
        """A tube's path: per point the distance to the polyline (mm), the index of the
        nearest segment, and the arc length along the path of the nearest path point (mm)."""
        g = self._geo
        P = np.atleast_2d(np.asarray(P, dtype=np.float64))
        rel = P[:, None, :] - g["a"][None, :, :]  # (k, s, 3)
        along = np.einsum("ksi,si->ks", rel, g["T"])
        t = np.clip(along, 0.0, g["len"][None, :])
        near = g["a"][None] + t[..., None] * g["T"][None]
        dist = np.linalg.norm(P[:, None, :] - near, axis=2)
        j = dist.argmin(axis=1)
        k = np.arange(P.shape[0])
        s0 = np.concatenate([[0.0], np.cumsum(g["len"])])
        return dist[k, j], j, s0[j] + t[k, j]

    def rows(self, P: FloatArray, J: FloatArray, inv_tau: float) -> tuple[FloatArray, FloatArray]:
        """The rate rows (G (k·f, 6), ramp (k·f,)) for points P (k, 3) with Jacobians J
        (k, 3, 6), in the order of ``row_names``: ramp = (distance to the boundary less
        the margin)/τ, negative for a point beyond it. The hard row is G χ̇ ≤ max(ramp, 0);
        a negative ramp is also the rate of the soft pull back (``qp.append_rows``)."""
        Nr, gap = self.row_normals(P)
        f = self.faces_per_point
        Jr = J if f == 1 else np.repeat(J, f, axis=0)
        G = np.matmul(Nr[:, None, :], Jr)[:, 0, :]
        return G, gap * inv_tau

    def row_normals(self, P: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Per row (point-major, face-minor) the direction g (3,) whose rate g·J χ̇ the row
        bounds, and the distance (mm) from the point to the row's bound (the boundary less
        the margin; negative beyond it)."""
        g = self._geo
        m = self.margin_mm
        k = P.shape[0]
        if self.kind == "tube":
            assert self.radius_mm is not None
            reach = self.radius_mm * math.cos(math.pi / self.n_sides) - m
            j = (
                np.zeros(k, dtype=np.intp)
                if g["a"].shape[0] == 1
                else np.asarray(self.path_distance_mm(P)[1], dtype=np.intp)
            )
            M = g["M"][j]  # (k, f, 3): the inscribed polygon's face normals per point
            off = np.matmul(M, (P - g["a"][j])[:, :, None])[:, :, 0]
            return M.reshape(-1, 3), (reach - off).reshape(-1)
        if self.kind == "sphere":
            assert self.radius_mm is not None
            d = P - g["c"]
            r = np.sqrt((d * d).sum(axis=1))
            ok = r > 1e-12
            n = np.where(ok[:, None], d / np.where(ok, r, 1.0)[:, None], g["z"])
            if self.side == "forbidden":
                return -n, r - self.radius_mm - m
            return n, self.radius_mm - m - r
        N, b = g["N"], g["b"]
        s = P @ N.T - b  # (k, f): > 0 outside face i
        if self.kind == "half_space":
            # Forbidden side: n·p > h. Keep n·p ≤ h − margin.
            return np.broadcast_to(N[0], (k, 3)), -s[:, 0] - m
        if self.side == "safe":
            # Every face: N_i p ≤ b_i − margin; rows point-major, face-minor.
            return np.tile(N, (k, 1)), (-s - m).reshape(-1)
        # Forbidden polytope: stay beyond the most separating face, −N_i p ≤ −b_i − margin.
        i = s.argmax(axis=1)
        return -N[i], s[np.arange(k), i] - m


#: Weight of the soft pull that brings a point beyond its boundary back (per (mm/s)², the
#: task's is 1): the hard row only forbids motion further in, while the controller's own
#: estimate of the body can drift in without any command (the feedback correction varies
#: with the pose); 100 lets the pull win over a task pushing in at 30 mm/s once the point
#: is 30 τ/100 = 0.015 mm in (τ = 50 ms).
PULL_WEIGHT = 100.0
#: The pull back is never asked faster than this (mm/s along the boundary's normal), and
#: only for points at most PULL_DEPTH_MM past their bound: it is for the estimate's small
#: drifts; a body deeper inside (started there, by an override) is not driven anywhere,
#: its rows only forbid motion further in.
PULL_MAX_MM_S = 5.0
PULL_DEPTH_MM = 1.0
#: The estimate's own drift toward a bound (the smoothed correction's rate) is taken out
#: of the row up to this rate (mm/s): the drifts seen on the loaded cube reach 14 mm/s; a
#: re-sync's step through the smoothing filter would ask for far more, for a few cycles,
#: which the soft pull should not chase.
DRIFT_MAX_MM_S = 30.0


class FixtureRows:
    """One cycle's fixture rows: names, G (k, 6), upper (k,) ≥ 0 the hard bounds, ramp
    (k,) the same with the soft pull's target rate (< 0) where a point is a little past
    its bound (for ``qp.append_rows``), and the body points used (mm)."""

    __slots__ = ("G", "names", "points_mm", "ramp", "upper")

    def __init__(
        self, names: tuple[str, ...], G: FloatArray, ramp: FloatArray, points_mm: FloatArray
    ) -> None:
        self.names, self.G, self.ramp, self.points_mm = names, G, ramp, points_mm
        self.upper = np.maximum(ramp, 0.0)


class FixtureSet:
    """The fixtures in force, for one manipulator: which body points they need, and each
    cycle's rows (``rows``). Immutable; a change is a new set (applied at a cycle boundary)."""

    def __init__(self, params: ManipulatorParams, fixtures: Sequence[Fixture]) -> None:
        names = [f.name for f in fixtures]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"fixtures: names must be unique, repeated {dup}")
        self.params = params
        self.fixtures: tuple[Fixture, ...] = tuple(fixtures)
        pts: list[str] = []
        for f in self.fixtures:
            pts += [p for p in f.points if p not in pts]
        # The tip is always evaluated: the feedback correction is measured there.
        if "tip" not in pts:
            pts.append("tip")
        self.point_names: tuple[str, ...] = tuple(pts)
        self._tip = pts.index("tip")
        self._frac = np.array([arc_fraction(params, p) for p in pts])
        self._index = [np.array([pts.index(p) for p in f.points]) for f in self.fixtures]
        self.row_names: tuple[str, ...] = tuple(n for f in self.fixtures for n in f.row_names())
        # Per row, the index of its body point (rows are point-major, face-minor).
        self._row_point = (
            np.concatenate(
                [
                    np.repeat(ix, f.faces_per_point)
                    for f, ix in zip(self.fixtures, self._index, strict=True)
                ]
            )
            if self.fixtures
            else np.zeros(0, dtype=np.intp)
        )
        self._rows_per_fixture = np.array(
            [len(f.row_names()) for f in self.fixtures], dtype=np.intp
        )

    def __len__(self) -> int:
        return len(self.fixtures)

    @property
    def n_rows(self) -> int:
        return len(self.row_names)

    def estimated_points(self, chi: FloatArray, p_fb_mm: FloatArray | None) -> FloatArray:
        """The controller's estimate of the needed body points (k, 3) at χ (see the module
        docstring): model points shifted by the tip correction times the arc fraction."""
        P, _ = body_points_and_jacobians_chi(self.params, chi, self.point_names)
        if p_fb_mm is not None:
            P = P + self._frac[:, None] * (np.asarray(p_fb_mm) - P[self._tip])[None, :]
        return P

    def rows(
        self,
        chi: FloatArray,
        p_fb_mm: FloatArray | None,
        inv_tau: float,
        p_fb_rate_mm_s: FloatArray | None = None,
    ) -> FixtureRows:
        """Every fixture's rows at χ (6,), for the feedback tip ``p_fb_mm`` (None: the
        model itself) and the margin ramp 1/τ (1/s). ``p_fb_rate_mm_s``: how fast the
        feedback tip moves with no command (the smoothed correction's rate, mm/s; None:
        not known). A point moves by its arc fraction of it; where that carries the point
        toward its bound, the row's bound is lowered by that rate (at most
        ``DRIFT_MAX_MM_S``), so the estimate's whole motion, commanded and not, keeps the
        margin ramp; a bound that goes negative becomes the soft pull's target (the hard
        bound stays ≥ 0). A drift away from the bound never loosens it."""
        P, Js = body_points_and_jacobians_chi(self.params, chi, self.point_names)
        if p_fb_mm is not None:
            P = P + self._frac[:, None] * (np.asarray(p_fb_mm) - P[self._tip])[None, :]
        if not self.fixtures:
            return FixtureRows((), np.zeros((0, 6)), np.zeros(0), P)
        Ns, gaps, rates = [], [], []
        dt_s = 1.0 / inv_tau if inv_tau > 0 else 0.0
        for f, idx in zip(self.fixtures, self._index, strict=True):
            Nr, gap = f.row_normals(P[idx])
            Ns.append(Nr)
            gaps.append(gap)
            # A fixture's own ramp is never faster than the joint rows' (nor than dt).
            rates.append(inv_tau if f.ramp_s is None else min(inv_tau, 1.0 / max(f.ramp_s, dt_s)))
        # One product for every row: G_r = g_r · J(point of row r).
        N_all = np.concatenate(Ns) if len(Ns) > 1 else Ns[0]
        gap_all = np.concatenate(gaps) if len(gaps) > 1 else gaps[0]
        rate = np.repeat(rates, self._rows_per_fixture) if len(rates) > 1 else rates[0]
        G = np.matmul(N_all[:, None, :], Js[self._row_point])[:, 0, :]
        # Past the bound by at most PULL_DEPTH_MM: pulled back at ≤ PULL_MAX_MM_S;
        # deeper: bound 0 only.
        u = gap_all * rate
        u = np.where(gap_all >= -PULL_DEPTH_MM, np.maximum(u, -PULL_MAX_MM_S), np.maximum(u, 0.0))
        if p_fb_rate_mm_s is not None:
            # The estimate's own motion along each row (> 0: toward the bound): the
            # correction's rate times the row's point's arc fraction. Only for the points
            # the pull serves (at most PULL_DEPTH_MM past the bound).
            c_rate = np.asarray(p_fb_rate_mm_s, dtype=np.float64)
            if c_rate.shape == (3,) and np.isfinite(c_rate).all():
                drift = self._frac[self._row_point] * (N_all @ c_rate)
                drift = np.clip(drift, 0.0, DRIFT_MAX_MM_S)
                u = np.where(gap_all >= -PULL_DEPTH_MM, u - drift, u)
        return FixtureRows(self.row_names, G, u, P)

    def inside_forbidden(
        self, chi: FloatArray, p_fb_mm: FloatArray | None, tol_mm: float = 0.0
    ) -> list[str]:
        """Reasons, one per fixture whose region a body point is already on the wrong side
        of (beyond ``tol_mm``): 'fixture wall: tip is 1.20 mm inside'."""
        P = self.estimated_points(chi, p_fb_mm)
        out = []
        for f, idx in zip(self.fixtures, self._index, strict=True):
            sd = f.signed_distance_mm(P[idx])
            k = int(sd.argmin())
            if sd[k] < -tol_mm:
                where = "inside the forbidden region" if f.side == "forbidden" else "outside"
                out.append(f"fixture {f.name}: {f.points[k]} is {-sd[k]:.2f} mm {where}")
        return out


def binding_fixture(active: Sequence[str]) -> str | None:
    """The fixture named by the first active fixture row ("fix:<name>:...:upper"), if any."""
    for a in active:
        if a.startswith(ROW_PREFIX):
            return a[len(ROW_PREFIX) :].split(":", 1)[0]
    return None


def clip_scale(G: FloatArray, upper: FloatArray, x: FloatArray) -> float:
    """The governor's rule for rows G x ≤ upper (upper ≥ 0): the largest s ∈ [0, 1] with
    G (s x) ≤ upper, so s x keeps its direction and meets every row."""
    gx = G @ x
    over = gx > upper
    if not over.any():
        return 1.0
    return float(np.clip((upper[over] / gx[over]).min(), 0.0, 1.0))
