"""Where a run's numbers came from: the ``provenance`` object of every ``metrics.json``.

A solve time means little without the step that ran (the compiled step is 8-28x faster than
the pure-Python one), the machine, and the code: so every output folder says which, and
its seed, for anyone who wants to reproduce or compare it. Nothing here may fail a run: a
fact that cannot be read (no git checkout, no ``/proc/cpuinfo``, a package missing) is
``null``.
"""

from __future__ import annotations

import os
import platform
import re
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any

import flatvpc

_SHA = re.compile(r"[0-9a-f]{40}(?:[0-9a-f]{24})?")  # SHA-1, or SHA-256 repositories
#: Folders of an installed (not checked-out) package: a ``.git`` above them is another project's.
_INSTALLED = ("site-packages", "dist-packages")


def _git_dir(dot_git: Path) -> Path | None:
    """The repository folder a ``.git`` names: itself, or the ``gitdir:`` of a ``.git``
    file (a worktree, a submodule)."""
    if dot_git.is_dir():
        return dot_git
    text = dot_git.read_text().strip()
    if not text.startswith("gitdir:"):
        return None
    target = Path(text.removeprefix("gitdir:").strip())
    return target if target.is_absolute() else (dot_git.parent / target).resolve()


def _ref_sha(git_dir: Path, ref: str) -> str | None:
    """The commit ``ref`` (``refs/heads/main``) points at: a loose ref file, else a line of
    ``packed-refs``; a worktree's branches live in its ``commondir``."""
    dirs = [git_dir]
    common = git_dir / "commondir"
    if common.is_file():
        dirs.append((git_dir / common.read_text().strip()).resolve())
    for d in dirs:
        loose = d / ref
        if loose.is_file():
            return loose.read_text().strip()
        packed = d / "packed-refs"
        if packed.is_file():
            for line in packed.read_text().splitlines():
                sha, _, name = line.partition(" ")
                if name.strip() == ref:
                    return sha
    return None


def git_commit(source: Path) -> str | None:
    """The commit checked out where ``source`` (flatvpc's package folder) lies, read from
    the files of ``.git`` (no git program needed); None for an installed package, outside
    a checkout, or whatever cannot be read. Uncommitted changes are not detected."""
    try:
        source = source.resolve()
        if any(part in _INSTALLED for part in source.parts):
            return None
        for folder in (source, *source.parents):
            dot_git = folder / ".git"
            if not dot_git.exists():
                continue
            git_dir = _git_dir(dot_git)
            if git_dir is None:
                return None
            head = (git_dir / "HEAD").read_text().strip()
            sha = _ref_sha(git_dir, head.removeprefix("ref:").strip()) \
                if head.startswith("ref:") else head
            return sha if sha is not None and _SHA.fullmatch(sha) else None
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return None


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str | None:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), else what ``platform`` knows."""
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() or None
    except (OSError, UnicodeDecodeError):
        pass
    return platform.processor() or platform.machine() or None


def _version(package: str) -> str | None:
    """An installed distribution's version, without importing it (None: not installed)."""
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


@cache
def _machine() -> tuple[tuple[str, Any], ...]:
    """What is the same for every run of this process (read once)."""
    return (("flatvpc", flatvpc.__version__),
            ("git_commit", git_commit(Path(flatvpc.__file__).parent)),
            ("numba", _version("numba")), ("daqp", _version("daqp")),
            ("cpu", cpu_model()), ("cpu_count", os.cpu_count()),
            ("python", platform.python_version()), ("platform", platform.platform()))


def provenance(seed: int | None, step: str | None) -> dict[str, Any]:
    """The ``provenance`` object: flatvpc's version and git commit, the run's ``seed``, the
    ``step`` that ran (``"compiled"`` or ``"pure Python"``; None: no step ran), numba's and
    daqp's versions, the CPU and its core count, Python's version and the platform."""
    machine = dict(_machine())
    return {"flatvpc": machine.pop("flatvpc"), "git_commit": machine.pop("git_commit"),
            "seed": seed, "step": step, **machine}


def step_label(step: str | None) -> str:
    """The kind of step for a line or a legend about solve times: ``" (compiled)"``, ``""``
    where unknown."""
    return f" ({step})" if step else ""
