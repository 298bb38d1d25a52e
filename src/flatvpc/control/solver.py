"""Solvers for one control step.

``solve_sqp``: Gauss-Newton sequential quadratic programming. At each iterate the residuals
and constraints are linearised analytically, and the dense QP

    min_p,sigma  1/2 p' (B + lambda I) p + 2 r'Jr p + rho sigma + 1/2 eps sigma^2
    s.t.         g_hard + G_hard p <= 0,   g_soft + G_soft p <= sigma,   sigma >= 0

with ``B = 2 Jr'Jr`` (``HessianApprox.GAUSS_NEWTON``) and ``lambda`` a small floor relative
to B's mean diagonal, is solved by the QP adapter the options name (DAQP by default). With
``Globalization.MERIT_BACKTRACKING`` the step is accepted by backtracking on the
exact-penalty merit ``F + mu sum max(0, g_hard) + nu max(0, g_soft)`` (``mu``, ``nu`` kept
above the multipliers), after one second-order correction when the options ask for it;
``FIXED_STEP`` takes every full step. The V smoothing of Flat-MPC (``FlatModel.RV``) is
what lets plain Gauss-Newton reach SLSQP's optimum on the optimality sweep
(``docs/solver.md``), so no BFGS phase or non-monotone search is needed.

``solve_slsqp``: scipy's SLSQP on the same cost and constraints (visibility hard), the
reference against which the fast solver is checked (the analogue of the paper's fmincon).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any, NamedTuple

import numpy as np
from scipy.optimize import minimize

from flatvpc.control.options import Globalization, HessianApprox, SolverOptions
from flatvpc.control.problem import Linearisation, StepProblem
from flatvpc.control.qp import QP, QPSolver, QPStatus
from flatvpc.types import FloatArray, Theta

_EPS_SLACK = 1e-6
_MU0 = 1e4  # initial merit weight of actuator violations (px^2 per unit)
_LM = 1e-9  # Levenberg-Marquardt floor on the QP Hessian (relative to its mean diagonal) ...
_LM_RETRY = 1e-5  # ... and when the QP fails on a nearly singular Hessian (e.g. w at v = 0)
_SLSQP_LINESEARCH_FAILED = 8  # scipy SLSQP's exit mode "positive directional derivative"
_SLSQP_FEASIBLE = 1e-8  # largest violation of a point where that stop counts as converged
_HALVINGS = 20  # backtracking halvings before STALLED (down to a step of 1e-6 of the QP's)
#: ``Globalization.NONMONOTONE_MERIT``: monotone for this many iterations, then a step is
#: accepted against the largest of the last NONMONOTONE_MEMORY merits.
NONMONOTONE_AFTER = 8
NONMONOTONE_MEMORY = 10


class SolveStatus(Enum):
    """How the optimiser ended."""

    CONVERGED = "converged"
    MAX_ITER = "max_iter"  # stopped at the iteration limit: best iterate returned
    STALLED = "stalled"  # no step decreased the merit: best iterate returned
    QP_FAILED = "qp_failed"  # the QP solver failed on the first iteration


@dataclass(frozen=True, slots=True)
class SolveOutcome:
    theta: Theta
    status: SolveStatus
    iterations: int
    lin: Linearisation  # at theta


def _merit(lin: Linearisation, mu: float, nu: float) -> float:
    """Exact-penalty merit: ``mu`` weighs the actuator violations, ``nu`` the visibility slack."""
    hard = float(np.maximum(lin.g_hard, 0.0).sum())
    return lin.cost + mu * hard + nu * lin.soft_violation


def safe_linearise(problem: StepProblem, theta: Theta,
                   jacobian: bool = True) -> Linearisation | None:
    """``problem.linearise``, or None where the prediction is undefined or not finite."""
    try:
        lin = problem.linearise(theta, jacobian)
    except (ValueError, FloatingPointError):  # e.g. a trial point above the horizon
        return None
    if not np.isfinite(lin.cost) or (lin.Jr is not None and not np.all(np.isfinite(lin.Jr))):
        return None
    return lin


class _Step(NamedTuple):
    """A solved QP: the step in theta and the multipliers of the hard and soft rows."""

    p: FloatArray
    lam_hard: FloatArray
    lam_soft: FloatArray
    softened: bool  # the actuator rows had to be softened too


def _gauss_newton(lin: Linearisation) -> FloatArray:
    """``2 Jr'Jr``, the Gauss-Newton Hessian of the cost."""
    assert lin.Jr is not None
    return 2.0 * (lin.Jr.T @ lin.Jr)


def _qp(lin: Linearisation, B: FloatArray, rho: float, soften_hard: bool, lm: float) -> QP:
    """The QP at ``lin`` (see the module docstring) with the Hessian ``B`` and the floor
    ``lm``."""
    assert lin.Jr is not None and lin.G_hard is not None and lin.G_soft is not None
    n = lin.Jr.shape[1]
    H = np.zeros((n + 1, n + 1))
    H[:n, :n] = B
    # the floor on B's diagonal (a strided view of H's first n diagonal entries)
    H.ravel()[0:n * (n + 2):n + 2] += lm * max(1.0, 0.5 * float(B.trace()) / n)
    H[n, n] = max(_EPS_SLACK, 1e-8 * rho)  # well scaled against the linear penalty rho
    f = np.append(2.0 * (lin.r @ lin.Jr), rho)
    ph = lin.g_hard.size
    A = np.zeros((ph + lin.g_soft.size, n + 1))
    A[:ph, :n] = lin.G_hard
    A[ph:, :n] = lin.G_soft
    A[ph:, n] = -1.0
    if soften_hard:
        A[:ph, n] = -1.0
    lower = np.full(n + 1, -np.inf)
    lower[n] = 0.0
    return QP(H, f, A, -np.concatenate((lin.g_hard, lin.g_soft)), lower, np.full(n + 1, np.inf))


def _solve_qp(solver: QPSolver, lin: Linearisation, B: FloatArray, rho: float) -> _Step | None:
    """The QP step, retried with more regularisation, then with the actuator rows softened
    (the linearised rows can be inconsistent far from the solution); None if all fail."""
    assert lin.Jr is not None
    n, ph = lin.Jr.shape[1], lin.g_hard.size
    for lm, soften, weight in ((_LM, False, rho), (_LM_RETRY, False, rho), (_LM_RETRY, True, _MU0)):
        sol = solver.solve(_qp(lin, B, weight, soften, lm))
        if sol.status is QPStatus.SOLVED:
            lam = sol.row_multipliers
            return _Step(sol.x[:n], lam[:ph], lam[ph:], soften)
    return None


def _better(a: Linearisation, b: Linearisation, tol: float = 1e-9) -> bool:
    """Is ``a`` a better iterate than ``b``: less infeasible, or as feasible and cheaper."""
    va = max(a.hard_violation, a.soft_violation)
    vb = max(b.hard_violation, b.soft_violation)
    if va > tol or vb > tol:
        return va < vb
    return a.cost < b.cost


class _Search:
    """The globalisation of one solve: the merit weights and the step acceptance."""

    def __init__(self, problem: StepProblem, solver: QPSolver, options: SolverOptions) -> None:
        self.problem, self.solver, self.options = problem, solver, options
        self.mu = self.nu = _MU0
        self.recent: list[float] = []  # merits of the iterates, for the non-monotone search

    def reference(self, lin: Linearisation) -> float:
        """The merit a step must go below: the current one, or with
        ``Globalization.NONMONOTONE_MERIT`` after ``NONMONOTONE_AFTER`` iterations the
        largest of the last ``NONMONOTONE_MEMORY`` (a monotone search crawls along strongly
        curved constraints)."""
        m_now = _merit(lin, self.mu, self.nu)
        self.recent.append(m_now)
        if (self.options.globalization is not Globalization.NONMONOTONE_MERIT
                or len(self.recent) <= NONMONOTONE_AFTER):
            return m_now
        return max(self.recent[-NONMONOTONE_MEMORY:])

    def raise_weights(self, step: _Step) -> None:
        """Keep the merit weights above twice the QP's multipliers (the QP's own exact
        penalty rho only caps the visibility multipliers)."""
        if not step.softened:
            self.mu = max(self.mu, 2.0 * float(np.abs(step.lam_hard).max(initial=0.0)))
            self.nu = max(self.nu, 2.0 * float(np.abs(step.lam_soft).sum()))

    def accept(self, theta: Theta, lin: Linearisation, p: FloatArray, B: FloatArray
               ) -> tuple[Theta, Linearisation] | None:
        """The next iterate from ``theta`` along ``p``; None when no step decreases the
        merit. The full step is linearised with derivatives first (reused when taken)."""
        trial = safe_linearise(self.problem, theta + p)
        if self.options.globalization is Globalization.FIXED_STEP:
            return None if trial is None else (theta + p, trial)
        m0 = self.reference(lin)
        if trial is not None and _merit(trial, self.mu, self.nu) < m0:
            return theta + p, trial
        if trial is not None and self.options.second_order_correction:
            corrected = self._corrected(theta, lin, p, B, trial, m0)
            if corrected is not None:
                return corrected
        return self._backtrack(theta, p, m0)

    def _corrected(self, theta: Theta, lin: Linearisation, p: FloatArray, B: FloatArray,
                   trial: Linearisation, m0: float) -> tuple[Theta, Linearisation] | None:
        """Second-order correction: the QP re-solved with the constraint values seen at
        ``theta + p`` (the full step often lands next to the solution but outside a curved
        constraint: the Maratos effect), tried once."""
        assert lin.G_hard is not None and lin.G_soft is not None
        # (only the rows change: this linearisation builds one QP, nothing reads its
        # violations)
        shifted = lin._replace(g_hard=trial.g_hard - lin.G_hard @ p,
                          g_soft=trial.g_soft - lin.G_soft @ p)
        sol = self.solver.solve(_qp(shifted, B, self.options.soft_penalty, False, _LM))
        if sol.status is not QPStatus.SOLVED:
            return None
        pc = sol.x[:p.size]
        soc = safe_linearise(self.problem, theta + pc)
        if soc is not None and _merit(soc, self.mu, self.nu) < m0:
            return theta + pc, soc
        return None

    def _backtrack(self, theta: Theta, p: FloatArray,
                   m0: float) -> tuple[Theta, Linearisation] | None:
        """Halve the step until the merit decreases (probes with values only)."""
        alpha = 1.0
        for _ in range(_HALVINGS):
            alpha *= 0.5
            probe = safe_linearise(self.problem, theta + alpha * p, jacobian=False)
            if probe is not None and _merit(probe, self.mu, self.nu) < m0:
                full = safe_linearise(self.problem, theta + alpha * p)
                return None if full is None else (theta + alpha * p, full)
        return None


_POWELL = 0.2  # Powell's damping: keep s'y >= _POWELL s'Bs so that B stays positive definite


def damped_bfgs(B: FloatArray, s: FloatArray, y: FloatArray) -> FloatArray:
    """Powell-damped BFGS update of ``B`` for the step ``s`` and gradient change ``y``:
    ``y`` is pulled towards ``B s`` until ``s'y >= 0.2 s'Bs``, so ``B`` stays positive
    definite (Nocedal and Wright, procedure 18.2). A pair that is not finite, or a step
    with ``s'Bs = 0``, leaves ``B`` as it is."""
    Bs = B @ s
    sBs = float(s @ Bs)
    if not (sBs > 0.0 and np.isfinite(sBs) and np.all(np.isfinite(y))):
        return B
    sy = float(s @ y)
    if sy < _POWELL * sBs:
        t = (1.0 - _POWELL) * sBs / (sBs - sy)
        y = t * y + (1.0 - t) * Bs
        sy = float(s @ y)
    return B + np.outer(y, y) / sy - np.outer(Bs, Bs) / sBs


def _lagrangian_gradient(lin: Linearisation, step: _Step) -> FloatArray:
    """Gradient of ``F + lam' g`` at ``lin`` with the multipliers of ``step``."""
    assert lin.Jr is not None and lin.G_hard is not None and lin.G_soft is not None
    return 2.0 * (lin.r @ lin.Jr) + lin.G_hard.T @ step.lam_hard + lin.G_soft.T @ step.lam_soft


class _Hessian:
    """The QP's Hessian: Gauss-Newton, or with ``HessianApprox.GAUSS_NEWTON_BFGS`` a damped
    BFGS approximation of the Lagrangian's Hessian from iteration ``bfgs_after`` on,
    started from the Gauss-Newton one (large residuals and curved constraints, where
    Gauss-Newton converges only linearly)."""

    def __init__(self, options: SolverOptions) -> None:
        self.after = (options.bfgs_after if options.hessian_approx is HessianApprox.GAUSS_NEWTON_BFGS
                      else None)
        self.B: FloatArray | None = None

    def at(self, lin: Linearisation) -> FloatArray:
        return _gauss_newton(lin) if self.B is None else self.B

    def restart(self, lin: Linearisation) -> FloatArray | None:
        """Back to Gauss-Newton after a failed QP (None when it was Gauss-Newton already)."""
        if self.B is None:
            return None
        self.B = None
        self.after = None
        return _gauss_newton(lin)

    def update(self, lin: Linearisation, nxt: Linearisation, s: FloatArray, step: _Step,
               B: FloatArray, it: int) -> None:
        """The secant pair of the accepted step ``s`` (BFGS starts from this iteration's
        Gauss-Newton Hessian ``B`` at iteration ``bfgs_after``)."""
        if self.B is None and self.after is not None and it >= self.after:
            self.B = B
        if self.B is not None and not step.softened:
            self.B = damped_bfgs(self.B, s, _lagrangian_gradient(nxt, step)
                                 - _lagrangian_gradient(lin, step))


def _start(problem: StepProblem, theta0: Theta) -> tuple[Theta, Linearisation]:
    """The initial iterate: ``theta0``, or zero where ``theta0`` predicts nothing."""
    theta = np.asarray(theta0, dtype=float).copy()
    lin = safe_linearise(problem, theta)
    if lin is None:
        theta = np.zeros_like(theta)
        lin = safe_linearise(problem, theta)
        if lin is None:
            raise ValueError("the prediction is undefined at the initial guess")
    return theta, lin


def solve_sqp(problem: StepProblem, theta0: Theta, options: SolverOptions,
              solver: QPSolver) -> SolveOutcome:
    """Gauss-Newton SQP from ``theta0`` (see the module docstring); the best iterate seen
    (least infeasible, then cheapest) is returned when it does not converge."""
    theta, lin = _start(problem, theta0)
    search = _Search(problem, solver, options)
    hessian = _Hessian(options)
    best = (theta, lin)
    status, it = SolveStatus.MAX_ITER, 0
    for it in range(1, options.max_iter + 1):
        B = hessian.at(lin)
        step = _solve_qp(solver, lin, B, options.soft_penalty)
        if step is None and (B_gn := hessian.restart(lin)) is not None:
            B = B_gn
            step = _solve_qp(solver, lin, B, options.soft_penalty)
        if step is None:
            status = SolveStatus.QP_FAILED if it == 1 else SolveStatus.STALLED
            break
        search.raise_weights(step)
        scale = 1.0 + float(np.abs(theta).max())
        if float(np.abs(step.p).max(initial=0.0)) <= options.tol_step * scale:
            status = SolveStatus.CONVERGED  # theta is within tol_step of a stationary point
            break
        nxt = search.accept(theta, lin, step.p, B)
        if nxt is None:
            status = SolveStatus.STALLED
            break
        hessian.update(lin, nxt[1], nxt[0] - theta, step, B, it)
        theta, lin = nxt
        if _better(lin, best[1]):
            best = (theta, lin)
    if status is not SolveStatus.CONVERGED and best[1] is not lin and _better(best[1], lin):
        theta, lin = best
    return SolveOutcome(theta, status, it, lin)


def solve_slsqp(problem: StepProblem, theta0: Theta, maxiter: int = 500) -> SolveOutcome:
    """Reference: scipy SLSQP on the exact cost with all constraints hard.

    The cost is divided by its value at ``theta0`` (same minimisers): SLSQP's stopping test
    is absolute, and costs of 1e4-1e5 px^2 otherwise stop it at its first iterate. A trial
    point where the prediction is undefined (above the horizon) gets a huge cost.
    """
    cache: dict[bytes, Linearisation | None] = {}

    def lin_at(t: FloatArray) -> Linearisation | None:
        key = t.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = safe_linearise(problem, np.array(t))
        return cache[key]

    lin0 = lin_at(np.asarray(theta0, float))
    if lin0 is None or lin0.Jr is None:
        raise ValueError("the prediction is undefined at the initial guess")
    scale = 1.0 / max(lin0.cost, 1e-12)
    fun, constraints = _slsqp_functions(lin_at, lin0, scale)
    options = {"maxiter": maxiter, "ftol": 1e-15}
    res = minimize(fun, np.asarray(theta0, float), jac=True, method="SLSQP",
                   constraints=constraints, options=options)
    nit, success = int(res.nit), bool(res.success)
    if res.status == _SLSQP_LINESEARCH_FAILED:
        # at ftol 1e-15 SLSQP can stop here at its optimum on rounding alone (measured on
        # exp1: the same point to 1e-12 as a run that converged): a restart from the point
        # that does not move it confirms the stop
        x = np.asarray(res.x, float)
        res = minimize(fun, x, jac=True, method="SLSQP", constraints=constraints,
                       options=options)
        nit += int(res.nit)
        success = bool(res.success) or bool(
            np.abs(res.x - x).max() <= 1e-9 * (1.0 + np.abs(x).max()))
    theta = np.asarray(res.x, float)
    lin = safe_linearise(problem, theta)
    if lin is None:
        theta, lin = np.asarray(theta0, float), lin0
    if success and not res.success:  # the confirmed stop counts only at a feasible point
        success = max(lin.hard_violation, lin.soft_violation) <= _SLSQP_FEASIBLE
    status = SolveStatus.CONVERGED if success else SolveStatus.MAX_ITER
    return SolveOutcome(theta, status, nit, lin)


def _slsqp_functions(lin_at: Any, lin0: Linearisation, scale: float) -> tuple[Any, list[dict[str, Any]]]:
    """SLSQP's cost (with gradient) and constraints ``-g >= 0`` from the linearisations."""
    assert lin0.Jr is not None
    n_rows = lin0.g_hard.size + lin0.g_soft.size
    n = lin0.Jr.shape[1]

    def fun(t: FloatArray) -> tuple[float, FloatArray]:
        lin = lin_at(t)
        if lin is None:
            return 1e30, np.zeros(n)
        return lin.cost * scale, 2.0 * scale * (lin.r @ lin.Jr)

    def cons(t: FloatArray) -> FloatArray:
        lin = lin_at(t)
        return np.full(n_rows, -1e6) if lin is None else -np.concatenate((lin.g_hard, lin.g_soft))

    def cons_jac(t: FloatArray) -> FloatArray:
        lin = lin_at(t)
        return np.zeros((n_rows, n)) if lin is None else -np.concatenate((lin.G_hard, lin.G_soft))

    return fun, ([{"type": "ineq", "fun": cons, "jac": cons_jac}] if n_rows else [])
