"""The optimisation problem of one control step: least-squares cost (eq. 6 and its remarks)
and constraints (eq. 7, 8, forbidden areas, terminal), assembled from an ``Evaluation``.

Cost: ``F(theta) = |r(theta)|^2`` with the residuals ``r`` stacked from
``L (y_m(j) - r_j)`` (``Q = L'L``), ``sqrt(n_j) L_R u_j`` or ``L_R du_j`` and the terminal
``L_T (y_m(Np) - r_Np)``. Constraints are one-sided ``g(theta) <= 0``:

* hard (actuators: amplitude, rate, and for Flat-MPC the arc-end turn rate) — never softened;
* soft (visibility: image bounds, forbidden areas, terminal box) — softened by one slack
  ``sigma >= 0`` with the exact penalty ``rho sigma`` in the solver.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flatvpc.control.config import InputPenalty, InputTransform, PredictionModel, VPCConfig
from flatvpc.control.prediction import Evaluation

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Linearisation:
    """Everything the solver needs at one iterate."""

    cost: float
    r: FloatArray  # (m,)
    Jr: FloatArray | None  # (m, n); the Jacobians are None for a values-only evaluation
    g_hard: FloatArray  # (ph,)
    G_hard: FloatArray | None  # (ph, n)
    g_soft: FloatArray  # (ps,)
    G_soft: FloatArray | None  # (ps, n)
    evaluation: Evaluation

    @property
    def hard_violation(self) -> float:
        return float(max(0.0, self.g_hard.max(initial=0.0)))

    @property
    def soft_violation(self) -> float:
        return float(max(0.0, self.g_soft.max(initial=0.0)))


def _chol_upper(M: FloatArray | None) -> FloatArray | None:
    return None if M is None else np.linalg.cholesky(M).T


#: With eq. (21), |theta| <= 5 keeps u within (1 - 9e-5) of its bounds' half-range and the
#: transform's slope above 1.8e-4: saturated moves can still be moved back.
TANH_THETA_LIMIT = 5.0
_BIG = 1e30  # stands for an infinite bound (DAQP and the merit want finite numbers)


def _box(lo: FloatArray | None, hi: FloatArray | None) -> tuple[FloatArray, FloatArray] | None:
    """(lower, upper) with infinite or missing sides replaced by -/+ _BIG; None if no side."""
    if lo is None and hi is None:
        return None
    lo_ = np.full(2, -_BIG) if lo is None else np.clip(lo, -_BIG, _BIG)
    hi_ = np.full(2, _BIG) if hi is None else np.clip(hi, -_BIG, _BIG)
    return lo_, hi_


@dataclass(frozen=True)
class ProblemFactors:
    """What every step's problem shares, computed once per controller."""

    LQ: FloatArray | None  # None when Q = I
    LR: FloatArray | None
    LT: FloatArray | None
    amplitude: tuple[FloatArray, FloatArray] | None
    rate: tuple[FloatArray, FloatArray] | None
    turn: tuple[float, float] | None
    image: tuple[FloatArray, FloatArray] | None
    sqrt_RV: float | None  # flat smoothing weight on V_j - V_{j-1}
    theta_limit: float | None  # tanh transform: |theta| <= limit keeps tanh out of its tails


def _rows(x: FloatArray, box: tuple[FloatArray, FloatArray]) -> FloatArray:
    """Values of ``x - hi <= 0`` then ``lo - x <= 0`` for x (N, 2), flattened."""
    return np.concatenate(((x - box[1]).reshape(-1), (box[0] - x).reshape(-1)))


def _row_jac(dx: FloatArray) -> FloatArray:
    flat = dx.reshape(-1, dx.shape[-1])
    return np.concatenate((flat, -flat))


class StepProblem:
    """The problem of one sample: fixed reference, disturbance and previous command."""

    def __init__(self, config: VPCConfig, evaluate: Callable[[FloatArray, bool], Evaluation],
                 reference_model_px: FloatArray, disturbance_px: FloatArray,
                 u_prev: FloatArray, factors: ProblemFactors) -> None:
        self.config = config
        self.evaluate = evaluate
        self.ref = reference_model_px  # (Np, 2): image_d - d, the model's target
        self.d = disturbance_px
        self.u_prev = u_prev
        self.f = factors

    @staticmethod
    def factors(config: VPCConfig) -> ProblemFactors:
        """Cholesky factors of the weights and the bounds in solver form, once per controller."""
        LQ = _chol_upper(config.Q)
        if LQ is not None and np.array_equal(LQ, np.eye(2)):
            LQ = None
        amplitude = (_box(config.u_min, config.u_max)
                     if config.input_transform is InputTransform.NONE else None)
        turn = None
        if config.model is PredictionModel.FLAT and config.u_min is not None and config.u_max is not None:
            turn = (float(max(config.u_min[1], -_BIG)), float(min(config.u_max[1], _BIG)))
        image = None
        if config.image_bounds is not None:
            image = (config.image_bounds.lower, config.image_bounds.upper)
        limit = TANH_THETA_LIMIT if config.input_transform is InputTransform.TANH else None
        sqrt_rv = None if config.RV is None else float(np.sqrt(config.RV))
        return ProblemFactors(LQ, _chol_upper(config.R), _chol_upper(config.Q_terminal), amplitude,
                              _box(config.du_min, config.du_max), turn, image, sqrt_rv, limit)

    def linearise(self, theta: FloatArray, jacobian: bool = True) -> Linearisation:
        """Residuals and constraints at ``theta``; their Jacobians only with ``jacobian``."""
        ev = self.evaluate(theta, jacobian)
        cfg, f = self.config, self.f
        n = theta.size
        jac = jacobian
        err = ev.uv_px - self.ref
        res = [(err if f.LQ is None else err @ f.LQ.T).reshape(-1)]
        rj = [(ev.duv if f.LQ is None else f.LQ @ ev.duv).reshape(-1, n)] if jac else []
        cmd = ev.commands
        du = cmd.copy()
        du[0] -= self.u_prev
        du[1:] -= cmd[:-1]
        if jac:
            ddu = ev.dcommands.copy()
            ddu[1:] -= ev.dcommands[:-1]
        if f.LR is not None:
            if cfg.input_penalty is InputPenalty.U:
                sw = np.sqrt(ev.weights)[:, None]
                res.append(((cmd @ f.LR.T) * sw).reshape(-1))
                if jac:
                    rj.append(((f.LR @ ev.dcommands) * sw[:, :, None]).reshape(-1, n))
            else:
                res.append((du @ f.LR.T).reshape(-1))
                if jac:
                    rj.append((f.LR @ ddu).reshape(-1, n))
        if f.sqrt_RV is not None and n > 2:
            V = theta.reshape(-1, 2)
            res.append(f.sqrt_RV * (V[1:] - V[:-1]).reshape(-1))
            if jac:
                D = np.zeros((n - 2, n))
                idx = np.arange(n - 2)
                D[idx, idx], D[idx, idx + 2] = -f.sqrt_RV, f.sqrt_RV
                rj.append(D)
        if f.LT is not None:
            res.append(f.LT @ err[-1])
            if jac:
                rj.append(f.LT @ ev.duv[-1])
        r = np.concatenate(res) if len(res) > 1 else res[0]

        hv, hj = [], []
        if f.amplitude is not None:
            hv.append(_rows(cmd, f.amplitude))
            if jac:
                hj.append(_row_jac(ev.dcommands))
        if f.theta_limit is not None:
            hv.append(np.concatenate((theta - f.theta_limit, -f.theta_limit - theta)))
            if jac:
                hj.append(np.concatenate((np.eye(n), -np.eye(n))))
        if f.rate is not None:
            hv.append(_rows(du, f.rate))
            if jac:
                hj.append(_row_jac(ddu))
        if f.turn is not None and ev.turn_end is not None:
            hv.append(np.concatenate((ev.turn_end - f.turn[1], f.turn[0] - ev.turn_end)))
            if jac:
                hj.append(np.concatenate((ev.dturn_end, -ev.dturn_end)))

        sv, sj = [], []
        proc = ev.uv_px + self.d  # predicted process image points (IMC)
        if f.image is not None:
            sv.append(_rows(proc, f.image))
            if jac:
                sj.append(_row_jac(ev.duv))
        for area in cfg.forbidden:
            g, grad = area.clearance(proc)
            sv.append(-g)
            if jac:
                sj.append(-np.einsum("ja,jan->jn", grad, ev.duv))
        if cfg.terminal_tol_px is not None:
            tol = np.full(2, cfg.terminal_tol_px)
            sv.append(_rows(err[-1:], (-tol, tol)))
            if jac:
                sj.append(_row_jac(ev.duv[-1:]))
        g_hard = np.concatenate(hv) if hv else np.zeros(0)
        g_soft = np.concatenate(sv) if sv else np.zeros(0)
        if not jac:
            return Linearisation(float(r @ r), r, None, g_hard, None, g_soft, None, ev)
        G_hard = np.concatenate(hj) if hj else np.zeros((0, n))
        G_soft = np.concatenate(sj) if sj else np.zeros((0, n))
        Jr = np.concatenate(rj) if len(rj) > 1 else rj[0]
        return Linearisation(float(r @ r), r, Jr, g_hard, G_hard, g_soft, G_soft, ev)
