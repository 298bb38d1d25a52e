"""Solvers for one control step.

``solve_sqp``: Gauss-Newton sequential quadratic programming. At each iterate the residuals
and constraints are linearised analytically, and the dense QP

    min_p,sigma  1/2 p' (2 Jr'Jr + lambda I) p + 2 r'Jr p + rho sigma + 1/2 eps sigma^2
    s.t.         g_hard + G_hard p <= 0,   g_soft + G_soft p <= sigma,   sigma >= 0

is solved by DAQP (a dual active-set solver written for embedded MPC). The step is accepted
by backtracking on the exact-penalty merit ``F + mu sum max(0, g_hard) + rho max(0, g_soft)``.

``solve_slsqp``: scipy's SLSQP on the same cost and constraints (visibility hard), the
reference against which the fast solver is checked (the analogue of the paper's fmincon).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import daqp
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from flatvpc.control.problem import Linearisation, StepProblem

FloatArray = NDArray[np.float64]

_INF = 1e30  # same as problem._BIG
_EPS_SLACK = 1e-6
_LM = 1e-9  # Levenberg-Marquardt floor on the Gauss-Newton Hessian (relative)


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


def _merit(lin: Linearisation, mu: float, rho: float) -> float:
    hard = float(np.maximum(lin.g_hard, 0.0).sum())
    return lin.cost + mu * hard + rho * lin.soft_violation


def _safe_linearise(problem: StepProblem, theta: FloatArray,
                    jacobian: bool = True) -> Linearisation | None:
    try:
        lin = problem.linearise(theta, jacobian)
    except (ValueError, FloatingPointError):  # e.g. a trial point above the horizon
        return None
    if not np.isfinite(lin.cost) or (jacobian and not np.all(np.isfinite(lin.Jr))):
        return None
    return lin


def _qp(lin: Linearisation, rho: float, soften_hard: bool) -> tuple[FloatArray, float, int, FloatArray]:
    n = lin.Jr.shape[1]
    H = np.zeros((n + 1, n + 1))
    JtJ = lin.Jr.T @ lin.Jr
    H[:n, :n] = 2.0 * JtJ + (_LM * max(1.0, float(JtJ.trace()) / n)) * np.eye(n)
    H[n, n] = _EPS_SLACK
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
    mu = rho
    n = theta.size
    status = SolveStatus.MAX_ITER
    it = 0
    for it in range(1, cfg.max_iter + 1):
        x, _, flag, lam = _qp(lin, rho, False)
        if flag != 1:
            x, _, flag, lam = _qp(lin, 10.0 * rho, True)
            if flag != 1:
                status = SolveStatus.QP_FAILED if it == 1 else SolveStatus.STALLED
                break
        p = x[:n]
        if lam.size > n + 1:
            mu = max(mu, 2.0 * float(np.abs(lam[n + 1:n + 1 + lin.g_hard.size]).max(initial=0.0)))
        small = float(np.abs(p).max(initial=0.0)) <= cfg.tol_step * (1.0 + float(np.abs(theta).max()))
        if small:  # converged: theta is within tol_step of the stationary point
            status = SolveStatus.CONVERGED
            break
        m0 = _merit(lin, mu, rho)
        # full step first, with derivatives (reused by the next iteration when accepted)
        trial = _safe_linearise(problem, theta + p)
        alpha = 1.0
        if trial is None or _merit(trial, mu, rho) >= m0:
            trial = None
            for _ in range(9):
                alpha *= 0.5
                probe = _safe_linearise(problem, theta + alpha * p, jacobian=False)
                if probe is not None and _merit(probe, mu, rho) < m0:
                    trial = _safe_linearise(problem, theta + alpha * p)
                    break
        if trial is None:
            status = SolveStatus.STALLED
            break
        theta, lin = theta + alpha * p, trial
    return SolveOutcome(theta, status, it, lin)


def solve_slsqp(problem: StepProblem, theta0: FloatArray, maxiter: int = 500) -> SolveOutcome:
    """Reference: scipy SLSQP on the exact cost with all constraints hard."""
    cache: dict[bytes, Linearisation] = {}

    def lin_at(t: FloatArray) -> Linearisation:
        key = t.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = problem.linearise(np.array(t))
        return cache[key]

    def fun(t: FloatArray) -> tuple[float, FloatArray]:
        lin = lin_at(t)
        return lin.cost, 2.0 * (lin.r @ lin.Jr)

    def cons(t: FloatArray) -> FloatArray:
        lin = lin_at(t)
        return -np.concatenate((lin.g_hard, lin.g_soft))

    def cons_jac(t: FloatArray) -> FloatArray:
        lin = lin_at(t)
        return -np.concatenate((lin.G_hard, lin.G_soft))

    lin0 = lin_at(np.asarray(theta0, float))
    constraints = []
    if lin0.g_hard.size + lin0.g_soft.size:
        constraints.append({"type": "ineq", "fun": cons, "jac": cons_jac})
    res = minimize(fun, np.asarray(theta0, float), jac=True, method="SLSQP", constraints=constraints,
                   options={"maxiter": maxiter, "ftol": 1e-14})
    theta = np.asarray(res.x, float)
    status = SolveStatus.CONVERGED if res.success else SolveStatus.MAX_ITER
    return SolveOutcome(theta, status, int(res.nit), problem.linearise(theta))
