"""One campaign command per output folder: an exclusive ``flock`` on the folder's marker.

Two commands on one ``--out`` would both plan the same missing runs and each rename its
own ``results.parquet`` over the other's: most finished runs would be lost. The lock is an
advisory ``fcntl.flock`` on the marker file (``.flatvpc-output``), which every campaign
folder has from the moment it appears. The operating system releases it when the process
ends, however it ends (a crash, SIGKILL): a lock is never left stale, and nothing has to
be cleaned up.

The folder's creation (or its replacement with ``--overwrite``) is serialised by a short
lock on the parent folder, and a new folder's marker is locked before the folder is
renamed into place, so that no second command can open it between its appearance and its
lock. A command that finds the folder locked is refused at once (``OutputError``, one line
naming ``--out``); it never waits.
"""

from __future__ import annotations

import contextlib
import errno
import os
import time
from collections.abc import Iterator
from pathlib import Path

from flatvpc.report.atomic import MARKER, OutputError

try:
    import fcntl
except ImportError:  # not POSIX: no lock (documented); everything else works the same
    fcntl = None  # type: ignore[assignment]

#: How long a command waits for another one to finish creating the same folder (seconds):
#: that takes milliseconds, so the wait only ends early when a command is stuck (stopped).
PARENT_WAIT_S = 10.0
_POLL_S = 0.05


def _try_flock(fd: int) -> bool:
    """An exclusive lock on ``fd`` now, or False when another process holds one."""
    if fcntl is None:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        raise
    return True


def in_use(folder: Path, option: str = "--out") -> OutputError:
    """The error of a folder another campaign command holds."""
    return OutputError(f"{option}: {folder} is in use by another flatvpc campaign command (two "
                       "commands on one folder would overwrite each other's runs): wait for it "
                       "to end, or choose another folder")


class FolderLock:
    """An exclusive lock on a campaign folder's marker, held until ``release()`` (or until
    the process ends). ``acquire(folder)`` takes the lock of an existing folder;
    ``adopt(marker)`` that of a new folder's marker before the folder is renamed in."""

    def __init__(self) -> None:
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def _take(self, marker: Path, folder: Path, option: str) -> None:
        try:
            fd = os.open(marker, os.O_RDONLY | os.O_CLOEXEC)
        except OSError as exc:
            raise OutputError(f"{option}: {folder}: {exc.strerror or exc}") from None
        try:
            if not _try_flock(fd):
                raise in_use(folder, option)
        except BaseException:
            os.close(fd)
            raise
        self.release()
        self._fd = fd

    def acquire(self, folder: Path, option: str = "--out") -> None:
        """Lock the marker of ``folder`` (which has one); refused if another holds it."""
        self._take(folder / MARKER, folder, option)

    def adopt(self, marker: Path, folder: Path, option: str = "--out") -> None:
        """Lock a new folder's marker (in its temporary place): the lock goes with the file
        when the folder is renamed."""
        self._take(marker, folder, option)

    def still_names(self, folder: Path) -> bool:
        """Whether ``folder``'s marker is still the locked file (not replaced meanwhile)."""
        if self._fd is None:
            return False
        try:
            here, locked = os.stat(folder / MARKER), os.fstat(self._fd)
        except OSError:
            return False
        return (here.st_dev, here.st_ino) == (locked.st_dev, locked.st_ino)

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)  # closing the last descriptor releases the flock


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


@contextlib.contextmanager
def parent_lock(folder: Path, option: str = "--out") -> Iterator[None]:
    """Serialise the opening of ``folder`` among campaign commands: a lock on its nearest
    existing parent folder (nothing is created here), held for the milliseconds of a check
    and a rename. Taken again when that parent changed while waiting (another command made
    the missing parents meanwhile)."""
    deadline = time.monotonic() + PARENT_WAIT_S
    while True:
        parent = _nearest_existing(folder.absolute().parent)
        try:
            fd = os.open(parent, os.O_RDONLY | os.O_CLOEXEC)
        except OSError as exc:
            raise OutputError(f"{option}: {folder}: {exc.strerror or exc}") from None
        try:
            while not _try_flock(fd):
                if time.monotonic() > deadline:
                    raise in_use(folder, option)
                time.sleep(_POLL_S)
            if _nearest_existing(folder.absolute().parent) == parent:
                yield
                return
        finally:
            os.close(fd)
