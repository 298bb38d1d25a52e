"""The costs and constraints of one step (``costs.py``, ``constraints.py``) as compiled
loops over an ``Ev``, in the order ``problem.StepProblem`` stacks them: residuals
(tracking, input penalty, terminal, the flat V smoothing), hard rows (amplitude, rate, the
flat end turn rate, the tanh decision box), soft rows (image box, forbidden areas,
terminal box)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from flatvpc.control.compiled.jit import njit
from flatvpc.control.compiled.predict import Ev, ModelData, evaluate
from flatvpc.types import FloatArray, IntArray

#: numba keys a cached function on its own file only: this line changes whenever a module
#: these functions call changes (``tests/control/test_compiled.py`` checks it), so that
#: their machine code is compiled again
DEPENDS_ON = "predict.py ddbcd460a4d75360"

CIRCLE, ELLIPSE, POLYGON = 0, 1, 2  # the kinds of ``TermData.forbidden``
PENALTY_NONE, PENALTY_U, PENALTY_DELTA_U = 0, 1, 2


class TermData(NamedTuple):
    """The terms of one step and the data they hold fixed (``rows.StepData``).

    ``forbidden`` (F,) kinds, with ``shape`` (F, 7): circle (cx, cy, r), ellipse (cx, cy,
    A (4 entries), scale) with ``q = A (uv - c)``; polygon (first face, faces) into
    ``normals`` (P, 2) and ``offsets`` (P,)."""

    target: FloatArray
    dist: FloatArray
    u_prev: FloatArray
    L_track: FloatArray
    track_identity: bool
    penalty: int
    L_R: FloatArray
    terminal: bool
    L_T: FloatArray
    sqrt_RV: float
    amp: bool
    amp_lo: FloatArray
    amp_hi: FloatArray
    rate: bool
    rate_lo: FloatArray
    rate_hi: FloatArray
    turn: bool
    w_min: float
    w_max: float
    dbox: bool
    dbox_limit: float
    img: bool
    img_lo: FloatArray
    img_hi: FloatArray
    forbidden: IntArray
    shape: FloatArray
    normals: FloatArray
    offsets: FloatArray
    tbox: bool
    tbox_tol: float


class Lin(NamedTuple):
    """``problem.Linearisation``; ``valid`` False where ``safe_linearise`` gives None."""

    valid: bool
    cost: float
    r: FloatArray
    Jr: FloatArray
    gh: FloatArray
    Gh: FloatArray
    gs: FloatArray
    Gs: FloatArray
    hv: float
    sv: float
    ev: Ev


@njit
def _weighted(L: FloatArray, x: FloatArray, dx: FloatArray, scale: FloatArray,
              r: FloatArray, Jr: FloatArray, row: int, jac: bool) -> int:
    """Rows ``scale_j L x_j`` (and ``scale_j L dx_j``) from ``row``; the next free row."""
    for j in range(x.shape[0]):
        for a in range(2):
            r[row] = (L[a, 0] * x[j, 0] + L[a, 1] * x[j, 1]) * scale[j]
            if jac:
                for k in range(Jr.shape[1]):
                    Jr[row, k] = (L[a, 0] * dx[j, 0, k] + L[a, 1] * dx[j, 1, k]) * scale[j]
            row += 1
    return row


@njit
def _increments(ev: Ev, u_prev: FloatArray, jac: bool) -> tuple[FloatArray, FloatArray]:
    """``rows.increments``: u_j - u_{j-1} and its Jacobian."""
    Nu, n = ev.cmd.shape[0], ev.theta.size
    du = np.empty((Nu, 2))
    for j in range(Nu):
        for a in range(2):
            du[j, a] = ev.cmd[j, a] - (u_prev[a] if j == 0 else ev.cmd[j - 1, a])
    if not jac:
        return du, ev.dcmd
    ddu = np.empty((Nu, 2, n))
    for j in range(Nu):
        for a in range(2):
            for k in range(n):
                ddu[j, a, k] = ev.dcmd[j, a, k] - (ev.dcmd[j - 1, a, k] if j > 0 else 0.0)
    return du, ddu


@njit
def residuals(td: TermData, ev: Ev, jac: bool) -> tuple[FloatArray, FloatArray]:
    """The cost's residual rows and, with ``jac``, their Jacobian."""
    Np, Nu, n = ev.uv.shape[0], ev.cmd.shape[0], ev.theta.size
    m = 2 * Np + (2 * Nu if td.penalty != PENALTY_NONE else 0) + (2 if td.terminal else 0)
    m += n - 2 if td.sqrt_RV > 0.0 else 0
    r, Jr = np.empty(m), np.zeros((m if jac else 0, n))
    err = np.empty((Np, 2))
    for j in range(Np):
        err[j, 0], err[j, 1] = ev.uv[j, 0] - td.target[j, 0], ev.uv[j, 1] - td.target[j, 1]
    ones = np.ones(max(Np, Nu))
    if td.track_identity:  # Q = I: the residuals are the errors themselves
        for j in range(Np):
            for a in range(2):
                r[2 * j + a] = err[j, a]
                if jac:
                    for k in range(n):
                        Jr[2 * j + a, k] = ev.duv[j, a, k]
        row = 2 * Np
    else:
        row = _weighted(td.L_track, err, ev.duv, ones, r, Jr, 0, jac)
    if td.penalty == PENALTY_U:  # each held command weighed by the periods it lasts
        sw = np.empty(Nu)
        for j in range(Nu):
            sw[j] = math.sqrt(ev.weights[j])
        row = _weighted(td.L_R, ev.cmd, ev.dcmd, sw, r, Jr, row, jac)
    elif td.penalty == PENALTY_DELTA_U:
        du, ddu = _increments(ev, td.u_prev, jac)
        row = _weighted(td.L_R, du, ddu, ones, r, Jr, row, jac)
    if td.terminal:
        row = _weighted(td.L_T, err[-1:], ev.duv[-1:], ones, r, Jr, row, jac)
    if td.sqrt_RV > 0.0:
        for i in range(n - 2):
            r[row + i] = td.sqrt_RV * (ev.theta[i + 2] - ev.theta[i])
            if jac:
                Jr[row + i, i], Jr[row + i, i + 2] = -td.sqrt_RV, td.sqrt_RV
    return r, Jr


@njit
def _box(x: FloatArray, dx: FloatArray, lo: FloatArray, hi: FloatArray, g: FloatArray,
         G: FloatArray, row: int, jac: bool) -> int:
    """``rows.box_rows``: ``x - hi`` for every entry, then ``lo - x``; the next free row."""
    N, n = x.shape[0], G.shape[1]
    for j in range(N):
        for a in range(2):
            up, low = row + 2 * j + a, row + 2 * N + 2 * j + a
            g[up], g[low] = x[j, a] - hi[a], lo[a] - x[j, a]
            if jac:
                for k in range(n):
                    G[up, k], G[low, k] = dx[j, a, k], -dx[j, a, k]
    return row + 4 * N


@njit
def hard_rows(td: TermData, ev: Ev, jac: bool) -> tuple[FloatArray, FloatArray]:
    """The actuator rows: amplitude (eq. 7), rate (eq. 7), end turn rate, decision box."""
    Nu, n = ev.cmd.shape[0], ev.theta.size
    m = (4 * Nu if td.amp else 0) + (4 * Nu if td.rate else 0)
    m += (2 * ev.turn.size if td.turn else 0) + (2 * n if td.dbox else 0)
    g, G = np.empty(m), np.zeros((m if jac else 0, n))
    row = 0
    if td.amp:
        row = _box(ev.cmd, ev.dcmd, td.amp_lo, td.amp_hi, g, G, row, jac)
    if td.rate:
        du, ddu = _increments(ev, td.u_prev, jac)
        row = _box(du, ddu, td.rate_lo, td.rate_hi, g, G, row, jac)
    if td.turn:
        K = ev.turn.size
        for j in range(K):
            g[row + j], g[row + K + j] = ev.turn[j] - td.w_max, td.w_min - ev.turn[j]
            if jac:
                for k in range(n):
                    G[row + j, k], G[row + K + j, k] = ev.dturn[j, k], -ev.dturn[j, k]
        row += 2 * K
    if td.dbox:
        for i in range(n):
            g[row + i] = ev.theta[i] - td.dbox_limit
            g[row + n + i] = -td.dbox_limit - ev.theta[i]
            if jac:
                G[row + i, i], G[row + n + i, i] = 1.0, -1.0
    return g, G


@njit
def _clearance(td: TermData, f: int, u: float, v: float) -> tuple[float, float, float]:
    """``forbidden.*.clearance`` of area ``f`` at one point: (g, dg/du, dg/dv)."""
    sh = td.shape[f]
    if td.forbidden[f] == POLYGON:
        first, count = int(sh[0]), int(sh[1])
        best, face = -np.inf, first
        for i in range(first, first + count):
            d = u * td.normals[i, 0] + v * td.normals[i, 1] - td.offsets[i]
            if d > best:
                best, face = d, i
        return best, td.normals[face, 0], td.normals[face, 1]
    du, dv = u - sh[0], v - sh[1]
    if td.forbidden[f] == ELLIPSE:
        q0, q1 = du * sh[2] + dv * sh[3], du * sh[4] + dv * sh[5]
        nq = math.hypot(q0, q1)
        e0, e1 = (q0 / nq, q1 / nq) if nq > 1e-12 else (1.0, 0.0)
        return nq - sh[6], e0 * sh[2] + e1 * sh[4], e0 * sh[3] + e1 * sh[5]
    nd = math.hypot(du, dv)
    if nd > 1e-12:
        return nd - sh[2], du / nd, dv / nd
    return nd - sh[2], 1.0, 0.0


@njit
def soft_rows(td: TermData, ev: Ev, jac: bool) -> tuple[FloatArray, FloatArray]:
    """Visibility (eq. 8): image box, forbidden areas, terminal box, on ``y_m + d``."""
    Np, n = ev.uv.shape[0], ev.theta.size
    F = td.forbidden.size
    m = (4 * Np if td.img else 0) + F * Np + (4 if td.tbox else 0)
    g, G = np.empty(m), np.zeros((m if jac else 0, n))
    proc = np.empty((Np, 2))
    for j in range(Np):
        proc[j, 0], proc[j, 1] = ev.uv[j, 0] + td.dist[j, 0], ev.uv[j, 1] + td.dist[j, 1]
    row = 0
    if td.img:
        row = _box(proc, ev.duv, td.img_lo, td.img_hi, g, G, row, jac)
    for f in range(F):
        for j in range(Np):
            c, gu, gv = _clearance(td, f, proc[j, 0], proc[j, 1])
            g[row] = -c
            if jac:
                for k in range(n):
                    G[row, k] = -(gu * ev.duv[j, 0, k] + gv * ev.duv[j, 1, k])
            row += 1
    if td.tbox:
        lo, hi, err = np.empty(2), np.empty(2), np.empty((1, 2))
        for a in range(2):
            lo[a], hi[a] = -td.tbox_tol, td.tbox_tol
            err[0, a] = ev.uv[Np - 1, a] - td.target[Np - 1, a]
        _box(err, ev.duv[-1:], lo, hi, g, G, row, jac)
    return g, G


@njit
def linearise(md: ModelData, td: TermData, theta: FloatArray, jac: bool) -> Lin:
    """``problem.StepProblem.linearise`` followed by ``solver.safe_linearise``'s checks."""
    ev = evaluate(md, theta, jac)
    if not ev.valid:
        empty, n = np.zeros(0), theta.size
        return Lin(False, np.inf, empty, np.zeros((0, n)), empty, np.zeros((0, n)), empty,
                   np.zeros((0, n)), 0.0, 0.0, ev)
    r, Jr = residuals(td, ev, jac)
    gh, Gh = hard_rows(td, ev, jac)
    gs, Gs = soft_rows(td, ev, jac)
    cost = 0.0
    for i in range(r.size):
        cost += r[i] * r[i]
    valid = math.isfinite(cost)
    for i in range(Jr.shape[0]):
        for k in range(Jr.shape[1]):
            valid = valid and math.isfinite(Jr[i, k])
    hv = sv = 0.0
    for i in range(gh.size):
        hv = max(hv, gh[i])
    for i in range(gs.size):
        sv = max(sv, gs[i])
    return Lin(valid, cost, r, Jr, gh, Gh, gs, Gs, hv, sv, ev)
