"""API load benchmark (issue 9): the servo loop at a 2 ms cycle on the simulator, once idle
and once under 200 status requests/s plus a 100 Hz servo_cp stream, for ``--duration`` s.

Reports loop overruns and cycle-time percentiles of both runs, the request latency
percentiles, and whether any request or streamed target was lost.

    .venv/bin/python bench/bench_api.py --duration 60 [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.api.client import Client  # noqa: E402

TOKEN = "bench-token-0123456789abcdef"
STATUS_PATHS = ("/v1/operating_state", "/v1/measured_cp", "/v1/setpoint_cp", "/v1/goal_cp")


#: Overruns are counted, not faulted (the default faults on 10 of 50), so that a run on a
#: shared machine completes and its overruns can be reported.
BENCH_SETS = ("safety.overrun_window=50", "safety.overrun_fault_count=50")


def start(period_ms: float, tmp: Path) -> tuple[subprocess.Popen[str], str]:
    port_file = tmp / f"port-{time.monotonic_ns()}.json"
    env = dict(os.environ, CONTIQ_TOKEN=TOKEN)
    cmd = [
        sys.executable, "-m", "service.cli", "serve", "--port", "0", "--port-file", str(port_file),
        "--set", f"controller.period_ms={period_ms}",
    ]  # fmt: skip
    for item in BENCH_SETS:
        cmd += ["--set", item]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    deadline = time.monotonic() + 60.0
    while not port_file.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"server did not start: {proc.communicate()[0]}")
        time.sleep(0.05)
    port = json.loads(port_file.read_text())["port"]
    return proc, f"http://127.0.0.1:{port}"


def stop(proc: subprocess.Popen[str]) -> int:
    proc.send_signal(signal.SIGTERM)
    return proc.wait(timeout=30.0)


def status_load(url: str, rate_hz: float, t_end: float, out: dict[str, Any]) -> None:
    """``rate_hz`` GETs per second on a fixed schedule, spread over worker threads so that
    a slow answer does not lower the offered rate (open loop, like independent clients)."""
    workers = 10
    results: list[tuple[int, int, list[float]]] = []
    lock = threading.Lock()
    t_start = time.perf_counter()

    def worker(k: int) -> None:
        lat: list[float] = []
        errors = sent = 0
        headers = {"Authorization": f"Bearer {TOKEN}"}
        with httpx.Client(base_url=url, headers=headers) as http:
            t_next = t_start + k / rate_hz
            while t_next < t_end:
                time.sleep(max(0.0, t_next - time.perf_counter()))
                path = STATUS_PATHS[sent % len(STATUS_PATHS)]
                t0 = time.perf_counter()
                try:
                    ok = http.get(path, timeout=10.0).status_code == 200
                except httpx.HTTPError:
                    ok = False
                lat.append(time.perf_counter() - t0)
                sent += 1
                errors += 0 if ok else 1
                t_next += workers / rate_hz
        with lock:
            results.append((sent, errors, lat))

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out.update(
        sent=sum(r[0] for r in results),
        errors=sum(r[1] for r in results),
        latency_s=[x for r in results for x in r[2]],
        wall_s=time.perf_counter() - t_start,
    )


def servo_load(client: Client, rate_hz: float, t_end: float, out: dict[str, Any]) -> None:
    p0 = client.setpoint_cp()
    sent = 0
    with client.servo_cp() as stream:
        t_start = time.perf_counter()
        t_next = t_start
        while t_next < t_end:
            phase = 2.0 * math.pi * 0.2 * (t_next - t_start)
            # A 2 mm circle at 0.2 Hz, entered smoothly from the start point.
            stream.send(p0 + 2.0 * np.array([math.cos(phase) - 1.0, math.sin(phase), 0.0]))
            sent += 1
            t_next += 1.0 / rate_hz
            time.sleep(max(0.0, t_next - time.perf_counter()))
        rejected = stream.errors(timeout_s=0.2)
    out.update(sent=sent, rejected=len(rejected))


def run(period_ms: float, duration_s: float, load: bool, tmp: Path) -> dict[str, Any]:
    proc, url = start(period_ms, tmp)
    result: dict[str, Any] = {"load": load}
    try:
        with Client(url, token=TOKEN, timeout_s=10.0) as c:
            c.enable(5.0)
            before = c.stats()
            t_end = time.perf_counter() + duration_s
            if load:
                status: dict[str, Any] = {}
                servo: dict[str, Any] = {}
                threads = [
                    threading.Thread(target=status_load, args=(url, 200.0, t_end, status)),
                    threading.Thread(target=servo_load, args=(c, 100.0, t_end, servo)),
                ]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                time.sleep(0.5)
                lat = np.asarray(status["latency_s"]) * 1e3
                result["requests"] = {
                    "sent": status["sent"],
                    "failed": status["errors"],
                    "rate_hz": status["sent"] / status["wall_s"],
                    "latency_ms": {
                        "p50": float(np.percentile(lat, 50)),
                        "p99": float(np.percentile(lat, 99)),
                        "max": float(lat.max()),
                    },
                }
                result["servo"] = {"sent": servo["sent"], "rejected": servo["rejected"]}
            else:
                time.sleep(duration_s)
            after = c.stats()
            st = c.operating_state()
            result["state"] = st["state"]
            result["loop_t_s"] = st["t_s"]
        result["stats_before"] = before
        result["stats"] = after
        if load:
            got = after["servo_targets_received"] - before["servo_targets_received"]
            result["servo"]["received"] = got
    finally:
        result["exit_code"] = stop(proc)
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per run")
    ap.add_argument("--period-ms", type=float, default=2.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        idle = run(args.period_ms, args.duration, False, Path(d))
        loaded = run(args.period_ms, args.duration, True, Path(d))
    failed = failures({"idle": idle, "API load": loaded})
    if args.json:
        print(json.dumps({"idle": idle, "load": loaded, "failed": failed}, indent=2))
        return 1 if failed else 0
    for name, r in (("idle", idle), ("API load", loaded)):
        s = r["stats"]
        print(
            f"{name:8s}: cycles {s['cycles']}, overruns {s['overruns']}, late wakeups "
            f"{s['late_wakeups']}, cycle µs p50 {s['cycle_us']['p50']:.0f} p99 "
            f"{s['cycle_us']['p99']:.0f} max {s['cycle_us']['max']:.0f}, state {r['state']}, "
            f"exit {r['exit_code']}"
        )
    q = loaded["requests"]
    print(
        f"requests: {q['sent']} sent ({q['rate_hz']:.1f}/s), {q['failed']} failed, latency ms "
        f"p50 {q['latency_ms']['p50']:.2f} p99 {q['latency_ms']['p99']:.2f} "
        f"max {q['latency_ms']['max']:.2f}"
    )
    sv = loaded["servo"]
    print(f"servo_cp: {sv['sent']} sent, {sv['received']} received, {sv['rejected']} rejected")
    for why in failed:
        print(f"FAILED: {why}")
    return 1 if failed else 0


def failures(runs: dict[str, dict[str, Any]]) -> list[str]:
    """A benchmark run that did not end as planned (ENABLED, the server exiting 0) is a
    failed run, whatever its timing figures say."""
    out = []
    for name, r in runs.items():
        if r.get("state") != "ENABLED":
            out.append(f"{name}: the run ended {r.get('state')}, not ENABLED")
        if r.get("exit_code") != 0:
            out.append(f"{name}: the server exited {r.get('exit_code')}")
    return out


if __name__ == "__main__":
    sys.exit(main())
