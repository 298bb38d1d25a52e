"""The whole configuration of the visual predictive controller, by concern: the horizon,
the prediction model (with its own options), the cost, the constraints, the solver and the
IMC loop. Each part is a frozen, checked dataclass (``options.py``, ``predictors/``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from flatvpc.control.options import (
    MAX_NP,
    CostWeights,
    Horizon,
    IMCOptions,
    Limits,
    SolverOptions,
)
from flatvpc.control.predictors import FlatModel, ModelSpec
from flatvpc.models.checks import check_instance


@dataclass(frozen=True, eq=False)
class VPCConfig:
    """Everything that defines the controller's optimisation problem (eq. 6-8, 21).

    ``model``: any registered model spec (``FlatModel()``: Flat-MPC, the default;
    ``NonlinearModel()``: NL-MPC).
    """

    horizon: Horizon = field(default_factory=Horizon)
    model: ModelSpec = field(default_factory=FlatModel)
    cost: CostWeights = field(default_factory=CostWeights)
    limits: Limits = field(default_factory=Limits)
    solver: SolverOptions = field(default_factory=SolverOptions)
    imc: IMCOptions = field(default_factory=IMCOptions)

    def __post_init__(self) -> None:
        for name, cls in (("horizon", Horizon), ("cost", CostWeights), ("limits", Limits),
                          ("solver", SolverOptions), ("imc", IMCOptions)):
            check_instance(name, getattr(self, name), cls)
        if not callable(getattr(self.model, "build", None)) or not isinstance(
                getattr(type(self.model), "name", None), str):
            raise TypeError(f"model must be a prediction model spec (e.g. FlatModel()), "
                            f"got {self.model!r}")

    @property
    def Te_s(self) -> float:
        return self.horizon.Te_s


def horizon_at(horizon: Horizon, Te_s: float, Tp_s: float | None = None) -> Horizon:
    """``horizon`` at the period ``Te_s`` (``realtime --te``): a horizon given in seconds
    (``Tp_s``, a scenario's ``[controller] Tp_s``) keeps its duration, Np = round(Tp_s /
    Te_s); one given in samples keeps its Np. ``ValueError`` when that is more samples than
    ``MAX_NP``."""
    Np = horizon.Np if Tp_s is None else max(1, round(Tp_s / Te_s))
    if Np > MAX_NP:
        raise ValueError(f"the horizon Tp_s = {Tp_s:g} s is {Np} samples of {Te_s:g} s, more "
                         f"than {MAX_NP}")
    return Horizon(Np, min(horizon.Nc, Np), Te_s)


def horizon_warning(Tp_s: float, w_max_radps: float) -> str | None:
    """A one-line warning when the prediction horizon ``Tp_s`` (Np Te) is shorter than the
    time the robot needs to turn around at its largest turn rate (pi / w_max): over such a
    horizon, driving backwards towards a target behind the robot always predicts a smaller
    error than turning, so the controller reverses and stays reversed (measured: exp1 at
    Te = 0.02 s with Np = 10 drives backwards; with Tp = 0.5 s or more it drives forwards).
    None when the horizon is long enough."""
    turn_s = math.pi / w_max_radps
    if Tp_s >= turn_s:
        return None
    return (f"the prediction horizon Np Te = {Tp_s:.3g} s is shorter than the {turn_s:.3g} s "
            f"the robot needs to turn around at w_max = {w_max_radps:g} rad/s: it may drive "
            f"backwards; set a longer horizon (Tp_s = {math.ceil(turn_s * 10) / 10:g})")
