"""The controller's option dataclasses (``Horizon``, ``CostWeights``, ``Limits``,
``SolverOptions``, ``IMCOptions``, the model specs and ``VPCConfig`` itself) check the types
and ranges of their fields at construction."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.control import (
    CostWeights,
    FlatModel,
    Horizon,
    IMCOptions,
    Limits,
    NonlinearModel,
    SolverOptions,
    VPCConfig,
)
from flatvpc.control.options import MAX_NP, MIN_TE_S

WRONG_TYPES = [
    (Horizon, {"Np": True}, "Np must be an integer, got bool True"),
    (Horizon, {"Np": 10.0}, "Np must be an integer, got float 10.0"),
    (Horizon, {"Np": 3, "Nc": 2.0}, "Nc must be an integer, got float 2.0"),
    (Horizon, {"Te_s": "0.1"}, "Te_s must be a real number, got str '0.1'"),
    (Horizon, {"Te_s": True}, "Te_s must be a real number, got bool"),
    (SolverOptions, {"max_iter": 2.5}, "max_iter must be an integer, got float 2.5"),
    (SolverOptions, {"max_iter": False}, "max_iter must be an integer, got bool"),
    (SolverOptions, {"tol_step": "1e-6"}, "tol_step must be a real number, got str"),
    (SolverOptions, {"soft_penalty": None}, "soft_penalty must be a real number, got NoneType"),
    (SolverOptions, {"visibility_tol_px": "1"}, "visibility_tol_px must be a real number"),
    (SolverOptions, {"method": "sqp"},
     "method must be a member of SolverKind (e.g. SolverKind.SQP), got 'sqp'"),
    (SolverOptions, {"qp_solver": "daqp"},
     "qp_solver must be a member of QPSolverKind (e.g. QPSolverKind.DAQP), got 'daqp'"),
    (SolverOptions, {"globalization": "fixed_step"}, "globalization must be a member of Globalization"),
    (SolverOptions, {"hessian_approx": None}, "hessian_approx must be a member of HessianApprox"),
    (SolverOptions, {"second_order_correction": 1}, "second_order_correction must be a bool"),
    (CostWeights, {"penalty_on": "u"}, "penalty_on must be a member of InputPenalty"),
    (FlatModel, {"RV": "1"}, "RV must be a real number, got str"),
    (FlatModel, {"v_start_mps": True}, "v_start_mps must be a real number, got bool"),
    (FlatModel, {"flat_tail": "hold"},
     "flat_tail must be a member of FlatTail (e.g. FlatTail.HOLD), got 'hold'"),
    (NonlinearModel, {"input_transform": "tanh"}, "input_transform must be a member of InputTransform"),
    (Limits, {"terminal_tol_px": [1.0]}, "terminal_tol_px must be a real number, got list"),
    (IMCOptions, {"disturbance_rate_gain": "0.5"},
     "disturbance_rate_gain must be a real number, got str"),
    (VPCConfig, {"model": "flat"}, "model must be a prediction model spec"),
    (VPCConfig, {"model": FlatModel}, "model must be a prediction model spec"),  # the class
    (VPCConfig, {"horizon": 10}, "horizon must be a Horizon, got int 10"),
    (VPCConfig, {"cost": {"Q": None}}, "cost must be a CostWeights, got dict"),
    (VPCConfig, {"limits": None}, "limits must be a Limits, got NoneType"),
    (VPCConfig, {"solver": SolverOptions}, "solver must be a SolverOptions"),
    (VPCConfig, {"imc": 0.5}, "imc must be an IMCOptions, got float 0.5"),
]


@pytest.mark.parametrize(("cls", "kwargs", "needle"), WRONG_TYPES,
                         ids=[f"{c.__name__}-{next(iter(k))}-{i}"
                              for i, (c, k, _) in enumerate(WRONG_TYPES)])
def test_wrong_types_are_type_errors_naming_the_parameter(cls, kwargs, needle):
    with pytest.raises(TypeError) as exc:
        cls(**kwargs)
    assert needle in str(exc.value)


OUT_OF_RANGE = [
    (Horizon, {"Np": MAX_NP + 1}, "Np must be <= 200, got 201"),
    (Horizon, {"Np": 0}, "Np must be >= 1, got 0"),
    (Horizon, {"Te_s": 1e-4}, "Te_s must be >= 0.001, got 0.0001"),
    (Horizon, {"Te_s": float("inf")}, "Te_s must be finite"),
    (Horizon, {"Np": 3, "Nc": 4}, "Nc must satisfy 1 <= Nc <= Np=3, got 4"),
    (SolverOptions, {"soft_penalty": float("inf")}, "soft_penalty must be finite"),
    (SolverOptions, {"max_iter": 0}, "max_iter must be >= 1, got 0"),
    (SolverOptions, {"tol_step": 0.0}, "tol_step must be > 0.0"),
    (FlatModel, {"RV": 0.0}, "RV must be > 0.0"),
    (FlatModel, {"rest_tolerance_px": -1.0}, "rest_tolerance_px must be > 0.0"),
    (Limits, {"terminal_tol_px": 0.0}, "terminal_tol_px must be > 0.0"),
    (IMCOptions, {"disturbance_rate_gain": 0.0}, "disturbance_rate_gain must be > 0.0"),
    (IMCOptions, {"disturbance_rate_gain": 1.5}, "disturbance_rate_gain must be <= 1.0"),
]


@pytest.mark.parametrize(("cls", "kwargs", "needle"), OUT_OF_RANGE,
                         ids=[f"{c.__name__}-{next(iter(k))}-{i}"
                              for i, (c, k, _) in enumerate(OUT_OF_RANGE)])
def test_out_of_range_values_are_value_errors_naming_the_parameter(cls, kwargs, needle):
    with pytest.raises(ValueError) as exc:
        cls(**kwargs)
    assert needle in str(exc.value)


def test_limits_themselves_are_accepted():
    h = Horizon(Np=MAX_NP, Nc=MAX_NP, Te_s=MIN_TE_S)
    assert (h.Np, h.Nc, h.Te_s) == (200, 200, 0.001)
    cfg = VPCConfig(horizon=h)
    assert cfg.Te_s == 0.001 and cfg.horizon is h


@given(st.integers(1, MAX_NP), st.data())
def test_numpy_numbers_are_stored_as_python_numbers(Np, data):
    Nc = data.draw(st.integers(1, Np))
    te = data.draw(st.floats(MIN_TE_S, 10.0))
    max_iter = data.draw(st.integers(1, 1000))
    h = Horizon(Np=np.int64(Np), Nc=np.int32(Nc), Te_s=np.float64(te))
    solver = SolverOptions(max_iter=np.int16(max_iter), tol_step=np.float32(1e-3))
    cfg = VPCConfig(horizon=h, model=NonlinearModel(), solver=solver)
    assert (cfg.horizon.Np, cfg.horizon.Nc, cfg.Te_s, cfg.solver.max_iter) == (Np, Nc, te,
                                                                               max_iter)
    assert type(h.Np) is int and type(h.Nc) is int and type(h.Te_s) is float
    assert type(solver.max_iter) is int and type(solver.tol_step) is float
