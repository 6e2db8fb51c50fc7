"""stop_on_signals: a SIGINT/SIGTERM whose Interrupted lands inside a finalizer (where Python
drops exceptions: a CI sweep ended with 0 after ^C that way, inside llvmlite's __del__ while
numba loaded its kernels) is delivered again, or raised when the scope ends."""

from __future__ import annotations

import os
import signal
import time

import pytest

from service.workers import Interrupted, stop_on_signals


class _SignalInFinalizer:
    """Sends ``signum`` to this process from its __del__ and keeps running there, so the
    handler's Interrupted is raised inside the finalizer."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        self.finished = False

    def __del__(self) -> None:
        os.kill(os.getpid(), self.signum)
        for _ in range(200_000):
            pass
        self.finished = True


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interruption_a_finalizer_dropped_is_delivered_again(
    signum: int, capsys: pytest.CaptureFixture[str]
) -> None:
    probe = {"finished": True}
    t_end = 0.0
    with pytest.raises(Interrupted) as exc, stop_on_signals():
        obj = _SignalInFinalizer(signum)
        state = obj.__dict__
        del obj  # __del__ runs now: the Interrupted is raised in it, and dropped
        probe["finished"] = state["finished"]
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            time.sleep(0.001)  # where the signal, sent again, lands
    assert not probe["finished"]  # the handler did raise inside the finalizer
    assert exc.value.signum == signum
    assert time.monotonic() < t_end  # delivered during the wait, not at its end
    assert "Exception ignored" not in capsys.readouterr().err


def test_an_interruption_dropped_just_before_the_scope_ends_is_raised_at_its_end() -> None:
    with pytest.raises(Interrupted) as exc, stop_on_signals():
        obj = _SignalInFinalizer(signal.SIGINT)
        del obj  # dropped; the scope ends before the signal is sent again
    assert exc.value.signum == signal.SIGINT
    time.sleep(0.05)  # the late resend finds the scope gone and sends nothing
