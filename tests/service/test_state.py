"""The operating-state machine."""

import pytest

from service.control.state import OperatingState, StateMachine


def test_enable_pause_resume_disable() -> None:
    sm = StateMachine()
    assert sm.state is OperatingState.DISABLED and not sm.motion_allowed
    assert not sm.command("enable", 0.0).refused
    assert sm.motion_allowed
    assert not sm.command("pause", 1.0).refused
    assert sm.state is OperatingState.PAUSED and not sm.motion_allowed
    assert not sm.command("resume", 2.0).refused
    assert sm.motion_allowed
    assert not sm.command("disable", 3.0).refused
    assert sm.state is OperatingState.DISABLED


@pytest.mark.parametrize(
    "state,cmd",
    [
        (OperatingState.DISABLED, "pause"),
        (OperatingState.DISABLED, "resume"),
        (OperatingState.DISABLED, "home"),
        (OperatingState.ENABLED, "enable"),
        (OperatingState.ENABLED, "resume"),
        (OperatingState.PAUSED, "pause"),
        (OperatingState.FAULT, "enable"),
        (OperatingState.FAULT, "resume"),
        (OperatingState.FAULT, "unhome"),
    ],
)
def test_disallowed_transitions_are_refused_with_reason(state: OperatingState, cmd: str) -> None:
    sm = StateMachine(state=state)
    ev = sm.command(cmd, 0.0)
    assert ev.refused and "not allowed" in ev.reason
    assert sm.state is state


def test_unknown_command_is_refused() -> None:
    sm = StateMachine()
    ev = sm.command("jump", 0.0)
    assert ev.refused and "unknown command" in ev.reason


def test_fault_latches_until_disable() -> None:
    sm = StateMachine()
    sm.command("enable", 0.0)
    sm.fault("tracking error", 1.0)
    sm.fault("second reason", 1.1)
    assert sm.state is OperatingState.FAULT and sm.fault_reason == "tracking error"
    assert sm.command("enable", 2.0).refused
    sm.command("disable", 3.0)
    assert sm.fault_reason is None
    assert not sm.command("enable", 4.0).refused


def test_transitional_action_times_out_into_fault() -> None:
    sm = StateMachine()
    sm.command("enable", 0.0)
    sm.begin_busy("homing", 0.0, timeout_s=2.0)
    assert sm.tick(1.0) is None and sm.busy
    ev = sm.tick(2.5)
    assert ev is not None and sm.state is OperatingState.FAULT and "homing" in ev.reason
    assert not sm.busy


def test_busy_finishes_and_sets_homed() -> None:
    sm = StateMachine()
    sm.command("enable", 0.0)
    sm.begin_busy("homing", 0.0, timeout_s=2.0)
    sm.end_busy(1.0, homed=True)
    assert sm.homed and not sm.busy and sm.tick(5.0) is None


def test_unhome_clears_homed_and_keeps_the_state() -> None:
    sm = StateMachine(state=OperatingState.ENABLED)
    sm.begin_busy("home", 0.0, 5.0)
    sm.end_busy(1.0, homed=True)
    assert sm.homed
    ev = sm.command("unhome", 2.0)
    assert not ev.refused and not sm.homed and sm.state is OperatingState.ENABLED
