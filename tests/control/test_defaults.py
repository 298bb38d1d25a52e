"""One source of defaults: a scenario whose ``[controller]`` table sets nothing runs exactly
the controller the Python API builds by default (``VPCConfig()``'s parts, field by field),
and a model option given to the other model is a one-line error naming the key."""

from __future__ import annotations

import dataclasses
from enum import Enum

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatvpc.control import (
    CostWeights,
    FlatModel,
    FlatTail,
    Horizon,
    ImageBounds,
    IMCOptions,
    InputPenalty,
    InputTransform,
    Limits,
    NonlinearModel,
    SolverOptions,
    VPCConfig,
    build_model,
    model_names,
)
from flatvpc.sim import scenario as S

BASE = """\
name = "minimal"
duration_s = 1.0

[reference]
kind = "circle"
center_px = [320.0, 300.0]
radius_px = 40.0
speed_pxps = 30.0

[controller]
"""


def load(controller: str = "", source: str = "minimal.toml") -> S.Scenario:
    """The minimal scenario with ``controller`` (TOML lines) in its ``[controller]`` table."""
    return S.parse(BASE + controller, source)


def error(controller: str) -> str:
    with pytest.raises(S.ScenarioError) as exc:
        load(controller, "bad.toml")
    msg = str(exc.value)
    assert msg.startswith("bad.toml: controller") and "\n" not in msg, msg
    return msg


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return a is not None and b is not None and np.array_equal(a, b)
    if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(map(_same, a, b))
    return type(a) is type(b) and a == b


def assert_fields_equal(got: object, expected: object, skip: tuple[str, ...] = ()) -> None:
    """Every field of the dataclass ``expected`` (but ``skip``) is the same in ``got``: the
    same type and value (enums by identity, arrays with ``np.array_equal``)."""
    assert type(got) is type(expected), (type(got), type(expected))
    names = [f.name for f in dataclasses.fields(expected) if f.name not in skip]
    assert names, expected
    bad = [(n, getattr(got, n), getattr(expected, n)) for n in names
           if not _same(getattr(got, n), getattr(expected, n))]
    assert not bad, bad


# --------------------------------------------------------------------------- the defaults
def test_an_empty_controller_table_gives_the_python_defaults_field_by_field():
    config, default = load().config, VPCConfig()
    assert_fields_equal(config.horizon, Horizon())
    assert_fields_equal(config.horizon, default.horizon)
    assert_fields_equal(config.model, FlatModel())
    assert_fields_equal(config.model, default.model)
    assert config.model.name == default.model.name == "flat"
    assert_fields_equal(config.cost, CostWeights())
    assert_fields_equal(config.solver, SolverOptions())
    assert_fields_equal(config.solver, default.solver)
    assert_fields_equal(config.imc, IMCOptions())
    # the limits: the Python API's bounds; the scenario adds the image as its visibility box
    assert_fields_equal(config.limits, Limits(), skip=("image_bounds",))
    assert_fields_equal(config.limits, default.limits, skip=("image_bounds",))
    assert Limits().image_bounds is None
    assert_fields_equal(config.limits.image_bounds, ImageBounds.image(640, 480))


def test_the_input_penalty_default_is_the_same_in_both():
    assert CostWeights().penalty_on is InputPenalty.DELTA_U
    assert VPCConfig().cost.penalty_on is InputPenalty.DELTA_U
    sc = load()
    assert sc.spec.controller.penalty_on == InputPenalty.DELTA_U.value
    assert sc.config.cost.penalty_on is InputPenalty.DELTA_U


def test_the_schema_defaults_are_the_dataclass_defaults():
    """Every scenario key named like a field of an option dataclass defaults to that field's
    default (by value for enums); the model options default to None: their model's own.
    ``image_bounds`` is the one key of another meaning: in a scenario, a switch for the
    image as the visibility box (on by default)."""
    spec = S.ControllerSpec()
    parts = (Horizon, CostWeights, Limits, SolverOptions, IMCOptions)
    checked = []
    for cls in parts:
        for f in dataclasses.fields(cls):
            if f.name not in S.ControllerSpec.model_fields or f.name == "image_bounds":
                continue
            expected = getattr(cls(), f.name)
            expected = expected.value if isinstance(expected, Enum) else expected
            assert getattr(spec, f.name) == expected, (cls.__name__, f.name)
            checked.append(f.name)
    assert {"Np", "Nc", "Te_s", "penalty_on", "qp_solver", "max_iter",
            "disturbance_rate_gain"} <= set(checked)
    assert spec.model == VPCConfig().model.name
    for key in S.MODEL_OPTIONS:
        assert getattr(spec, key) is None
    assert spec.model_settings() == {} and spec.image_bounds is True
    u_max = Limits().u_max
    assert (spec.v_max_mps, spec.w_max_radps) == (u_max[0], u_max[1])


@pytest.mark.parametrize("name", model_names())
def test_each_model_by_name_gets_its_own_defaults(name):
    config = load(f'model = "{name}"\n').config
    # every registered model (the baselines included) with its spec's own defaults
    assert_fields_equal(config.model, build_model(name))
    assert type(config.model) is type(build_model(name))
    shipped = {"flat": FlatModel(), "nonlinear": NonlinearModel()}
    if name in shipped:
        assert_fields_equal(config.model, shipped[name])
    assert_fields_equal(config.solver, SolverOptions())
    assert_fields_equal(config.horizon, Horizon())


#: (scenario key, TOML value, the Python API's value): each set to the Python default
SAME_AS_DEFAULT = {
    "Np": ("10", Horizon().Np), "Nc": ("1", Horizon().Nc), "Te_s": ("0.1", Horizon().Te_s),
    "penalty_on": ('"delta_u"', None), "qp_solver": ('"daqp"', None),
    "globalization": (f'"{SolverOptions().globalization.value}"', None),
    "hessian_approx": (f'"{SolverOptions().hessian_approx.value}"', None),
    "max_iter": (str(SolverOptions().max_iter), None),
    "v_max_mps": (repr(float(Limits().u_max[0])), None),
    "w_max_radps": (repr(float(Limits().u_max[1])), None),
    "flat_tail": (f'"{FlatModel().flat_tail.value}"', None),
    "RV": (repr(FlatModel().RV), None),
}


@settings(max_examples=30)
@given(st.sets(st.sampled_from(sorted(SAME_AS_DEFAULT)), min_size=1))
def test_writing_a_default_out_changes_nothing(keys):
    text = "".join(f"{k} = {SAME_AS_DEFAULT[k][0]}\n" for k in sorted(keys))
    got, minimal = load(text).config, load().config
    for part in ("horizon", "model", "cost", "limits", "solver", "imc"):
        assert_fields_equal(getattr(got, part), getattr(minimal, part))


# --------------------------------------------------------------------------- other model's keys
@pytest.mark.parametrize(("controller", "key"), [
    ('model = "nonlinear"\nflat_tail = "hold"\n', "flat_tail"),
    ('model = "nonlinear"\nRV = 0.1\n', "RV"),
    ('model = "flat"\ninput_transform = "tanh"\n', "input_transform"),
    ('input_transform = "none"\n', "input_transform"),  # even its default value
    ('model = "nonlinear"\n[controller.predictor_options]\nv_start_mps = 0.02\n', "v_start_mps"),
    ('[controller.predictor_options]\nno_such_option = 1\n', "no_such_option"),
])
def test_an_option_of_another_model_is_a_one_line_error_naming_the_key(controller, key):
    msg = error(controller)
    assert f"{key} does not apply to the" in msg, msg


def test_an_option_of_the_model_itself_is_forwarded():
    flat = load('flat_tail = "hold"\nRV = 0.5\n[controller.predictor_options]\n'
                'v_start_mps = 0.02\n').config.model
    assert_fields_equal(flat, FlatModel(flat_tail=FlatTail.HOLD, RV=0.5, v_start_mps=0.02))
    nl = load('model = "nonlinear"\ninput_transform = "tanh"\n').config.model
    assert_fields_equal(nl, NonlinearModel(InputTransform.TANH))


def test_with_model_leaves_out_the_options_the_other_model_does_not_have():
    sc = load('flat_tail = "hold"\nRV = 0.5\n')
    assert_fields_equal(sc.with_model("nonlinear").config.model, NonlinearModel())
    assert_fields_equal(sc.with_model("flat").config.model, sc.config.model)


def test_a_wrong_type_in_predictor_options_is_a_one_line_error_naming_the_key():
    msg = error('[controller.predictor_options]\nRV = "large"\n')
    assert "RV" in msg, msg


def test_a_wrong_enum_value_in_predictor_options_names_the_key():
    msg = error('[controller.predictor_options]\nflat_tail = "spiral"\n')
    assert "flat_tail" in msg, msg
