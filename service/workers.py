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
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager

#: What a point needs in a worker (``execute.evaluate`` and ``runner.run_scenario``).
WORKER_MODULES = ("service.experiments.execute", "service.runner")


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

    def handler(signum: int, frame: object) -> None:
        nonlocal raised
        if not raised:
            raised = True
            raise Interrupted(signum)

    previous = {s: signal.signal(s, handler) for s in signums}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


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
