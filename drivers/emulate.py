"""One emulator for the whole hardware: the motor board and the Vega over one plant.

:class:`HardwareEmulator` takes a simulated robot (anything with the simulator's ``link``
and ``tracker``: an :class:`~drivers.interfaces.ActuatorLink` and a
:class:`~drivers.interfaces.Tracker` whose positions are in the base-marker frame), steps
it on the wall clock with its ``RealtimeRunner``, and serves

* the board protocol on UDP (:class:`~drivers.board.BoardServer`), whose accepted
  setpoints drive the robot's link, and
* the NDI Combined API on TCP (:class:`~drivers.ndi.VegaEmulator`), which reports the
  robot's tracker frames,

so the board moves the same plant the tracker observes.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.board import BoardCore, BoardParams, BoardServer
from drivers.interfaces import ActuatorLink, Clock
from drivers.ndi import VegaEmulator, VegaEmulatorParams
from kinematics import ManipulatorParams

Array = NDArray[np.float64]

__all__ = ["HardwareEmulator", "LinkBackend", "board_params_for"]


class LinkBackend:
    """The board's motors are an :class:`ActuatorLink` (the simulator's), timed by ``clock``.

    Without ``mailbox``, each call goes to the link at once. With it, the board thread never
    touches the simulator: :meth:`command` leaves the newest setpoints in a mailbox and
    :meth:`positions` reads the encoders as of the last :meth:`sync`, which the plant's
    stepping thread calls around each step (so a setpoint reaches the motors at the next
    step, ≤ one stepping period later, as a board's own servo rate would). The simulator's
    lock is held for a whole step, and a step catching up after the emulator was held off
    ran up to 70 ms (measured over the emulators at 2 ms); the board's replies waited for
    it, and the host's link faults after 100 ms without telemetry.
    """

    def __init__(self, link: ActuatorLink, clock: Clock, mailbox: bool = False) -> None:
        self.link = link
        self.clock = clock
        self.mailbox = mailbox
        # Both rebound, never mutated: a reference read or written is atomic in Python. The
        # mailbox is (number, setpoints, time); the stepper applies a number it has not yet
        # applied, so nothing is lost between its read and the board's next write.
        self._pending: tuple[int, Array, float] = (0, self._no_setpoints(), 0.0)
        self._applied = 0
        self._positions: Array = np.asarray(link.read_state().positions, dtype=float).copy()

    @staticmethod
    def _no_setpoints() -> Array:
        return np.zeros(0)

    def command(self, setpoints: Array) -> None:
        sp = np.array(setpoints, dtype=float)
        if self.mailbox:
            self._pending = (self._pending[0] + 1, sp, self.clock.now_s())
            return
        self.link.send_setpoints(sp, self.clock.now_s())

    def positions(self) -> Array:
        if self.mailbox:
            return self._positions.copy()
        return np.asarray(self.link.read_state().positions, dtype=float)

    def sync(self) -> None:
        """From the plant's stepping thread: the newest setpoints to the motors, the
        encoders read back."""
        number, sp, t_s = self._pending
        if number != self._applied:
            self._applied = number
            self.link.send_setpoints(sp, t_s)
        self._positions = np.asarray(self.link.read_state().positions, dtype=float).copy()


def board_params_for(
    params: ManipulatorParams, watchdog_s: float, max_step_s: float = 0.1
) -> BoardParams:
    """Board limits from the manipulator: φ and d ranges, sliders within ± the segment's
    stroke limit (mm), max step = motor speed limit × ``max_step_s`` (s); the watchdog
    trips after ``watchdog_s`` (s) without a command."""
    s1, s2 = params.stroke_max_mm
    lo = np.array([params.phi_range_rad[0], params.d_range_mm[0], -s1, -s1, -s2, -s2])
    hi = np.array([params.phi_range_rad[1], params.d_range_mm[1], s1, s1, s2, s2])
    return BoardParams.for_manipulator(
        lo, hi, np.asarray(params.motor_speed_max), max_step_s, watchdog_s
    )


@dataclass(frozen=True)
class Endpoints:
    board: str
    vega: str


class HardwareEmulator:
    """See the module docstring. ``runner`` steps ``robot`` on the wall clock (it has
    ``start``, ``stop`` and a ``clock``)."""

    def __init__(
        self,
        robot: Any,
        runner: Any,
        board: BoardParams,
        host: str = "127.0.0.1",
        board_port: int = 0,
        vega_port: int = 8765,
        vega: VegaEmulatorParams | None = None,
    ) -> None:
        self.robot = robot
        self.runner = runner
        clock: Clock = runner.clock
        # A runner that calls back around its steps carries the board's mailbox.
        mailbox = hasattr(runner, "around_step")
        self.backend = LinkBackend(robot.link, clock, mailbox=mailbox)
        if mailbox:
            runner.around_step = self.backend.sync
        self.core = BoardCore(self.backend, board)
        self.board = BoardServer(self.core, host, board_port, time_s=clock.now_s)
        self.vega = VegaEmulator(robot.tracker, host, vega_port, vega)
        #: SCHED_FIFO priorities given to the serving threads at start (see _serve_first)
        self.priorities: dict[str, int] = {}

    @property
    def endpoints(self) -> Endpoints:
        bh, bp = self.board.address
        vh, vp = self.vega.address
        return Endpoints(f"udp://{bh}:{bp}", f"ndi://{vh}:{vp}")

    def start(self) -> HardwareEmulator:
        self.runner.start()
        self.board.start()
        self.vega.start()
        self.priorities = self._serve_first()
        return self

    def _serve_first(self) -> dict[str, int]:
        """In a SCHED_FIFO process, the board's thread two priorities above the plant's
        stepper and the Vega's one above (its connections' threads inherit it): a thread
        made runnable by a datagram then preempts the stepper and has the interpreter lock
        within a switch interval. At one FIFO priority it waited for the stepper to sleep:
        measured, a busy 50 ms step in another thread held a datagram 50.1 ms in the
        queue, 0.8 ms with the serving thread one priority above; over the emulators the
        board's queue wait reached 195 ms with no garbage collection, the host on time,
        and the host faulted on its 100 ms link timeout (docs/benchmarks.md, issue 15).
        The stepper still runs whenever they wait, which is nearly always. Returns the
        priorities set (empty in the normal class)."""
        if not hasattr(os, "sched_getscheduler") or os.sched_getscheduler(0) != os.SCHED_FIFO:
            return {}
        base = os.sched_getparam(0).sched_priority
        top = os.sched_get_priority_max(os.SCHED_FIFO)
        out: dict[str, int] = {}
        for name, thread, prio in (
            ("board", getattr(self.board, "_thread", None), base + 2),
            ("vega", next(iter(getattr(self.vega, "_threads", [])), None), base + 1),
        ):
            tid = thread.native_id if isinstance(thread, threading.Thread) else None
            if tid is None:
                continue
            with contextlib.suppress(OSError):
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(min(prio, top)))
                out[name] = min(prio, top)
        return out

    def check(self) -> None:
        """Raise if a serving thread or the plant died."""
        for name, part in (("plant", self.runner), ("board", self.board)):
            err = getattr(part, "error", None)
            if err is not None:
                raise RuntimeError(f"emulator {name} failed: {err!r}") from err

    def serve(self, duration_s: float = math.inf) -> None:
        """Run until ``duration_s`` passes (or for ever), checking the parts."""
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            self.check()
            time.sleep(min(0.1, max(0.0, t_end - time.monotonic())))

    def stats(self) -> dict[str, Any]:
        """What the emulator saw: datagrams served, the longest a datagram waited in the
        socket's queue before the board thread read it (the board's watchdog runs on the
        arrival times, so this is what an emulator stall would otherwise have added to the
        host's gaps), the board's state and fault, and how often the plant's stepper fell
        behind its period."""
        with self.board.lock:
            core = self.core
            return {
                "datagrams": self.board.datagrams,
                "kernel_timestamps": self.board.kernel_timestamps,
                "max_rx_delay_ms": round(self.board.max_rx_delay_s * 1e3, 3),
                "board_state": core.state.name,
                "board_fault": core.fault_detail,
                "plant_overruns": int(getattr(self.runner, "overruns", 0)),
                "thread_priorities": dict(self.priorities),
            }

    def stop(self) -> None:
        self.vega.stop()
        self.board.stop()
        self.runner.stop()
