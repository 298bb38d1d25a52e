"""The estimator interface, its options, and the controller that closes the loop with one.

``EstimatingController`` wraps any ``Controller`` (NL-MPC, Flat-MPC, a baseline, a user's
model): each period

1. the estimator's period (``Estimator.period``, one call): its time update with the
   command the robot acknowledged last period, its measurement update with the image
   point (a missing one is skipped) and, when the vision gives one, the floor heading;
2. the inner controller's internal model is set to the estimated posture
   (``IMCLoop.correct``: its warm start kept), and it is given the image point that
   posture predicts, so that its disturbance is zero and the image noise is filtered out;
3. the inner controller's command is the one the unicycle should execute; the robot is
   sent the command that gives it under the estimated scales and bias (``compensate``),
   within the actuator bounds.

With the inner controller's compiled step the estimator's period runs compiled too
(``ekf_kernels``), and the internal model is set without ``correct``'s checks, which the
kernel has done (a finite posture in front of the camera).
"""

from __future__ import annotations

import math
import numbers
import time
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike

from flatvpc.control.compiled.twin import python_twin
from flatvpc.control.estimators import ekf_kernels as kernels
from flatvpc.control.estimators.ekf import EKF
from flatvpc.control.options import EstimatorKind, IMCOptions
from flatvpc.control.vpc import FailurePolicy, StepResult
from flatvpc.models.camera import Camera
from flatvpc.types import Command, FloatArray, Posture, Px2

if TYPE_CHECKING:
    from flatvpc.control.config import VPCConfig
    from flatvpc.control.controllers import Controller

class Estimator(Protocol):
    """What ``EstimatingController`` needs of an estimator."""

    def reset(self, posture: Posture) -> None: ...

    def predict(self, u_sent: Command, dt_s: float) -> None: ...

    def update(self, y_px: Px2 | None, heading_rad: float | None = None) -> bool: ...

    def period(self, u_sent: Command | None, dt_s: float, y_px: Px2 | None,
               heading_rad: float | None, compiled: bool = False) -> FloatArray:
        """``predict`` (unless ``u_sent`` is None) then ``update`` (what is measured) in
        one call; the results laid out as ``ekf_kernels.O_*``. ``compiled``: the inner
        controller runs its compiled step (the estimator may then run compiled too)."""
        ...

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


#: ``ekf_kernels.compensate`` as Python: the command that makes a robot of these scales
#: and bias execute ``u``.
compensate = python_twin(kernels.compensate)
#: ``ekf_kernels.sent_command`` as Python: the same code as the compiled one.
_sent_command = python_twin(kernels.sent_command)


class EstimatingController:
    """``inner`` with its internal model corrected every period by ``estimator``."""

    def __init__(self, inner: Controller, estimator: Estimator) -> None:
        self.inner = inner
        self.estimator = estimator
        self.config: VPCConfig = inner.config
        self.camera: Camera = inner.camera
        self._sent: Command | None = None  # the command sent last period (None: none yet)
        # whether the filter's compiled kernels are loaded (with the inner controller's
        # compiled step; once loaded they stay so, and asking numba costs 7 us)
        self._kernels_loaded = False
        limits = self.config.limits
        self._bounds = kernels.bounds_of(limits.du_min, limits.du_max, limits.u_min,
                                         limits.u_max)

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
             on_failure: FailurePolicy = FailurePolicy.APPLY_BEST,
             heading_rad: float | None = None) -> StepResult:
        """``Controller.step``, the internal model corrected first; ``heading_rad``: the
        robot's floor heading measured with the image point (None or NaN: none)."""
        t0 = time.perf_counter()  # the step's time includes the estimator's
        applied = self._sent if u_applied_prev is None else _command(u_applied_prev)
        y = _measurement(y_measured_px)
        compiled = self.compiled is not None and (self._kernels_loaded or self._load())
        out = self.estimator.period(applied, self.config.Te_s, y, _heading(heading_rad),
                                    compiled)
        if y is not None and out[kernels.O_IMAGE] != kernels.ACCEPTED:
            y = None  # rejected by the gate: the step is flagged (invalid measurement)
        posture = out[kernels.O_POSTURE:kernels.O_POSTURE + 3]
        if compiled and out[kernels.O_IN_FRONT] == 1.0:
            self.inner.correct_posture(posture)  # type: ignore[attr-defined]
        else:  # checked (a posture behind the camera raises, as the inner step would)
            self.inner.correct(posture.copy(), self.inner.last_command)  # type: ignore[attr-defined]
        y_hat = out[kernels.O_IMAGE_PX:kernels.O_IMAGE_PX + 2] if y is not None else None
        res = self.inner.step(y_hat, reference_px, None, lead_s, on_failure)
        # within the actuator and rate bounds from the command really sent last period
        parameters = out[kernels.O_PARAMETERS:kernels.O_PARAMETERS + 3]
        u = self._command_sent(parameters, res.u, compiled)
        self._sent = u
        return _with_command(res, u, time.perf_counter() - t0)

    def _load(self) -> bool:
        """Whether the compiled kernels are loaded now (remembered once they are)."""
        self._kernels_loaded = kernels.loaded()
        return self._kernels_loaded

    def _command_sent(self, parameters: FloatArray, u: Command, compiled: bool) -> Command:
        """The inner command ``u`` compensated (``compensate``) within the bounds from the
        command sent last period (``Limits.clip``): ``sent_command``, compiled or its
        Python twin."""
        u = np.asarray(u, dtype=np.float64)  # a baseline's command may be a sequence
        prev = _NAN2 if self._sent is None else self._sent
        if compiled:
            try:
                return kernels.sent_command(parameters, u, self._bounds, prev)
            except TypeError:  # an array of another layout: the same code as Python
                pass
        return _sent_command(parameters, u, self._bounds, prev)


def _with_command(res: StepResult, u: Command, solve_time_s: float) -> StepResult:
    """``dataclasses.replace(res, u=u, solve_time_s=...)`` in place, 20x cheaper: ``res``
    is the inner step's new result, which nothing else holds (set as the frozen class's
    ``__init__`` sets its fields)."""
    object.__setattr__(res, "u", u)
    object.__setattr__(res, "solve_time_s", solve_time_s)
    return res


_NAN2 = np.full(2, np.nan)  # no command sent yet


def _command(u: ArrayLike) -> Command:
    """The applied command as a float array (2,) (the caller's own when it is one: the
    estimator does not keep it)."""
    if type(u) is np.ndarray and u.dtype == np.float64 and u.shape == (2,):
        return u
    arr = np.array(u, dtype=np.float64).reshape(-1)
    if arr.shape != (2,):
        raise ValueError(f"u_applied_prev must be 2 numbers, got shape {np.shape(u)}")
    return arr


def _heading(heading_rad: float | None) -> float | None:
    """The measured heading as a float, or None (not measured: None or not finite)."""
    if heading_rad is None:
        return None
    if type(heading_rad) is not float:
        if isinstance(heading_rad, bool) or not isinstance(heading_rad, numbers.Real):
            raise TypeError(f"heading_rad must be a number or None, got {heading_rad!r}")
        heading_rad = float(heading_rad)
    return heading_rad if math.isfinite(heading_rad) else None


def _measurement(y: ArrayLike | None) -> Px2 | None:
    """The measurement as 2 finite numbers, or None (not detected: None or NaN)."""
    if y is None:
        return None
    if type(y) is np.ndarray and y.dtype == np.float64 and y.shape == (2,):
        return y if math.isfinite(y[0]) and math.isfinite(y[1]) else None  # the hot path
    try:
        arr = np.asarray(y, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise TypeError(f"y_measured_px must be 2 numbers, got {y!r}") from None
    if arr.shape != (2,):
        raise ValueError(f"y_measured_px must be 2 numbers, got shape {np.shape(y)}")
    return arr if bool(np.all(np.isfinite(arr))) else None
