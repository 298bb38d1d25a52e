"""Solvers for one control step.

``solve_sqp``: Gauss-Newton sequential quadratic programming. At each iterate the residuals
and constraints are linearised analytically, and the dense QP

    min_p,sigma  1/2 p' (B + lambda I) p + 2 r'Jr p + rho sigma + 1/2 eps sigma^2
    s.t.         g_hard + G_hard p <= 0,   g_soft + G_soft p <= sigma,   sigma >= 0

with ``B = 2 Jr'Jr`` (Gauss-Newton) and ``lambda`` a small floor relative to B's mean
diagonal, is solved by DAQP (a dual active-set solver written for embedded MPC). The step
is accepted by backtracking on the exact-penalty merit ``F + mu sum max(0, g_hard) + nu max(0, g_soft)``
(``mu``, ``nu`` kept above the multipliers), with a second-order correction.

The Gauss-Newton Hessian ignores the curvature of the constraints. Where the cost is nearly
flat along a direction that only the constraints pin (Flat-MPC with Nc >= 3 and no smoothing:
alternating image accelerations move the image little and the commands a lot), that
curvature decides the solution and Gauss-Newton steps cycle around it. So after
``_BFGS_AFTER`` iterations without convergence the QP Hessian B becomes a damped BFGS
approximation of the Lagrangian's Hessian, started from the Gauss-Newton one (a step of the
closed loop rarely gets there: 2 iterations is typical). Not with the tanh transform (eq. 21):
it leaves only linear box rows hard, and there the solver stays plain Gauss-Newton with a
monotone line search (measured in ``flatvpc bench``: with BFGS a start from rest went from
16 iterations to the limit; with the non-monotone search one stopped at the limit after
wandering to 15 times the best cost).

``solve_slsqp``: scipy's SLSQP on the same cost and constraints (visibility hard), the
reference against which the fast solver is checked (the analogue of the paper's fmincon).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

import daqp
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from flatvpc.control.config import InputTransform
from flatvpc.control.problem import Linearisation, StepProblem

FloatArray = NDArray[np.float64]

_INF = 1e30  # same as problem._BIG
_EPS_SLACK = 1e-6
_MU0 = 1e4  # initial merit weight of actuator violations (px^2 per unit)
_LM = 1e-9  # Levenberg-Marquardt floor on the QP Hessian (relative to its mean diagonal) ...
_LM_RETRY = 1e-5  # ... and when DAQP fails on a nearly singular Hessian (e.g. w at v = 0)
_NONMONOTONE = 10  # merits remembered by the non-monotone line search ...
_NONMONOTONE_AFTER = 8  # ... which starts after this many iterations
_BFGS_AFTER = 8  # Gauss-Newton iterations before the QP Hessian turns to BFGS
_POWELL = 0.2  # Powell's damping: keep s'y >= _POWELL s'Bs so that B stays positive definite
_HALVINGS = 20  # backtracking halvings before STALLED (down to a step of 1e-6 of the QP's)


class SolveStatus(Enum):
    """How the optimiser ended."""

    CONVERGED = "converged"
    MAX_ITER = "max_iter"  # stopped at the iteration limit: best iterate returned
    STALLED = "stalled"  # no step decreased the merit: best iterate returned
    QP_FAILED = "qp_failed"  # the QP solver failed on the first iteration


@dataclass(frozen=True, slots=True)
class SolveOutcome:
    theta: FloatArray
    status: SolveStatus
    iterations: int
    lin: Linearisation  # at theta


def _merit(lin: Linearisation, mu: float, nu: float) -> float:
    """Exact-penalty merit: ``mu`` weighs the actuator violations, ``nu`` the visibility slack."""
    hard = float(np.maximum(lin.g_hard, 0.0).sum())
    return lin.cost + mu * hard + nu * lin.soft_violation


def _safe_linearise(problem: StepProblem, theta: FloatArray,
                    jacobian: bool = True) -> Linearisation | None:
    try:
        lin = problem.linearise(theta, jacobian)
    except (ValueError, FloatingPointError):  # e.g. a trial point above the horizon
        return None
    if not np.isfinite(lin.cost) or (jacobian and not np.all(np.isfinite(lin.Jr))):
        return None
    return lin


def _gauss_newton(lin: Linearisation) -> FloatArray:
    """``2 Jr'Jr``, the Gauss-Newton Hessian of the cost."""
    return 2.0 * (lin.Jr.T @ lin.Jr)


def _qp(lin: Linearisation, B: FloatArray, rho: float, soften_hard: bool,
        lm: float = _LM) -> tuple[FloatArray, float, int, FloatArray]:
    """One QP at ``lin`` with the Hessian ``B`` plus a Levenberg-Marquardt floor ``lm``
    (relative to the mean diagonal of B / 2, i.e. of Jr'Jr for Gauss-Newton)."""
    n = lin.Jr.shape[1]
    H = np.zeros((n + 1, n + 1))
    H[:n, :n] = B + (lm * max(1.0, 0.5 * float(B.trace()) / n)) * np.eye(n)
    H[n, n] = max(_EPS_SLACK, 1e-8 * rho)  # well scaled against the linear penalty rho
    f = np.zeros(n + 1)
    f[:n] = 2.0 * (lin.r @ lin.Jr)
    f[n] = rho
    ph, ps = lin.g_hard.size, lin.g_soft.size
    A = np.zeros((ph + ps, n + 1))
    A[:ph, :n] = lin.G_hard
    A[ph:, :n] = lin.G_soft
    A[ph:, n] = -1.0
    if soften_hard:
        A[:ph, n] = -1.0
    bu = np.concatenate((np.full(n, _INF), [_INF], -lin.g_hard, -lin.g_soft))
    bl = np.concatenate((np.full(n, -_INF), [0.0], np.full(ph + ps, -_INF)))
    sense = np.zeros(bu.size, dtype=np.int32)
    x, _, flag, info = daqp.solve(H, f, A, bu, bl, sense)
    lam = info["lam"] if isinstance(info, dict) and "lam" in info else np.zeros(bu.size)
    return np.asarray(x, float), float(x[n]) if flag == 1 else np.inf, int(flag), np.asarray(lam)


def _lagrangian_gradient(lin: Linearisation, lam: FloatArray) -> FloatArray:
    """Gradient of ``F + lam' g`` (hard rows, then soft rows) at ``lin``."""
    ph = lin.g_hard.size
    return 2.0 * (lin.r @ lin.Jr) + lin.G_hard.T @ lam[:ph] + lin.G_soft.T @ lam[ph:]


def _bfgs(B: FloatArray, s: FloatArray, y: FloatArray) -> FloatArray:
    """Powell-damped BFGS update of ``B`` for the step ``s`` and gradient change ``y``: ``y``
    is pulled towards ``B s`` until ``s'y >= _POWELL s'Bs``, so ``B`` stays positive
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


def _better(a: Linearisation, b: Linearisation, tol: float = 1e-9) -> bool:
    """Is ``a`` a better iterate than ``b``: less infeasible, or as feasible and cheaper."""
    va = max(a.hard_violation, a.soft_violation)
    vb = max(b.hard_violation, b.soft_violation)
    if va > tol or vb > tol:
        return va < vb
    return a.cost < b.cost


def solve_sqp(problem: StepProblem, theta0: FloatArray) -> SolveOutcome:
    """Gauss-Newton SQP over DAQP from ``theta0`` (see the module docstring)."""
    cfg = problem.config
    rho = cfg.soft_penalty
    theta = np.asarray(theta0, dtype=float).copy()
    lin = _safe_linearise(problem, theta)
    if lin is None:
        theta = np.zeros_like(theta)
        lin = _safe_linearise(problem, theta)
        if lin is None:
            raise ValueError("the prediction is undefined at the initial guess")
    # merit weights, raised above twice the multipliers the QPs report (the QP's own exact
    # penalty rho only caps the visibility multipliers)
    mu = nu = _MU0
    # with the tanh transform only linear box rows remain hard: plain Gauss-Newton with a
    # monotone search (measured: the non-monotone search and BFGS made starts from rest slower)
    plain = cfg.input_transform is InputTransform.TANH
    B: FloatArray | None = None  # BFGS Hessian of the Lagrangian, after _BFGS_AFTER
    recent: list[float] = []
    best = (theta, lin)
    n = theta.size
    status = SolveStatus.MAX_ITER
    it = 0
    for it in range(1, cfg.max_iter + 1):
        H = _gauss_newton(lin) if B is None else B  # this iteration's QP Hessian
        x, _, flag, lam = _qp(lin, H, rho, False)
        if flag != 1:  # a nearly singular Hessian: regularise more
            x, _, flag, lam = _qp(lin, H, rho, False, _LM_RETRY)
        if flag != 1 and B is not None:  # BFGS may have gone astray: restart from Gauss-Newton
            B, H = None, _gauss_newton(lin)
            x, _, flag, lam = _qp(lin, H, rho, False, _LM_RETRY)
        softened = flag != 1
        if softened:  # the linearised actuator rows are inconsistent: soften them this once
            x, _, flag, lam = _qp(lin, H, _MU0, True, _LM_RETRY)
            if flag != 1:
                status = SolveStatus.QP_FAILED if it == 1 else SolveStatus.STALLED
                break
        p = x[:n]
        if not softened and lam.size > n + 1:
            ph = lin.g_hard.size
            mu = max(mu, 2.0 * float(np.abs(lam[n + 1:n + 1 + ph]).max(initial=0.0)))
            nu = max(nu, 2.0 * float(np.abs(lam[n + 1 + ph:]).sum()))
        small = float(np.abs(p).max(initial=0.0)) <= cfg.tol_step * (1.0 + float(np.abs(theta).max()))
        if small:  # converged: theta is within tol_step of the stationary point
            status = SolveStatus.CONVERGED
            break
        m_now = _merit(lin, mu, nu)
        recent.append(m_now)
        # after _NONMONOTONE_AFTER the search becomes non-monotone (the largest of the last
        # few merits): a monotone search crawls along strongly curved constraints
        m0 = m_now if plain or it <= _NONMONOTONE_AFTER else max(recent[-_NONMONOTONE:])
        # full step first, with derivatives (reused by the next iteration when accepted)
        trial = _safe_linearise(problem, theta + p)
        alpha = 1.0
        step = p
        if trial is not None and _merit(trial, mu, nu) >= m0:
            # second-order correction: the full step often lands next to the solution but
            # outside a curved constraint (Maratos effect); re-solve the QP with the
            # constraint values seen at theta + p and try the corrected step once
            corrected = replace(lin, g_hard=trial.g_hard - lin.G_hard @ p,
                                g_soft=trial.g_soft - lin.G_soft @ p)
            xc, _, flag_c, _ = _qp(corrected, H, rho, False)  # same Jr: same Hessian
            if flag_c == 1:
                soc = _safe_linearise(problem, theta + xc[:n])
                if soc is not None and _merit(soc, mu, nu) < m0:
                    trial, step = soc, xc[:n]
                else:
                    trial = None
            else:
                trial = None
        if trial is None:
            for _ in range(_HALVINGS):
                alpha *= 0.5
                probe = _safe_linearise(problem, theta + alpha * p, jacobian=False)
                if probe is not None and _merit(probe, mu, nu) < m0:
                    trial = _safe_linearise(problem, theta + alpha * p)
                    break
        if trial is None:
            status = SolveStatus.STALLED
            break
        if B is None and it >= _BFGS_AFTER and not plain:
            B = H  # BFGS starts from this iteration's Gauss-Newton Hessian
        if B is not None and not softened:  # secant pair of the Lagrangian, this QP's multipliers
            B = _bfgs(B, alpha * step, _lagrangian_gradient(trial, lam[n + 1:])
                      - _lagrangian_gradient(lin, lam[n + 1:]))
        theta, lin = theta + alpha * step, trial
        if _better(lin, best[1]):
            best = (theta, lin)
    if status is not SolveStatus.CONVERGED and best[1] is not lin and _better(best[1], lin):
        theta, lin = best  # the non-monotone search may end above the best point it saw
    return SolveOutcome(theta, status, it, lin)


def solve_slsqp(problem: StepProblem, theta0: FloatArray, maxiter: int = 500) -> SolveOutcome:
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
            cache[key] = _safe_linearise(problem, np.array(t))
        return cache[key]

    lin0 = lin_at(np.asarray(theta0, float))
    if lin0 is None:
        raise ValueError("the prediction is undefined at the initial guess")
    scale = 1.0 / max(lin0.cost, 1e-12)
    n_rows = lin0.g_hard.size + lin0.g_soft.size
    n = lin0.Jr.shape[1]

    def fun(t: FloatArray) -> tuple[float, FloatArray]:
        lin = lin_at(t)
        if lin is None:
            return 1e30, np.zeros(n)
        return lin.cost * scale, 2.0 * scale * (lin.r @ lin.Jr)

    def cons(t: FloatArray) -> FloatArray:
        lin = lin_at(t)
        if lin is None:
            return np.full(n_rows, -1e6)
        return -np.concatenate((lin.g_hard, lin.g_soft))

    def cons_jac(t: FloatArray) -> FloatArray:
        lin = lin_at(t)
        if lin is None:
            return np.zeros((n_rows, n))
        return -np.concatenate((lin.G_hard, lin.G_soft))

    constraints = [{"type": "ineq", "fun": cons, "jac": cons_jac}] if n_rows else []
    res = minimize(fun, np.asarray(theta0, float), jac=True, method="SLSQP", constraints=constraints,
                   options={"maxiter": maxiter, "ftol": 1e-15})
    theta = np.asarray(res.x, float)
    lin = _safe_linearise(problem, theta)
    if lin is None:
        theta, lin = np.asarray(theta0, float), lin0
    status = SolveStatus.CONVERGED if res.success else SolveStatus.MAX_ITER
    return SolveOutcome(theta, status, int(res.nit), lin)
