"""The predictor interface: what NL-MPC, Flat-MPC and any new prediction model implement.

A *model spec* (a frozen dataclass of the model's own options, e.g. ``FlatModel``) builds a
``Predictor`` for a camera, a ``Horizon`` and the ``Limits``. The predictor owns the
internal model of the IMC loop (its state, how a command moves it, what the camera sees of
it) and, at every sample, turns the loop's ``StepState`` into a ``Prediction``: the map
``evaluate(theta, jacobian) -> Evaluation`` that the costs and constraints read, with the
initial guess of the decision vector. Nothing outside a predictor's module knows which
model it is.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple, Protocol

import numpy as np

from flatvpc.control.constraints import Constraint
from flatvpc.control.costs import Cost
from flatvpc.control.options import Horizon, Limits
from flatvpc.control.rows import Evaluation
from flatvpc.models import homography, unicycle
from flatvpc.models.camera import MIN_DEPTH_M, Camera
from flatvpc.types import Command, FloatArray, Posture, Px2, PxN2, Theta


class StepState(NamedTuple):
    """What the IMC loop knows when it chooses the command of sample k."""

    x: FloatArray  # the internal model's state where the new command takes effect
    y_m_px: Px2  # the internal model's image point at sample k
    u_prev: Command  # the command running now
    target_px: PxN2  # (Np, 2) the model's target r_j - d_j at samples k+1..k+Np


class Prediction(Protocol):
    """One sample's prediction: the decision vector's map to what the costs read."""

    def evaluate(self, theta: Theta, jacobian: bool) -> Evaluation:
        """Eq. (4)/(19): the predicted image points and commands (and their Jacobians)."""
        ...

    def initial_guess(self, previous: Theta | None) -> Theta:
        """The start of the optimisation: ``previous`` (the last solution) shifted by one
        sample, or a cold start when it is None."""
        ...


class Predictor(Protocol):
    """The internal model and its prediction over the horizon (see the module docstring).

    ``initial_state``/``advance``/``posture`` run the internal model; ``output`` is what
    the camera sees of it (``ValueError`` behind the camera); ``prepare`` gives the
    sample's ``Prediction``, or None when there is nothing to optimise (the command is
    then zero, within the bounds); it changes nothing: what the predictor remembers
    between samples is updated by ``commit`` once the sample's command is applied (a step
    that raises leaves the predictor as it was). ``costs``/``constraints`` are the terms the model adds
    to the problem; ``bounds_amplitude`` says whether its commands cannot leave the
    amplitude bounds by construction (then those rows are left out).
    """

    horizon: Horizon

    def initial_state(self, posture: Posture, u_prev: Command) -> FloatArray: ...

    def advance(self, x: FloatArray, u: Command, dt_s: float) -> FloatArray: ...

    def posture(self, x: FloatArray) -> Posture: ...

    def output(self, x: FloatArray) -> Px2: ...

    def reset(self) -> None: ...

    def prepare(self, state: StepState) -> Prediction | None: ...

    def commit(self, prediction: Prediction) -> None: ...

    def costs(self) -> list[Cost]: ...

    def constraints(self, limits: Limits) -> list[Constraint]: ...

    @property
    def bounds_amplitude(self) -> bool: ...


class ModelSpec(Protocol):
    """A prediction model's options; ``name`` is how scenarios and the CLI call it."""

    name: ClassVar[str]

    def build(self, camera: Camera, horizon: Horizon, limits: Limits) -> Predictor: ...


class UnicycleInternalModel:
    """The internal model of NL-MPC and Flat-MPC: the unicycle (eq. 1), its state the
    posture, advanced with the exact arcs, seen by ``camera`` (set by the predictor)."""

    camera: Camera

    def initial_state(self, posture: Posture, u_prev: Command) -> FloatArray:
        return np.array(posture, dtype=float)

    def advance(self, x: FloatArray, u: Command, dt_s: float) -> FloatArray:
        return unicycle.step_exact(x, u, dt_s, check=False)

    def posture(self, x: FloatArray) -> Posture:
        return x.copy()

    def output(self, x: FloatArray) -> Px2:
        return image_of(self.camera, x[:2])[0]


class _MovesPredictor(Protocol):
    horizon: Horizon

    def evaluate(self, x0: FloatArray, theta: Theta, jacobian: bool) -> Evaluation: ...

    def theta_of(self, moves: Command) -> Theta: ...


class MovesPrediction(NamedTuple):
    """The prediction of a predictor whose decision vector holds the Nc commanded moves
    (through ``theta_of``, e.g. eq. 21's transform), from the model state ``x0`` where the
    new command takes effect: the last solution shifted, or cold the running command held."""

    predictor: _MovesPredictor
    x0: FloatArray
    u_prev: Command

    def evaluate(self, theta: Theta, jacobian: bool) -> Evaluation:
        return self.predictor.evaluate(self.x0, theta, jacobian)

    def initial_guess(self, previous: Theta | None) -> Theta:
        Nc = self.predictor.horizon.Nc
        if previous is not None:
            return shifted(previous, Nc)
        return self.predictor.theta_of(np.tile(self.u_prev, (Nc, 1)))


def image_of(camera: Camera, xy_m: FloatArray) -> tuple[Px2, FloatArray]:
    """Eq. (12) at the internal model's own floor point ``xy_m`` (a finite float array):
    the pixel and the Jacobian (2, 2); ``ValueError`` (the camera's message) when it is
    behind the camera. The hot path's projection: no argument checks but the depth."""
    q, depth, J = homography.jacobian(camera.H, xy_m)
    if not depth > MIN_DEPTH_M:
        camera.project(xy_m)  # raises the camera's own message
        raise ValueError(f"floor point {xy_m.tolist()} m is behind the camera")
    return q, J


def blocking_matrix(Np: int, Nc: int) -> FloatArray:
    """(Np, Nc) matrix that holds the last of Nc free moves up to sample Np-1."""
    B = np.zeros((Np, Nc))
    B[np.arange(Np), np.minimum(np.arange(Np), Nc - 1)] = 1.0
    return B


def shifted(previous: Theta, Nc: int) -> Theta:
    """The free moves of the last solution shifted by one sample, the last one repeated."""
    if Nc == 1:
        return previous.copy()
    t = previous.reshape(Nc, -1)
    return np.vstack((t[1:], t[-1:])).reshape(-1)
