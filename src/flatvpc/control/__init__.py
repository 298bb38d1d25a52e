"""Control layer: prediction models, cost and constraints, solvers, and the VPC/IMC controller."""

from flatvpc.control.config import (
    ImageBounds,
    InputPenalty,
    InputTransform,
    PredictionModel,
    SolverKind,
    VPCConfig,
)
from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse, ForbiddenArea
from flatvpc.control.solver import SolveStatus
from flatvpc.control.vpc import (
    ModelLeftImageError,
    StepResult,
    StepStatus,
    VisualPredictiveController,
)

__all__ = [
    "Circle", "ConvexPolygon", "Ellipse", "ForbiddenArea", "ImageBounds", "InputPenalty",
    "InputTransform", "ModelLeftImageError", "PredictionModel", "SolveStatus", "SolverKind",
    "StepResult", "StepStatus", "VPCConfig", "VisualPredictiveController",
]
