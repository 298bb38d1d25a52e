"""Perspective camera watching the floor plane: eq. (2), (3), (11) and (12).

Frames and conventions (see ``docs/models.md``):

* plane frame: the floor is ``z = 0``, ``z`` points up, the camera is at ``z > 0``;
* camera frame (OpenCV): ``z`` along the optical axis, ``x`` to the image right, ``y`` down;
* ``p_cam = R_plane_to_cam @ p_plane + T_plane_to_cam_m`` (eq. 3), as ``cv2.solvePnP`` returns;
* pixels ``(u, v)``: ``u`` to the right, ``v`` down, origin at the top-left image corner.

The floor-to-image map is the homography ``H = K [r1 r2 T]`` (eq. 12); its inverse gives
the floor point seen at a pixel (eq. 13).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, cast, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from flatvpc.models import homography
from flatvpc.models.checks import check_array, check_instance, check_int, check_real

FloatArray = NDArray[np.float64]
#: A homography function of ``homography``: ``(M, points) -> (image, scale, *derivatives)``.
_Image = Callable[[FloatArray, ArrayLike], tuple[FloatArray, FloatArray]]
_Image1 = Callable[[FloatArray, ArrayLike], tuple[FloatArray, FloatArray, FloatArray]]
_Image2 = Callable[[FloatArray, ArrayLike], tuple[FloatArray, FloatArray, FloatArray, FloatArray]]

_ORTHONORMAL_TOL = 1e-6
#: Smallest accepted camera height above the floor and depth of a floor point (m).
MIN_DEPTH_M = 1e-9
#: The highest marker above the floor (m) the package accepts (detector, plant, scenario).
MAX_MARKER_HEIGHT_M = 0.5


def _finite(name: str, value: ArrayLike, shape: tuple[Any, ...] | None = None, *,
            size: int | None = None) -> FloatArray:
    """``check_array``: real numbers, finite, of the given shape (or number of entries)."""
    return check_array(name, value, shape, size=size)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of eq. (2) (no skew, no distortion) and the image size.

    ``alpha_u_px``, ``alpha_v_px``: focal lengths in pixels; ``u0_px``, ``v0_px``: principal
    point; ``width_px``, ``height_px``: image size, used for the image bounds of eq. (8).
    """

    alpha_u_px: float
    alpha_v_px: float
    u0_px: float
    v0_px: float
    width_px: int = 640
    height_px: int = 480

    def __post_init__(self) -> None:
        for name in ("alpha_u_px", "alpha_v_px", "u0_px", "v0_px"):
            object.__setattr__(self, name, check_real(name, getattr(self, name)))
        for name in ("width_px", "height_px"):
            object.__setattr__(self, name, check_int(name, getattr(self, name)))
        if self.alpha_u_px <= 0 or self.alpha_v_px <= 0:
            raise ValueError(
                f"focal lengths must be > 0 px, got alpha_u={self.alpha_u_px}, "
                f"alpha_v={self.alpha_v_px}"
            )
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(
                f"image size must be > 0 px, got {self.width_px}x{self.height_px}"
            )

    @property
    def K(self) -> FloatArray:
        """3x3 intrinsic matrix."""
        return np.array(
            [
                [self.alpha_u_px, 0.0, self.u0_px],
                [0.0, self.alpha_v_px, self.v0_px],
                [0.0, 0.0, 1.0],
            ]
        )

    @classmethod
    def from_matrix(cls, K: ArrayLike, width_px: int, height_px: int) -> Intrinsics:
        """From an OpenCV/ROS 3x3 camera matrix (zero skew required)."""
        K = _finite("K", K)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got shape {K.shape}")
        scale = max(abs(K[0, 0]), abs(K[1, 1]), 1.0)
        if abs(K[0, 1]) > 1e-9 * scale:
            raise ValueError(f"K has skew {K[0, 1]}; eq. (2) has none")
        if np.any(np.abs(K[1:, 0]) > 1e-12) or abs(K[2, 1]) > 1e-12 or abs(K[2, 2] - 1.0) > 1e-12:
            raise ValueError(f"K's last row and lower triangle must be [0, 0, 1], got {K.tolist()}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                   check_int("width_px", width_px), check_int("height_px", height_px))

    def scaled(self, factor: float) -> Intrinsics:
        """The same camera with alpha_u, alpha_v, u0, v0 all multiplied by ``factor`` (> 0)."""
        factor = check_real("factor", factor, 0.0, strict_min=True)
        return replace(
            self,
            alpha_u_px=self.alpha_u_px * factor,
            alpha_v_px=self.alpha_v_px * factor,
            u0_px=self.u0_px * factor,
            v0_px=self.v0_px * factor,
        )

    @property
    def corners_px(self) -> FloatArray:
        """The four image corners (4, 2), clockwise from the top-left."""
        w, h = float(self.width_px), float(self.height_px)
        return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])


def _first_false(ok: NDArray[np.bool_]) -> int | None:
    """Flat index of the first False entry of ``ok``, or None."""
    flat = np.reshape(ok, -1)
    return None if flat.all() else int(np.argmin(flat))


def _check_rotation(R: FloatArray) -> None:
    if R.shape != (3, 3):
        raise ValueError(f"R_plane_to_cam must be 3x3, got shape {R.shape}")
    err = np.max(np.abs(R.T @ R - np.eye(3)))
    if err > _ORTHONORMAL_TOL:
        raise ValueError(f"R_plane_to_cam is not orthonormal (max |R^T R - I| = {err:.3g})")
    det = np.linalg.det(R)
    if det < 0:
        raise ValueError(f"R_plane_to_cam has det {det:.6f}; a rotation needs det = +1")


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated camera and the pose of the floor in its frame (eq. 3, 11).

    Validated on construction: ``R_plane_to_cam`` a rotation, the camera strictly above
    the floor, and some part of the image showing the floor.
    """

    intrinsics: Intrinsics
    R_plane_to_cam: FloatArray
    T_plane_to_cam_m: FloatArray
    H: FloatArray = field(init=False, repr=False)
    H_inv: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        check_instance("intrinsics", self.intrinsics, Intrinsics)
        R = _finite("R_plane_to_cam", self.R_plane_to_cam, (3, 3))
        T = _finite("T_plane_to_cam_m", self.T_plane_to_cam_m, size=3)
        _check_rotation(R)
        height = float(-(R[:, 2] @ T))
        if height <= MIN_DEPTH_M:
            where = "in" if abs(height) <= MIN_DEPTH_M else "below"
            raise ValueError(
                f"camera is {where} the floor plane (height {height:.6g} m); it must be above it"
            )
        H = self.intrinsics.K @ np.column_stack((R[:, 0], R[:, 1], T))
        H_inv = cast(FloatArray, np.linalg.inv(H))  # numpy's stubs widen to floating[Any]
        for name, arr in (("R_plane_to_cam", R), ("T_plane_to_cam_m", T), ("H", H),
                          ("H_inv", H_inv)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        scale = homography.homogeneous_image(H_inv, self.intrinsics.corners_px)[:, 2]
        if not np.any(scale > 0):
            raise ValueError(
                "the camera does not see the floor: the whole image lies above the horizon"
            )

    # ---------------------------------------------------------------- constructors
    @classmethod
    def from_pose(cls, intrinsics: Intrinsics, R_plane_to_cam: ArrayLike,
                  T_plane_to_cam_m: ArrayLike) -> Camera:
        """From the rotation and translation of eq. (3)."""
        return cls(intrinsics, _finite("R_plane_to_cam", R_plane_to_cam, (3, 3)),
                   _finite("T_plane_to_cam_m", T_plane_to_cam_m, size=3))

    @classmethod
    def from_look_at(cls, intrinsics: Intrinsics, position_m: ArrayLike,
                     look_at_m: ArrayLike, roll_rad: float = 0.0) -> Camera:
        """From the camera centre ``(x, y, z)`` in the plane frame, a floor point it looks
        at ``(x, y)`` and a roll about the optical axis: positive roll turns the sensor axes
        clockwise as seen from behind the camera, so the scene turns counter-clockwise in
        the displayed image.

        With zero roll the image's ``v`` axis points down the floor's steepest slope as
        seen by the camera (the horizon is horizontal in the image); for a camera looking
        straight down, the image's ``u`` axis is the floor's ``x`` axis.
        """
        check_instance("intrinsics", intrinsics, Intrinsics)
        C = _finite("position_m", position_m, size=3)
        target = _finite("look_at_m", look_at_m, size=2)
        roll_rad = check_real("roll_rad", roll_rad)
        if C[2] <= MIN_DEPTH_M:
            raise ValueError(f"camera is below or in the floor plane (z = {C[2]:.6g} m): "
                             "position_m must have z > 0")
        z_c = np.array([target[0], target[1], 0.0]) - C
        z_c /= np.linalg.norm(z_c)
        x_c = np.cross(z_c, [0.0, 0.0, 1.0])
        if np.linalg.norm(x_c) < 1e-9:  # looking straight down
            x_c = np.cross(z_c, [0.0, 1.0, 0.0])
        x_c /= np.linalg.norm(x_c)
        y_c = np.cross(z_c, x_c)
        c, s = np.cos(roll_rad), np.sin(roll_rad)
        x_r, y_r = c * x_c + s * y_c, -s * x_c + c * y_c
        R = np.vstack((x_r, y_r, z_c))
        return cls(intrinsics, R, -R @ C)

    @classmethod
    def from_opencv(cls, K: ArrayLike, rvec: ArrayLike, tvec: ArrayLike,
                    width_px: int, height_px: int) -> Camera:
        """From an OpenCV/ROS calibration: camera matrix ``K`` and the floor's pose as
        ``cv2.solvePnP`` returns it (Rodrigues ``rvec``, ``tvec`` in metres)."""
        intrinsics = Intrinsics.from_matrix(K, width_px, height_px)
        R: FloatArray = Rotation.from_rotvec(_finite("rvec", rvec, size=3)).as_matrix()
        return cls(intrinsics, R, _finite("tvec", tvec, size=3))

    # ---------------------------------------------------------------- geometry
    @property
    def center_m(self) -> FloatArray:
        """Camera centre in the plane frame (3,)."""
        center: FloatArray = -self.R_plane_to_cam.T @ self.T_plane_to_cam_m
        return center

    @property
    def height_m(self) -> float:
        """Height of the camera centre above the floor (m)."""
        return float(self.center_m[2])

    @property
    def horizon_line(self) -> FloatArray:
        """Coefficients ``(a, b, c)`` of the horizon ``a u + b v + c = 0`` in the image;
        the floor is where ``a u + b v + c > 0``."""
        return self.H_inv[2, :].copy()

    def with_intrinsics(self, intrinsics: Intrinsics) -> Camera:
        """The same pose with other intrinsics (e.g. a miscalibrated model)."""
        check_instance("intrinsics", intrinsics, Intrinsics)
        return Camera(intrinsics, self.R_plane_to_cam, self.T_plane_to_cam_m)

    def raised(self, height_m: float) -> Camera:
        """The camera as it sees points ``height_m`` above the floor: the plane z = h of
        the floor frame (z up, towards the camera) is this camera's floor
        (``T_h = T + h R e_z``)."""
        if height_m == 0.0:
            return self
        T = self.T_plane_to_cam_m + height_m * self.R_plane_to_cam[:, 2]
        return Camera.from_pose(self.intrinsics, self.R_plane_to_cam, T)

    def depth_m(self, xy_m: ArrayLike) -> FloatArray:
        """Depth ``z_c`` (eq. 11) of floor points (..., 2) in the camera frame."""
        xy = check_array("xy_m", xy_m, (..., 2), finite=False)
        return homography.homogeneous_image(self.H, xy)[..., 2]

    def image_and_depth(self, xy_m: FloatArray) -> tuple[FloatArray, float]:
        """Pixels (2,) and depth (eq. 11, 12) of one floor point from one product with H,
        without the checks of ``project`` and ``depth_m`` (the same numbers): the fast path
        of the simulated process, whose ``xy_m`` is its own finite float array (2,). The
        pixels are NaN unless the depth is > ``MIN_DEPTH_M`` (in front of the camera)."""
        m = homography.homogeneous_image(self.H, xy_m)
        depth = float(m[2])
        if not depth > MIN_DEPTH_M:
            return np.full(2, np.nan), depth
        uv: FloatArray = m[:2] * (1.0 / depth)
        return uv, depth

    # ---------------------------------------------------------------- projection
    def _check_front(self, xy_m: FloatArray, depth: FloatArray) -> None:
        i = _first_false(depth > MIN_DEPTH_M)
        if i is not None:
            raise ValueError(
                f"floor point {np.round(xy_m.reshape(-1, 2)[i], 6).tolist()} m is behind the "
                f"camera (depth {float(np.reshape(depth, -1)[i]):.6g} m)"
            )

    @overload
    def _through(self, forward: bool, points: ArrayLike, check: bool,
                 derivative: _Image) -> FloatArray: ...

    @overload
    def _through(self, forward: bool, points: ArrayLike, check: bool,
                 derivative: _Image1) -> tuple[FloatArray, FloatArray]: ...

    @overload
    def _through(self, forward: bool, points: ArrayLike, check: bool,
                 derivative: _Image2) -> tuple[FloatArray, FloatArray, FloatArray]: ...

    def _through(self, forward: bool, points: ArrayLike, check: bool,
                 derivative: Callable[[FloatArray, ArrayLike], tuple[FloatArray, ...]]
                 ) -> FloatArray | tuple[FloatArray, ...]:
        """``derivative(M, points)`` of the floor-to-image homography (``forward``) or of its
        inverse, with the points' checks; the scale is dropped from the result."""
        name, M, checker = (("xy_m (floor points)", self.H, self._check_front) if forward
                            else ("uv_px (pixels)", self.H_inv, self._check_floor_pixels))
        pts = _finite(name, points, (..., 2)) if check else np.asarray(points, dtype=float)
        out = derivative(M, pts)
        if check:
            checker(pts, out[1])
        return out[0] if len(out) == 2 else (out[0], *out[2:])

    def project(self, xy_m: ArrayLike, check: bool = True) -> FloatArray:
        """Eq. (12): pixels (..., 2) of floor points ``xy_m`` (..., 2).

        With ``check`` a ``ValueError`` names the first point that is not finite or lies
        behind the camera.
        """
        return self._through(True, xy_m, check, homography.apply)

    def project_jacobian(self, xy_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Pixels (..., 2) and Jacobian d(u,v)/d(x,y) (..., 2, 2) in px/m."""
        return self._through(True, xy_m, True, homography.jacobian)

    def project_derivatives(self, xy_m: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Pixels, Jacobian d(u,v)/d(x,y) (..., 2, 2) in px/m, and Hessian (..., 2, 2, 2)."""
        return self._through(True, xy_m, True, homography.derivatives)

    def _check_floor_pixels(self, uv: FloatArray, scale: FloatArray) -> None:
        i = _first_false(scale > 0)
        if i is not None:
            raise ValueError(
                f"pixel {np.round(uv.reshape(-1, 2)[i], 6).tolist()} is on or above the "
                "horizon line: no floor point is seen there"
            )

    def back_project(self, uv_px: ArrayLike, check: bool = True) -> FloatArray:
        """Eq. (13): floor points (..., 2) seen at pixels ``uv_px`` (..., 2).

        With ``check`` a ``ValueError`` names the first pixel that is not finite or is on
        or above the horizon line.
        """
        return self._through(False, uv_px, check, homography.apply)

    def back_project_jacobian(self, uv_px: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Floor points (..., 2) and Jacobian d(x,y)/d(u,v) (..., 2, 2) in m/px."""
        return self._through(False, uv_px, True, homography.jacobian)

    def back_project_derivatives(
        self, uv_px: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Floor points, Jacobian d(x,y)/d(u,v) (..., 2, 2) in m/px, Hessian (..., 2, 2, 2)."""
        return self._through(False, uv_px, True, homography.derivatives)

    def check_workspace(self, xy_min_m: ArrayLike, xy_max_m: ArrayLike) -> None:
        """Raise ``ValueError`` unless the whole floor rectangle is in front of the camera."""
        lo = _finite("xy_min_m", xy_min_m, size=2)
        hi = _finite("xy_max_m", xy_max_m, size=2)
        if np.any(hi <= lo):
            raise ValueError(f"empty workspace: min {lo.tolist()} max {hi.tolist()}")
        corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        depth = self.depth_m(corners)
        if np.any(depth <= MIN_DEPTH_M):
            raise ValueError(
                f"workspace corner {corners[int(np.argmin(depth))].tolist()} m is behind the "
                "camera"
            )

    def sees(self, xy_m: ArrayLike) -> NDArray[np.bool_]:
        """Mask (...) of floor points in front of the camera and inside the image."""
        xy = check_array("xy_m", xy_m, (..., 2), finite=False)
        uv, depth = homography.apply(self.H, xy)
        w, h = self.intrinsics.width_px, self.intrinsics.height_px
        with np.errstate(invalid="ignore"):
            return ((depth > MIN_DEPTH_M) & (uv[..., 0] >= 0) & (uv[..., 0] <= w)
                    & (uv[..., 1] >= 0) & (uv[..., 1] <= h))
