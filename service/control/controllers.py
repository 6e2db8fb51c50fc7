"""The two control laws: the paper's baseline and ours (feed-forward + feedback via the QP).

Both map (reference, feedback position, configuration) to a configuration velocity χ̇;
the loop then governs it against every hard limit, integrates it and sends motor setpoints.
Neither knows whether the feedback comes from a model, a tracker or a simulator.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

import kinematics
import qp
from kinematics import LinearRows, ManipulatorParams
from qp.fixtures import PULL_WEIGHT, FixtureSet, clip_scale
from qp.fused import FusedStep
from service.control.kernels import qp_law_xdot

Array = NDArray[np.float64]


class ControlInput(NamedTuple):
    """One cycle's inputs. ``chi`` is the commanded configuration, ``p_fb_mm`` the feedback
    tip position (model, estimate or measurement, by loop mode), ``p_d_mm``/``v_d_mm_s`` the
    reference and its velocity (the feed-forward); ``jacobian_chi`` ∂p/∂χ (3×6) at ``chi``
    when the caller has it already (the loop computes it with the model tip), else None.
    ``p_fb_rate_mm_s``: how fast the feedback tip moves by itself, with no command (the
    smoothed correction's rate, mm/s; None: not known, e.g. a correction that steps at
    frames): the fixture rows take it out of their bound (``qp.fixtures``).
    (A NamedTuple, not a dataclass: one is built every cycle.)"""

    t_s: float
    dt_s: float
    chi: Array
    chi_dot_prev: Array
    p_d_mm: Array
    v_d_mm_s: Array
    p_fb_mm: Array
    position: LinearRows
    velocity: LinearRows
    a_d_mm_s2: Array | None = None
    jacobian_chi: Array | None = None
    p_fb_rate_mm_s: Array | None = None


class ControlOutput(NamedTuple):
    """One step's answer. ``governed``: the controller has checked that χ + χ̇ dt keeps
    every position row and χ̇ every velocity row of the rows it was given (the governor's
    own fast test, ``step_keeps_rows``), so the loop's governor would pass χ̇ unchanged
    and need not run (False: not checked; the governor decides)."""

    chi_dot: Array
    xdot_ref_mm_s: Array
    status: str
    active: tuple[str, ...] = ()
    iterations: int = 0
    build_us: float = 0.0
    solve_us: float = 0.0
    reason: str = ""
    governed: bool = False


class Controller(Protocol):
    name: str

    def step(self, inp: ControlInput) -> ControlOutput: ...

    def reset(self, chi: Array) -> None: ...

    def set_limits(self, position: LinearRows, velocity: LinearRows) -> None: ...

    def set_gains(self, **values: float) -> None: ...


def damped_pinv(J: Array, damping: float, epsilon: float) -> Array:
    """Eq. (11): J⁺ = Jᵀ(JJᵀ + λI)⁻¹ if σ_min < ε, else the exact (right) inverse Jᵀ(JJᵀ)⁻¹.

    J is 3×6 (position only), so "J⁻¹" of the paper is the right pseudoinverse; σ_min is the
    smallest singular value, which is nonzero unless J loses rank entirely.
    """
    sigma = np.linalg.svd(J, compute_uv=False)
    lam = damping if sigma[-1] < epsilon else 0.0
    out: Array = J.T @ np.linalg.inv(J @ J.T + lam * np.eye(J.shape[0]))
    return out


@dataclass(frozen=True)
class PaperParams:
    """The paper's law (eq. 8-12). ``v_lim_mm_s``: the tip speed toward the target (mm/s);
    ``threshold_mm``: no motion below this error (0.1 mm in the paper); ``damping`` λ and
    ``epsilon`` ε of eq. (11) (1e-4 and 1e-3 in the paper).

    ``feed_length_mm`` L: the paper does not say how J⁺ weighs millimetres of feed against
    radians; unweighted, the minimum-norm Ψ̇ prefers bending to feeding by ~10⁴ and drives
    segment 2 into its limit on the way to the first vertex. J⁺ is therefore taken of
    J·diag(1, L, 1, 1, 1, 1) (a feed of L mm counts like 1 rad), the same exchange rate as
    our QP's regularisers; L = 0 gives the unweighted pseudoinverse."""

    v_lim_mm_s: float
    threshold_mm: float
    damping: float
    epsilon: float
    feed_length_mm: float

    def __post_init__(self) -> None:
        for name in ("v_lim_mm_s", "threshold_mm", "damping", "epsilon"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"controller.{name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.feed_length_mm) and self.feed_length_mm >= 0.0):
            raise ValueError(
                f"controller.feed_length_mm must be finite and >= 0, got {self.feed_length_mm!r}"
            )


class PaperController:
    """ẋ = v_lim e/‖e‖ (eq. 9), Ψ̇ = J⁺ ẋ with J = ∂p/∂Ψ (eq. 10-11), Ψ ← Ψ + Ψ̇ dt.

    It works in the paper's coordinates, keeping its own Ψ so that δ stays continuous (δ is
    undefined at θ = 0); the χ̇ it returns is exactly (χ(Ψ + Ψ̇ dt) − χ)/dt. It ignores
    every limit: the loop's governor enforces them.
    """

    name = "paper"

    def __init__(self, params: ManipulatorParams, law: PaperParams) -> None:
        self.params = params
        self.law = law
        self._psi: Array | None = None
        self._fixtures: FixtureSet | None = None
        # The QP's margin ramp time (qp.StepLimits' default), for the fixture rows.
        self.margin_time_s = qp.StepLimits().margin_time_s
        # Ψ boxes of the clamped pseudoinverse (θ_t against the 16-gon's inner radius).
        inner = math.cos(math.pi / 16)
        inf = math.inf
        self._box_lo = np.array(
            [params.phi_range_rad[0], params.d_range_mm[0], -inf, -inf, -inf, -inf]
        )
        self._box_hi = np.array(
            [
                params.phi_range_rad[1],
                params.d_range_mm[1],
                params.theta_max_rad[0] * inner,
                inf,
                params.theta_max_rad[1] * inner,
                inf,
            ]
        )

    def reset(self, chi: Array) -> None:
        self._psi = kinematics.chi_to_psi(chi)

    def set_limits(self, position: LinearRows, velocity: LinearRows) -> None:
        """The paper's law ignores the rows (the loop's governor enforces them)."""
        return None

    def set_fixtures(self, fixtures: FixtureSet | None) -> None:
        """Virtual fixtures the paper's way: the step is scaled like the governor scales
        it for a joint limit (``qp.fixtures.clip_scale``, same rows and margin ramp as the
        QP's), so at a fixture the tip stops instead of sliding along it."""
        self._fixtures = fixtures if fixtures is not None and len(fixtures) else None

    def set_gains(self, **values: float) -> None:
        """Change ``v_lim_mm_s`` (mm/s), ``threshold_mm`` (mm), ``pinv_damping`` λ or
        ``pinv_epsilon`` ε; validated as a whole (ValueError names the field)."""
        names = {"v_lim_mm_s": "v_lim_mm_s", "threshold_mm": "threshold_mm"}
        names |= {"pinv_damping": "damping", "pinv_epsilon": "epsilon"}
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"{', '.join(unknown)}: not a gain of the paper controller")
        self.law = dataclasses.replace(self.law, **{names[k]: v for k, v in values.items()})

    def _clamped_pinv(self, Js: Array, xdot: Array, dt: float, scale: Array) -> Array:
        """Eq. (11) on the columns of the coordinates free to move: a coordinate that this
        step would carry past its box (φ, d, θ_t ≤ θ_max cos(π/16)) is frozen and the
        pseudoinverse recomputed without it (at most once per coordinate). Without this,
        the limit governor cuts the frozen coordinate's share and the tip falls behind."""
        assert self._psi is not None
        lo, hi = self._box_lo, self._box_hi
        free = np.ones(6, dtype=bool)
        psi_dot = np.zeros(6)
        for _ in range(4):
            cols = np.flatnonzero(free)
            sub = damped_pinv(Js[:, cols], self.law.damping, self.law.epsilon) @ xdot
            psi_dot = np.zeros(6)
            psi_dot[cols] = sub * scale[cols]
            nxt = self._psi + psi_dot * dt
            out = free & (((nxt > hi) & (psi_dot > 0)) | ((nxt < lo) & (psi_dot < 0)))
            if not out.any():
                break
            free &= ~out
            if not free.any():
                return np.zeros(6)
        return psi_dot

    def step(self, inp: ControlInput) -> ControlOutput:
        t0 = time.perf_counter()
        if self._psi is None or not np.allclose(
            kinematics.psi_to_chi(self._psi), inp.chi, atol=1e-9
        ):
            # The governor scaled the last step (or this is the first): re-sync, keeping δ
            # where θ ≈ 0 so the direction does not jump.
            prev = self._psi
            self._psi = kinematics.chi_to_psi(inp.chi)
            if prev is not None:
                for k in (2, 4):
                    if self._psi[k] < 1e-9:
                        self._psi[k + 1] = prev[k + 1]
        e = inp.p_d_mm - inp.p_fb_mm
        n = float(np.linalg.norm(e))
        if n < self.law.threshold_mm:
            return ControlOutput(np.zeros(6), np.zeros(3), "AT_TARGET")
        xdot = self.law.v_lim_mm_s * e / n
        J = kinematics.position_jacobian(self.params, self._psi)
        scale = np.ones(6)
        if self.law.feed_length_mm > 0.0:
            scale[1] = self.law.feed_length_mm
        psi_dot = self._clamped_pinv(J * scale, xdot, inp.dt_s, scale)
        psi_next = self._psi + psi_dot * inp.dt_s
        chi_dot = (kinematics.psi_to_chi(psi_next) - inp.chi) / inp.dt_s
        self._psi = psi_next
        active: tuple[str, ...] = ()
        if self._fixtures is not None:
            inv_tau = 1.0 / max(self.margin_time_s, inp.dt_s)
            fr = self._fixtures.rows(inp.chi, inp.p_fb_mm, inv_tau, inp.p_fb_rate_mm_s)
            # Non-finite rows (a non-finite feedback tip) clip to a stop, never to no clip.
            finite = bool(np.isfinite(fr.G).all() and np.isfinite(fr.upper).all())
            s = clip_scale(fr.G, fr.upper, chi_dot) if finite else 0.0
            if s < 1.0:
                # The scaled step is not the one Ψ took: the next step re-syncs Ψ to χ.
                chi_dot = chi_dot * s
                gx = fr.G @ chi_dot if finite else np.zeros(len(fr.names))
                active = tuple(
                    f"{fr.names[i]}:upper" for i in np.flatnonzero(gx >= fr.upper - 1e-9)
                )
        us = (time.perf_counter() - t0) * 1e6
        return ControlOutput(chi_dot, xdot, "UNCONSTRAINED", active, solve_us=us)


@dataclass(frozen=True)
class QPLawParams:
    """Ours: ẋ_ref = ṗ_d + K (p_d − p̂), then the constrained step.

    ``gain_1_s`` K (1/s); ``max_correction_mm_s`` caps the feedback term's speed (mm/s) so a
    large error (after a load step) is closed at a bounded speed; ``solver`` a qp backend.

    ``lead_s`` T1 and ``lead2_s2`` T2: the model is commanded toward
    p_d + T1 ṗ_d + T2 p̈_d (and its velocity ṗ_d + T1 p̈_d), the first terms of the inverse
    of the tip's expected response (actuator lag τ and spring-mass ω_n, ζ):
    T1 = τ + 2ζ/ω_n, T2 = 2ζτ/ω_n + 1/ω_n². So the real tip, which lags the commands by
    about T1, arrives on the reference on time (docs/control.md)."""

    gain_1_s: float
    max_correction_mm_s: float
    solver: str
    lead_s: float
    lead2_s2: float

    def __post_init__(self) -> None:
        for name in ("gain_1_s", "max_correction_mm_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"controller.{name} must be a finite number > 0, got {v!r}")
        for name in ("lead_s", "lead2_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"controller.{name} must be in [0, 1], got {v!r}")


class QPController:
    """Feed-forward plus proportional feedback through the per-cycle QP (qp.build/solve)."""

    name = "qp"

    def __init__(
        self,
        params: ManipulatorParams,
        law: QPLawParams,
        weights: qp.Weights,
        accel_max: Array | None = None,
    ) -> None:
        self.params = params
        self.law = law
        self.weights = weights
        self.accel_max = None if accel_max is None else tuple(float(a) for a in accel_max)
        self.solver = qp.make_solver(law.solver)
        # "fused": every cycle without fixture rows is one compiled call (qp.fused); the
        # others go through build + the dual backend above, the same method.
        self._fused_on = law.solver == "fused"
        self._fused: FusedStep | None = None
        self._limits: qp.StepLimits | None = None
        self._limits_of: tuple[LinearRows, LinearRows] | None = None
        self._fixtures: FixtureSet | None = None

    def set_fixtures(self, fixtures: FixtureSet | None) -> None:
        """The virtual fixtures of the next cycles (None or an empty set: none); their rows
        are appended to each cycle's QP (``qp.append_rows``), named ``fix:<name>:<point>``."""
        self._fixtures = fixtures if fixtures is not None and len(fixtures) else None

    def set_limits(self, position: LinearRows, velocity: LinearRows) -> None:
        """The hard rows of the next cycles (the loop calls this at a cycle boundary when
        the limits change): validation and layout are done here, not per cycle."""
        self._limits = qp.StepLimits(
            position=_rows(position), velocity=_rows(velocity), accel_max=self.accel_max
        )
        # The rows themselves are kept (not their id()), so a new set is never mistaken
        # for a freed one whose address it happens to reuse.
        self._limits_of = (position, velocity)

    def _step_limits(self, position: LinearRows, velocity: LinearRows) -> qp.StepLimits:
        held = self._limits_of
        if (
            self._limits is None
            or held is None
            or held[0] is not position
            or held[1] is not velocity
        ):
            self.set_limits(position, velocity)
        assert self._limits is not None
        return self._limits

    def set_gains(self, **values: float) -> None:
        """Change the law's ``gain_1_s`` (1/s), ``max_correction_mm_s`` (mm/s), the lead
        terms ``lead_s`` (s) and ``lead2_s2`` (s²), or the cost's ``damping``,
        ``smoothing`` and ``task_weight``; validated as a whole (ValueError names the
        field), applied from the next step."""
        law_keys = {"gain_1_s", "max_correction_mm_s", "lead_s", "lead2_s2"}
        weight_keys = {"damping", "smoothing", "task_weight"}
        unknown = sorted(set(values) - law_keys - weight_keys)
        if unknown:
            raise ValueError(f"{', '.join(unknown)}: not a gain of the qp controller")
        law_values: dict[str, Any] = {k: v for k, v in values.items() if k in law_keys}
        w: dict[str, Any] = {k: v for k, v in values.items() if k in weight_keys}
        if "task_weight" in w:
            w["task_weight"] = (float(w["task_weight"]),) * 3
        # Only what changes is rebuilt: new weights rebuild the compiled step (and drop its
        # warm start), which a new lead (the adaptive lead, every few frames) must not.
        law = dataclasses.replace(self.law, **law_values) if law_values else self.law
        weights = dataclasses.replace(self.weights, **w) if w else self.weights
        self.law, self.weights = law, weights

    def reset(self, chi: Array) -> None:
        return None

    def xdot_reference(self, inp: ControlInput) -> Array:
        """The law's task velocity ẋ_ref (mm/s; :class:`QPLawParams`) in plain Python: the
        readable reference of the compiled ``kernels.qp_law_xdot`` that :meth:`step` runs
        (tests hold the two to the bit)."""
        law = self.law
        p_ref = inp.p_d_mm.tolist()
        v_ref = inp.v_d_mm_s.tolist()
        p_fb = inp.p_fb_mm.tolist()
        if inp.a_d_mm_s2 is not None and (law.lead_s or law.lead2_s2):
            a_d = inp.a_d_mm_s2.tolist()
            p_ref = [p_ref[i] + law.lead_s * v_ref[i] + law.lead2_s2 * a_d[i] for i in range(3)]
            v_ref = [v_ref[i] + law.lead_s * a_d[i] for i in range(3)]
        k = law.gain_1_s
        fb = [k * (p_ref[i] - p_fb[i]) for i in range(3)]
        n = math.sqrt(fb[0] * fb[0] + fb[1] * fb[1] + fb[2] * fb[2])
        if n > law.max_correction_mm_s:
            f = law.max_correction_mm_s / n
            fb = [x * f for x in fb]
        return np.array([v_ref[i] + fb[i] for i in range(3)])

    def _xdot_ref(self, inp: ControlInput) -> Array:
        law = self.law
        a_d = inp.a_d_mm_s2
        lead_on = a_d is not None and bool(law.lead_s or law.lead2_s2)
        try:
            out: Array = qp_law_xdot(
                inp.p_d_mm, inp.v_d_mm_s, inp.p_fb_mm if a_d is None else a_d, inp.p_fb_mm,
                lead_on, law.lead_s, law.lead2_s2, law.gain_1_s, law.max_correction_mm_s,
            )  # fmt: skip
        except (TypeError, ValueError):  # not float64 3-vectors: the reference converts
            return self.xdot_reference(inp)
        return out

    def step(self, inp: ControlInput) -> ControlOutput:
        xdot_ref = self._xdot_ref(inp)
        limits = self._step_limits(inp.position, inp.velocity)
        if self._fused_on and self._fixtures is None:
            fs = self._fused
            if fs is None or fs.limits is not limits or fs.weights is not self.weights:
                fs = self._fused = FusedStep(limits, self.weights, params=self.params)
            # One compiled call (the FK inside it unless the loop has J already); the
            # governor's verdict comes back with it, so the loop need not check again.
            fs.step(inp.chi, xdot_ref, inp.chi_dot_prev, inp.dt_s, inp.jacobian_chi)
            b = fs.brief()
            if b is not None:
                # The common cycle: the answer without building its StepResult.
                x, status, active, it, us = b
                return ControlOutput(x, xdot_ref, status, active, it, 0.0, us, "", fs.governed)
            r = fs.result()
            return ControlOutput(
                r.chi_dot, xdot_ref, r.status.name, r.active, r.iterations, 0.0, r.solve_us,
                r.reason, fs.governed,
            )  # fmt: skip
        J = inp.jacobian_chi
        if J is None:
            J = kinematics.position_jacobian_chi(self.params, inp.chi)
        problem = qp.build(J, xdot_ref, inp.chi, inp.chi_dot_prev, inp.dt_s, limits, self.weights)
        if self._fixtures is not None and problem.valid:
            inv_tau = 1.0 / max(limits.margin_time_s, inp.dt_s)
            fr = self._fixtures.rows(inp.chi, inp.p_fb_mm, inv_tau, inp.p_fb_rate_mm_s)
            problem = qp.append_rows(problem, fr.names, fr.G, fr.ramp, PULL_WEIGHT)
        res = self.solver.solve(problem)
        return ControlOutput(
            res.chi_dot,
            xdot_ref,
            res.status.name,
            tuple(res.active),
            res.iterations,
            res.build_us,
            res.solve_us,
            res.reason,
        )


def _rows(rows: LinearRows) -> qp.Rows:
    return qp.Rows(rows.names, rows.A, rows.lower, rows.upper)
