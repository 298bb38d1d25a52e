"""``solver.solve_sqp`` as one compiled call: the SQP iterations, the QP assembly, DAQP,
the merit search, the second-order correction and the BFGS phase, with no Python between
them. Every branch follows ``control/solver.py`` (same constants, same order of the
tests), so that the compiled and the reference step give the same iterates;
``tests/control/test_compiled.py`` checks it on sampled problems."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from flatvpc.control.compiled.daqp_c import DAQP_INF, solve_qp
from flatvpc.control.compiled.jit import njit
from flatvpc.control.compiled.predict import ModelData
from flatvpc.control.compiled.terms import Lin, TermData, linearise
from flatvpc.control.solver import (
    _EPS_SLACK,
    _HALVINGS,
    _LM,
    _LM_RETRY,
    _MU0,
    _POWELL,
    NONMONOTONE_AFTER,
    NONMONOTONE_MEMORY,
)
from flatvpc.types import FloatArray, Int32Array

#: numba keys a cached function on its own file only: this line changes whenever a module
#: these functions call changes (``tests/control/test_compiled.py`` checks it), so that
#: their machine code is compiled again
DEPENDS_ON = "daqp_c.py 9c41fa90432578f1 terms.py 22cc5364585ea9e5"

# statuses, in the order of ``solver.SolveStatus``; START_FAILED: no prediction at the
# initial guess nor at zero (the reference raises ValueError)
CONVERGED, MAX_ITER, STALLED, QP_FAILED, START_FAILED = 0, 1, 2, 3, 4
NONMONOTONE_MERIT, MERIT_BACKTRACKING, FIXED_STEP = 0, 1, 2  # ``Globalization``


class Opts(NamedTuple):
    """``SolverOptions`` as numbers, with DAQP's settings struct."""

    globalization: int
    bfgs: bool
    bfgs_after: int
    soc: bool
    max_iter: int
    tol_step: float
    soft_penalty: float
    settings: FloatArray


class Step(NamedTuple):
    """A solved QP: the step in theta, the multipliers of the hard and soft rows."""

    ok: bool
    p: FloatArray
    lam_hard: FloatArray
    lam_soft: FloatArray
    softened: bool


@njit
def _merit(lin: Lin, mu: float, nu: float) -> float:
    hard = 0.0
    for i in range(lin.gh.size):
        hard += max(lin.gh[i], 0.0)
    return lin.cost + mu * hard + nu * lin.sv


@njit
def _absmax(x: FloatArray) -> float:
    """``max |x|`` (0 for no entries)."""
    m = 0.0
    for i in range(x.size):
        m = max(m, abs(x[i]))
    return m


@njit
def _along(x: FloatArray, alpha: float, p: FloatArray) -> FloatArray:
    """``x + alpha p`` (a new array)."""
    out = np.empty(x.size)
    for i in range(x.size):
        out[i] = x[i] + alpha * p[i]
    return out


@njit
def _gradient(lin: Lin) -> FloatArray:
    """``2 Jr' r``, the cost's gradient."""
    n = lin.Jr.shape[1]
    grad = np.zeros(n)
    for i in range(lin.r.size):
        for k in range(n):
            grad[k] += lin.r[i] * lin.Jr[i, k]
    for k in range(n):
        grad[k] *= 2.0
    return grad


@njit
def _gauss_newton(lin: Lin) -> FloatArray:
    """``2 Jr' Jr``: one triangle, mirrored (the same sums, in the same order)."""
    Jr = lin.Jr
    n = Jr.shape[1]
    B = np.empty((n, n))
    for a in range(n):
        for b in range(a, n):
            acc = 0.0
            for i in range(Jr.shape[0]):
                acc += Jr[i, a] * Jr[i, b]
            B[a, b] = B[b, a] = 2.0 * acc
    return B


@njit
def _shifted_rows(g_trial: FloatArray, G: FloatArray, p: FloatArray) -> FloatArray:
    """``g_trial - G p``: the rows seen at the trial point, linearised at the iterate."""
    out = np.empty(g_trial.size)
    for i in range(g_trial.size):
        acc = 0.0
        for k in range(p.size):
            acc += G[i, k] * p[k]
        out[i] = g_trial[i] - acc
    return out


@njit
def bound_rows(md: ModelData, td: TermData) -> int:
    """The first of the 2 n hard rows that are simple bounds on theta (upper rows, then
    lower), or -1: NL-MPC's amplitude rows without eq. (21) (its commands are theta),
    the decision box with it. DAQP takes them as bounds, at a third less time per QP
    than as rows (the same solution)."""
    if md.flat:
        return -1
    if td.amp and not md.tanh:
        return 0
    if td.dbox:
        return (4 * md.Nc if td.amp else 0) + (4 * md.Nc if td.rate else 0)
    return -1


@njit
def _qp_data(lin: Lin, gh: FloatArray, gs: FloatArray, B: FloatArray, rho: float,
             soften: bool, lm: float, nb0: int) -> tuple[FloatArray, ...]:
    """``solver._qp``'s QP in DAQP's form: H, f, A and the bounds (the rows from ``nb0``
    as simple bounds when ``nb0 >= 0``)."""
    n, ph, ps = lin.Jr.shape[1], gh.size, gs.size
    H = np.zeros((n + 1, n + 1))
    trace = 0.0
    for a in range(n):
        trace += B[a, a]
        for b in range(n):
            H[a, b] = B[a, b]
    floor = lm * max(1.0, 0.5 * trace / n)
    for a in range(n):
        H[a, a] += floor
    H[n, n] = max(_EPS_SLACK, 1e-8 * rho)
    f = np.empty(n + 1)
    f[:n] = _gradient(lin)
    f[n] = rho
    rows = ph + ps - (2 * n if nb0 >= 0 else 0)
    A = np.zeros((rows, n + 1))
    bu, bl = np.empty(n + 1 + rows), np.empty(n + 1 + rows)
    for i in range(n + 1):
        bu[i], bl[i] = DAQP_INF, -DAQP_INF
    bl[n] = 0.0
    if nb0 >= 0:  # g_up + p <= 0 and g_low - p <= 0: g_low <= p <= -g_up
        for i in range(n):
            bu[i], bl[i] = min(-gh[nb0 + i], DAQP_INF), max(gh[nb0 + n + i], -DAQP_INF)
    r = 0
    for i in range(ph + ps):
        if nb0 >= 0 and nb0 <= i < nb0 + 2 * n:
            continue
        hard = i < ph
        for k in range(n):
            A[r, k] = lin.Gh[i, k] if hard else lin.Gs[i - ph, k]
        A[r, n] = -1.0 if (soften or not hard) else 0.0
        bu[n + 1 + r] = min(-(gh[i] if hard else gs[i - ph]), DAQP_INF)
        bl[n + 1 + r] = -DAQP_INF
        r += 1
    return H, f, A, bu, bl


@njit
def _qp(lin: Lin, gh: FloatArray, gs: FloatArray, B: FloatArray, rho: float,
        soften: bool, lm: float, settings: FloatArray, warm: Int32Array, nb0: int) -> Step:
    """``solver._qp`` with ``DaqpSolver.solve``: the QP at ``lin`` (row values ``gh``,
    ``gs``) with the Hessian ``B``, the floor ``lm`` and the slack's penalty ``rho``; the
    bound rows (``bound_rows``) as simple bounds unless softened, their multipliers
    returned as the rows' (an upper and a lower row each)."""
    n, ph = lin.Jr.shape[1], gh.size
    nb0 = -1 if soften else nb0
    H, f, A, bu, bl = _qp_data(lin, gh, gs, B, rho, soften, lm, nb0)
    flag, x, lam = solve_qp(H, f, A, bu, bl, settings, warm if not soften else warm[:0])
    ok = flag == 1 or flag == 2
    lam_hard = np.empty(ph)
    r = n + 1
    for i in range(ph):
        if nb0 >= 0 and nb0 <= i < nb0 + 2 * n:
            k = i - nb0
            lam_hard[i] = max(lam[k], 0.0) if k < n else max(-lam[k - n], 0.0)
        else:
            lam_hard[i] = lam[r]
            r += 1
    return Step(ok, x[:n], lam_hard, lam[r:], soften)


@njit
def _solve_qp(lin: Lin, B: FloatArray, rho: float, settings: FloatArray,
              warm: Int32Array, nb0: int) -> Step:
    """``solver._solve_qp``: more regularisation, then the actuator rows softened (``warm``:
    the working set DAQP starts from, the last QP's of the solve; ``nb0``: the bound rows)."""
    step = _qp(lin, lin.gh, lin.gs, B, rho, False, _LM, settings, warm, nb0)
    if not step.ok:
        step = _qp(lin, lin.gh, lin.gs, B, rho, False, _LM_RETRY, settings, warm, nb0)
    if not step.ok:
        step = _qp(lin, lin.gh, lin.gs, B, _MU0, True, _LM_RETRY, settings, warm, nb0)
    return step


@njit
def _better(a: Lin, b: Lin) -> bool:
    va, vb = max(a.hv, a.sv), max(b.hv, b.sv)
    if va > 1e-9 or vb > 1e-9:
        return va < vb
    return a.cost < b.cost


@njit
def _lagrangian_gradient(lin: Lin, step: Step) -> FloatArray:
    """``2 Jr' r + Gh' lam_hard + Gs' lam_soft``."""
    grad = _gradient(lin)
    for k in range(grad.size):
        acc = 0.0
        for i in range(step.lam_hard.size):
            acc += lin.Gh[i, k] * step.lam_hard[i]
        for i in range(step.lam_soft.size):
            acc += lin.Gs[i, k] * step.lam_soft[i]
        grad[k] += acc
    return grad


@njit
def damped_bfgs(B: FloatArray, s: FloatArray, y: FloatArray) -> FloatArray:
    """``solver.damped_bfgs``: Powell-damped BFGS update."""
    n = s.size
    Bs = np.zeros(n)
    sBs = sy = 0.0
    finite = True
    for a in range(n):
        for b in range(n):
            Bs[a] += B[a, b] * s[b]
    for a in range(n):
        sBs += s[a] * Bs[a]
        sy += s[a] * y[a]
        finite = finite and math.isfinite(y[a])
    if not (sBs > 0.0 and math.isfinite(sBs) and finite):
        return B
    y = y.copy()
    if sy < _POWELL * sBs:
        t = (1.0 - _POWELL) * sBs / (sBs - sy)
        sy = 0.0
        for a in range(n):
            y[a] = t * y[a] + (1.0 - t) * Bs[a]
            sy += s[a] * y[a]
    out = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            out[a, b] = B[a, b] + y[a] * y[b] / sy - Bs[a] * Bs[b] / sBs
    return out


@njit
def _corrected(md: ModelData, td: TermData, theta: FloatArray, lin: Lin, p: FloatArray,
               B: FloatArray, trial: Lin, m0: float, mu: float, nu: float,
               o: Opts) -> tuple[bool, FloatArray, Lin]:
    """``_Search._corrected``: the QP with the rows seen at ``theta + p``, tried once."""
    step = _qp(lin, _shifted_rows(trial.gh, lin.Gh, p), _shifted_rows(trial.gs, lin.Gs, p),
               B, o.soft_penalty, False, _LM, o.settings, np.zeros(0, dtype=np.int32),
               bound_rows(md, td))
    if not step.ok:
        return False, theta, lin
    t_c = _along(theta, 1.0, step.p)
    soc = linearise(md, td, t_c, True)
    if soc.valid and _merit(soc, mu, nu) < m0:
        return True, t_c, soc
    return False, theta, lin


@njit
def _backtrack(md: ModelData, td: TermData, theta: FloatArray, lin: Lin, p: FloatArray,
               m0: float, mu: float, nu: float) -> tuple[bool, FloatArray, Lin]:
    """``_Search._backtrack``: halve the step until the merit decreases."""
    alpha = 1.0
    for _ in range(_HALVINGS):
        alpha *= 0.5
        t_b = _along(theta, alpha, p)
        probe = linearise(md, td, t_b, False)
        if probe.valid and _merit(probe, mu, nu) < m0:
            full = linearise(md, td, t_b, True)
            return full.valid, t_b, full
    return False, theta, lin


@njit
def _accept(md: ModelData, td: TermData, theta: FloatArray, lin: Lin, p: FloatArray,
            B: FloatArray, mu: float, nu: float, recent: FloatArray, n_recent: int,
            o: Opts) -> tuple[bool, FloatArray, Lin, int]:
    """``_Search.accept``: the next iterate along ``p`` (ok False: none decreases the
    merit), and the count of merits remembered for the non-monotone reference."""
    t_full = _along(theta, 1.0, p)
    trial = linearise(md, td, t_full, True)
    if o.globalization == FIXED_STEP:
        return trial.valid, t_full, trial, n_recent
    m0 = _merit(lin, mu, nu)
    recent[n_recent] = m0
    n_recent += 1
    if o.globalization == NONMONOTONE_MERIT and n_recent > NONMONOTONE_AFTER:
        for i in range(max(0, n_recent - NONMONOTONE_MEMORY), n_recent):
            m0 = max(m0, recent[i])
    if trial.valid and _merit(trial, mu, nu) < m0:
        return True, t_full, trial, n_recent
    if trial.valid and o.soc:
        ok, t_c, l_c = _corrected(md, td, theta, lin, p, B, trial, m0, mu, nu, o)
        if ok:
            return True, t_c, l_c, n_recent
    ok, t_b, l_b = _backtrack(md, td, theta, lin, p, m0, mu, nu)
    return ok, t_b, l_b, n_recent


@njit
def _start(md: ModelData, td: TermData, theta0: FloatArray) -> tuple[FloatArray, Lin]:
    """``solver._start``: ``theta0``, or zero where it predicts nothing."""
    theta = theta0.copy()
    lin = linearise(md, td, theta, True)
    if not lin.valid:
        theta = np.zeros(theta.size)
        lin = linearise(md, td, theta, True)
    return theta, lin


@njit
def solve(md: ModelData, td: TermData, theta0: FloatArray,
          o: Opts) -> tuple[int, int, FloatArray, Lin]:
    """``solver.solve_sqp``: (status, iterations, theta, its linearisation)."""
    theta, lin = _start(md, td, theta0)
    if not lin.valid:
        return START_FAILED, 0, theta, lin
    mu = nu = _MU0
    recent, n_recent = np.empty(o.max_iter + 1), 0
    bfgs_on, after = False, (o.bfgs_after if o.bfgs else -1)
    Bk = np.zeros((theta.size, theta.size))
    best_theta, best, best_is_lin = theta, lin, True
    status, it = MAX_ITER, 0
    # each QP starts from the working set of the last (the rows are the same all along)
    nb0 = bound_rows(md, td)
    rows = lin.gh.size + lin.gs.size - (2 * theta.size if nb0 >= 0 else 0)
    warm = np.zeros(theta.size + 1 + rows, dtype=np.int32)
    for it in range(1, o.max_iter + 1):
        B = Bk if bfgs_on else _gauss_newton(lin)
        step = _solve_qp(lin, B, o.soft_penalty, o.settings, warm, nb0)
        if not step.ok and bfgs_on:  # back to Gauss-Newton, for good
            bfgs_on, after = False, -1
            B = _gauss_newton(lin)
            step = _solve_qp(lin, B, o.soft_penalty, o.settings, warm, nb0)
        if not step.ok:
            status = QP_FAILED if it == 1 else STALLED
            break
        if not step.softened:  # the merit weights above twice the multipliers
            mu = max(mu, 2.0 * _absmax(step.lam_hard))
            total = 0.0
            for i in range(step.lam_soft.size):
                total += abs(step.lam_soft[i])
            nu = max(nu, 2.0 * total)
        if _absmax(step.p) <= o.tol_step * (1.0 + _absmax(theta)):
            status = CONVERGED
            break
        ok, t_next, l_next, n_recent = _accept(md, td, theta, lin, step.p, B, mu, nu,
                                               recent, n_recent, o)
        if not ok:
            status = STALLED
            break
        if not bfgs_on and after >= 0 and it >= after:
            Bk, bfgs_on = B, True
        if bfgs_on and not step.softened:
            y = _along(_lagrangian_gradient(l_next, step), -1.0,
                       _lagrangian_gradient(lin, step))
            Bk = damped_bfgs(Bk, _along(t_next, -1.0, theta), y)
        theta, lin = t_next, l_next
        best_is_lin = False
        if _better(lin, best):
            best_theta, best, best_is_lin = theta, lin, True
    if status != CONVERGED and not best_is_lin and _better(best, lin):
        theta, lin = best_theta, best
    return status, it, theta, lin
