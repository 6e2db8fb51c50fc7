"""The host link times the gaps between its POSITION commands as it sends them (what the
board's watchdog sees, bar the wire): the longest few, a HOLD ending the stretch."""

from __future__ import annotations

import pytest

from drivers.board.link import WORST_COMMAND_GAPS, LinkStats


def test_the_longest_gaps_between_position_commands_are_kept() -> None:
    st = LinkStats()
    t = 0.0
    for k in range(100):
        t += 0.030 if k == 50 else 0.002
        st.position_sent(t)
    assert st.positions == 100
    assert st.max_command_gap_s == pytest.approx(0.030)
    worst = st.worst_command_gaps
    assert len(worst) == WORST_COMMAND_GAPS
    assert worst[0][0] == pytest.approx(0.030) and worst[1][0] == pytest.approx(0.002)
    # A HOLD (the board's watchdog disarmed) ends the stretch: the pause is not a gap.
    st.stream_paused()
    st.position_sent(t + 5.0)
    st.position_sent(t + 5.004)
    assert st.max_command_gap_s == pytest.approx(0.030)
    assert st.worst_command_gaps[1][0] == pytest.approx(0.004)
    s = st.command_gaps()
    assert s["position_commands"] == 102 and s["max_gap_ms"] == pytest.approx(30.0)
