"""Constraints of one step, each a small object giving rows ``g <= 0``.

*Hard* rows (the actuators) are never softened; *soft* rows (visibility) share one slack
with an exact penalty in the solver, so that a step whose visibility cannot hold still
returns the least-violating command (flagged ``INFEASIBLE``). ``constraints_for`` builds
the list a ``Limits`` asks for; a predictor may add its own rows (Flat-MPC: the turn rate
at each arc's end; the tanh transform of eq. 21: a box on the decision vector).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from flatvpc.control.forbidden import ForbiddenArea
from flatvpc.control.options import ImageBounds, Limits
from flatvpc.control.rows import Evaluation, Rows, StepData, box_rows, finite_box, increments
from flatvpc.models.checks import check_real
from flatvpc.types import FloatArray


class Constraint(Protocol):
    """Rows ``g(theta) <= 0``; ``soft`` ones are softened by the visibility slack."""

    soft: ClassVar[bool]

    def rows(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        """The rows (m,) at ``ev`` and, with ``jacobian``, their Jacobian (m, n)."""
        ...


@dataclass(frozen=True, slots=True, init=False)
class _CommandBox:
    """A box ``lo <= . <= hi`` on a pair per command (infinite or missing sides: free)."""

    soft: ClassVar[bool] = False
    lo: FloatArray
    hi: FloatArray

    def __init__(self, lo: FloatArray | None, hi: FloatArray | None) -> None:
        lo_, hi_ = finite_box(lo, hi)
        object.__setattr__(self, "lo", lo_)
        object.__setattr__(self, "hi", hi_)


class Amplitude(_CommandBox):
    """Eq. (7): ``u_min <= u_j <= u_max`` for every command of the horizon."""

    __slots__ = ()

    def rows(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        return box_rows(ev.commands, ev.dcommands if jacobian else None, self.lo, self.hi)


class Rate(_CommandBox):
    """Eq. (7): ``du_min <= u_j - u_{j-1} <= du_max`` (``u_{-1}`` the running command)."""

    __slots__ = ()

    def rows(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        du, ddu = increments(ev, data.u_prev, jacobian)
        return box_rows(du, ddu, self.lo, self.hi)


@dataclass(frozen=True, slots=True, init=False)
class TurnRateEnd:
    """The turn rate at the end of every period (``Evaluation.turn_end``) within
    ``[w_min, w_max]``: with the turn rate of the periods themselves, this bounds w
    throughout the arcs, not only at the sample instants. Rows only for models that give
    ``turn_end``."""

    soft: ClassVar[bool] = False
    w_min: float
    w_max: float

    def __init__(self, w_min_radps: float, w_max_radps: float) -> None:
        lo, hi = finite_box(np.array([w_min_radps, 0.0]), np.array([w_max_radps, 0.0]))
        object.__setattr__(self, "w_min", float(lo[0]))
        object.__setattr__(self, "w_max", float(hi[0]))

    def rows(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        if ev.turn_end is None:
            return Rows(np.zeros(0), np.zeros((0, ev.theta.size)) if jacobian else None)
        values = np.concatenate((ev.turn_end - self.w_max, self.w_min - ev.turn_end))
        if not jacobian or ev.dturn_end is None:
            return Rows(values, None)
        return Rows(values, np.concatenate((ev.dturn_end, -ev.dturn_end)))


@dataclass(frozen=True, slots=True, init=False)
class DecisionBox:
    """``|theta_i| <= limit`` on every entry of the decision vector."""

    soft: ClassVar[bool] = False
    limit: float

    def __init__(self, limit: float) -> None:
        object.__setattr__(self, "limit", check_real("limit", limit, 0.0, strict_min=True))

    def rows(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        t = ev.theta
        values = np.concatenate((t - self.limit, -self.limit - t))
        if not jacobian:
            return Rows(values, None)
        eye = np.eye(t.size)
        return Rows(values, np.concatenate((eye, -eye)))


@dataclass(frozen=True, slots=True, init=False)
class ImageBox:
    """Eq. (8): the predicted process points ``y_m(j) + d_j`` inside the image bounds."""

    soft: ClassVar[bool] = True
    lo: FloatArray
    hi: FloatArray

    def __init__(self, bounds: ImageBounds) -> None:
        object.__setattr__(self, "lo", bounds.lower)
        object.__setattr__(self, "hi", bounds.upper)

    def rows(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        return box_rows(data.process_px(ev), ev.duv if jacobian else None, self.lo, self.hi)


@dataclass(frozen=True, slots=True)
class Forbidden:
    """The predicted process points outside a forbidden area: ``-clearance <= 0``."""

    soft: ClassVar[bool] = True
    area: ForbiddenArea

    def rows(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        g, grad = self.area.clearance(data.process_px(ev))
        if not jacobian or ev.duv is None:
            return Rows(-g, None)
        return Rows(-g, -np.einsum("ja,jan->jn", grad, ev.duv))


@dataclass(frozen=True, slots=True, init=False)
class TerminalBox:
    """``|e_Np|_inf <= tol_px``: the last predicted error within a box."""

    soft: ClassVar[bool] = True
    tol: FloatArray

    def __init__(self, tol_px: float) -> None:
        tol = check_real("tol_px", tol_px, 0.0, strict_min=True)
        object.__setattr__(self, "tol", np.full(2, tol))

    def rows(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        err = ev.uv_px[-1:] - data.target_px[-1:]
        return box_rows(err, ev.duv[-1:] if jacobian and ev.duv is not None else None,
                        -self.tol, self.tol)


def constraints_for(limits: Limits, amplitude: bool = True) -> list[Constraint]:
    """The rows ``limits`` asks for; ``amplitude=False`` leaves out the amplitude rows (for
    a predictor whose commands cannot leave them, e.g. through eq. 21)."""
    rows: list[Constraint] = []
    if amplitude and (limits.u_min is not None or limits.u_max is not None):
        rows.append(Amplitude(limits.u_min, limits.u_max))
    if limits.du_min is not None or limits.du_max is not None:
        rows.append(Rate(limits.du_min, limits.du_max))
    if limits.image_bounds is not None:
        rows.append(ImageBox(limits.image_bounds))
    rows.extend(Forbidden(area) for area in limits.forbidden)
    if limits.terminal_tol_px is not None:
        rows.append(TerminalBox(limits.terminal_tol_px))
    return rows
