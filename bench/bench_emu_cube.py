"""The paper's closed-loop cube over the emulators (issue 15): ``contiq emulate`` serves the
simulator as the motor board and the Vega, ``contiq run`` drives it over loopback from a
copy of the scenario with a ``[hardware]`` section (its loop in a process of its own), at
``--period-ms``, ``--runs`` times, each on a fresh emulator. Prints per run whether it
completed without FAULT, the measured error and the loop's timing, and what the emulator
saw (its real-time grants; the longest a board datagram waited in its socket's queue, which
the board's watchdog does not count since it runs on arrival times); then the count.
``--set PATH=VALUE`` goes to the host's run (e.g. a smaller cube, to shorten each run).

    .venv/bin/python bench/bench_emu_cube.py --period-ms 2 --runs 10
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper_closed_0g.toml"


def one_run(
    period_ms: float, tmp: Path, overrides: list[str], emu_rt: bool = True
) -> dict[str, Any]:
    emu = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "emulate", "--scenario", str(SCENARIO),
         "--board-port", "0", "--vega-port", "0", *([] if emu_rt else ["--no-realtime"])],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        assert emu.stdout is not None
        endpoints = json.loads(emu.stdout.readline())
        rom = tmp / "base_marker.rom"
        rom.write_bytes(bytes(range(256)) * 2)
        hw = tmp / f"hw-{time.monotonic_ns()}.toml"
        hw.write_text(
            SCENARIO.read_text()
            + f'\n[hardware]\nboard = "{endpoints["board"]}"\n'
            + f'tracker = "{endpoints["tracker"]}"\nrom = "{rom}"\n'
        )
        sets = [x for o in overrides for x in ("--set", o)]
        out = subprocess.run(
            [sys.executable, "-m", "service.cli", "run", str(hw), "--json",
             "--set", f"controller.period_ms={period_ms}", *sets],
            cwd=ROOT, capture_output=True, text=True, timeout=900,
        )  # fmt: skip
    finally:
        emu.terminate()
        rest, _ = emu.communicate(timeout=30)
    emu_stats: dict[str, Any] = {}
    for line in rest.splitlines():
        if line.startswith('{"stopped"'):
            emu_stats = json.loads(line)["stopped"]
    emu_stats["realtime"] = endpoints.get("realtime")
    try:
        s = json.loads(out.stdout)
    except json.JSONDecodeError:
        return {"ok": False, "error": (out.stderr or out.stdout)[-500:], "emulator": emu_stats}
    return {
        "ok": s["state"] != "FAULT" and not any(f["state"] == "FAULT" for f in s["faults"]),
        "state": s["state"],
        "faults": [f["reason"] for f in s["faults"]],
        "error_mean_mm": s["error_mm"]["measured"]["mean"],
        "error_max_mm": s["error_mm"]["measured"]["max"],
        "error_rms_mm": s["error_mm"]["measured"]["rms"],
        "timing": s.get("timing", {}),
        "realtime": s.get("loop_process", {}).get("realtime"),
        "wall_s": s.get("wall_s"),
        "calibration": (s.get("calibration") or {}).get("commands"),
        "host_gc": s.get("loop_process", {}).get("gc"),
        "board_commands": s.get("hardware", {}).get("board_commands"),
        "trajectory_t0_s": s.get("trajectory_t0_s"),
        "emulator": emu_stats,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--period-ms", type=float, default=2.0)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE")
    ap.add_argument("--no-emulator-realtime", dest="emu_rt", action="store_false")
    args = ap.parse_args()
    print(f"load average before: {os.getloadavg()}", flush=True)
    ok = 0
    with tempfile.TemporaryDirectory() as d:
        for k in range(args.runs):
            r = one_run(args.period_ms, Path(d), args.set, args.emu_rt)
            ok += bool(r["ok"])
            t = r.get("timing") or {}
            lat = t.get("lateness_us", {})
            print(
                f"run {k + 1}: {'completed' if r['ok'] else 'FAULT'} "
                f"{r.get('faults', r.get('error'))} "
                f"measured error mean/max/rms {r.get('error_mean_mm', float('nan')):.3f}/"
                f"{r.get('error_max_mm', float('nan')):.3f}/"
                f"{r.get('error_rms_mm', float('nan')):.3f}"
                f" mm, wall {r.get('wall_s')} s, late "
                f"{t.get('late_cycles')} skipped {t.get('skipped_cycles')} of {t.get('cycles')}, "
                f"lateness p99/p99.9/max {lat.get('p99')}/{lat.get('p99.9')}/{lat.get('max')} µs, "
                f"worst gaps {[g['gap_ms'] for g in t.get('worst_recent_gaps', [])][:3]} ms",
                flush=True,
            )
            if r.get("calibration"):
                print(f"  calibration's commands: {r['calibration']}", flush=True)
            if r.get("board_commands"):
                print(
                    f"  board commands as sent (trajectory from t = {r.get('trajectory_t0_s')} "
                    f"s): {r['board_commands']}",
                    flush=True,
                )
            e = r.get("emulator", {})
            print(
                f"  emulator: board {e.get('board_state')} {e.get('board_fault')!r}, "
                f"{e.get('datagrams')} datagrams, max queue wait {e.get('max_rx_delay_ms')} ms "
                f"(kernel stamps {e.get('kernel_timestamps')}), plant overruns "
                f"{e.get('plant_overruns')}, gc {e.get('gc')}; {e.get('realtime')}; "
                f"host {r.get('realtime')}, host gc {r.get('host_gc')}",
                flush=True,
            )
    print(f"{ok} of {args.runs} runs completed without FAULT at {args.period_ms:g} ms")
    print(f"load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
