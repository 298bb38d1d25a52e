"""Forbidden areas of the image: clearance values, gradients, sign and validation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatvpc.control import Circle, ConvexPolygon, Ellipse
from tests.control.common import fd_jacobian

points = st.tuples(st.floats(-300, 900), st.floats(-300, 800)).map(np.array)
offsets = st.tuples(st.floats(-200, 200), st.floats(-200, 200)).map(np.array)

CIRCLE = Circle([320.0, 240.0], 50.0)
ELLIPSE = Ellipse([300.0, 200.0], [80.0, 30.0], 0.6)
SQUARE = ConvexPolygon([[100.0, 100.0], [200.0, 100.0], [200.0, 200.0], [100.0, 200.0]])
TRIANGLE_CW = ConvexPolygon([[400.0, 300.0], [450.0, 400.0], [500.0, 300.0]])  # clockwise in (u, v)
AREAS = [CIRCLE, ELLIPSE, SQUARE, TRIANGLE_CW]


def _ellipse_level(e, uv):
    """(uv - c)' M (uv - c) with M the ellipse's quadratic form: < 1 inside, 1 on it."""
    c, s = np.cos(e.angle_rad), np.sin(e.angle_rad)
    R = np.array([[c, -s], [s, c]])
    M = R @ np.diag(1.0 / e.axes_px**2) @ R.T
    d = uv - e.center_px
    return np.einsum("...a,ab,...b->...", d, M, d)


def test_circle_clearance_is_the_signed_distance():
    uv = np.array([[320.0, 240.0 + 80.0], [320.0 + 30.0, 240.0], [320.0 - 30.0, 240.0 + 40.0]])
    g, grad = CIRCLE.clearance(uv)
    assert np.allclose(g, [30.0, -20.0, 0.0], atol=1e-12)
    assert np.allclose(grad, [[0.0, 1.0], [1.0, 0.0], [-0.6, 0.8]], atol=1e-15)
    # at the centre the gradient is a (finite) unit vector
    g0, grad0 = CIRCLE.clearance(np.array([320.0, 240.0]))
    assert g0 == -50.0 and np.linalg.norm(grad0) == pytest.approx(1.0)


def test_ellipse_clearance_sign_and_boundary():
    t = np.linspace(0, 2 * np.pi, 17)
    c, s = np.cos(ELLIPSE.angle_rad), np.sin(ELLIPSE.angle_rad)
    R = np.array([[c, -s], [s, c]])
    boundary = ELLIPSE.center_px + np.column_stack((80 * np.cos(t), 30 * np.sin(t))) @ R.T
    g, _ = ELLIPSE.clearance(boundary)
    assert np.allclose(g, 0.0, atol=1e-10)
    # the a-axis is turned by angle towards +v: the point at +a along it is on the boundary
    tip = ELLIPSE.center_px + 80.0 * np.array([c, s])
    assert ELLIPSE.clearance(tip)[0] == pytest.approx(0.0, abs=1e-10)
    # scaled by the smaller semi-axis: along the b-axis it is the distance
    out_b = ELLIPSE.center_px + 40.0 * np.array([-s, c])
    assert ELLIPSE.clearance(out_b)[0] == pytest.approx(10.0, abs=1e-10)
    assert ELLIPSE.clearance(ELLIPSE.center_px)[0] == pytest.approx(-30.0)


def test_polygon_clearance_is_the_largest_face_distance():
    inside = np.array([[130.0, 150.0], [150.0, 190.0]])
    g, grad = SQUARE.clearance(inside)
    assert np.allclose(g, [-30.0, -10.0], atol=1e-12)
    assert np.allclose(grad, [[-1.0, 0.0], [0.0, 1.0]], atol=1e-15)
    outside = np.array([[250.0, 150.0], [260.0, 230.0], [150.0, 40.0]])
    g, grad = SQUARE.clearance(outside)
    assert np.allclose(g, [50.0, 60.0, 60.0], atol=1e-12)
    assert np.allclose(grad, [[1.0, 0.0], [1.0, 0.0], [0.0, -1.0]], atol=1e-15)
    # the winding order does not matter
    ccw = ConvexPolygon(SQUARE.vertices_px[::-1])
    pts = np.array([[130.0, 150.0], [250.0, 150.0], [0.0, 0.0]])
    assert np.allclose(ccw.clearance(pts)[0], SQUARE.clearance(pts)[0], atol=1e-12)
    # the triangle given clockwise: its vertices are on the boundary, its centroid inside
    gv, _ = TRIANGLE_CW.clearance(np.array([[400.0, 300.0], [450.0, 400.0], [500.0, 300.0]]))
    assert np.allclose(gv, 0.0, atol=1e-10)
    assert TRIANGLE_CW.clearance(np.array([450.0, 330.0]))[0] < 0


@settings(max_examples=100)
@given(points)
def test_sign_agrees_with_membership(uv):
    g, _ = CIRCLE.clearance(uv)
    assert (g < 0) == (np.linalg.norm(uv - CIRCLE.center_px) < 50.0) or abs(g) < 1e-9
    g, _ = ELLIPSE.clearance(uv)
    level = _ellipse_level(ELLIPSE, uv)
    assert (g < 0) == (level < 1.0) or abs(level - 1.0) < 1e-9
    g, _ = SQUARE.clearance(uv)
    inside = bool(np.all((uv > 100.0) & (uv < 200.0)))
    assert (g < 0) == inside or abs(g) < 1e-9


@settings(max_examples=60)
@given(points)
def test_gradients_match_finite_differences(uv):
    for area in AREAS:
        _, grad = area.clearance(uv)
        if isinstance(area, ConvexPolygon):
            # away from the kinks where two faces are equally far the clearance is affine
            d = uv @ area._normals.T - area._offsets
            top = np.sort(d)[-2:]
            if top[1] - top[0] < 1e-3:
                continue
        elif np.linalg.norm(uv - area.center_px) < 1e-3:
            continue
        fd = fd_jacobian(lambda p, a=area: a.clearance(p)[0], uv, 1e-5)
        assert np.allclose(grad, fd, rtol=1e-6, atol=1e-7)


@settings(max_examples=100)
@given(points, offsets)
def test_linearisation_is_conservative(uv, step):
    """Each clearance is convex, so g(uv) + grad.d <= g(uv + d): a point that satisfies
    the linearised constraint is outside the area."""
    for area in AREAS:
        g0, grad = area.clearance(uv)
        g1, _ = area.clearance(uv + step)
        assert g1 >= g0 + grad @ step - 1e-9 * (1.0 + abs(g1))


def test_clearance_broadcasts_over_leading_dimensions():
    uv = np.random.default_rng(0).uniform(0, 600, (3, 4, 2))
    for area in AREAS:
        g, grad = area.clearance(uv)
        assert g.shape == (3, 4) and grad.shape == (3, 4, 2)
        g_flat, _ = area.clearance(uv.reshape(-1, 2))
        assert np.allclose(g.reshape(-1), g_flat)


@pytest.mark.parametrize("make", [
    lambda: Circle([0.0, 0.0], 0.0),
    lambda: Circle([0.0, 0.0], -3.0),
    lambda: Circle([0.0, 0.0], float("nan")),
    lambda: Circle([0.0, np.inf], 3.0),
    lambda: Circle([0.0, 1.0, 2.0], 3.0),
    lambda: Ellipse([0.0, 0.0], [10.0, 0.0]),
    lambda: Ellipse([0.0, 0.0], [-1.0, 5.0]),
    lambda: Ellipse([np.nan, 0.0], [1.0, 5.0]),
    lambda: ConvexPolygon([[0.0, 0.0], [1.0, 0.0]]),
    lambda: ConvexPolygon([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.2, 0.2], [0.0, 1.0]]),  # non-convex
    lambda: ConvexPolygon([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]),  # self-intersecting
    lambda: ConvexPolygon([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 1.0]]),  # collinear vertices
    lambda: ConvexPolygon([[0.0, 0.0], [1.0, 0.0], [np.nan, 1.0]]),
    lambda: ConvexPolygon([0.0, 1.0, 2.0, 3.0, 4.0, 5.0]),
])
def test_bad_areas_are_rejected(make):
    with pytest.raises(ValueError):
        make()


@pytest.mark.parametrize("area", AREAS, ids=["circle", "ellipse", "square", "triangle"])
def test_the_outline_lies_on_the_boundary_and_goes_round_it(area):
    """``outline_px`` (what the figures draw): every point on the boundary (clearance 0),
    and the outline encloses the area (its centroid inside, a winding of one turn)."""
    outline = area.outline_px(64)
    g, _ = area.clearance(outline)
    assert outline.ndim == 2 and outline.shape[1] == 2 and outline.shape[0] >= 3
    assert np.abs(g).max() <= 1e-9 * (1.0 + np.abs(outline).max())
    centre = outline.mean(axis=0)
    assert area.clearance(centre)[0] < 0
    a = np.unwrap(np.arctan2(*(outline - centre).T[::-1]))
    turn = (a[-1] - a[0] + np.angle(np.exp(1j * (a[0] - a[-1])))) / (2 * np.pi)
    assert abs(abs(turn) - 1.0) < 1e-9


def test_the_ellipse_outline_is_its_level_set():
    assert np.allclose(_ellipse_level(ELLIPSE, ELLIPSE.outline_px(40)), 1.0, atol=1e-12)
