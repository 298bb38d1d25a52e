"""Reading user-given files safely: regular files only, bounded in size.

Every reader of a path the user names (a scenario, a reference CSV, a calibration file)
goes through ``check_regular_file`` *before* it opens the path: a FIFO without a writer
would block ``open()`` forever, a device such as ``/dev/zero`` never ends, a directory or
a socket cannot be read. ``open_regular`` then opens without blocking (``O_NONBLOCK``)
and checks the opened file again, so a path swapped for a FIFO in between cannot block
either. Every error is a one-line ``UnusableFileError`` (a ``ValueError``) starting with
the path: ``"{path}: not a regular file (a FIFO)"``.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO

__all__ = ["UnusableFileError", "check_output_file", "check_regular_file", "open_regular",
           "read_bytes_bounded"]


class UnusableFileError(ValueError):
    """A path that cannot be read (or written) as a regular file; one line naming it."""


def _kind(mode: int) -> str:
    """What a non-regular file is, with its article: ``"a FIFO"``, ``"a directory"``..."""
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a file"


def _not_regular(path: Path, mode: int) -> UnusableFileError:
    return UnusableFileError(f"{path}: not a regular file ({_kind(mode)})")


def _os_error(path: Path, what: str, exc: OSError) -> UnusableFileError:
    reason = " ".join(str(exc.strerror or exc).split())
    return UnusableFileError(f"{path}: cannot read the {what} ({reason})")


def _check_what(what: str) -> str:
    if not isinstance(what, str):
        raise TypeError(f"what must be a str, got {type(what).__name__} {what!r}")
    return what


def check_regular_file(path: str | os.PathLike[str], what: str) -> Path:
    """``path`` as a ``Path`` if it names an existing regular file (symbolic links followed),
    else ``UnusableFileError``: ``"{path}: no such {what}"`` for a missing path,
    ``"{path}: not a regular file (a directory)"`` (``a FIFO``, ``a character device``,
    ``a block device``, ``a socket``), ``"{path}: cannot read the {what} (reason)"``.

    Only ``os.stat`` is called: nothing is opened, so nothing can block. ``what`` names the
    file in the messages (``"scenario file"``, ``"plane file"``).
    """
    what = _check_what(what)
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"the {what} path must be a str or a path, got "
                        f"{type(path).__name__} {path!r}")
    p = Path(path)
    if str(path) == "":
        raise UnusableFileError(f"'': an empty path is no {what}")
    try:
        info = os.stat(p)
    except FileNotFoundError:
        raise UnusableFileError(f"{p}: no such {what}") from None
    except OSError as exc:
        raise _os_error(p, what, exc) from None
    except ValueError as exc:  # an embedded NUL byte
        raise UnusableFileError(f"{str(p)!r}: not a usable path ({exc})") from None
    if not stat.S_ISREG(info.st_mode):
        raise _not_regular(p, info.st_mode)
    return p


def open_regular(path: str | os.PathLike[str], what: str) -> BinaryIO:
    """``path`` opened for binary reading, after ``check_regular_file``.

    The path is opened with ``O_NONBLOCK`` (a FIFO put in its place since the check opens at
    once instead of waiting for a writer) and the opened file is checked again with
    ``fstat``; then blocking mode is restored. Errors as ``check_regular_file``'s.
    """
    p = check_regular_file(path, what)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(p, flags)
    except OSError as exc:
        raise _os_error(p, what, exc) from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise _not_regular(p, info.st_mode)
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_bytes_bounded(path: str | os.PathLike[str], max_bytes: int, what: str) -> bytes:
    """The bytes of the regular file ``path``, of at most ``max_bytes``.

    The size is checked before reading (``"{path}: N bytes, larger than the limit of M
    bytes"``) and at most ``max_bytes + 1`` bytes are read (a file that grew meanwhile:
    ``"{path}: larger than the limit of M bytes"``). Errors as ``check_regular_file``'s.
    """
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 0:
        raise ValueError(f"max_bytes must be an integer >= 0, got {max_bytes!r}")
    p = check_regular_file(path, what)
    size = os.stat(p).st_size
    if size > max_bytes:
        raise UnusableFileError(f"{p}: {size} bytes, larger than the limit of {max_bytes} bytes")
    with open_regular(p, what) as fh:
        try:
            raw = fh.read(max_bytes + 1)
        except OSError as exc:
            raise _os_error(p, what, exc) from None
    if len(raw) > max_bytes:
        raise UnusableFileError(f"{p}: larger than the limit of {max_bytes} bytes")
    return raw


def check_output_file(path: str | os.PathLike[str], what: str) -> Path:
    """``path`` as a ``Path`` if a regular file may be written there: it does not exist yet
    or is a regular file. A FIFO (opening it to write would wait for a reader forever), a
    device, a directory or a socket raises ``UnusableFileError`` without opening anything."""
    what = _check_what(what)
    if not isinstance(path, str | os.PathLike) or str(path) == "":
        raise TypeError(f"the {what} path must be a non-empty str or path, got {path!r}")
    p = Path(path)
    try:
        info = os.stat(p)
    except FileNotFoundError:
        return p
    except OSError as exc:
        raise UnusableFileError(f"{p}: cannot write the {what} "
                                f"({' '.join(str(exc.strerror or exc).split())})") from None
    if not stat.S_ISREG(info.st_mode):
        raise _not_regular(p, info.st_mode)
    return p
