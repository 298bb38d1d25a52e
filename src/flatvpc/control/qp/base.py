"""The QP that the controller's SQP solves at each iterate, its solution, and the protocol
every solver adapter follows.

The problem is

    min_x  1/2 x'Hx + f'x   s.t.   A x <= b,   x_lower <= x <= x_upper

with ``H`` symmetric positive definite. An infinite entry of ``b``, ``x_lower`` or
``x_upper`` (``np.inf`` above, ``-np.inf`` below) means no bound; each adapter maps it to
its solver's own convention. The multipliers follow one sign convention whatever the
solver: at a solution

    H x + f + A' row_multipliers + bound_multipliers = 0

with ``row_multipliers >= 0`` and ``bound_multipliers`` positive where the upper bound is
active, negative where the lower one is, zero where neither is.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class QPSolverKind(Enum):
    """Which solver an adapter wraps (the registry ``qp_solver`` builds one from this)."""

    DAQP = "daqp"  # dual active set, written for embedded MPC: the default
    PROXQP = "proxqp"  # proxsuite's dense ProxQP (primal-dual proximal augmented Lagrangian)


class QPStatus(Enum):
    """How a QP solve ended."""

    SOLVED = "solved"
    INFEASIBLE = "infeasible"  # the constraints admit no point
    FAILED = "failed"  # anything else: iteration limit, numerical trouble


@dataclass(frozen=True, slots=True)
class QP:
    """``min 1/2 x'Hx + f'x  s.t.  A x <= b,  x_lower <= x <= x_upper``.

    Built on every SQP iteration, so construction checks nothing: call ``check()`` (tests,
    debugging) to have the shapes and values verified."""

    H: FloatArray  # (n, n), symmetric positive definite
    f: FloatArray  # (n,)
    A: FloatArray  # (m, n); m may be 0
    b: FloatArray  # (m,); +inf: the row is no constraint
    x_lower: FloatArray  # (n,); -inf: no lower bound
    x_upper: FloatArray  # (n,); +inf: no upper bound

    @property
    def n(self) -> int:
        """Number of variables."""
        return int(self.f.shape[0])

    @property
    def m(self) -> int:
        """Number of rows of ``A x <= b``."""
        return int(self.A.shape[0])

    def check(self) -> QP:
        """Verify the shapes, that ``H``, ``f`` and ``A`` are finite and that no bound is
        NaN; raise ``ValueError`` naming the first offending field. Returns ``self``."""
        arrays = {name: np.asarray(getattr(self, name)) for name in _FIELDS}
        f = arrays["f"]
        if f.ndim != 1:
            raise ValueError(f"QP.f must be 1-D (n,), got shape {f.shape}")
        n = f.shape[0]
        A = arrays["A"]
        if A.ndim != 2 or A.shape[1] != n:
            raise ValueError(f"QP.A must have shape (m, {n}), got {A.shape}")
        m = A.shape[0]
        expected = {"H": (n, n), "f": (n,), "A": (m, n), "b": (m,), "x_lower": (n,), "x_upper": (n,)}
        for name in _FIELDS:
            value = arrays[name]
            if value.shape != expected[name]:
                raise ValueError(f"QP.{name} must have shape {expected[name]}, got {value.shape}")
            if not np.issubdtype(value.dtype, np.floating):
                raise ValueError(f"QP.{name} must hold floats, got dtype {value.dtype}")
            if name in ("H", "f", "A"):
                if not np.all(np.isfinite(value)):
                    raise ValueError(f"QP.{name} must be finite")
            elif np.any(np.isnan(value)):
                raise ValueError(f"QP.{name} must not hold NaN (use ±inf for no bound)")
        return self


_FIELDS = ("H", "f", "A", "b", "x_lower", "x_upper")


@dataclass(frozen=True, slots=True)
class QPSolution:
    """What an adapter returns. Unless ``status`` is ``SOLVED``, ``x`` is whatever the
    solver left (not to be used) and the multipliers are zero."""

    x: FloatArray  # (n,)
    status: QPStatus
    row_multipliers: FloatArray  # (m,), >= 0, for A x <= b
    bound_multipliers: FloatArray  # (n,), > 0: upper bound active, < 0: lower bound active
    iterations: int


@runtime_checkable
class QPSolver(Protocol):
    """A QP solver adapter: ``solve`` maps a ``QP`` to the backend and its answer back."""

    kind: QPSolverKind

    def solve(self, qp: QP) -> QPSolution:
        """Solve ``qp`` (assumed valid: see ``QP.check``)."""
        ...
