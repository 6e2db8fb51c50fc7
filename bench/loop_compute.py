"""The servo loop's compute per cycle (``ServoLoop.run_cycle``, plant excluded), interleaved.

Usage: .venv/bin/python bench/loop_compute.py [--scenario FILE] [--cycles N] [--set K=V ...]

Two loops are built from the same scenario on two simulators in lock-step and run cycle
by cycle in alternation (so the machine's load falls on both alike): ``fused`` (the
default: the controller's one compiled call hands back the governor's verdict and the loop
skips ``govern`` and the finiteness check of χ̇) and ``governor`` (the same controller,
its verdict withheld, so the loop governs and checks as before). Prints the p50 and p90 of
each loop's own ``compute_us`` (what the run summary's ``cycle_us`` reports) after the
motion calibration, and checks that both loops sent the same motor commands.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.config import build
from service.config.load import load_scenario
from service.control.controllers import ControlInput, Controller, ControlOutput
from service.control.loop import ServoLoop

ROOT = Path(__file__).resolve().parents[1]


class _Withheld:
    """A controller whose answers never come back governed (the loop checks them itself)."""

    def __init__(self, inner: Controller) -> None:
        self._inner = inner
        self.name = inner.name

    def step(self, inp: ControlInput) -> ControlOutput:
        return self._inner.step(inp)._replace(governed=False)

    def __getattr__(self, name: str) -> object:
        return getattr(self._inner, name)


def _loop(path: Path, overrides: list[str], withhold: bool) -> ServoLoop:
    sc = load_scenario(path, overrides)
    plant = build.open_plant(sc)
    loop = build.build_loop(sc, plant, None).loop
    if withhold:
        loop.controller = _Withheld(loop.controller)  # type: ignore[assignment]
    loop.command("enable")
    loop.start_schedule()
    return loop


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper_closed_0g.toml"))
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    args = ap.parse_args()
    loops = {
        "fused": _loop(Path(args.scenario), args.overrides, False),
        "governor": _loop(Path(args.scenario), args.overrides, True),
    }
    for lp in loops.values():
        lp.stats.compute_us.clear()
    same = True
    for i in range(args.cycles):
        order = list(loops.items()) if i % 2 else list(loops.items())[::-1]
        recs = {}
        for name, lp in order:
            recs[name] = lp.run_cycle()
            lp.wait_next()
        same &= bool(np.array_equal(recs["fused"].motors, recs["governor"].motors))
    print(f"{'loop':10s} {'cycles':>7s} {'compute p50 us':>15s} {'p90 us':>8s}")
    for name, lp in loops.items():
        c = np.asarray(lp.stats.compute_us)
        print(f"{name:10s} {len(c):7d} {np.percentile(c, 50):15.1f} {np.percentile(c, 90):8.1f}")
    print(f"same motor commands every cycle: {same}")


if __name__ == "__main__":
    main()
