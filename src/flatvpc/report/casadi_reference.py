"""Our own CasADi statement of the problem of one control step, NL-MPC and Flat-MPC, for a
side-by-side benchmark (``flatvpc bench --against casadi``, ``docs/solver.md``).

The problem is written symbolically (CasADi ``SX``) once, when the controller is built,
from the very cost terms and constraints flatvpc's own controller uses
(``control.problem.terms_for``), and solved each step by CasADi's ``sqpmethod`` with a
Gauss-Newton Hessian (given as its ``hess_lag`` function) over qpOASES or DAQP
(``CasadiQP``):

    min_{theta, sigma}  |r(theta)|^2 + rho sigma + eps/2 sigma^2
    s.t.  lo <= c_hard(theta) <= hi,   c_soft(theta) - sigma <= hi,
          c_soft(theta) + sigma >= lo,  sigma >= 0

* NL-MPC (``theta`` the Nc moves, blocked over Np): the exact unicycle arcs summed in
  closed form (eq. 4, ``models.global_model.rollout``) seen through ``camera.H`` (eq. 12);
  the amplitude bounds (eq. 7) are bounds on ``theta`` itself.
* Flat-MPC (``theta`` the Nc image accelerations V): the Brunovsky model (eq. 19)
  ``z = z_base + Kp V``, ``z' = dz_base + Kv V``, the floor points and velocities through
  ``camera.H_inv`` (eq. 13), and the arc-matching commands ``v_j``, ``w_j`` and end turn
  rates ``w_end_j`` of ``FlatPredictor._arcs`` / ``_headings``.
* The residuals ``r`` are eq. (6)'s tracking rows (Q), the optional R and terminal rows of
  ``CostWeights`` and Flat-MPC's V smoothing (``FlatModel.RV``); the visibility rows
  (eq. 8, forbidden areas, terminal box) share one slack ``sigma`` with the exact penalty
  ``rho = SolverOptions.soft_penalty``, here an NLP variable (``eps`` as flatvpc's QP).
* sqpmethod works on ``xi = theta / (1 + |theta0|_inf)`` (``theta0`` the warm start), so
  that its absolute stop on the step, ``min_step_size = SolverOptions.tol_step``, is
  flatvpc's relative one; its line search halves the step up to 20 times (as flatvpc's
  backtracking), on CasADi's own L1 merit; its second-order corrections are off.

``CasadiController`` runs it in the same IMC loop as ``VisualPredictiveController``
(``control.vpc.IMCLoop``), with flatvpc's predictor as internal model, its ``prepare``,
``initial_guess`` (the last solution shifted) and ``commit``: only the optimisation
differs. CasADi is the ``bench`` extra, imported when a controller is built.
"""

from __future__ import annotations

import contextlib
import ctypes
import io
import os
import sys
import time
from collections.abc import Iterator
from enum import Enum
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from flatvpc.control.config import VPCConfig
from flatvpc.control.constraints import (
    Amplitude,
    Constraint,
    DecisionBox,
    Forbidden,
    ImageBox,
    Rate,
    TerminalBox,
    TurnRateEnd,
)
from flatvpc.control.costs import CommandPenalty, Cost, RatePenalty, Smoothing, Terminal, Tracking
from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse, ForbiddenArea
from flatvpc.control.predictors import (
    FlatPredictor,
    MovesPrediction,
    NonlinearPredictor,
    Prediction,
    StepState,
)
from flatvpc.control.predictors.flat import FlatPrediction
from flatvpc.control.problem import terms_for
from flatvpc.control.rows import BIG
from flatvpc.control.solver import SolveStatus
from flatvpc.control.vpc import (
    FailurePolicy,
    IMCLoop,
    IMCSample,
    SolveFailedError,
    StepResult,
    StepStatus,
)
from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_instance
from flatvpc.types import Command, FloatArray, PxN2, Theta

#: The slack's own curvature in the objective, as in flatvpc's QP: ``max(1e-6, 1e-8 rho)``.
_EPS_SLACK, _EPS_SLACK_REL = 1e-6, 1e-8
#: Levenberg-Marquardt floor on the Gauss-Newton Hessian, relative to its mean diagonal
#: (flatvpc's QP has the same): keeps the QP Hessian definite where a command does not
#: move the image (``w`` at ``v = 0``).
_LM = 1e-9
#: Chord lengths below sqrt of this are clamped, as in ``FlatPredictor._arcs``.
_TINY = 1e-12
#: sqpmethod's line search: halvings of the step, as flatvpc's backtracking.
_LINE_SEARCH_STEPS, _LINE_SEARCH_BETA = 20, 0.5
#: sqpmethod's KKT test: primal infeasibility and Lagrangian gradient (inf-norms) below
#: these; on these problems its other test, the step below ``SolverOptions.tol_step``
#: (flatvpc's own), almost always ends the solve first.
_TOL_PRIMAL, _TOL_DUAL = 1e-6, 1e-6
#: sqpmethod's return statuses that are a converged step (KKT test met, or the step below
#: ``min_step_size``: flatvpc's own stopping test, through the scaling of ``solve``).
_CONVERGED = frozenset({"Solve_Succeeded", "Search_Direction_Becomes_Too_Small"})


class CasadiQP(Enum):
    """The QP solver behind CasADi's ``sqpmethod`` (its conic plugin names)."""

    QPOASES = "qpoases"
    DAQP = "daqp"


def casadi_module() -> Any:
    """``casadi`` (the ``bench`` extra), imported on use: ``ModuleNotFoundError`` (name
    ``casadi``) when it is not installed."""
    import casadi

    return casadi


@contextlib.contextmanager
def _silenced() -> Iterator[None]:
    """Nothing printed while a solver is built: qpOASES prints its banner with each of its
    memories, through CasADi's output (Python's ``sys.stdout``) or C's (descriptor 1)."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).fflush(None)  # C's buffered output goes to /dev/null too
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


# ---------------------------------------------------------------------- symbolic models
class _Symbolic(NamedTuple):
    """What the decision vector predicts, symbolically (the CasADi ``Evaluation``)."""

    theta: Any  # SX (n, 1)
    uv: Any  # SX (Np, 2) model image points at samples k+1..k+Np
    commands: Any  # SX (Nu, 2)
    weights: FloatArray  # (Nu,) periods each command lasts
    turn_end: Any | None  # SX (Np, 1): Flat-MPC's arc-end turn rates
    moves_are_commands: bool  # NL-MPC: theta holds the commands themselves


class _Params(NamedTuple):
    """The step's parameters, symbolically; ``model`` are the predictor's own."""

    model: list[Any]  # NL: [x0 (3, 1)]; Flat: [z_base (Np+1, 2), dz_base, direction]
    target: Any  # SX (Np, 2) the model's target r_j - d_j
    disturbance: Any  # SX (Np, 2) d_j
    u_prev: Any  # SX (1, 2) the command running now
    scale: Any  # SX (1, 1) theta = scale * xi, the solver's variable (``CasadiStepSolver``)

    def vector(self, ca: Any) -> Any:
        """All of them in one column: what ``pack`` fills, then the scale."""
        return ca.vertcat(*(ca.vec(m) for m in (*self.model, self.target, self.disturbance,
                                                 self.u_prev)), self.scale)


def pack(model_values: list[FloatArray], target_px: PxN2, disturbance_px: PxN2,
         u_prev: Command) -> FloatArray:
    """The numeric parameters of ``_Params.vector`` but the scale (which ``CasadiStepSolver``
    sets): the arrays one after the other, each column-major as CasADi vectorises."""
    parts = [np.asarray(v, dtype=float).reshape(np.shape(v)[0] if np.ndim(v) else 1, -1)
             for v in (*model_values, target_px, disturbance_px)]
    return np.concatenate([*(p.T.reshape(-1) for p in parts), np.asarray(u_prev, float)])


def _sinc(ca: Any, a: Any) -> Any:
    """sin(a)/a, 1 at a = 0 (``unicycle.sinc``), with a finite derivative everywhere."""
    safe = ca.if_else(a == 0, 1.0, a)
    return ca.if_else(a == 0, 1.0, ca.sin(safe) / safe)


def _homography(ca: Any, M: FloatArray, x: Any, y: Any) -> tuple[Any, Any, Any]:
    """``(q_x, q_y, m3)`` of the homography M at the points (x, y) (columns)."""
    m1 = M[0, 0] * x + M[0, 1] * y + M[0, 2]
    m2 = M[1, 0] * x + M[1, 1] * y + M[1, 2]
    m3 = M[2, 0] * x + M[2, 1] * y + M[2, 2]
    return m1 / m3, m2 / m3, m3


def _wrap_half(ca: Any, a: Any) -> Any:
    """Angle wrapped to [-pi/2, pi/2) (``flat._wrap_half``, Python's floored modulo)."""
    return a - np.pi * ca.floor((a + 0.5 * np.pi) / np.pi)


def _moves(ca: Any, theta: Any, Nc: int) -> Any:
    """theta (pairs one after the other) as the (Nc, 2) moves."""
    return ca.reshape(theta, 2, Nc).T


def _nonlinear(ca: Any, predictor: NonlinearPredictor, theta: Any, x0: Any) -> _Symbolic:
    """Eq. (4): the exact arcs of the held moves summed in closed form (``rollout``), seen
    through ``camera.H`` (eq. 12)."""
    h = predictor.horizon
    moves = _moves(ca, theta, h.Nc)
    U = ca.mtimes(ca.DM(predictor.blocking), moves)
    v, w = U[:, 0], U[:, 1]
    half = 0.5 * h.Te_s * w
    turn = h.Te_s * w
    theta_end = x0[2] + ca.cumsum(turn)  # theta_{j+1}
    phi = theta_end - turn + half
    chord = v * h.Te_s * _sinc(ca, half)
    px = x0[0] + ca.cumsum(chord * ca.cos(phi))
    py = x0[1] + ca.cumsum(chord * ca.sin(phi))
    qx, qy, _ = _homography(ca, predictor.camera.H, px, py)
    return _Symbolic(theta, ca.horzcat(qx, qy), moves, predictor.weights, None, True)


def _headings(ca: Any, dpx: Any, dpy: Any, direction: Any, Np: int) -> Any:
    """``flat._headings``: the flat velocity's axis, the first one the model's own (signed
    by ``direction``), unwrapped with period pi (written without the branch: where no step
    reaches pi/2 the unwrapping adds nothing, as the branch skips it)."""
    first = ca.atan2(direction * dpy[0], direction * dpx[0])
    axis = ca.vertcat(first, ca.atan2(dpy[1:], dpx[1:]))
    steps = axis[1:] - axis[:Np]
    turns = ca.cumsum(np.pi * ca.floor(steps / np.pi + 0.5))
    return axis - ca.vertcat(0.0, turns)


def _flat(ca: Any, predictor: FlatPredictor, theta: Any, z_base: Any, dz_base: Any,
          direction: Any) -> _Symbolic:
    """Eq. (19): the Brunovsky trajectory affine in V, its floor points and velocities
    through ``camera.H_inv`` (eq. 13), and the arcs that join them (``FlatPredictor.
    evaluate`` / ``_arcs``): ``w_j = 2 wrap(phi_j - th_j)/Te``, ``v_j = s |d_j| /
    (Te sinc(w_j Te/2))``, ``w_end_j = 2 wrap(th_{j+1} - phi_j)/Te``."""
    h = predictor.horizon
    Np, Te = h.Np, h.Te_s
    V = _moves(ca, theta, h.Nc)
    z = z_base + ca.mtimes(ca.DM(predictor.Kp), V)
    dz = dz_base + ca.mtimes(ca.DM(predictor.Kv), V)
    M = predictor.camera.H_inv
    qx, qy, m3 = _homography(ca, M, z[:, 0], z[:, 1])
    c = dz[:, 0] * M[2, 0] + dz[:, 1] * M[2, 1]
    dpx = (M[0, 0] * dz[:, 0] + M[0, 1] * dz[:, 1] - qx * c) / m3
    dpy = (M[1, 0] * dz[:, 0] + M[1, 1] * dz[:, 1] - qy * c) / m3
    heading = _headings(ca, dpx, dpy, direction, Np)
    cx, cy = qx[1:] - qx[:Np], qy[1:] - qy[:Np]
    phi = ca.atan2(cy, cx)
    w = 2.0 * _wrap_half(ca, phi - heading[:Np]) / Te
    chord_len = ca.sqrt(ca.fmax(cx**2 + cy**2, _TINY))
    ahead = cx * ca.cos(heading[:Np]) + cy * ca.sin(heading[:Np])
    s = ca.if_else(ahead >= 0, 1.0, -1.0)
    v = s * chord_len / (Te * _sinc(ca, 0.5 * Te * w))
    w_end = 2.0 * _wrap_half(ca, heading[1:] - phi) / Te
    return _Symbolic(theta, z[1:, :], ca.horzcat(v, w), predictor.weights, w_end, False)


# ---------------------------------------------------------------------- the terms
def _residuals(ca: Any, term: Cost, ev: _Symbolic, P: _Params) -> Any:
    """A cost term's residual rows (``control.costs``), symbolically."""
    if isinstance(term, Tracking):
        err = ev.uv - P.target
        return ca.vec(err if term.L is None else ca.mtimes(err, ca.DM(term.L.T)))
    if isinstance(term, Terminal):
        return ca.mtimes(ca.DM(term.L), (ev.uv[-1, :] - P.target[-1, :]).T)
    if isinstance(term, CommandPenalty):
        sw = ca.DM(np.sqrt(ev.weights))
        return ca.vec(ca.mtimes(ev.commands, ca.DM(term.L.T)) * ca.repmat(sw, 1, 2))
    if isinstance(term, RatePenalty):
        return ca.vec(ca.mtimes(_increments(ca, ev, P), ca.DM(term.L.T)))
    if isinstance(term, Smoothing):
        V = _moves(ca, ev.theta, ev.theta.numel() // 2)
        return term.sqrt_RV * ca.vec((V[1:, :] - V[:-1, :]).T)
    raise ValueError(f"the CasADi reference has no statement of the cost term {term!r}")


def _increments(ca: Any, ev: _Symbolic, P: _Params) -> Any:
    """``du_j = u_j - u_{j-1}`` with ``u_{-1}`` the running command (``rows.increments``)."""
    n = ev.commands.shape[0]
    return ev.commands - ca.vertcat(P.u_prev, ev.commands[:n - 1, :])


class _Rows(NamedTuple):
    """Two-sided rows ``lo <= expr <= hi`` (infinite sides: free)."""

    expr: Any  # SX (m, 1)
    lo: FloatArray  # (m,)
    hi: FloatArray


def _box(ca: Any, X: Any, lo: FloatArray, hi: FloatArray) -> _Rows:
    """``lo <= X[j] <= hi`` for every row of X (N, 2); +-BIG sides become infinite."""
    n = X.shape[0]
    inf = np.where(np.abs(np.concatenate((lo, hi))) >= BIG, np.inf, 1.0)
    lo_, hi_ = np.where(inf[:2] == np.inf, -np.inf, lo), np.where(inf[2:] == np.inf, np.inf, hi)
    return _Rows(ca.vec(X), np.repeat(lo_, n), np.repeat(hi_, n))


def _clearance(ca: Any, area: ForbiddenArea, uv: Any) -> Any:
    """``ForbiddenArea.clearance`` (px, > 0 outside) of the points uv (N, 2)."""
    if isinstance(area, Circle):
        return ca.sqrt((uv[:, 0] - area.center_px[0]) ** 2
                       + (uv[:, 1] - area.center_px[1]) ** 2) - area.radius_px
    if isinstance(area, Ellipse):
        c, s = np.cos(area.angle_rad), np.sin(area.angle_rad)
        scale = float(area.axes_px.min())
        A = (np.array([[c, s], [-s, c]]) / area.axes_px[:, None]) * scale
        q = ca.mtimes(uv - ca.repmat(ca.DM(area.center_px).T, uv.shape[0], 1), ca.DM(A.T))
        return ca.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2) - scale
    if not isinstance(area, ConvexPolygon):
        raise ValueError(f"the CasADi reference has no statement of the area {area!r}")
    V = area.vertices_px  # counter-clockwise (ConvexPolygon makes it so)
    edges = np.roll(V, -1, axis=0) - V
    normals = np.column_stack((edges[:, 1], -edges[:, 0]))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    dist = ca.mtimes(uv, ca.DM(normals.T)) - ca.repmat(
        ca.DM(np.einsum("ij,ij->i", normals, V)).T, uv.shape[0], 1)
    faces = [dist[:, i] for i in range(len(V))]
    out = faces[0]
    for f in faces[1:]:
        out = ca.fmax(out, f)
    return out


def _rows(ca: Any, term: Constraint, ev: _Symbolic, P: _Params) -> _Rows | None:
    """A constraint's rows (``control.constraints``), symbolically; None when it has none."""
    process = ev.uv + P.disturbance
    if isinstance(term, Amplitude):
        return _box(ca, ev.commands, term.lo, term.hi)
    if isinstance(term, Rate):
        return _box(ca, _increments(ca, ev, P), term.lo, term.hi)
    if isinstance(term, TurnRateEnd):
        if ev.turn_end is None:
            return None
        n = ev.turn_end.shape[0]
        return _Rows(ev.turn_end, np.full(n, term.w_min if term.w_min > -BIG else -np.inf),
                     np.full(n, term.w_max if term.w_max < BIG else np.inf))
    if isinstance(term, DecisionBox):
        n = ev.theta.numel()
        return _Rows(ev.theta, np.full(n, -term.limit), np.full(n, term.limit))
    if isinstance(term, ImageBox):
        return _box(ca, process, term.lo, term.hi)
    if isinstance(term, Forbidden):
        g = _clearance(ca, term.area, process)
        return _Rows(g, np.zeros(g.shape[0]), np.full(g.shape[0], np.inf))
    if isinstance(term, TerminalBox):
        return _box(ca, ev.uv[-1, :] - P.target[-1, :], -term.tol, term.tol)
    raise ValueError(f"the CasADi reference has no statement of the constraint {term!r}")


def _violation(ca: Any, rows: list[_Rows]) -> Any:
    """``max(0, largest violation)`` of the rows (flatvpc's ``hard/soft_violation``)."""
    parts = []
    for r in rows:
        hi, lo = np.isfinite(r.hi), np.isfinite(r.lo)
        if hi.any():
            parts.append(r.expr[np.flatnonzero(hi).tolist()] - ca.DM(r.hi[hi]))
        if lo.any():
            parts.append(ca.DM(r.lo[lo]) - r.expr[np.flatnonzero(lo).tolist()])
    return ca.fmax(0.0, ca.mmax(ca.vertcat(*parts))) if parts else ca.SX(0.0)


def _softened(ca: Any, rows: list[_Rows], sigma: Any) -> _Rows:
    """The soft rows with the slack: ``expr - sigma <= hi`` and ``expr + sigma >= lo``."""
    exprs, lo, hi = [], [], []
    for r in rows:
        up, down = np.flatnonzero(np.isfinite(r.hi)), np.flatnonzero(np.isfinite(r.lo))
        if up.size:
            exprs.append(r.expr[up.tolist()] - sigma)
            lo.append(np.full(up.size, -np.inf))
            hi.append(r.hi[up])
        if down.size:
            exprs.append(r.expr[down.tolist()] + sigma)
            lo.append(r.lo[down])
            hi.append(np.full(down.size, np.inf))
    if not exprs:
        return _Rows(ca.SX(0, 1), np.zeros(0), np.zeros(0))
    return _Rows(ca.vertcat(*exprs), np.concatenate(lo), np.concatenate(hi))


# ---------------------------------------------------------------------- the NLP
class _Solved(NamedTuple):
    """One solve: the decision vector and what the step reports of it."""

    theta: Theta
    status: SolveStatus
    iterations: int
    model_uv_px: PxN2  # (Np, 2) y_m(j) at the solution
    command: Command  # (2,) the first command
    cost: float  # |r|^2 at the solution
    hard_violation: float
    soft_violation: float


class _Statement(NamedTuple):
    """The symbolic pieces of one step's NLP."""

    x: Any  # the solver's variable: xi (theta = scale xi), then sigma if there are soft rows
    p: Any  # parameters
    f: Any  # objective
    g: _Rows  # all the rows
    r: Any  # residuals
    bounds: tuple[FloatArray, FloatArray]  # on theta (then on sigma): divided by the scale
    outputs: list[Any]  # uv, the first command, cost, hard and soft violation


def _symbols(ca: Any, predictor: NonlinearPredictor | FlatPredictor
             ) -> tuple[Any, _Params, _Symbolic]:
    """The solver's variable ``xi`` (``theta = scale xi``), the parameters and the
    prediction of ``predictor``'s model."""
    h = predictor.horizon
    xi, scale = ca.SX.sym("xi", 2 * h.Nc), ca.SX.sym("scale")
    theta = scale * xi
    if isinstance(predictor, NonlinearPredictor):
        model = [ca.SX.sym("x0", 3)]
    else:
        model = [ca.SX.sym("z_base", h.Np + 1, 2), ca.SX.sym("dz_base", h.Np + 1, 2),
                 ca.SX.sym("direction")]
    P = _Params(model, ca.SX.sym("target", h.Np, 2), ca.SX.sym("d", h.Np, 2),
                ca.SX.sym("u_prev", 1, 2), scale)
    ev = (_nonlinear(ca, predictor, theta, model[0]) if isinstance(predictor, NonlinearPredictor)
          else _flat(ca, predictor, theta, *model))
    return xi, P, ev


class _Classified(NamedTuple):
    """The constraint rows by role: in the NLP's g (hard), as bounds on theta, softened."""

    hard: list[_Rows]  # rows of g, never softened
    bounds: list[_Rows]  # NL-MPC's amplitude rows: bounds on theta itself
    soft: list[_Rows]  # visibility rows, sharing the slack


def _classify(ca: Any, constraints: tuple[Constraint, ...], ev: _Symbolic,
              P: _Params) -> _Classified:
    out = _Classified([], [], [])
    for term in constraints:
        rows = _rows(ca, term, ev, P)
        if rows is None:
            continue
        if isinstance(term, Amplitude) and ev.moves_are_commands:
            out.bounds.append(rows)
        else:
            (out.soft if term.soft else out.hard).append(rows)
    return out


def _stacked(ca: Any, rows: list[_Rows]) -> _Rows:
    if not rows:
        return _Rows(ca.SX(0, 1), np.zeros(0), np.zeros(0))
    return _Rows(ca.vertcat(*(q.expr for q in rows)), np.concatenate([q.lo for q in rows]),
                 np.concatenate([q.hi for q in rows]))


def _statement(ca: Any, predictor: NonlinearPredictor | FlatPredictor, costs: tuple[Cost, ...],
               constraints: tuple[Constraint, ...], rho: float) -> _Statement:
    """The NLP of the module docstring from flatvpc's terms."""
    xi, P, ev = _symbols(ca, predictor)
    n = xi.numel()
    r = ca.vertcat(*(_residuals(ca, c, ev, P) for c in costs))
    rows = _classify(ca, constraints, ev, P)
    lbx, ubx = np.full(n, -np.inf), np.full(n, np.inf)
    order = np.arange(n).reshape(-1, 2).T.reshape(-1)  # vec(moves)[i] is theta[order[i]]
    for b in rows.bounds:
        lbx[order] = np.maximum(lbx[order], b.lo)
        ubx[order] = np.minimum(ubx[order], b.hi)
    cost = ca.dot(r, r)
    f, x, g = cost, xi, list(rows.hard)
    if rows.soft:
        sigma = ca.SX.sym("sigma")
        x = ca.vertcat(xi, sigma)
        f = cost + rho * sigma + 0.5 * max(_EPS_SLACK, _EPS_SLACK_REL * rho) * sigma**2
        g.append(_softened(ca, rows.soft, sigma))
        lbx, ubx = np.append(lbx, 0.0), np.append(ubx, np.inf)
    outputs = [ev.uv, ev.commands[0, :], cost, _violation(ca, [*rows.hard, *rows.bounds]),
               _violation(ca, rows.soft)]
    return _Statement(x, P.vector(ca), f, _stacked(ca, g), r, (lbx, ubx), outputs)


def _gauss_newton_hessian(ca: Any, st: _Statement, n_theta: int, rho: float) -> Any:
    """sqpmethod's ``hess_lag``: ``lam_f (2 Jr'Jr + floor)`` whatever the multipliers of the
    rows (Gauss-Newton: no curvature of the residuals or of the rows), with flatvpc's
    Levenberg-Marquardt floor on theta and the slack's own curvature."""
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", st.g.expr.numel())
    Jr = ca.jacobian(st.r, st.x)
    B = 2.0 * ca.mtimes(Jr.T, Jr)
    n_x = st.x.numel()
    on_theta = np.r_[np.ones(n_theta), np.zeros(n_x - n_theta)]
    floor = _LM * ca.fmax(1.0, 0.5 * ca.trace(B[:n_theta, :n_theta]) / n_theta)
    slack = max(_EPS_SLACK, _EPS_SLACK_REL * rho) * (1.0 - on_theta)
    H = lam_f * (B + ca.diag(floor * ca.DM(on_theta) + ca.DM(slack)))
    return ca.Function("gauss_newton_hessian", [st.x, st.p, lam_f, lam_g], [ca.densify(H)])


def _qp_options(qp: CasadiQP) -> dict[str, Any]:
    if qp is CasadiQP.QPOASES:  # dense, quiet; a failed QP is sqpmethod's to report
        # (bounds start inactive: with the default, qpOASES fails to factorise the first
        # working set of the Flat-MPC Nc = 10 QPs, the decision vector being unbounded)
        return {"printLevel": "none", "sparse": False, "schur": False,
                "initialStatusBounds": "inactive", "error_on_fail": False}
    return {"error_on_fail": False}


class _Buffered:
    """A CasADi Function evaluated through its zero-copy buffer: numpy arrays in and out,
    filled in place (a call with converted arguments costs 4 times as much here)."""

    def __init__(self, f: Any) -> None:
        self.buffer, self._trigger = f.buffer()
        self.args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self.args):
            self.buffer.set_arg(i, a.data)
        for i, r in enumerate(self.res):
            self.buffer.set_res(i, r.data)

    def __call__(self) -> bool:
        """Evaluate; False when the evaluation failed."""
        try:
            self._trigger()
        except RuntimeError:
            return False
        return int(self.buffer.ret()) == 0


class _Counts(NamedTuple):
    """sqpmethod's counters, which add up over the calls of one buffer."""

    iterations: int
    evaluations: int  # of f and g (line-search trials)
    searches: int

    @classmethod
    def of(cls, stats: dict[str, Any]) -> _Counts:
        return cls(int(stats["iter_count"]), int(stats["n_call_nlp_fg"]),
                   int(stats["n_call_linesearch"]))


class CasadiStepSolver:
    """One step's NLP (module docstring), built once: ``solve(theta0, p)`` per step."""

    def __init__(self, predictor: NonlinearPredictor | FlatPredictor, costs: tuple[Cost, ...],
                 constraints: tuple[Constraint, ...], config: VPCConfig, qp: CasadiQP) -> None:
        ca = casadi_module()
        opts = config.solver
        st = _statement(ca, predictor, costs, constraints, opts.soft_penalty)
        self.n_theta, self.Np = 2 * predictor.horizon.Nc, predictor.horizon.Np
        self.rows = int(st.g.expr.numel())
        nlp_options = {
            "hess_lag": _gauss_newton_hessian(ca, st, self.n_theta, opts.soft_penalty),
            "qpsol": qp.value, "qpsol_options": _qp_options(qp),
            "max_iter": opts.max_iter, "min_step_size": opts.tol_step,
            "tol_pr": _TOL_PRIMAL, "tol_du": _TOL_DUAL,
            "max_iter_ls": _LINE_SEARCH_STEPS, "beta": _LINE_SEARCH_BETA,
            # (its second-order corrections are left off: with them, sqpmethod ended some
            # first steps from rest at the iteration limit, far from the optimum)
            "second_order_corrections": False,
            "print_header": False, "print_iteration": False, "print_status": False,
            "print_time": False, "error_on_fail": False}
        with _silenced():
            self._solver = _Buffered(ca.nlpsol(
                "flatvpc_step", "sqpmethod", {"x": st.x, "p": st.p, "f": st.f, "g": st.g.expr},
                nlp_options))
        outputs = ca.vertcat(*(ca.vec(o) for o in st.outputs))
        self._outputs = _Buffered(ca.Function("step_outputs", [st.x, st.p], [outputs]))
        # nlpsol's inputs: x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0 (multipliers from 0)
        for arg, value in zip(self._solver.args[2:6], (*st.bounds, st.g.lo, st.g.hi), strict=True):
            arg[:] = value
        self._theta_bounds = (st.bounds[0][:self.n_theta].copy(),
                              st.bounds[1][:self.n_theta].copy())
        self._counts = _Counts(0, 0, 0)

    def solve(self, theta0: Theta, p: FloatArray) -> _Solved | None:
        """sqpmethod from ``theta0`` (the slack from 0) with the parameters ``p`` (``pack``);
        None when it could not evaluate the problem (a prediction that is not finite).

        The solver's variable is ``xi = theta / scale`` with ``scale = 1 + |theta0|_inf``:
        its stop on the step, ``|d xi|_inf <= tol_step``, is then flatvpc's own test
        ``|d theta|_inf <= tol_step (1 + |theta|_inf)`` at the warm start's magnitude (an
        absolute test on theta would ask Flat-MPC's accelerations of some 100 px/s^2 for
        steps at the merit's rounding level, and stall there)."""
        n = self.n_theta
        scale = 1.0 + float(np.abs(theta0).max(initial=0.0))
        x0, params, lbx, ubx = self._solver.args[:4]
        x0[:n] = theta0 / scale
        x0[n:] = 0.0
        params[:-1] = p
        params[-1] = scale
        lbx[:n] = self._theta_bounds[0] / scale
        ubx[:n] = self._theta_bounds[1] / scale
        ok = self._solver()
        stats = self._solver.buffer.stats()
        counts, before = _Counts.of(stats), self._counts
        self._counts = counts
        x = self._solver.res[0]
        if not ok or stats["return_status"] == "Non_Regular_Sensitivities" or not np.all(
                np.isfinite(x)):
            return None
        self._outputs.args[0][:], self._outputs.args[1][:] = x, params
        if not self._outputs():
            return None
        out, n = self._outputs.res[0], 2 * self.Np
        return _Solved(x[:self.n_theta] * scale,
                       _status(stats["return_status"], counts.evaluations - before.evaluations
                               - (counts.searches - before.searches), counts.iterations),
                       counts.iterations, out[:n].reshape(2, self.Np).T.copy(),
                       out[n:n + 2].copy(), float(out[n + 2]), float(out[n + 3]),
                       float(out[n + 4]))


def _status(return_status: str, extra_trials: int, iterations: int) -> SolveStatus:
    """flatvpc's ``SolveStatus`` for sqpmethod's ending. sqpmethod takes the last trial of a
    line search that found no decrease, and then stops on the tiny step that results: a
    stop on the step size after a search that used all its trials is a stall (told from
    the counts: a search that succeeds at once evaluates once)."""
    if (return_status == "Search_Direction_Becomes_Too_Small"
            and extra_trials >= _LINE_SEARCH_STEPS - 1):
        return SolveStatus.STALLED
    if return_status in _CONVERGED:
        return SolveStatus.CONVERGED
    if return_status == "Maximum_Iterations_Exceeded":
        return SolveStatus.MAX_ITER
    return SolveStatus.QP_FAILED if iterations <= 1 else SolveStatus.STALLED


# ---------------------------------------------------------------------- the controller
class CasadiController(IMCLoop):
    """flatvpc's IMC loop (``control.vpc.IMCLoop``) around the CasADi statement of the step:
    the same predictor (internal model, ``prepare``, warm start, ``commit``), the same
    failure policy, clipping and ``StepResult``; ``solve_time_s`` is measured around the
    whole step as ``VisualPredictiveController.step`` does. A ``control.controllers.
    Controller``: ``sim.closed_loop.run_closed_loop`` drives it."""

    def __init__(self, config: VPCConfig, camera: Camera, x0_m_rad: ArrayLike,
                 u_prev: ArrayLike = (0.0, 0.0), *, qp: CasadiQP = CasadiQP.DAQP) -> None:
        self.config: VPCConfig = check_instance("config", config, VPCConfig)
        self.camera: Camera = check_instance("camera", camera, Camera)
        self.qp: CasadiQP = check_instance("qp", qp, CasadiQP)
        predictor = config.model.build(camera, config.horizon, config.limits)
        if not isinstance(predictor, NonlinearPredictor | FlatPredictor) or (
                isinstance(predictor, NonlinearPredictor) and predictor.bounds_amplitude):
            raise ValueError("the CasADi reference states NL-MPC (without the tanh transform) "
                             f"and Flat-MPC only, got the model {type(config.model).__name__}")
        self.predictor: NonlinearPredictor | FlatPredictor = predictor
        self._model = predictor
        costs, constraints = terms_for(config, predictor)
        self.nlp = CasadiStepSolver(predictor, costs, constraints, config, qp)
        self._steps = np.arange(1.0, config.horizon.Np + 1.0)[:, None]
        self.reset(x0_m_rad, u_prev)

    def _reset_memory(self) -> None:
        self._theta: Theta | None = None
        self.predictor.reset()

    @staticmethod
    def parameters(sample: IMCSample, prediction: Prediction) -> FloatArray:
        """The NLP's parameter vector for this sample and its prediction."""
        if isinstance(prediction, FlatPrediction):
            model = [prediction.z_base_px, prediction.dz_base_pxps,
                     np.array([prediction.direction])]
        elif isinstance(prediction, MovesPrediction):
            model = [prediction.x0.reshape(3, 1)]
        else:
            raise TypeError(f"unexpected prediction {type(prediction).__name__}")
        return pack(model, sample.target_px, sample.d_h, sample.u_prev)

    def _outcome(self, sample: IMCSample, solved: _Solved | None, policy: FailurePolicy
                 ) -> tuple[Command, StepStatus, SolveStatus, PxN2, tuple[float, int, float, float]]:
        """The command and the diagnostics by the failure policy (as the VPC's)."""
        if solved is None or solved.status is SolveStatus.QP_FAILED:
            iters = 0 if solved is None else solved.iterations
            if policy is FailurePolicy.RAISE:
                raise SolveFailedError(SolveStatus.QP_FAILED, iters)
            nan = float("nan")
            return (sample.u_prev, StepStatus.SOLVER_FAILED, SolveStatus.QP_FAILED,
                    sample.y_m_px + sample.d_h, (nan, iters, nan, nan))
        converged = solved.status is SolveStatus.CONVERGED
        if not converged and policy is FailurePolicy.RAISE:
            raise SolveFailedError(solved.status, solved.iterations)
        soft = solved.soft_violation
        status = (StepStatus.INFEASIBLE if soft > self.config.solver.visibility_tol_px
                  else StepStatus.OK if converged else StepStatus.NOT_CONVERGED)
        u = solved.command if converged or policy is FailurePolicy.APPLY_BEST else sample.u_prev
        return (u, status, solved.status, solved.model_uv_px + sample.d_h,
                (solved.cost, solved.iterations, max(solved.hard_violation, soft), soft))

    def step(self, y_measured_px: ArrayLike | None, reference_px: ArrayLike,
             u_applied_prev: ArrayLike | None = None, lead_s: float = 0.0,
             on_failure: FailurePolicy = FailurePolicy.APPLY_BEST) -> StepResult:
        """One sample of the IMC loop (``VisualPredictiveController.step``'s arguments and
        result), the optimisation by CasADi."""
        t0 = time.perf_counter()
        inputs = self._check_step_inputs(y_measured_px, reference_px, u_applied_prev, lead_s)
        if type(on_failure) is not FailurePolicy:
            check_instance("on_failure", on_failure, FailurePolicy)
        sample = self._imc_update(inputs)
        prediction = self.predictor.prepare(
            StepState(sample.x_start, sample.y_m_px, sample.u_prev, sample.target_px))
        if prediction is None:  # at rest on the target: stay at rest
            return self._rest(t0, sample)
        solved = self.nlp.solve(prediction.initial_guess(self._theta),
                                self.parameters(sample, prediction))
        u, status, solver_status, pred, (cost, iters, viol, soft) = self._outcome(
            sample, solved, on_failure)
        u = self.config.limits.clip(u, sample.u_prev)
        self._advance(sample, u)
        self._theta = (solved.theta if solved is not None and status is not StepStatus.SOLVER_FAILED
                       else None)
        self.predictor.commit(prediction)
        return self._result(t0, sample, u, status, solver_status, pred, (cost, iters, viol, soft))
