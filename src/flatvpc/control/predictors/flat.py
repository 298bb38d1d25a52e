"""Flat-MPC: prediction with the exactly discretised Brunovsky model (eq. 19-20).

The decision vector holds the image accelerations ``V_j`` (px/s^2) of the Nc free moves,
held constant over each period (zero-order hold), so that the flat state ``Z = (z, z')`` is
affine in it. The flat state at sample k is initialised from the internal model (a
unicycle): ``z_k = y_m(k)`` and ``z'_k = J_H(p_m) v0 (cos th_m, sin th_m)`` with ``v0`` the
speed running now, or ``+-v_start_mps`` at rest (at v = 0 the flat inverse, eq. 17, is
singular): towards the target, forward if the first target point is ahead on the floor.

The command held over period j is the unicycle arc that starts at the predicted floor point
``p_j = G(z_j)`` with the heading of the flat velocity, ``th_j = atan2(s p'_j)``, and ends
exactly at ``p_{j+1}`` ("arc matching"): with the chord ``d_j = p_{j+1} - p_j`` of
direction ``phi_j``,

    w_j = 2 wrap(phi_j - th_j) / Te,      v_j = s |d_j| / (Te sinc(w_j Te / 2)),

the closed-form inverse of the exact discretisation (``unicycle.step_exact``). For j = 0
the arc starts at the internal model's posture, so the applied command moves the model
exactly to the flat prediction's first point. The heading at the arc's end must agree with
the flat velocity there: ``w_end_j = 2 wrap(th_{j+1} - phi_j) / Te`` is bounded like w
(``TurnRateEnd``), which closes the loophole of bounds checked only at sample instants.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import ClassVar, NamedTuple

import numpy as np

from flatvpc.control.constraints import Constraint, TurnRateEnd
from flatvpc.control.costs import Cost, Smoothing
from flatvpc.control.options import Horizon, Limits, check_enum
from flatvpc.control.predictors.base import (
    Prediction,
    StepState,
    UnicycleInternalModel,
    blocking_matrix,
    image_of,
    shifted,
)
from flatvpc.control.rows import Evaluation
from flatvpc.models import homography, unicycle
from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_real
from flatvpc.types import Command, FloatArray, Jacobian, Posture, Px2, PxN2, Theta

_TINY = 1e-12


class FlatTail(Enum):
    """What Flat-MPC holds after its Nc free moves."""

    HOLD = "hold"  # V_j = V_{Nc-1}: the paper's blocking
    REFERENCE = "reference"  # V_j - A_j = V_{Nc-1} - A_{Nc-1}, A_j the target's acceleration
    REFERENCE_VELOCITY = "reference_velocity"  # V_j = A_j: the image velocity error is held


@dataclass(frozen=True)
class FlatModel:
    """Flat-MPC's options.

    ``RV``: the weight of the V smoothing ``RV sum |V_j - V_{j-1}|^2`` between free moves
    (px^2 per (px/s^2)^2; no rows at Nc = 1). It is part of the flat problem: without it
    the alternating accelerations ``V_0 - 2 V_1 + V_2`` move the sampled image points by a
    fraction of a pixel while they move the commands a lot, so the cost is nearly flat
    along them and only curved actuator rows pin the optimum (Gauss-Newton then cycles).
    The default 1e-4 leaves no instance of the optimality sweep short of SLSQP and, of the
    weights measured in closed loop across the plant-mismatch rows at Nc = 2-5, best
    balances tracking against the commands' activity under noise (``docs/solver.md``,
    "Choosing the V smoothing across the mismatch matrix").
    ``v_start_mps``: the creeping speed that initialises the flat state at rest;
    ``rest_tolerance_px``: at rest and within this of the target, the robot stays at rest.
    """

    name: ClassVar[str] = "flat"
    flat_tail: FlatTail = FlatTail.REFERENCE_VELOCITY
    RV: float = 1e-4
    v_start_mps: float = 0.01
    rest_tolerance_px: float = 1.0

    def __post_init__(self) -> None:
        check_enum(self, "flat_tail", FlatTail)
        for name in ("RV", "v_start_mps", "rest_tolerance_px"):
            object.__setattr__(self, name, check_real(name, getattr(self, name), 0.0,
                                                      strict_min=True))

    def build(self, camera: Camera, horizon: Horizon, limits: Limits) -> FlatPredictor:
        return FlatPredictor(camera, horizon, self)


def target_ahead_m(camera: Camera, x: Posture, target_px: Px2) -> float:
    """How far ahead of the robot (m, along its heading) the floor point seen at
    ``target_px`` is; 0 (no preference) when the target is on or above the horizon."""
    a, b, c = camera.horizon_line
    if not a * target_px[0] + b * target_px[1] + c > 0:
        return 0.0
    p = camera.back_project(target_px, check=False)
    heading = np.array([np.cos(x[2]), np.sin(x[2])])
    return float((p - x[:2]) @ heading) if np.all(np.isfinite(p)) else 0.0


def start_speed(camera: Camera, x: Posture, v0_mps: float, target_px: Px2, direction: float,
                v_start_mps: float, Te_s: float) -> tuple[float, float]:
    """The speed that initialises the flat velocity and the direction of motion: the
    running speed ``v0_mps``, or at rest ``+-v_start_mps`` towards the target (eq. 17 is
    singular at v = 0). The direction flips only when the target is more than one period
    of creeping behind, so that measurement noise cannot flip it back and forth."""
    if abs(v0_mps) >= v_start_mps:
        return v0_mps, (1.0 if v0_mps > 0 else -1.0)
    if target_ahead_m(camera, x, target_px) * direction < -v_start_mps * Te_s:
        direction = -direction
    return v_start_mps * direction, direction


def _wrap_half(a: FloatArray) -> FloatArray:
    """Angle wrapped to [-pi/2, pi/2): the turn between two directions of the same axis."""
    return (a + 0.5 * np.pi) % np.pi - 0.5 * np.pi


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """z component of a x b for a (..., 2) and b (..., 2[, n]) (b may carry a last axis)."""
    if b.ndim == a.ndim + 1:
        return a[..., 0, None] * b[..., 1, :] - a[..., 1, None] * b[..., 0, :]
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _tail_map(horizon: Horizon, tail: FlatTail, Kp_full: FloatArray,
              Kv_full: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """Linear maps target (Np, 2) -> the tail's contributions to z and z' (Np+1, 2)."""
    Np, Nc, Te = horizon.Np, horizon.Nc, horizon.Te_s
    if tail is FlatTail.HOLD or Np < 3 or Nc >= Np:
        return None
    D2 = np.zeros((Np, Np))  # second differences at samples 1..Np, ends copied
    for j in range(1, Np - 1):
        D2[j, j - 1:j + 2] = [1.0, -2.0, 1.0]
    D2[0], D2[-1] = D2[1], D2[-2]
    D2 /= Te**2
    A = np.vstack((D2[:1], 0.5 * (D2[1:] + D2[:-1])))  # A_j, j = 0..Np-1
    held = 0.0 if tail is FlatTail.REFERENCE_VELOCITY else A[Nc - 1]
    off = np.where((np.arange(Np) >= Nc)[:, None], A - held, 0.0)
    return Kp_full @ off, Kv_full @ off


class FlatPredictor(UnicycleInternalModel):
    """The unicycle as internal model, predicted through its flat output (eq. 19-20).

    State between samples: the direction of motion (+1 forward), kept at rest so that
    measurement noise cannot flip it back and forth."""

    def __init__(self, camera: Camera, horizon: Horizon, model: FlatModel) -> None:
        self.camera, self.horizon, self.model = camera, horizon, model
        Np, Nc, Te = horizon.Np, horizon.Nc, horizon.Te_s
        Bk = blocking_matrix(Np, Nc)
        if model.flat_tail is FlatTail.REFERENCE_VELOCITY:
            Bk[Nc:] = 0.0
        j = np.arange(Np + 1)[:, None]
        i = np.arange(Np)[None, :]
        # z_j = z_0 + j Te z'_0 + sum_{i<j} Te^2 (j - i - 1/2) V_i ; z'_j = z'_0 + Te sum_{i<j} V_i
        Kp_full = np.where(i < j, Te**2 * (j - i - 0.5), 0.0)
        Kv_full = np.where(i < j, Te, 0.0)
        self.Kp, self.Kv = Kp_full @ Bk, Kv_full @ Bk
        self.t_s = np.arange(Np + 1) * Te
        self._t_col = self.t_s[:, None]
        self._zeros_z = np.zeros((Np + 1, 2))
        self._tail_map = _tail_map(horizon, model.flat_tail, Kp_full, Kv_full)
        self.Dz = np.einsum("jm,ab->jamb", self.Kp, np.eye(2)).reshape(Np + 1, 2, 2 * Nc)
        self.weights = np.ones(Np)
        self._direction = 1.0
        self._projected: tuple[FloatArray, Px2, FloatArray] | None = None

    # ----------------------------------------------------------- the internal model
    def output(self, x: FloatArray) -> Px2:
        """The image point; its Jacobian is kept for ``prepare`` on the same state (the
        flat velocity needs it: one projection per sample instead of two)."""
        z0, J = image_of(self.camera, x[:2])
        self._projected = (x, z0, J)
        return z0

    def _projection(self, x: FloatArray) -> tuple[Px2, FloatArray]:
        if self._projected is not None and self._projected[0] is x:
            return self._projected[1], self._projected[2]
        return image_of(self.camera, x[:2])

    def reset(self) -> None:
        self._direction = 1.0
        self._projected = None

    def commit(self, prediction: Prediction) -> None:
        """The sample's command was applied: remember its direction of motion."""
        if isinstance(prediction, FlatPrediction):  # always, from this predictor's prepare
            self._direction = prediction.direction

    # ----------------------------------------------------------- the problem's terms
    def costs(self) -> list[Cost]:
        return [Smoothing(self.model.RV)] if self.horizon.Nc > 1 else []

    def constraints(self, limits: Limits) -> list[Constraint]:
        if limits.u_min is None or limits.u_max is None:
            return []
        return [TurnRateEnd(float(limits.u_min[1]), float(limits.u_max[1]))]

    @property
    def bounds_amplitude(self) -> bool:
        return False

    # ----------------------------------------------------------- one sample
    def _speed(self, state: StepState) -> tuple[float, float]:
        return start_speed(self.camera, state.x, float(state.u_prev[0]), state.target_px[0],
                           self._direction, self.model.v_start_mps, self.horizon.Te_s)

    def prepare(self, state: StepState) -> FlatPrediction | None:
        """The flat context of the sample; None at rest on the target (the flat inverse
        is singular at v = 0 and a tiny chord has no direction: stay at rest)."""
        th = state.x[2]
        heading = np.array([np.cos(th), np.sin(th)])
        at_rest = abs(state.u_prev[0]) < self.model.v_start_mps
        v0, direction = self._speed(state)
        if at_rest and np.abs(state.target_px - state.y_m_px).max() <= self.model.rest_tolerance_px:
            return None
        z0, J = self._projection(state.x)
        dz0 = J @ (v0 * heading)
        z = z0 + self._t_col * dz0
        dz = self._zeros_z + dz0  # (Np+1, 2), a new array
        if self._tail_map is not None:
            z = z + self._tail_map[0] @ state.target_px
            dz = dz + self._tail_map[1] @ state.target_px
        return FlatPrediction(self, z, dz, direction, state.target_px)

    def flat_trajectory(self, z_base: PxN2, dz_base: PxN2,
                        theta: Theta) -> tuple[PxN2, PxN2]:
        """Brunovsky positions and velocities at samples 0..Np, each (Np+1, 2)."""
        V = theta.reshape(self.horizon.Nc, 2)
        return z_base + self.Kp @ V, dz_base + self.Kv @ V

    def evaluate(self, ctx: FlatPrediction, theta: Theta, jacobian: bool) -> Evaluation:
        """Eq. (19): the flat trajectory, its floor points, and the arcs that join them."""
        z, dz = self.flat_trajectory(ctx.z_base_px, ctx.dz_base_pxps, theta)
        q, m3, Jg, dp, Ng = homography.directional(self.camera.H_inv, z, dz)
        if not m3.min() > 0:
            raise ValueError("flat prediction crosses the horizon line")
        arcs = _arcs(q, dp, ctx.direction, self.horizon.Te_s)
        if not jacobian:
            return Evaluation(theta, z[1:], None, arcs.commands, None, self.weights,
                              arcs.w_end)
        dcommands, dw_end = _arc_jacobians(arcs, Jg, Ng, self.Kp, self.Kv, self.horizon.Te_s)
        return Evaluation(theta, z[1:], self.Dz[1:], arcs.commands, dcommands,
                          self.weights, arcs.w_end, dw_end)


class _Arcs(NamedTuple):
    """Arc matching between the predicted floor points (see the module docstring)."""

    p: FloatArray  # (Np+1, 2) floor points
    dp: FloatArray  # (Np+1, 2) floor velocities
    heading: FloatArray  # (Np+1,)
    chord: FloatArray  # (Np, 2)
    chord_len: FloatArray  # (Np,)
    half: FloatArray  # (Np,) w Te / 2
    sinc_half: FloatArray  # (Np,) sinc(w Te / 2)
    s: FloatArray  # (Np,) +1 forward, -1 backward
    commands: Command  # (Np, 2)
    w_end: FloatArray  # (Np,)


def _headings(dp: FloatArray, direction: float) -> FloatArray:
    """The robot's axis is the flat velocity's direction modulo pi: continuous even where
    the flat velocity passes through zero (the robot stops and reverses). The first
    heading is the internal model's own (the sign of the creeping speed says which); the
    others are unwrapped from it with period pi."""
    axis = np.arctan2(dp[:, 1], dp[:, 0])
    axis[0] = np.arctan2(direction * dp[0, 1], direction * dp[0, 0])
    steps = np.diff(axis)
    if np.abs(steps).max() < 0.5 * np.pi:  # the usual case: nothing to unwrap
        return axis
    return axis - np.concatenate(([0.0], np.cumsum(np.round(steps / np.pi) * np.pi)))


def _arcs(p: FloatArray, dp: FloatArray, direction: float, Te: float) -> _Arcs:
    """The commands of the arcs joining the floor points ``p`` (arc matching)."""
    heading = _headings(dp, direction)
    chord = p[1:] - p[:-1]
    phi = np.arctan2(chord[:, 1], chord[:, 0])
    w = 2.0 * _wrap_half(phi - heading[:-1]) / Te
    half = 0.5 * Te * w
    chord_len = np.sqrt(np.maximum(chord[:, 0] ** 2 + chord[:, 1] ** 2, _TINY))
    # forward (+1) when the chord points ahead of the heading, else backward
    ahead = chord[:, 0] * np.cos(heading[:-1]) + chord[:, 1] * np.sin(heading[:-1])
    s = np.where(ahead >= 0, 1.0, -1.0)
    sc = unicycle.sinc(half, check=False)
    commands = np.empty((w.size, 2))
    commands[:, 0] = s * chord_len / (Te * sc)
    commands[:, 1] = w
    w_end = 2.0 * _wrap_half(heading[1:] - phi) / Te
    return _Arcs(p, dp, heading, chord, chord_len, half, sc, s, commands, w_end)


def _arc_jacobians(arcs: _Arcs, Jg: FloatArray, Ng: FloatArray, Kp: FloatArray,
                   Kv: FloatArray, Te: float) -> tuple[Jacobian, Jacobian]:
    """d commands / d theta (Np, 2, n) and d w_end / d theta (Np, n) of ``_arcs``."""
    n = Kp.shape[1] * 2
    # d p_j / d V_(m,b) = J[j, :, b] Kp[j, m];  d p'_j = J Kv + N Kp (same layout)
    Dp = (Jg[:, :, None, :] * Kp[:, None, :, None]).reshape(-1, 2, n)
    Ddp = (Jg[:, :, None, :] * Kv[:, None, :, None]
           + Ng[:, :, None, :] * Kp[:, None, :, None]).reshape(-1, 2, n)
    dp, chord = arcs.dp, arcs.chord
    speed2 = np.maximum(dp[:, 0] ** 2 + dp[:, 1] ** 2, _TINY)
    Dheading = _cross(dp, Ddp) / speed2[:, None]
    Dchord = Dp[1:] - Dp[:-1]
    Dphi = _cross(chord, Dchord) / np.maximum(arcs.chord_len**2, _TINY)[:, None]
    Dw = (2.0 / Te) * (Dphi - Dheading[:-1])
    Dlen = (chord[:, 0, None] * Dchord[:, 0] + chord[:, 1, None] * Dchord[:, 1]) \
        / arcs.chord_len[:, None]
    v = arcs.commands[:, 0]
    Dv = (arcs.s / (Te * arcs.sinc_half))[:, None] * Dlen \
        - (v * unicycle.dsinc_over_sinc(arcs.half, check=False) * 0.5 * Te)[:, None] * Dw
    dcommands = np.empty((v.size, 2, n))
    dcommands[:, 0], dcommands[:, 1] = Dv, Dw
    return dcommands, (2.0 / Te) * (Dheading[1:] - Dphi)


class FlatPrediction(NamedTuple):
    """What the flat prediction of sample k does not choose: the free response of the
    Brunovsky model from the flat state initialised on the internal model, plus the known
    input offsets of the horizon's tail (``FlatTail``)."""

    predictor: FlatPredictor
    z_base_px: PxN2  # (Np+1, 2) positions at samples 0..Np with theta = 0
    dz_base_pxps: PxN2  # (Np+1, 2) velocities
    direction: float  # +1 forward, -1 backward
    target_px: PxN2  # (Np, 2)

    def evaluate(self, theta: Theta, jacobian: bool) -> Evaluation:
        return self.predictor.evaluate(self, theta, jacobian)

    def initial_guess(self, previous: Theta | None) -> Theta:
        """Shifted; cold: match the target's image velocity in one period."""
        h = self.predictor.horizon
        if previous is not None:
            return shifted(previous, h.Nc)
        theta = np.zeros((h.Nc, 2))
        if self.target_px.shape[0] >= 2:
            v_target = (self.target_px[1] - self.target_px[0]) / h.Te_s
            theta[0] = (v_target - self.dz_base_pxps[0]) / h.Te_s
        return theta.reshape(-1)
