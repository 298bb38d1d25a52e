"""What costs and constraints are made of: rows of values with their Jacobians.

A cost gives residual rows ``r`` (its value is ``|r|^2``); a constraint gives rows
``g <= 0``. Both read the prediction of one iterate (an ``Evaluation``) and the data that
is fixed over one step (``StepData``), and give their Jacobians with respect to the
decision vector when asked.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from flatvpc.types import Command, FloatArray, Jacobian, PxN2, Theta


class Evaluation(NamedTuple):
    """What a decision vector ``theta`` predicts (n = theta.size, Nu commands).

    The per-iterate containers (``Evaluation``, ``Rows``, ``StepData``, the solver's
    ``Linearisation``) are immutable named tuples: built several times per iteration, they
    cost a third of a frozen dataclass.

    ``turn_end``: for models whose turn rate varies within a period (Flat-MPC's arcs end
    with the heading of the flat velocity), the turn rate at the end of each period.
    """

    theta: Theta  # (n,)
    uv_px: PxN2  # (Np, 2) model image points at samples k+1..k+Np
    duv: Jacobian | None  # (Np, 2, n); None when only values were asked for
    commands: Command  # (Nu, 2) (v, w) per held command
    dcommands: Jacobian | None  # (Nu, 2, n)
    weights: FloatArray  # (Nu,) how many periods of the horizon each command lasts
    turn_end: FloatArray | None = None  # (Np,)
    dturn_end: Jacobian | None = None  # (Np, n)


class StepData(NamedTuple):
    """What one step's problem holds fixed: the model's target ``r_j - d_j`` at samples
    k+1..k+Np, the disturbance over the horizon (IMC), and the command running now."""

    target_px: PxN2  # (Np, 2)
    disturbance_px: PxN2  # (Np, 2) or (2,)
    u_prev: Command  # (2,)

    def process_px(self, ev: Evaluation) -> PxN2:
        """The predicted process image points ``y_m(j) + d_j`` (IMC, Fig. 4)."""
        return ev.uv_px + self.disturbance_px


class Rows(NamedTuple):
    """Rows of values (m,) and, when asked for, their Jacobian (m, n)."""

    values: FloatArray
    jacobian: Jacobian | None


#: Stands for an infinite bound (DAQP and the merit want finite numbers).
BIG = 1e30


def finite_box(lo: FloatArray | None, hi: FloatArray | None) -> tuple[FloatArray, FloatArray]:
    """(lower, upper) with infinite or missing sides replaced by -/+ BIG."""
    lo_ = np.full(2, -BIG) if lo is None else np.clip(lo, -BIG, BIG)
    hi_ = np.full(2, BIG) if hi is None else np.clip(hi, -BIG, BIG)
    return lo_, hi_


def box_rows(x: FloatArray, dx: Jacobian | None, lo: FloatArray, hi: FloatArray) -> Rows:
    """``x - hi <= 0`` then ``lo - x <= 0`` for x (N, 2) and its Jacobian dx (N, 2, n)."""
    values = np.concatenate(((x - hi).reshape(-1), (lo - x).reshape(-1)))
    if dx is None:
        return Rows(values, None)
    flat = dx.reshape(-1, dx.shape[-1])
    return Rows(values, np.concatenate((flat, -flat)))


def increments(ev: Evaluation, u_prev: Command,
               jacobian: bool) -> tuple[Command, Jacobian | None]:
    """``du_j = u_j - u_{j-1}`` (``u_{-1}`` the command running now) and its Jacobian."""
    du = ev.commands.copy()
    du[0] -= u_prev
    du[1:] -= ev.commands[:-1]
    if not jacobian or ev.dcommands is None:
        return du, None
    ddu = ev.dcommands.copy()
    ddu[1:] -= ev.dcommands[:-1]
    return du, ddu


def cholesky_upper(M: FloatArray) -> FloatArray:
    """``L`` with ``M = L'L`` (residuals ``L e`` weigh ``e'Me``)."""
    return np.asarray(np.linalg.cholesky(M).T, dtype=np.float64)
