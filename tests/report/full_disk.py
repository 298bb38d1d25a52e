"""A disk that fills up, injected where a recording meets the file system: the MCAP
writer's file, the GIF's file and OpenCV's video writer (which writes from C, so its file
is cut short when it is closed, as a full disk leaves it: the index never written)."""

from __future__ import annotations

import errno
import io
import os
from pathlib import Path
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
    """Every MP4 OpenCV writes is cut to half its size when released."""
    import cv2

    real = cv2.VideoWriter

    class Truncated:
        fourcc = staticmethod(real.fourcc)

        def __init__(self, path: str, *args: Any) -> None:
            self._path, self._w = Path(path), real(path, *args)

        def isOpened(self) -> bool:
            return bool(self._w.isOpened())

        def write(self, frame: Any) -> None:
            self._w.write(frame)

        def release(self) -> None:
            self._w.release()
            if self._path.exists():
                os.truncate(self._path, self._path.stat().st_size // 2)

    monkeypatch.setattr(cv2, "VideoWriter", Truncated)
