"""numba's cache of the compiled step, shared by every venv of a machine.

numba's own locators keep a function's machine code next to its source file
(``__pycache__``) or under a folder named after that file's path: every venv, with its own
copy of site-packages, compiled the step again (2-5 minutes on two cores). ``register``
sends the kernels of one sources folder to a per-user folder named after what their
machine code depends on, ``<user cache>/flatvpc/numba/<flatvpc>-numba<numba>-<python>-<hash
of the kernel sources>`` (``$XDG_CACHE_HOME``, else ``~/.cache``, on Linux), and gives that
hash as the source stamp, not the file's path or mtime: a copy of the same sources
anywhere on the machine finds the same cache. numba's own checks stay: the index records
numba's version, each entry the signature, the target CPU and its features and the
function's bytecode.

``NUMBA_CACHE_DIR``, when set, still wins (numba's ``UserProvidedCacheLocator`` is asked
first), and a user cache that cannot be written falls back to numba's own locators.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path
from typing import Any

import numba
from numba.core.caching import CacheImpl, UserProvidedCacheLocator, _CacheLocator

#: Modules of a kernel folder that hold no compiled code: editing them keeps the cache.
NOT_COMPILED = frozenset({"__init__.py", "__main__.py", "numba_cache.py", "pack.py",
                          "shared_cache.py", "twin.py"})

#: Registered sources folders (real paths) -> (their cache folder, their sources' hash).
_FOLDERS: dict[str, tuple[Path, str]] = {}


def sources_hash(sources: Path) -> str:
    """The sha256 of the names and contents of the kernel modules in ``sources`` (every
    ``*.py`` but ``NOT_COMPILED``): what the machine code is compiled from."""
    digest = hashlib.sha256()
    for path in sorted(sources.glob("*.py")):
        if path.name not in NOT_COMPILED:
            digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def user_cache_root() -> Path:
    """The per-user folder of flatvpc's numba caches (numba's own ``appdirs`` rule:
    ``$XDG_CACHE_HOME/flatvpc/numba`` on Linux, ``~/.cache`` without it)."""
    from numba.misc.appdirs import AppDirs

    return Path(AppDirs(appname="flatvpc", appauthor=False).user_cache_dir) / "numba"


def folder_name(version: str, digest: str) -> str:
    """``<flatvpc>-numba<numba>-<python tag>-<hash>``: one folder per compilable set."""
    return f"{version}-numba{numba.__version__}-{sys.implementation.cache_tag}-{digest[:16]}"


def register(sources: Path, version: str) -> Path:
    """From now on numba caches the functions of the modules in ``sources`` in the shared
    folder (``SharedLocator``); that folder. Call it before the kernels are decorated."""
    digest = sources_hash(sources)
    folder = user_cache_root() / folder_name(version, digest)
    _FOLDERS[os.path.realpath(sources)] = (folder, digest)
    classes: list[Any] = CacheImpl._locator_classes
    if SharedLocator not in classes:  # after NUMBA_CACHE_DIR's locator: that one still wins
        at = classes.index(UserProvidedCacheLocator) + 1 if UserProvidedCacheLocator in classes else 0
        classes.insert(at, SharedLocator)
    return folder


def register_beside(module: Path, kernels: Path) -> None:
    """Cache the functions of ``module``'s folder in the cache folder of the registered
    ``kernels`` folder (``register``), stamped with the hash of both sources: one folder
    for ``flatvpc compile --force``, the repair and the lock, and editing either compiles
    them again. Call it before the functions are decorated."""
    folder, digest = _FOLDERS[os.path.realpath(kernels)]
    stamp = hashlib.sha256(digest.encode() + module.read_bytes()).hexdigest()
    _FOLDERS[os.path.realpath(module.parent)] = (folder, stamp)


class SharedLocator(_CacheLocator):
    """numba's locator for the functions of a registered folder: the shared cache folder,
    stamped with the sources' hash. Any other file is left to numba's own locators."""

    def __init__(self, py_func: Any, folder: Path, digest: str) -> None:
        self._lineno = py_func.__code__.co_firstlineno
        self._folder, self._digest = folder, digest

    def get_cache_path(self) -> str:
        return str(self._folder)

    def get_source_stamp(self) -> str:
        return self._digest

    def get_disambiguator(self) -> str:
        return str(self._lineno)

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> SharedLocator | None:
        entry = _FOLDERS.get(os.path.dirname(os.path.realpath(py_file)))
        if entry is None:
            return None
        locator = cls(py_func, *entry)
        try:
            locator.ensure_cache_path()
        except OSError:  # not writable: numba's next locator (next to the sources)
            return None
        return locator
