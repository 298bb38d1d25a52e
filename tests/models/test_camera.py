import numpy as np
import pytest
from hypothesis import given
from scipy.spatial.transform import Rotation

from flatvpc.models import homography
from flatvpc.models.camera import Camera, Intrinsics
from tests.numerics import fd_jacobian
from tests.strategies import camera_and_state, cameras

INTR = Intrinsics(800.0, 780.0, 320.0, 240.0)


def pinhole_eq2(cam: Camera, xy: np.ndarray) -> np.ndarray:
    """Independent eq. (2)-(3): transform the 3-D point, then divide by depth."""
    p = cam.R_plane_to_cam @ np.array([xy[0], xy[1], 0.0]) + cam.T_plane_to_cam_m
    i = cam.intrinsics
    return np.array([i.alpha_u_px * p[0] / p[2] + i.u0_px, i.alpha_v_px * p[1] / p[2] + i.v0_px])


@given(camera_and_state())
def test_projection_is_eq2_and_back_projection_inverts_it(cs):
    cam, x = cs
    uv = cam.project(x[:2])
    assert np.allclose(uv, pinhole_eq2(cam, x[:2]), rtol=1e-12, atol=1e-9)
    assert np.allclose(cam.back_project(uv), x[:2], rtol=1e-9, atol=1e-9 * cam.height_m)


@given(camera_and_state())
def test_projection_derivatives_match_finite_differences(cs):
    cam, x = cs
    _uv, J, Hq = cam.project_derivatives(x[:2])
    eps = 1e-6 * cam.height_m
    assert np.allclose(J, fd_jacobian(cam.project, x[:2], eps), rtol=1e-6, atol=1e-6 * np.abs(J).max())
    fd_H = fd_jacobian(lambda p: cam.project_derivatives(p)[1], x[:2], eps)
    depth = float(cam.depth_m(x[:2]))
    assert np.allclose(Hq, fd_H, rtol=1e-5, atol=1e-6 * np.abs(J).max() / depth)
    assert np.allclose(Hq, np.swapaxes(Hq, -1, -2))


@given(camera_and_state())
def test_back_projection_derivatives_match_finite_differences(cs):
    cam, x = cs
    uv = cam.project(x[:2])
    _, J, Hq = cam.back_project_derivatives(uv)
    assert np.allclose(J, fd_jacobian(cam.back_project, uv, 1e-4), rtol=1e-6,
                       atol=1e-7 * np.abs(J).max())
    fd_H = fd_jacobian(lambda q: cam.back_project_derivatives(q)[1], uv, 1e-4)
    depth = float(cam.depth_m(x[:2]))
    assert np.allclose(Hq, fd_H, rtol=1e-5, atol=1e-6 * np.abs(J).max() ** 2 / depth)
    # the two Jacobians are inverse matrices
    _, Jp, _ = cam.project_derivatives(x[:2])
    assert np.allclose(J @ Jp, np.eye(2), atol=1e-9)


def test_homography_derivatives_vectorised():
    rng = np.random.default_rng(1)
    M = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    P = rng.uniform(-1, 1, (3, 4, 2))
    q, m3, J, Hq = homography.derivatives(M, P)
    assert q.shape == (3, 4, 2) and m3.shape == (3, 4) and J.shape == (3, 4, 2, 2)
    assert Hq.shape == (3, 4, 2, 2, 2)
    q1, _, J1, H1 = homography.derivatives(M, P[2, 1])
    assert np.allclose(q1, q[2, 1]) and np.allclose(J1, J[2, 1]) and np.allclose(H1, Hq[2, 1])


def test_look_at_straight_down_known_pose():
    cam = Camera.from_look_at(INTR, [1.0, 2.0, 1.5], [1.0, 2.0])
    assert cam.height_m == pytest.approx(1.5)
    assert np.allclose(cam.center_m, [1.0, 2.0, 1.5])
    assert np.allclose(cam.project([1.0, 2.0]), [320.0, 240.0])
    # u along +x of the floor, 1 m at 1.5 m depth = alpha_u / 1.5 px
    assert np.allclose(cam.project([1.1, 2.0]), [320.0 + 80.0 / 1.5, 240.0])


def test_look_at_roll_rotates_image_about_principal_point():
    a = Camera.from_look_at(INTR, [0, -1, 1], [0, 0.5])
    b = Camera.from_look_at(Intrinsics(800.0, 800.0, 320.0, 240.0), [0, -1, 1], [0, 0.5],
                            roll_rad=np.pi / 2)
    assert np.allclose(a.project([0, 0.5]), [320, 240]) and np.allclose(b.project([0, 0.5]), [320, 240])
    # with zero roll the horizon is horizontal: v of the horizon does not depend on u
    a_h, b_h, _ = a.horizon_line
    assert abs(a_h) < 1e-12 * abs(b_h)


@given(cameras())
def test_opencv_constructor_round_trip(cam):
    rvec = Rotation.from_matrix(cam.R_plane_to_cam).as_rotvec()
    again = Camera.from_opencv(cam.intrinsics.K, rvec, cam.T_plane_to_cam_m, 640, 480)
    assert np.allclose(again.H, cam.H, rtol=1e-9, atol=1e-9 * np.abs(cam.H).max())
    again2 = Camera.from_pose(cam.intrinsics, cam.R_plane_to_cam, cam.T_plane_to_cam_m)
    assert np.array_equal(again2.H, cam.H)


def test_vectorised_projection():
    cam = Camera.from_look_at(INTR, [0, -1, 1], [0, 0.5], 0.3)
    P = np.random.default_rng(2).uniform(-0.3, 0.3, (5, 7, 2)) + np.array([0.0, 0.5])
    uv = cam.project(P)
    assert uv.shape == (5, 7, 2)
    assert np.allclose(uv[3, 4], pinhole_eq2(cam, P[3, 4]))
    assert np.allclose(cam.back_project(uv), P)


@given(camera_and_state())
def test_image_and_depth_is_project_and_depth_m_without_the_checks(cs):
    cam, x = cs
    uv, depth = cam.image_and_depth(x[:2])
    assert np.array_equal(uv, cam.project(x[:2])) and depth == float(cam.depth_m(x[:2]))
    assert isinstance(depth, float) and uv.shape == (2,)


def test_image_and_depth_behind_the_camera_is_nan_with_the_depth():
    cam = Camera.from_look_at(INTR, [0, 0, 1.0], [0, 2.0])  # looking along +y
    uv, depth = cam.image_and_depth(np.array([0.0, -3.0]))
    assert np.isnan(uv).all() and depth == float(cam.depth_m([0.0, -3.0])) < 0


# ------------------------------------------------------------------ bad inputs
def test_rejects_non_orthonormal_rotation():
    with pytest.raises(ValueError, match="not orthonormal"):
        Camera.from_pose(INTR, np.diag([1.0, 1.0, 1.1]), [0, 0, 1])


def test_rejects_reflection():
    with pytest.raises(ValueError, match=r"det"):
        Camera.from_pose(INTR, np.diag([1.0, 1.0, -1.0]), [0, 0, 1])


def test_rejects_camera_below_the_floor():
    # looking up from below: R = I puts the camera at z = -T_z... choose T so height < 0
    R = np.diag([1.0, -1.0, -1.0])  # camera looking straight down
    with pytest.raises(ValueError, match="below the floor"):
        Camera.from_pose(INTR, R, [0.0, 0.0, -1.0])
    with pytest.raises(ValueError, match="below or in the floor"):
        Camera.from_look_at(INTR, [0, 0, -0.5], [0, 1])


def test_rejects_camera_in_the_floor_plane():
    R = np.diag([1.0, -1.0, -1.0])
    with pytest.raises(ValueError, match="in the floor plane"):
        Camera.from_pose(INTR, R, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="below or in the floor"):
        Camera.from_look_at(INTR, [0, 0, 0.0], [0, 1])


def test_rejects_camera_that_does_not_see_the_floor():
    # above the floor but looking straight up
    with pytest.raises(ValueError, match="does not see the floor"):
        Camera.from_pose(INTR, np.diag([1.0, -1.0, -1.0]) @ np.diag([1.0, -1.0, -1.0]), [0, 0, -1.0])


def test_rejects_point_behind_the_camera():
    cam = Camera.from_look_at(INTR, [0, 0, 1.0], [0, 2.0])  # looking along +y
    with pytest.raises(ValueError, match="behind the camera"):
        cam.project([[0.0, 1.0], [0.0, -3.0]])
    with pytest.raises(ValueError, match="behind the camera"):
        cam.project_derivatives([0.0, -3.0])
    with pytest.raises(ValueError, match="behind the camera"):
        cam.check_workspace([-1, -1], [1, 3])
    cam.check_workspace([-1, 0.5], [1, 3])  # in front: no error


def test_rejects_pixel_above_the_horizon():
    cam = Camera.from_look_at(INTR, [0, 0, 1.0], [0, 5.0])  # horizon at v = 240 - 780 * 0.2
    _a, b, c = cam.horizon_line
    v_h = -c / b
    assert 0 < v_h < 240
    with pytest.raises(ValueError, match="horizon"):
        cam.back_project([[320.0, 300.0], [320.0, v_h - 5.0]])
    with pytest.raises(ValueError, match="horizon"):
        cam.back_project([320.0, v_h])
    with pytest.raises(ValueError, match="horizon"):
        cam.back_project_derivatives([100.0, v_h - 1.0])
    assert np.all(np.isfinite(cam.back_project([320.0, v_h + 1.0])))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"alpha_u_px": -1.0}, "focal"),
        ({"alpha_v_px": 0.0}, "focal"),
        ({"u0_px": float("nan")}, "finite"),
        ({"width_px": 0}, "image size"),
    ],
)
def test_rejects_bad_intrinsics(kwargs, match):
    base = {"alpha_u_px": 800.0, "alpha_v_px": 800.0, "u0_px": 320.0, "v0_px": 240.0}
    with pytest.raises(ValueError, match=match):
        Intrinsics(**(base | kwargs))


def test_rejects_bad_camera_matrix():
    K = INTR.K.copy()
    K[0, 1] = 5.0
    with pytest.raises(ValueError, match="skew"):
        Intrinsics.from_matrix(K, 640, 480)
    with pytest.raises(ValueError, match="3x3"):
        Intrinsics.from_matrix(np.eye(2), 640, 480)


def test_rejects_non_finite_points_and_pixels():
    cam = Camera.from_look_at(INTR, [0, 0, 1.0], [0, 0])
    with pytest.raises(ValueError, match="finite"):
        cam.project([np.nan, 0.0])
    with pytest.raises(ValueError, match="finite"):
        cam.back_project([np.inf, 0.0])


def test_intrinsics_scaled_and_sees():
    s = INTR.scaled(1.2)
    assert (s.alpha_u_px, s.alpha_v_px, s.u0_px, s.v0_px) == pytest.approx((960, 936, 384, 288))
    cam = Camera.from_look_at(INTR, [0, 0, 1.0], [0, 0])
    assert cam.sees([[0, 0], [5, 5]]).tolist() == [True, False]
    assert cam.with_intrinsics(s).intrinsics == s


def test_homography_directional_matches_full_derivatives():
    rng = np.random.default_rng(4)
    M = np.eye(3) + 0.2 * rng.standard_normal((3, 3))
    P = rng.uniform(-1, 1, (6, 2))
    dP = rng.standard_normal((6, 2))
    q, m3, J, Hq = homography.derivatives(M, P)
    q2, m32, J2, Jdp, N = homography.directional(M, P, dP)
    assert np.allclose(q2, q) and np.allclose(m32, m3) and np.allclose(J2, J)
    assert np.allclose(Jdp, np.einsum("jab,jb->ja", J, dP))
    assert np.allclose(N, np.einsum("jiab,jb->jia", Hq, dP))
