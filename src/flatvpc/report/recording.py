"""Recording a realtime run as it goes: ``--video`` (the camera frames, annotated, as
``video.mp4``), ``--mcap`` (``run.mcap``: the frames as JPEG ``foxglove.CompressedImage``,
the image points, the predicted horizon as ``foxglove.ImageAnnotations``, the commands and
the period's timing as JSON) and ``--live`` (the same channels served to the Foxglove app
on 127.0.0.1).

Each period is recorded after its command went out, so recording adds to the next
period's work, never to the latency of the command (the summary's overruns say whether
the period still held).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flatvpc.realtime.loop import PeriodRecord
from flatvpc.report.mcap_log import (
    LIVE_HOST,
    json_channel,
    start_live_server,
    stop_live_server,
    strict_number,
)
from flatvpc.report.readback import (
    CheckedFile,
    RecordingError,
    check_mcap,
    check_mp4,
    checked_mcap,
    failed,
    quiet_sdk,
)
from flatvpc.report.video import BGR_BLUE, BGR_GREEN, BGR_ORANGE, BGR_RED, check_frame_size

LIVE_PORT = 8765
#: JSON topics of a realtime MCAP and their fields
PERIOD_FIELDS = ("k", "latency_ms", "lateness_ms", "overrun", "error_px", "link_ok")
COMMAND_FIELDS = ("v_mps", "w_radps", "v_exec_mps", "w_exec_radps")


def annotate(image: NDArray[np.uint8], record: PeriodRecord) -> NDArray[np.uint8]:
    """A copy of the camera frame with the reference point, the detection, the predicted
    horizon and the period's numbers drawn on it (ideal pinhole pixels, as the controller
    sees them)."""
    import cv2

    colour = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    out: NDArray[np.uint8] = np.array(colour, dtype=np.uint8, copy=True)
    row = record.row
    horizon = record.predicted_uv_px[np.all(np.isfinite(record.predicted_uv_px), axis=1)]
    if horizon.size:
        pts = np.round(horizon).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], False, BGR_ORANGE, 2, cv2.LINE_AA)
    for (u, v), color, r in (((row["ref_u_px"], row["ref_v_px"]), BGR_RED, 6),
                             ((row["meas_u_px"], row["meas_v_px"]), BGR_GREEN, 5)):
        if math.isfinite(u) and math.isfinite(v):
            cv2.circle(out, (round(u), round(v)), r, color, 2, cv2.LINE_AA)
    link = "link ok" if math.isfinite(row["v_exec_mps"]) else "LINK DOWN"
    text = (f"k {row['k']}  t {row['t_s']:.1f} s  latency {row['latency_ms']:.1f} ms  "
            f"v {row['v_cmd_mps']:+.3f} w {row['w_cmd_radps']:+.2f}  {row['mode']}  {link}")
    cv2.rectangle(out, (0, 0), (out.shape[1], 28), (0, 0, 0), -1)  # a band the text reads on
    cv2.putText(out, text, (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)
    cv2.putText(out, "red: reference  green: detection  orange: predicted horizon",
                (8, out.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, BGR_BLUE, 1,
                cv2.LINE_AA)
    return out


class RealtimeRecorder:
    """The recording sinks of one realtime run (``out``: the run's folder, being written).

    A recording never ends the run: a sink whose write fails (a full disk) is dropped at
    once, its file removed (its space given back to the log), and the failure kept as one
    line in ``failures``; at ``close`` each file is read back (``readback``) before the
    folder is renamed. The loop, the stop and the log go on as without it."""

    def __init__(self, out: Path, Te_s: float, video: bool, mcap: bool, live: bool,
                 live_port: int = LIVE_PORT) -> None:
        self.out, self.fps, self.video, self.live_port = out, 1.0 / Te_s, video, live_port
        self._video: Any = None
        self._video_size = (0, 0)
        self.frames = 0
        self._server: Any = None
        self._mcap: Any = None
        self._mcap_file: CheckedFile | None = None
        self._close_mcap: Any = None
        self._counts: dict[str, int] = {}
        self._channels: dict[str, Any] = {}
        self.failures: list[str] = []
        self.live_address: str | None = None
        if mcap or live:
            self._open_foxglove(mcap, live)

    def _open_foxglove(self, mcap: bool, live: bool) -> None:
        import foxglove
        from foxglove import channels

        ctx = self._context = foxglove.Context()  # kept: the channels and sinks meet in it
        if mcap:
            self._mcap_file, self._close_mcap = checked_mcap(self.out / "run.mcap")
            self._mcap = foxglove.open_mcap(self._mcap_file, context=ctx)
        if live:
            self._server = start_live_server(self.live_port, ctx)
            self.live_address = f"ws://{LIVE_HOST}:{self._server.port}"
        self._channels = {
            "/camera/image": channels.CompressedImageChannel("/camera/image", context=ctx),
            "/image/measured": channels.Point2Channel("/image/measured", context=ctx),
            "/image/reference": channels.Point2Channel("/image/reference", context=ctx),
            "/image/annotations": channels.ImageAnnotationsChannel("/image/annotations",
                                                                   context=ctx),
            "/loop/period": json_channel(ctx, "/loop/period", PERIOD_FIELDS),
            "/controller/command": json_channel(ctx, "/controller/command", COMMAND_FIELDS),
        }
        self._counts = dict.fromkeys(self._channels, 0)

    def __call__(self, record: PeriodRecord) -> None:
        if record.image is not None and self.video:
            try:
                self._write_video(annotate(record.image, record))
            except Exception as exc:  # the recording, not the run
                self._drop_video(exc)
        if self._channels:
            with quiet_sdk():
                self._log(record, time.time_ns())
            if self._mcap_file is not None and self._mcap_file.error is not None:
                self._drop_mcap(self._mcap_file.error)

    def _write_video(self, frame: NDArray[np.uint8]) -> None:
        import cv2

        if self._video is None:
            h, w = frame.shape[:2]
            check_frame_size((w, h), "--video", "the camera's frame")
            self._video_size = (w, h)
            self._video = cv2.VideoWriter(str(self.out / "video.mp4"),
                                          cv2.VideoWriter.fourcc(*"mp4v"), self.fps, (w, h))
            if not self._video.isOpened():
                raise RecordingError("--video: video.mp4: OpenCV cannot write an MP4 here")
        self._video.write(frame)
        self.frames += 1

    def _drop_video(self, exc: BaseException) -> None:
        """The video stops here, its file removed, the failure kept."""
        self.video = False
        if self._video is not None:
            self._video.release()
            self._video = None
        with contextlib.suppress(OSError):
            (self.out / "video.mp4").unlink()
        self.failures.append(str(failed("--video", self.out / "video.mp4", exc)))

    def _drop_mcap(self, exc: BaseException) -> None:
        """The MCAP stops here (the live view goes on), its file removed, the failure kept."""
        writer, close = self._mcap, self._close_mcap
        self._mcap = self._mcap_file = self._close_mcap = None
        if writer is not None and close is not None:
            with contextlib.suppress(Exception):
                close(writer)
        with contextlib.suppress(OSError):
            (self.out / "run.mcap").unlink()
        self.failures.append(str(failed("--mcap", self.out / "run.mcap", exc)))

    def _log(self, record: PeriodRecord, t_ns: int) -> None:
        import cv2
        from foxglove import messages

        row, ch = record.row, self._channels
        stamp = messages.Timestamp(sec=t_ns // 10**9, nsec=t_ns % 10**9)
        if record.image is not None:
            ok, jpeg = cv2.imencode(".jpg", record.image, [cv2.IMWRITE_JPEG_QUALITY, 80])
            if ok:
                ch["/camera/image"].log(messages.CompressedImage(
                    timestamp=stamp, frame_id="camera", data=jpeg.tobytes(), format="jpeg"),
                    log_time=t_ns)
                self._counts["/camera/image"] += 1
        for topic, (u, v) in (("/image/measured", (row["meas_u_px"], row["meas_v_px"])),
                              ("/image/reference", (row["ref_u_px"], row["ref_v_px"]))):
            if math.isfinite(u) and math.isfinite(v):
                ch[topic].log(messages.Point2(x=float(u), y=float(v)), log_time=t_ns)
                self._counts[topic] += 1
        pts = [messages.Point2(x=float(p[0]), y=float(p[1])) for p in record.predicted_uv_px
               if np.all(np.isfinite(p))]
        ch["/image/annotations"].log(messages.ImageAnnotations(points=[messages.PointsAnnotation(
            timestamp=stamp, type=messages.PointsAnnotationType.LineStrip, points=pts,
            thickness=2, outline_color=messages.Color(r=1.0, g=0.5, b=0.05, a=1.0))]),
            log_time=t_ns)
        err = math.hypot(row["ref_u_px"] - row["meas_u_px"], row["ref_v_px"] - row["meas_v_px"])
        ch["/loop/period"].log({"k": row["k"], "latency_ms": strict_number(row["latency_ms"]),
                                "lateness_ms": strict_number(row["lateness_ms"]),
                                "overrun": row["overrun"], "error_px": strict_number(err),
                                "link_ok": int(math.isfinite(row["v_exec_mps"]))},
                               log_time=t_ns)
        ch["/controller/command"].log(dict(zip(COMMAND_FIELDS, map(strict_number, (
            row["v_cmd_mps"], row["w_cmd_radps"], row["v_exec_mps"], row["w_exec_radps"])),
            strict=True)), log_time=t_ns)
        for topic in ("/image/annotations", "/loop/period", "/controller/command"):
            self._counts[topic] += 1

    def close(self, interrupted: Callable[[], bool] = lambda: False) -> None:
        """Finish the video and the MCAP and read them back (a failure is dropped like one
        during the run), then stop the live server: at most ``LIVE_STOP_DEADLINE_S``, and
        not at all once ``interrupted()`` (a viewer that stopped reading never holds the
        command, nor its signals)."""
        if self._video is not None:
            self._video.release()
            self._video = None
            try:
                check_mp4(self.out / "video.mp4", self.frames, self._video_size)
            except RecordingError as exc:
                self._drop_video(exc)
        if self._mcap is not None and self._close_mcap is not None:
            try:
                self._close_mcap(self._mcap)
                self._mcap = None
                check_mcap(self.out / "run.mcap", self._counts)
            except Exception as exc:  # a full disk at the last chunk, a file cut short
                self._mcap = None
                self._drop_mcap(exc)
        if self._server is not None:
            server, self._server = self._server, None
            stop_live_server(server, interrupted)
