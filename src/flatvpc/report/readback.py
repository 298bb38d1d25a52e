"""Recordings (``--video``, ``--gif``, ``--mcap``) read back before the output folder is
renamed into place.

The writers cannot be trusted to say that a file is whole: an MP4 cut short by a full disk
can lose its frames or its index (unplayable), and the
Foxglove SDK reports an MCAP write failure as a log line per message. So each recording is
written, then opened with an independent reader and its frames or messages counted; one
that falls short is a ``RecordingError``: one line naming the option and the file. The
caller removes the file (a broken recording is never left beside good outputs, and its
space is given back to the log) and keeps the run's own outputs.
"""

from __future__ import annotations

import collections
import contextlib
import logging
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any


class RecordingError(Exception):
    """A recording that could not be made: one line naming its option and file."""


def open_recording(path: Path) -> IO[bytes]:
    """The file a recording is written to (one place, so that the errors of its writes are
    ours to see, not the SDK's)."""
    return path.open("wb")


def reason(exc: BaseException) -> str:
    """Why a recording failed, in a few words (an ``OSError``'s own text: "No space left on
    device")."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    if isinstance(exc, MemoryError):
        return "out of memory"
    return " ".join(str(exc).split()) or type(exc).__name__


def failed(option: str, path: Path, exc: BaseException) -> RecordingError:
    """The one line of a recording that could not be written."""
    if isinstance(exc, RecordingError):
        return exc
    return RecordingError(f"{option}: {path.name} could not be written ({reason(exc)})")


def record(option: str, path: Path, write: Callable[[], object]) -> str | None:
    """Run ``write`` (which writes ``path`` and reads it back); None when it did, else the
    failure's line, ``path`` removed. Interruptions pass through: a signal still ends the
    command."""
    try:
        write()
    except Exception as exc:  # any failure of a recording: the run's outputs are kept
        with contextlib.suppress(OSError):
            path.unlink()
        return str(failed(option, path, exc))
    return None


class CheckedFile:
    """A binary file that keeps the first ``OSError`` its writes raised, for the SDK's MCAP
    writer (which turns it into "attempted another write after a write method failed")."""

    def __init__(self, fh: IO[bytes]) -> None:
        self._fh = fh
        self.error: OSError | None = None

    def write(self, data: bytes | bytearray) -> int:
        try:
            return self._fh.write(data)
        except OSError as exc:
            self.error = self.error or exc
            raise

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._fh.seek(offset, whence)

    def tell(self) -> int:
        return self._fh.tell()

    def flush(self) -> None:
        try:
            self._fh.flush()
        except OSError as exc:
            self.error = self.error or exc
            raise

    def close(self) -> None:
        try:
            self._fh.close()
        except OSError as exc:  # the last buffered bytes did not fit
            self.error = self.error or exc


@contextlib.contextmanager
def quiet_sdk() -> Iterator[None]:
    """The Foxglove SDK's warnings kept off the terminal (a failed MCAP write is one per
    message logged); the failure itself is reported once, by the recording."""
    logger = logging.getLogger("foxglove")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def check_mp4(path: Path, frames: int, size_px: tuple[int, int], option: str = "--video") -> None:
    """``path`` opens (PyAV) as an H.264 video of ``frames`` frames of ``size_px`` (w, h),
    its first and last frames decoded; else a ``RecordingError``. The packets are counted
    without decoding them, and only the last one's group is decoded: a long run's check
    stays short."""
    import av

    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            _check_h264(stream, option, path)
            first = next(container.decode(stream), None)
            container.seek(0, stream=stream)
            count, last_pts = _count_packets(container, stream)
            if count != frames:
                raise RecordingError(f"{option}: {path.name} holds {count} of the {frames} "
                                     "frames written")
            _check_frame(first, 0, size_px, option, path)
            _check_frame(_last_frame(container, stream, last_pts), frames - 1, size_px,
                         option, path)
    except (av.FFmpegError, OSError, IndexError, ValueError) as exc:
        why = getattr(exc, "strerror", None) or reason(exc)  # ffmpeg's words, not the path
        raise RecordingError(f"{option}: {path.name} cannot be read back ({why}: truncated, "
                             "a full disk?)") from None


def _check_h264(stream: Any, option: str, path: Path) -> None:
    """The browsers' codec, and the one chroma format they all decode."""
    name, pix_fmt = stream.codec_context.name, stream.codec_context.pix_fmt
    if name != "h264" or pix_fmt != "yuv420p":
        raise RecordingError(f"{option}: {path.name} is {name} {pix_fmt}, not h264 yuv420p")


def _count_packets(container: Any, stream: Any) -> tuple[int, int | None]:
    """The video's packets (demuxed, not decoded) and the last one's time stamp."""
    count, last = 0, None
    for packet in container.demux(stream):
        if packet.size:  # the empty packet that ends the demux is none of the frames
            count += 1
            last = packet.pts if last is None or packet.pts is None else max(last, packet.pts)
    return count, last


def _last_frame(container: Any, stream: Any, last_pts: int | None) -> Any:
    """The video's last frame: decoded from the key frame before it."""
    if last_pts is None:
        return None
    container.seek(last_pts, stream=stream, backward=True)
    last = collections.deque(container.decode(stream), maxlen=1)
    return last[0] if last else None


def _check_frame(frame: Any, index: int, size_px: tuple[int, int], option: str,
                 path: Path) -> None:
    if frame is None or (frame.width, frame.height) != size_px:
        raise RecordingError(f"{option}: {path.name}: frame {index} cannot be decoded")


def check_gif(path: Path, frames: int, option: str = "--gif") -> None:
    """``path`` opens as a GIF of at most ``frames`` frames (Pillow merges identical
    consecutive ones), its last frame decoded; else a ``RecordingError``."""
    from PIL import Image

    try:
        with Image.open(path) as gif:
            count = int(getattr(gif, "n_frames", 1))
            gif.seek(count - 1)
            gif.load()
    except (OSError, ValueError, EOFError, SyntaxError) as exc:
        raise RecordingError(f"{option}: {path.name} cannot be read back ({reason(exc)})") from None
    if not 0 < count <= frames:
        raise RecordingError(f"{option}: {path.name} holds {count} frames, {frames} were written")


def check_mcap(path: Path, counts: dict[str, int], option: str = "--mcap") -> None:
    """``path`` opens as an MCAP whose summary counts ``counts`` messages per topic (topics
    with none may be absent); else a ``RecordingError``."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception as exc:  # the mcap reader's own errors for a cut file are many
        raise RecordingError(f"{option}: {path.name} cannot be read back ({reason(exc)})") from None
    if summary is None or summary.statistics is None:
        raise RecordingError(f"{option}: {path.name} has no summary (truncated: a full disk?)")
    found = {c.topic: summary.statistics.channel_message_counts.get(c.id, 0)
             for c in summary.channels.values()}
    for topic, n in counts.items():
        if found.get(topic, 0) != n:
            raise RecordingError(f"{option}: {path.name} holds {found.get(topic, 0)} of the {n} "
                                 f"messages logged on {topic}")


def checked_mcap(path: Path) -> tuple[CheckedFile, Callable[[Any], None]]:
    """The file of an MCAP and the function that closes its SDK writer: the first write
    error, if any, raised as itself (not as the SDK's "a write method failed")."""
    fh = CheckedFile(open_recording(path))

    def close(writer: Any) -> None:
        try:
            with quiet_sdk():
                writer.close()
        except RuntimeError as exc:  # the SDK's FoxgloveError
            fh.close()
            raise fh.error or OSError(str(exc)) from None
        fh.close()
        if fh.error is not None:
            raise fh.error

    return fh, close
