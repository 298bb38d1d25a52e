"""What the closed loop drives: a ``Controller``, and the one place that builds it.

Every controller — the visual predictive controller (NL-MPC, Flat-MPC or any registered
prediction model) and the baselines without optimisation (``control.baselines``: classical
IBVS and the flatness-based linearising feedback) — is selected by the model spec in
``VPCConfig.model``, i.e. by ``controller.model = "<registered name>"`` in a scenario:

* a spec with a ``build_controller(config, camera, x0_m_rad, u_prev)`` method builds its own
  controller (the baselines);
* any other spec is a prediction model: the controller is a ``VisualPredictiveController``
  around the predictor its ``build`` gives.

``make_controller`` is that rule; the simulation (``sim.runner.simulate``) builds its
controller through it. Importing this module registers the baselines' names.
"""

from __future__ import annotations

import logging
from typing import ClassVar, Protocol, runtime_checkable

from numpy.typing import ArrayLike

import flatvpc.control.baselines  # noqa: F401  (registers "ibvs" and "flat_feedback")
from flatvpc.control.config import VPCConfig, horizon_warning
from flatvpc.control.vpc import FailurePolicy, StepResult, VisualPredictiveController
from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_instance
from flatvpc.types import Command, Posture

_LOG = logging.getLogger("flatvpc.control")


class Controller(Protocol):
    """One sample of the closed loop, whatever the control law (``VisualPredictiveController``
    is one; so are the baselines).

    ``step`` gets the measured image point y_p(k) (None or NaN when not detected), the
    reference image_d(k+1..k+Np) (at least ``config.horizon.Np`` rows), optionally the command
    the robot really executed over the last period and the delay-compensation lead, and
    returns the command for [k, k+1) with its diagnostics. ``reset`` re-seeds the internal
    model at a posture, with the command running now.
    """

    config: VPCConfig
    camera: Camera

    @property
    def model_state(self) -> Posture:
        """The internal model's posture (3,)."""
        ...

    @property
    def last_command(self) -> Command:
        """The last command returned (or given to ``reset``) (2,)."""
        ...

    def reset(self, x0_m_rad: ArrayLike, u_prev: ArrayLike = (0.0, 0.0)) -> None: ...

    def step(self, y_measured_px: ArrayLike | None, reference_px: ArrayLike,
             u_applied_prev: ArrayLike | None = None, lead_s: float = 0.0,
             on_failure: FailurePolicy = FailurePolicy.APPLY_BEST) -> StepResult: ...


@runtime_checkable
class ControllerSpec(Protocol):
    """A model spec that builds its own controller instead of a predictor (a baseline)."""

    name: ClassVar[str]

    def build_controller(self, config: VPCConfig, camera: Camera, x0_m_rad: ArrayLike,
                         u_prev: ArrayLike) -> Controller: ...


def make_controller(config: VPCConfig, camera: Camera, x0_m_rad: ArrayLike,
                    u_prev: ArrayLike = (0.0, 0.0)) -> Controller:
    """The controller that ``config.model`` selects (see the module docstring), with its
    internal model at the posture ``x0_m_rad`` and ``u_prev`` the command running now."""
    check_instance("config", config, VPCConfig)
    _warn_if_short(config)
    inner: Controller
    if isinstance(config.model, ControllerSpec):
        inner = config.model.build_controller(config, camera, x0_m_rad, u_prev)
    else:
        inner = VisualPredictiveController(config, camera, x0_m_rad, u_prev)
    from flatvpc.control.estimators import EstimatingController, build_estimator

    estimator = build_estimator(config.imc, camera, inner.model_state)
    return inner if estimator is None else EstimatingController(inner, estimator)


def _warn_if_short(config: VPCConfig) -> None:
    """The one-line warning of a horizon the robot cannot turn around in
    (``config.horizon_warning``), for the horizon the controller really runs."""
    u_max = config.limits.u_max
    if u_max is None:
        return
    too_short = horizon_warning(config.horizon.Np * config.Te_s, float(u_max[1]))
    if too_short is not None:
        _LOG.warning("controller: %s", too_short)


__all__ = ["Controller", "ControllerSpec", "make_controller"]


#: The kinds of control step a run's solve times are of (``step_kind``).
STEP_COMPILED = "compiled"
STEP_PYTHON = "pure Python"


def step_kind(controller: Controller) -> str:
    """Which step a controller runs: ``"compiled"`` when it holds the compiled step, else
    ``"pure Python"`` (the reference step, the fallback while numba compiles, a baseline).
    Solve times differ 8-28x between the two, so every report of them says which."""
    return STEP_COMPILED if getattr(controller, "compiled", None) is not None else STEP_PYTHON
