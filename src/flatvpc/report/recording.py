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

from flatvpc.models.camera import Camera
from flatvpc.realtime.loop import LogRow, PeriodRecord
from flatvpc.report.mcap_log import (
    CALIBRATION_TOPIC,
    LIVE_HOST,
    TF_TOPIC,
    camera_messages,
    json_channel,
    start_live_server,
    stop_live_server,
    strict_number,
)
from flatvpc.report.mcap_schemas import MODELS
from flatvpc.report.readback import (
    CheckedFile,
    check_mcap,
    check_mp4,
    checked_mcap,
    failed,
    quiet_sdk,
)
from flatvpc.report.video import (
    BGR_BLUE,
    BGR_GREEN,
    BGR_ORANGE,
    BGR_RED,
    REALTIME_X264,
    H264Writer,
    check_frame_size,
)

LIVE_PORT = 8765
#: the fields of a realtime MCAP's commands (``mcap_schemas.Command``)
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
                 live_port: int = LIVE_PORT, camera: Camera | None = None,
                 mcap_profile: str = "foxglove") -> None:
        self.out, self.fps, self.video, self.live_port = out, 1.0 / Te_s, video, live_port
        self.camera = camera  # its calibration and pose are logged each period
        self._ros2: Any = None  # --mcap-profile ros2: the ROS 2 writer (mcap_ros2)
        self._video: H264Writer | None = None
        self.frames = 0
        self._server: Any = None
        self._mcap: Any = None
        self._mcap_file: CheckedFile | None = None
        self._close_mcap: Any = None
        self._counts: dict[str, int] = {}
        self._channels: dict[str, Any] = {}
        self.failures: list[str] = []
        self.live_address: str | None = None
        if mcap and mcap_profile == "ros2":
            self._open_ros2()
            mcap = False
        if mcap or live:
            self._open_foxglove(mcap, live)

    def _open_ros2(self) -> None:
        """``run.mcap`` in the ROS 2 profile: its own writer, beside a live view's context."""
        from flatvpc.report.mcap_ros2 import Ros2Mcap

        self._mcap_file, self._close_mcap = checked_mcap(self.out / "run.mcap")
        self._ros2 = Ros2Mcap(self._mcap_file)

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
            "/loop/period": json_channel(ctx, "/loop/period"),
            "/controller/command": json_channel(ctx, "/controller/command"),
        }
        if self.camera is not None:
            self._channels[CALIBRATION_TOPIC] = channels.CameraCalibrationChannel(
                CALIBRATION_TOPIC, context=ctx)
            self._channels[TF_TOPIC] = channels.FrameTransformsChannel(TF_TOPIC, context=ctx)
        self._counts = dict.fromkeys(self._channels, 0)

    def __call__(self, record: PeriodRecord) -> None:
        if record.image is not None and self.video:
            try:
                self._write_video(annotate(record.image, record))
            except Exception as exc:  # the recording, not the run
                self._drop_video(exc)
        t_ns = time.time_ns()
        if self._channels:
            with quiet_sdk():
                self._log(record, t_ns)
        if self._ros2 is not None:
            try:
                self._log_ros2(record, t_ns)
            except Exception as exc:  # the recording, not the run
                self._drop_mcap(exc)
        if self._mcap_file is not None and self._mcap_file.error is not None:
            self._drop_mcap(self._mcap_file.error)

    def _log_ros2(self, record: PeriodRecord, t_ns: int) -> None:
        """The period as ROS 2 messages (``mcap_ros2``' table)."""
        import cv2

        from flatvpc.report import mcap_ros2 as R

        out, row = self._ros2, record.row
        if record.image is not None:
            ok, jpeg = cv2.imencode(".jpg", record.image, [cv2.IMWRITE_JPEG_QUALITY, 80])
            if ok:
                out.write("/camera/image/compressed", R.JPEG, out.jpeg(t_ns, jpeg.tobytes()), t_ns)
        for topic, (u, v) in (("/image/measured", (row["meas_u_px"], row["meas_v_px"])),
                              ("/image/reference", (row["ref_u_px"], row["ref_v_px"]))):
            if math.isfinite(u) and math.isfinite(v):
                out.write(topic, R.POINT, out.point(t_ns, u, v), t_ns)
        out.write("/controller/command", R.TWIST,
                  out.twist(t_ns, row["v_cmd_mps"], row["w_cmd_radps"]), t_ns)
        out.write("/controller/command_executed", R.TWIST,
                  out.twist(t_ns, row["v_exec_mps"], row["w_exec_radps"]), t_ns)
        out.write("/loop/period", R.DIAGNOSTICS, out.diagnostics(
            t_ns, "flatvpc/period", str(row["mode"]), self._period(row)), t_ns)
        out.camera(t_ns, self.camera)

    @staticmethod
    def _period(row: LogRow) -> dict[str, Any]:
        """The period's ``/loop/period`` message, checked against its model."""
        err = math.hypot(row["ref_u_px"] - row["meas_u_px"], row["ref_v_px"] - row["meas_v_px"])
        return MODELS["/loop/period"].model_validate({
            "k": row["k"], "latency_ms": strict_number(row["latency_ms"]),
            "lateness_ms": strict_number(row["lateness_ms"]), "overrun": row["overrun"],
            "error_px": strict_number(err),
            "link_ok": int(math.isfinite(row["v_exec_mps"]))}).model_dump()

    def _write_video(self, frame: NDArray[np.uint8]) -> None:
        if self._video is None:
            h, w = frame.shape[:2]
            check_frame_size((w, h), "--video", "the camera's frame")
            self._video = H264Writer(self.out / "video.mp4", self.fps, REALTIME_X264)
        self._video.write(frame)
        self.frames += 1

    def _drop_video(self, exc: BaseException) -> None:
        """The video stops here, its file removed, the failure kept."""
        self.video = False
        if self._video is not None:
            self._video.abort()
            self._video = None
        with contextlib.suppress(OSError):
            (self.out / "video.mp4").unlink()
        self.failures.append(str(failed("--video", self.out / "video.mp4", exc)))

    def _drop_mcap(self, exc: BaseException) -> None:
        """The MCAP stops here (the live view goes on), its file removed, the failure kept."""
        writer, close, fh = self._mcap, self._close_mcap, self._mcap_file
        self._mcap = self._mcap_file = self._close_mcap = self._ros2 = None
        if writer is not None and close is not None:
            with contextlib.suppress(Exception):
                close(writer)
        if fh is not None:  # the ROS 2 writer's file (the SDK's closes with its writer)
            fh.close()
        with contextlib.suppress(OSError):
            (self.out / "run.mcap").unlink()
        self.failures.append(str(failed("--mcap", self.out / "run.mcap", exc)))

    def _close_ros2(self) -> None:
        """Finish the ROS 2 MCAP and read it back (a failure dropped as during the run)."""
        writer, fh, self._ros2 = self._ros2, self._mcap_file, None
        if fh is None:
            return
        try:
            writer.close()
            fh.close()
            if fh.error is not None:
                raise fh.error
            self._mcap_file = self._close_mcap = None
            check_mcap(self.out / "run.mcap", writer.counts)
        except Exception as exc:  # a full disk at the last chunk, a file cut short
            self._drop_mcap(exc)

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
        ch["/loop/period"].log(self._period(row), log_time=t_ns)
        ch["/controller/command"].log(MODELS["/controller/command"].model_validate(dict(zip(
            COMMAND_FIELDS, map(strict_number, (row["v_cmd_mps"], row["w_cmd_radps"],
                                                row["v_exec_mps"], row["w_exec_radps"])),
            strict=True))).model_dump(), log_time=t_ns)
        for topic in ("/image/annotations", "/loop/period", "/controller/command"):
            self._counts[topic] += 1
        if self.camera is not None:
            calibration, tf = camera_messages(self.camera, stamp)
            ch[CALIBRATION_TOPIC].log(calibration, log_time=t_ns)
            ch[TF_TOPIC].log(tf, log_time=t_ns)
            self._counts[CALIBRATION_TOPIC] += 1
            self._counts[TF_TOPIC] += 1

    def close(self, interrupted: Callable[[], bool] = lambda: False) -> None:
        """Finish the video and the MCAP and read them back (a failure is dropped like one
        during the run), then stop the live server: at most ``LIVE_STOP_DEADLINE_S``, and
        not at all once ``interrupted()`` (a viewer that stopped reading never holds the
        command, nor its signals)."""
        if self._video is not None:
            try:
                self._video.close()
                check_mp4(self.out / "video.mp4", self.frames, self._video.size)
                self._video = None
            except Exception as exc:  # a full disk at the index, a file cut short
                self._drop_video(exc)
        if self._ros2 is not None and self._mcap_file is not None:
            self._close_ros2()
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
