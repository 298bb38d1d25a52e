"""The estimator interface, its options, and the controller that closes the loop with one.

``EstimatingController`` wraps any ``Controller`` (NL-MPC, Flat-MPC, a baseline, a user's
model): each period

1. the estimator's time update with the command the robot acknowledged last period;
2. its measurement update with the image point (a missing one is skipped);
3. the inner controller's internal model is set to the estimated posture
   (``IMCLoop.correct``: its warm start kept), and it is given the image point that
   posture predicts, so that its disturbance is zero and the image noise is filtered out;
4. the inner controller's command is the one the unicycle should execute; the robot is
   sent the command that gives it under the estimated scales and bias (``compensate``),
   within the actuator bounds.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike

from flatvpc.control.estimators.ekf import EKF
from flatvpc.control.options import EstimatorKind, IMCOptions
from flatvpc.control.vpc import FailurePolicy, StepResult
from flatvpc.models.camera import Camera
from flatvpc.types import Command, FloatArray, Posture, Px2

if TYPE_CHECKING:
    from flatvpc.control.config import VPCConfig
    from flatvpc.control.controllers import Controller

#: The smallest scale the compensation divides by (a robot that executes less than a
#: fifth of its command is broken, not miscalibrated).
MIN_SCALE = 0.2


class Estimator(Protocol):
    """What ``EstimatingController`` needs of an estimator."""

    def reset(self, posture: Posture) -> None: ...

    def predict(self, u_sent: Command, dt_s: float) -> None: ...

    def update(self, y_px: Px2) -> bool: ...

    @property
    def posture(self) -> Posture: ...

    @property
    def parameters(self) -> FloatArray:
        """(s_v, s_w, b_w): the robot executes (s_v v, s_w w + b_w) for (v, w)."""
        ...


def build_estimator(options: IMCOptions, camera: Camera,
                    posture: ArrayLike) -> Estimator | None:
    """The estimator the options name (None: the paper's IMC)."""
    if options.estimator is EstimatorKind.NONE:
        return None
    return EKF(camera, np.asarray(posture, dtype=np.float64), options.noise)


def compensate(parameters: FloatArray, u: Command) -> Command:
    """The command that makes a robot of these scales and bias execute ``u``."""
    s_v, s_w, b_w = parameters.tolist()
    return np.array([u[0] / max(s_v, MIN_SCALE), (u[1] - b_w) / max(s_w, MIN_SCALE)])


class EstimatingController:
    """``inner`` with its internal model corrected every period by ``estimator``."""

    def __init__(self, inner: Controller, estimator: Estimator) -> None:
        self.inner = inner
        self.estimator = estimator
        self.config: VPCConfig = inner.config
        self.camera: Camera = inner.camera
        self._sent: Command | None = None  # the command sent last period (None: none yet)

    @property
    def model_state(self) -> Posture:
        return self.inner.model_state

    @property
    def compiled(self) -> object:
        """The inner controller's compiled step (None: it runs the pure-Python step)."""
        return getattr(self.inner, "compiled", None)

    @property
    def last_command(self) -> Command:
        return self._sent.copy() if self._sent is not None else self.inner.last_command

    def reset(self, x0_m_rad: ArrayLike, u_prev: ArrayLike = (0.0, 0.0)) -> None:
        self.inner.reset(x0_m_rad, u_prev)
        self.estimator.reset(self.inner.model_state)
        self._sent = None

    def step(self, y_measured_px: ArrayLike | None, reference_px: ArrayLike,
             u_applied_prev: ArrayLike | None = None, lead_s: float = 0.0,
             on_failure: FailurePolicy = FailurePolicy.APPLY_BEST) -> StepResult:
        t0 = time.perf_counter()  # the step's time includes the estimator's
        applied = self._sent if u_applied_prev is None else np.asarray(u_applied_prev, float)
        if applied is not None:
            self.estimator.predict(applied, self.config.Te_s)
        y = _measurement(y_measured_px)
        if y is not None and not self.estimator.update(y):
            y = None  # rejected by the gate: the step is flagged (invalid measurement)
        posture = self.estimator.posture
        self.inner.correct(posture, self.inner.last_command)  # type: ignore[attr-defined]
        y_hat = self.camera.project(posture[:2]) if y is not None else None
        res = self.inner.step(y_hat, reference_px, None, lead_s, on_failure)
        # within the actuator and rate bounds from the command really sent last period
        u = self.config.limits.clip(compensate(self.estimator.parameters, res.u), self._sent)
        self._sent = u
        return replace(res, u=u, solve_time_s=time.perf_counter() - t0)


def _measurement(y: ArrayLike | None) -> Px2 | None:
    """The measurement as 2 finite numbers, or None (not detected: None or NaN)."""
    if y is None:
        return None
    try:
        arr = np.asarray(y, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise TypeError(f"y_measured_px must be 2 numbers, got {y!r}") from None
    if arr.shape != (2,):
        raise ValueError(f"y_measured_px must be 2 numbers, got shape {np.shape(y)}")
    return arr if bool(np.all(np.isfinite(arr))) else None
