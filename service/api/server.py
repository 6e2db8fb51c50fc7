"""The HTTP + WebSocket API (FastAPI on uvicorn) and ``contiq serve``.

Routes under ``/v1/`` use CRTK names (docs/api.md). A pure-ASGI guard in front of the
application checks the bearer token from the request headers, then enforces the body-size
limit, before any route (or the JSON parser) sees the body.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import math
import os
import signal
import socket
import sys
import threading
from collections.abc import AsyncIterator, Awaitable, Callable, Generator, MutableMapping
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import swagger_ui_bundle
import uvicorn
from fastapi import FastAPI, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import ValidationError

import kinematics
from drivers.interfaces import LinkError
from service.api.engine import CommandError, Engine
from service.api.loop_process import LoopProcessError, ProcessEngine, ServiceEngine
from service.api.models import (
    CartesianPosition,
    ConstraintsState,
    ConstraintsUpdate,
    ErrorResponse,
    FixturesState,
    FixturesUpdate,
    Gains,
    GainsUpdate,
    JointState,
    MeasuredCp,
    MotionInfo,
    MoveCpRequest,
    OperatingStateResponse,
    ServoTarget,
    StateCommandRequest,
    StateCommandResponse,
    Stats,
    TuningEvent,
)
from service.config import build
from service.config.scenario import Scenario, ScenarioError
from service.config.serve import ServeSettings, resolve_token
from service.control.loop import TelemetrySink, status_code

log = logging.getLogger("contiq.api")

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: Paths anyone on the host may read: the API description and a liveness probe.
OPEN_PATHS = frozenset({"/openapi.json", "/docs", "/docs/oauth2-redirect", "/v1/health"})
#: Where the API page's own JavaScript and CSS are served from (swagger-ui-bundle, installed
#: with the package): the page works on a lab network with no route to the internet.
DOCS_ASSETS = "/docs-assets"
#: WebSocket paths that only read.
READ_ONLY_WS = frozenset({"/v1/telemetry"})
COMMAND_TIMEOUT_S = 2.0
#: Custom WebSocket close codes: refused (409-like) and invalid (422-like).
WS_REFUSED = 4409
WS_INVALID = 4422
ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorResponse, "description": "no bearer token"},
    403: {"model": ErrorResponse, "description": "wrong bearer token"},
    409: {"model": ErrorResponse, "description": "not allowed in the current state"},
    413: {"model": ErrorResponse, "description": "request body too large"},
    422: {"model": ErrorResponse, "description": "invalid or unsafe request (the reason)"},
    503: {"model": ErrorResponse, "description": "the servo loop is not running"},
    504: {"model": ErrorResponse, "description": "the servo loop did not answer in time"},
}


class Guard:
    """Authentication and request-size limits, ahead of routing and body parsing.

    Motion and configuration calls (every non-GET request, the servo_cp WebSocket) need
    ``Authorization: Bearer <token>``; reads need it too unless ``read_open``. Missing or
    malformed → 401, wrong → 403 (compared in constant time). Then a body larger than
    ``max_body_bytes`` → 413: a declared Content-Length is refused at once, a chunked body
    is buffered only up to the limit."""

    def __init__(
        self,
        app: ASGIApp,
        token: str,
        read_open: bool,
        max_body_bytes: int,
        body_timeout_s: float,
    ) -> None:
        self.app = app
        self._token = token.encode()
        self.read_open = read_open
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s

    def _needs_token(self, scope: Scope) -> bool:
        path = scope["path"]
        if path in OPEN_PATHS or path.startswith(DOCS_ASSETS + "/"):
            return False
        if scope["type"] == "websocket":
            return not (self.read_open and path in READ_ONLY_WS)
        return not (self.read_open and scope.get("method") in ("GET", "HEAD"))

    def _check(self, scope: Scope) -> tuple[int, str] | None:
        headers = dict(scope.get("headers") or [])
        auth = headers.get(b"authorization", b"")
        scheme, _, value = auth.partition(b" ")
        if scheme.lower() != b"bearer" or not value.strip():
            return 401, "missing bearer token (Authorization: Bearer <token>)"
        if not hmac.compare_digest(value.strip(), self._token):
            return 403, "invalid token"
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        if self._needs_token(scope):
            refused = self._check(scope)
            if refused is not None:
                if scope["type"] == "websocket":
                    # Closing before accepting makes the server answer the handshake with 403.
                    await send({"type": "websocket.close", "code": 1008, "reason": refused[1]})
                else:
                    await _respond(send, refused[0], refused[1], auth=refused[0] == 401)
                return
        if scope["type"] == "http":
            headers = dict(scope.get("headers") or [])
            declared = headers.get(b"content-length")
            if declared is not None:
                try:
                    n = int(declared)
                except ValueError:
                    await _respond(send, 400, "invalid Content-Length")
                    return
                if n > self.max_body_bytes:
                    await _respond(send, 413, f"body of {n} bytes > {self.max_body_bytes}")
                    return
            if scope.get("method") in ("POST", "PUT", "PATCH"):
                # The whole body is read here, with a deadline: a client that stops half
                # way through (a slow upload) gets 408 and holds nothing of the service.
                body = bytearray()
                more = True
                deadline = asyncio.get_running_loop().time() + self.body_timeout_s
                while more:
                    left = deadline - asyncio.get_running_loop().time()
                    try:
                        msg = await asyncio.wait_for(receive(), max(left, 0.0))
                    except TimeoutError:
                        await _respond(
                            send, 408, f"request body not received within {self.body_timeout_s:g} s"
                        )
                        return
                    if msg["type"] != "http.request":
                        return
                    body += msg.get("body", b"")
                    more = bool(msg.get("more_body"))
                    if len(body) > self.max_body_bytes:
                        await _respond(send, 413, f"body larger than {self.max_body_bytes} bytes")
                        return
                replay = [{"type": "http.request", "body": bytes(body), "more_body": False}]

                async def receive_buffered() -> Message:
                    return replay.pop() if replay else await receive()

                await self.app(scope, receive_buffered, send)
                return
        await self.app(scope, receive, send)


async def _respond(send: Send, status: int, detail: str, auth: bool = False) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if auth:
        headers.append((b"www-authenticate", b'Bearer realm="contiq"'))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


@dataclass
class ApiCounters:
    """Counted on the event loop's thread only."""

    servo_rejected: int = 0
    servo_dropped: int = 0
    telemetry_clients: int = 0


async def _await(fut: Future[Any], timeout_s: float = COMMAND_TIMEOUT_S) -> Any:
    try:
        return await asyncio.wait_for(asyncio.wrap_future(fut), timeout_s)
    except CommandError as exc:
        raise HTTPException(exc.status, exc.reason) from None
    except TimeoutError:
        raise HTTPException(504, "the servo loop did not answer in time") from None


def _snap(engine: ServiceEngine) -> Any:
    try:
        return engine.snapshot
    except CommandError as exc:
        raise HTTPException(exc.status, exc.reason) from None


def _vec(a: Any) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=float).ravel()]


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def telemetry_message(engine: ServiceEngine, shape: bool) -> dict[str, Any]:
    """One telemetry frame from the newest snapshot (plain JSON numbers, mm/rad/µs)."""
    snap = engine.snapshot
    r = snap.record
    true_tip = snap.true_tip_mm
    msg: dict[str, Any] = {
        "cycle": r.cycle,
        "t_s": r.t_s,
        "state": r.state.value,
        "mode": snap.mode,
        "busy": snap.busy,
        "p_d_mm": _vec(r.p_d_mm),
        "v_d_mm_s": _vec(r.v_d_mm_s),
        "goal_mm": _vec(snap.goal_mm),
        "p_fb_mm": _vec(r.p_fb_mm),
        "p_model_mm": _vec(r.p_model_mm),
        "p_meas_mm": None if r.p_meas_mm is None else _vec(r.p_meas_mm),
        "p_true_mm": None if true_tip is None else _vec(true_tip),
        "tracker_frame": r.tracker_frame,
        "chi": _vec(r.chi),
        "chi_dot": _vec(r.chi_dot),
        "motors": _vec(r.motors),
        "qp_status": r.qp_status,
        "status_code": status_code(r.qp_status),
        "active": list(r.active),
        "governor_alpha": r.governor_alpha,
        "governor_limit": r.governor_limit,
        "solve_us": r.solve_us,
        "compute_us": r.compute_us,
        "late_us": r.late_us,
        "overrun": r.overrun,
        "hold_reason": r.hold_reason,
        # NaN (nothing identified) is not JSON: null.
        "identified_hz": _finite_or_none(r.identified_hz),
        "identified_damping": _finite_or_none(r.identified_damping),
    }
    if shape:
        pts = kinematics.backbone_points_chi(engine.params, r.chi)
        msg["backbone_mm"] = np.round(pts, 4).tolist()
    return msg


def create_app(
    engine: ServiceEngine, token: str, on_ready: Callable[[], None] | None = None
) -> ASGIApp:
    """The application (wrapped in the Guard). The lifespan starts the engine (then calls
    ``on_ready``) and shuts it down: stop motion, stop the loop, close the plant."""
    settings = engine.settings
    counters = ApiCounters()

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        await run_in_threadpool(engine.start)
        if on_ready is not None:
            on_ready()
        try:
            yield
        finally:
            await run_in_threadpool(engine.shutdown)

    app = FastAPI(
        title="contiq control service",
        version="1",
        description="CRTK-named control of a two-segment continuum manipulator (docs/api.md).",
        lifespan=lifespan,
        redoc_url=None,
        docs_url=None,
        responses=ERRORS,
    )
    app.mount(DOCS_ASSETS, StaticFiles(directory=swagger_ui_bundle.swagger_ui_path), "docs")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        """The interactive API page, with every asset from this server (no CDN)."""
        return get_swagger_ui_html(
            openapi_url="/openapi.json",
            title="contiq control service",
            swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{DOCS_ASSETS}/favicon-32x32.png",
        )

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_: Request, exc: RequestValidationError) -> JSONResponse:
        # The reasons, naming each field; not the input back (it may hold NaN or be large).
        reasons = [
            f"{'.'.join(str(p) for p in e['loc'] if p != 'body') or 'body'}: {e['msg']}"
            for e in exc.errors()
        ]
        return JSONResponse(status_code=422, content={"detail": "; ".join(reasons)})

    @app.get("/v1/health")
    async def health() -> dict[str, Any]:
        """Liveness (no token needed): whether the servo loop thread runs."""
        return {"ok": engine.alive, "loop_alive": engine.alive}

    @app.get("/v1/operating_state", response_model=OperatingStateResponse)
    async def operating_state() -> OperatingStateResponse:
        s = _snap(engine)
        return OperatingStateResponse(
            state=s.record.state.value,
            is_busy=s.busy,
            is_homed=s.homed,
            busy=s.busy,
            homed=s.homed,
            fault_reason=s.fault_reason,
            mode=s.mode,
            t_s=s.record.t_s,
            cycle=s.record.cycle,
        )

    @app.post("/v1/state_command", response_model=StateCommandResponse)
    async def state_command(body: StateCommandRequest) -> StateCommandResponse:
        """enable, disable, pause, resume, home; 409 with the reason when not allowed."""
        res: StateCommandResponse = await _await(engine.submit("state", body.command.value))
        return res

    @app.get("/v1/measured_cp", response_model=MeasuredCp)
    async def measured_cp() -> MeasuredCp:
        s = _snap(engine)
        r = s.record
        return MeasuredCp(
            position_mm=_vec(r.p_fb_mm),
            t_s=r.t_s,
            source=engine.feedback_source,
            tracker_mm=None if s.last_meas_mm is None else _vec(s.last_meas_mm),
            tracker_frame=r.tracker_frame,
            model_mm=_vec(r.p_model_mm),
        )

    @app.get("/v1/measured_js", response_model=JointState)
    async def measured_js() -> JointState:
        """The configuration the motors measure (encoders through the inverse motor map)."""
        s = _snap(engine)
        chi = engine.chi_from_motors(s.record.motors_measured)
        return _joint_state(chi, None, s.record.t_s, "measured (motor encoders)")

    @app.get("/v1/setpoint_js", response_model=JointState)
    async def setpoint_js() -> JointState:
        """The commanded configuration χ_cmd and its rate this cycle."""
        r = _snap(engine).record
        return _joint_state(r.chi, r.chi_dot, r.t_s, "setpoint")

    @app.get("/v1/setpoint_cp", response_model=CartesianPosition)
    async def setpoint_cp() -> CartesianPosition:
        r = _snap(engine).record
        return CartesianPosition(
            position_mm=_vec(r.p_d_mm),
            velocity_mm_s=_vec(r.v_d_mm_s),
            t_s=r.t_s,
            source="reference",
        )

    @app.get("/v1/goal_cp", response_model=CartesianPosition)
    async def goal_cp() -> CartesianPosition:
        s = _snap(engine)
        return CartesianPosition(position_mm=_vec(s.goal_mm), t_s=s.record.t_s, source=s.mode)

    @app.post("/v1/move_cp", response_model=MotionInfo, status_code=202)
    async def move_cp(body: MoveCpRequest) -> MotionInfo:
        """Plan a trajectory from the current setpoint and start it; poll GET move_cp (or
        the client's ``.wait()``) until it is no longer active."""
        state = _snap(engine)
        if state.record.state.value != "ENABLED":
            raise HTTPException(409, f"move_cp needs ENABLED, the state is {state.record.state}")
        if state.mode != "hold":
            raise HTTPException(409, f"busy ({state.mode}): cancel the current motion first")
        try:
            plan = await run_in_threadpool(engine.plan_move, body)
        except CommandError as exc:
            raise HTTPException(exc.status, exc.reason) from None
        info: MotionInfo = await _await(engine.submit("move", plan))
        return info

    @app.get("/v1/move_cp", response_model=MotionInfo, responses={404: {"model": ErrorResponse}})
    async def move_status() -> MotionInfo:
        m = _snap(engine).motion
        if m is None:
            raise HTTPException(404, "no move_cp yet")
        info: MotionInfo = m
        return info

    @app.post("/v1/move_cp/cancel", response_model=MotionInfo | None)
    async def move_cancel() -> MotionInfo | None:
        """Brake the current move to rest (jerk-limited); returns the move, now cancelled."""
        info: MotionInfo | None = await _await(engine.submit("cancel", None))
        return info

    @app.get("/v1/constraints", response_model=ConstraintsState)
    async def get_constraints() -> ConstraintsState:
        _snap(engine)
        return engine.constraints_state()

    @app.put("/v1/constraints", response_model=ConstraintsState)
    async def put_constraints(body: ConstraintsUpdate) -> ConstraintsState:
        """Validated, then applied at a cycle boundary; 422 with the reason when unsafe."""
        try:
            plan = await run_in_threadpool(engine.plan_constraints, body)
        except CommandError as exc:
            raise HTTPException(exc.status, exc.reason) from None
        res: ConstraintsState = await _await(engine.submit("constraints", plan))
        return res

    @app.get("/v1/fixtures", response_model=FixturesState)
    async def get_fixtures() -> FixturesState:
        _snap(engine)
        res: FixturesState = await _await(engine.submit("fixtures_state", None))
        return res

    @app.put("/v1/fixtures", response_model=FixturesState)
    async def put_fixtures(body: FixturesUpdate) -> FixturesState:
        """Validated, then applied at a cycle boundary; 422 with the reason when invalid or
        when the robot stands inside a new forbidden region (unless ``override``)."""
        res: FixturesState = await _await(engine.submit("fixtures", body))
        return res

    @app.get("/v1/gains", response_model=Gains)
    async def get_gains() -> Gains:
        g: Gains = _snap(engine).gains
        return g

    @app.put("/v1/gains", response_model=Gains)
    async def put_gains(body: GainsUpdate) -> Gains:
        res: Gains = await _await(engine.submit("gains", body))
        return res

    @app.get("/v1/tuning_log", response_model=list[TuningEvent])
    async def tuning_log() -> list[TuningEvent]:
        return engine.tuning_log()

    @app.get("/v1/stats", response_model=Stats)
    async def stats() -> Stats:
        st = engine.stats()
        return st.model_copy(
            update={
                "servo_targets_rejected": st.servo_targets_rejected + counters.servo_rejected,
                "servo_targets_dropped": counters.servo_dropped,
            }
        )

    @app.post("/v1/stats/reset", response_model=Stats)
    async def stats_reset() -> Stats:
        """Start the loop's timing statistics afresh (a measurement window of its own);
        the overrun fault monitor and the run's counters go on."""
        res: Stats = await _await(engine.submit("reset_stats", None))
        return res

    @app.get("/v1/events")
    async def events(since: int = Query(0, ge=0)) -> list[dict[str, Any]]:
        """State changes, faults, move and stream events after sequence number ``since``
        (the newest EVENTS_KEPT are kept)."""
        return engine.events_since(since)

    @app.websocket("/v1/servo_cp")
    async def servo_cp(ws: WebSocket, takeover: bool = Query(False)) -> None:
        """Streamed targets: text frames ``{"position_mm": [x, y, z]}``; the reference
        follows through the online Ruckig smoother. One client holds the stream: a second
        one is refused (4409, naming the holder) unless it opens with ``takeover=true``;
        a stream silent for servo_stale_s comes to rest and gives up its claim. Targets
        faster than ``servo_max_rate_hz`` are dropped and counted. Errors come back as
        ``{"error": ...}`` (the target is never applied); every state change and fault as
        ``{"event": {...}}``."""
        await ws.accept()
        peer = f"{ws.client.host}:{ws.client.port}" if ws.client else "unknown"
        try:
            sid: int = await asyncio.wait_for(
                asyncio.wrap_future(engine.submit("servo_open", (peer, takeover))),
                COMMAND_TIMEOUT_S,
            )
        except CommandError as exc:
            await ws.send_json({"error": exc.reason})
            await ws.close(WS_REFUSED, exc.reason[:120])
            return
        except TimeoutError:
            await ws.close(1011, "the servo loop did not answer")
            return
        await ws.send_json(
            {
                "stream_id": sid,
                "stale_after_s": settings.servo_stale_s,
                "max_rate_hz": settings.servo_max_rate_hz,
            }
        )
        events = asyncio.create_task(_forward_events(ws, engine, engine.last_event_seq))
        min_interval = 1.0 / settings.servo_max_rate_hz
        aio = asyncio.get_running_loop()
        t_last = -math.inf
        dropped = 0
        reported = 0
        t_report = aio.time()
        try:
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    break
                raw = msg.get("text")
                if raw is None:
                    counters.servo_rejected += 1
                    await ws.send_json({"error": "binary frames are not targets: send text"})
                    continue
                now = aio.time()
                if now - t_last < min_interval:
                    # Faster than the stream's rate: dropped (never applied), counted.
                    dropped += 1
                    counters.servo_dropped += 1
                    if now - t_report >= 1.0 and dropped > reported:
                        reported = dropped
                        t_report = now
                        await ws.send_json(
                            {"dropped": dropped, "max_rate_hz": settings.servo_max_rate_hz}
                        )
                    continue
                if not engine.stream_holder(sid):
                    await ws.send_json({"error": f"stream {sid} no longer holds servo_cp"})
                    await ws.close(WS_REFUSED, "released")
                    break
                error = _servo_error(engine, raw)
                if error is not None:
                    counters.servo_rejected += 1
                    await ws.send_json({"error": error})
                    continue
                t_last = now
                engine.post("servo_target", (sid, np.asarray(json.loads(raw)["position_mm"])))
        except WebSocketDisconnect:
            pass
        finally:
            events.cancel()
            engine.post("servo_close", sid)

    @app.websocket("/v1/telemetry")
    async def telemetry(
        ws: WebSocket,
        rate_hz: float = Query(20.0),
        shape: bool = Query(False),
    ) -> None:
        """Cycle records decimated to ``rate_hz`` (Hz, at most telemetry_max_hz), one JSON
        text frame each; ``shape`` adds the backbone points (mm)."""
        await ws.accept()
        if not (math.isfinite(rate_hz) and 0.0 < rate_hz <= settings.telemetry_max_hz):
            reason = f"rate_hz must be in (0, {settings.telemetry_max_hz:g}] Hz, got {rate_hz:g}"
            await ws.send_json({"error": reason})
            await ws.close(WS_INVALID, reason)
            return
        counters.telemetry_clients += 1
        loop = asyncio.get_running_loop()
        period = 1.0 / rate_hz
        t_next = loop.time()
        last = -1
        seq = engine.last_event_seq
        try:
            while True:
                for ev in engine.events_since(seq):
                    seq = ev["seq"]
                    await ws.send_text(json.dumps({"event": ev}))
                snap = engine.snapshot
                if snap.record.cycle != last:
                    last = snap.record.cycle
                    await ws.send_text(json.dumps(telemetry_message(engine, shape)))
                t_next += period
                await asyncio.sleep(max(0.0, t_next - loop.time()))
        except (WebSocketDisconnect, RuntimeError, OSError, CommandError):
            pass
        except Exception as exc:  # websockets' ConnectionClosed on a vanished client
            log.debug("telemetry client gone: %s", exc)
        finally:
            counters.telemetry_clients -= 1

    guard: ASGIApp = Guard(
        app, token, settings.read_open, settings.max_body_bytes, settings.body_timeout_s
    )
    guard.fastapi = app  # type: ignore[attr-defined]
    return guard


async def _forward_events(ws: WebSocket, engine: ServiceEngine, seq: int) -> None:
    """Send every new event (state changes, faults, motion) to ``ws`` as it happens."""
    try:
        while True:
            for ev in engine.events_since(seq):
                seq = ev["seq"]
                await ws.send_text(json.dumps({"event": ev}))
            await asyncio.sleep(0.02)
    except asyncio.CancelledError:
        raise
    except Exception as exc:  # the client went away: the receive loop ends the stream
        log.debug("servo_cp events: %s", exc)


CHI_NAMES = ["phi_rad", "d_mm", "u1x_rad", "u1y_rad", "u2x_rad", "u2y_rad"]
PSI_NAMES = ["phi_rad", "d_mm", "theta1_rad", "delta1_rad", "theta2_rad", "delta2_rad"]


def _joint_state(chi: Any, chi_dot: Any, t_s: float, source: str) -> JointState:
    chi = np.asarray(chi, dtype=float)
    return JointState(
        name=CHI_NAMES,
        position=_vec(chi),
        velocity=None if chi_dot is None else _vec(chi_dot),
        psi_name=PSI_NAMES,
        psi=_vec(kinematics.chi_to_psi(chi)),
        t_s=t_s,
        source=source,
    )


def _servo_error(engine: ServiceEngine, raw: str) -> str | None:
    if len(raw) > engine.settings.max_ws_message_bytes:
        return f"message of {len(raw)} bytes > {engine.settings.max_ws_message_bytes}"
    try:
        target = ServoTarget.model_validate_json(raw)
    except ValidationError as exc:
        return "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'message'}: {e['msg']}" for e in exc.errors()
        )
    p = np.asarray(target.position_mm, dtype=float)
    why = engine.in_workspace(p)
    if why is not None:
        return f"position_mm: {why}"
    sp = engine.snapshot.record.p_d_mm
    jump = float(np.linalg.norm(p - sp))
    if jump > engine.settings.servo_max_jump_mm:
        return (
            f"position_mm: {jump:.1f} mm from the setpoint > servo_max_jump_mm "
            f"{engine.settings.servo_max_jump_mm:g}"
        )
    return None


class _Server(uvicorn.Server):
    """uvicorn without re-raising the signal after a graceful stop: SIGTERM and SIGINT
    stop motion, shut down, and the process exits 0. ``on_signal`` sees the signal first
    (the loop process gets it at once, before uvicorn waits for open connections)."""

    def __init__(self, config: uvicorn.Config, on_signal: Callable[[int], None] | None) -> None:
        super().__init__(config)
        self.on_signal = on_signal

    def handle_exit(self, sig: int, frame: Any) -> None:
        if self.on_signal is not None:
            self.on_signal(sig)
        super().handle_exit(sig, frame)

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        sigs = (signal.SIGINT, signal.SIGTERM)
        original = {sig: signal.signal(sig, self.handle_exit) for sig in sigs}
        try:
            yield
        finally:
            for sig, handler in original.items():
                signal.signal(sig, handler)


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto=IPPROTO_TCP matters: asyncio sets TCP_NODELAY on accepted connections only for
    # sockets that say they are TCP; without it Nagle + delayed ACK add ~40 ms per answer.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def check_port_file(path: Path) -> str | None:
    """A port file left by an earlier ``contiq serve``: None if there is none, or it is
    stale (its process is gone: it is replaced, and that is said); the reason to refuse
    the start if its process still runs."""
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
        pid = int(info["pid"])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError):
        print(f"contiq serve: {path}: unreadable port file, replaced", file=sys.stderr)
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        print(
            f"contiq serve: {path}: stale port file of pid {pid} (gone), replaced", file=sys.stderr
        )
        return None
    except PermissionError:
        pass
    if pid == os.getpid():
        return None
    return f"{path}: another contiq serve (pid {pid}) is running with this port file"


def _write_port_file(path: Path, host: str, port: int) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"host": host, "port": port, "pid": os.getpid()}), encoding="utf-8")
    tmp.replace(path)


def serve(
    sc: Scenario,
    settings: ServeSettings,
    *,
    plant: build.Plant | None = None,
    telemetry: TelemetrySink | None = None,
    port_file: str | Path | None = None,
    out: Any = None,
) -> int:
    """Run the service until SIGTERM/SIGINT; 0 on a clean stop, 1 if the loop could not
    start or died. Port 0 picks a free port; the port is printed (and written to
    ``port_file`` as JSON once the loop runs)."""
    stream = out or sys.stdout
    if port_file is not None:
        busy = check_port_file(Path(port_file))
        if busy is not None:
            print(f"contiq serve: error: {busy}", file=sys.stderr)
            return 1
    token, source = resolve_token(settings)
    if not log.handlers:
        # Commands, moves and every tuning change go to stderr, one line each.
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("contiq serve: %(levelname)s %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
    sys.setswitchinterval(settings.switch_interval_s)
    engine: ServiceEngine
    try:
        if settings.loop_process and plant is None:
            # The loop in its own process (it builds its plant there); a plant handed in
            # (tests) keeps the loop in a thread of this process.
            engine = ProcessEngine(sc, settings, telemetry)
        else:
            engine = Engine(sc, settings, plant, telemetry)
    except (LinkError, ScenarioError, LoopProcessError, OSError) as exc:
        # The devices of [hardware] did not answer, or the calibration failed: nothing moved.
        print(f"contiq serve: error: {exc}", file=sys.stderr)
        close = getattr(telemetry, "close", None)
        if callable(close):
            close()
        return 1
    if isinstance(engine, ProcessEngine):
        attach_remote = getattr(telemetry, "attach_remote", None)
        if callable(attach_remote):
            attach_remote(
                engine.registration,
                engine.period_s,
                build.fixture_set(list(sc.fixtures), engine.params),
            )
        on_signal: Callable[[int], None] | None = engine.forward_signal
    else:
        attach = getattr(telemetry, "attach", None)
        if callable(attach):
            attach(engine.loop)  # a Rerun sink reads the loop's parameters and registration
        on_signal = None
    sock = _bind(settings.host, settings.port)
    port = int(sock.getsockname()[1])
    host = settings.host

    def ready() -> None:
        print(f"contiq serve: listening on http://{host}:{port} (API /docs)", file=stream)
        if source == "generated":
            print(f"contiq serve: token {token}", file=stream)
        else:
            print(f"contiq serve: token from the {source}", file=stream)
        stream.flush()
        if port_file is not None:
            _write_port_file(Path(port_file), host, port)

    config = uvicorn.Config(
        create_app(engine, token, ready),
        log_level="warning",
        ws_max_size=settings.max_ws_message_bytes,
        # A cap on connections (beyond it: 503), and idle keep-alive connections closed.
        limit_concurrency=settings.max_connections,
        timeout_keep_alive=5,
        timeout_graceful_shutdown=3,
        lifespan="on",
    )
    server = _Server(config, on_signal)
    server.run(sockets=[sock])
    sock.close()
    if not server.started or engine.error is not None:
        print(f"contiq serve: error: {engine.error or 'did not start'}", file=sys.stderr)
        return 1
    print("contiq serve: stopped", file=stream)
    stream.flush()
    return 0
