"""The visual predictive controller in its Internal Model Control loop (Fig. 4 of the paper).

Build it once from a ``VPCConfig`` and a camera; then ``step`` every sample. A step is a
short sequence of phases, each a small function:

1. **IMC update** — the internal model (the predictor's own, driven only by the commands
   applied; re-seeded only by ``reset``) gives ``y_m(k)``, and ``d_k = y_p(k) - y_m(k)``
   (kept from the last valid sample when the measurement is missing);
2. **targets** — the model's target is ``image_d(j) - d_j`` over the horizon;
3. **problem** — the predictor's ``Prediction`` of the sample with the cost terms and the
   constraints (visibility on the predicted process point ``y_m(j) + d_j``);
4. **solve** — SQP over the configured QP solver (or the SLSQP reference) from the last
   solution shifted by one sample;
5. **apply** — the first command, chosen by the caller's ``FailurePolicy`` when the solver
   did not converge, clipped exactly to the actuator bounds, applied to the internal model
   and returned with the diagnostics in a ``StepResult``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any, NamedTuple, Protocol, cast

import numpy as np
from numpy.typing import ArrayLike

from flatvpc.control.compiled import CompiledStep
from flatvpc.control.config import VPCConfig
from flatvpc.control.constraints import Constraint
from flatvpc.control.costs import Cost
from flatvpc.control.options import SolverKind
from flatvpc.control.predictors import Prediction, Predictor, StepState
from flatvpc.control.problem import StepProblem, terms_for
from flatvpc.control.qp import qp_solver
from flatvpc.control.rows import StepData
from flatvpc.control.solver import SolveOutcome, SolveStatus, solve_slsqp, solve_sqp
from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_array, check_instance, check_real
from flatvpc.types import Command, FloatArray, Posture, Px2, PxN2, Theta


class ModelLeftImageError(ValueError):
    """The internal model's posture left the camera's projection domain (it is behind the
    camera): no prediction can start from it. ``reset(x0)`` with a measured posture
    recovers the controller."""


class StepStatus(Enum):
    """Outcome of one control step."""

    OK = "ok"
    NOT_CONVERGED = "not_converged"  # iteration limit or stall: the policy's command applied
    INFEASIBLE = "infeasible"  # visibility constraints could not all hold: softened
    INVALID_MEASUREMENT = "invalid_measurement"  # NaN/None measurement: last disturbance kept
    SOLVER_FAILED = "solver_failed"  # no QP solution: the running command, clipped


class FailurePolicy(Enum):
    """What ``step`` does when the solver ends otherwise than ``CONVERGED``."""

    APPLY_BEST = "apply_best"  # the best iterate's command (the running one if no QP solved)
    HOLD = "hold"  # the running command, within the rate bounds
    RAISE = "raise"  # raise ``SolveFailedError``; the controller is left as it was


class SolveFailedError(RuntimeError):
    """The solver did not converge and the caller asked for ``FailurePolicy.RAISE``."""

    def __init__(self, status: SolveStatus, iterations: int) -> None:
        super().__init__(f"the step's solver ended {status.value} after {iterations} "
                         "iterations")
        self.status, self.iterations = status, iterations


@dataclass(frozen=True)
class StepResult:
    """Everything one control step produced."""

    u: Command  # (2,) command (v m/s, w rad/s) to apply over [k, k+1)
    status: StepStatus
    solver_status: SolveStatus
    predicted_uv_px: PxN2  # (Np, 2) predicted *process* image points y_m(j) + d_k
    model_uv_px: Px2  # (2,) internal model output y_m(k)
    disturbance_px: Px2  # (2,) d_k
    cost: float  # eq. (6) (+ penalties) at the solution, px^2
    iterations: int
    max_violation: float  # largest constraint violation of the solution (hard or soft)
    soft_violation_px: float  # slack used on the visibility constraints
    solve_time_s: float  # whole step, measured around it
    measurement_valid: bool

    @property
    def flagged(self) -> bool:
        return self.status is not StepStatus.OK


class Disturbance(NamedTuple):
    """The IMC disturbance estimate: ``d_k`` and its rate (per period), whether one was
    ever measured, and how many periods ago the last valid measurement came."""

    d_px: Px2
    rate_px: Px2
    seen: bool = False
    age: int = 1

    def update(self, y_px: Px2 | None, y_m_px: Px2, gain: float | None) -> Disturbance:
        """IMC: ``d_k = y_p(k) - y_m(k)`` from a valid measurement, else the last is kept;
        with ``gain``, the rate is smoothed exponentially from the change per period."""
        if y_px is None or not bool(np.all(np.isfinite(y_px))):
            return self._replace(age=self.age + 1)
        d_new = y_px - y_m_px
        rate = self.rate_px
        if self.seen and gain is not None:
            rate = (1.0 - gain) * rate + gain * (d_new - self.d_px) / self.age
        return Disturbance(d_new, rate, True, 1)

    def over_horizon(self, steps: FloatArray) -> PxN2:
        """``d`` at samples k+1..k+Np (``steps`` = 1..Np as a column): constant (the
        paper) or extrapolated at its rate."""
        return self.d_px + (steps + (self.age - 1)) * self.rate_px


def _checked_pair(name: str, value: ArrayLike | None) -> FloatArray | None:
    """``None`` or 2 numbers (any shape with 2 entries), else a ValueError (a TypeError for
    what are not numbers) naming ``name``."""
    if value is None:
        return None
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (2,):
        return value.copy()  # the hot path's own arrays (copied: the caller may reuse them)
    try:
        arr = check_array(name, value, finite=False)
    except TypeError:
        raise TypeError(f"{name} must be 2 numbers, got {type(value).__name__} "
                        f"{value!r}") from None
    except ValueError:
        raise ValueError(f"{name} must be 2 numbers, got {value!r}") from None
    if arr.size != 2 or arr.ndim > 2:
        raise ValueError(f"{name} must be 2 numbers, got shape {arr.shape}")
    return arr.reshape(2)


def _checked_posture(x0_m_rad: ArrayLike) -> Posture:
    """``x0_m_rad`` as 3 finite numbers."""
    try:
        x0 = check_array("x0_m_rad", x0_m_rad, finite=False).reshape(-1)
    except TypeError:
        raise TypeError(f"x0_m_rad (the model posture) must be 3 finite numbers, "
                        f"got {type(x0_m_rad).__name__} {x0_m_rad!r}") from None
    except ValueError:
        raise ValueError(f"x0_m_rad (the model posture) must be 3 finite numbers, "
                         f"got {x0_m_rad!r}") from None
    if x0.shape != (3,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0_m_rad (the model posture) must be 3 finite numbers, "
                         f"got {x0.tolist()}")
    return x0


def _terms(name: str, terms: Sequence[Any], method: str) -> tuple[Any, ...]:
    """The caller's extra terms, each checked to have ``method``."""
    seq = tuple(check_instance(name, terms, (tuple, list)))
    for i, term in enumerate(seq):
        if not callable(getattr(term, method, None)):
            raise TypeError(f"{name}[{i}] must have a {method}() method, got {term!r}")
    return seq


class _Inputs(NamedTuple):
    """``step``'s arguments, checked."""

    y_px: Px2 | None
    reference_px: PxN2
    u_applied: Command | None
    lead_s: float


class IMCSample(NamedTuple):
    """The IMC update of one sample, not yet committed to the controller."""

    x_now: FloatArray  # the internal model at sample k
    x_start: FloatArray  # where the new command takes effect (after lead_s)
    u_prev: Command  # the command running now
    y_px: Px2 | None  # the measurement y_p(k) as given (None: not detected)
    y_m_px: Px2
    disturbance: Disturbance
    d_h: PxN2  # (Np, 2)
    reference_px: PxN2  # (Np, 2) image_d(k+1..k+Np)
    target_px: PxN2  # (Np, 2) the model's target image_d(j) - d_j
    lead_s: float

    @property
    def valid(self) -> bool:
        return self.disturbance.age == 1 and self.disturbance.seen

    @property
    def y_hat_px(self) -> Px2:
        """The process image point: y_p(k) when measured, else y_m(k) + d."""
        if self.valid and self.y_px is not None:
            return self.y_px
        return self.y_m_px + self.disturbance.d_px


class _InternalModel(Protocol):
    """What the IMC loop needs of an internal model (a ``Predictor`` is one)."""

    def initial_state(self, posture: Posture, u_prev: Command) -> FloatArray: ...

    def advance(self, x: FloatArray, u: Command, dt_s: float) -> FloatArray: ...

    def posture(self, x: FloatArray) -> Posture: ...

    def output(self, x: FloatArray) -> Px2: ...


class IMCLoop:
    """The Internal Model Control bookkeeping every controller of the package shares
    (Fig. 4): the internal model driven by the commands applied, the disturbance
    ``d = y_p - y_m``, the checks of ``step``'s arguments, ``reset``. A controller sets
    ``config``, ``camera``, ``_model`` (its internal model) and ``_steps`` (1..Np as a
    column), then calls ``reset``; ``_reset_memory`` clears its own memory."""

    config: VPCConfig
    camera: Camera
    _model: _InternalModel
    _steps: FloatArray
    _theta: Theta | None = None  # the warm start, for controllers that keep one

    def reset(self, x0_m_rad: ArrayLike, u_prev: ArrayLike = (0.0, 0.0)) -> None:
        """Re-seed the internal model at the posture ``x0_m_rad`` (e.g. measured), with
        ``u_prev`` the command running now: the disturbance (and its rate) and the
        controller's memory are cleared, as for a new controller.

        ``x0_m_rad`` is checked as by the constructor (3 finite numbers, in front of the
        camera); on an error nothing changes. This recovers from ``ModelLeftImageError``.
        """
        x, u = self._state_at(x0_m_rad, u_prev)
        self._x, self._u_prev = x, u
        self._disturbance = Disturbance(np.zeros(2), np.zeros(2))
        self._x_prev: FloatArray | None = None  # where the last command took effect
        self._lead_prev = 0.0
        self._reset_memory()

    def correct(self, x_m_rad: ArrayLike, u_prev: ArrayLike) -> None:
        """Set the internal model at the posture ``x_m_rad`` (an estimator's correction,
        ``control/estimators``), with ``u_prev`` the command running now. Unlike ``reset``
        the warm start, the predictor's memory and the disturbance are kept; the next step
        must then be given no applied command (the posture already accounts for it)."""
        x, u = self._state_at(x_m_rad, u_prev)
        # in place: with the compiled step, _x and _u_prev are views of its state buffer
        self._x[...] = x
        self._u_prev[...] = u
        self._x_prev = None

    def _state_at(self, x0_m_rad: ArrayLike, u_prev: ArrayLike) -> tuple[FloatArray, Command]:
        """The internal model's state at the posture ``x0_m_rad`` (3 finite numbers, in front
        of the camera) with ``u_prev`` running (within the bounds), both checked."""
        x0 = _checked_posture(x0_m_rad)
        u = _checked_pair("u_prev", u_prev)
        if u is None:
            raise TypeError("u_prev must be 2 numbers, got None")
        u = self.config.limits.clip(u, None)
        x = self._model.initial_state(x0, u)
        try:
            self._model.output(x)
        except ValueError as exc:
            raise ValueError(f"x0_m_rad: {exc}") from None
        return x, u

    def _reset_memory(self) -> None:
        """Clear what the controller itself remembers between samples."""

    @property
    def model_state(self) -> Posture:
        """Internal model posture x_m(k) (3,)."""
        return self._model.posture(self._x)

    @property
    def last_command(self) -> Command:
        return self._u_prev.copy()

    def _output(self, x: FloatArray) -> Px2:
        """The model's image point; ``ModelLeftImageError`` outside the projection domain."""
        try:
            return self._model.output(x)
        except ValueError as exc:
            raise ModelLeftImageError(
                f"the internal model left the camera's projection domain ({exc}); call "
                "reset(x0) with a measured posture to go on") from None

    def _imc_update(self, inputs: _Inputs) -> IMCSample:
        """The internal model at k (replayed with the command really applied, when given),
        where the new command takes effect, and the disturbance over the horizon."""
        x, u_prev = self._x, self._u_prev
        if inputs.u_applied is not None:
            if self._x_prev is not None:  # before the first step there is nothing to redo
                x = self._model.advance(self._x_prev, inputs.u_applied,
                                        self.config.Te_s - self._lead_prev)
            u_prev = inputs.u_applied
        try:
            y_m = self._output(x)
            x_start = x
            if inputs.lead_s != 0.0:  # delay compensation: the robot when the command acts
                x_start = self._model.advance(x, u_prev, inputs.lead_s)
                self._output(x_start)
        except ModelLeftImageError:
            # what the robot really executed took the model out: keep it, so that the
            # controller stays unusable until reset (no prediction from a stale model)
            self._x, self._u_prev = x, u_prev
            raise
        disturbance = self._disturbance.update(inputs.y_px, y_m,
                                               self.config.imc.disturbance_rate_gain)
        d_h = disturbance.over_horizon(self._steps)
        return IMCSample(x, x_start, u_prev, inputs.y_px, y_m, disturbance, d_h,
                         inputs.reference_px, inputs.reference_px - d_h, inputs.lead_s)

    def _advance(self, sample: IMCSample, u: Command) -> None:
        """The new command applied to the internal model, to the next measurement."""
        self._x_prev, self._lead_prev = sample.x_start, sample.lead_s
        self._x = self._model.advance(sample.x_start, u, self.config.Te_s - sample.lead_s)
        self._u_prev = u
        self._disturbance = sample.disturbance

    def _result(self, t0: float, sample: IMCSample, u: Command, status: StepStatus,
                solver_status: SolveStatus, predicted_px: PxN2,
                diagnostics: tuple[float, int, float, float]) -> StepResult:
        """The ``StepResult`` of a step begun at ``t0`` (an invalid measurement flags it)."""
        cost, iters, viol, soft = diagnostics
        valid = sample.valid
        return StepResult(u, status if valid else StepStatus.INVALID_MEASUREMENT, solver_status,
                          predicted_px, sample.y_m_px, sample.disturbance.d_px.copy(), cost,
                          iters, viol, soft, time.perf_counter() - t0, valid)

    def _rest(self, t0: float, sample: IMCSample) -> StepResult:
        """Stay at rest (the zero command within the rate bounds), without a solve; the
        warm start is dropped."""
        u = self.config.limits.clip(np.zeros(2), sample.u_prev)
        self._advance(sample, u)
        self._theta = None
        e = sample.target_px - sample.y_m_px
        cost = float(np.einsum("ja,ab,jb->", e, self.config.cost.Q_matrix, e))
        return self._result(t0, sample, u, StepStatus.OK, SolveStatus.CONVERGED,
                            sample.y_m_px + sample.d_h, (cost, 0, 0.0, 0.0))

    def _check_step_inputs(self, y_measured_px: ArrayLike | None, reference_px: ArrayLike,
                           u_applied_prev: ArrayLike | None, lead_s: float) -> _Inputs:
        """All of ``step``'s arguments checked before anything changes: the measurement (None
        when not detected), the reference's first Np rows, the applied command, the lead."""
        Np, Te = self.config.horizon.Np, self.config.Te_s
        if type(reference_px) is np.ndarray and reference_px.dtype == np.float64:
            ref = reference_px  # the loop's own array: only the shape and values to check
        else:
            ref = self._reference_array(reference_px)
        if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] < Np:
            raise ValueError(f"reference_px must have shape (>= Np={Np}, 2), got {ref.shape}")
        ref = ref[:Np]
        if not np.isfinite(ref).all():
            raise ValueError("reference_px contains non-finite values")
        if type(lead_s) is not float:  # the hot path passes a float: no generic check
            lead_s = check_real("lead_s", lead_s)
        if not 0.0 <= lead_s < Te:
            raise ValueError(f"lead_s must be in [0, Te_s), got {lead_s}")
        y = _checked_pair("y_measured_px", y_measured_px)
        ua = _checked_pair("u_applied_prev", u_applied_prev)
        if ua is not None and not np.all(np.isfinite(ua)):
            raise ValueError(f"applied command must be finite, got {ua.tolist()}")
        return _Inputs(y, ref, ua, lead_s)

    @staticmethod
    def _reference_array(reference_px: ArrayLike) -> FloatArray:
        try:
            return check_array("reference_px", reference_px, finite=False)
        except TypeError:
            raise TypeError("reference_px must be numbers of shape (>= Np, 2), got "
                            f"{type(reference_px).__name__}") from None
        except ValueError:
            raise ValueError("reference_px must be numbers of shape (>= Np, 2)") from None


class VisualPredictiveController(IMCLoop):
    """NL-MPC, Flat-MPC or any registered model in an IMC loop; build once, then ``step``."""

    def __init__(self, config: VPCConfig, camera: Camera, x0_m_rad: ArrayLike,
                 u_prev: ArrayLike = (0.0, 0.0), *, extra_costs: Sequence[Cost] = (),
                 extra_constraints: Sequence[Constraint] = ()) -> None:
        """``extra_costs`` / ``extra_constraints``: terms of the caller's own, added to
        those the configuration and the predictor give (see ``docs/extending.md``)."""
        self.config: VPCConfig = check_instance("config", config, VPCConfig)
        self.camera: Camera = check_instance("camera", camera, Camera)
        self.predictor: Predictor = config.model.build(camera, config.horizon, config.limits)
        self._model = self.predictor
        costs, constraints = terms_for(config, self.predictor)
        self.costs: tuple[Cost, ...] = (*costs, *_terms("extra_costs", extra_costs, "residuals"))
        self.constraints: tuple[Constraint, ...] = (
            *constraints, *_terms("extra_constraints", extra_constraints, "rows"))
        self.qp = qp_solver(config.solver.qp_solver)
        self.compiled = (CompiledStep.build(config, self.predictor, self.costs, self.constraints)
                         if config.solver.compiled else None)
        self._steps = np.arange(1.0, config.horizon.Np + 1.0)[:, None]  # samples ahead
        self.reset(x0_m_rad, u_prev)

    def _reset_memory(self) -> None:
        """The warm start and the predictor's memory; with the compiled step, the state
        buffer it steps (``_x`` and ``_u_prev`` become views of it)."""
        self._theta: Theta | None = None
        self.predictor.reset()
        if self.compiled is not None:
            self._state = self.compiled.new_state(self._x, self._u_prev)
            self._x, self._u_prev = self._state[0:3], self._state[3:5]

    def correct_posture(self, x_m_rad: FloatArray) -> None:
        """``correct`` to a posture an estimator has checked already (3 finite numbers, in
        front of the camera: ``estimators.ekf_kernels.ekf_period`` does), the running
        command kept. With the compiled step, whose internal model's state is the posture
        itself, it is set in place without ``correct``'s checks (they cost about 35 us, half
        the compiled step); otherwise it is ``correct``."""
        if self.compiled is None:
            self.correct(x_m_rad, self._u_prev)
            return
        self._x[...] = x_m_rad
        self._x_prev = None

    # ------------------------------------------------------------------ phases 2-4
    def _solve(self, sample: IMCSample, prediction: Prediction) -> SolveOutcome | None:
        """The sample's problem and the solver's outcome (None when it could not start)."""
        data = StepData(sample.target_px, sample.d_h, sample.u_prev)
        theta0 = prediction.initial_guess(self._theta)
        if self.compiled is not None:
            return self.compiled.solve(prediction, data, theta0)
        problem = StepProblem(prediction, self.costs, self.constraints, data)
        opts = self.config.solver
        try:
            if opts.method is SolverKind.SQP:
                return solve_sqp(problem, theta0, opts, self.qp)
            return solve_slsqp(problem, theta0)
        except ValueError:  # the prediction is undefined even at the initial guess
            return None

    # ------------------------------------------------------------------ phase 5: apply
    def _outcome_result(self, sample: IMCSample, outcome: SolveOutcome | None,
                        policy: FailurePolicy) -> tuple[Command, StepStatus, SolveStatus,
                                                        PxN2, tuple[float, int, float, float]]:
        """The command to apply and the diagnostics, by the failure policy."""
        if outcome is None or outcome.status is SolveStatus.QP_FAILED:
            iters = 0 if outcome is None else outcome.iterations
            if policy is FailurePolicy.RAISE:
                raise SolveFailedError(SolveStatus.QP_FAILED, iters)
            nan = float("nan")
            return (sample.u_prev, StepStatus.SOLVER_FAILED, SolveStatus.QP_FAILED,
                    sample.y_m_px + sample.d_h, (nan, iters, nan, nan))
        lin = outcome.lin
        converged = outcome.status is SolveStatus.CONVERGED
        if not converged and policy is FailurePolicy.RAISE:
            raise SolveFailedError(outcome.status, outcome.iterations)
        soft = lin.soft_violation
        status = (StepStatus.INFEASIBLE if soft > self.config.solver.visibility_tol_px
                  else StepStatus.OK if converged else StepStatus.NOT_CONVERGED)
        u = (lin.evaluation.commands[0] if converged or policy is FailurePolicy.APPLY_BEST
             else sample.u_prev)
        return (u, status, outcome.status, lin.evaluation.uv_px + sample.d_h,
                (lin.cost, outcome.iterations, max(lin.hard_violation, soft), soft))

    def _commit(self, sample: IMCSample, u: Command, theta: Theta | None) -> None:
        """The new command applied to the internal model; the warm start kept."""
        self._advance(sample, u)
        self._theta = theta

    # ------------------------------------------------------------------ the step
    def step(self, y_measured_px: ArrayLike | None, reference_px: ArrayLike,
             u_applied_prev: ArrayLike | None = None, lead_s: float = 0.0,
             on_failure: FailurePolicy = FailurePolicy.APPLY_BEST) -> StepResult:
        """One sample of the IMC loop.

        ``y_measured_px``: process image point y_p(k) (2,), NaN or None when not detected
        (``INVALID_MEASUREMENT``: the last disturbance is kept);
        ``reference_px``: image_d(k+1), ..., at least Np rows (N, 2) — with ``lead_s``, the
        reference at those instants plus ``lead_s``;
        ``u_applied_prev``: the command the robot really executed over the last period if it
        differs from the one returned (quantised, saturated): the model is advanced with it;
        ``lead_s`` (delay compensation, ``0 <= lead_s < Te``): the command takes effect
        ``lead_s`` after the measurement (the model is predicted to then);
        ``on_failure``: what to apply when the solver does not converge.

        A bad argument raises ``ValueError`` naming it, and nothing changes; so does
        ``SolveFailedError`` under ``FailurePolicy.RAISE``. When the internal model has left
        the camera's projection domain the step raises ``ModelLeftImageError``;
        ``reset(x0)`` recovers.
        """
        t0 = time.perf_counter()
        if self.compiled is not None:
            return self._compiled_step(t0, y_measured_px, reference_px, u_applied_prev,
                                       lead_s, on_failure)
        inputs = self._check_step_inputs(y_measured_px, reference_px, u_applied_prev, lead_s)
        if type(on_failure) is not FailurePolicy:  # the hot path: no generic check
            check_instance("on_failure", on_failure, FailurePolicy)
        sample = self._imc_update(inputs)
        prediction = self.predictor.prepare(
            StepState(sample.x_start, sample.y_m_px, sample.u_prev, sample.target_px))
        if prediction is None:  # at rest on the target: stay at rest
            return self._rest(t0, sample)
        outcome = self._solve(sample, prediction)
        u, status, solver_status, pred, (cost, iters, viol, soft) = self._outcome_result(
            sample, outcome, on_failure)
        u = self.config.limits.clip(u, sample.u_prev)
        theta = outcome.theta if status is not StepStatus.SOLVER_FAILED and outcome else None
        self._commit(sample, u, theta)
        self.predictor.commit(prediction)
        return self._result(t0, sample, u, status, solver_status, pred, (cost, iters, viol, soft))

    # ------------------------------------------------------------------ the compiled step
    def _fast_inputs(self, y: ArrayLike | None, ref: ArrayLike, ua: ArrayLike | None,
                     lead_s: float, on_failure: FailurePolicy) -> bool:
        """Whether ``step``'s arguments are the hot path's own arrays (then only their
        values are checked, in the compiled step)."""
        Np = self.config.horizon.Np
        return (type(ref) is np.ndarray and ref.dtype == np.float64 and ref.ndim == 2
                and ref.shape[1] == 2 and ref.shape[0] >= Np and _is_pair(y) and _is_pair(ua)
                and type(lead_s) is float and 0.0 <= lead_s < self.config.Te_s
                and type(on_failure) is FailurePolicy)

    def _compiled_step(self, t0: float, y: ArrayLike | None, ref: ArrayLike,
                       ua: ArrayLike | None, lead_s: float,
                       on_failure: FailurePolicy) -> StepResult:
        """``step`` as one compiled call on the state buffer (``compiled/step.py``)."""
        assert self.compiled is not None
        if not self._fast_inputs(y, ref, ua, lead_s, on_failure):
            y, ref, ua, lead_s = self._check_step_inputs(y, ref, ua, lead_s)
            check_instance("on_failure", on_failure, FailurePolicy)
        Np = self.config.horizon.Np
        out = np.empty(13 + 2 * Np)  # new each step: the result's arrays are views of it
        code = self.compiled.step(self._state, cast(FloatArray, ref),
                                  _NAN2 if y is None else cast(FloatArray, y),
                                  cast("FloatArray | None", ua), lead_s,
                                  _POLICY_CODE[on_failure], out)
        if code:
            self._raise_compiled(code, ua, lead_s, out)
        return StepResult(out[0:2], _STEP_STATUS[int(out[2])], _SOLVE_STATUS[int(out[3])],
                          out[13:].reshape(Np, 2), out[8:10], out[10:12], float(out[4]),
                          int(out[5]), float(out[6]), float(out[7]), time.perf_counter() - t0,
                          bool(out[12]))

    def _raise_compiled(self, code: int, ua: ArrayLike | None, lead_s: float,
                        out: FloatArray) -> None:
        """The error the reference step raises where the compiled step stopped (codes of
        ``compiled/step.py``: 1 reference, 2 applied command, 3 model out, 4 RAISE)."""
        if code == 1:
            raise ValueError("reference_px contains non-finite values")
        if code == 2:
            raise ValueError(f"applied command must be finite, got {np.asarray(ua).tolist()}")
        if code == 3:  # the model (replayed) is out: its own message
            self._output(self._x)
            self._output(self._model.advance(self._x, self._u_prev, lead_s))
            raise ModelLeftImageError("the internal model left the camera's projection domain")
        raise SolveFailedError(_SOLVE_STATUS[int(out[3])], int(out[5]))


def _is_pair(value: object) -> bool:
    """None, or a float array of 2 entries (the hot path's)."""
    return value is None or (type(value) is np.ndarray and value.dtype == np.float64
                             and value.shape == (2,))


_NAN2 = np.full(2, np.nan)  # no measurement
_STEP_STATUS, _SOLVE_STATUS = tuple(StepStatus), tuple(SolveStatus)  # the compiled codes
_POLICY_CODE = {p: i for i, p in enumerate(FailurePolicy)}
