"""``contiq watch``: a running service's telemetry in a Rerun viewer (or an .rrd file).

Client side on purpose: the viewer subscribes to the telemetry WebSocket at a rate it
chooses, so drawing never costs the servo loop anything.

One schema: every frame received is turned back into the loop's
:class:`~service.control.loop.CycleRecord` and handed to the same
:class:`~service.telemetry.RerunTelemetry` sink that ``contiq run --rrd/--spawn/--serve``
uses, so the entity paths, timelines (``sim_time``, ``cycle``), application id, colours and
blueprint are those of docs/telemetry.md by construction, not by a second copy that could
drift.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any

import numpy as np

from kinematics import ManipulatorParams
from service.api.client import Client
from service.control.loop import CycleRecord
from service.control.state import OperatingState

#: The spawned viewer's port (Rerun's default).
VIEWER_PORT = 9876


def _vec(v: Any) -> np.ndarray:
    return np.asarray(v, dtype=float)


def _nan_if_none(x: Any) -> float:
    return math.nan if x is None else float(x)


def record_from_frame(msg: dict[str, Any]) -> CycleRecord:
    """The loop's record of the cycle a telemetry frame (``service.api.server``'s
    ``telemetry_message``) was taken from."""
    return CycleRecord(
        cycle=int(msg["cycle"]),
        t_s=float(msg["t_s"]),
        state=OperatingState(msg["state"]),
        p_d_mm=_vec(msg["p_d_mm"]),
        v_d_mm_s=_vec(msg["v_d_mm_s"]),
        p_model_mm=_vec(msg["p_model_mm"]),
        p_fb_mm=_vec(msg["p_fb_mm"]),
        p_meas_mm=None if msg["p_meas_mm"] is None else _vec(msg["p_meas_mm"]),
        tracker_frame=int(msg["tracker_frame"]),
        chi=_vec(msg["chi"]),
        chi_dot=_vec(msg["chi_dot"]),
        motors=_vec(msg["motors"]),
        qp_status=str(msg["qp_status"]),
        active=tuple(msg["active"]),
        governor_alpha=float(msg["governor_alpha"]),
        governor_limit=msg["governor_limit"],
        solve_us=float(msg["solve_us"]),
        compute_us=float(msg["compute_us"]),
        overrun=bool(msg["overrun"]),
        hold_reason=msg["hold_reason"],
        late_us=float(msg.get("late_us", 0.0)),
        identified_hz=_nan_if_none(msg.get("identified_hz")),
        identified_damping=_nan_if_none(msg.get("identified_damping")),
    )


def watch(
    url: str,
    *,
    rate_hz: float = 30.0,
    rrd: str | None = None,
    seconds: float | None = None,
    manipulator: ManipulatorParams | None = None,
) -> int:
    """Stream the service at ``url`` into a spawned viewer (or into ``rrd``) until
    interrupted or for ``seconds``. ``manipulator`` is the geometry the strokes and the
    model backbone are computed with (the API does not send it; default: the default one)."""
    from service.telemetry import RerunTelemetry, TelemetryParams

    params = TelemetryParams(
        rrd_path=rrd,
        spawn=rrd is None,
        spawn_port=VIEWER_PORT,
        recording_name=f"contiq watch {url}",
        wait_for_loop=False,
    )
    t_end = None if seconds is None else time.monotonic() + seconds
    with RerunTelemetry(params, manipulator or ManipulatorParams()) as tel:
        with Client(url) as client:
            try:
                # shape=False: the sink draws the model backbone from χ itself.
                for msg in client.telemetry(rate_hz, shape=False):
                    rec = record_from_frame(msg)
                    tel.submit(rec)
                    if msg.get("p_true_mm") is not None:
                        tel.submit_truth(rec, msg["p_true_mm"])
                    if t_end is not None and time.monotonic() >= t_end:
                        break
            except KeyboardInterrupt:
                pass
    counts = tel.counts()
    if counts["dropped"] or "error" in counts:
        # The logger never stops the watch; say so rather than leave a silent gap.
        print(f"contiq watch: telemetry incomplete: {counts}", file=sys.stderr)
    return 0
