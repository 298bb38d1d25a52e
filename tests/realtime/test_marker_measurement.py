"""What the marker measures besides the image point: the robot's heading from its corners,
and the image point of the floor point below a marker at a height (parallax removed)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

cv2 = pytest.importorskip("cv2")

from flatvpc.models.camera import Camera, Intrinsics  # noqa: E402
from flatvpc.realtime.vision import (  # noqa: E402
    ArucoDetector,
    BlobDetector,
    MarkerSpec,
    SyntheticRenderer,
    back_project_to_plane,
    check_marker_height_m,
    floor_uv_px,
    square_on_plane,
)

CAM = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0, -1.2, 1.5], [0, 0.5])
K = CAM.intrinsics.K
SIZE_M = 0.05


def marker_corners_px(camera: Camera, x_m_rad: np.ndarray, height_m: float,
                      offset_m: tuple[float, float] = (0.0, 0.0), size_m: float = SIZE_M
                      ) -> np.ndarray:
    """The ideal pinhole pixels (4, 2), ArUco order, of the black square of a marker lying
    flat ``height_m`` above the floor on a robot at posture ``x_m_rad``: its ``x`` along the
    robot's heading, its centre at ``offset_m`` (forward, left) from the axle middle."""
    x, y, th = x_m_rad
    c, s = np.cos(th), np.sin(th)
    rot = np.array([[c, -s], [s, c]])
    h = 0.5 * size_m
    local = np.array([[-h, h], [h, h], [h, -h], [-h, -h]]) + np.asarray(offset_m)
    xy = local @ rot.T + np.array([x, y])
    p_cam = np.column_stack((xy, np.full(4, height_m))) @ camera.R_plane_to_cam.T \
        + camera.T_plane_to_cam_m
    q = p_cam @ camera.intrinsics.K.T
    return q[:, :2] / q[:, 2:3]


def wrap(a: float) -> float:
    return float(np.angle(np.exp(1j * a)))


def in_view_posture(u: float, v: float, theta: float) -> np.ndarray:
    xy = CAM.back_project([u, v])
    return np.array([xy[0], xy[1], theta])


# ----------------------------------------------------------------------------- heading
@settings(max_examples=60, deadline=None)
@given(u=st.floats(60, 580), v=st.floats(200, 440), theta=st.floats(-10.0, 10.0),
       height=st.floats(0.0, 0.1), ox=st.floats(-0.03, 0.03), oy=st.floats(-0.02, 0.02))
def test_heading_from_the_corners_at_any_posture(u, v, theta, height, ox, oy) -> None:
    """Exact corners of a marker at a known posture (any heading, height, offset): the
    heading is the posture's theta (wrapped to (-pi, pi]) and the image point the axle's."""
    x = in_view_posture(u, v, theta)
    marker = MarkerSpec(size_m=SIZE_M, height_m=height, offset_m=(ox, oy))
    uv, heading = ArucoDetector(K, None, marker, floor=CAM).locate(
        marker_corners_px(CAM, x, height, (ox, oy)))
    assert heading is not None and -np.pi <= heading <= np.pi
    assert abs(wrap(heading - theta)) < 1e-9
    assert uv is not None and np.linalg.norm(uv - CAM.project(x[:2])) < 1e-6


def test_heading_of_rendered_markers_within_two_degrees() -> None:
    """Rendered frames (the 5 cm marker ~20 px wide, corners found by ArUco): every heading
    within 2 degrees (0.4 deg on average when measured)."""
    marker = MarkerSpec(size_m=SIZE_M, height_m=0.03, offset_m=(0.01, 0.0))
    renderer = SyntheticRenderer(CAM, marker)
    detector = ArucoDetector(K, None, marker, floor=CAM)
    rng = np.random.default_rng(11)
    errs = []
    for _ in range(12):
        x = in_view_posture(rng.uniform(60, 580), rng.uniform(240, 440),
                            rng.uniform(-np.pi, np.pi))
        det = detector.detect(renderer.render(x))
        assert det.found and det.heading_rad is not None
        errs.append(abs(wrap(det.heading_rad - x[2])))
    print(f"\nheading from rendered frames: max {np.degrees(max(errs)):.2f} deg")
    assert np.degrees(max(errs)) < 2.0


def test_heading_error_under_corner_noise_is_bounded() -> None:
    """Gaussian noise of sigma px on each corner coordinate: the heading's error has the
    standard deviation ``sigma / (2 r)`` (r: a corner's distance from the centre, px), four
    corners averaging their tangential errors; measured within 1.5x that, none beyond 5x."""
    sigma = 0.3
    x = in_view_posture(320, 330, 0.7)
    marker = MarkerSpec(size_m=SIZE_M, height_m=0.03)
    detector = ArucoDetector(K, None, marker, floor=CAM)
    exact = marker_corners_px(CAM, x, 0.03)
    r_px = np.linalg.norm(exact - exact.mean(axis=0), axis=1).min()
    std_rad = sigma / (2 * r_px)
    rng = np.random.default_rng(3)
    errs = []
    for _ in range(400):
        _, heading = detector.locate(exact + rng.normal(0.0, sigma, exact.shape))
        assert heading is not None
        errs.append(wrap(heading - x[2]))
    rms = float(np.sqrt(np.mean(np.square(errs))))
    print(f"\ncorner noise {sigma} px (r = {r_px:.1f} px): heading rms "
          f"{np.degrees(rms):.3f} deg, predicted {np.degrees(std_rad):.3f} deg")
    assert rms < 1.5 * std_rad
    assert max(abs(e) for e in errs) < 5 * std_rad


def test_no_heading_when_not_found_without_a_floor_or_degenerate() -> None:
    marker = MarkerSpec(size_m=SIZE_M, height_m=0.03)
    x = in_view_posture(320, 330, -2.0)
    corners = marker_corners_px(CAM, x, 0.03)
    with_floor = ArucoDetector(K, None, marker, floor=CAM)
    # no floor pose: no floor frame to give a heading in (the image point still comes)
    uv, heading = ArucoDetector(K, None, marker).locate(corners)
    assert heading is None and uv is not None
    # collapsed corners, a mirrored order, a marker twice too large: no heading
    for bad in (np.repeat(corners.mean(axis=0, keepdims=True), 4, axis=0),
                corners[::-1],
                2.0 * (corners - corners.mean(axis=0)) + corners.mean(axis=0)):
        assert with_floor.locate(bad)[1] is None
    # a frame without the marker
    renderer = SyntheticRenderer(CAM, marker)
    det = with_floor.detect(renderer.render(x, hide_marker=True))
    assert not det.found and det.heading_rad is None


def test_square_on_plane_fit() -> None:
    h = 0.5 * SIZE_M
    square = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
    c, s = np.cos(2.5), np.sin(2.5)
    xy = square @ np.array([[c, s], [-s, c]]) + [0.3, -0.2]
    centre, yaw, ok = square_on_plane(xy, SIZE_M)
    np.testing.assert_allclose(centre, [0.3, -0.2], atol=1e-15)
    assert yaw == pytest.approx(2.5) and ok
    # one corner moved by its distance from the centre: no square
    assert not square_on_plane(xy + np.array([[0.0, 0.036], [0, 0], [0, 0], [0, 0]]), SIZE_M)[2]


# ----------------------------------------------------------------------------- height
def test_a_marker_3cm_high_gives_the_floor_points_pixel_and_without_its_height_8px_off() -> None:
    """A marker 3 cm above the floor, its corners projected by the true camera: with the
    height the image point is the floor point's within 0.05 px (1e-6 here: exact corners);
    without it, the marker's own image point, about 8 px off (the parallax, here 7.2 to
    8.5 px over the workspace; 16 px at 6 cm)."""
    rng = np.random.default_rng(7)
    for _ in range(10):
        x = in_view_posture(rng.uniform(60, 580), rng.uniform(200, 440),
                            rng.uniform(-np.pi, np.pi))
        corners = marker_corners_px(CAM, x, 0.03)
        truth = CAM.project(x[:2])
        uv, _ = ArucoDetector(K, None, MarkerSpec(size_m=SIZE_M, height_m=0.03),
                              floor=CAM).locate(corners)
        uv0, _ = ArucoDetector(K, None, MarkerSpec(size_m=SIZE_M, height_m=0.0),
                               floor=CAM).locate(corners)
        assert uv is not None and uv0 is not None
        assert np.linalg.norm(uv - truth) < 0.05
        parallax = np.linalg.norm(uv0 - truth)
        marker_px = CAM.intrinsics.K @ (CAM.R_plane_to_cam @ [x[0], x[1], 0.03]
                                        + CAM.T_plane_to_cam_m)
        assert np.linalg.norm(uv0 - marker_px[:2] / marker_px[2]) < 1e-6  # the marker's pixel
        assert 6.5 < parallax < 9.5


def test_a_rendered_marker_3cm_high_within_half_a_pixel_and_without_its_height_far_off() -> None:
    marker = MarkerSpec(size_m=SIZE_M, height_m=0.03)
    image = SyntheticRenderer(CAM, marker).render([0.1, 0.4, 0.8])
    truth = CAM.project([0.1, 0.4])
    det = ArucoDetector(K, None, marker, floor=CAM).detect(image)
    flat = ArucoDetector(K, None, MarkerSpec(size_m=SIZE_M, height_m=0.0), floor=CAM).detect(image)
    assert np.linalg.norm(det.uv_px - truth) < 0.5
    assert np.linalg.norm(flat.uv_px - truth) > 6.0


def test_floor_uv_px_removes_the_parallax_of_a_point() -> None:
    R, T = CAM.R_plane_to_cam, CAM.T_plane_to_cam_m
    p = np.array([0.2, 0.7, 0.05])
    q = K @ (R @ p + T)
    above_px = q[:2] / q[2]
    np.testing.assert_allclose(floor_uv_px(above_px, K, R, T, 0.05), CAM.project(p[:2]),
                               atol=1e-9)
    np.testing.assert_array_equal(floor_uv_px(above_px, K, R, T, 0.0), above_px)
    np.testing.assert_allclose(back_project_to_plane(above_px, K, R, T, 0.05), [p], atol=1e-12)
    # a ray that meets the plane behind the camera (above the horizon)
    assert back_project_to_plane([320, -2000], K, R, T, 0.0) is None
    assert floor_uv_px([320, -2000], K, R, T, 0.05) is None


def test_blob_detector_above_the_floor_needs_the_floor_and_removes_the_parallax() -> None:
    with pytest.raises(ValueError, match="needs the floor's pose"):
        BlobDetector(K, None, (0, 0, 200), (179, 40, 255), marker_height_m=0.03)
    # a white disc drawn where a point 4 cm above (0, 0.5) is seen
    p = K @ (CAM.R_plane_to_cam @ [0.0, 0.5, 0.04] + CAM.T_plane_to_cam_m)
    image = np.zeros((480, 640, 3), np.uint8)
    cv2.circle(image, (round(p[0] / p[2]), round(p[1] / p[2])), 6, (255, 255, 255), -1)
    blob = BlobDetector(K, None, (0, 0, 200), (179, 40, 255), floor=CAM, marker_height_m=0.04)
    det = blob.detect(image)
    assert det.found
    assert np.linalg.norm(det.uv_px - CAM.project([0.0, 0.5])) < 0.6  # the disc is rounded


@pytest.mark.parametrize("bad", [-0.01, float("nan"), float("inf"), 0.6, "0.1", True, None])
def test_a_bad_marker_height_is_refused_naming_it(bad) -> None:
    with pytest.raises(ValueError, match=r"--marker-height must be .*got"):
        check_marker_height_m(bad, "--marker-height")
    with pytest.raises(ValueError, match="marker height_m must be"):
        MarkerSpec(height_m=bad)
    assert check_marker_height_m(0.5) == 0.5 and check_marker_height_m(0) == 0.0


def test_a_degenerate_fit_with_an_offset_axle_is_not_found() -> None:
    """The axle offset is turned by the fit's yaw: a degenerate fit would place it up to
    twice the offset off, so the marker counts as not found (on the axle: still found)."""
    x = in_view_posture(320, 330, -2.0)
    corners = marker_corners_px(CAM, x, 0.03)
    mirrored = corners[::-1]
    offset = ArucoDetector(K, None, MarkerSpec(size_m=SIZE_M, height_m=0.03,
                                               offset_m=(0.02, 0.0)), floor=CAM)
    assert offset.locate(mirrored) == (None, None)
    assert offset.locate(corners)[0] is not None
    centred = ArucoDetector(K, None, MarkerSpec(size_m=SIZE_M, height_m=0.03,
                                                offset_m=(0.0, 0.0)), floor=CAM)
    uv, heading = centred.locate(mirrored)
    assert uv is not None and heading is None
