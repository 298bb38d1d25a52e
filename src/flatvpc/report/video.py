"""A video of a closed-loop run's image plane: at each step the image bounds, the
forbidden areas, the reference (the whole path faint, the horizon ahead dashed), the
robot's past path, the predicted horizon and the robot, with the time, the error and the
command overlaid. MP4 through ``cv2.VideoWriter`` (the realtime extra), GIF through
Pillow (matplotlib's own dependency): no encoder of ours.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from flatvpc.control.forbidden import ForbiddenArea
from flatvpc.models.camera import Camera
from flatvpc.sim.closed_loop import ClosedLoopLog

Frame = NDArray[np.uint8]  # (H, W, 3) BGR
MARGIN_PX = 40  # around the image, so that points just outside it are seen
BGR_RED, BGR_BLUE, BGR_GREEN, BGR_ORANGE = (40, 39, 214), (180, 119, 31), (44, 160, 44), (14, 127, 255)


def _px(points: NDArray[np.float64]) -> NDArray[np.int32]:
    """Image points (N, 2) as the canvas's integer pixels, shape (N, 1, 2) for cv2."""
    finite = points[np.all(np.isfinite(points), axis=1)]
    return np.round(finite + MARGIN_PX).astype(np.int32).reshape(-1, 1, 2)


def _background(camera: Camera, forbidden: tuple[ForbiddenArea, ...],
                reference_px: NDArray[np.float64]) -> Frame:
    """What every frame shares: the image bounds, the areas, the whole reference (faint)."""
    import cv2

    w, h = camera.intrinsics.width_px, camera.intrinsics.height_px
    frame = np.full((h + 2 * MARGIN_PX, w + 2 * MARGIN_PX, 3), 235, np.uint8)
    cv2.rectangle(frame, (MARGIN_PX, MARGIN_PX), (MARGIN_PX + w, MARGIN_PX + h),
                  (255, 255, 255), -1)
    cv2.rectangle(frame, (MARGIN_PX, MARGIN_PX), (MARGIN_PX + w, MARGIN_PX + h), (0, 0, 0), 2)
    for area in forbidden:
        cv2.fillPoly(frame, [_px(area.outline_px())], (160, 160, 160), cv2.LINE_AA)
        cv2.polylines(frame, [_px(area.outline_px())], True, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.polylines(frame, [_px(reference_px)], False, (190, 190, 240), 1, cv2.LINE_AA)
    return frame


def _dashed(frame: Frame, points: NDArray[np.int32], color: tuple[int, int, int]) -> None:
    """Every other segment of a polyline."""
    import cv2

    for a, b in zip(points[:-1:2], points[1::2], strict=False):
        cv2.line(frame, tuple(int(v) for v in a[0]), tuple(int(v) for v in b[0]), color, 2,
                 cv2.LINE_AA)


def frames(log: ClosedLoopLog, camera: Camera, forbidden: tuple[ForbiddenArea, ...],
           title: str) -> Iterator[Frame]:
    """One frame per step of ``log``."""
    import cv2

    base = _background(camera, forbidden, log.reference_px)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k, res in enumerate(log.results):
        frame = base.copy()
        Np = res.predicted_uv_px.shape[0]
        cv2.polylines(frame, [_px(log.process_px[:k + 1])], False, BGR_BLUE, 2, cv2.LINE_AA)
        horizon = _px(np.vstack((log.model_px[k:k + 1] + res.disturbance_px,
                                 res.predicted_uv_px)))
        cv2.polylines(frame, [horizon], False, BGR_ORANGE, 1, cv2.LINE_AA)
        for p in horizon:
            cv2.circle(frame, tuple(int(v) for v in p[0]), 2, BGR_ORANGE, -1, cv2.LINE_AA)
        _dashed(frame, _px(log.reference_px[k:k + Np + 1]), BGR_RED)  # on top
        robot = _px(log.process_px[k:k + 1])
        if robot.size:
            cv2.circle(frame, tuple(int(v) for v in robot[0, 0]), 6, BGR_BLUE, -1, cv2.LINE_AA)
        text = (f"{title}  t {log.t_s[k]:5.1f} s  error {log.error_px[k]:6.1f} px  "
                f"v {log.u[k, 0]:+.3f} m/s  w {log.u[k, 1]:+.2f} rad/s  {res.status.value}")
        cv2.putText(frame, text, (8, 24), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        legend = "red dashed: reference ahead   blue: robot   orange: predicted horizon"
        cv2.putText(frame, legend, (8, frame.shape[0] - 12), font, 0.45, (60, 60, 60), 1,
                    cv2.LINE_AA)
        yield frame


def write_mp4(path: Path, stream: Iterator[Frame], fps: float) -> int:
    """The frames as an MP4 (``mp4v``); how many were written."""
    import cv2

    writer = None
    n = 0
    try:
        for frame in stream:
            if writer is None:
                h, w = frame.shape[:2]
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
                if not writer.isOpened():
                    raise OSError(f"{path}: OpenCV cannot write an MP4 video here")
            writer.write(frame)
            n += 1
    finally:
        if writer is not None:
            writer.release()
    return n


def write_gif(path: Path, stream: Iterator[Frame], fps: float, width_px: int = 480) -> int:
    """The frames as a looping GIF at most ``width_px`` wide (for a README or a slide);
    how many were written."""
    from PIL import Image

    images = []
    for frame in stream:
        img = Image.fromarray(frame[:, :, ::-1])
        if img.width > width_px:
            img = img.resize((width_px, round(img.height * width_px / img.width)))
        images.append(img.convert("P", palette=Image.Palette.ADAPTIVE, colors=64))
    if images:
        images[0].save(path, save_all=True, append_images=images[1:],
                       duration=round(1000 / fps), loop=0, optimize=True)
    return len(images)
