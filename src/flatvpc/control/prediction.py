"""Prediction models of the controller: what a vector of decision variables predicts.

Both models map the decision vector ``theta`` (2 Nc entries: Nc free moves, held after) to

* the model's image points at samples k+1..k+Np and their Jacobian,
* the commands ``u_j = (v_j, w_j)`` the robot would receive and their Jacobian,

so that the cost and the constraints are assembled the same way for both (``problem.py``).

**NL-MPC** (global model, eq. 4): ``theta`` are the commands themselves (or, with the tanh
transform of eq. 21, ``u = mid + half tanh(theta)``); the roll-out is the exact arc model.

**Flat-MPC** (Brunovsky model, eq. 19): ``theta`` are the image accelerations ``V_j``
(px/s^2), held constant over each period (zero-order hold) so that the flat state
``Z = (z, z')`` is affine in ``theta``. The flat state at sample k is initialised from the
internal model: ``z_k = y_m(k)`` and ``z'_k = J_H(p_m) v0 (cos th_m, sin th_m)`` with ``v0``
the speed applied over the last period (or ``+-v_start`` at rest, see ``FlatContext``).
The command held over period j is the unicycle arc that starts at the predicted floor point
``p_j = G(z_j)`` with the heading of the flat velocity, ``th_j = atan2(s p'_j)``, and ends
exactly at ``p_{j+1} = G(z_{j+1})`` ("arc matching"): with the chord ``d_j = p_{j+1} - p_j``
of direction ``phi_j = atan2(s d_j)``,

    w_j = 2 wrap(phi_j - th_j) / Te,      v_j = s |d_j| / (Te sinc(w_j Te / 2)),

which is the closed-form inverse of the exact discretisation (``unicycle.step_exact``). For
j = 0 the arc starts at the internal model's posture, so the applied command moves the
model exactly to the flat prediction's first point. Inside each period the heading at the
arc's end must also agree with the flat velocity there: ``w_end_j = 2 wrap(th_{j+1} -
phi_j) / Te`` is bounded like w (this closes the loophole of bounds checked only at sample
instants). ``s = +1`` forward, ``-1`` backward, fixed over the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flatvpc.control.config import FlatTail
from flatvpc.models import homography, unicycle
from flatvpc.models.camera import Camera
from flatvpc.models.global_model import rollout

FloatArray = NDArray[np.float64]

_TINY = 1e-12


@dataclass(frozen=True, slots=True)
class Evaluation:
    """What a decision vector predicts (shapes: n = 2 Nc, Nu = commands in the horizon)."""

    uv_px: FloatArray  # (Np, 2) model image at samples k+1..k+Np
    duv: FloatArray | None  # (Np, 2, n); None when only values were asked for
    commands: FloatArray  # (Nu, 2) (v, w) per held period
    dcommands: FloatArray | None  # (Nu, 2, n)
    weights: FloatArray  # (Nu,) how many periods of the horizon each command lasts
    turn_end: FloatArray | None = None  # (Np,) flat only: w needed at each arc's end
    dturn_end: FloatArray | None = None  # (Np, n)


def blocking_matrix(Np: int, Nc: int) -> FloatArray:
    """(Np, Nc) matrix that holds the last of Nc free moves up to sample Np-1."""
    B = np.zeros((Np, Nc))
    B[np.arange(Np), np.minimum(np.arange(Np), Nc - 1)] = 1.0
    return B


class NonlinearPredictor:
    """NL-MPC prediction with the exact global model (eq. 4)."""

    def __init__(self, camera: Camera, Np: int, Nc: int, Te_s: float,
                 tanh_bounds: tuple[FloatArray, FloatArray] | None = None) -> None:
        self.camera, self.Np, self.Nc, self.Te_s = camera, Np, Nc, Te_s
        self.blocking = blocking_matrix(Np, Nc)
        self.weights = self.blocking.sum(axis=0)
        if tanh_bounds is None:
            self._mid = self._half = None
        else:
            lo, hi = tanh_bounds
            self._mid, self._half = 0.5 * (hi + lo), 0.5 * (hi - lo)

    def commands_of(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Free moves (Nc, 2) and d moves / d theta (Nc, 2) (diagonal)."""
        t = theta.reshape(self.Nc, 2)
        if self._mid is None:
            return t, np.ones_like(t)
        th = np.tanh(t)
        return self._mid + self._half * th, self._half * (1.0 - th * th)

    def theta_of(self, moves: FloatArray) -> FloatArray:
        """Decision vector for the free moves (Nc, 2) (inverse of the tanh transform)."""
        if self._mid is None:
            return moves.reshape(-1).copy()
        ratio = np.clip((moves - self._mid) / self._half, -np.tanh(5.0), np.tanh(5.0))
        return np.arctanh(ratio).reshape(-1)

    def evaluate(self, x0: FloatArray, theta: FloatArray, jacobian: bool = True) -> Evaluation:
        moves, dmoves = self.commands_of(theta)
        U = self.blocking @ moves
        pred = rollout(self.camera, x0, U, self.Te_s, jacobian=jacobian)
        if not jacobian:
            return Evaluation(pred.uv_px, None, moves, None, self.weights)
        n = 2 * self.Nc
        # d uv_j / d move_m = sum over the samples that hold move m
        duv = np.einsum("jaic,im->jamc", pred.duv_dU, self.blocking) * dmoves[None, None]
        dcmd = np.zeros((self.Nc, 2, self.Nc, 2))
        idx = np.arange(self.Nc)
        dcmd[idx, 0, idx, 0] = dmoves[:, 0]
        dcmd[idx, 1, idx, 1] = dmoves[:, 1]
        return Evaluation(pred.uv_px, duv.reshape(self.Np, 2, n), moves,
                          dcmd.reshape(self.Nc, 2, n), self.weights)


@dataclass(frozen=True, slots=True)
class FlatContext:
    """What the flat prediction of sample k does not choose: the free response of the
    Brunovsky model from the flat state initialised on the internal model, plus the known
    input offsets of the horizon's tail (see ``FlatPredictor.context``)."""

    z_base_px: FloatArray  # (Np+1, 2) positions at samples 0..Np with theta = 0
    dz_base_pxps: FloatArray  # (Np+1, 2) velocities
    direction: float  # +1 forward, -1 backward


def _wrap_half(a: FloatArray) -> FloatArray:
    """Angle wrapped to [-pi/2, pi/2): the turn between two directions of the same axis."""
    return (a + 0.5 * np.pi) % np.pi - 0.5 * np.pi


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """z component of a x b for a (..., 2) and b (..., 2[, n]) (b may carry a last axis)."""
    if b.ndim == a.ndim + 1:
        return a[..., 0, None] * b[..., 1, :] - a[..., 1, None] * b[..., 0, :]
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


class FlatPredictor:
    """Flat-MPC prediction with the exactly discretised Brunovsky model (eq. 19-20)."""

    def __init__(self, camera: Camera, Np: int, Nc: int, Te_s: float,
                 tail: FlatTail = FlatTail.REFERENCE_VELOCITY) -> None:
        self.camera, self.Np, self.Nc, self.Te_s, self.tail = camera, Np, Nc, Te_s, tail
        Bk = blocking_matrix(Np, Nc)
        if tail is FlatTail.REFERENCE_VELOCITY:
            Bk[Nc:] = 0.0
        j = np.arange(Np + 1)[:, None]
        i = np.arange(Np)[None, :]
        # z_j = z_0 + j Te z'_0 + sum_{i<j} Te^2 (j - i - 1/2) V_i ; z'_j = z'_0 + Te sum_{i<j} V_i
        Kp = np.where(i < j, Te_s**2 * (j - i - 0.5), 0.0) @ Bk
        Kv = np.where(i < j, Te_s, 0.0) @ Bk
        self.Kp, self.Kv = Kp, Kv
        self._Kp_full = np.where(i < j, Te_s**2 * (j - i - 0.5), 0.0)
        self._Kv_full = np.where(i < j, Te_s, 0.0)
        self._tail = np.arange(Np) >= Nc  # samples whose V is not free
        self.t_s = np.arange(Np + 1) * Te_s
        self._tail_map = self._build_tail_map()
        eye = np.eye(2)
        self.Dz = np.einsum("jm,ab->jamb", Kp, eye).reshape(Np + 1, 2, 2 * Nc)
        self.weights = np.ones(Np)

    def context(self, z0_px: FloatArray, dz0_pxps: FloatArray, direction: float,
                target_px: FloatArray | None = None) -> FlatContext:
        """Free response from ``(z0, z0')``. With ``target_px`` (Np, 2), the model's target at
        samples k+1..k+Np, the tail (j >= Nc) follows the target's own image acceleration
        ``A_j`` (the mean of its second differences at j and j+1): ``V_j = A_j`` for
        ``REFERENCE_VELOCITY`` (the image velocity error is held), ``V_j = V_{Nc-1} + A_j -
        A_{Nc-1}`` for ``REFERENCE`` (the acceleration error is held). ``HOLD`` (or no
        target) holds ``V_{Nc-1}``, the paper's blocking."""
        z = z0_px + self.t_s[:, None] * dz0_pxps
        dz = np.broadcast_to(dz0_pxps, (self.Np + 1, 2))
        if self._tail_map is not None and target_px is not None:
            z = z + self._tail_map[0] @ target_px
            dz = dz + self._tail_map[1] @ target_px
        return FlatContext(z, dz, direction)

    def _build_tail_map(self) -> tuple[FloatArray, FloatArray] | None:
        """Linear maps target (Np, 2) -> tail contributions to z and z' (Np+1, 2)."""
        Np, Nc = self.Np, self.Nc
        if self.tail is FlatTail.HOLD or Np < 3 or Nc >= Np:
            return None
        D2 = np.zeros((Np, Np))  # second differences at samples 1..Np, ends copied
        for j in range(1, Np - 1):
            D2[j, j - 1:j + 2] = [1.0, -2.0, 1.0]
        D2[0], D2[-1] = D2[1], D2[-2]
        D2 /= self.Te_s**2
        A = np.vstack((D2[:1], 0.5 * (D2[1:] + D2[:-1])))  # A_j, j = 0..Np-1
        held = 0.0 if self.tail is FlatTail.REFERENCE_VELOCITY else A[Nc - 1]
        off = np.where(self._tail[:, None], A - held, 0.0)
        return self._Kp_full @ off, self._Kv_full @ off

    def flat_trajectory(self, ctx: FlatContext, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Brunovsky positions and velocities at samples 0..Np, each (Np+1, 2)."""
        V = theta.reshape(self.Nc, 2)
        return ctx.z_base_px + self.Kp @ V, ctx.dz_base_pxps + self.Kv @ V

    def _floor(self, z: FloatArray, dz: FloatArray, jacobian: bool):
        """Floor points, velocities (and the homography's J and N) of the flat trajectory;
        ``ValueError`` if a predicted point is on or above the horizon."""
        q, m3, J, dp, N = homography.directional(self.camera.H_inv, z, dz)
        if not m3.min() > 0:
            raise ValueError("flat prediction crosses the horizon line")
        return q, J, dp, N

    def evaluate(self, ctx: FlatContext, theta: FloatArray, jacobian: bool = True) -> Evaluation:
        Te = self.Te_s
        z, dz = self.flat_trajectory(ctx, theta)
        p, Jg, dp, Ng = self._floor(z, dz, jacobian)
        # The robot's axis is the flat velocity's direction modulo pi: continuous even where
        # the flat velocity passes through zero (the robot stops and reverses). The first
        # heading is the internal model's own (the sign of the creeping speed says which);
        # the others are unwrapped from it.
        axis = np.arctan2(dp[:, 1], dp[:, 0])
        axis[0] = np.arctan2(ctx.direction * dp[0, 1], ctx.direction * dp[0, 0])
        steps = np.diff(axis)
        if np.abs(steps).max() < 0.5 * np.pi:  # the usual case: nothing to unwrap
            heading = axis
        else:  # unwrap with period pi
            heading = axis - np.concatenate(([0.0], np.cumsum(np.round(steps / np.pi) * np.pi)))
        chord = p[1:] - p[:-1]
        phi = np.arctan2(chord[:, 1], chord[:, 0])
        w = 2.0 * _wrap_half(phi - heading[:-1]) / Te
        half = 0.5 * Te * w
        sc = unicycle.sinc(half)
        chord2 = np.maximum(chord[:, 0] ** 2 + chord[:, 1] ** 2, _TINY)
        chord_len = np.sqrt(chord2)
        # forward (+1) when the chord points ahead of the heading, else backward
        s = np.where(chord[:, 0] * np.cos(heading[:-1]) + chord[:, 1] * np.sin(heading[:-1]) >= 0,
                     1.0, -1.0)
        v = s * chord_len / (Te * sc)
        w_end = 2.0 * _wrap_half(heading[1:] - phi) / Te
        commands = np.empty((v.size, 2))
        commands[:, 0], commands[:, 1] = v, w
        if not jacobian:
            return Evaluation(z[1:], None, commands, None, self.weights, w_end)
        n = 2 * self.Nc
        # d p_j / d V_(m,b) = J[j, :, b] Kp[j, m];  d p'_j = J Kv + N Kp (same layout)
        Dp = (Jg[:, :, None, :] * self.Kp[:, None, :, None]).reshape(-1, 2, n)
        Ddp = (Jg[:, :, None, :] * self.Kv[:, None, :, None]
               + Ng[:, :, None, :] * self.Kp[:, None, :, None]).reshape(-1, 2, n)
        speed2 = np.maximum(dp[:, 0] ** 2 + dp[:, 1] ** 2, _TINY)
        Dheading = _cross(dp, Ddp) / speed2[:, None]
        Dchord = Dp[1:] - Dp[:-1]
        Dphi = _cross(chord, Dchord) / chord2[:, None]
        Dw = (2.0 / Te) * (Dphi - Dheading[:-1])
        Dlen = (chord[:, 0, None] * Dchord[:, 0] + chord[:, 1, None] * Dchord[:, 1]) / chord_len[:, None]
        Dv = (s / (Te * sc))[:, None] * Dlen - (v * unicycle.dsinc_over_sinc(half) * 0.5 * Te)[:, None] * Dw
        Dw_end = (2.0 / Te) * (Dheading[1:] - Dphi)
        dcommands = np.empty((v.size, 2, n))
        dcommands[:, 0], dcommands[:, 1] = Dv, Dw
        return Evaluation(z[1:], self.Dz[1:], commands, dcommands,
                          self.weights, w_end, Dw_end)
