"""A run's MCAP log that opens in Foxglove (the viewer extra: foxglove-sdk).

Image points are ``foxglove.Point2`` (pixels), the overlay an ``foxglove.ImageAnnotations``
(the reference ahead, the predicted horizon, the robot), the controller's numbers JSON
messages with a JSON schema each; one message per step on every topic, at the step's
time (from ``start_ns``, the run's start on the wall clock).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flatvpc.sim.closed_loop import ClosedLoopLog
from flatvpc.types import FloatArray

POINT_TOPICS = {"/image/reference": "reference image_d(k)",
                "/image/process": "the robot's true image point",
                "/image/measured": "the measurement (none when lost)",
                "/image/model": "the internal model's image point"}
ANNOTATIONS_TOPIC = "/image/annotations"
#: JSON topics and their fields (all numbers but ``status`` and ``solver_status``)
JSON_TOPICS: dict[str, tuple[str, ...]] = {
    "/controller/command": ("v_mps", "w_radps", "v_exec_mps", "w_exec_radps"),
    "/controller/error": ("error_px", "u_error_px", "v_error_px"),
    "/controller/step": ("solve_ms", "iterations", "cost_px2", "status", "solver_status"),
}
_STRINGS = ("status", "solver_status")


LIVE_HOST = "127.0.0.1"


def json_channel(ctx: Any, topic: str, fields: tuple[str, ...]) -> Any:
    """A JSON channel of ``ctx`` whose JSON schema (named ``flatvpc.<Last part of the
    topic>``) lists ``fields``: numbers, but ``status`` and ``solver_status`` (text)."""
    import foxglove

    props = {f: {"type": "string" if f in _STRINGS else "number"} for f in fields}
    name = "flatvpc." + topic.rsplit("/", 1)[-1].capitalize()
    doc = {"title": name, "type": "object", "properties": props}
    schema = foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(doc).encode())
    return foxglove.Channel(topic, schema=schema, message_encoding="json", context=ctx)


def strict_number(x: float) -> float | None:
    """A JSON number (None for NaN: strict JSON)."""
    return float(x) if math.isfinite(float(x)) else None


def start_live_server(port: int, ctx: Any) -> Any:
    """The Foxglove WebSocket server of ``ctx`` on 127.0.0.1:``port`` (0: any free one); a
    port that cannot be bound is an ``OSError`` naming ``--live-port`` (one line, exit 2)."""
    import foxglove

    try:
        return foxglove.start_server(name="flatvpc", host=LIVE_HOST, port=port, context=ctx)
    except RuntimeError as exc:  # the SDK's FoxgloveError
        raise OSError(f"--live-port: cannot serve on {LIVE_HOST}:{port} ({exc})") from None


def _points(messages: Any, xy: FloatArray) -> list[Any]:
    return [messages.Point2(x=float(p[0]), y=float(p[1])) for p in xy if np.all(np.isfinite(p))]


def _annotations(messages: Any, log: ClosedLoopLog, k: int, stamp: Any) -> Any:
    """The reference ahead (red), the predicted horizon (orange) and the robot (blue)."""
    res = log.results[k]
    Np = res.predicted_uv_px.shape[0]
    strip = messages.PointsAnnotationType.LineStrip

    def color(r: float, g: float, b: float) -> Any:
        return messages.Color(r=r, g=g, b=b, a=1.0)

    items = [messages.PointsAnnotation(timestamp=stamp, type=strip, thickness=2,
                                       points=_points(messages, log.reference_px[k:k + Np + 1]),
                                       outline_color=color(0.84, 0.15, 0.16)),
             messages.PointsAnnotation(timestamp=stamp, type=strip, thickness=2,
                                       points=_points(messages, res.predicted_uv_px),
                                       outline_color=color(1.0, 0.5, 0.05))]
    circles = [messages.CircleAnnotation(timestamp=stamp, diameter=10.0, thickness=2,
                                         position=p, outline_color=color(0.12, 0.47, 0.71))
               for p in _points(messages, log.process_px[k:k + 1])]
    return messages.ImageAnnotations(points=items, circles=circles)


def _rows(log: ClosedLoopLog, k: int) -> dict[str, dict[str, Any]]:
    """The JSON messages of step ``k``."""
    res = log.results[k]
    e = log.reference_px[k] - log.process_px[k]
    return {
        "/controller/command": dict(zip(JSON_TOPICS["/controller/command"],
                                        map(strict_number, (*log.u[k], *log.u_executed[k])),
                                        strict=True)),
        "/controller/error": {"error_px": strict_number(log.error_px[k]), "u_error_px": strict_number(e[0]),
                              "v_error_px": strict_number(e[1])},
        "/controller/step": {"solve_ms": strict_number(1e3 * res.solve_time_s),
                             "iterations": res.iterations, "cost_px2": strict_number(res.cost),
                             "status": res.status.value,
                             "solver_status": res.solver_status.value},
    }


def write_run_mcap(path: Path, log: ClosedLoopLog, start_ns: int | None = None) -> dict[str, int]:
    """Write ``path``; the messages written per topic."""
    import foxglove

    ctx = foxglove.Context()
    writer = foxglove.open_mcap(str(path), allow_overwrite=True, context=ctx)
    try:
        return log_run(ctx, log, time.time_ns() if start_ns is None else start_ns)
    finally:
        writer.close()


def serve_run(log: ClosedLoopLog, port: int,
              on_ready: Callable[[str], None] = print) -> dict[str, int]:
    """Serve the run's channels to the Foxglove app on 127.0.0.1:``port`` (0: any free
    one), one step per period of real time, after ``on_ready(address)``; the messages
    sent per topic."""
    import foxglove

    ctx = foxglove.Context()
    server = start_live_server(port, ctx)
    try:
        on_ready(f"ws://{LIVE_HOST}:{server.port}")
        period = float(log.t_s[1] - log.t_s[0]) if len(log.t_s) > 1 else 0.0
        return log_run(ctx, log, time.time_ns(), pace_s=period)
    finally:
        server.stop()


def _channels(ctx: Any) -> tuple[dict[str, Any], Any, dict[str, Any]]:
    """The run's point, annotation and JSON channels in the context ``ctx``."""
    from foxglove import channels

    points = {t: channels.Point2Channel(t, context=ctx) for t in POINT_TOPICS}
    notes = channels.ImageAnnotationsChannel(ANNOTATIONS_TOPIC, context=ctx)
    jsons = {t: json_channel(ctx, t, f) for t, f in JSON_TOPICS.items()}
    return points, notes, jsons


def log_run(ctx: Any, log: ClosedLoopLog, start_ns: int,
            pace_s: float = 0.0) -> dict[str, int]:
    """Every step's messages on the channels of the context ``ctx`` (its sinks: an MCAP
    file, a live server), ``pace_s`` of wall clock apart; the messages per topic."""
    from foxglove import messages

    points, notes, jsons = _channels(ctx)
    counts = dict.fromkeys([*POINT_TOPICS, ANNOTATIONS_TOPIC, *JSON_TOPICS], 0)
    series = dict(zip(POINT_TOPICS, (log.reference_px, log.process_px, log.measured_px,
                                     log.model_px), strict=True))
    for k in range(len(log.results)):
        t_ns = start_ns + round(1e9 * float(log.t_s[k]))
        stamp = messages.Timestamp(sec=t_ns // 10**9, nsec=t_ns % 10**9)
        for topic, xy in series.items():
            for p in _points(messages, xy[k:k + 1]):
                points[topic].log(p, log_time=t_ns)
                counts[topic] += 1
        notes.log(_annotations(messages, log, k, stamp), log_time=t_ns)
        counts[ANNOTATIONS_TOPIC] += 1
        for topic, row in _rows(log, k).items():
            jsons[topic].log(row, log_time=t_ns)
            counts[topic] += 1
        if pace_s > 0:
            time.sleep(pace_s)
    return counts
