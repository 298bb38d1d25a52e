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

from flatvpc.control.config import InputPenalty, InputTransform, VPCConfig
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


def _box_rows(x: FloatArray, dx: FloatArray | None, lo: FloatArray | None,
              hi: FloatArray | None) -> tuple[list[FloatArray], list[FloatArray]]:
    """Rows of ``x - hi <= 0`` and ``lo - x <= 0`` for x (N, 2), dx (N, 2, n), finite bounds only."""
    vals, jacs = [], []
    if hi is not None:
        keep = np.isfinite(hi)
        vals.append((x - hi)[:, keep].reshape(-1))
        if dx is not None:
            jacs.append(dx[:, keep, :].reshape(-1, dx.shape[-1]))
    if lo is not None:
        keep = np.isfinite(lo)
        vals.append((lo - x)[:, keep].reshape(-1))
        if dx is not None:
            jacs.append(-dx[:, keep, :].reshape(-1, dx.shape[-1]))
    return vals, jacs


class StepProblem:
    """The problem of one sample: fixed reference, disturbance and previous command."""

    def __init__(self, config: VPCConfig, evaluate: Callable[[FloatArray, bool], Evaluation],
                 reference_model_px: FloatArray, disturbance_px: FloatArray,
                 u_prev: FloatArray, chol: tuple[FloatArray, FloatArray | None, FloatArray | None]
                 ) -> None:
        self.config = config
        self.evaluate = evaluate
        self.ref = reference_model_px  # (Np, 2): image_d - d, the model's target
        self.d = disturbance_px
        self.u_prev = u_prev
        self.LQ, self.LR, self.LT = chol
        self._amplitude = config.input_transform is InputTransform.NONE

    @staticmethod
    def factors(config: VPCConfig) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
        """Cholesky factors of Q, R and Q_terminal, computed once per controller."""
        return _chol_upper(config.Q), _chol_upper(config.R), _chol_upper(config.Q_terminal)

    def linearise(self, theta: FloatArray, jacobian: bool = True) -> Linearisation:
        """Residuals and constraints at ``theta``; their Jacobians only with ``jacobian``."""
        ev = self.evaluate(theta, jacobian)
        cfg = self.config
        n = theta.size
        jac = jacobian
        err = ev.uv_px - self.ref
        res = [(err @ self.LQ.T).reshape(-1)]
        rj = [np.einsum("ab,jbn->jan", self.LQ, ev.duv).reshape(-1, n)] if jac else []
        du = np.diff(ev.commands, axis=0, prepend=self.u_prev[None, :])
        ddu = np.diff(ev.dcommands, axis=0, prepend=np.zeros((1, 2, n))) if jac else None
        if self.LR is not None:
            if cfg.input_penalty is InputPenalty.U:
                sw = np.sqrt(ev.weights)[:, None]
                res.append(((ev.commands @ self.LR.T) * sw).reshape(-1))
                if jac:
                    rj.append((np.einsum("ab,jbn->jan", self.LR, ev.dcommands)
                               * sw[:, :, None]).reshape(-1, n))
            else:
                res.append((du @ self.LR.T).reshape(-1))
                if jac:
                    rj.append(np.einsum("ab,jbn->jan", self.LR, ddu).reshape(-1, n))
        if self.LT is not None:
            res.append(self.LT @ err[-1])
            if jac:
                rj.append(self.LT @ ev.duv[-1])
        r = np.concatenate(res)

        hv, hj = [], []
        if self._amplitude:
            a, b = _box_rows(ev.commands, ev.dcommands, cfg.u_min, cfg.u_max)
            hv += a
            hj += b
        if cfg.du_min is not None or cfg.du_max is not None:
            a, b = _box_rows(du, ddu, cfg.du_min, cfg.du_max)
            hv += a
            hj += b
        if ev.turn_end is not None and cfg.u_min is not None and cfg.u_max is not None:
            hv += [ev.turn_end - cfg.u_max[1], cfg.u_min[1] - ev.turn_end]
            if jac:
                hj += [ev.dturn_end, -ev.dturn_end]

        sv, sj = [], []
        proc = ev.uv_px + self.d  # predicted process image points (IMC)
        if cfg.image_bounds is not None:
            a, b = _box_rows(proc, ev.duv, cfg.image_bounds.lower, cfg.image_bounds.upper)
            sv += a
            sj += b
        for area in cfg.forbidden:
            g, grad = area.clearance(proc)
            sv.append(-g)
            if jac:
                sj.append(-np.einsum("ja,jan->jn", grad, ev.duv))
        if cfg.terminal_tol_px is not None:
            tol = np.full(2, cfg.terminal_tol_px)
            a, b = _box_rows(err[-1:], None if ev.duv is None else ev.duv[-1:], -tol, tol)
            sv += a
            sj += b
        g_hard = np.concatenate(hv) if hv else np.zeros(0)
        g_soft = np.concatenate(sv) if sv else np.zeros(0)
        if not jac:
            return Linearisation(float(r @ r), r, None, g_hard, None, g_soft, None, ev)
        G_hard = np.concatenate(hj) if hj else np.zeros((0, n))
        G_soft = np.concatenate(sj) if sj else np.zeros((0, n))
        return Linearisation(float(r @ r), r, np.concatenate(rj), g_hard, G_hard, g_soft, G_soft, ev)
