"""DAQP behind the ``QPSolver`` protocol: the default solver.

DAQP takes ``blower <= [x; A x] <= bupper`` in one pair of vectors (the first n entries are
the simple bounds, then the rows) and wants finite numbers: ±1e30 stands for no bound. Its
multipliers ``lam`` come in the same order and already in this package's sign convention
(positive on an active upper bound, negative on an active lower one).

Runs a few times per control step, so the mapping is a handful of vectorised numpy calls
into pre-sized arrays.
"""

from __future__ import annotations

import daqp
import numpy as np

from flatvpc.control.qp.base import QP, QPSolution, QPSolverKind, QPStatus

DAQP_INF = 1e30  # DAQP's "no bound"

# DAQP exit flags (daqp/include/constants.h)
_SOLVED = (1, 2)  # EXIT_OPTIMAL, EXIT_SOFT_OPTIMAL
_INFEASIBLE = -1  # EXIT_INFEASIBLE


class DaqpSolver:
    """Dual active-set solver DAQP. Options (``iter_limit``, ``primal_tol``, ...) are passed
    to ``daqp.solve`` as keyword settings."""

    kind: QPSolverKind = QPSolverKind.DAQP

    __slots__ = ("_free_rows", "settings")

    def __init__(self, **settings: float) -> None:
        self.settings = settings
        self._free_rows = np.full(0, -DAQP_INF)  # the rows' lower side, grown as needed

    def solve(self, qp: QP) -> QPSolution:
        n = qp.f.shape[0]
        m = qp.A.shape[0]
        # +inf -> DAQP_INF above, -inf -> -DAQP_INF below (np.minimum/np.maximum: np.clip
        # costs 3x more). An upper -inf or lower +inf stays: DAQP calls that infeasible.
        bu = np.concatenate((qp.x_upper, qp.b))
        np.minimum(bu, DAQP_INF, out=bu)
        if self._free_rows.size < m:
            self._free_rows = np.full(max(m, 2 * self._free_rows.size), -DAQP_INF)
        bl = np.concatenate((qp.x_lower, self._free_rows[:m]))
        np.maximum(bl, -DAQP_INF, out=bl)
        x, _, flag, info = daqp.solve(qp.H, qp.f, qp.A, bu, bl, np.zeros(n + m, dtype=np.int32),
                                      **self.settings)
        iterations = int(info["iterations"])
        if flag in _SOLVED:
            lam = info["lam"]
            return QPSolution(x, QPStatus.SOLVED, lam[n:], lam[:n], iterations)
        status = QPStatus.INFEASIBLE if flag == _INFEASIBLE else QPStatus.FAILED
        return QPSolution(x, status, np.zeros(m), np.zeros(n), iterations)
