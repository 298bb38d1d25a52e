"""Baseline controllers without optimisation, in the same harness as the VPC controllers.

* ``"ibvs"`` (``ibvs.IBVSModel``): classical image-based visual servoing of a point of the
  robot for a fixed camera, with the reference's image velocity fed forward;
* ``"flat_feedback"`` (``flat_feedback.FlatFeedbackModel``): the linearising feedback of
  eq. (18) with a PD law on the Brunovsky model (19)-(20) and the reference's image
  acceleration fed forward — the unconstrained tracker that flatness gives without MPC.

Both are model specs registered in the model registry, so ``controller.model = "ibvs"``
selects one in any scenario; their ``build`` refuses to make a predictor and their
``build_controller`` makes the controller (``control.controllers.make_controller``). Both
apply the same amplitude and rate saturation as the VPC (``config.limits.clip``) and ignore
every visibility constraint (image bounds, forbidden areas): that is the comparison.

``BaselineController`` is their common loop: the same internal model as NL-MPC and
Flat-MPC (a unicycle driven by the commands applied, re-seeded only by ``reset``), the same
IMC disturbance ``d_k = y_p(k) - y_m(k)`` (kept from the last valid sample when the
measurement is missing), the same argument checks and the same ``StepResult``:

* ``predicted_uv_px``: the internal model rolled out over Np periods with the new command
  held (the global model, eq. 4), plus ``d`` over the horizon — what NL-MPC/Flat-MPC at
  Nc = 1 predict for the same command;
* ``cost``: the tracking cost of eq. (6), ``sum_j e_j' Q e_j`` over that prediction;
* ``max_violation``: how far that prediction breaks the configured visibility constraints
  (image bounds, forbidden areas, px); nothing is done about it, ``soft_violation_px`` is 0;
* ``iterations`` 0, ``solver_status`` ``CONVERGED``, status ``OK`` (``INVALID_MEASUREMENT``
  when the measurement is missing; ``SOLVER_FAILED`` with the running command held in the
  rare case where the law is undefined, e.g. a point behind the camera).
"""

from __future__ import annotations

import time
from typing import ClassVar, NoReturn

import numpy as np
from numpy.typing import ArrayLike

from flatvpc.control.config import VPCConfig
from flatvpc.control.options import Horizon, Limits
from flatvpc.control.predictors import UnicycleInternalModel, register_model
from flatvpc.control.solver import SolveStatus
from flatvpc.control.vpc import (
    FailurePolicy,
    IMCLoop,
    IMCSample,
    StepResult,
    StepStatus,
)
from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_instance, check_real
from flatvpc.models.global_model import rollout
from flatvpc.types import Command, Px2, PxN2


class ReferenceFit:
    """Value, first and second time derivative at the current sample (t = 0) of a
    trajectory given at the samples t = Te, 2 Te, ... (the reference horizon): the
    polynomial of degree n - 1 through its first n = min(3, Np) samples (finite
    differences; exact for a quadratic)."""

    def __init__(self, Np: int, Te_s: float) -> None:
        self.n = min(3, Np)
        t = np.arange(1.0, self.n + 1.0)
        inv = np.linalg.inv(np.vander(t, self.n, increasing=True))  # coefficients c_m of t^m
        rows = np.zeros((3, self.n))
        rows[: self.n] = inv
        self.weights = rows * np.array([1.0, 1.0 / Te_s, 2.0 / Te_s**2])[:, None]

    def at_start(self, samples: PxN2) -> tuple[Px2, Px2, Px2]:
        """``(x(0), x'(0), x''(0))`` of ``samples`` (>= n, 2) at t = Te, 2 Te, ..."""
        out = self.weights @ samples[: self.n]
        return out[0], out[1], out[2]


class _InternalModel(UnicycleInternalModel):
    """The unicycle of NL-MPC and Flat-MPC, seen by the controller's camera."""

    def __init__(self, camera: Camera) -> None:
        self.camera = camera


#: What a baseline knows when it chooses the command of sample k: the IMC loop's sample.
Sample = IMCSample


class BaselineSpec:
    """What the baselines' model specs share: a positive check of their real options, a
    ``build`` that refuses to make a predictor, and ``build_controller`` making
    ``controller`` (a ``BaselineController`` subclass, set by each spec)."""

    name: ClassVar[str]
    controller: ClassVar[type[BaselineController]]
    positive: ClassVar[tuple[str, ...]] = ()

    def _check_positive(self) -> None:
        for option in self.positive:
            object.__setattr__(self, option, check_real(option, getattr(self, option), 0.0,
                                                        strict_min=True))

    def build(self, camera: Camera, horizon: Horizon, limits: Limits) -> NoReturn:
        raise ValueError(f"{self.name} is a baseline controller, not a predictor: build it "
                         "with flatvpc.control.controllers.make_controller")

    def build_controller(self, config: VPCConfig, camera: Camera, x0_m_rad: ArrayLike,
                         u_prev: ArrayLike = (0.0, 0.0)) -> BaselineController:
        return self.controller(config, camera, x0_m_rad, u_prev)


class BaselineController(IMCLoop):
    """The common loop of the baselines (see the module docstring): the IMC bookkeeping of
    every controller (``IMCLoop``); a subclass gives the control law, ``_command``, and may
    keep memory between samples (``_reset_memory``). Its interface is
    ``control.controllers.Controller``'s, as ``VisualPredictiveController``'s.
    """

    def __init__(self, config: VPCConfig, camera: Camera, x0_m_rad: ArrayLike,
                 u_prev: ArrayLike = (0.0, 0.0)) -> None:
        self.config: VPCConfig = check_instance("config", config, VPCConfig)
        self.camera: Camera = check_instance("camera", camera, Camera)
        self._model = _InternalModel(camera)
        self.fit = ReferenceFit(config.horizon.Np, config.Te_s)
        self._steps = np.arange(1.0, config.horizon.Np + 1.0)[:, None]
        self.reset(x0_m_rad, u_prev)

    # ------------------------------------------------------------------ the law
    def _command(self, sample: Sample) -> Command:
        """The command for [k, k+1) before saturation; ``ValueError`` when undefined. It
        may update the law's memory only once nothing else can raise."""
        raise NotImplementedError

    # ------------------------------------------------------------------ one sample
    def step(self, y_measured_px: ArrayLike | None, reference_px: ArrayLike,
             u_applied_prev: ArrayLike | None = None, lead_s: float = 0.0,
             on_failure: FailurePolicy = FailurePolicy.APPLY_BEST) -> StepResult:
        """One sample; the arguments are ``VisualPredictiveController.step``'s (``on_failure``
        is checked and has nothing to act on: there is no solver)."""
        t0 = time.perf_counter()
        inputs = self._check_step_inputs(y_measured_px, reference_px, u_applied_prev, lead_s)
        check_instance("on_failure", on_failure, FailurePolicy)
        sample = self._imc_update(inputs)
        status = StepStatus.OK
        try:
            u = self._command(sample)
        except ValueError:  # the law is undefined here: hold the running command
            u, status = sample.u_prev, StepStatus.SOLVER_FAILED
        u = self.config.limits.clip(u, sample.u_prev)
        predicted, cost, violation = self._prediction(sample, u)
        self._advance(sample, u)
        valid = sample.valid
        if status is StepStatus.OK and not valid:
            status = StepStatus.INVALID_MEASUREMENT
        solver_status = (SolveStatus.QP_FAILED if status is StepStatus.SOLVER_FAILED
                         else SolveStatus.CONVERGED)
        return StepResult(u, status, solver_status, predicted, sample.y_m_px,
                          sample.disturbance.d_px.copy(), cost, 0, violation, 0.0,
                          time.perf_counter() - t0, valid)

    def _prediction(self, sample: Sample, u: Command) -> tuple[PxN2, float, float]:
        """The process prediction with ``u`` held, its eq. (6) cost, and its violation of
        the visibility constraints (see the module docstring); NaN behind the camera."""
        Np = self.config.horizon.Np
        try:
            uv = rollout(self.camera, sample.x_start, np.tile(u, (Np, 1)), self.config.Te_s).uv_px
        except ValueError:
            return np.full((Np, 2), np.nan), float("nan"), float("nan")
        predicted = uv + sample.d_h
        e = sample.reference_px - predicted
        cost = float(np.einsum("ja,ab,jb->", e, self.config.cost.Q_matrix, e))
        limits = self.config.limits
        violation = 0.0
        if limits.image_bounds is not None:
            b = limits.image_bounds
            violation = max(violation, float(np.max(b.lower - predicted)),
                            float(np.max(predicted - b.upper)))
        for area in limits.forbidden:
            violation = max(violation, float(-np.min(area.clearance(predicted)[0])))
        return predicted, cost, violation


# the baselines' modules use the loop above: imported, and registered, after it
from flatvpc.control.baselines.flat_feedback import (  # noqa: E402
    FlatFeedbackController,
    FlatFeedbackModel,
)
from flatvpc.control.baselines.ibvs import IBVSController, IBVSModel  # noqa: E402

register_model(IBVSModel)
register_model(FlatFeedbackModel)

__all__ = [
    "BaselineController",
    "FlatFeedbackController",
    "FlatFeedbackModel",
    "IBVSController",
    "IBVSModel",
    "ReferenceFit",
    "Sample",
]
