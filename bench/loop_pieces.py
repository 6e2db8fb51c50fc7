"""What each piece of the servo loop's cycle costs, on a real state (issue 22).

Usage: .venv/bin/python bench/loop_pieces.py [--scenario FILE] [--warm N] [--number N]

Builds the scenario's loop on the simulator, runs ``--warm`` cycles of its cube (so the
estimator, the identification and the monitors are in their running state), then times
each call the cycle makes, alone, on the state of that cycle (``timeit``, µs per call; the
best of 5 repetitions of ``--number`` calls). A piece that changes state (the estimator's
record, the compensation, the monitors) is timed as it runs, repeatedly, at one time: its
cost, not its result, is the figure. Last, ``run_cycle`` itself (the loop's compute: what
``cycle_us`` reports) and a whole simulated cycle (with the plant's step).
"""

from __future__ import annotations

import argparse
import sys
import timeit
from collections.abc import Callable
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kinematics.compiled import SERIES_COEFFS, tip_and_jacobian_kernel
from service.config import build
from service.config.load import load_scenario
from service.control.controllers import ControlInput, QPController
from service.control.kernels import advance_and_map
from service.control.safety import first_non_finite

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper_closed_100g.toml"))
    ap.add_argument("--warm", type=int, default=3000, help="cycles run first (default 3000)")
    ap.add_argument("--number", type=int, default=5000, help="calls per repetition")
    args = ap.parse_args()
    sc = load_scenario(args.scenario, [])
    plant = build.open_plant(sc)
    built = build.build_loop(sc, plant, None)
    lp = built.loop
    lp.command("enable")
    lp.start_schedule()
    lp.set_reference(build.make_reference(sc, built.params, lp.feedback_tip()))
    for _ in range(args.warm):
        lp.run_cycle()
        lp.wait_next()
    t = lp.clock.now_s()
    p_d, v_d, a_d = lp.reference.sample(t - lp.reference_t0_s)
    prm = lp.params
    p_model, J = tip_and_jacobian_kernel(
        prm.L1_mm, prm.Ln_mm, prm.L2_mm, prm.Lg_mm, lp.chi, True, SERIES_COEFFS
    )
    p_fb = lp.estimator.estimate(p_model)
    inp = ControlInput(t, lp.loop.period_s, lp.chi, lp.chi_dot, p_d, v_d, p_fb,
                       lp.position_rows, lp.velocity_rows, a_d, J, lp._feedback_rate())  # fmt: skip
    ctl = lp.controller
    if not isinstance(ctl, QPController) or lp.tracker is None:
        raise SystemExit("loop_pieces needs a closed-loop QP scenario with a tracker")
    tracker = lp.tracker
    out = ctl.step(inp)
    dt = lp.loop.period_s

    def piece(name: str, f: Callable[[], object]) -> None:
        f()
        us = min(timeit.repeat(f, number=args.number, repeat=5)) / args.number * 1e6
        print(f"{name:44s} {us:7.2f}")

    print(f"{'piece (µs per call)':44s} {'best':>7s}")
    piece("timing.record", lambda: lp.timing.record(t, 0.0))
    piece("tracker.latest", tracker.latest)
    piece("link.read_state (simulator)", lp.link.read_state)
    piece("following_monitor.record",
          lambda: lp.following_monitor.record(dt, lp.motors_sent, lp.motors_sent))  # fmt: skip
    piece("FK + ∂p/∂χ (compiled kernel)",
          lambda: tip_and_jacobian_kernel(prm.L1_mm, prm.Ln_mm, prm.L2_mm, prm.Lg_mm, lp.chi,
                                          True, SERIES_COEFFS))  # fmt: skip
    piece("estimator.record_model", lambda: lp.estimator.record_model(t, p_model))
    piece("estimator.estimate", lambda: lp.estimator.estimate(p_model))
    piece("reference.sample", lambda: lp.reference.sample(t - lp.reference_t0_s))
    piece("first_non_finite (4 vectors)",
          lambda: first_non_finite(p_d=p_d, v_d=v_d, a_d=a_d, p_fb=p_fb))  # fmt: skip
    piece("hold + error monitors",
          lambda: (lp.hold_monitor.record(None), lp.error_monitor.record(t, 0.1)))  # fmt: skip
    piece("ControlInput", lambda: ControlInput(t, dt, lp.chi, lp.chi_dot, p_d, v_d, p_fb,
                                               lp.position_rows, lp.velocity_rows, a_d, J,
                                               lp._feedback_rate()))  # fmt: skip
    piece("controller.step (all of it)", lambda: ctl.step(inp))
    piece("  the law's task velocity (kernel)", lambda: ctl._xdot_ref(inp))
    fs = ctl._fused
    if fs is not None:
        xr = ctl._xdot_ref(inp)
        piece("  FusedStep.step (the one call)",
              lambda: fs.step(inp.chi, xr, inp.chi_dot_prev, dt, J))  # fmt: skip
        piece("  FusedStep.brief", fs.brief)
    piece("χ + χ̇ dt, M χ and M χ̇ (one kernel)",
          lambda: advance_and_map(lp.chi, out.chi_dot, dt, lp.M))  # fmt: skip
    m, r = lp.M @ lp.chi, lp.M @ lp.chi_dot
    piece("compensator.apply", lambda: lp.compensator.apply(m, r, dt))
    piece("link.send_setpoints (simulator)", lambda: lp.link.send_setpoints(lp.motors_sent, t))

    def cycle() -> None:
        lp.run_cycle()
        lp.wait_next()

    # run_cycle alone repeats one instant (no new frame, no new reading, dt = 0): the
    # common cycle's cost; the warm-up's own cycle_us (below) includes the frames.
    piece("run_cycle (the loop's compute)", lp.run_cycle)
    piece("a simulated cycle (loop, plant step, frames)", cycle)
    c = np.asarray(lp.stats.compute_us)
    print(f"cycle_us of the warm-up run: p50 {np.median(c):.1f}")


if __name__ == "__main__":
    main()
