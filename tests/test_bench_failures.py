"""bench/bench_api.py notices a run that did not end as planned."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_run_that_ends_paused_or_exits_badly_is_a_failed_run() -> None:
    spec = importlib.util.spec_from_file_location("bench_api", ROOT / "bench" / "bench_api.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ok = {"state": "ENABLED", "exit_code": 0}
    assert mod.failures({"idle": ok, "API load": ok}) == []
    bad = mod.failures({"idle": ok, "API load": {"state": "PAUSED", "exit_code": 1}})
    assert bad == [
        "API load: the run ended PAUSED, not ENABLED",
        "API load: the server exited 1",
    ]
