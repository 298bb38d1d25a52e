"""A video of a closed-loop run's image plane: at each step the image bounds, the
forbidden areas, the reference (the whole path faint, the horizon ahead dashed), the
robot's past path, the predicted horizon and the robot, with the time, the error and the
command overlaid. The frames are drawn with OpenCV; the MP4 is H.264 through PyAV (both
the realtime extra: PyAV's wheels ship ffmpeg), the GIF goes through Pillow
(matplotlib's own dependency): no encoder of ours. Each file is read back once
written (``readback``), and the sizes are checked before the run: a frame too big to
encode, or a GIF too long to hold, is refused up front in one line naming the option.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from flatvpc.control.forbidden import ForbiddenArea
from flatvpc.models.camera import Camera
from flatvpc.report.readback import check_gif, check_mp4, open_recording
from flatvpc.sim.closed_loop import ClosedLoopLog

Frame = NDArray[np.uint8]  # (H, W, 3) BGR
MARGIN_PX = 40  # around the image, so that points just outside it are seen
#: The longest side (px) of a video frame: H.264's highest levels stop at 8192, and a
#: frame that big already takes 200 MB to draw; a 4K camera with its margin fits.
MAX_FRAME_SIDE_PX = 4096
#: A GIF's frames are at most this wide (for a README or a slide).
GIF_WIDTH_PX = 480
#: The most pixels of a GIF, all its frames together: Pillow keeps every frame until the
#: file is written (about 2.3 bytes a pixel), so this bounds its memory near 500 MB, about
#: 110 s of a 640x480 camera at 10 frames a second.
GIF_MAX_PIXELS = 200_000_000
BGR_RED, BGR_BLUE, BGR_GREEN, BGR_ORANGE = (40, 39, 214), (180, 119, 31), (44, 160, 44), (14, 127, 255)


def canvas_size(camera: Camera) -> tuple[int, int]:
    """The (width, height) of the frames ``frames`` draws for ``camera``: its image and
    the margin around it."""
    i = camera.intrinsics
    return i.width_px + 2 * MARGIN_PX, i.height_px + 2 * MARGIN_PX


def check_frame_size(size_px: tuple[int, int], option: str,
                     what: str = "the image plane's frame") -> None:
    """Refuse, before anything runs, a frame too big to encode or to hold in memory
    (``ValueError``: one line naming ``option``)."""
    w, h = size_px
    if max(w, h) > MAX_FRAME_SIDE_PX:
        raise ValueError(f"{option}: {what}, {w}x{h} px, is larger than a video frame may be "
                         f"(at most {MAX_FRAME_SIDE_PX} px a side)")


def gif_size(size_px: tuple[int, int], width_px: int = GIF_WIDTH_PX) -> tuple[int, int]:
    """The size of a GIF frame made from a frame of ``size_px``."""
    w, h = size_px
    return (w, h) if w <= width_px else (width_px, max(1, round(h * width_px / w)))


def check_gif_length(frames: int, size_px: tuple[int, int], option: str = "--gif") -> None:
    """Refuse, before anything runs, a GIF whose frames would not fit ``GIF_MAX_PIXELS``
    (``ValueError``: one line naming ``option``), rather than run out of memory after the
    whole simulation."""
    gw, gh = gif_size(size_px)
    if frames * gw * gh > GIF_MAX_PIXELS:
        raise ValueError(f"{option}: {frames} frames of {gw}x{gh} px are too many for a GIF "
                         f"(at most about {GIF_MAX_PIXELS // (gw * gh)}, "
                         f"{GIF_MAX_PIXELS / 1e6:g} Mpx in all): use --video for a run this "
                         "long, or shorten it")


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


#: x264's speed for ``run --video`` (offline: the smaller file) and for the realtime
#: recorder (each frame encoded in the period's tail, on one thread, none held back).
OFFLINE_X264 = {"preset": "veryfast", "crf": "23"}
REALTIME_X264 = {"preset": "ultrafast", "tune": "zerolatency", "threads": "1", "crf": "23"}


def even(frame: Frame) -> Frame:
    """``frame`` with its last row and column repeated where its height or width is odd:
    yuv420p, the only chroma format every browser decodes, halves both."""
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


class H264Writer:
    """An MP4 of H.264 (yuv420p, the index first: ``+faststart``) through PyAV, which
    plays in a browser, on GitHub and in chat previews (OpenCV's MPEG-4 Part 2 did not).
    Frames (BGR) are written one at a time; the file is opened at the first, through
    ``open_recording`` (so that a write error is ours to see). ``close`` finishes it,
    ``abort`` gives it up without a word (the caller removes it)."""

    def __init__(self, path: Path, fps: float, x264: dict[str, str] = OFFLINE_X264) -> None:
        self.path, self.x264 = path, x264
        self.rate = Fraction(fps).limit_denominator(1001)
        self.frames = 0
        self.size = (0, 0)  # (w, h) as written: even
        self._fh: IO[bytes] | None = None
        self._container: Any = None
        self._stream: Any = None

    def _open(self, frame: Frame) -> None:
        import av

        self.size = (frame.shape[1], frame.shape[0])
        self._fh = open_recording(self.path)
        self._container = av.open(self._fh, "w", format="mp4",
                                  container_options={"movflags": "+faststart"})
        self._stream = self._container.add_stream("libx264", rate=self.rate)
        self._stream.width, self._stream.height = self.size
        self._stream.pix_fmt = "yuv420p"
        self._stream.options = dict(self.x264)

    def write(self, frame: Frame) -> None:
        import av

        frame = even(frame)
        if self._container is None:
            self._open(frame)
        image = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="bgr24")
        image.pts = self.frames
        for packet in self._stream.encode(image):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        """The frames the encoder still holds, the index, the file closed (its errors
        raised)."""
        if self._container is None:
            return
        container, fh, self._container = self._container, self._fh, None
        try:
            for packet in self._stream.encode():
                container.mux(packet)
            container.close()
        except BaseException:
            _quietly_close(container, fh)
            raise
        assert fh is not None
        fh.close()

    def abort(self) -> None:
        """The file closed as it is, any error of the encoder or the disk dropped."""
        container, self._container = self._container, None
        if container is not None:
            _quietly_close(container, self._fh)


def _quietly_close(container: Any, fh: IO[bytes] | None) -> None:
    """A container whose file failed: closed without raising a second error."""
    with contextlib.suppress(Exception):
        container.close()
    if fh is not None:
        with contextlib.suppress(OSError):
            fh.close()


def write_mp4(path: Path, stream: Iterator[Frame], fps: float, option: str = "--video") -> int:
    """The frames as an H.264 MP4 (``H264Writer``), read back (``readback.check_mp4``:
    the codec, the frame count, the first and last frames); how many were written."""
    writer = H264Writer(path, fps)
    try:
        for frame in stream:
            writer.write(frame)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    if writer.frames:
        check_mp4(path, writer.frames, writer.size, option)
    return writer.frames


def write_gif(path: Path, stream: Iterator[Frame], fps: float,
              width_px: int = GIF_WIDTH_PX) -> int:
    """The frames as a looping GIF at most ``width_px`` wide (for a README or a slide),
    read back; how many were written. Pillow holds every frame until the file is written:
    ``check_gif_length`` bounds them before the run."""
    from PIL import Image

    images = []
    for frame in stream:
        img = Image.fromarray(frame[:, :, ::-1])
        if img.width > width_px:
            img = img.resize(gif_size((img.width, img.height), width_px))
        images.append(img.convert("P", palette=Image.Palette.ADAPTIVE, colors=64))
    if images:
        with open_recording(path) as fh:
            images[0].save(fh, "GIF", save_all=True, append_images=images[1:],
                           duration=round(1000 / fps), loop=0, optimize=True)
        check_gif(path, len(images))
    return len(images)
