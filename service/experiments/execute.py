"""Running points: the per-point worker function, the executors, the sweep driver.

A point is evaluated by :func:`evaluate` wherever the executor puts it (a local process, a
Dask worker); it never raises: a crashing run comes back as a failed record with its error.
The driving process writes every record the moment it arrives (:class:`ResultStore`).

Executors: :class:`LocalExecutor` (a ``concurrent.futures`` process pool; a worker process
that dies is replaced, and the points it may have taken with it are rerun one by one so only
the culprit is marked failed; an interrupted sweep terminates its workers, and a worker
whose driver is gone exits by itself) and :class:`DaskExecutor` (``dask.distributed``; Dask itself
retries work lost with a worker and reports a task that keeps killing workers).
"""

from __future__ import annotations

import json
import socket
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, Protocol

from service import __version__
from service.config.scenario import Scenario
from service.experiments.spec import Point, Sweep, SweepError, Validator, default_validator
from service.experiments.store import PointRecord, ResultStore
from service.provenance import git_describe, provenance, utc_now, version_info
from service.workers import end_pool, new_pool

RunFn = Callable[[Scenario], dict[str, Any]]


def default_run(sc: Scenario) -> dict[str, Any]:
    """The built-in simulator run of ``contiq run``; its JSON summary."""
    from service.runner import run_scenario

    return run_scenario(sc).summary


def code_version() -> str:
    """The package version, ``+`` the ``git describe`` of the checkout when there is one."""
    git = git_describe()
    return f"{__version__}+{git}" if git else __version__


def flatten_metrics(summary: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A run summary as flat dotted names (``error_mm.true.mean``); lists become JSON text.
    Adds ``violations.total`` (the sum of every violation count) and ``faults.count``."""
    out: dict[str, Any] = {}
    for k, v in summary.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_metrics(v, name + "."))
        elif isinstance(v, (list, tuple)):
            out[name] = json.dumps(v, sort_keys=True, default=str)
            out[name + ".count"] = len(v)
        elif v is None or isinstance(v, (bool, int, float, str)):
            out[name] = v
        else:
            out[name] = float(v) if hasattr(v, "__float__") else str(v)
    if not prefix and isinstance(summary.get("violations"), dict):
        out["violations.total"] = int(sum(int(x) for x in summary["violations"].values()))
    return out


@dataclass(frozen=True)
class Task:
    """What a worker needs for one point (picklable: ``run``/``validate`` are module-level
    functions, sent by reference)."""

    point: Point
    source: str
    run: RunFn
    validate: Validator


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def point_provenance(task: Task, sc: Scenario | None, started_utc: str) -> dict[str, Any]:
    """The row's provenance (service.provenance); ``sc`` None: the point did not validate
    here (no scenario hash), or validation is retried for a worker that died."""
    if sc is None:
        try:
            sc = task.validate(task.point.data, f"point {task.point.index}")
        except Exception:
            return {
                "seed": task.point.seed,
                "version": version_info(),
                "scenario_sha256": None,
                "started_utc": started_utc,
            }
    return provenance(sc, started_utc)


def failed_record(
    task: Task,
    error: str,
    wall_s: float = 0.0,
    sc: Scenario | None = None,
    started_utc: str | None = None,
) -> PointRecord:
    p = task.point
    started = started_utc if started_utc is not None else utc_now()
    return PointRecord(
        p.id,
        p.index,
        task.source,
        "failed",
        p.values,
        p.seed,
        {},
        error,
        code_version(),
        wall_s,
        _now(),
        p.data,
        point_provenance(task, sc, started),
    )


def evaluate(task: Task) -> PointRecord:
    """Validate and run one point; an exception becomes a failed record naming it."""
    p = task.point
    started_utc = utc_now()
    t0 = time.perf_counter()
    sc: Scenario | None = None
    try:
        sc = task.validate(p.data, f"point {p.index}")
        # The run's own provenance (contiq run's summary has one) is the row's column, not
        # a metric; the row's is made here, the same way, for any run function.
        summary = {k: v for k, v in task.run(sc).items() if k != "provenance"}
        metrics = flatten_metrics(summary)
    except Exception as exc:
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" (at {tb[-1].filename}:{tb[-1].lineno})" if tb else ""
        error = f"{type(exc).__name__}: {exc}{where}"
        return failed_record(task, error, time.perf_counter() - t0, sc, started_utc)
    return PointRecord(
        p.id,
        p.index,
        task.source,
        "ok",
        p.values,
        p.seed,
        metrics,
        None,
        code_version(),
        time.perf_counter() - t0,
        _now(),
        p.data,
        point_provenance(task, sc, started_utc),
    )


class Executor(Protocol):
    """Runs tasks and yields their records as they finish, in any order."""

    def run(self, tasks: Sequence[Task]) -> Iterator[PointRecord]: ...

    def close(self) -> None: ...


class LocalExecutor:
    """A pool of ``workers`` processes on this machine (spawned: no inherited threads).

    A worker that dies mid-point fails only that point (see :meth:`run`); an exception in the
    consumer (:class:`Interrupted`, ^C) terminates the workers; a worker whose driver died
    exits by itself.
    """

    def __init__(self, workers: int = 1, pool: ProcessPoolExecutor | None = None) -> None:
        """``pool``: one already started (``service.workers.new_pool`` and ``warm_pool``,
        for a command that starts its workers before its own imports); it is used first,
        and ended by :meth:`close` as a pool of its own would be."""
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = pool

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = new_pool(self.workers)
        return self._pool

    def _discard_pool(self, *, now: bool = False) -> None:
        if self._pool is not None:
            pool, self._pool = self._pool, None
            end_pool(pool, now=now)

    def run(self, tasks: Sequence[Task]) -> Iterator[PointRecord]:
        # At most `workers` points in flight: when a worker process dies (a segfault,
        # os._exit, the OOM killer) every point in flight fails with the pool, and those few
        # are rerun alone so that only the culprit is recorded as failed.
        queue = list(tasks)[::-1]
        inflight: dict[Future[PointRecord], Task] = {}
        try:
            while queue or inflight:
                pool = self._get_pool()
                while queue and len(inflight) < self.workers:
                    t = queue.pop()
                    inflight[pool.submit(evaluate, t)] = t
                done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                suspects: list[Task] = []
                for fut in done:
                    task = inflight.pop(fut)
                    try:
                        yield fut.result()
                    except BrokenProcessPool:
                        suspects.append(task)
                if suspects:
                    suspects.extend(inflight.values())
                    inflight.clear()
                    self._discard_pool()
                    for task in suspects:
                        yield self._run_alone(task)
        except BaseException:
            # Interrupted (a signal) or ^C here, or the consumer gone (GeneratorExit: it
            # raised, e.g. the signal landed while it stored a record): nothing will collect
            # the points in flight, so end them now rather than wait for them.
            if inflight:
                self._discard_pool(now=True)
            raise

    @staticmethod
    def _run_alone(task: Task) -> PointRecord:
        lone = new_pool(1)
        finished = False
        try:
            rec = lone.submit(evaluate, task).result()
            finished = True
            return rec
        except BrokenProcessPool:
            finished = True
            return failed_record(task, "worker process died while running this point")
        finally:
            end_pool(lone, now=not finished)

    def close(self) -> None:
        self._discard_pool()

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DaskExecutor:
    """The same tasks on a Dask cluster: ``address`` of its scheduler (tcp://HOST:PORT), an
    existing ``client``, or ``local_workers``: a ``dask.distributed.LocalCluster`` of that many
    worker processes (one thread each: a run is CPU-bound Python, threads would share the GIL),
    started here and shut down by ``close``. The workers need contiq installed (they import
    the run function)."""

    def __init__(
        self, address: str | None = None, client: Any = None, local_workers: int | None = None
    ) -> None:
        from dask.distributed import Client, LocalCluster

        if sum(x is not None for x in (address or None, client, local_workers)) != 1:
            raise ValueError(
                "the dask executor needs one of a scheduler address (tcp://HOST:PORT), "
                "a client or a number of local workers"
            )
        self._own = client is None
        self.cluster: Any = None
        if local_workers is not None:
            if local_workers < 1:
                raise ValueError(f"--workers must be >= 1, got {local_workers}")
            self.cluster = LocalCluster(
                n_workers=local_workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
            )
            self.client = Client(self.cluster)
        else:
            self.client = client if client is not None else Client(address)

    def run(self, tasks: Sequence[Task]) -> Iterator[PointRecord]:
        from dask.distributed import as_completed as dask_as_completed

        futures = {}
        for t in tasks:
            fut = self.client.submit(evaluate, t, pure=False)
            futures[fut.key] = (fut, t)
        try:
            for fut in dask_as_completed([f for f, _ in futures.values()]):
                task = futures[fut.key][1]
                try:
                    yield fut.result()
                except Exception as exc:  # e.g. KilledWorker: the point kept killing workers
                    yield failed_record(task, f"dask: {type(exc).__name__}: {exc}")
        except BaseException:
            self.client.cancel([f for f, _ in futures.values()])
            raise

    def close(self) -> None:
        if self._own:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_executor(
    kind: str,
    workers: int = 1,
    scheduler: str | None = None,
    dask: str | None = None,
    pool: ProcessPoolExecutor | None = None,
) -> Executor:
    """``dask``: ``"local"`` (a LocalCluster of ``workers`` processes) or a scheduler address,
    instead of ``kind="dask"`` with ``scheduler``. ``pool``: a started local pool for the
    local executor (see :class:`LocalExecutor`); refused with Dask."""
    if pool is not None and (kind != "local" or dask is not None):
        raise ValueError("a started process pool is for the local executor only")
    if dask is not None:
        if kind != "local" or scheduler:
            raise ValueError("--dask replaces --executor dask --scheduler: give one of them")
        if dask == "local":
            return DaskExecutor(local_workers=workers)
        if "://" not in dask:
            raise ValueError(
                f"--dask takes 'local' or a scheduler address tcp://HOST:PORT, got {dask!r}"
            )
        return DaskExecutor(dask)
    if kind == "local":
        return LocalExecutor(workers, pool)
    if kind == "dask":
        return DaskExecutor(scheduler)
    raise ValueError(f"executor must be 'local' or 'dask', got {kind!r}")


class Progress:
    """Points done, failures, elapsed time and ETA on one line (redrawn on a terminal,
    printed at most every ``every_s`` seconds otherwise)."""

    def __init__(
        self, total: int, done_before: int = 0, stream: IO[str] | None = None, every_s: float = 5.0
    ) -> None:
        self.total = total
        self.done = done_before
        self.before = done_before
        self.failed = 0
        self.stream = stream
        self.every_s = every_s
        self.t0 = time.monotonic()
        self._last = -1e9
        self._tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    @staticmethod
    def _hms(s: float) -> str:
        s = round(s)
        return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"

    def line(self) -> str:
        elapsed = time.monotonic() - self.t0
        ran = self.done - self.before
        left = self.total - self.done
        eta = self._hms(elapsed / ran * left) if ran else "?"
        width = 24
        fill = int(width * self.done / self.total) if self.total else width
        bar = "#" * fill + "." * (width - fill)
        return (
            f"[{bar}] {self.done}/{self.total} points, {self.failed} failed, "
            f"{self._hms(elapsed)} elapsed, ETA {eta}"
        )

    def update(self, rec: PointRecord) -> None:
        self.advance(rec.ok)

    def advance(self, ok: bool) -> None:
        self.done += 1
        self.failed += 0 if ok else 1
        if self.stream is None:
            return
        now = time.monotonic()
        final = self.done >= self.total
        if self._tty:
            self.stream.write("\r" + self.line() + ("\n" if final else ""))
            self.stream.flush()
        elif final or now - self._last >= self.every_s:
            self._last = now
            self.stream.write(self.line() + "\n")
            self.stream.flush()


@dataclass(frozen=True)
class SweepOutcome:
    out_dir: Path
    total: int
    skipped: int
    ran: int
    failed: int


def sweep_meta(sweep: Sweep, kind: str) -> dict[str, Any]:
    return {
        **sweep.meta(),
        "kind": kind,
        "code_version": code_version(),
        "host": socket.gethostname(),
        "python": sys.version.split()[0],
        "started_at": _now(),
    }


def open_results(out_dir: Path, sweep: Sweep, kind: str, resume: bool) -> ResultStore:
    """The results store of ``out_dir``: refuses to mix sweeps or to overwrite without
    ``resume``."""
    store = ResultStore(out_dir)
    meta = store.meta()
    n = len(store.statuses())
    if n and not resume:
        store.close()
        raise SweepError(
            f"{out_dir} already holds {n} points: pass --resume to continue, or another --out"
        )
    if meta.get("name") not in (None, sweep.name) or meta.get("kind") not in (None, kind):
        store.close()
        raise SweepError(
            f"{out_dir} holds the {meta.get('kind')} {meta.get('name')!r}, "
            f"not the {kind} {sweep.name!r}"
        )
    for k, v in sweep_meta(sweep, kind).items():
        store.set_meta(k, v)
    return store


def run_sweep(
    sweep: Sweep,
    out_dir: str | Path,
    *,
    executor: Executor | None = None,
    workers: int = 1,
    resume: bool = False,
    retry_failed: bool = False,
    run: RunFn = default_run,
    validate: Validator = default_validator,
    progress: IO[str] | None = None,
) -> SweepOutcome:
    """Run every point of ``sweep`` not yet in ``out_dir`` (all of them unless ``resume``),
    writing each as it finishes. ``retry_failed`` reruns points stored as failed."""
    out = Path(out_dir)
    store = open_results(out, sweep, "sweep", resume)
    try:
        have = store.statuses()
        keep = {"ok"} if retry_failed else {"ok", "failed"}
        todo = [p for p in sweep.points if have.get(p.id) not in keep]
        skipped = len(sweep.points) - len(todo)
        bar = Progress(len(sweep.points), skipped, progress)
        ex = executor if executor is not None else LocalExecutor(workers)
        failed = 0
        try:
            for rec in ex.run([Task(p, "sweep", run, validate) for p in todo]):
                store.write(rec)
                failed += 0 if rec.ok else 1
                bar.update(rec)
        finally:
            if executor is None:
                ex.close()
    finally:
        store.close()
    return SweepOutcome(out, len(sweep.points), skipped, len(todo), failed)


def run_points(
    executor: Executor, points: Iterable[Point], source: str, run: RunFn, validate: Validator
) -> Iterator[PointRecord]:
    """Evaluate ``points`` on ``executor`` (used by the search)."""
    return executor.run([Task(p, source, run, validate) for p in points])
