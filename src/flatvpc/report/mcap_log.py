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

from flatvpc.report.readback import check_mcap, checked_mcap, quiet_sdk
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
#: Messages queued for a viewer before the oldest are dropped (about 40 periods of every
#: channel: more is stale for a live view).
LIVE_BACKLOG = 256
#: The longest wait (s) for the live server to stop once the run is over.
LIVE_STOP_DEADLINE_S = 2.0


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
    port that cannot be bound is an ``OSError`` naming ``--live-port`` (one line, exit 2).

    Each viewer is sent at most ``LIVE_BACKLOG`` messages ahead of what it has read: the
    server drops the oldest beyond that, so a viewer that stops reading never holds up
    the loop, and costs a bounded memory."""
    import foxglove

    try:
        return foxglove.start_server(name="flatvpc", host=LIVE_HOST, port=port, context=ctx,
                                     message_backlog_size=LIVE_BACKLOG)
    except RuntimeError as exc:  # the SDK's FoxgloveError
        raise OSError(f"--live-port: cannot serve on {LIVE_HOST}:{port} ({exc})") from None


def stop_live_server(server: Any, interrupted: Callable[[], bool] = lambda: False) -> bool:
    """Stop ``server``, waiting at most ``LIVE_STOP_DEADLINE_S``, and not at all once
    ``interrupted()`` says a signal came; whether it stopped in time.

    The SDK's ``stop`` waits for every viewer to take what it was sent: a viewer that
    stopped reading (a frozen app) would hold the command forever, deaf to signals (the
    call does not return to Python). It runs in a thread of its own, left behind if it does
    not end in time; the process exits without it."""
    import threading

    thread = threading.Thread(target=server.stop, name="flatvpc-live-stop", daemon=True)
    thread.start()
    deadline = time.monotonic() + LIVE_STOP_DEADLINE_S
    while thread.is_alive() and not interrupted() and time.monotonic() < deadline:
        thread.join(0.05)
    return not thread.is_alive()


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
    """Write ``path``, then read it back (``readback.check_mcap``); the messages written
    per topic. A write that failed (a full disk) is raised as its own ``OSError``, once,
    the SDK's log of it kept off the terminal."""
    import foxglove

    ctx = foxglove.Context()
    fh, close = checked_mcap(path)
    try:
        writer = foxglove.open_mcap(fh, context=ctx)
    except BaseException:
        fh.close()
        raise
    try:
        with quiet_sdk():
            counts = log_run(ctx, log, time.time_ns() if start_ns is None else start_ns)
    finally:
        close(writer)
    check_mcap(path, counts)
    return counts


def start_live(port: int) -> tuple[Any, Any]:
    """A context and its live server on 127.0.0.1:``port``, started before the run so that
    a busy port is said before anything is simulated."""
    import foxglove

    ctx = foxglove.Context()
    return ctx, start_live_server(port, ctx)


def serve_run(log: ClosedLoopLog, live: tuple[Any, Any],
              on_ready: Callable[[str], None] = print) -> dict[str, int]:
    """Serve the run's channels on ``live`` (``start_live``: its context and server), one
    step per period of real time, after ``on_ready(address)``; the messages sent per
    topic. The caller stops the server (``stop_live_server``)."""
    ctx, server = live
    on_ready(f"ws://{LIVE_HOST}:{server.port}")
    period = float(log.t_s[1] - log.t_s[0]) if len(log.t_s) > 1 else 0.0
    return log_run(ctx, log, time.time_ns(), pace_s=period)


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
