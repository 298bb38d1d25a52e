"""VPCConfig checks the types and ranges of its scalar parameters at construction."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.control.config import MAX_NP, MIN_TE_S, PredictionModel, VPCConfig

WRONG_TYPES = [
    ({"Np": True}, "Np must be an integer, got bool True"),
    ({"Np": 10.0}, "Np must be an integer, got float 10.0"),
    ({"Np": 3, "Nc": 2.0}, "Nc must be an integer, got float 2.0"),
    ({"max_iter": 2.5}, "max_iter must be an integer, got float 2.5"),
    ({"max_iter": False}, "max_iter must be an integer, got bool"),
    ({"Te_s": "0.1"}, "Te_s must be a real number, got str '0.1'"),
    ({"Te_s": True}, "Te_s must be a real number, got bool"),
    ({"tol_step": "1e-6"}, "tol_step must be a real number, got str"),
    ({"soft_penalty": None}, "soft_penalty must be a real number, got NoneType"),
    ({"RV": "1"}, "RV must be a real number, got str"),
    ({"terminal_tol_px": [1.0]}, "terminal_tol_px must be a real number, got list"),
    ({"disturbance_rate_gain": "0.5"}, "disturbance_rate_gain must be a real number, got str"),
    ({"model": "flat"}, "model must be a PredictionModel, got 'flat'"),
]


@pytest.mark.parametrize(("kwargs", "needle"), WRONG_TYPES, ids=[n.split()[0] + str(i)
                                                                  for i, (_, n) in enumerate(WRONG_TYPES)])
def test_wrong_types_are_type_errors_naming_the_parameter(kwargs, needle):
    with pytest.raises(TypeError) as exc:
        VPCConfig(**kwargs)
    assert needle in str(exc.value)


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"Np": MAX_NP + 1}, "Np must be <= 200, got 201"),
    ({"Np": 0}, "Np must be >= 1, got 0"),
    ({"Te_s": 1e-4}, "Te_s must be >= 0.001, got 0.0001"),
    ({"Te_s": float("inf")}, "Te_s must be finite"),
    ({"Np": 3, "Nc": 4}, "Nc must satisfy 1 <= Nc <= Np=3, got 4"),
    ({"soft_penalty": float("inf")}, "soft_penalty must be finite"),
    ({"disturbance_rate_gain": 0.0}, "disturbance_rate_gain must be > 0.0"),
    ({"disturbance_rate_gain": 1.5}, "disturbance_rate_gain must be <= 1.0"),
])
def test_out_of_range_values_are_value_errors_naming_the_parameter(kwargs, needle):
    with pytest.raises(ValueError) as exc:
        VPCConfig(**kwargs)
    assert needle in str(exc.value)


def test_limits_themselves_are_accepted():
    cfg = VPCConfig(Np=MAX_NP, Nc=MAX_NP, Te_s=MIN_TE_S)
    assert (cfg.Np, cfg.Nc, cfg.Te_s) == (200, 200, 0.001)


@given(st.integers(1, MAX_NP), st.data())
def test_numpy_numbers_are_stored_as_python_numbers(Np, data):
    Nc = data.draw(st.integers(1, Np))
    te = data.draw(st.floats(MIN_TE_S, 10.0))
    cfg = VPCConfig(Np=np.int64(Np), Nc=np.int32(Nc), Te_s=np.float64(te),
                    max_iter=np.int16(7), model=PredictionModel.NONLINEAR)
    assert (cfg.Np, cfg.Nc, cfg.Te_s, cfg.max_iter) == (Np, Nc, te, 7)
    assert type(cfg.Np) is int and type(cfg.Nc) is int and type(cfg.Te_s) is float
