"""The operating-state machine (CRTK / dVRK naming).

States: DISABLED (no motion, link may be idle), ENABLED (motion allowed), PAUSED (holding,
resumable), FAULT (motion stopped until an explicit ``disable`` then ``enable``). Two flags:
``busy`` (a transitional or long action is in progress: homing, a move) and ``homed``.

Every command has an explicit set of states it is allowed from; anything else is refused
with the reason, never silently ignored. Transitional actions (homing, enabling on real
hardware) carry a deadline: ``tick(now)`` turns an overdue one into a FAULT.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field


class OperatingState(enum.StrEnum):
    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


class StateCommand(enum.StrEnum):
    ENABLE = "enable"
    DISABLE = "disable"
    PAUSE = "pause"
    RESUME = "resume"
    HOME = "home"
    UNHOME = "unhome"


_ALLOWED: dict[StateCommand, frozenset[OperatingState]] = {
    StateCommand.ENABLE: frozenset({OperatingState.DISABLED}),
    StateCommand.DISABLE: frozenset(OperatingState),
    StateCommand.PAUSE: frozenset({OperatingState.ENABLED}),
    StateCommand.RESUME: frozenset({OperatingState.PAUSED}),
    StateCommand.HOME: frozenset({OperatingState.ENABLED}),
    StateCommand.UNHOME: frozenset(
        {OperatingState.DISABLED, OperatingState.ENABLED, OperatingState.PAUSED}
    ),
}

_TARGET: dict[StateCommand, OperatingState] = {
    StateCommand.ENABLE: OperatingState.ENABLED,
    StateCommand.DISABLE: OperatingState.DISABLED,
    StateCommand.PAUSE: OperatingState.PAUSED,
    StateCommand.RESUME: OperatingState.ENABLED,
    StateCommand.HOME: OperatingState.ENABLED,
}
# unhome (CRTK) clears the homed flag and leaves the state as it is.


@dataclass(frozen=True)
class StateEvent:
    """One change of state (or a refused command), for logs and the run summary."""

    t_s: float
    state: OperatingState
    reason: str
    refused: bool = False


@dataclass
class StateMachine:
    """The operating state, its flags and its history. Single-threaded: the servo loop owns
    it; other threads queue commands to the loop."""

    state: OperatingState = OperatingState.DISABLED
    busy: bool = False
    homed: bool = False
    fault_reason: str | None = None
    history: list[StateEvent] = field(default_factory=list)
    _busy_deadline_s: float | None = None
    _busy_left_s: float | None = None
    _busy_what: str = ""

    @property
    def motion_allowed(self) -> bool:
        """Motion is commanded only while ENABLED."""
        return self.state is OperatingState.ENABLED

    def command(self, cmd: StateCommand | str, t_s: float) -> StateEvent:
        """Apply a state command; returns the event (``refused=True`` with the reason if not
        allowed from the current state)."""
        try:
            c = StateCommand(cmd)
        except ValueError:
            names = ", ".join(m.value for m in StateCommand)
            ev = StateEvent(t_s, self.state, f"unknown command {cmd!r} (one of {names})", True)
            self.history.append(ev)
            return ev
        if self.state not in _ALLOWED[c]:
            ev = StateEvent(
                t_s, self.state, f"{c.value} is not allowed in {self.state.value}", True
            )
            self.history.append(ev)
            return ev
        if c is StateCommand.UNHOME:
            self.homed = False
        else:
            self.state = _TARGET[c]
        if c is StateCommand.DISABLE:
            self.busy = False
            self._busy_deadline_s = None
            self.fault_reason = None
        ev = StateEvent(t_s, self.state, c.value)
        self.history.append(ev)
        return ev

    def fault(self, reason: str, t_s: float) -> StateEvent:
        """Enter FAULT (from any state) with a reason; the first reason is kept."""
        if self.state is not OperatingState.FAULT:
            self.fault_reason = reason
        self.state = OperatingState.FAULT
        self.busy = False
        self._busy_deadline_s = None
        ev = StateEvent(t_s, self.state, reason)
        self.history.append(ev)
        return ev

    def pause(self, reason: str, t_s: float) -> StateEvent | None:
        """Pause from ENABLED for a recoverable reason (e.g. tracker lost for a while)."""
        if self.state is not OperatingState.ENABLED:
            return None
        self.state = OperatingState.PAUSED
        ev = StateEvent(t_s, self.state, reason)
        self.history.append(ev)
        return ev

    def begin_busy(self, what: str, t_s: float, timeout_s: float) -> None:
        """Start a transitional action that must finish before ``t_s + timeout_s``."""
        if timeout_s <= 0.0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        self.busy = True
        self._busy_what = what
        self._busy_deadline_s = t_s + timeout_s

    def end_busy(self, t_s: float, *, homed: bool | None = None) -> None:
        self.busy = False
        self._busy_deadline_s = None
        self._busy_left_s = None
        if homed is not None:
            self.homed = homed

    def suspend_busy(self, t_s: float) -> None:
        """Stop the clock of the transitional action (a paused move): its deadline does not
        run while suspended; :meth:`resume_busy` restarts it with the time that was left."""
        if self._busy_deadline_s is not None:
            self._busy_left_s = max(self._busy_deadline_s - t_s, 0.0)
            self._busy_deadline_s = None

    def resume_busy(self, t_s: float) -> None:
        if self.busy and self._busy_deadline_s is None and self._busy_left_s is not None:
            self._busy_deadline_s = t_s + self._busy_left_s
        self._busy_left_s = None

    def tick(self, t_s: float) -> StateEvent | None:
        """Enforce the deadline of a transitional action: overdue → FAULT."""
        if self._busy_deadline_s is not None and t_s > self._busy_deadline_s:
            return self.fault(f"{self._busy_what} did not finish in time", t_s)
        return None
