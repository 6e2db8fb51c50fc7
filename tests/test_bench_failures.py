"""bench/bench_api.py notices a run that did not end as planned."""

from __future__ import annotations

from bench_modules import load_bench


def test_a_run_that_ends_paused_or_exits_badly_is_a_failed_run() -> None:
    mod = load_bench("bench_api")
    ok = {"state": "ENABLED", "exit_code": 0}
    assert mod.failures({"idle": ok, "API load": ok}) == []
    bad = mod.failures({"idle": ok, "API load": {"state": "PAUSED", "exit_code": 1}})
    assert bad == [
        "API load: the run ended PAUSED, not ENABLED",
        "API load: the server exited 1",
    ]
