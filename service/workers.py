"""The worker processes of sweeps, searches and ``contiq paper``: a spawned process pool whose
workers ignore ^C and die with their driver, and its start ahead of the driver's imports.

Only the standard library is imported here, so a command can start its workers first and
import the heavy modules (numba's kernels, the simulator) while the workers import theirs:
on two cores the two imports overlap instead of following each other.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import Any

#: What a point needs in a worker (``execute.evaluate`` and ``runner.run_scenario``).
WORKER_MODULES = ("service.experiments.execute", "service.runner")


#: How long (s) after an interruption was dropped inside a finalizer it is sent again.
REDELIVER_S = 0.005


class Interrupted(KeyboardInterrupt):
    """A stop asked for by a signal (SIGINT or SIGTERM) while :func:`stop_on_signals` is on.

    A ``KeyboardInterrupt`` so that code written for ^C treats SIGTERM the same way.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        """The shell's convention for a process ended by a signal: 128 + its number."""
        return 128 + self.signum


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """Within: SIGINT and SIGTERM raise :class:`Interrupted` in the main thread.

    SIGTERM's default action ends this process at once, before any ``finally`` could stop the
    pool, and leaves the workers (and multiprocessing's resource tracker, which lives as long
    as they hold its pipe) running. As an exception it unwinds through the executor, which
    terminates its workers. Repeated signals are ignored while that cleanup runs (it is
    bounded: terminate, join with a timeout, kill); the previous handlers come back on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may set handlers; the caller stops its pool itself
        return
    signums = (signal.SIGINT, signal.SIGTERM)
    raised = False
    # A signal whose Interrupted a finalizer dropped (see unraisable), not yet delivered.
    pending: int | None = None

    def handler(signum: int, frame: object) -> None:
        nonlocal raised, pending
        if not raised:
            raised, pending = True, None
            raise Interrupted(signum)

    def redeliver() -> None:
        if pending is not None:  # None once delivered, or once the scope has ended
            signal.raise_signal(pending)

    previous_hook = sys.unraisablehook

    def unraisable(info: Any) -> None:
        # Raised inside a finalizer (a __del__ the collector ran: llvmlite's, while numba
        # loads its kernels), where Python reports the exception and drops it: the command
        # went on and ended with 0. Sent again a moment later (from a thread, so not inside
        # this finalizer), it lands in what the main thread runs then.
        nonlocal raised, pending
        exc = info.exc_value
        if isinstance(exc, Interrupted):
            raised, pending = False, exc.signum
            timer = threading.Timer(REDELIVER_S, redeliver)
            timer.daemon = True
            timer.start()
            return
        previous_hook(info)

    previous = {s: signal.signal(s, handler) for s in signums}
    sys.unraisablehook = unraisable
    try:
        yield
    finally:
        late, pending = pending, None
        sys.unraisablehook = previous_hook
        for s, h in previous.items():
            signal.signal(s, h)
    if late is not None:  # the body ended before the signal was sent again
        raise Interrupted(late)


def _exit_with_parent(parent_pid: int) -> None:
    # Reparenting means the driver is gone (even by SIGKILL, which no handler sees): a worker
    # left behind would otherwise wait on the task queue forever.
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os._exit(1)


def _worker_init(parent_pid: int) -> None:
    # A ^C at the terminal reaches the whole process group: the driver decides what it means
    # (it stops the pool); a worker raising KeyboardInterrupt mid-point would only muddle it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_with_parent, args=(parent_pid,), daemon=True).start()


def new_pool(workers: int) -> ProcessPoolExecutor:
    # Spawned, not forked: no inherited threads (numba, the telemetry sink) in the workers.
    return ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_worker_init,
        initargs=(os.getpid(),),
    )


def end_pool(pool: ProcessPoolExecutor, *, now: bool) -> None:
    """Shut ``pool`` down; ``now``: terminate its workers first instead of waiting for the
    points they run (an interrupted sweep). No worker process is left either way."""
    procs: list[multiprocessing.process.BaseProcess] = []
    if now:
        # ProcessPoolExecutor gets terminate_workers() in Python 3.14; before, its process
        # table is the only handle on the workers.
        procs = list((getattr(pool, "_processes", None) or {}).values())
        for proc in procs:
            proc.terminate()
    pool.shutdown(wait=True, cancel_futures=True)
    for proc in procs:
        proc.join(5.0)
        if proc.is_alive():
            proc.kill()
            proc.join(5.0)


def _import(modules: Sequence[str]) -> None:
    for name in modules:
        importlib.import_module(name)


def warm_pool(
    pool: ProcessPoolExecutor, workers: int, modules: Sequence[str] = WORKER_MODULES
) -> None:
    """Start ``workers`` processes of ``pool`` now, each importing ``modules`` (its first task),
    so that the caller's own imports overlap theirs. Nothing waits for them: a failed import
    fails again, with its traceback, in the first real task."""
    for _ in range(workers):
        # One submit each: the pool spawns a process per submit while none is idle.
        pool.submit(_import, tuple(modules))
