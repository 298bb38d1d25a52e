"""The predictions of NL-MPC (eq. 4) and Flat-MPC (eq. 19-20) as compiled loops.

The same arithmetic as ``predictors/nonlinear.py`` (with ``models/global_model.rollout``)
and ``predictors/flat.py``, written as loops over the horizon; ``tests/control/
test_compiled.py`` checks them against those modules. One decision vector ``theta`` gives
an ``Ev``; ``valid`` is False where the reference path raises (a point behind the camera,
a flat point above the horizon, values that are not finite).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from flatvpc.control.compiled.jit import njit
from flatvpc.types import FloatArray

#: numba keys a cached function on its own file only: this line changes whenever the
#: compiler's options (``jit.py``) change (``tests/control/test_compiled.py`` checks it),
#: so that the machine code of every kernel module is compiled again
DEPENDS_ON = "jit.py e66c3dd32b8f575c"

_TINY = 1e-12
_MIN_DEPTH_M = 1e-9  # models.camera.MIN_DEPTH_M
_SINC_SERIES_BELOW = 1e-3  # models.unicycle._SINC_SERIES_BELOW


class ModelData(NamedTuple):
    """One sample's prediction, as arrays (both models' fields; the other's are dummies).

    ``M``: the camera homography (NL: floor to image) or its inverse (flat); ``x0``: the
    posture where the new command takes effect (NL); ``mid``/``half``: eq. (21)'s transform
    (``tanh``); ``zb``/``dzb``/``Kp``/``Kv``/``direction``: the flat free response, its
    input maps and the direction of motion; ``weights``: periods per held command."""

    flat: bool
    Np: int
    Nc: int
    Te: float
    M: FloatArray
    x0: FloatArray
    tanh: bool
    mid: FloatArray
    half: FloatArray
    zb: FloatArray
    dzb: FloatArray
    Kp: FloatArray
    Kv: FloatArray
    direction: float
    weights: FloatArray


class Ev(NamedTuple):
    """``rows.Evaluation`` of one theta; the Jacobians have no rows without ``jac``."""

    valid: bool
    theta: FloatArray  # (n,)
    uv: FloatArray  # (Np, 2)
    duv: FloatArray  # (Np, 2, n)
    cmd: FloatArray  # (Nu, 2)
    dcmd: FloatArray  # (Nu, 2, n)
    turn: FloatArray  # (Np,) or (0,)
    dturn: FloatArray  # (Np, n) or (0, n)
    weights: FloatArray  # (Nu,)


@njit
def _sinc(a: float) -> float:
    return 1.0 if a == 0.0 else math.sin(a) / a


@njit
def _dsinc(a: float) -> float:
    if abs(a) < _SINC_SERIES_BELOW:
        a2 = a * a
        return -a / 3.0 + a * a2 / 30.0 - a * a2 * a2 / 840.0
    return (a * math.cos(a) - math.sin(a)) / (a * a)


@njit
def _dsinc_over_sinc(a: float) -> float:
    """``unicycle.dsinc_over_sinc``: cot(a) - 1/a, by its series below 0.5."""
    if abs(a) < 0.5:
        a2 = a * a
        return -a * (1.0 / 3.0 + a2 * (1.0 / 45.0 + a2 * (2.0 / 945.0 + a2 * (
            1.0 / 4725.0 + a2 * (2.0 / 93555.0 + a2 * (1382.0 / 638512875.0
                                                       + a2 * (4.0 / 18243225.0)))))))
    return 1.0 / math.tan(a) - 1.0 / a


@njit
def _wrap_half(a: float) -> float:
    return (a + 0.5 * np.pi) % np.pi - 0.5 * np.pi


@njit
def _invalid(theta: FloatArray, Np: int, Nu: int) -> Ev:
    """The ``Ev`` of a theta that predicts nothing."""
    n = theta.size
    return Ev(False, theta, np.zeros((Np, 2)), np.zeros((0, 2, n)), np.zeros((Nu, 2)),
              np.zeros((0, 2, n)), np.zeros(0), np.zeros((0, n)), np.ones(Nu))


@njit
def evaluate(md: ModelData, theta: FloatArray, jac: bool) -> Ev:
    """The model's prediction at ``theta``."""
    if md.flat:
        return flat_evaluate(md, theta, jac)
    return nl_evaluate(md, theta, jac)


# ----------------------------------------------------------------------------- NL-MPC
@njit
def _moves(md: ModelData, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The free moves (Nc, 2) and their derivative (diagonal) through eq. (21)."""
    moves, dmoves = np.empty((md.Nc, 2)), np.ones((md.Nc, 2))
    for i in range(md.Nc):
        for b in range(2):
            t = theta[2 * i + b]
            if md.tanh:
                th = math.tanh(t)
                moves[i, b] = md.mid[b] + md.half[b] * th
                dmoves[i, b] = md.half[b] * (1.0 - th * th)
            else:
                moves[i, b] = t
    return moves, dmoves


@njit
def _arcs_nl(md: ModelData, moves: FloatArray) -> tuple[FloatArray, ...]:
    """The exact arcs of the held commands (``global_model.rollout``): the floor points
    p_1..p_Np, and per period the chord's factors."""
    Np, Te, x0 = md.Np, md.Te, md.x0
    P = np.empty((Np, 2))
    s, c, sn, dx, dy, dcw = (np.empty(Np), np.empty(Np), np.empty(Np), np.empty(Np),
                             np.empty(Np), np.empty(Np))
    th_sum = sx = sy = 0.0
    for j in range(Np):
        v, w = moves[min(j, md.Nc - 1)]
        half = 0.5 * Te * w
        s[j] = _sinc(half)
        turn = Te * w
        th_sum += turn
        phi = (x0[2] + th_sum) - turn + half
        chord = v * Te * s[j]
        c[j], sn[j] = math.cos(phi), math.sin(phi)
        dx[j], dy[j] = chord * c[j], chord * sn[j]
        sx += dx[j]
        sy += dy[j]
        P[j, 0], P[j, 1] = x0[0] + sx, x0[1] + sy
        dcw[j] = v * Te * _dsinc(half) * 0.5 * Te
    return P, s, c, sn, dx, dy, dcw


@njit
def _project(M: FloatArray, P: FloatArray) -> tuple[bool, FloatArray, FloatArray]:
    """Eq. (12) at the floor points P (Np, 2): the pixels, d pixel / d p (Np, 2, 2), and
    whether every point is finite and in front of the camera."""
    Np = P.shape[0]
    uv, J = np.empty((Np, 2)), np.empty((Np, 2, 2))
    for j in range(Np):
        m0 = P[j, 0] * M[0, 0] + P[j, 1] * M[0, 1] + M[0, 2]
        m1 = P[j, 0] * M[1, 0] + P[j, 1] * M[1, 1] + M[1, 2]
        m3 = P[j, 0] * M[2, 0] + P[j, 1] * M[2, 1] + M[2, 2]
        if not (math.isfinite(P[j, 0]) and math.isfinite(P[j, 1]) and m3 > _MIN_DEPTH_M):
            return False, uv, J
        inv = 1.0 / m3
        uv[j, 0], uv[j, 1] = m0 * inv, m1 * inv
        for a in range(2):
            for b in range(2):
                J[j, a, b] = (M[a, b] - uv[j, a] * M[2, b]) * inv
    return True, uv, J


@njit
def nl_evaluate(md: ModelData, theta: FloatArray, jac: bool) -> Ev:
    """Eq. (4): the exact arcs of the held commands, seen by the camera."""
    Np, Nc, Te = md.Np, md.Nc, md.Te
    n = 2 * Nc
    moves, dmoves = _moves(md, theta)
    finite = (math.isfinite(md.x0[0]) and math.isfinite(md.x0[1])
              and math.isfinite(md.x0[2]))
    for i in range(Nc):
        finite = finite and math.isfinite(moves[i, 0]) and math.isfinite(moves[i, 1])
    if not finite:
        return _invalid(theta, Np, Nc)
    P, s, c, sn, dx, dy, dcw = _arcs_nl(md, moves)
    ok, uv, Jh = _project(md.M, P)
    if not ok:
        return _invalid(theta, Np, Nc)
    if not jac:
        return Ev(True, theta, uv, np.zeros((0, 2, n)), moves, np.zeros((0, 2, n)),
                  np.zeros(0), np.zeros((0, n)), md.weights)
    duv = np.zeros((Np, 2, n))
    for j in range(Np):
        for i in range(j + 1):
            m = min(i, Nc - 1)
            # d p_{j+1} / d (v_i, w_i)
            pv0, pv1 = Te * s[i] * c[i], Te * s[i] * sn[i]
            pw0 = (dcw[i] * c[i] - 0.5 * Te * dy[i]) - Te * (P[j, 1] - P[i, 1])
            pw1 = (dcw[i] * sn[i] + 0.5 * Te * dx[i]) + Te * (P[j, 0] - P[i, 0])
            for a in range(2):
                duv[j, a, 2 * m] += Jh[j, a, 0] * pv0 + Jh[j, a, 1] * pv1
                duv[j, a, 2 * m + 1] += Jh[j, a, 0] * pw0 + Jh[j, a, 1] * pw1
    dcmd = np.zeros((Nc, 2, n))
    for m in range(Nc):
        for b in range(2):
            dcmd[m, b, 2 * m + b] = dmoves[m, b]
            if md.tanh:
                for j in range(Np):
                    duv[j, 0, 2 * m + b] *= dmoves[m, b]
                    duv[j, 1, 2 * m + b] *= dmoves[m, b]
    return Ev(True, theta, uv, duv, moves, dcmd, np.zeros(0), np.zeros((0, n)), md.weights)


# ----------------------------------------------------------------------------- Flat-MPC
@njit
def _flat_points(md: ModelData, theta: FloatArray) -> tuple[FloatArray, ...]:
    """The flat trajectory z, z' (Np+1, 2) and ``homography.directional`` through the
    inverse homography: floor points p, velocities p', J and N (Np+1, 2, 2), scales m3."""
    K = md.Np + 1
    z, dz = np.empty((K, 2)), np.empty((K, 2))
    for j in range(K):
        for a in range(2):
            sp = sv = 0.0
            for m in range(md.Nc):
                sp += md.Kp[j, m] * theta[2 * m + a]
                sv += md.Kv[j, m] * theta[2 * m + a]
            z[j, a] = md.zb[j, a] + sp
            dz[j, a] = md.dzb[j, a] + sv
    M = md.M
    p, dp, m3 = np.empty((K, 2)), np.empty((K, 2)), np.empty(K)
    J, N = np.empty((K, 2, 2)), np.empty((K, 2, 2))
    for j in range(K):
        m3[j] = z[j, 0] * M[2, 0] + z[j, 1] * M[2, 1] + M[2, 2]
        inv = 1.0 / m3[j]
        cdot = dz[j, 0] * M[2, 0] + dz[j, 1] * M[2, 1]
        for a in range(2):
            p[j, a] = (z[j, 0] * M[a, 0] + z[j, 1] * M[a, 1] + M[a, 2]) * inv
        for a in range(2):
            dp[j, a] = (dz[j, 0] * M[a, 0] + dz[j, 1] * M[a, 1] - p[j, a] * cdot) * inv
            for b in range(2):
                J[j, a, b] = (M[a, b] - p[j, a] * M[2, b]) * inv
        for a in range(2):
            for b in range(2):
                N[j, a, b] = -(dp[j, a] * M[2, b] + J[j, a, b] * cdot) * inv
    return z, p, dp, J, N, m3


@njit
def _headings(dp: FloatArray, direction: float) -> FloatArray:
    """``flat._headings``: the flat velocity's axis, unwrapped with period pi."""
    K = dp.shape[0]
    axis = np.empty(K)
    for j in range(K):
        axis[j] = math.atan2(dp[j, 1], dp[j, 0])
    axis[0] = math.atan2(direction * dp[0, 1], direction * dp[0, 0])
    big = 0.0
    for j in range(K - 1):
        big = max(big, abs(axis[j + 1] - axis[j]))
    if big < 0.5 * np.pi:
        return axis
    out = np.empty(K)
    out[0] = axis[0]
    total = 0.0
    for j in range(K - 1):
        total += np.rint((axis[j + 1] - axis[j]) / np.pi) * np.pi
        out[j + 1] = axis[j + 1] - total
    return out


@njit
def flat_evaluate(md: ModelData, theta: FloatArray, jac: bool) -> Ev:
    """Eq. (19): the flat trajectory, its floor points, and the arcs that join them."""
    Np, Te = md.Np, md.Te
    n = 2 * md.Nc
    z, p, dp, J, N, m3 = _flat_points(md, theta)
    for j in range(Np + 1):
        if not m3[j] > 0:
            return _invalid(theta, Np, Np)
    heading = _headings(dp, md.direction)
    cmd, turn = np.empty((Np, 2)), np.empty(Np)
    chord, aux = np.empty((Np, 2)), np.empty((Np, 4))  # aux: len, half, sinc, s
    for j in range(Np):
        c0, c1 = p[j + 1, 0] - p[j, 0], p[j + 1, 1] - p[j, 1]
        chord[j, 0], chord[j, 1] = c0, c1
        phi = math.atan2(c1, c0)
        w = 2.0 * _wrap_half(phi - heading[j]) / Te
        half = 0.5 * Te * w
        length = math.sqrt(max(c0 ** 2 + c1 ** 2, _TINY))
        ahead = c0 * math.cos(heading[j]) + c1 * math.sin(heading[j])
        s = 1.0 if ahead >= 0 else -1.0
        sc = _sinc(half)
        cmd[j, 0], cmd[j, 1] = s * length / (Te * sc), w
        turn[j] = 2.0 * _wrap_half(heading[j + 1] - phi) / Te
        aux[j, 0], aux[j, 1], aux[j, 2], aux[j, 3] = length, half, sc, s
    uv = np.empty((Np, 2))
    for j in range(Np):
        uv[j, 0], uv[j, 1] = z[j + 1, 0], z[j + 1, 1]
    if not jac:
        return Ev(True, theta, uv, np.zeros((0, 2, n)), cmd, np.zeros((0, 2, n)), turn,
                  np.zeros((0, n)), md.weights)
    dcmd, dturn = _flat_jacobians(md, dp, J, N, chord, aux, cmd)
    duv = np.zeros((Np, 2, n))
    for j in range(Np):
        for m in range(md.Nc):
            for a in range(2):
                duv[j, a, 2 * m + a] = md.Kp[j + 1, m]
    return Ev(True, theta, uv, duv, cmd, dcmd, turn, dturn, md.weights)


@njit
def _flat_jacobians(md: ModelData, dp: FloatArray, J: FloatArray, N: FloatArray,
                    chord: FloatArray, aux: FloatArray,
                    cmd: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``flat._arc_jacobians``: d commands / d theta (Np, 2, n), d w_end / d theta (Np, n)."""
    Np, Nc, Te = md.Np, md.Nc, md.Te
    n = 2 * Nc
    Dp, Dh = np.empty((Np + 1, 2, n)), np.empty((Np + 1, n))
    for j in range(Np + 1):
        speed2 = max(dp[j, 0] ** 2 + dp[j, 1] ** 2, _TINY)
        for m in range(Nc):
            for b in range(2):
                k = 2 * m + b
                kp, kv = md.Kp[j, m], md.Kv[j, m]
                Dp[j, 0, k], Dp[j, 1, k] = J[j, 0, b] * kp, J[j, 1, b] * kp
                ddp0 = J[j, 0, b] * kv + N[j, 0, b] * kp
                ddp1 = J[j, 1, b] * kv + N[j, 1, b] * kp
                Dh[j, k] = (dp[j, 0] * ddp1 - dp[j, 1] * ddp0) / speed2
    dcmd, dturn = np.empty((Np, 2, n)), np.empty((Np, n))
    for j in range(Np):
        length, half, sc, s = aux[j, 0], aux[j, 1], aux[j, 2], aux[j, 3]
        c0, c1 = chord[j, 0], chord[j, 1]
        len2 = max(length ** 2, _TINY)
        kv = cmd[j, 0] * _dsinc_over_sinc(half) * 0.5 * Te
        for k in range(n):
            dc0, dc1 = Dp[j + 1, 0, k] - Dp[j, 0, k], Dp[j + 1, 1, k] - Dp[j, 1, k]
            dphi = (c0 * dc1 - c1 * dc0) / len2
            dw = (2.0 / Te) * (dphi - Dh[j, k])
            dlen = (c0 * dc0 + c1 * dc1) / length
            dcmd[j, 0, k] = (s / (Te * sc)) * dlen - kv * dw
            dcmd[j, 1, k] = dw
            dturn[j, k] = (2.0 / Te) * (Dh[j + 1, k] - dphi)
    return dcmd, dturn
