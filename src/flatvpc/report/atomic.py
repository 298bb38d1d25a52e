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


class OutputError(ValueError):
    """An output place that cannot be used; one line naming the path."""


def check_out(path: str | Path, overwrite: bool, option: str = "--out") -> Path:
    """Validate an output path before anything is computed; nothing is created here."""
    if str(path).strip() == "":
        raise OutputError(f"{option}: empty path")
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{option}: {p} exists and is not a folder")
    resolved = p.resolve()
    if resolved == Path(resolved.anchor) or resolved in (Path.cwd(), *Path.cwd().parents):
        raise OutputError(f"{option}: {p} is the current folder or one above it")
    if p.is_dir() and any(p.iterdir()):
        if not overwrite:
            raise OutputError(f"{option}: {p} is not empty (give --overwrite to replace it whole)")
        if not (p / MARKER).is_file():
            raise OutputError(f"{option}: {p} is not a flatvpc output folder (no {MARKER}): "
                              "refusing to replace it")
    if p.parent.exists() and not p.parent.is_dir():
        raise OutputError(f"{option}: {p.parent} is not a folder")
    return p


def _swap_in(tmp: Path, final: Path) -> None:
    """Rename ``tmp`` to ``final``; an existing ``final`` is moved aside first, and deleted
    only once the new folder is in place (never leave the user with neither)."""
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


@contextlib.contextmanager
def atomic_dir(final: str | Path, overwrite: bool = False,
               guard: SignalGuard | None = None) -> Iterator[Path]:
    """Yield a temporary folder; on a normal exit it replaces ``final`` whole.

    On any exception (``KeyboardInterrupt`` and other interruptions included) the temporary
    folder is deleted and ``final`` is left untouched. ``guard``: signals are deferred
    during the swap, so that it is never torn.
    """
    final = check_out(final, overwrite).resolve()
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.partial-", dir=final.parent))
    try:
        (tmp / MARKER).write_text("written by flatvpc; --overwrite may replace this folder\n")
        yield tmp
        with guard.defer() if guard is not None else contextlib.nullcontext():
            _swap_in(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def check_out_file(path: str | Path, overwrite: bool, option: str) -> Path:
    """Validate an output file path before anything is computed."""
    if str(path).strip() == "":
        raise OutputError(f"{option}: empty path")
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{option}: {p} is a folder")
    if p.exists() and not overwrite:
        raise OutputError(f"{option}: {p} exists (give --overwrite to replace it)")
    if p.parent.exists() and not p.parent.is_dir():
        raise OutputError(f"{option}: {p.parent} is not a folder")
    return p


@contextlib.contextmanager
def atomic_file(path: Path) -> Iterator[Path]:
    """Yield a temporary sibling path to write; on a normal exit it is renamed over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.partial-", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.replace(tmp, path)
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
