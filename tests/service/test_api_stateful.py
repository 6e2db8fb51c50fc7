"""A stateful property test over the API (Hypothesis RuleBasedStateMachine): random sequences
of enable, disable, pause, resume, move_cp, cancel, servo streams, tuning and disconnects,
against the real application and engine in this process (the simulator on the wall
clock), with the invariants checked after every step:

- never a 5xx;
- never motion outside ENABLED (the commanded velocity is zero in every other state);
- never a limit above its ceiling (the configured limits);
- every state change is reported as an event, and the newest says the current state;
- the loop is alive.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from service.api.engine import Engine
from service.api.server import create_app
from service.config.load import scenario_from_dict
from service.config.serve import ServeSettings

TOKEN = "stateful-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

pytestmark = pytest.mark.wallclock


class ApiMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        sc = scenario_from_dict(
            {
                "controller": {"period_ms": 5.0},
                "safety": {"overrun_window": 50, "overrun_fault_count": 50},
                "compensation": {"identify": False},
            }
        )
        settings_ = ServeSettings(move_timeout_margin_s=2.0, servo_stale_s=0.2)
        self.engine = Engine(sc, settings_)
        self.http = TestClient(create_app(self.engine, TOKEN))
        self.http.__enter__()  # the lifespan starts the loop
        self.ws: Any = None
        self.ceilings = self.engine.ceilings

    def teardown(self) -> None:
        if self.ws is not None:
            self.ws.__exit__(None, None, None)
        self.http.__exit__(None, None, None)

    def _call(self, method: str, path: str, body: Any = None) -> Any:
        r = self.http.request(method, path, json=body, headers=AUTH)
        assert r.status_code < 500 or (r.status_code in (503, 504) and False), (path, r.text)
        return r

    @rule(cmd=st.sampled_from(["enable", "disable", "pause", "resume"]))
    def state_command(self, cmd: str) -> None:
        self._call("POST", "/v1/state_command", {"command": cmd})

    @rule(
        dx=st.floats(-6.0, 6.0),
        dz=st.floats(-6.0, 6.0),
        v=st.floats(1.0, 30.0),
    )
    def move(self, dx: float, dz: float, v: float) -> None:
        p = self._call("GET", "/v1/setpoint_cp").json()["position_mm"]
        target = [p[0] + dx, p[1], p[2] + dz]
        self._call(
            "POST",
            "/v1/move_cp",
            {"kind": "point", "target_mm": target, "limits": {"v_max_mm_s": v}},
        )

    @rule()
    def cancel(self) -> None:
        self._call("POST", "/v1/move_cp/cancel")

    @rule(
        theta=st.lists(st.floats(10.0, 179.0), min_size=2, max_size=2),
        track=st.floats(1.0, 1000.0),
    )
    def tune_limits(self, theta: list[float], track: float) -> None:
        self._call("PUT", "/v1/constraints", {"theta_max_deg": theta})
        self._call("PUT", "/v1/constraints", {"max_tracking_error_mm": track})

    @rule(gain=st.floats(1.0, 60.0))
    def tune_gain(self, gain: float) -> None:
        self._call("PUT", "/v1/gains", {"gain_1_s": gain})

    @rule(takeover=st.booleans(), dz=st.floats(-2.0, 2.0), n=st.integers(1, 5))
    def servo(self, takeover: bool, dz: float, n: int) -> None:
        if self.ws is not None:
            self.disconnect()
        path = "/v1/servo_cp?takeover=true" if takeover else "/v1/servo_cp"
        ws = self.http.websocket_connect(path, headers=AUTH)
        ws.__enter__()
        hello = ws.receive_json()
        if "error" in hello:
            ws.__exit__(None, None, None)
            return
        self.ws = ws
        p = self._call("GET", "/v1/setpoint_cp").json()["position_mm"]
        for i in range(n):
            ws.send_json({"position_mm": [p[0], p[1], p[2] + dz * (i + 1) / n]})
            time.sleep(0.01)

    @rule()
    def disconnect(self) -> None:
        if self.ws is not None:
            self.ws.__exit__(None, None, None)
            self.ws = None

    @rule(wait_s=st.floats(0.0, 0.3))
    def let_it_run(self, wait_s: float) -> None:
        time.sleep(wait_s)

    @invariant()
    def loop_alive(self) -> None:
        assert self._call("GET", "/v1/health").json()["loop_alive"]

    @invariant()
    def no_motion_outside_enabled(self) -> None:
        snap = self.engine.snapshot
        rec = snap.record
        if rec.state.value != "ENABLED":
            assert np.all(rec.chi_dot == 0.0), (rec.state, rec.chi_dot)

    @invariant()
    def limits_within_ceilings(self) -> None:
        c = self._call("GET", "/v1/constraints").json()
        top = self.ceilings
        for name in ("theta_max_deg", "stroke_max_mm", "motor_speed_max"):
            assert all(v <= t + 1e-9 for v, t in zip(c[name], getattr(top, name), strict=True))
        assert c["max_tracking_error_mm"] <= top.max_tracking_error_mm + 1e-9

    @invariant()
    def state_changes_are_reported(self) -> None:
        # The loop publishes the events of a cycle with its snapshot: give it a few cycles.
        deadline = time.monotonic() + 1.0
        while True:
            state = self._call("GET", "/v1/operating_state").json()["state"]
            evs = [
                e for e in self._call("GET", "/v1/events?since=0").json() if e["kind"] == "state"
            ]
            newest = evs[-1]["state"] if evs else "DISABLED"
            if newest == state or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        assert newest == state, (newest, state)


ApiMachine.TestCase.settings = settings(
    max_examples=6,
    stateful_step_count=12,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
TestApiStateMachine = ApiMachine.TestCase


def test_the_machine_checks_something() -> None:
    """The invariants are not vacuous: a ceiling check that sees a loosened limit fails."""
    m = ApiMachine()
    try:
        m.ceilings = m.ceilings.model_copy(update={"theta_max_deg": [math.nan, math.nan]})
        with pytest.raises(AssertionError):
            m.limits_within_ceilings()
    finally:
        m.teardown()
