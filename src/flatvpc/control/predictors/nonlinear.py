"""NL-MPC: prediction with the global model (eq. 4), the exact unicycle arcs seen by the
camera. The decision vector holds the Nc free commands ``(v_j, w_j)`` themselves, or with
the tanh transform of eq. (21) ``u = mid + half tanh(theta)``, which keeps every command
inside the amplitude bounds by construction."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import ClassVar

import numpy as np

from flatvpc.control.constraints import Constraint, DecisionBox
from flatvpc.control.costs import Cost
from flatvpc.control.options import Horizon, Limits, check_enum
from flatvpc.control.predictors.base import (
    MovesPrediction,
    Prediction,
    StepState,
    UnicycleInternalModel,
    blocking_matrix,
)
from flatvpc.control.rows import Evaluation
from flatvpc.models.camera import Camera
from flatvpc.models.global_model import rollout
from flatvpc.types import Command, FloatArray, Posture, Theta

#: With eq. (21), |theta| <= 5 keeps u within (1 - 9e-5) of its bounds' half-range and the
#: transform's slope above 1.8e-4: saturated moves can still be moved back.
TANH_THETA_LIMIT = 5.0


class InputTransform(Enum):
    """Optional change of variable for the actuator bounds."""

    NONE = "none"
    TANH = "tanh"  # eq. (21): u = mid + half * tanh(theta)


@dataclass(frozen=True)
class NonlinearModel:
    """NL-MPC's options: ``input_transform`` (eq. 21 needs finite amplitude bounds)."""

    name: ClassVar[str] = "nonlinear"
    input_transform: InputTransform = InputTransform.NONE

    def __post_init__(self) -> None:
        check_enum(self, "input_transform", InputTransform)

    def build(self, camera: Camera, horizon: Horizon, limits: Limits) -> NonlinearPredictor:
        if self.input_transform is InputTransform.NONE:
            return NonlinearPredictor(camera, horizon)
        if not limits.finite_box or limits.u_min is None or limits.u_max is None:
            raise ValueError("the tanh input transform (eq. 21) needs finite u_min < u_max")
        return NonlinearPredictor(camera, horizon, (limits.u_min, limits.u_max))


class NonlinearPredictor(UnicycleInternalModel):
    """The unicycle as internal model, predicted with the exact global model (eq. 4)."""

    def __init__(self, camera: Camera, horizon: Horizon,
                 tanh_bounds: tuple[FloatArray, FloatArray] | None = None) -> None:
        self.camera, self.horizon = camera, horizon
        self.blocking = blocking_matrix(horizon.Np, horizon.Nc)
        self.weights = self.blocking.sum(axis=0)
        self._tanh: tuple[FloatArray, FloatArray] | None = None
        if tanh_bounds is not None:
            lo, hi = tanh_bounds
            self._tanh = (0.5 * (hi + lo), 0.5 * (hi - lo))
        # without the transform the commands are the moves: d commands / d theta = I, once
        # (read-only: every Evaluation shares it)
        self._identity = np.eye(2 * horizon.Nc).reshape(horizon.Nc, 2, 2 * horizon.Nc)
        self._identity.setflags(write=False)

    def reset(self) -> None:
        """Nothing is remembered between samples."""

    def commit(self, prediction: Prediction) -> None:
        """Nothing is remembered between samples."""

    # ----------------------------------------------------------- the problem's terms
    def costs(self) -> list[Cost]:
        return []

    def constraints(self, limits: Limits) -> list[Constraint]:
        return [] if self._tanh is None else [DecisionBox(TANH_THETA_LIMIT)]

    @property
    def bounds_amplitude(self) -> bool:
        return self._tanh is not None

    # ----------------------------------------------------------- one sample
    def commands_of(self, theta: Theta) -> tuple[Command, FloatArray]:
        """Free moves (Nc, 2) and d moves / d theta (Nc, 2) (diagonal)."""
        t = theta.reshape(self.horizon.Nc, 2)
        if self._tanh is None:
            return t, np.ones_like(t)
        mid, half = self._tanh
        th = np.tanh(t)
        return mid + half * th, half * (1.0 - th * th)

    def theta_of(self, moves: Command) -> Theta:
        """Decision vector for the free moves (Nc, 2) (inverse of the tanh transform)."""
        if self._tanh is None:
            return np.array(moves, dtype=float).reshape(-1)
        mid, half = self._tanh
        ratio = np.clip((moves - mid) / half, -np.tanh(5.0), np.tanh(5.0))
        return np.arctanh(ratio).reshape(-1)

    def prepare(self, state: StepState) -> MovesPrediction:
        """Shifted warm start; cold: hold the running command."""
        return MovesPrediction(self, state.x, state.u_prev)

    def evaluate(self, x0: Posture, theta: Theta, jacobian: bool) -> Evaluation:
        """Eq. (4): the exact arcs of the held commands, seen by the camera."""
        Np, Nc = self.horizon.Np, self.horizon.Nc
        moves, dmoves = self.commands_of(theta)
        pred = rollout(self.camera, x0, self.blocking @ moves, self.horizon.Te_s,
                       jacobian=jacobian)
        if not jacobian or pred.duv_dU is None:
            return Evaluation(theta, pred.uv_px, None, moves, None, self.weights)
        # d uv_j / d move_m = sum over the samples that hold move m
        duv = np.einsum("jaic,im->jamc", pred.duv_dU, self.blocking)
        if self._tanh is None:
            return Evaluation(theta, pred.uv_px, duv.reshape(Np, 2, 2 * Nc), moves,
                              self._identity, self.weights)
        duv = duv * dmoves[None, None]
        dcmd = np.zeros((Nc, 2, Nc, 2))
        idx = np.arange(Nc)
        dcmd[idx, 0, idx, 0] = dmoves[:, 0]
        dcmd[idx, 1, idx, 1] = dmoves[:, 1]
        return Evaluation(theta, pred.uv_px, duv.reshape(Np, 2, 2 * Nc), moves,
                          dcmd.reshape(Nc, 2, 2 * Nc), self.weights)
