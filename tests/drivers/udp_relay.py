"""A UDP relay between a host (front) and a board (back), in a process of its own, for the
end-to-end tests: ``python udp_relay.py BOARD_HOST BOARD_PORT``.

It forwards both ways, counts the host's datagrams and stamps their arrival (the kernel's
``SO_TIMESTAMPNS``) and its own reads of them. It outlives the board behind it (a dead
port is not an error). It prints ``{"port": P, "realtime": "..."}`` once, then answers
one line per line read on stdin: ``count`` → the number of the host's datagrams so far;
``gaps`` → a JSON object of the 3 longest gaps between them, as (gap ms, s since the first)
by arrival and by read. End of stdin ends it.

Why a process: the board's watchdog sees the gaps between the relay's *sends*. As a thread
of the test's own process (pytest's interpreter, its large heap and its client calls) the
relay's reads were seen up to 3 ms later than the datagrams' arrival, enough to carry an
18 ms gap of the host past a 20 ms watchdog. Here nothing else holds its interpreter, and
it asks for SCHED_FIFO (granted or not, it says which).
"""

from __future__ import annotations

import itertools
import json
import os
import select
import socket
import struct
import sys
import time

#: Linux's SO_TIMESTAMPNS (the socket module does not export it).
SO_TIMESTAMPNS = 35
#: Below the loop's 50 and above the emulator's 40-42: the relay is part of the link.
RT_PRIORITY = 45


def _worst(ts: list[float], n: int = 3) -> list[tuple[float, float]]:
    gaps = sorted(((b - a, b - ts[0]) for a, b in itertools.pairwise(ts)), reverse=True)
    return [(round(g * 1e3, 1), round(t, 2)) for g, t in gaps[:n]]


def main(board_host: str, board_port: int) -> int:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
        realtime = f"SCHED_FIFO {RT_PRIORITY}"
    except (PermissionError, OSError, AttributeError) as exc:
        realtime = f"SCHED_OTHER (SCHED_FIFO refused: {exc})"
    board = (board_host, board_port)
    front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    front.bind(("127.0.0.1", 0))
    front.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    back.bind(("127.0.0.1", 0))
    host: tuple[str, int] | None = None
    arrivals: list[float] = []
    reads: list[float] = []
    stdin = sys.stdin.fileno()
    pending = b""
    print(json.dumps({"port": front.getsockname()[1], "realtime": realtime}), flush=True)
    while True:
        ready, _, _ = select.select([front, back, stdin], [], [])
        for r in ready:
            if r == stdin:
                chunk = os.read(stdin, 4096)
                if not chunk:
                    return 0
                pending += chunk
                while b"\n" in pending:
                    line, pending = pending.split(b"\n", 1)
                    if line.strip() == b"count":
                        print(len(arrivals), flush=True)
                    elif line.strip() == b"gaps":
                        report = {"arrival": _worst(arrivals), "read": _worst(reads)}
                        print(json.dumps(report), flush=True)
                    else:
                        print(json.dumps({"error": f"unknown request {line!r}"}), flush=True)
                continue
            try:
                data, anc, _flags, addr = r.recvmsg(65536, socket.CMSG_SPACE(16))
            except OSError:
                continue
            if r is front:
                read_s = time.time()
                arrival_s = read_s
                for level, kind, payload in anc:
                    if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
                        sec, nsec = struct.unpack("qq", payload[:16])
                        arrival_s = sec + nsec * 1e-9
                host = addr
                try:
                    back.sendto(data, board)
                except OSError:
                    pass  # the board is down: the datagram is lost, as on a real LAN
                arrivals.append(arrival_s)
                reads.append(read_s)
            elif host is not None:
                try:
                    front.sendto(data, host)
                except OSError:
                    pass


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2])))
