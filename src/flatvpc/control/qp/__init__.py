"""QP solvers for the controller's SQP, each behind one adapter (the ``QPSolver`` protocol).

``qp_solver(kind)`` builds the adapter of a ``QPSolverKind``. DAQP, the default, is a
dependency of flatvpc; the others come with extras and their backend is imported only when
asked for, so a missing one costs nothing until then and then says which extra to install.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from flatvpc.control.qp.base import QP, QPSolution, QPSolver, QPSolverKind, QPStatus

if TYPE_CHECKING:
    from flatvpc.control.qp.daqp_solver import DaqpSolver
    from flatvpc.control.qp.proxqp_solver import ProxqpSolver

__all__ = [
    "QP",
    "DaqpSolver",
    "ProxqpSolver",
    "QPSolution",
    "QPSolver",
    "QPSolverKind",
    "QPSolverUnavailableError",
    "QPStatus",
    "qp_solver",
]


class QPSolverUnavailableError(ImportError):
    """The backend of a QP solver is not installed."""


# kind -> (adapter module, adapter class, backend module, solver's name, what to install)
_ADAPTERS: dict[QPSolverKind, tuple[str, str, str, str, str]] = {
    QPSolverKind.DAQP: ("daqp_solver", "DaqpSolver", "daqp", "DAQP",
                        "the 'daqp' package, a dependency of flatvpc: pip install daqp"),
    QPSolverKind.PROXQP: ("proxqp_solver", "ProxqpSolver", "proxsuite", "ProxQP",
                          "the 'qp' extra: pip install 'flatvpc[qp]'"),
}
_KIND_OF_CLASS = {entry[1]: kind for kind, entry in _ADAPTERS.items()}


def _adapter_class(kind: QPSolverKind) -> type[QPSolver]:
    module, cls, backend, solver, install = _ADAPTERS[kind]
    try:
        importlib.import_module(backend)
    except ImportError as exc:
        raise QPSolverUnavailableError(f"the {solver} solver needs {install}", name=backend) from exc
    adapter: type[QPSolver] = getattr(importlib.import_module(f"{__name__}.{module}"), cls)
    return adapter


def qp_solver(kind: QPSolverKind) -> QPSolver:
    """The adapter of ``kind`` with its default settings; ``QPSolverUnavailableError`` (an
    ``ImportError``) when its backend is not installed."""
    if not isinstance(kind, QPSolverKind):
        raise TypeError(f"kind must be a QPSolverKind, got {kind!r}")
    return _adapter_class(kind)()


def __getattr__(name: str) -> Any:
    """The adapter classes, imported on first use (``from flatvpc.control.qp import
    ProxqpSolver`` raises ``QPSolverUnavailableError`` without proxsuite)."""
    if name in _KIND_OF_CLASS:
        return _adapter_class(_KIND_OF_CLASS[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
