"""Control layer: prediction models behind one interface, costs and constraints as
objects, a QP-solver adapter, the SQP solver, and the VPC/IMC controller."""

# the baselines ("ibvs", "flat_feedback") register themselves in the model registry
from flatvpc.control import baselines as _baselines  # noqa: F401  (import order)
from flatvpc.control.config import VPCConfig
from flatvpc.control.constraints import Constraint, constraints_for
from flatvpc.control.controllers import Controller, make_controller
from flatvpc.control.costs import Cost, costs_for
from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse, ForbiddenArea
from flatvpc.control.options import (
    CostWeights,
    Globalization,
    HessianApprox,
    Horizon,
    ImageBounds,
    IMCOptions,
    InputPenalty,
    Limits,
    SolverKind,
    SolverOptions,
)
from flatvpc.control.predictors import (
    FlatModel,
    FlatTail,
    InputTransform,
    ModelSpec,
    NonlinearModel,
    Prediction,
    Predictor,
    StepState,
    build_model,
    model_names,
    register_model,
    unregister_model,
)
from flatvpc.control.qp import QPSolverKind
from flatvpc.control.rows import Evaluation, Rows, StepData
from flatvpc.control.solver import SolveStatus
from flatvpc.control.vpc import (
    FailurePolicy,
    ModelLeftImageError,
    SolveFailedError,
    StepResult,
    StepStatus,
    VisualPredictiveController,
)

__all__ = [
    "Circle", "Constraint", "Controller", "ConvexPolygon", "Cost", "CostWeights", "Ellipse", "Evaluation",
    "FailurePolicy", "FlatModel", "FlatTail", "ForbiddenArea", "Globalization", "HessianApprox",
    "Horizon", "IMCOptions", "ImageBounds", "InputPenalty", "InputTransform", "Limits",
    "ModelLeftImageError", "ModelSpec", "NonlinearModel", "Prediction", "Predictor",
    "QPSolverKind", "Rows", "SolveFailedError", "SolveStatus", "SolverKind", "SolverOptions",
    "StepData", "StepResult", "StepState", "StepStatus", "VPCConfig", "VisualPredictiveController",
    "build_model", "constraints_for", "costs_for", "make_controller", "model_names",
    "register_model",
    "unregister_model",
]
