"""Atomic outputs: a command's folder (or file) appears whole, or not at all.

Every command writes into a temporary sibling of the folder the user chose
(``.NAME.partial-XXXX`` beside ``NAME``) and renames it into place only once everything is
written. A run that fails or is interrupted leaves the user's folder as it was, and never a
mix of old and new files. An existing non-empty folder is refused unless ``overwrite`` is
given; then the old contents are replaced whole (moved aside, the new folder renamed in,
the old one deleted). JSON goes through ``write_json``: strict, ``null`` for undefined
numbers, never ``NaN``.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from flatvpc.realtime.signals import SignalGuard

#: Written into every output folder; ``--overwrite`` only ever replaces a folder holding it,
#: so that a mistyped ``--out ~`` cannot delete a home folder.
MARKER = ".flatvpc-output"


#: Errors of a full or read-only disk while the outputs are written.
_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)
#: Errors of a full disk, a quota or a file-size limit (``ulimit -f``): the place was
#: good, the disk gave out; a fault (exit 1), not a bad input.
DISK_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


class OutputError(ValueError):
    """An output place that cannot be used; one line naming the path."""


class DiskFullError(OutputError):
    """Outputs that could not be written to a good place (a full disk): a fault, exit 1,
    in one line naming the option and the file; an ``OutputError`` still, so that the
    callers that name an output's failure keep catching it."""


def disk_full(option: str, folder: Path, name: str | None, exc: OSError,
              then: str) -> DiskFullError:
    """``OPTION: FOLDER: cannot write NAME (reason); THEN``: a write error names no file
    (``exc.filename`` is None), so the caller, who knows it, names it."""
    what = f"write {name}" if name else "write there"
    reason = exc.strerror or type(exc).__name__
    return DiskFullError(f"{option}: {folder}: cannot {what} ({reason}); {then}")


def _last_written(tmp: Path, exc: OSError) -> str | None:
    """The file a full disk stopped (relative to ``tmp``): the error's own file, else the
    one written last (the one being written when the disk gave out); None when none."""
    if exc.filename is not None:
        with contextlib.suppress(ValueError):
            return str(Path(os.fsdecode(exc.filename)).relative_to(tmp))
    try:
        files = [p for p in tmp.rglob("*") if p.is_file() and p.name != MARKER]
        return str(max(files, key=lambda p: p.stat().st_mtime_ns).relative_to(tmp))
    except (OSError, ValueError):  # no file, or one removed meanwhile
        return None


def _umask() -> int:
    """The process's umask. ``/proc/self/status`` tells it without changing it (Linux);
    elsewhere it is read by setting it and putting it back at once."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _as_umask_allows(path: Path, folder: bool) -> None:
    """Give a temporary output the mode a plain ``mkdir`` or ``open`` would have: ``tempfile``
    makes folders 0700 and files 0600 whatever the umask, and the rename into place would
    keep that mode, so the outputs would be hidden from the user's group."""
    os.chmod(path, (0o777 if folder else 0o666) & ~_umask())


def _inside(path: Path, folder: Path) -> bool:
    try:
        return path.resolve().is_relative_to(folder.resolve())
    except (OSError, RuntimeError):
        return False


def check_out(path: str | Path, overwrite: bool, option: str = "--out",
              inputs: tuple[Path, ...] = ()) -> Path:
    """Validate an output folder before anything is computed; nothing is created here.

    ``inputs``: the files the command reads; a folder holding one of them is never replaced
    (``--overwrite`` would delete the command's own scenario).
    """
    if str(path).strip() == "":
        raise OutputError(f"{option}: empty path")
    p = Path(path)
    try:
        resolved = p.resolve()
        exists, is_dir = p.exists(), p.is_dir()
        nonempty = is_dir and any(p.iterdir())
    except (OSError, RuntimeError) as exc:  # a symlink loop, a name too long, no permission
        raise OutputError(f"{option}: {p}: {getattr(exc, 'strerror', None) or exc}") from None
    if exists and not is_dir:
        raise OutputError(f"{option}: {p} exists and is not a folder")
    if resolved == Path(resolved.anchor) or resolved in (Path.cwd(), *Path.cwd().parents):
        raise OutputError(f"{option}: {p} is the current folder or one above it")
    for f in inputs:
        if _inside(f, p):
            raise OutputError(f"{option}: {p} holds the input {f}: choose another folder")
    if nonempty:
        if not overwrite:
            raise OutputError(f"{option}: {p} is not empty (give --overwrite to replace it whole)")
        if not (p / MARKER).is_file():
            raise OutputError(f"{option}: {p} is not a flatvpc output folder (no {MARKER}): "
                              "refusing to replace it")
    if p.parent.exists() and not p.parent.is_dir():
        raise OutputError(f"{option}: {p.parent} is not a folder")
    return p


def _swap_in(tmp: Path, final: Path, overwrite: bool) -> None:
    """Rename ``tmp`` to ``final``; an existing ``final`` is moved aside first, and deleted
    only once the new folder is in place (never leave the user with neither).

    ``final`` is checked again here: a folder the user made during the run is never
    replaced; the outputs then go beside it, and the error says where.
    """
    try:
        check_out(final, overwrite)
    except OutputError as exc:
        kept = final.with_name(f"{final.name}.new-{tmp.name.rsplit('-', 1)[-1]}")
        os.replace(tmp, kept)
        raise OutputError(f"{exc} (it appeared during the run); the outputs are in {kept}") from None
    old: Path | None = None
    if final.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
        os.replace(final, old / final.name)
    try:
        os.replace(tmp, final)
    except BaseException:
        if old is not None and not final.exists():
            os.replace(old / final.name, final)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _make_parents(folder: Path) -> Path | None:
    """Create ``folder`` and its missing parents; returns the topmost one created."""
    missing = [p for p in (folder, *folder.parents) if not p.exists()]
    folder.mkdir(parents=True, exist_ok=True)
    return missing[-1] if missing else None


def _remove_created(top: Path | None, folder: Path) -> None:
    """Remove the folders ``_make_parents`` created, bottom up, if they are still empty."""
    if top is None:
        return
    for p in (folder, *folder.parents):
        with contextlib.suppress(OSError):
            p.rmdir()
        if p == top:
            return


@contextlib.contextmanager
def atomic_dir(final: str | Path, overwrite: bool = False, guard: SignalGuard | None = None,
               inputs: tuple[Path, ...] = (), option: str = "--out") -> Iterator[Path]:
    """Yield a temporary folder; on a normal exit it replaces ``final`` whole.

    On any exception (``KeyboardInterrupt`` and other interruptions included) the temporary
    folder and any parent folder made for it are deleted, and ``final`` is left untouched.
    ``guard``: signals are deferred during the swap, so that it is never torn.
    """
    final = check_out(final, overwrite, option, inputs).resolve()
    try:
        top = _make_parents(final.parent)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.partial-", dir=final.parent))
        _as_umask_allows(tmp, folder=True)
    except OSError as exc:
        raise OutputError(f"{option}: {final}: {exc.strerror or exc}") from None
    try:
        (tmp / MARKER).write_text("written by flatvpc; --overwrite may replace this folder\n")
        yield tmp
        with guard.defer() if guard is not None else contextlib.nullcontext():
            _swap_in(tmp, final, overwrite)
    except OSError as exc:
        name = _last_written(tmp, exc) if exc.errno in DISK_FULL else None
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_created(top, final.parent)
        if exc.errno in DISK_FULL:  # a fault: the place was good, the disk gave out
            raise disk_full(option, final, name, exc, "nothing was written") from None
        if exc.errno in _FULL:  # the disk, not the input: name the output
            raise OutputError(f"{option}: {final}: {exc.strerror}; nothing was written") from None
        raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_created(top, final.parent)
        raise


#: The first comment of every calibration file flatvpc writes (within its first
#: ``_FILE_MARKER_LINES`` lines: an OpenCV FileStorage file must start with its ``%YAML``
#: header); with ``marked``, ``--overwrite`` only ever replaces a file holding it, as a folder
#: only with ``MARKER``, so that ``--out photo.png --overwrite`` cannot destroy a photo.
FILE_MARKER = "# written by flatvpc"
_FILE_MARKER_LINES = 3


def is_flatvpc_file(path: Path) -> bool:
    """Whether ``path`` starts with the ``FILE_MARKER`` comment (any error reading: no).
    Only a few hundred bytes are read: a huge or binary file is not read whole."""
    try:
        with path.open("rb") as fh:
            head = fh.read(512)
    except OSError:
        return False
    lines = head.decode("utf-8", errors="replace").splitlines()[:_FILE_MARKER_LINES]
    return any(line.startswith(FILE_MARKER) for line in lines)


def _spellings(path: Path) -> set[Path]:
    """Where ``path`` lands once written: lexically normalised (``a/missing/../x`` is
    ``a/x`` once ``missing`` exists, which ``Path.exists`` on the given spelling cannot
    tell) and with its symlinks resolved as the kernel does, left to right (``link/../x``
    is beside the link's target; ``abspath`` would drop ``link/..`` first); the last
    component unresolved too, as ``os.replace`` replaces a link, not its target."""
    raw = os.fspath(path)
    return {Path(os.path.normpath(os.path.abspath(raw))), Path(os.path.realpath(raw)),
            Path(os.path.realpath(os.path.dirname(raw) or ".")) / os.path.basename(raw)}


def _same_input(p: Path, targets: set[Path], inputs: tuple[Path, ...]) -> Path | None:
    """The first of ``inputs`` that the output ``p`` (spelled as any of ``targets``) would
    write over: the same path in any spelling, or the same file (a hard link)."""
    for f in inputs:
        if targets & _spellings(Path(f)):
            return Path(f)
        if Path(f).exists() and any(t.exists() and t.samefile(f) for t in targets):
            return Path(f)
    return None


def check_out_file(path: str | Path, overwrite: bool, option: str,
                   inputs: tuple[Path, ...] = (), marked: bool = False) -> Path:
    """Validate an output file path before anything is computed: a regular file (never a
    FIFO or a device), replaced only with ``overwrite``, and never one of the ``inputs``.

    The checks are made on where the file will land (``_spellings``), not on the spelling
    given: ``--out newdir/../view1.png`` is ``view1.png`` once ``newdir`` is made.
    ``marked``: an existing file is replaced only if flatvpc wrote it (``FILE_MARKER``)."""
    if str(path).strip() == "":
        raise OutputError(f"{option}: empty path")
    p = Path(path)
    try:
        targets = _spellings(p)
        existing = [t for t in sorted(targets) if t.exists()]
        special = [t for t in existing if not t.is_file()]
        same = _same_input(p, targets, inputs)
    except (OSError, RuntimeError, ValueError) as exc:
        raise OutputError(f"{option}: {p}: {getattr(exc, 'strerror', None) or exc}") from None
    if special:
        raise OutputError(f"{option}: {p} exists and is not a regular file")
    if same is not None:
        raise OutputError(f"{option}: {p} is the input {same}: choose another file")
    if existing and not overwrite:
        raise OutputError(f"{option}: {p} exists (give --overwrite to replace it)")
    if existing and marked and not all(is_flatvpc_file(t) for t in existing):
        raise OutputError(f"{option}: {p} exists and is not a file flatvpc wrote (no "
                          f"'{FILE_MARKER}' line): refusing to replace it")
    if p.parent.exists() and not p.parent.is_dir():
        raise OutputError(f"{option}: {p.parent} is not a folder")
    return p


@contextlib.contextmanager
def atomic_file(path: Path, option: str | None = None) -> Iterator[Path]:
    """Yield a temporary sibling path to write; on a normal exit it is renamed over ``path``.

    ``option``: the option that named ``path``; then a place where the file cannot be made
    (``/proc``, a read-only or full disk) is an ``OutputError`` naming the option and the
    path, rather than an ``OSError`` naming the temporary file."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.partial-", dir=path.parent)
        os.close(fd)
        tmp = Path(name)
        _as_umask_allows(tmp, folder=False)
    except OSError as exc:
        if option is None:
            raise
        raise OutputError(f"{option}: {path}: {exc.strerror or exc}") from None
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if option is None:
            raise
        raise OutputError(f"{option}: {path}: {exc.strerror or exc}; nothing was written") from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_file_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary sibling, then rename it over ``path``."""
    with atomic_file(path) as tmp:
        tmp.write_text(text)


def strict(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON ``null``), recursively;
    numpy scalars and arrays become Python numbers and lists, enums their values."""
    if isinstance(value, dict):
        return {str(k): strict(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict(v) for v in value]
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return strict(value.tolist())
    if isinstance(value, bool) or value is None or isinstance(value, int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "value"):  # an Enum
        return strict(value.value)
    return str(value)


def dumps(value: Any) -> str:
    """Strict JSON text (``allow_nan=False``: a NaN that slipped through is a bug, loudly)."""
    return json.dumps(strict(value), indent=2, allow_nan=False) + "\n"


def write_json(path: Path, value: Any) -> None:
    path.write_text(dumps(value))
