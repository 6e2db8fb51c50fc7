"""Why `contiq emulate`'s board thread runs above the plant's stepper (issue 15): in one
SCHED_FIFO process on one CPU, a thread that serves a UDP socket beside a thread that
computes in Python (a 50 ms "step" every 0.25 s), datagrams sent every 2 ms by another
process; prints the longest a datagram waited to be read, with the serving thread at the
same FIFO priority as the busy one and then one above. At the same priority the woken
thread is not scheduled until the busy one sleeps (FIFO does not preempt its equals), so it
cannot even ask for the interpreter lock; one above, it preempts and has the lock within a
switch interval. Needs SCHED_FIFO (run as root); uses CPU ``--cpu`` at FIFO 30 (below a
loop's 50 and the emulator's 40) for ~3 s per case.

    .venv/bin/python bench/diag_fifo_same_priority.py
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time

BASE = 30


def one_case(cpu: int, above: bool) -> float:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    addr = rx.getsockname()
    worst = [0.0]
    stop = threading.Event()

    def serve() -> None:
        if above:
            os.sched_setscheduler(
                threading.get_native_id(), os.SCHED_FIFO, os.sched_param(BASE + 1)
            )
        rx.settimeout(0.1)
        while not stop.is_set():
            try:
                data = rx.recv(64)
            except TimeoutError:
                continue
            worst[0] = max(worst[0], time.perf_counter() - float(data.decode()))

    def step() -> None:
        while not stop.is_set():
            t = time.perf_counter()
            while time.perf_counter() - t < 0.05:
                pass
            time.sleep(0.2)

    threads = [threading.Thread(target=serve), threading.Thread(target=step)]
    for t in threads:
        t.start()
    sender = (
        "import socket, time\n"
        "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
        "t = time.perf_counter()\n"
        "while time.perf_counter() - t < 3.0:\n"
        f"    s.sendto(repr(time.perf_counter()).encode(), {addr!r})\n"
        "    time.sleep(0.002)\n"
    )
    subprocess.run([sys.executable, "-c", sender], check=True)
    stop.set()
    for t in threads:
        t.join()
    rx.close()
    return worst[0]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu", type=int, default=max(os.sched_getaffinity(0)))
    args = ap.parse_args()
    os.sched_setaffinity(0, {args.cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(BASE))
    sys.setswitchinterval(0.0005)
    for above in (False, True):
        w = one_case(args.cpu, above)
        where = "one priority above" if above else "at the same FIFO priority as"
        print(f"serving thread {where} the busy one: longest queue wait {w * 1e3:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
