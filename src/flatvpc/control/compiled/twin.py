"""A compiled function run by Python, its own code: the pure-Python path of kernels that are
written once (``estimators/ekf_kernels.py``).

``fn.py_func`` alone is not enough: it still calls the *compiled* helpers it names, and
calling those makes numba compile them. ``python_twin(fn)`` is ``fn``'s code with every
compiled function it calls replaced by that one's twin, recursively (a copy of the module's
globals), so that calling it never compiles and no hand-kept copy exists. It holds no
compiled code itself (``shared_cache.NOT_COMPILED``).
"""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import Any, TypeVar

Fn = TypeVar("Fn", bound=Callable[..., Any])

_TWINS: dict[types.FunctionType, types.FunctionType] = {}
_TWIN_GLOBALS: dict[int, dict[str, Any]] = {}


def python_twin(fn: Fn) -> Fn:
    """``fn`` run by Python: its own code (``py_func``, the function numba compiles) with
    every compiled function it calls replaced by that one's twin, so that calling it never
    compiles; ``fn`` itself where ``njit`` left it a Python function."""
    py = getattr(fn, "py_func", None)
    return _twin(py) if isinstance(py, types.FunctionType) else fn  # type: ignore[return-value]


def _twin(py: types.FunctionType) -> types.FunctionType:
    twin = _TWINS.get(py)
    if twin is None:
        twin = types.FunctionType(py.__code__, _twin_globals(py.__globals__), py.__name__,
                                  py.__defaults__, py.__closure__)
        twin.__doc__, twin.__qualname__ = py.__doc__, py.__qualname__
        _TWINS[py] = twin
    return twin


def _twin_globals(module_globals: dict[str, Any]) -> dict[str, Any]:
    """A copy of a module's globals whose compiled functions are their Python twins."""
    twin = _TWIN_GLOBALS.get(id(module_globals))
    if twin is None:
        twin = _TWIN_GLOBALS[id(module_globals)] = dict(module_globals)
        for name, value in module_globals.items():
            py = None if isinstance(value, types.ModuleType) else getattr(value, "py_func", None)
            if isinstance(py, types.FunctionType):
                twin[name] = _twin(py)
    return twin

