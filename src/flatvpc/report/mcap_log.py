"""A run's MCAP log that opens in Foxglove (the viewer extra: foxglove-sdk).

Image points are ``foxglove.Point2`` (pixels), the overlay an ``foxglove.ImageAnnotations``
(the reference ahead, the predicted horizon, the robot), the controller's numbers JSON
messages with a JSON schema each (generated from ``mcap_schemas``' pydantic models), the
camera model a ``foxglove.CameraCalibration`` and its pose on the floor a
``foxglove.FrameTransform``; one message per step on every topic, at the step's time (from
``start_ns``, the run's start on the wall clock). ``--mcap-profile ros2`` writes ROS 2
messages instead (``mcap_ros2``).

The live view is the SDK's WebSocket server, which speaks the subprotocol
``foxglove.sdk.v1`` only (its handshake refuses any other with HTTP 400: it cannot be
configured). The SDK's own log lines go to Python ``logging`` (``route_sdk_log``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from flatvpc.models.camera import Camera
from flatvpc.report.mcap_schemas import (
    CAMERA_FRAME,
    FLOOR_FRAME,
    MODELS,
    camera_pose,
    schema_json,
    schema_name,
)
from flatvpc.report.readback import check_mcap, checked_mcap, quiet_sdk
from flatvpc.sim.closed_loop import ClosedLoopLog
from flatvpc.types import FloatArray

POINT_TOPICS = {"/image/reference": "reference image_d(k)",
                "/image/process": "the robot's true image point",
                "/image/measured": "the measurement (none when lost)",
                "/image/model": "the internal model's image point"}
ANNOTATIONS_TOPIC = "/image/annotations"
CALIBRATION_TOPIC = "/camera/calibration"
TF_TOPIC = "/tf"
#: the JSON topics of a run (their models: ``mcap_schemas.MODELS``)
JSON_TOPICS = ("/controller/command", "/controller/error", "/controller/step")
#: the subprotocol the live view accepts (the SDK's, fixed in its handshake)
LIVE_SUBPROTOCOL = "foxglove.sdk.v1"
#: the loggers of the SDK's native part (the server and its WebSocket library)
SDK_LOGGERS = ("foxglove", "foxglove_py", "tungstenite")
#: where their records go, at DEBUG (``-v`` shows them; they never reach the terminal else)
SDK_LOG = logging.getLogger("flatvpc.viewer")


LIVE_HOST = "127.0.0.1"
#: Messages queued for a viewer before the oldest are dropped (about 40 periods of every
#: channel: more is stale for a live view).
LIVE_BACKLOG = 256
#: The longest wait (s) for the live server to stop once the run is over.
LIVE_STOP_DEADLINE_S = 2.0


class _SdkRecords(logging.Handler):
    """The SDK's records, passed on to ``SDK_LOG`` at DEBUG: a viewer that closes its tab
    is an ERROR to the SDK ("Connection reset without closing handshake"), nothing the user
    of a command should read."""

    def emit(self, record: logging.LogRecord) -> None:
        SDK_LOG.debug("%s: %s: %s", record.name, record.levelname, record.getMessage())


def route_sdk_log() -> None:
    """The SDK's log (Rust, bridged to Python's ``logging`` under ``SDK_LOGGERS``) kept off
    the terminal: with no handler of their own, Python's last-resort handler printed its
    warnings to stderr. (``foxglove.set_log_level`` would call ``logging.basicConfig``,
    printing every line: not used.) Idempotent."""
    for name in SDK_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(h, _SdkRecords) for h in logger.handlers):
            logger.addHandler(_SdkRecords())
        logger.propagate = False


def json_channel(ctx: Any, topic: str) -> Any:
    """A JSON channel of ``ctx`` whose JSON schema is its model's (``mcap_schemas.MODELS``),
    named ``flatvpc.<Model>``."""
    import foxglove

    model = MODELS[topic]
    schema = foxglove.Schema(name=schema_name(model), encoding="jsonschema",
                             data=schema_json(model))
    return foxglove.Channel(topic, schema=schema, message_encoding="json", context=ctx)


def strict_number(x: float) -> float | None:
    """A JSON number (None for NaN: strict JSON)."""
    return float(x) if math.isfinite(float(x)) else None


def start_live_server(port: int, ctx: Any, listener: Any = None) -> Any:
    """The Foxglove WebSocket server of ``ctx`` on 127.0.0.1:``port`` (0: any free one); a
    port that cannot be bound is an ``OSError`` naming ``--live-port`` (one line, exit 2).

    Each viewer is sent at most ``LIVE_BACKLOG`` messages ahead of what it has read: the
    server drops the oldest beyond that, so a viewer that stops reading never holds up
    the loop, and costs a bounded memory."""
    import foxglove

    route_sdk_log()
    try:
        return foxglove.start_server(name="flatvpc", host=LIVE_HOST, port=port, context=ctx,
                                     message_backlog_size=LIVE_BACKLOG,
                                     server_listener=listener)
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
    """The JSON messages of step ``k``, each checked against its model (a message that
    would break its channel's schema is a bug here, not a file that lies)."""
    res = log.results[k]
    e = log.reference_px[k] - log.process_px[k]
    command = ("v_mps", "w_radps", "v_exec_mps", "w_exec_radps")
    rows = {
        "/controller/command": dict(zip(command, map(strict_number, (*log.u[k], *log.u_executed[k])),
                                        strict=True)),
        "/controller/error": {"error_px": strict_number(log.error_px[k]), "u_error_px": strict_number(e[0]),
                              "v_error_px": strict_number(e[1])},
        "/controller/step": {"solve_ms": strict_number(1e3 * res.solve_time_s),
                             "iterations": res.iterations, "cost_px2": strict_number(res.cost),
                             "status": res.status.value,
                             "solver_status": res.solver_status.value},
    }
    return {t: MODELS[t].model_validate(row).model_dump() for t, row in rows.items()}


def write_run_mcap(path: Path, log: ClosedLoopLog, start_ns: int | None = None,
                   camera: Camera | None = None, profile: str = "foxglove") -> dict[str, int]:
    """Write ``path`` (``profile``: Foxglove's messages, or ROS 2's in CDR, ``mcap_ros2``),
    then read it back (``readback.check_mcap``); the messages written per topic. A write
    that failed (a full disk) is raised as its own ``OSError``, once, the SDK's log of it
    kept off the terminal."""
    t0 = time.time_ns() if start_ns is None else start_ns
    if profile == "ros2":
        from flatvpc.report.mcap_ros2 import write_run_ros2

        counts = write_run_ros2(path, log, t0, camera)
        check_mcap(path, counts)
        return counts
    import foxglove

    route_sdk_log()
    ctx = foxglove.Context()
    fh, close = checked_mcap(path)
    try:
        writer = foxglove.open_mcap(fh, context=ctx)
    except BaseException:
        fh.close()
        raise
    try:
        with quiet_sdk():
            counts = log_run(_channels(ctx, camera), log, t0)
    finally:
        close(writer)
    check_mcap(path, counts)
    return counts


def first_viewer() -> Any:
    """The live server's listener: its ``subscribed`` is set when a viewer first subscribes
    to a channel (the Foxglove app subscribes when a panel shows a topic). A subclass of the
    SDK's ``ServerListener``, whose other callbacks the server calls too."""
    from foxglove.websocket import ServerListener

    class FirstViewer(ServerListener):
        def __init__(self) -> None:
            self.subscribed = threading.Event()

        def on_subscribe(self, client: Any, channel: Any) -> None:
            self.subscribed.set()

    return FirstViewer()


class Live(NamedTuple):
    """A live view: the context its channels are made in, its server, its listener."""

    context: Any
    server: Any
    viewer: Any


def start_live(port: int) -> Live:
    """A context and its live server on 127.0.0.1:``port``, started before the run so that
    a busy port is said before anything is simulated."""
    import foxglove

    ctx, viewer = foxglove.Context(), first_viewer()
    return Live(ctx, start_live_server(port, ctx, viewer), viewer)


#: how often (s) the wait for a viewer gives a signal its turn
VIEWER_POLL_S = 0.1
#: the pause (s) after a viewer's first subscription, for its others to land before step 0
VIEWER_SETTLE_S = 0.2


def _wait_once(event: threading.Event) -> bool:
    """One slice of the wait for a viewer (a signal's handler runs between slices)."""
    return event.wait(VIEWER_POLL_S)


def wait_for_viewer(live: Live) -> None:
    """Until a viewer subscribes: the replay of a run that is over waits for someone to see
    it (a viewer 20 s late missed its transient). Ctrl-C ends the wait (its
    ``KeyboardInterrupt`` raised here, as anywhere)."""
    while not _wait_once(live.viewer.subscribed):
        pass
    time.sleep(VIEWER_SETTLE_S)  # the rest of its subscriptions, sent with the first


def serve_run(log: ClosedLoopLog, live: Live, on_ready: Callable[[str], None] = print,
              camera: Camera | None = None, wait: bool = True,
              loop: bool = False) -> dict[str, int]:
    """Serve the run's channels on ``live`` (``start_live``), one step per period of real
    time: ``on_ready(address)``, then (``wait``) the wait for a first viewer, then the
    replay, again and again until a signal if ``loop`` (each pass stamped from its own
    start: the viewer's clock only goes forward); the messages sent per topic. The
    channels are advertised before the wait, so that a viewer can subscribe to them. The
    caller stops the server (``stop_live_server``)."""
    channels = _channels(live.context, camera)
    on_ready(f"ws://{LIVE_HOST}:{live.server.port}")
    if wait:
        wait_for_viewer(live)
    period = float(log.t_s[1] - log.t_s[0]) if len(log.t_s) > 1 else 0.0
    counts = log_run(channels, log, time.time_ns(), pace_s=period)
    while loop:
        more = log_run(channels, log, time.time_ns(), pace_s=period)
        counts = {t: n + more[t] for t, n in counts.items()}
    return counts


class RunChannels(NamedTuple):
    """The channels of a run in one context."""

    points: dict[str, Any]
    notes: Any
    jsons: dict[str, Any]
    calibration: Any
    tf: Any
    camera: Camera | None


def _channels(ctx: Any, camera: Camera | None = None) -> RunChannels:
    """The run's point, annotation and JSON channels in the context ``ctx``, and the
    camera's calibration and pose when ``camera`` is given."""
    from foxglove import channels

    points = {t: channels.Point2Channel(t, context=ctx) for t in POINT_TOPICS}
    notes = channels.ImageAnnotationsChannel(ANNOTATIONS_TOPIC, context=ctx)
    jsons = {t: json_channel(ctx, t) for t in JSON_TOPICS}
    calibration = tf = None
    if camera is not None:
        calibration = channels.CameraCalibrationChannel(CALIBRATION_TOPIC, context=ctx)
        tf = channels.FrameTransformsChannel(TF_TOPIC, context=ctx)
    return RunChannels(points, notes, jsons, calibration, tf, camera)


def camera_messages(camera: Camera, stamp: Any) -> tuple[Any, Any]:
    """The camera's ``foxglove.CameraCalibration`` (eq. 2: a pinhole without distortion,
    so D is zero, ``plumb_bob``) and its pose on the floor as ``foxglove.FrameTransforms``
    (floor -> camera, ``mcap_schemas.camera_pose``)."""
    from foxglove import messages

    i = camera.intrinsics
    K = [float(x) for x in np.asarray(i.K, dtype=float).ravel()]
    P = [K[0], K[1], K[2], 0.0, K[3], K[4], K[5], 0.0, K[6], K[7], K[8], 0.0]
    calibration = messages.CameraCalibration(
        timestamp=stamp, frame_id=CAMERA_FRAME, width=i.width_px, height=i.height_px,
        distortion_model="plumb_bob", D=[0.0] * 5, K=K,
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], P=P)
    (x, y, z), (qx, qy, qz, qw) = camera_pose(camera)
    tf = messages.FrameTransforms(transforms=[messages.FrameTransform(
        timestamp=stamp, parent_frame_id=FLOOR_FRAME, child_frame_id=CAMERA_FRAME,
        translation=messages.Vector3(x=x, y=y, z=z),
        rotation=messages.Quaternion(x=qx, y=qy, z=qz, w=qw))])
    return calibration, tf


def log_run(ch: RunChannels, log: ClosedLoopLog, start_ns: int,
            pace_s: float = 0.0) -> dict[str, int]:
    """Every step's messages on the channels ``ch`` (their context's sinks: an MCAP file,
    a live server), ``pace_s`` of wall clock apart; the messages per topic."""
    from foxglove import messages

    counts = dict.fromkeys([*POINT_TOPICS, ANNOTATIONS_TOPIC, *JSON_TOPICS], 0)
    if ch.camera is not None:
        counts |= {CALIBRATION_TOPIC: 0, TF_TOPIC: 0}
    series = dict(zip(POINT_TOPICS, (log.reference_px, log.process_px, log.measured_px,
                                     log.model_px), strict=True))
    for k in range(len(log.results)):
        t_ns = start_ns + round(1e9 * float(log.t_s[k]))
        stamp = messages.Timestamp(sec=t_ns // 10**9, nsec=t_ns % 10**9)
        for topic, xy in series.items():
            for p in _points(messages, xy[k:k + 1]):
                ch.points[topic].log(p, log_time=t_ns)
                counts[topic] += 1
        ch.notes.log(_annotations(messages, log, k, stamp), log_time=t_ns)
        counts[ANNOTATIONS_TOPIC] += 1
        for topic, row in _rows(log, k).items():
            ch.jsons[topic].log(row, log_time=t_ns)
            counts[topic] += 1
        if ch.camera is not None:
            calibration, tf = camera_messages(ch.camera, stamp)
            ch.calibration.log(calibration, log_time=t_ns)
            ch.tf.log(tf, log_time=t_ns)
            counts[CALIBRATION_TOPIC] += 1
            counts[TF_TOPIC] += 1
        if pace_s > 0:
            time.sleep(pace_s)
    return counts
