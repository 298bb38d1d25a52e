"""numba, when it can be used: the compiler of the compiled control step.

``njit`` compiles with ``cache=True`` into one per-user folder of the machine
(``shared_cache``: every venv finds it; ``NUMBA_CACHE_DIR`` when set) so that only the
first run on a machine pays the compilation.
``UNAVAILABLE`` says why numba cannot be used (None when it can): the package then runs
the pure-Python step. ``FLATVPC_COMPILED=0`` disables the compiled step on purpose.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar, cast

F = TypeVar("F", bound=Callable[..., Any])

UNAVAILABLE: str | None = None

if os.environ.get("FLATVPC_COMPILED", "1").strip().lower() in ("0", "false", "no", "off"):
    UNAVAILABLE = "disabled by FLATVPC_COMPILED=0"
else:
    try:
        import numba
    except ImportError as exc:  # e.g. a platform without llvmlite wheels
        UNAVAILABLE = f"numba cannot be imported ({exc})"

if UNAVAILABLE is None:
    from pathlib import Path

    from flatvpc import __version__
    from flatvpc.control.compiled.shared_cache import register

    register(Path(__file__).parent, __version__)  # before any kernel is decorated

    def njit(fn: F) -> F:
        """A compiled helper (cached); typed as the function itself. Division by zero
        gives inf or NaN, as in numpy (the reference step's arithmetic), not an error."""
        return cast(F, numba.njit(cache=True, nogil=True, error_model="numpy")(fn))
else:
    def njit(fn: F) -> F:
        """Without numba: the function itself (never called on the hot path)."""
        return fn

