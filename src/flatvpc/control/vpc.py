"""The visual predictive controller in its Internal Model Control loop (Fig. 4 of the paper).

At each sample k, ``VisualPredictiveController.step`` takes the measured process image point
``y_p(k)`` and the reference ``image_d(k+1 .. k+Np)`` and returns the command ``u_k``:

1. the internal model (exact unicycle + the controller's camera) gives ``y_m(k)``; it runs
   in parallel to the process, driven only by the commands applied, and is only re-seeded
   by an explicit ``reset(x0)`` (the way out of ``ModelLeftImageError``);
2. ``d_k = y_p(k) - y_m(k)`` (kept from the last valid sample when the measurement is NaN
   or None: not detected);
3. the model's target is ``image_d(j) - d_k``; visibility constraints act on
   ``y_m(j) + d_k``, the predicted process point;
4. the optimiser (SQP over DAQP, or the SLSQP reference) runs from the previous solution
   shifted by one sample;
5. the first command is clipped to the actuator bounds (amplitude and rate, exactly), applied
   to the internal model, and returned with the diagnostics in a ``StepResult``.

Starting from rest with Flat-MPC: at v = 0 the flat inverse is singular (eq. 17). The flat
state is then initialised as if the robot rolled at ``v_start_mps`` along its heading,
towards the reference (forward if the first reference point is ahead of the robot on the
floor, else backward); the applied command comes from arc matching, which is defined at any
speed, so the first command is regular and within bounds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.control.config import InputTransform, PredictionModel, SolverKind, VPCConfig
from flatvpc.control.prediction import FlatContext, FlatPredictor, NonlinearPredictor
from flatvpc.control.problem import StepProblem
from flatvpc.control.solver import SolveOutcome, SolveStatus, solve_slsqp, solve_sqp
from flatvpc.models import unicycle
from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_array, check_instance, check_real

FloatArray = NDArray[np.float64]


class ModelLeftImageError(ValueError):
    """The internal model's posture left the camera's projection domain (it is behind the
    camera): no prediction can start from it. ``reset(x0)`` with a measured posture
    recovers the controller."""


def _posture(camera: Camera, x0_m_rad: ArrayLike) -> FloatArray:
    """``x0_m_rad`` as 3 finite numbers whose floor point projects in front of ``camera``."""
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
    try:
        camera.project(x0[:2])
    except ValueError as exc:
        raise ValueError(f"x0_m_rad: {exc}") from None
    return x0


def _pair_or_none(name: str, value: ArrayLike | None) -> FloatArray | None:
    """``None`` or 2 numbers (any shape with 2 entries), else a ValueError (a TypeError for
    what are not numbers: str, bool, objects) naming ``name``."""
    if value is None:
        return None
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


class StepStatus(Enum):
    """Outcome of one control step."""

    OK = "ok"
    NOT_CONVERGED = "not_converged"  # iteration limit or stall: best iterate applied
    INFEASIBLE = "infeasible"  # visibility constraints could not all hold: softened
    INVALID_MEASUREMENT = "invalid_measurement"  # NaN/None measurement: last disturbance kept
    SOLVER_FAILED = "solver_failed"  # no QP solution: the previous command, clipped


@dataclass(frozen=True)
class StepResult:
    """Everything one control step produced."""

    u: FloatArray  # (2,) command (v m/s, w rad/s) to apply over [k, k+1)
    status: StepStatus
    solver_status: SolveStatus
    predicted_uv_px: FloatArray  # (Np, 2) predicted *process* image points y_m(j) + d_k
    model_uv_px: FloatArray  # (2,) internal model output y_m(k)
    disturbance_px: FloatArray  # (2,) d_k
    cost: float  # eq. (6) (+ penalties) at the solution, px^2
    iterations: int
    max_violation: float  # largest constraint violation of the solution (hard or soft)
    soft_violation_px: float  # slack used on the visibility constraints
    solve_time_s: float  # whole step, measured around it
    measurement_valid: bool

    @property
    def flagged(self) -> bool:
        return self.status is not StepStatus.OK


class VisualPredictiveController:
    """NL-MPC or Flat-MPC in an IMC loop; build once, then call ``step`` every sample."""

    def __init__(self, config: VPCConfig, camera: Camera, x0_m_rad: ArrayLike,
                 u_prev: ArrayLike = (0.0, 0.0)) -> None:
        self.config: VPCConfig = check_instance("config", config, VPCConfig)
        self.camera: Camera = check_instance("camera", camera, Camera)
        self._chol = StepProblem.factors(config)
        if config.model is PredictionModel.NONLINEAR:
            tanh = ((config.u_min, config.u_max)
                    if config.input_transform is InputTransform.TANH else None)
            self._nl = NonlinearPredictor(camera, config.Np, config.Nc, config.Te_s, tanh)
            self._flat = None
        else:
            self._nl = None
            self._flat = FlatPredictor(camera, config.Np, config.Nc, config.Te_s, config.flat_tail)
        self.reset(x0_m_rad, u_prev)

    def reset(self, x0_m_rad: ArrayLike, u_prev: ArrayLike = (0.0, 0.0)) -> None:
        """Re-seed the internal model at the posture ``x0_m_rad`` (e.g. measured), with
        ``u_prev`` the command running now: the warm start, the disturbance (and its rate)
        and the direction of motion are cleared, as for a new controller.

        ``x0_m_rad`` is checked as by the constructor (3 finite numbers, in front of the
        camera); on an error nothing changes. This recovers from ``ModelLeftImageError``.
        """
        x0 = _posture(self.camera, x0_m_rad)
        u = _pair_or_none("u_prev", u_prev)
        if u is None:
            raise TypeError("u_prev must be 2 numbers, got None")
        self._x = x0
        self._u_prev = self._clip_amplitude(u)
        self._d = np.zeros(2)
        self._d_rate = np.zeros(2)
        self._d_seen = False
        self._d_age = 1  # periods since the disturbance was last measured
        self._x_prev: FloatArray | None = None  # where the last command took effect
        self._lead_prev = 0.0
        self._direction = 1.0  # flat model: the direction of motion (+1 forward)
        self._theta: FloatArray | None = None

    # ------------------------------------------------------------------ state
    @property
    def model_state(self) -> FloatArray:
        """Internal model posture x_m(k) (3,)."""
        return self._x.copy()

    @property
    def last_command(self) -> FloatArray:
        return self._u_prev.copy()

    def _clip_amplitude(self, u: FloatArray) -> FloatArray:
        return self._clip(u, rate=False)

    def _clip(self, u: FloatArray, rate: bool = True) -> FloatArray:
        """The command within the rate bounds (from the last command) and the amplitude bounds,
        exactly; a non-finite entry becomes 0 first."""
        cfg = self.config
        out = []
        for i in range(2):
            x = float(u[i]) if math.isfinite(u[i]) else 0.0
            if rate and cfg.du_min is not None:
                x = max(x, float(self._u_prev[i] + cfg.du_min[i]))
            if rate and cfg.du_max is not None:
                x = min(x, float(self._u_prev[i] + cfg.du_max[i]))
            if cfg.u_min is not None:
                x = max(x, float(cfg.u_min[i]))
            if cfg.u_max is not None:
                x = min(x, float(cfg.u_max[i]))
            out.append(x)
        return np.array(out)

    def _project_model(self, x: FloatArray, jacobian: bool = False) -> Any:
        """The model's image point (and Jacobian) at posture ``x``; ``ModelLeftImageError``
        when ``x`` is outside the camera's projection domain."""
        try:
            return self.camera.project_jacobian(x[:2]) if jacobian else self.camera.project(x[:2])
        except ValueError as exc:
            raise ModelLeftImageError(
                f"the internal model left the camera's projection domain ({exc}); call "
                "reset(x0) with a measured posture to go on") from None

    def _target_ahead(self, x: FloatArray, target_px: FloatArray, heading: FloatArray) -> float:
        """How far ahead of the robot (m, along ``heading``) the floor point seen at
        ``target_px`` is; 0 (no preference) when the target is on or above the horizon."""
        a, b, c = self.camera.horizon_line
        if not a * target_px[0] + b * target_px[1] + c > 0:
            return 0.0
        p = self.camera.back_project(target_px, check=False)
        return float((p - x[:2]) @ heading) if np.all(np.isfinite(p)) else 0.0

    # ------------------------------------------------------------------ per-step set-up
    def _flat_context(self, x: FloatArray, reference_model: FloatArray,
                      projected: tuple[FloatArray, FloatArray] | None = None) -> FlatContext:
        cfg = self.config
        v0 = float(self._u_prev[0])
        th = x[2]
        heading = np.array([np.cos(th), np.sin(th)])
        if abs(v0) < cfg.v_start_mps:
            # towards the target; keep the last direction unless the target is clearly
            # behind (more than one period of creeping), so noise cannot flip it back and forth
            ahead = self._target_ahead(x, reference_model[0], heading)
            if ahead * self._direction < -cfg.v_start_mps * cfg.Te_s:
                self._direction = -self._direction
            v0 = cfg.v_start_mps * self._direction
        else:
            self._direction = 1.0 if v0 > 0 else -1.0
        z0, J = projected if projected is not None else self._project_model(x, jacobian=True)
        return self._flat.context(z0, J @ (v0 * heading), 1.0 if v0 > 0 else -1.0,
                                  reference_model)

    def _initial_guess(self, target: FloatArray, ctx: FlatContext | None) -> FloatArray:
        """The previous solution shifted by one sample; cold: hold the last command (NL) or
        match the target's image velocity in one period (flat), away from v = 0."""
        Nc = self.config.Nc
        if self._theta is None:
            if self._nl is not None:
                return self._nl.theta_of(np.tile(self._u_prev, (Nc, 1)))
            theta = np.zeros((Nc, 2))
            if ctx is not None and target.shape[0] >= 2:
                v_target = (target[1] - target[0]) / self.config.Te_s
                theta[0] = (v_target - ctx.dz_base_pxps[0]) / self.config.Te_s
            return theta.reshape(-1)
        t = self._theta.reshape(Nc, 2)
        return np.vstack((t[1:], t[-1:])).reshape(-1)

    def _at_rest_on_target(self, target: FloatArray, y_m: FloatArray) -> bool:
        cfg = self.config
        if abs(self._u_prev[0]) >= cfg.v_start_mps:
            return False
        return bool(np.abs(target - y_m).max() <= cfg.rest_tolerance_px)

    def _advance(self, x_start: FloatArray, u: FloatArray, lead_s: float) -> None:
        """The internal model from the instant u takes effect to the next measurement."""
        self._x_prev, self._lead_prev = x_start, lead_s
        self._x = unicycle.step_exact(x_start, u, self.config.Te_s - lead_s, check=False)

    def _hold(self, t0: float, target: FloatArray, y_m: FloatArray, d_h: FloatArray,
              valid: bool, x_start: FloatArray, lead_s: float) -> StepResult:
        u = self._clip(np.zeros(2))
        self._advance(x_start, u, lead_s)
        self._u_prev = u
        self._theta = None
        e = target - y_m
        cost = float(np.einsum("ja,ab,jb->", e, self.config.Q, e))
        status = StepStatus.OK if valid else StepStatus.INVALID_MEASUREMENT
        return StepResult(u, status, SolveStatus.CONVERGED, y_m + d_h, y_m, self._d.copy(), cost, 0,
                          0.0, 0.0, time.perf_counter() - t0, valid)

    # ------------------------------------------------------------------ the step
    def _check_step_inputs(self, y_measured_px: ArrayLike | None, reference_px: ArrayLike,
                           u_applied_prev: ArrayLike | None, lead_s: float
                           ) -> tuple[FloatArray | None, FloatArray, FloatArray | None, float]:
        """All of ``step``'s arguments checked before anything changes: the measurement (None
        when not detected), the reference's first Np rows, the applied command, the lead."""
        cfg = self.config
        try:
            ref = check_array("reference_px", reference_px, finite=False)
        except TypeError:
            raise TypeError("reference_px must be numbers of shape (>= Np, 2), got "
                            f"{type(reference_px).__name__}") from None
        except ValueError:
            raise ValueError("reference_px must be numbers of shape (>= Np, 2)") from None
        if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] < cfg.Np:
            raise ValueError(f"reference_px must have shape (>= Np={cfg.Np}, 2), got {ref.shape}")
        ref = ref[: cfg.Np]
        if not np.isfinite(ref).all():
            raise ValueError("reference_px contains non-finite values")
        lead_s = check_real("lead_s", lead_s)
        if not 0.0 <= lead_s < cfg.Te_s:
            raise ValueError(f"lead_s must be in [0, Te_s), got {lead_s}")
        y = _pair_or_none("y_measured_px", y_measured_px)
        ua = _pair_or_none("u_applied_prev", u_applied_prev)
        if ua is not None and not np.all(np.isfinite(ua)):
            raise ValueError(f"applied command must be finite, got {ua.tolist()}")
        return y, ref, ua, lead_s

    def _update_disturbance(self, y: FloatArray | None, y_m: FloatArray) -> tuple[bool, FloatArray]:
        """IMC: ``d_k = y_p(k) - y_m(k)`` from a valid measurement (else the last one is kept),
        and the disturbance over the horizon: constant (the paper), or extrapolated at its
        rate from the last valid estimate (``d_age`` periods old)."""
        cfg = self.config
        valid = y is not None and bool(np.all(np.isfinite(y)))
        if valid:
            d_new = y - y_m
            if self._d_seen and cfg.disturbance_rate_gain is not None:
                a = cfg.disturbance_rate_gain
                # the change since the last valid sample, per period
                per_period = (d_new - self._d) / self._d_age
                self._d_rate = (1.0 - a) * self._d_rate + a * per_period
            self._d, self._d_seen, self._d_age = d_new, True, 1
        else:
            self._d_age += 1
        d_h = self._d + (self._d_age - 1 + np.arange(1, cfg.Np + 1))[:, None] * self._d_rate
        return valid, d_h

    def _evaluator(self, x_start: FloatArray, target: FloatArray,
                   projected: tuple[FloatArray, FloatArray] | None
                   ) -> tuple[Callable[[FloatArray, bool], Any], FlatContext | None]:
        """The prediction ``evaluate(theta, jacobian)`` from ``x_start`` (and the flat context)."""
        if self._nl is not None:
            nl = self._nl
            return (lambda theta, jacobian: nl.evaluate(x_start, theta, jacobian)), None
        ctx = self._flat_context(x_start, target, projected)
        flat = self._flat
        return (lambda theta, jacobian: flat.evaluate(ctx, theta, jacobian)), ctx

    def _solve(self, problem: StepProblem, theta0: FloatArray) -> SolveOutcome | None:
        """The optimiser's outcome; None when the prediction is undefined (``ValueError``)."""
        try:
            return (solve_sqp(problem, theta0) if self.config.solver is SolverKind.SQP
                    else solve_slsqp(problem, theta0))
        except ValueError:
            return None

    def step(self, y_measured_px: ArrayLike | None, reference_px: ArrayLike,
             u_applied_prev: ArrayLike | None = None, lead_s: float = 0.0) -> StepResult:
        """One sample of the IMC loop.

        ``y_measured_px``: process image point y_p(k) (2,), NaN or None when not detected
        (``INVALID_MEASUREMENT``: the last disturbance is kept);
        ``reference_px``: image_d(k+1), ..., at least Np rows (N, 2) — with ``lead_s``, the
        reference at those instants plus ``lead_s``;
        ``u_applied_prev``: the command the robot really executed over the last period if it
        differs from the one returned (quantised, saturated): the internal model is then
        advanced with it instead;
        ``lead_s`` (delay compensation, ``0 <= lead_s < Te``): the command will only take
        effect ``lead_s`` after the measurement. The internal model is predicted to that
        instant with the command still running (``u_{k-1}``), the optimisation starts there,
        and the model then runs ``Te - lead_s`` with the new command to the next measurement.

        A bad argument raises ``ValueError`` naming it, and nothing changes. When the internal
        model has left the camera's projection domain (behind the camera) the step raises
        ``ModelLeftImageError``; ``reset(x0)`` recovers.
        """
        t0 = time.perf_counter()
        cfg = self.config
        y, ref, ua, lead_s = self._check_step_inputs(y_measured_px, reference_px,
                                                     u_applied_prev, lead_s)
        if ua is not None:
            if self._x_prev is not None:  # before the first step there is nothing to redo
                self._x = unicycle.step_exact(self._x_prev, ua, cfg.Te_s - self._lead_prev,
                                              check=False)
            self._u_prev = ua
        projected = None
        if self._flat is not None and lead_s == 0.0:  # the flat context needs J there too
            projected = self._project_model(self._x, jacobian=True)
            y_m = projected[0]
        else:
            y_m = self._project_model(self._x)
        # where the robot will be when the command takes effect (the delay compensation)
        x_start = (self._x if lead_s == 0.0
                   else unicycle.step_exact(self._x, self._u_prev, lead_s, check=False))
        if lead_s != 0.0:
            self._project_model(x_start)
        valid, d_h = self._update_disturbance(y, y_m)
        target = ref - d_h
        evaluate, ctx = self._evaluator(x_start, target, projected)
        if ctx is not None and self._at_rest_on_target(target, y_m):
            # Flat-MPC at v = 0 with the target reached: stay at rest (the flat inverse is
            # singular there and a tiny chord has no direction)
            return self._hold(t0, target, y_m, d_h, valid, x_start, lead_s)
        problem = StepProblem(cfg, evaluate, target, d_h, self._u_prev, self._chol)
        outcome = self._solve(problem, self._initial_guess(target, ctx))
        return self._apply(t0, outcome, y_m, d_h, valid, x_start, lead_s)

    def _apply(self, t0: float, outcome: SolveOutcome | None, y_m: FloatArray, d_h: FloatArray,
               valid: bool, x_start: FloatArray, lead_s: float) -> StepResult:
        """The first command of the solution (or the last command when no QP solved),
        clipped, applied to the internal model and returned with the diagnostics."""
        cfg = self.config
        if outcome is None or outcome.status is SolveStatus.QP_FAILED:
            u_raw = self._u_prev.copy()
            status, solver_status = StepStatus.SOLVER_FAILED, SolveStatus.QP_FAILED
            pred = y_m + d_h
            cost, iters, viol, soft = float("nan"), 0 if outcome is None else outcome.iterations, \
                float("nan"), float("nan")
            self._theta = None
        else:
            lin = outcome.lin
            u_raw = lin.evaluation.commands[0]
            soft = lin.soft_violation
            viol = max(lin.hard_violation, soft)
            pred = lin.evaluation.uv_px + d_h
            cost, iters, solver_status = lin.cost, outcome.iterations, outcome.status
            self._theta = outcome.theta
            if soft > cfg.visibility_tol_px:
                status = StepStatus.INFEASIBLE
            elif outcome.status is not SolveStatus.CONVERGED:
                status = StepStatus.NOT_CONVERGED
            else:
                status = StepStatus.OK
        if not valid:
            status = StepStatus.INVALID_MEASUREMENT
        u = self._clip(u_raw)
        self._advance(x_start, u, lead_s)
        self._u_prev = u
        return StepResult(u, status, solver_status, pred, y_m, self._d.copy(), cost, iters, viol,
                          soft, time.perf_counter() - t0, valid)
