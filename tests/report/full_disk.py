"""A disk that fills up, injected where a recording meets the file system: the MCAP
writer's file, the GIF's file and the MP4's file; or an MP4 cut short once closed (as a
full disk leaves it: frames lost)."""

from __future__ import annotations

import errno
import io
import os
from typing import Any

import pytest


class FullAfter:
    """A binary file that takes ``limit`` bytes, then raises ``ENOSPC`` on every write."""

    def __init__(self, fh: Any, limit: int) -> None:
        self._fh, self._left = fh, limit

    def write(self, data: bytes) -> int:
        if len(data) > self._left:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._left -= len(data)
        return int(self._fh.write(data))

    def fileno(self) -> int:  # no descriptor: Pillow would write around ``write``
        raise io.UnsupportedOperation("fileno")

    def __getattr__(self, name: str) -> Any:  # seek, tell, flush, close, name
        return getattr(self._fh, name)


def _file(target: Any) -> Any:
    return target if hasattr(target, "write") else open(target, "wb")


def full_mcap(monkeypatch: pytest.MonkeyPatch, limit: int = 4096) -> None:
    """Every MCAP fills the disk after ``limit`` bytes: the file recordings open
    (``readback.open_recording``) is where the disk is met."""
    from flatvpc.report import readback

    real = readback.open_recording
    monkeypatch.setattr(readback, "open_recording",
                        lambda path: FullAfter(real(path), limit))


def full_gif(monkeypatch: pytest.MonkeyPatch, limit: int = 4096) -> None:
    """Every GIF Pillow saves fills the disk after ``limit`` bytes (other images pass)."""
    from PIL import Image

    real = Image.Image.save

    def save(self: Any, fp: Any, format: str | None = None, **params: Any) -> Any:
        name = str(getattr(fp, "name", fp))
        if name.endswith(".gif") or (format or "").upper() == "GIF":
            return real(self, FullAfter(_file(fp), limit), "GIF", **params)
        return real(self, fp, format, **params)

    monkeypatch.setattr(Image.Image, "save", save)


def truncated_video(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every MP4 the H.264 writer finishes is cut to half its size once closed."""
    from flatvpc.report.video import H264Writer

    real = H264Writer.close

    def close(self: H264Writer) -> None:
        real(self)
        if self.path.exists():
            os.truncate(self.path, self.path.stat().st_size // 2)

    monkeypatch.setattr(H264Writer, "close", close)


def full_video(monkeypatch: pytest.MonkeyPatch, limit: int = 4096) -> None:
    """Every MP4 fills the disk after ``limit`` bytes: the file the H.264 writer opens
    (``open_recording``, as ``video`` imports it) is where the disk is met."""
    from flatvpc.report import video

    real = video.open_recording
    monkeypatch.setattr(video, "open_recording", lambda path: FullAfter(real(path), limit))
