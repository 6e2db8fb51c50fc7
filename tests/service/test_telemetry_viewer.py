"""The Rerun viewer that ``--spawn`` and ``contiq watch`` start: found without PATH, and
listening on loopback only."""

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

import kinematics
from service import telemetry as tm


def test_the_viewer_is_found_without_an_activated_environment(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    # A PATH without the environment's bin folder, as when .venv/bin/contiq runs unactivated.
    monkeypatch.setenv("PATH", str(tmp_path))
    assert shutil.which("rerun") is None
    exe = tm.viewer_executable()
    assert exe is not None and os.access(exe, os.X_OK)
    assert Path(exe).resolve().is_relative_to(Path(sys.prefix).resolve())  # this install's
    # The installed viewer knows the flag spawn_viewer gives it.
    help_text = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert "--bind <BIND>" in help_text.stdout


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _fake_spawn(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    calls: list[dict[str, Any]] = []
    import rerun_bindings

    monkeypatch.setattr(rerun_bindings, "spawn", lambda **kw: calls.append(kw))
    return calls


def test_spawn_binds_loopback_and_names_the_executable(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _fake_spawn(monkeypatch)
    tm.spawn_viewer(9999)
    assert len(calls) == 1
    kw = calls[0]
    assert kw["port"] == 9999
    assert kw["executable_path"] == tm.viewer_executable() is not None
    args = kw["extra_args"]
    assert args[args.index("--bind") + 1] == "127.0.0.1"


def test_run_spawn_and_watch_start_the_viewer_that_way(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import rerun as rr

    from service.api import watch as watch_mod

    ports: list[int] = []
    # A stand-in viewer: rerun's gRPC proxy (what a viewer runs) on loopback, no window.
    stand_in = rr.RecordingStream("stand-in-viewer")
    port = _free_port()

    def fake_spawn_viewer(p: int) -> None:
        ports.append(p)
        if p == port and ports.count(p) == 1:  # like spawn_viewer: one viewer per port
            stand_in.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=port))

    monkeypatch.setattr(tm, "spawn_viewer", fake_spawn_viewer)
    connected: list[str] = []
    real_sink = rr.GrpcSink

    def grpc_sink(url: str, **kw: Any) -> Any:
        connected.append(url)
        return real_sink(url, **kw)

    monkeypatch.setattr(rr, "GrpcSink", grpc_sink)
    # contiq run --spawn: the telemetry sink.
    params = tm.TelemetryParams(rrd_path=str(tmp_path / "r.rrd"), spawn=True, spawn_port=port)
    with tm.RerunTelemetry(params, kinematics.ManipulatorParams()):
        pass
    # contiq watch: a service that sends nothing; its viewer is the same stand-in.
    monkeypatch.setattr(watch_mod, "VIEWER_PORT", port)

    class NoFrames:
        def __init__(self, url: str) -> None: ...
        def __enter__(self) -> "NoFrames":
            return self

        def __exit__(self, *exc: object) -> None: ...
        def telemetry(self, rate_hz: float, shape: bool) -> list[Any]:
            return []

    monkeypatch.setattr(watch_mod, "Client", NoFrames)
    assert watch_mod.watch("http://127.0.0.1:1") == 0
    stand_in.disconnect()
    assert ports == [port, port]
    assert connected == [f"rerun+http://127.0.0.1:{port}/proxy"] * 2
