"""numba's cache of the compiled step, checked and repaired.

numba keeps one index file (``NAME-LINE.pyXY.nbi``: a pickled numba version, then a pickled
``(source stamp, {key: data file})``) and data files (``NAME-LINE.pyXY.N.nbc``, pickles) per
function, in one folder for this package's sources. A truncated or overwritten file makes
numba's loader raise (``UnpicklingError``, ``EOFError``...) every time it is read, and
numba never replaces it: the step would fail to load on every run, and a recompilation
would read the same bad index again. So a failure to load is followed by a scan of the
folder (``unreadable_files``), the files numba cannot read are removed (``repair``), said
in one line, and compiled again. The scan runs only after a failure, or for ``flatvpc
compile --force`` (``clear``), never on the way of a healthy start.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

#: The marker a failed background compilation leaves beside the cache (``__init__``).
FAILED_MARKER = "flatvpc-compile.failed"


class CacheRepairedError(RuntimeError):
    """The cache was unreadable; its bad files were removed and must be compiled again."""


def cache_folder(kernel: object) -> Path | None:
    """The folder numba caches ``kernel`` (a dispatcher) in, or None when it has none."""
    try:
        return Path(kernel._cache._cache_path)  # type: ignore[attr-defined]
    except AttributeError:
        return None


def _index_problem(index: Path, version: str) -> tuple[str | None, list[str]]:
    """What is wrong with ``index`` as numba reads it (None: nothing), and the data files
    it names when it is of this numba ``version`` (those numba would load)."""
    try:
        with index.open("rb") as f:
            found = pickle.load(f)
            rest = f.read()
        if found != version:  # another numba's: numba ignores it and never reads further
            return None, []
        stamp_overloads = pickle.loads(rest)
        if not (isinstance(stamp_overloads, tuple) and len(stamp_overloads) == 2
                and isinstance(stamp_overloads[1], dict)):
            return "not a numba index", []
    except FileNotFoundError:  # removed meanwhile: nothing to read
        return None, []
    except Exception as exc:  # a damaged pickle raises about anything
        return type(exc).__name__, []
    return None, [str(name) for name in stamp_overloads[1].values()]


def _data_problem(data: Path) -> str | None:
    try:
        pickle.loads(data.read_bytes())
    except FileNotFoundError:  # numba recompiles a missing data file by itself
        return None
    except Exception as exc:
        return type(exc).__name__
    return None


def unreadable_files(folder: Path, version: str | None = None) -> list[Path]:
    """The index files in ``folder`` numba cannot read, and the data files that readable
    indexes of this numba ``version`` (default: the installed one) name but that cannot be
    read; sorted by name."""
    if version is None:
        import numba

        version = str(numba.__version__)
    bad: set[Path] = set()
    for index in sorted(folder.glob("*.nbi")):
        problem, names = _index_problem(index, version)
        if problem is not None:
            bad.add(index)
        for name in names:
            if _data_problem(folder / name) is not None:
                bad.add(folder / name)
    return sorted(bad)


def _stem(path: Path) -> str:
    """``NAME-LINE.pyXY`` of an index (``.nbi``) or data (``.N.nbc``) file."""
    name = path.name
    return name[:-len(".nbi")] if name.endswith(".nbi") else name.rsplit(".", 2)[0]


def repair(folder: Path) -> list[Path]:
    """Remove the unreadable files of ``folder`` with their function's other files (its
    index and data go together: numba then compiles that function afresh), and the marker
    of a failed compilation (its cause may be gone); the unreadable files found."""
    bad = unreadable_files(folder)
    for stem in {_stem(p) for p in bad}:
        for path in (*folder.glob(f"{stem}.nbi"), *folder.glob(f"{stem}.*.nbc")):
            path.unlink(missing_ok=True)
    if bad:
        (folder / FAILED_MARKER).unlink(missing_ok=True)
    return bad


def clear(folder: Path) -> int:
    """Remove every index and data file of ``folder`` and the marker of a failed
    compilation (``flatvpc compile --force``); how many cache files were removed."""
    removed = 0
    for path in (*folder.glob("*.nbi"), *folder.glob("*.nbc")):
        path.unlink(missing_ok=True)
        removed += 1
    (folder / FAILED_MARKER).unlink(missing_ok=True)
    return removed


def describe(folder: Path, bad: Sequence[Path], problem: str = "unreadable") -> str:
    """One line: which of the cache's files were unreadable, or held code that failed
    (``problem``; the first three named)."""
    names = ", ".join(p.name for p in bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3
                                                  else "")
    return (f"numba's cache of the compiled control step in {folder} was corrupt ({names} "
            f"{problem}); removed them, the step is compiled again")


def _loaded_from_cache(kernel: object) -> bool:
    """Whether ``kernel`` (a dispatcher) ran machine code read from numba's cache."""
    try:
        return sum(kernel.stats.cache_hits.values()) > 0  # type: ignore[attr-defined]
    except AttributeError:  # not a dispatcher
        return False


def remove_loaded(kernel: object, folder: Path) -> list[Path]:
    """Remove ``kernel``'s index and data files from ``folder`` when it ran code loaded
    from them (they read well but hold another function's code: a data file copied over
    another); the files removed, none when it compiled its own code."""
    if not _loaded_from_cache(kernel):
        return []
    try:
        stem = _stem(Path(kernel._cache._cache_file._index_name))  # type: ignore[attr-defined]
    except AttributeError:
        return []
    files = sorted((*folder.glob(f"{stem}.nbi"), *folder.glob(f"{stem}.*.nbc")))
    for path in files:
        path.unlink(missing_ok=True)
    if files:
        (folder / FAILED_MARKER).unlink(missing_ok=True)
    return files


def call_repairing(calls: Sequence[tuple[Callable[..., Any], tuple[Any, ...]]],
                   folder: Path | None, rebuild: bool,
                   say: Callable[[str], None]) -> None:
    """Call each ``(kernel, args)`` (a load from numba's cache, or a compilation). When one
    fails, ``folder`` is scanned: no unreadable file, the error is raised as it is; else the
    bad files are removed (``repair``), said with ``say``, and with ``rebuild`` the calls
    are made again (the removed functions are compiled), without it ``CacheRepairedError``.
    A cache that reads well but whose code fails in the kernel that loaded it (another
    function's code: ``TypeError: solve expected 4 arguments``) is repaired the same way:
    that kernel's files are removed (``remove_loaded``); compiled afresh, a genuine
    failure then fails again and is raised as it is."""
    failed: object = None
    try:
        for kernel, args in calls:
            failed = kernel
            kernel(*args)
        return
    except Exception as exc:
        from flatvpc.realtime.signals import interruption

        if folder is None or not folder.is_dir() or interruption(exc) is not None:
            raise
        bad, problem = repair(folder), "unreadable"
        if not bad:
            bad = remove_loaded(failed, folder)
            problem = f"loaded as code that fails: {type(exc).__name__}: {str(exc)[:120]}"
        if not bad:  # the cache reads well and was not used: a genuine failure of numba
            raise
        line = describe(folder, bad, problem)
        say(line)
        if not rebuild:
            raise CacheRepairedError(line) from None
    for kernel, args in calls:
        kernel(*args)
