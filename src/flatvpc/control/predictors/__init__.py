"""Prediction models behind one interface (``base.Predictor``), and their registry.

A new model is one module with a model spec (a frozen dataclass with a ``name`` and a
``build``) and its predictor, plus ``register_model(Spec)``; scenarios and the CLI then
know it by its name.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import MISSING, fields
from enum import Enum

from flatvpc.control.predictors.base import (
    ModelSpec,
    MovesPrediction,
    Prediction,
    Predictor,
    StepState,
    UnicycleInternalModel,
    blocking_matrix,
    shifted,
)
from flatvpc.control.predictors.flat import FlatModel, FlatPredictor, FlatTail
from flatvpc.control.predictors.nonlinear import (
    InputTransform,
    NonlinearModel,
    NonlinearPredictor,
)

_MODELS: dict[str, type[ModelSpec]] = {}


def register_model(spec: type[ModelSpec]) -> type[ModelSpec]:
    """Make the model spec ``spec`` known by its ``name`` (usable as a class decorator)."""
    if spec.name in _MODELS and _MODELS[spec.name] is not spec:
        raise ValueError(f"a prediction model named {spec.name!r} is already registered")
    _MODELS[spec.name] = spec
    return spec


def unregister_model(name: str) -> None:
    """Forget the model called ``name`` (e.g. a test's own, when the test ends)."""
    if name in (NonlinearModel.name, FlatModel.name):
        raise ValueError(f"the shipped model {name!r} cannot be unregistered")
    _MODELS.pop(name, None)


register_model(NonlinearModel)
register_model(FlatModel)


def model_names() -> tuple[str, ...]:
    """The registered models' names, in registration order."""
    return tuple(_MODELS)


def model_options(name: str) -> tuple[str, ...]:
    """The options (field names) of the model called ``name``."""
    return tuple(f.name for f in fields(_spec(name)))  # type: ignore[arg-type]


def _spec(name: str) -> type[ModelSpec]:
    if name not in _MODELS:
        raise ValueError(f"unknown prediction model {name!r} (known: {', '.join(_MODELS)})")
    return _MODELS[name]


def build_model(name: str, options: Mapping[str, object] | None = None,
                strict: bool = True) -> ModelSpec:
    """The model spec called ``name`` with ``options`` (values of enum options may be given
    by their value, e.g. ``"tanh"``). With ``strict``, an option the model does not have is
    an error naming it; otherwise it is left out (a comparison run of another model)."""
    spec = _spec(name)
    kinds = {f.name: f for f in fields(spec)}  # type: ignore[arg-type]
    kwargs: dict[str, object] = {}
    for key, value in (options or {}).items():
        if key not in kinds:
            if strict:
                raise ValueError(f"{key} does not apply to the {name} prediction model "
                                 f"(its options: {', '.join(kinds) or 'none'})")
            continue
        kwargs[key] = _option_value(key, kinds[key].default, value)
    missing = [f.name for f in kinds.values()
               if f.name not in kwargs and f.default is MISSING and f.default_factory is MISSING]
    if missing:
        raise ValueError(f"the {name} prediction model needs {', '.join(missing)}")
    try:
        return spec(**kwargs)
    except TypeError as exc:  # a wrong type: the spec's own check names the option
        raise ValueError(str(exc)) from None


def _option_value(key: str, default: object, value: object) -> object:
    """``value`` for the option ``key``; an enum option may be given by its value."""
    if not isinstance(default, Enum):
        return value
    try:
        return type(default)(value)
    except ValueError:
        known = ", ".join(repr(m.value) for m in type(default))
        raise ValueError(f"{key} must be one of {known}, got {value!r}") from None


__all__ = [
    "FlatModel",
    "FlatPredictor",
    "FlatTail",
    "InputTransform",
    "ModelSpec",
    "MovesPrediction",
    "NonlinearModel",
    "NonlinearPredictor",
    "Prediction",
    "Predictor",
    "StepState",
    "UnicycleInternalModel",
    "blocking_matrix",
    "build_model",
    "model_names",
    "model_options",
    "register_model",
    "shifted",
    "unregister_model",
]
