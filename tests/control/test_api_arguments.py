"""Contract of the control package's public API: a bad argument raises, at construction
(or at the call), a ``TypeError`` (wrong type: bool, str, None, objects) or a ``ValueError``
(range, shape, NaN) whose message names the parameter; never an AttributeError, a bare
numpy message or a silent acceptance.

Rows marked ``# audit`` failed on the code before the shared ``check_array`` /
``check_instance`` checks (numpy's "could not convert string to float", an AttributeError
later, or nothing: garbage stored).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from flatvpc.control import (
    CostWeights,
    FlatModel,
    ImageBounds,
    IMCOptions,
    Limits,
    SolverOptions,
    VisualPredictiveController,
    VPCConfig,
)
from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse
from tests.control.common import X0, circle_reference, typical_camera
from tests.helpers import contract_tests

CAM = typical_camera()
NAN = float("nan")
SQUARE = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]]


def _controller() -> VisualPredictiveController:
    return VisualPredictiveController(VPCConfig(), CAM, X0)


def _step(**kwargs: Any) -> Any:
    return _controller().step(**kwargs)


def _reset(**kwargs: Any) -> None:
    _controller().reset(**kwargs)


#: name -> (callable, good keyword arguments)
TARGETS: dict[str, tuple[Callable[..., Any], dict[str, Any]]] = {
    "VPCConfig": (VPCConfig, {}),
    "CostWeights": (CostWeights, {}),
    "Limits": (Limits, {}),
    "SolverOptions": (SolverOptions, {}),
    "FlatModel": (FlatModel, {}),
    "IMCOptions": (IMCOptions, {}),
    "ImageBounds": (ImageBounds, dict(u_min_px=0.0, v_min_px=0.0, u_max_px=640.0,
                                      v_max_px=480.0)),
    "ImageBounds.image": (ImageBounds.image, dict(width_px=640, height_px=480, margin_px=5.0)),
    "Circle": (Circle, dict(center_px=[300.0, 200.0], radius_px=20.0)),
    "Circle.inflated": (Circle([300.0, 200.0], 20.0).inflated, dict(margin_px=-5.0)),
    "Ellipse": (Ellipse, dict(center_px=[300.0, 200.0], axes_px=[30.0, 10.0], angle_rad=0.3)),
    "Ellipse.inflated": (Ellipse([300.0, 200.0], [30.0, 10.0]).inflated, dict(margin_px=2.0)),
    "ConvexPolygon": (ConvexPolygon, dict(vertices_px=SQUARE)),
    "ConvexPolygon.inflated": (ConvexPolygon(SQUARE).inflated, dict(margin_px=-4.0)),
    "VisualPredictiveController": (VisualPredictiveController, dict(
        config=VPCConfig(), camera=CAM, x0_m_rad=X0, u_prev=(0.0, 0.0))),
    "VisualPredictiveController.reset": (_reset, dict(x0_m_rad=X0, u_prev=(0.1, 0.0))),
    "VisualPredictiveController.step": (_step, dict(
        y_measured_px=CAM.project(X0[:2]), reference_px=circle_reference(CAM, 0, 10),
        u_applied_prev=None, lead_s=0.0)),
}

T, V = TypeError, ValueError
#: (target, bad keyword arguments, exception, parameter named in the message)
CASES: list[tuple[str, dict[str, Any], type[Exception], str]] = [
    ("CostWeights", {"Q": "eye"}, T, "Q"),  # audit
    ("CostWeights", {"Q": object()}, T, "Q"),  # audit
    ("CostWeights", {"Q": [[1.0, 0.0], [0.0]]}, V, "Q"),  # audit: numpy's ragged message
    ("CostWeights", {"Q": np.eye(2, dtype=bool)}, T, "Q"),  # audit: accepted as 1.0
    ("CostWeights", {"R": "eye"}, T, "R"),  # audit
    ("CostWeights", {"Q_terminal": [[NAN, 0.0], [0.0, 1.0]]}, V, "Q_terminal"),
    ("CostWeights", {"Q_terminal": {"a": 1}}, T, "Q_terminal"),  # audit
    ("Limits", {"u_min": "ab"}, T, "u_min"),  # audit
    ("Limits", {"u_min": (-0.5, -4.0, 0.0)}, V, "u_min"),
    ("Limits", {"u_min": [[-0.5], [-4.0]]}, V, "u_min"),  # audit: flattened, accepted
    ("Limits", {"u_max": [[0.5, 4.0], [1.0]]}, V, "u_max"),  # audit: numpy's message
    ("Limits", {"u_max": (True, True)}, T, "u_max"),  # audit: accepted as 1.0
    ("Limits", {"du_min": (None, -1.0)}, T, "du_min"),  # audit: accepted as NaN -> unnamed
    ("Limits", {"du_max": object()}, T, "du_max"),  # audit
    ("Limits", {"du_max": (NAN, 1.0)}, V, "du_max"),
    ("Limits", {"image_bounds": (0, 0, 640, 480)}, T, "image_bounds"),  # audit: accepted
    ("Limits", {"image_bounds": "all"}, T, "image_bounds"),  # audit: accepted
    ("Limits", {"forbidden": None}, T, "forbidden"),  # audit: numpy-free TypeError, unnamed
    ("Limits", {"forbidden": ["garbage"]}, T, "forbidden"),  # audit: accepted
    ("Limits", {"forbidden": [Circle([1.0, 1.0], 1.0), None]}, T, "forbidden"),  # audit
    ("Limits", {"forbidden": Circle([1.0, 1.0], 1.0)}, T, "forbidden"),  # audit: unnamed
    ("SolverOptions", {"tol_step": "1e-6"}, T, "tol_step"),
    ("SolverOptions", {"soft_penalty": NAN}, V, "soft_penalty"),
    ("FlatModel", {"v_start_mps": True}, T, "v_start_mps"),
    ("FlatModel", {"rest_tolerance_px": -1.0}, V, "rest_tolerance_px"),
    ("SolverOptions", {"visibility_tol_px": None}, T, "visibility_tol_px"),
    ("FlatModel", {"RV": "1"}, T, "RV"),
    ("Limits", {"terminal_tol_px": NAN}, V, "terminal_tol_px"),
    ("IMCOptions", {"disturbance_rate_gain": 2.0}, V, "disturbance_rate_gain"),
    ("SolverOptions", {"max_iter": 3.0}, T, "max_iter"),
    ("VPCConfig", {"horizon": (10, 1, 0.1)}, T, "horizon"),
    ("VPCConfig", {"model": "nonlinear"}, T, "model"),
    ("VPCConfig", {"cost": None}, T, "cost"),
    ("VPCConfig", {"limits": {"u_min": None}}, T, "limits"),
    ("VPCConfig", {"solver": "sqp"}, T, "solver"),
    ("VPCConfig", {"imc": None}, T, "imc"),
    ("ImageBounds", {"u_min_px": "0"}, T, "u_min_px"),  # audit
    ("ImageBounds", {"v_max_px": None}, T, "v_max_px"),  # audit
    ("ImageBounds", {"u_max_px": True}, T, "u_max_px"),  # audit: accepted as 1.0
    ("ImageBounds", {"v_min_px": NAN}, V, "v_min_px"),  # audit: "image bounds"
    ("ImageBounds", {"u_max_px": -1.0}, V, "u_max_px"),  # audit: "image bounds are empty"
    ("ImageBounds.image", {"width_px": "640"}, T, "width_px"),  # audit
    ("ImageBounds.image", {"margin_px": "5"}, T, "margin_px"),  # audit
    ("Circle", {"radius_px": "5"}, T, "radius_px"),  # audit
    ("Circle", {"radius_px": -1.0}, V, "radius_px"),  # audit: "circle radius"
    ("Circle", {"center_px": "ab"}, T, "center_px"),  # audit
    ("Circle", {"center_px": [1.0, 2.0, 3.0]}, V, "center_px"),  # audit: "circle centre"
    ("Circle.inflated", {"margin_px": NAN}, V, "margin_px"),  # audit: "circle radius"
    ("Circle.inflated", {"margin_px": "1"}, T, "margin_px"),  # audit
    ("Circle.inflated", {"margin_px": -25.0}, V, "margin_px"),  # audit: "circle radius"
    ("Ellipse", {"axes_px": [30.0, 0.0]}, V, "axes_px"),  # audit: "ellipse semi-axes"
    ("Ellipse", {"axes_px": None}, T, "axes_px"),  # audit
    ("Ellipse", {"angle_rad": "0.3"}, T, "angle_rad"),  # audit: accepted, fails later
    ("Ellipse", {"angle_rad": NAN}, V, "angle_rad"),  # audit: accepted
    ("Ellipse.inflated", {"margin_px": -10.0}, V, "margin_px"),  # audit: "semi-axes"
    ("Ellipse.inflated", {"margin_px": None}, T, "margin_px"),  # audit
    ("ConvexPolygon", {"vertices_px": "abc"}, T, "vertices_px"),  # audit
    ("ConvexPolygon", {"vertices_px": [[0.0, 0.0], [1.0, 0.0]]}, V, "vertices_px"),  # audit
    ("ConvexPolygon", {"vertices_px": [[0, 0], [1, 0], [0, 1], [1, 1]]}, V, "vertices_px"),  # audit
    ("ConvexPolygon", {"vertices_px": [[0, 0], [1, 0], [1]]}, V, "vertices_px"),  # audit
    ("ConvexPolygon.inflated", {"margin_px": -20.0}, V, "margin_px"),  # audit: inverted
    ("ConvexPolygon.inflated", {"margin_px": -5.0}, V, "margin_px"),  # audit: degenerate
    ("ConvexPolygon.inflated", {"margin_px": NAN}, V, "margin_px"),  # audit: "polygon"
    ("VisualPredictiveController", {"config": None}, T, "config"),  # audit: AttributeError
    ("VisualPredictiveController", {"config": {"Np": 10}}, T, "config"),  # audit
    ("VisualPredictiveController", {"camera": None}, T, "camera"),  # audit: AttributeError
    ("VisualPredictiveController", {"x0_m_rad": "abc"}, T, "x0_m_rad"),  # audit: ValueError
    ("VisualPredictiveController", {"x0_m_rad": [0.0, NAN, 0.0]}, V, "x0_m_rad"),
    ("VisualPredictiveController", {"u_prev": "ab"}, T, "u_prev"),  # audit: ValueError
    ("VisualPredictiveController", {"u_prev": (0.0,)}, V, "u_prev"),
    ("VisualPredictiveController.reset", {"x0_m_rad": None}, T, "x0_m_rad"),  # audit: ValueError
    ("VisualPredictiveController.reset", {"u_prev": None}, T, "u_prev"),  # audit: ValueError
    ("VisualPredictiveController.step", {"y_measured_px": "ab"}, T, "y_measured_px"),  # audit
    ("VisualPredictiveController.step", {"y_measured_px": [1.0]}, V, "y_measured_px"),
    ("VisualPredictiveController.step", {"reference_px": "ab"}, T, "reference_px"),  # audit
    ("VisualPredictiveController.step", {"reference_px": np.zeros((3, 2))}, V,
     "reference_px"),  # audit: "reference must have shape"
    ("VisualPredictiveController.step", {"u_applied_prev": object()}, T,
     "u_applied_prev"),  # audit: ValueError
    ("VisualPredictiveController.step", {"lead_s": "0"}, T, "lead_s"),
]


test_good_arguments_are_accepted, test_bad_argument_raises_naming_the_parameter = \
    contract_tests(TARGETS, CASES)


def test_polygon_shrinks_while_its_faces_keep_their_direction():
    square = ConvexPolygon(SQUARE)
    assert np.allclose(square.inflated(-4.0).vertices_px, [[4, 4], [6, 4], [6, 6], [4, 6]])
    assert np.allclose(square.inflated(3.0).vertices_px, [[-3, -3], [13, -3], [13, 13], [-3, 13]])
    # the old code turned the square inside out for a margin below -5 px and kept it
    with pytest.raises(ValueError, match=r"margin_px -20\.0 shrinks the polygon"):
        square.inflated(-20.0)


def test_config_keeps_good_inputs_and_normalises_them():
    limits = Limits(u_min=(-0.5, -4.0), u_max=[0.5, 4.0], du_min=None, du_max=None,
                    forbidden=[Circle([300.0, 200.0], 10.0)],
                    image_bounds=ImageBounds.image(640, 480))
    cost = CostWeights(Q=np.eye(2, dtype=int))
    cfg = VPCConfig(cost=cost, limits=limits)
    assert cfg.limits.u_min.tolist() == [-0.5, -4.0] and cfg.limits.u_max.tolist() == [0.5, 4.0]
    assert cfg.cost.Q.dtype == float and isinstance(cfg.limits.forbidden, tuple)
    unbounded = Limits(u_min=(-np.inf, -np.inf), u_max=(np.inf, np.inf))
    assert np.all(np.isinf(unbounded.u_max)) and not unbounded.finite_box
    bounds = ImageBounds(np.int64(0), 0, np.float32(640.0), 480)
    assert type(bounds.u_min_px) is float and bounds.u_max_px == 640.0
