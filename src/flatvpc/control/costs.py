"""Cost terms of one step (eq. 6 and its remarks), each a small object giving residual rows.

The step's cost is ``F = sum over terms |r|^2``. ``costs_for`` builds the list a
``CostWeights`` asks for; a predictor may add its own terms (Flat-MPC: ``Smoothing``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flatvpc.control.options import CostWeights, InputPenalty
from flatvpc.control.rows import Evaluation, Rows, StepData, cholesky_upper, increments
from flatvpc.models.checks import check_real
from flatvpc.types import FloatArray, Weight2


class Cost(Protocol):
    """A cost term: residual rows ``r`` whose squared norm is added to the step's cost."""

    def residuals(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        """The rows (m,) at ``ev`` and, with ``jacobian``, their Jacobian (m, n)."""
        ...


def _factor(name: str, M: Weight2) -> FloatArray:
    if M.shape != (2, 2):
        raise ValueError(f"{name} must be a 2x2 weight, got shape {M.shape}")
    return cholesky_upper(M)


@dataclass(frozen=True, slots=True, init=False)
class Tracking:
    """Eq. (6): ``sum_{j=1}^{Np} e_j' Q e_j`` with ``e_j = y_m(j) - (r_j - d_j)``."""

    L: FloatArray | None  # None when Q = I: the residuals are the errors themselves

    def __init__(self, Q: Weight2) -> None:
        L = _factor("Q", Q)
        object.__setattr__(self, "L", None if np.array_equal(L, np.eye(2)) else L)

    def residuals(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        err = ev.uv_px - data.target_px
        if self.L is None:
            return Rows(err.reshape(-1), None if not jacobian or ev.duv is None
                        else ev.duv.reshape(-1, ev.duv.shape[-1]))
        r = (err @ self.L.T).reshape(-1)
        if not jacobian or ev.duv is None:
            return Rows(r, None)
        return Rows(r, (self.L @ ev.duv).reshape(-1, ev.duv.shape[-1]))


@dataclass(frozen=True, slots=True, init=False)
class Terminal:
    """Remark after eq. (6): ``e_Np' Q_terminal e_Np``, the last error weighed again."""

    L: FloatArray

    def __init__(self, Q_terminal: Weight2) -> None:
        object.__setattr__(self, "L", _factor("Q_terminal", Q_terminal))

    def residuals(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        r = self.L @ (ev.uv_px[-1] - data.target_px[-1])
        return Rows(r, self.L @ ev.duv[-1] if jacobian and ev.duv is not None else None)


@dataclass(frozen=True, slots=True, init=False)
class _CommandWeight:
    """A term weighing a pair per command with ``R = L'L``."""

    L: FloatArray

    def __init__(self, R: Weight2) -> None:
        object.__setattr__(self, "L", _factor("R", R))


class CommandPenalty(_CommandWeight):
    """Remark after eq. (6): ``sum_j n_j u_j' R u_j``, each held command weighed by the
    ``n_j`` periods it lasts."""

    __slots__ = ()

    def residuals(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        sw = np.sqrt(ev.weights)[:, None]
        r = ((ev.commands @ self.L.T) * sw).reshape(-1)
        if not jacobian or ev.dcommands is None:
            return Rows(r, None)
        n = ev.dcommands.shape[-1]
        return Rows(r, ((self.L @ ev.dcommands) * sw[:, :, None]).reshape(-1, n))


class RatePenalty(_CommandWeight):
    """Remark after eq. (6): ``sum_j du_j' R du_j``, ``du_j = u_j - u_{j-1}``."""

    __slots__ = ()

    def residuals(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        du, ddu = increments(ev, data.u_prev, jacobian)
        r = (du @ self.L.T).reshape(-1)
        if ddu is None:
            return Rows(r, None)
        return Rows(r, (self.L @ ddu).reshape(-1, ddu.shape[-1]))


@dataclass(frozen=True, slots=True, init=False)
class Smoothing:
    """``RV sum_{j=1}^{Nc-1} |theta_j - theta_{j-1}|^2`` over the free moves (pairs of
    entries of the decision vector): for Flat-MPC, the change of the image acceleration V
    between free moves. It keeps the flat cost exactly quadratic and its Hessian regular
    along the directions that move the image little (see ``FlatModel.RV``)."""

    sqrt_RV: float

    def __init__(self, RV: float) -> None:
        object.__setattr__(self, "sqrt_RV", float(np.sqrt(check_real("RV", RV, 0.0, strict_min=True))))

    def residuals(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        n = ev.theta.size
        V = ev.theta.reshape(-1, 2)
        r = self.sqrt_RV * (V[1:] - V[:-1]).reshape(-1)
        if not jacobian:
            return Rows(r, None)
        D = np.zeros((n - 2, n))
        idx = np.arange(n - 2)
        D[idx, idx], D[idx, idx + 2] = -self.sqrt_RV, self.sqrt_RV
        return Rows(r, D)


def costs_for(weights: CostWeights) -> list[Cost]:
    """The terms ``weights`` asks for: tracking, then the input penalty, then the terminal."""
    terms: list[Cost] = [Tracking(weights.Q_matrix)]
    if weights.R is not None:
        terms.append(CommandPenalty(weights.R) if weights.penalty_on is InputPenalty.U
                     else RatePenalty(weights.R))
    if weights.Q_terminal is not None:
        terms.append(Terminal(weights.Q_terminal))
    return terms
