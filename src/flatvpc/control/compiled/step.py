"""The compiled entry points, called once per step from Python.

``solve_step``: one sample's SQP (``solver.solve_sqp``) on a packed problem.
``imc_step``: a whole ``VisualPredictiveController.step`` of NL-MPC or Flat-MPC on the
controller's state buffer: the IMC update (the internal model replayed with the applied
command, the lead, the disturbance and its rate), the predictor's ``prepare`` and initial
guess, the solve, the failure policy, the clip to the actuator bounds and the commit. Each
phase follows its Python counterpart in ``vpc.py`` and ``predictors/`` (same arithmetic,
same order of the tests); ``tests/control/test_compiled.py`` runs both on closed loops.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from flatvpc.control.compiled.jit import njit
from flatvpc.control.compiled.layout import (
    GAIN,
    HAS_TAIL,
    HORIZON_LINE,
    IMC,
    IS_FLAT,
    IS_TANH,
    KP,
    LIMITS,
    MID_HALF,
    MODEL,
    REST_TOL,
    TAIL_P,
    TAIL_V,
    TE,
    V_START,
    VISIBILITY_TOL,
    H,
    M,
    Q,
    f1,
    f2,
    i1,
    problem,
)
from flatvpc.control.compiled.sqp import CONVERGED, QP_FAILED, START_FAILED, solve
from flatvpc.control.compiled.terms import Lin
from flatvpc.types import FloatArray, IntArray

#: numba keys a cached function on its own file only: this line changes whenever a module
#: these functions call changes (``tests/control/test_compiled.py`` checks it), so that
#: their machine code is compiled again
DEPENDS_ON = "layout.py cd7939dcd4d5237f sqp.py 1927c1cde1d3366c"

_MIN_DEPTH_M = 1e-9  # models.camera.MIN_DEPTH_M
# the state buffer: x (3), u_prev (2), x_prev (3), has x_prev, lead_prev, d (2), rate (2),
# seen, age, direction, has theta, theta (n)
S_X, S_U, S_X_PREV, S_HAS_X_PREV, S_LEAD_PREV, S_D, S_RATE = 0, 3, 5, 8, 9, 10, 12
S_SEEN, S_AGE, S_DIRECTION, S_HAS_THETA, S_THETA = 14, 15, 16, 17, 18
# the output buffer: u (2), status, solver status, cost, iterations, violation, soft
# violation, y_m (2), d (2), measurement valid, predicted process points (Np, 2)
O_U, O_STATUS, O_SOLVER, O_COST, O_ITERS, O_VIOL, O_SOFT = 0, 2, 3, 4, 5, 6, 7
O_Y_M, O_D, O_VALID, O_PRED = 8, 10, 12, 13
# what ``imc_step`` returns: done, or why nothing (or, LEFT_IMAGE, only the model) changed
DONE, BAD_REFERENCE, BAD_APPLIED, LEFT_IMAGE, FAILED = range(5)
# ``vpc.StepStatus`` and ``vpc.FailurePolicy``, in their order
OK, NOT_CONVERGED, INFEASIBLE, INVALID_MEASUREMENT, SOLVER_FAILED = range(5)
APPLY_BEST, HOLD, RAISE = range(3)


@njit
def solve_step(sf: FloatArray, si: IntArray, x0: FloatArray, zb: FloatArray, dzb: FloatArray,
               direction: float, target: FloatArray, dist: FloatArray, u_prev: FloatArray,
               theta0: FloatArray
               ) -> tuple[int, int, FloatArray, float, float, float, FloatArray, FloatArray]:
    """One sample's solve: (status, iterations, theta, cost, hard violation, soft
    violation, commands (Nu, 2), image points (Np, 2))."""
    md, td, o = problem(sf, si, x0, zb, dzb, direction, target, dist, u_prev)
    status, it, theta, lin = solve(md, td, theta0, o)
    return status, it, theta, lin.cost, lin.hv, lin.sv, lin.ev.cmd, lin.ev.uv


class Sample(NamedTuple):
    """``vpc.IMCSample`` with the internal model's image at ``x_start`` (flat's z_0)."""

    x: FloatArray
    x_start: FloatArray
    u_prev: FloatArray
    y_m: FloatArray
    z0: FloatArray
    J: FloatArray
    d: FloatArray
    rate: FloatArray
    seen: bool
    age: float
    d_h: FloatArray
    target: FloatArray


@njit
def _advance(x: FloatArray, v: float, w: float, dt: float) -> FloatArray:
    """``unicycle.step_exact``: the exact arc of (v, w) held for ``dt``."""
    h = 0.5 * w * dt
    c = v * dt * (math.sin(h) / h if h != 0.0 else 1.0)
    ph = x[2] + h
    out = np.empty(3)
    out[0], out[1], out[2] = x[0] + c * math.cos(ph), x[1] + c * math.sin(ph), x[2] + w * dt
    return out


@njit
def _image(Hm: FloatArray, x: FloatArray) -> tuple[bool, FloatArray, FloatArray]:
    """``predictors.base.image_of``: the pixel of floor point ``x[:2]`` and its Jacobian;
    False behind the camera."""
    m = np.empty(3)
    for i in range(3):
        m[i] = x[0] * Hm[i, 0] + x[1] * Hm[i, 1] + Hm[i, 2]
    q, J = np.empty(2), np.empty((2, 2))
    if not m[2] > _MIN_DEPTH_M:
        return False, q, J
    inv = 1.0 / m[2]
    q[0], q[1] = m[0] * inv, m[1] * inv
    for i in range(2):
        for a in range(2):
            J[i, a] = (Hm[i, a] - q[i] * Hm[2, a]) * inv
    return True, q, J


@njit
def _imc_update(sf: FloatArray, si: IntArray, state: FloatArray, ref: FloatArray,
                y: FloatArray, ua: FloatArray, has_ua: bool, lead: float,
                Np: int) -> tuple[bool, Sample]:
    """``IMCLoop._imc_update`` (False: the model left the projection domain)."""
    imc, Hm = f1(sf, si, IMC), f2(sf, si, H)
    x, u_prev = state[S_X:S_X + 3].copy(), state[S_U:S_U + 2].copy()
    if has_ua:
        if state[S_HAS_X_PREV] == 1.0:  # before the first step there is nothing to redo
            x = _advance(state[S_X_PREV:S_X_PREV + 3], ua[0], ua[1],
                         imc[TE] - state[S_LEAD_PREV])
        u_prev[0], u_prev[1] = ua[0], ua[1]
    ok, y_m, J = _image(Hm, x)
    z0, x_start = y_m, x
    if ok and lead != 0.0:
        x_start = _advance(x, u_prev[0], u_prev[1], lead)
        ok, z0, J = _image(Hm, x_start)
    d, rate = state[S_D:S_D + 2].copy(), state[S_RATE:S_RATE + 2].copy()
    seen, age = state[S_SEEN] == 1.0, state[S_AGE]
    if ok and math.isfinite(y[0]) and math.isfinite(y[1]):
        gain = imc[GAIN]
        for a in range(2):
            d_new = y[a] - y_m[a]
            if seen and not math.isnan(gain):
                rate[a] = (1.0 - gain) * rate[a] + gain * (d_new - d[a]) / age
            d[a] = d_new
        seen, age = True, 1.0
    else:
        age += 1.0
    d_h, target = np.empty((Np, 2)), np.empty((Np, 2))
    for j in range(Np):
        for a in range(2):
            d_h[j, a] = d[a] + ((j + 1.0) + (age - 1.0)) * rate[a]
            target[j, a] = ref[j, a] - d_h[j, a]
    return ok, Sample(x, x_start, u_prev, y_m, z0, J, d, rate, seen, age, d_h, target)


@njit
def _target_ahead(sf: FloatArray, si: IntArray, x: FloatArray, target: FloatArray) -> float:
    """``flat.target_ahead_m``: how far ahead of the robot the first target point is on
    the floor (0 on or above the horizon)."""
    hl, Hinv = f1(sf, si, HORIZON_LINE), f2(sf, si, M)
    t0, t1 = target[0, 0], target[0, 1]
    if not hl[0] * t0 + hl[1] * t1 + hl[2] > 0:
        return 0.0
    m0 = t0 * Hinv[0, 0] + t1 * Hinv[0, 1] + Hinv[0, 2]
    m1 = t0 * Hinv[1, 0] + t1 * Hinv[1, 1] + Hinv[1, 2]
    m2 = t0 * Hinv[2, 0] + t1 * Hinv[2, 1] + Hinv[2, 2]
    if m2 == 0.0:
        return 0.0
    inv = 1.0 / m2
    p0, p1 = m0 * inv, m1 * inv
    if not (math.isfinite(p0) and math.isfinite(p1)):
        return 0.0
    ahead: float = (p0 - x[0]) * math.cos(x[2]) + (p1 - x[1]) * math.sin(x[2])
    return ahead


@njit
def _flat_base(sf: FloatArray, si: IntArray, s: Sample,
               direction: float) -> tuple[bool, FloatArray, FloatArray, float]:
    """``FlatPredictor.prepare``: (at rest on the target, z base, z' base, direction)."""
    imc = f1(sf, si, IMC)
    Te, v_start, Np = imc[TE], imc[V_START], s.target.shape[0]
    v_run = s.u_prev[0]
    at_rest = abs(v_run) < v_start
    if not at_rest:  # flat.start_speed
        v0, direction = v_run, (1.0 if v_run > 0 else -1.0)
    else:
        if _target_ahead(sf, si, s.x_start, s.target) * direction < -v_start * Te:
            direction = -direction
        v0 = v_start * direction
    zb, dzb = np.empty((Np + 1, 2)), np.empty((Np + 1, 2))
    if at_rest:
        gap = 0.0
        for j in range(Np):
            for a in range(2):
                gap = max(gap, abs(s.target[j, a] - s.y_m[a]))
        if gap <= imc[REST_TOL]:
            return True, zb, dzb, direction
    th = s.x_start[2]
    vc, vs = v0 * math.cos(th), v0 * math.sin(th)
    dz0 = (s.J[0, 0] * vc + s.J[0, 1] * vs, s.J[1, 0] * vc + s.J[1, 1] * vs)
    for j in range(Np + 1):
        t = j * Te
        for a in range(2):
            zb[j, a], dzb[j, a] = s.z0[a] + t * dz0[a], dz0[a]
    if i1(si, MODEL)[HAS_TAIL] == 1:
        Tp, Tv = f2(sf, si, TAIL_P), f2(sf, si, TAIL_V)
        for j in range(Np + 1):
            for a in range(2):
                ap = av = 0.0
                for i in range(Np):
                    ap += Tp[j, i] * s.target[i, a]
                    av += Tv[j, i] * s.target[i, a]
                zb[j, a] += ap
                dzb[j, a] += av
    return False, zb, dzb, direction


@njit
def _initial_guess(sf: FloatArray, si: IntArray, state: FloatArray, s: Sample,
                   dzb: FloatArray) -> FloatArray:
    """``initial_guess`` of the predictions: the last solution shifted, or cold (flat:
    the target's image velocity in one period; NL: the running command held)."""
    Nc = f2(sf, si, KP).shape[1]
    n = 2 * Nc
    theta = np.zeros(n)
    if state[S_HAS_THETA] == 1.0:
        prev = state[S_THETA:S_THETA + n]
        for i in range(n):  # the moves shifted by one, the last one repeated
            theta[i] = prev[i + 2] if i < n - 2 else prev[i]
        return theta
    model = i1(si, MODEL)
    if model[IS_FLAT] == 1:
        Te = f1(sf, si, IMC)[TE]
        if s.target.shape[0] >= 2:
            for a in range(2):
                theta[a] = ((s.target[1, a] - s.target[0, a]) / Te - dzb[0, a]) / Te
        return theta
    mh, lim = f2(sf, si, MID_HALF), math.tanh(5.0)
    for i in range(Nc):
        for a in range(2):
            u = s.u_prev[a]
            if model[IS_TANH] == 1:
                u = math.atanh(min(max((u - mh[0, a]) / mh[1, a], -lim), lim))
            theta[2 * i + a] = u
    return theta


@njit
def _clip(sf: FloatArray, si: IntArray, u: FloatArray, u_prev: FloatArray) -> FloatArray:
    """``Limits.clip``: within the rate bounds from ``u_prev`` and the amplitude bounds
    (rows du_min, du_max, u_min, u_max; infinite where there is none)."""
    lim = f2(sf, si, LIMITS)
    out = np.empty(2)
    for a in range(2):
        x = u[a] if math.isfinite(u[a]) else 0.0
        x = min(max(x, u_prev[a] + lim[0, a]), u_prev[a] + lim[1, a])
        out[a] = min(max(x, lim[2, a]), lim[3, a])
    return out


@njit
def _commit(sf: FloatArray, si: IntArray, state: FloatArray, s: Sample, u: FloatArray,
            lead: float, theta: FloatArray, keep_theta: bool) -> None:
    """``IMCLoop._advance`` and the warm start, into the state buffer."""
    Te = f1(sf, si, IMC)[TE]
    state[S_X_PREV:S_X_PREV + 3] = s.x_start
    state[S_HAS_X_PREV], state[S_LEAD_PREV] = 1.0, lead
    state[S_X:S_X + 3] = _advance(s.x_start, u[0], u[1], Te - lead)
    state[S_U:S_U + 2] = u
    state[S_D:S_D + 2], state[S_RATE:S_RATE + 2] = s.d, s.rate
    state[S_SEEN], state[S_AGE] = 1.0 if s.seen else 0.0, s.age
    state[S_HAS_THETA] = 1.0 if keep_theta else 0.0
    if keep_theta:
        state[S_THETA:S_THETA + theta.size] = theta


@njit
def _report(out: FloatArray, s: Sample, u: FloatArray, status: int, solver: int,
            diagnostics: tuple[float, int, float, float], uv: FloatArray) -> None:
    """``IMCLoop._result``'s numbers, into the output buffer (predicted: ``uv + d_h``)."""
    valid = s.age == 1.0 and s.seen
    out[O_U:O_U + 2] = u
    out[O_STATUS] = status if valid else INVALID_MEASUREMENT
    out[O_SOLVER] = solver
    out[O_COST], out[O_ITERS], out[O_VIOL], out[O_SOFT] = diagnostics
    out[O_Y_M:O_Y_M + 2], out[O_D:O_D + 2] = s.y_m, s.d
    out[O_VALID] = 1.0 if valid else 0.0
    pred = out[O_PRED:].reshape((s.d_h.shape[0], 2))
    for j in range(pred.shape[0]):
        for a in range(2):
            pred[j, a] = uv[j, a] + s.d_h[j, a]


@njit
def _rest(sf: FloatArray, si: IntArray, state: FloatArray, s: Sample, lead: float,
          out: FloatArray) -> int:
    """``IMCLoop._rest``: the zero command within the rate bounds; no warm start kept."""
    u = _clip(sf, si, np.zeros(2), s.u_prev)
    _commit(sf, si, state, s, u, lead, np.zeros(0), False)
    Qm = f2(sf, si, Q)
    cost = 0.0
    for j in range(s.target.shape[0]):
        e0, e1 = s.target[j, 0] - s.y_m[0], s.target[j, 1] - s.y_m[1]
        cost += e0 * (Qm[0, 0] * e0 + Qm[0, 1] * e1) + e1 * (Qm[1, 0] * e0 + Qm[1, 1] * e1)
    uv = np.empty_like(s.d_h)
    for j in range(uv.shape[0]):
        uv[j, 0], uv[j, 1] = s.y_m[0], s.y_m[1]
    _report(out, s, u, OK, CONVERGED, (cost, 0, 0.0, 0.0), uv)
    return DONE


@njit
def _apply(sf: FloatArray, si: IntArray, state: FloatArray, s: Sample, lead: float,
           policy: int, status: int, it: int, theta: FloatArray, lin: Lin,
           out: FloatArray) -> int:
    """``VisualPredictiveController._outcome_result``, the clip and the commit."""
    failed, converged = status in (QP_FAILED, START_FAILED), status == CONVERGED
    if policy == RAISE and not converged:  # nothing changes; the caller raises
        out[O_SOLVER], out[O_ITERS] = QP_FAILED if failed else status, it
        return FAILED
    if failed:
        nan = math.nan
        u = _clip(sf, si, s.u_prev, s.u_prev)
        uv = np.empty_like(s.d_h)
        for j in range(uv.shape[0]):
            uv[j, 0], uv[j, 1] = s.y_m[0], s.y_m[1]
        _commit(sf, si, state, s, u, lead, theta, False)
        _report(out, s, u, SOLVER_FAILED, QP_FAILED, (nan, it, nan, nan), uv)
        return DONE
    soft = lin.sv
    step_status = (INFEASIBLE if soft > f1(sf, si, IMC)[VISIBILITY_TOL]
                   else OK if converged else NOT_CONVERGED)
    take = converged or policy == APPLY_BEST
    u = _clip(sf, si, lin.ev.cmd[0] if take else s.u_prev, s.u_prev)
    _commit(sf, si, state, s, u, lead, theta, True)
    _report(out, s, u, step_status, status, (lin.cost, it, max(lin.hv, soft), soft), lin.ev.uv)
    return DONE


@njit
def imc_step(sf: FloatArray, si: IntArray, state: FloatArray, ref: FloatArray,
             y: FloatArray, ua: FloatArray, has_ua: bool, lead: float, policy: int,
             out: FloatArray) -> int:
    """One ``VisualPredictiveController.step`` on the state buffer (``y`` NaN: no
    measurement); the numbers of its ``StepResult`` go to ``out``. Returns ``DONE`` or
    why it stopped: a reference or applied command not finite (nothing changed), the
    model out of the projection domain (``x``, ``u_prev`` replayed, as the reference
    does), or the solver's failure under ``RAISE`` (nothing changed)."""
    Np = f2(sf, si, KP).shape[0] - 1
    for j in range(Np):
        if not (math.isfinite(ref[j, 0]) and math.isfinite(ref[j, 1])):
            return BAD_REFERENCE
    if has_ua and not (math.isfinite(ua[0]) and math.isfinite(ua[1])):
        return BAD_APPLIED
    ok, s = _imc_update(sf, si, state, ref, y, ua, has_ua, lead, Np)
    if not ok:  # what the robot really executed took the model out: keep it
        state[S_X:S_X + 3], state[S_U:S_U + 2] = s.x, s.u_prev
        return LEFT_IMAGE
    flat = i1(si, MODEL)[IS_FLAT] == 1
    direction = state[S_DIRECTION]
    zb = dzb = np.zeros((Np + 1, 2))
    if flat:
        rest, zb, dzb, direction = _flat_base(sf, si, s, direction)
        if rest:  # at rest on the target: stay at rest
            return _rest(sf, si, state, s, lead, out)
    theta0 = _initial_guess(sf, si, state, s, dzb)
    md, td, o = problem(sf, si, s.x_start, zb, dzb, direction, s.target, s.d_h, s.u_prev)
    status, it, theta, lin = solve(md, td, theta0, o)
    code = _apply(sf, si, state, s, lead, policy, status, it, theta, lin, out)
    if code == DONE:
        state[S_DIRECTION] = direction  # the predictor's commit
    return code
