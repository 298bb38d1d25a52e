"""proxsuite's dense ProxQP behind the ``QPSolver`` protocol (the ``qp`` extra).

ProxQP solves ``min 1/2 x'Hx + g'x  s.t.  A x = b,  l <= C x <= u,  l_box <= x <= u_box``
by a primal-dual proximal augmented Lagrangian. Here the equalities are empty, ``C`` is
this package's ``A`` with ``l`` at "minus infinity", and the simple bounds go to its native
box constraints. Its multipliers ``z`` hold the ``C`` rows first, then the box; they are
signed as in this package (positive on an active upper bound, negative on a lower one).

Two things about proxsuite 0.8 shape this adapter (measured on random strictly convex
feasible QPs, n 1..8, m 0..30):

* its stopping test covers stationarity and primal feasibility only, so without
  ``check_duality_gap`` it may stop with multipliers on inactive rows and an ``x`` off by
  up to 0.1 (a few problems in a thousand at ``eps_abs = 1e-9``); the duality gap is
  checked here;
* its primal-infeasibility test takes the lower-bound term with the wrong sign
  (``- negative_part(dz) . l`` in ``dense/utils.hpp``), so a multiplier that decreases on
  a row or bound without lower limit (``l = -1e20``) reads as a certificate: 3 to 9 % of
  those feasible problems (by backend) came back ``PROXQP_PRIMAL_INFEASIBLE``, and the
  ``z`` it returns then is no usable certificate either (nor on a truly infeasible
  problem: its ``A'z`` did not vanish). So a reported
  infeasibility is checked by a feasibility LP (scipy's HiGHS, ~1.5 ms, only on that
  path); when the LP finds a point the QP is solved again with detection off.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from proxsuite import proxqp

from flatvpc.control.qp.base import QP, FloatArray, QPSolution, QPSolverKind, QPStatus

PROXQP_INF = 1e20  # "no bound", as in proxsuite's own examples and its infeasibility tests

_DENSE = proxqp.dense
_STATUS = {
    proxqp.PROXQP_SOLVED: QPStatus.SOLVED,
    proxqp.PROXQP_PRIMAL_INFEASIBLE: QPStatus.INFEASIBLE,
    # only with primal_infeasibility_solving, which is off: the problem was infeasible
    proxqp.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: QPStatus.INFEASIBLE,
}


class ProxqpSolver:
    """Dense ProxQP with tight tolerances, so that its solutions agree with DAQP's to about
    1e-6: ``eps_abs`` bounds the infinity norms of the stationarity and primal residuals
    (``eps_rel`` adds a relative part) and, with ``eps_gap_rel``, the duality gap (the
    gap is an objective value: an absolute 1e-9 alone is out of reach when the cost is
    ~1e3, and ProxQP then runs to ``max_iter``); ``max_iter`` bounds the iterations,
    ``eps_primal_inf`` is the infeasibility certificate's tolerance (relative)."""

    kind: QPSolverKind = QPSolverKind.PROXQP

    __slots__ = ("eps_abs", "eps_gap_rel", "eps_primal_inf", "eps_rel", "max_iter")

    def __init__(self, eps_abs: float = 1e-9, eps_rel: float = 0.0, eps_gap_rel: float = 1e-9,
                 max_iter: int = 10_000, eps_primal_inf: float = 1e-4) -> None:
        self.eps_abs = eps_abs
        self.eps_rel = eps_rel
        self.eps_gap_rel = eps_gap_rel
        self.max_iter = max_iter
        self.eps_primal_inf = eps_primal_inf

    def solve(self, qp: QP) -> QPSolution:
        n = qp.f.shape[0]
        m = qp.A.shape[0]
        if np.any(qp.x_lower > qp.x_upper):  # ProxQP would iterate to max_iter on these
            return QPSolution(np.zeros(n), QPStatus.INFEASIBLE, np.zeros(m), np.zeros(n), 0)
        lower = np.full(m, -PROXQP_INF)
        upper = np.clip(qp.b, -PROXQP_INF, PROXQP_INF)
        l_box = np.clip(qp.x_lower, -PROXQP_INF, PROXQP_INF)
        u_box = np.clip(qp.x_upper, -PROXQP_INF, PROXQP_INF)
        solver = self._run(qp, lower, upper, l_box, u_box, self.eps_primal_inf)
        info = solver.results.info
        status = _STATUS.get(info.status, QPStatus.FAILED)
        iterations = int(info.iter)
        if status is QPStatus.INFEASIBLE and _feasible(qp):
            # detection off: a negative tolerance (with 0 it still fires on exact zeros)
            solver = self._run(qp, lower, upper, l_box, u_box, -1.0)
            info = solver.results.info
            status = _STATUS.get(info.status, QPStatus.FAILED)
            iterations += int(info.iter)
        x = np.array(solver.results.x, dtype=float)
        if status is not QPStatus.SOLVED:
            return QPSolution(x, status, np.zeros(m), np.zeros(n), iterations)
        z = np.array(solver.results.z, dtype=float)
        # the rows' lower side is -PROXQP_INF: a negative row multiplier is round-off
        return QPSolution(x, status, np.maximum(z[:m], 0.0), z[m:], iterations)

    def _run(self, qp: QP, lower: FloatArray, upper: FloatArray, l_box: FloatArray,
             u_box: FloatArray, eps_primal_inf: float) -> Any:  # a proxqp.dense.QP, solved
        solver = _DENSE.QP(qp.f.shape[0], 0, qp.A.shape[0], True)
        settings = solver.settings
        settings.eps_abs = self.eps_abs
        settings.eps_rel = self.eps_rel
        settings.max_iter = self.max_iter
        settings.check_duality_gap = True
        settings.eps_duality_gap_abs = self.eps_abs
        settings.eps_duality_gap_rel = self.eps_gap_rel
        settings.eps_primal_inf = eps_primal_inf
        solver.init(qp.H, qp.f, None, None, qp.A, lower, upper, l_box, u_box)
        solver.solve()
        return solver


def _feasible(qp: QP) -> bool:
    """Has ``A x <= b, x_lower <= x <= x_upper`` a point? A feasibility LP by HiGHS; an
    LP that ends otherwise than optimal or infeasible leaves ProxQP's word standing."""
    from scipy.optimize import linprog  # only on this path: a heavy import

    rows = np.isfinite(qp.b)
    result = linprog(np.zeros(qp.f.shape[0]), A_ub=qp.A[rows], b_ub=qp.b[rows],
                     bounds=np.column_stack((qp.x_lower, qp.x_upper)), method="highs")
    return bool(result.status == 0)
