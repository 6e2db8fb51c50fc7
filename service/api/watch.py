"""``contiq watch``: a running service's telemetry in a Rerun viewer (or an .rrd file).

Client side on purpose: the viewer subscribes to the telemetry WebSocket at a rate it
chooses, so drawing never costs the servo loop anything.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from service.api.client import Client

#: The spawned viewer's port (Rerun's default).
VIEWER_PORT = 9876

#: Colours (RGB) of the drawn points.
COLOURS = {
    "target": (255, 200, 0),
    "setpoint": (0, 160, 255),
    "estimate": (0, 220, 120),
    "tracker": (255, 60, 60),
    "true": (255, 255, 255),
}


def log_frame(rr: Any, msg: dict[str, Any]) -> None:
    """One telemetry frame into the current Rerun recording (mm, loop time in s)."""
    rr.set_time("loop", duration=float(msg["t_s"]))
    points = {
        "target": msg["goal_mm"],
        "setpoint": msg["p_d_mm"],
        "estimate": msg["p_fb_mm"],
        "tracker": msg["p_meas_mm"],
        "true": msg["p_true_mm"],
    }
    for name, p in points.items():
        if p is not None:
            rr.log(f"world/tip/{name}", rr.Points3D([p], colors=[COLOURS[name]], radii=0.6))
    if msg.get("backbone_mm"):
        rr.log("world/backbone", rr.LineStrips3D([msg["backbone_mm"]], radii=0.4))
    err = np.linalg.norm(np.asarray(msg["p_d_mm"]) - np.asarray(msg["p_fb_mm"]))
    rr.log("plots/tracking_error_mm", rr.Scalars([float(err)]))
    rr.log("plots/compute_us", rr.Scalars([float(msg["compute_us"])]))
    rr.log("status", rr.TextLog(f"{msg['state']} {msg['mode']} {msg['qp_status']}"))


def watch(
    url: str, *, rate_hz: float = 30.0, rrd: str | None = None, seconds: float | None = None
) -> int:
    import rerun as rr

    from service.telemetry import VIEWER_BIND, spawn_viewer

    rr.init("contiq_serve")
    if rrd is not None:
        rr.save(rrd)
    else:
        # Not rr.init(spawn=True): that viewer is looked for on PATH and listens on 0.0.0.0.
        spawn_viewer(VIEWER_PORT)
        rr.connect_grpc(f"rerun+http://{VIEWER_BIND}:{VIEWER_PORT}/proxy")
    t_end = None if seconds is None else time.monotonic() + seconds
    with Client(url) as client:
        try:
            for msg in client.telemetry(rate_hz, shape=True):
                log_frame(rr, msg)
                if t_end is not None and time.monotonic() >= t_end:
                    break
        except KeyboardInterrupt:
            pass
    rr.disconnect()
    return 0
