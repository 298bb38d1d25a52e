"""Every number of the schema has a physical bound, so no value reaches numpy where it
overflows (no RuntimeWarning, no nonsense run); contradictory geometry (a start inside a
forbidden area, a margin covering the image, a non-convex polygon) is refused at load."""

from __future__ import annotations

import copy
import math
import tomllib
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.sim import scenario as S


def exp(name: str = "exp1") -> dict:
    return tomllib.loads(S.shipped_text(name))


def error_of(data: dict, source: str = "bad.toml") -> str:
    with pytest.raises(S.ScenarioError) as exc:
        S.build(data, source)
    msg = str(exc.value)
    assert msg.startswith(f"{source}: ") and "\n" not in msg, msg
    return msg


def _with_everything() -> list[dict]:
    """Scenarios that between them hold every float key of the schema."""
    base = exp("exp1")
    base["model_error"] = {"intrinsics_rel": [0.01, -0.01, 0.0, 0.0], "position_m": [0.01, 0.0, 0.0],
                           "look_at_m": [0.0, 0.01], "roll_deg": 0.5}
    base["robot"] |= {"model_x0_error_m": [0.01, 0.0], "model_theta0_error_deg": 2.0}
    base["actuator"] = {"khepera": True, "wheel_base_m": 0.052, "pulse_mps": 0.008,
                        "wheel_max_mps": 1.0}
    base["measurement"] = {"noise_px": 0.3, "outlier_prob": 0.01, "outlier_px": 30.0,
                           "dropout_prob": 0.01, "marker_height_m": 0.03}
    base["controller"] |= {"Q": [[1.0, 0.0], [0.0, 1.0]], "R": [0.1, 0.1], "dv_max_mps": 0.2,
                           "dw_max_radps": 2.0,
                           "image_margin_px": 5.0, "forbidden_margin_px": 5.0,
                           "disturbance_rate_gain": 0.5, "RV": 1e-3, "estimator": "ekf",
                           "estimator_noise_px": 0.5,
                           "predictor_options": {"v_start_mps": 0.01, "rest_tolerance_px": 1.0}}
    base["plant"] = {"slip_left": 0.02, "slip_right": 0.04, "radius_scale": 1.01,
                     "w_bias_radps": 0.005, "motor_lag_s": 0.06, "marker_height_m": 0.03}
    base["forbidden"] = [
        {"kind": "circle", "center_px": [320.0, 140.0], "radius_px": 20.0},
        {"kind": "ellipse", "center_px": [560.0, 80.0], "axes_px": [20.0, 10.0], "angle_deg": 30.0},
        {"kind": "polygon", "vertices_px": [[40.0, 420.0], [80.0, 420.0], [60.0, 460.0]]}]
    refs = [
        {"kind": "ellipse", "center_px": [320.0, 260.0], "axes_px": [150.0, 90.0],
         "speed_pxps": 55.0, "start_deg": 180.0, "angle_deg": 5.0},
        {"kind": "circle", "center_px": [320.0, 260.0], "radius_px": 80.0, "speed_pxps": 40.0},
        {"kind": "lemniscate", "center_px": [320.0, 260.0], "half_width_px": 100.0,
         "speed_pxps": 40.0},
        {"kind": "line", "start_px": [200.0, 290.0], "end_px": [400.0, 290.0], "speed_pxps": 5.0},
        {"kind": "rounded_rectangle", "center_px": [320.0, 260.0], "size_px": [200.0, 120.0],
         "corner_radius_px": 20.0, "speed_pxps": 40.0},
        {"kind": "floor_path", "waypoints_m": [[-0.2, 0.3], [0.2, 0.4]], "speed_mps": 0.01},
        {"kind": "floor_circle", "center_m": [0.0, 0.4], "radius_m": 0.1, "speed_mps": 0.02},
    ]
    out = []
    for ref in refs:
        data = copy.deepcopy(base)
        data["reference"] = ref
        data["duration_s"] = 5.0
        out.append(data)
    seconds = copy.deepcopy(out[0])  # the horizon in seconds instead of samples
    del seconds["controller"]["Np"]
    seconds["controller"]["Tp_s"] = 1.0
    return [*out, seconds]


def _float_paths(node: Any, path: tuple = ()) -> Iterator[tuple]:
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _float_paths(value, (*path, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _float_paths(value, (*path, i))
    elif isinstance(node, float):
        yield path


BASES = _with_everything()
FLOAT_KEYS = sorted({(b, p) for b, data in enumerate(BASES) for p in _float_paths(data)},
                    key=str)
ODD = [1e300, -1e300, 1e-300, -1e-300, 5e-324, 1.7e308, -1.7e308, 1e30, -1e30, 1e12, -1e12,
       1e-12, 0.0, -0.0, -1.0, 1e6, 3e5]


def _schema_float_keys(model: type, prefix: str = "") -> Iterator[str]:
    for name, field in model.model_fields.items():
        sub = field.annotation
        inner = getattr(sub, "__args__", ())
        models = [c for c in (sub, *inner) if isinstance(c, type) and issubclass(c, S._Strict)]
        if models:
            yield from _schema_float_keys(models[0], f"{prefix}{name}.")
        elif "float" in str(sub):
            yield prefix + name


def test_every_float_key_of_the_schema_is_covered():
    keys = {".".join(str(k) for k in p if not isinstance(k, int)) for _, p in FLOAT_KEYS}
    schema = set(_schema_float_keys(S.ScenarioSpec))
    schema.discard("forbidden")  # a list of tables: its keys are forbidden.<key>
    schema |= {f"forbidden.{k}" for k in _schema_float_keys(S.ForbiddenSpec)}
    # a table of the model's own options: its keys are the model's (the flat model's here)
    schema.discard("controller.predictor_options")
    schema |= {"controller.predictor_options.v_start_mps",
               "controller.predictor_options.rest_tolerance_px"}
    assert schema - keys <= {"duration_s", "transient_s"}, schema - keys
    for needed in ("camera.position_m", "camera.intrinsics.alpha_u_px", "robot.x0_m",
                   "robot.theta0_deg", "measurement.noise_px", "reference.speed_pxps",
                   "reference.speed_mps", "reference.radius_m", "forbidden.vertices_px",
                   "forbidden.radius_px", "forbidden.axes_px", "controller.Q", "controller.R",
                   "controller.forbidden_margin_px", "controller.image_margin_px",
                   "actuator.pulse_mps", "model_error.intrinsics_rel"):
        assert needed in keys, needed
    assert all(S.build(data, "ok.toml") for data in BASES)  # each base is valid


@given(st.sampled_from(FLOAT_KEYS),
       st.one_of(st.sampled_from(ODD), st.floats(allow_nan=False, allow_infinity=False)))
def test_one_odd_float_loads_or_gives_a_one_line_error_without_warnings(key, value):
    # before: e.g. robot.x0_m = [1e300, 0] or camera.intrinsics.alpha_u_px = 1e-300 printed
    # numpy RuntimeWarnings (overflow, invalid value) before the error, or built a scenario
    base, path = key
    data = copy.deepcopy(BASES[base])
    node = data
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            S.build(data, "odd.toml")
        except S.ScenarioError as exc:
            msg = str(exc)
            assert msg.startswith("odd.toml: ") and "\n" not in msg, msg


@pytest.mark.parametrize(("key", "value", "needle"), [
    ("camera.position_m", [0.0, -1.2, 1e300],
     "camera.position_m.2: Input should be less than or equal to 1000"),
    ("robot.x0_m", [-1e300, 0.3], "robot.x0_m.0: Input should be greater than or equal to -1000"),
    ("robot.theta0_deg", 1e300, "robot.theta0_deg: Input should be less than or equal to 3600"),
    ("camera.intrinsics.alpha_u_px", 1e-300,
     "camera.intrinsics.alpha_u_px: Input should be greater than or equal to 1"),
    ("camera.intrinsics.alpha_v_px", 1e300,
     "camera.intrinsics.alpha_v_px: Input should be less than or equal to 1000000"),
    ("measurement.noise_px", 1e300,
     "measurement.noise_px: Input should be less than or equal to 1000"),
    ("reference.speed_pxps", 1e300, "reference.speed_pxps: Input should be less than or equal"),
    ("reference.speed_pxps", 1e-300, "reference.speed_pxps: Input should be greater than or equal"),
    ("reference.center_px", [1e300, 0.0], "reference.center_px.0: Input should be less than"),
    ("controller.Q", [[1e300, 0.0], [0.0, 1.0]], "controller.Q.0.0: Input should be less than"),
    ("controller.forbidden_margin_px", 1e300, "controller.forbidden_margin_px: Input should be "
                                              "less than or equal to 10000"),
    ("controller.image_margin_px", 1e300, "controller.image_margin_px: Input should be less"),
    ("model_error.intrinsics_rel", [-0.999999999, 0.0, 0.0, 0.0],
     "model_error: focal lengths must be 1 to 1e+06 px, got alpha_u=8e-07, alpha_v=800"),
])
def test_huge_or_tiny_values_are_refused_by_key(key, value, needle):
    data = exp()
    *parents, last = key.split(".")
    node = data
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert error_of(data).startswith(f"bad.toml: {needle}")


def test_bounds_are_stated_in_the_schema_docstrings():
    for cls in (S.IntrinsicsSpec, S.CameraSpec, S.RobotSpec, S.MeasurementSpec,
                S.ReferenceSpec, S.ForbiddenSpec, S.ControllerSpec):
        assert "MAX_" in (cls.__doc__ or ""), cls
    assert (S.MAX_ABS_M, S.MAX_ABS_DEG, S.MAX_ABS_PX, S.MAX_WEIGHT, S.MAX_MARGIN_PX) == (
        1e3, 3600.0, 1e5, 1e12, 1e4)


# ---------------------------------------------------------------- geometry contradictions
def test_a_start_inside_a_forbidden_area_is_refused():
    # before: accepted; the run began with its constraint violated
    data = exp("exp3")
    data["forbidden"] = [{"kind": "circle", "center_px": [320.0, 140.0], "radius_px": 20.0},
                         {"kind": "circle", "center_px": [200.0, 290.0], "radius_px": 30.0}]
    msg = error_of(data)
    assert msg.startswith("bad.toml: robot.x0_m: the robot starts inside forbidden area 1 at "
                          "(u, v) = (199.1, 290.0) px"), msg


@pytest.mark.parametrize("kind", ["ellipse", "polygon"])
def test_a_start_inside_an_ellipse_or_a_polygon_is_refused(kind):
    data = exp()
    area = ({"kind": "ellipse", "center_px": [190.0, 290.0], "axes_px": [40.0, 20.0]}
            if kind == "ellipse" else
            {"kind": "polygon", "vertices_px": [[150.0, 260.0], [250.0, 260.0], [200.0, 330.0]]})
    data["forbidden"] = [area]
    assert error_of(data).startswith("bad.toml: robot.x0_m: the robot starts inside forbidden "
                                     "area 0")


def test_a_margin_that_covers_the_start_or_the_image_is_refused():
    # before: accepted; the controller planned with an area over the robot (or the image)
    data = exp("exp3")  # the start (199, 290) is 185 px from the area's centre (320, 140)
    data["controller"]["forbidden_margin_px"] = 150.0
    assert error_of(data) == ("bad.toml: controller.forbidden_margin_px: forbidden area 0 grown "
                              "by 150 px covers the robot's start at (u, v) = (199.1, 290.0) px")
    data["controller"]["forbidden_margin_px"] = 5000.0
    assert error_of(data) == ("bad.toml: controller.forbidden_margin_px: forbidden area 0 grown "
                              "by 5000 px covers the whole image")
    data["controller"]["forbidden_margin_px"] = 100.0
    assert S.build(data, "ok.toml").config.limits.forbidden[0].radius_px == 145.0


STAR = [[math.cos(a) * 50 + 500, math.sin(a) * 50 + 100]
        for a in np.deg2rad(90 + 144 * np.arange(5))]  # a pentagram: all turns one way


@pytest.mark.parametrize(("vertices", "detail"), [
    (STAR, "the vertices wind 2 times around (a star, self-intersecting)"),
    ([[400.0, 50.0], [500.0, 150.0], [500.0, 50.0], [400.0, 150.0]],
     "vertices 0, 1, 2 turn the other way"),  # a bow tie
    ([[400.0, 50.0], [500.0, 50.0], [450.0, 100.0], [500.0, 150.0], [400.0, 150.0]],
     "vertices 1, 2, 3 turn the other way"),  # a dent
    ([[400.0, 50.0], [500.0, 50.0], [400.0, 50.0], [450.0, 100.0]],
     "vertices 0 and 2 coincide at [400.0, 50.0]"),
    ([[400.0, 50.0], [450.0, 50.0], [500.0, 50.0], [450.0, 100.0]],
     "vertices 0, 1, 2 are in a line"),
    ([[400.0, 50.0], [500.0, 50.0]], "a polygon needs at least 3 vertices, got 2"),
])
def test_a_polygon_that_is_not_convex_is_refused(vertices, detail):
    # before: the star passed the consecutive-edge test of ConvexPolygon and was planned with
    data = exp()
    data["forbidden"] = [{"kind": "polygon", "vertices_px": vertices}]
    assert error_of(data) == f"bad.toml: forbidden.0.vertices_px: not convex ({detail})"


def test_convex_polygons_in_either_order_are_accepted():
    square = [[400.0, 50.0], [500.0, 50.0], [500.0, 150.0], [400.0, 150.0]]
    for vertices in (square, square[::-1]):
        data = exp()
        data["forbidden"] = [{"kind": "polygon", "vertices_px": vertices}]
        assert len(S.build(data, "ok.toml").forbidden) == 1
    assert S.convexity_problem(square) is None


@given(st.lists(st.tuples(st.integers(0, 640), st.integers(0, 480)), min_size=3, max_size=8))
def test_convexity_matches_the_convex_hull(points):
    """A polygon is accepted iff its vertices, in order (either way round), are exactly the
    vertices of their convex hull (strictly convex: no three in a line)."""
    from scipy.spatial import ConvexHull, QhullError

    V = np.array(points, dtype=float)
    problem = S.convexity_problem(V)
    try:
        hull = ConvexHull(V)
    except QhullError:  # all in a line (or coincident): never convex
        assert problem is not None
        return
    n = len(V)
    order = np.roll(hull.vertices, -int(np.argmin(hull.vertices))).tolist()  # ccw from 0
    is_hull = len(order) == n and order in (list(range(n)), [0, *range(n - 1, 0, -1)])
    assert (problem is None) == is_hull, (problem, order)
