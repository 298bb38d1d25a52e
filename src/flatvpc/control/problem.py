"""The optimisation problem of one control step, assembled from lists of costs and
constraints: ``F(theta) = sum |r|^2`` over the cost terms, hard rows ``g_hard <= 0`` (the
actuators, never softened) and soft rows ``g_soft <= 0`` (visibility, softened by one slack
with an exact penalty in the solver)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from flatvpc.control.config import VPCConfig
from flatvpc.control.constraints import Constraint, constraints_for
from flatvpc.control.costs import Cost, costs_for
from flatvpc.control.predictors.base import Prediction, Predictor
from flatvpc.control.rows import Evaluation, Rows, StepData
from flatvpc.types import FloatArray, Jacobian, Theta


class Linearisation(NamedTuple):
    """Everything the solver needs at one iterate; the Jacobians are None for a
    values-only evaluation. The largest violations are computed once, with the rows."""

    cost: float
    r: FloatArray  # (m,)
    Jr: Jacobian | None  # (m, n)
    g_hard: FloatArray  # (ph,)
    G_hard: Jacobian | None  # (ph, n)
    g_soft: FloatArray  # (ps,)
    G_soft: Jacobian | None  # (ps, n)
    evaluation: Evaluation
    hard_violation: float  # max(0, max g_hard)
    soft_violation: float  # max(0, max g_soft)


def _stack(rows: list[Rows], n: int, jacobian: bool) -> tuple[FloatArray, Jacobian | None]:
    """The terms' rows one under the other (one term: its own arrays, no copy)."""
    if len(rows) == 1:
        values, jac = rows[0]
    else:
        values = np.concatenate([r.values for r in rows]) if rows else np.zeros(0)
        jac = None
        if jacobian:
            jacs = [r.jacobian if r.jacobian is not None else np.zeros((r.values.size, n))
                    for r in rows]
            jac = np.concatenate(jacs) if jacs else np.zeros((0, n))
    if jacobian and jac is None:
        jac = np.zeros((values.size, n))
    return values, (jac if jacobian else None)


def terms_for(config: VPCConfig, predictor: Predictor
              ) -> tuple[tuple[Cost, ...], tuple[Constraint, ...]]:
    """The cost terms and constraints of ``config`` for ``predictor``: those the options ask
    for, then the predictor's own (the amplitude rows are left out when its commands cannot
    leave them)."""
    costs = (*costs_for(config.cost), *predictor.costs())
    rows = (*constraints_for(config.limits, amplitude=not predictor.bounds_amplitude),
            *predictor.constraints(config.limits))
    return costs, rows


class StepProblem:
    """The problem of one sample: a prediction, the terms, and the data they hold fixed."""

    def __init__(self, prediction: Prediction, costs: Sequence[Cost],
                 constraints: Sequence[Constraint], data: StepData) -> None:
        self.prediction = prediction
        self.costs = tuple(costs)
        self.hard = tuple(c for c in constraints if not c.soft)
        self.soft = tuple(c for c in constraints if c.soft)
        self.data = data

    def linearise(self, theta: Theta, jacobian: bool = True) -> Linearisation:
        """Residuals and constraints at ``theta``; their Jacobians only with ``jacobian``."""
        ev = self.prediction.evaluate(theta, jacobian)
        n, data = theta.size, self.data
        r, Jr = _stack([c.residuals(ev, data, jacobian) for c in self.costs], n, jacobian)
        g_hard, G_hard = _stack([c.rows(ev, data, jacobian) for c in self.hard], n, jacobian)
        g_soft, G_soft = _stack([c.rows(ev, data, jacobian) for c in self.soft], n, jacobian)
        return Linearisation(float(r @ r), r, Jr, g_hard, G_hard, g_soft, G_soft, ev,
                             max(0.0, float(g_hard.max(initial=0.0))),
                             max(0.0, float(g_soft.max(initial=0.0))))
