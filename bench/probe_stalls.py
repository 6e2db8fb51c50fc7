"""How long this machine holds off a real-time thread that does nothing (issue 15): one bare
process per CPU, SCHED_FIFO at ``--priority`` (the loop's 50 by default), pinned, the
collector off, sleeping to a ``--period-ms`` schedule as the servo loop does (no GIL
partner, no sockets, no numerics), for ``--duration-s``. Prints per CPU the wake-up
lateness (p50/p99/p99.9/max), the stalls over ``--stall-ms`` and how many of them overlap a
stall of the other CPU (both held off at once: the whole virtual machine, not a task of
ours), and the CPUs' steal time (``/proc/stat``) over the run. What a host loop cannot do
better than on this machine, whatever its code.

    .venv/bin/python bench/probe_stalls.py --duration-s 60
"""

from __future__ import annotations

import argparse
import gc
import json
import multiprocessing as mp
import os
import sys
import time
from typing import Any


def _steal() -> dict[str, int]:
    out = {}
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith("cpu") and line[3] != " ":
                parts = line.split()
                out[parts[0]] = int(parts[8])
    return out


def _probe(cpu: int, priority: int, period_s: float, duration_s: float, stall_s: float) -> Any:
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = True
    except PermissionError:
        fifo = False
    gc.disable()
    lat: list[float] = []
    stalls: list[tuple[float, float]] = []
    t0 = time.perf_counter()
    nxt = t0 + period_s
    while time.perf_counter() - t0 < duration_s:
        r = nxt - time.perf_counter()
        if r > 0:
            time.sleep(r)
        now = time.perf_counter()
        late = now - nxt
        lat.append(late)
        if late > stall_s:
            stalls.append((time.clock_gettime(time.CLOCK_MONOTONIC) - late, late))
        nxt += period_s
        if nxt < now:
            nxt = now + period_s
    return {"cpu": cpu, "fifo": fifo, "lat": sorted(lat), "stalls": stalls}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--period-ms", type=float, default=2.0)
    ap.add_argument("--priority", type=int, default=50)
    ap.add_argument("--stall-ms", type=float, default=3.0)
    args = ap.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    print(f"load average before: {os.getloadavg()}", flush=True)
    s0 = _steal()
    with mp.get_context("spawn").Pool(len(cpus)) as pool:
        res = pool.starmap(
            _probe,
            [
                (c, args.priority, args.period_ms * 1e-3, args.duration_s, args.stall_ms * 1e-3)
                for c in cpus
            ],
        )
    s1 = _steal()
    for r in res:
        lat, n = r["lat"], len(r["lat"])
        others = [s for o in res if o is not r for s in o["stalls"]]

        def overlaps(x: tuple[float, float], others: list[tuple[float, float]] = others) -> bool:
            return any(min(x[0] + x[1], y[0] + y[1]) > max(x[0], y[0]) for y in others)

        big = sorted((s[1] for s in r["stalls"]), reverse=True)
        both = sum(1 for s in r["stalls"] if overlaps(s))
        over20 = sum(1 for s in big if s > 0.020)
        print(
            json.dumps(
                {
                    "cpu": r["cpu"],
                    "sched_fifo": r["fifo"],
                    "wakeups": n,
                    "lateness_us": {
                        "p50": round(lat[n // 2] * 1e6),
                        "p99": round(lat[int(n * 0.99)] * 1e6),
                        "p99.9": round(lat[int(n * 0.999)] * 1e6),
                        "max": round(lat[-1] * 1e6),
                    },
                    f"stalls_over_{args.stall_ms:g}_ms": len(big),
                    "stalls_over_20_ms": over20,
                    "overlapping_the_other_cpus_stalls": both,
                    "worst_ms": [round(x * 1e3, 2) for x in big[:8]],
                    "steal_ms": 10 * (s1[f"cpu{r['cpu']}"] - s0[f"cpu{r['cpu']}"]),
                }
            ),
            flush=True,
        )
    print(f"load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
