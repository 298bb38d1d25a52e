"""Vision: frame sources, a synthetic camera and the detectors of the robot's image point.

The controller needs, each period, the image point of the robot: the projection by the
ideal pinhole model of eq. (2) (no lens distortion) of the middle of the wheel axle *on the
floor*. The robot carries a square ArUco marker lying flat on top of it; the detector finds
the marker's corners, locates the marker (``cv2.solvePnP`` with the lens distortion, or,
given the floor's pose, the corner rays met with the marker's plane), moves from the marker
centre down to the axle middle on the floor and projects that point with ``K`` only.

Frames follow ``flatvpc.models.camera``: floor ``z = 0``, ``z`` up; OpenCV camera frame;
``p_cam = R_plane_to_cam p + T``. Marker frame: ``x`` along the robot's heading, ``y`` to
its left, ``z`` up; ArUco corner order (top-left, top-right, bottom-right, bottom-left of
the printed marker) is ``(-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2)`` in it, the
order ``cv2.SOLVEPNP_IPPE_SQUARE`` expects. So the printed marker is mounted with its top
edge towards the robot's left and its left-to-right direction (top-left -> top-right
corner) along the robot's forward axis: the robot's heading ``theta`` (the posture's, eq.
1, in the floor frame) is the angle of the marker's ``x`` axis from the floor's ``x``.

Marker height: a marker ``h`` above the floor is seen through the plane ``z = h``. A pixel
of it, back-projected onto that plane (the inverse of eq. 2 on the plane ``z = h``: the
floor camera moved by ``h`` along the floor's normal, ``T_h = T + h R e_z``), gives the
point above the floor point, which eq. 2 then projects (``floor_uv_px``). Without it the
image point is the marker's, off the floor point's by the parallax (about ``h f / depth``
times the off-axis angle: several pixels at 3 cm).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtri

from flatvpc.models.camera import MAX_MARKER_HEIGHT_M, Camera
from flatvpc.types import FloatArray, Px2, PxN2

if TYPE_CHECKING:
    from cv2.typing import MatLike

#: An 8-bit image: (H, W, 3) BGR or (H, W) grey.
Image = NDArray[np.uint8]
#: A float32 image plane (the remap maps, the supersampled drawing buffers).
Plane32 = NDArray[np.float32]

#: Convergence of the iterative undistortion (the default runs 5 iterations, not enough
#: towards the image corners with strong distortion).
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-8)
_DIST_SIZES = (4, 5, 8, 12, 14)


def _f64(mat: MatLike) -> FloatArray:
    """An OpenCV result as float64 (no copy when it is already: the results of float64
    inputs), typed as such; cv2's stubs type every result as any numeric array."""
    return np.asarray(mat, dtype=np.float64)


def _u8(mat: MatLike) -> Image:
    """An OpenCV result of 8-bit images (uint8 too: no copy), typed as such."""
    return np.asarray(mat, dtype=np.uint8)


# ----------------------------------------------------------------------------- frames
@dataclass(frozen=True, eq=False)
class Frame:
    """One camera image and its capture time."""

    image: Image  # (H, W, 3) uint8 BGR
    t_s: float  # time.monotonic() at capture


class FrameSource(Protocol):
    """Where frames come from; ``grab`` returns None when there is none (end, read failure)."""

    def grab(self) -> Frame | None: ...

    def close(self) -> None: ...


class VideoSource:
    """Frames from ``cv2.VideoCapture``: a device index, a video file or a stream URL."""

    def __init__(self, source: int | str | Path) -> None:
        src = str(source) if isinstance(source, Path) else source
        self._cap = cv2.VideoCapture(src)
        if not self._cap.isOpened():
            self._cap.release()
            raise ValueError(f"cannot open video source {source}")
        self.source = source

    def grab(self) -> Frame | None:
        ok, image = self._cap.read()
        t = time.monotonic()
        if not ok or image is None:
            return None
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        return Frame(_u8(image), t)

    def close(self) -> None:
        self._cap.release()

    def __enter__(self) -> VideoSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FolderSource:
    """The images of a folder matching ``pattern``, in sorted file-name order, then None."""

    def __init__(self, folder: str | Path, pattern: str = "*.png") -> None:
        folder = Path(folder)
        if not folder.is_dir():
            raise ValueError(f"{folder} is not a folder")
        self.paths = sorted(p for p in folder.glob(pattern) if p.is_file())
        if not self.paths:
            raise ValueError(f"no images matching {pattern!r} in {folder}")
        self._next = 0

    def grab(self) -> Frame | None:
        if self._next >= len(self.paths):
            return None
        path = self.paths[self._next]
        self._next += 1
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        t = time.monotonic()
        return None if image is None else Frame(_u8(image), t)

    def close(self) -> None:
        self._next = len(self.paths)


# ----------------------------------------------------------------------------- marker
def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined ArUco dictionary called ``name`` (e.g. ``"DICT_4X4_50"``)."""
    if not (isinstance(name, str) and name.startswith("DICT_") and hasattr(cv2.aruco, name)):
        raise ValueError(f"unknown ArUco dictionary {name!r} (e.g. 'DICT_4X4_50')")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def check_marker_height_m(value: float, name: str = "marker_height_m") -> float:
    """``value`` as a float if finite and in ``[0, MAX_MARKER_HEIGHT_M]`` m, else a
    ``ValueError`` naming ``name`` (the option or key it came from)."""
    if isinstance(value, str | bool | bytes):
        raise ValueError(f"{name} must be a number of metres, got {value!r}")
    try:
        h = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number of metres, got {value!r}") from None
    if not (np.isfinite(h) and 0.0 <= h <= MAX_MARKER_HEIGHT_M):
        raise ValueError(f"{name} must be >= 0 and <= {MAX_MARKER_HEIGHT_M:g} m (finite), "
                         f"got {value!r}")
    return h


def _check_marker_id(dictionary: str, marker_id: int) -> None:
    n = aruco_dictionary(dictionary).bytesList.shape[0]
    if not (isinstance(marker_id, int | np.integer) and 0 <= marker_id < n):
        raise ValueError(f"marker_id must be an integer in [0, {n - 1}] for {dictionary}, "
                         f"got {marker_id}")


@dataclass(frozen=True)
class MarkerSpec:
    """The square marker on the robot: it lies flat, facing up, ``height_m`` above the
    floor, its centre at ``offset_m`` (x forward, y left, robot frame, m) from the axle
    middle; ``size_m`` is the side of its black square (the white quiet zone is extra)."""

    dictionary: str = "DICT_4X4_50"
    marker_id: int = 0
    size_m: float = 0.04
    height_m: float = 0.03
    offset_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        _check_marker_id(self.dictionary, self.marker_id)
        if not (np.isfinite(self.size_m) and self.size_m > 0):
            raise ValueError(f"marker size_m must be > 0, got {self.size_m}")
        object.__setattr__(self, "height_m",
                           check_marker_height_m(self.height_m, "marker height_m"))
        off = np.asarray(self.offset_m, dtype=float)
        if off.shape != (2,) or not np.isfinite(off).all():
            raise ValueError(f"marker offset_m must be two finite numbers, got {self.offset_m}")
        object.__setattr__(self, "offset_m", (float(off[0]), float(off[1])))

    @property
    def axle_in_marker_m(self) -> FloatArray:
        """The axle middle on the floor in the marker frame (3,)."""
        return np.array([-self.offset_m[0], -self.offset_m[1], -self.height_m])


def marker_object_points(size_m: float) -> FloatArray:
    """The marker's corners (4, 3) in its frame, in ArUco / IPPE_SQUARE order."""
    h = 0.5 * size_m
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def marker_texture(dictionary: str, marker_id: int, cell_px: int = 16,
                   quiet_cells: int = 1) -> Image:
    """Printable marker image (uint8 grey, square): the black-bordered ArUco marker of
    ``cell_px`` pixels per bit with a white quiet zone of ``quiet_cells`` bits around it."""
    _check_marker_id(dictionary, marker_id)
    d = aruco_dictionary(dictionary)
    cells = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, int(marker_id), cells * cell_px, borderBits=1)
    q = quiet_cells * cell_px
    return _u8(cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255))


def _check_K(K: ArrayLike) -> FloatArray:
    M = np.asarray(K, dtype=np.float64)
    if M.shape != (3, 3) or not np.isfinite(M).all():
        raise ValueError(f"K must be a finite 3x3 matrix, got shape {M.shape}")
    return M


def _check_dist(dist: ArrayLike | None) -> FloatArray | None:
    """Distortion coefficients in OpenCV order, or None when absent or all zero."""
    if dist is None:
        return None
    d = np.asarray(dist, dtype=np.float64).reshape(-1)
    if d.size == 0:
        return None
    if d.size not in _DIST_SIZES or not np.isfinite(d).all():
        raise ValueError(f"distortion coefficients must be 4, 5, 8, 12 or 14 finite numbers, "
                         f"got {d.size}")
    return None if not d.any() else d


# ----------------------------------------------------------------------------- rendering
class _Lens:
    """The (possibly distorted) image and an ideal pinhole canvas, with the same ``K`` up to
    a shift, large enough to hold every pixel the distorted image looks at.

    ``maps`` (``map_x``, ``map_y``, each (H, W)): canvas coordinates seen by each image pixel
    (None when there is no distortion: the canvas is then the image itself).
    """

    def __init__(self, K: FloatArray, dist: FloatArray | None, width: int, height: int) -> None:
        self.K, self.dist, self.width, self.height = K, dist, width, height
        self.maps: tuple[Plane32, Plane32] | None = None
        self.origin: FloatArray = np.zeros(2)
        self.canvas_size = (width, height)
        if dist is None:
            return
        u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
        uv = np.stack((u.ravel(), v.ravel()), axis=1)
        ideal = _f64(cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, P=K,
                                         criteria=UNDISTORT_CRITERIA)).reshape(-1, 2)
        back = _distort(ideal, K, dist)
        if not np.isfinite(ideal).all() or np.abs(back - uv).max() > 1e-3:
            raise ValueError("the distortion coefficients cannot be inverted over the image")
        lo = np.floor(ideal.min(axis=0)) - 3
        hi = np.ceil(ideal.max(axis=0)) + 3
        size = hi - lo
        if size[0] > 4 * width or size[1] > 4 * height:
            raise ValueError("the distortion is too strong: the image sees more than 4 times "
                             "its ideal field of view")
        self.origin = lo
        self.canvas_size = (int(size[0]), int(size[1]))
        self.maps = ((ideal[:, 0] - lo[0]).reshape(height, width).astype(np.float32),
                     (ideal[:, 1] - lo[1]).reshape(height, width).astype(np.float32))

    def canvas_px(self, p_cam: FloatArray) -> FloatArray:
        """Ideal pinhole pixels (N, 2) of camera-frame points (N, 3), in canvas coordinates."""
        q = p_cam @ self.K.T
        return q[:, :2] / q[:, 2:3] - self.origin

    def image_px(self, p_cam: FloatArray) -> FloatArray:
        """Pixels (N, 2) of camera-frame points (N, 3) in the (distorted) image."""
        if self.dist is None:
            return self.canvas_px(p_cam)
        zero = np.zeros(3)
        return _f64(cv2.projectPoints(p_cam.reshape(-1, 1, 3), zero, zero, self.K,
                                      self.dist)[0]).reshape(-1, 2)

    def to_image(self, canvas: Image) -> Image:
        """The image seen through the lens of a whole canvas."""
        if self.maps is None:
            return canvas.copy()
        map_x, map_y = self.maps
        return _u8(cv2.remap(canvas, map_x, map_y, cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE))


def _distort(ideal_px: FloatArray, K: FloatArray, dist: FloatArray) -> FloatArray:
    rays = np.column_stack((ideal_px, np.ones(len(ideal_px)))) @ np.linalg.inv(K).T
    zero = np.zeros(3)
    return _f64(cv2.projectPoints(rays.reshape(-1, 1, 3), zero, zero, K, dist)[0]).reshape(-1, 2)


def _texture_corners(texture: Image) -> Plane32:
    """Outer corners of a texture in pixel coordinates (pixel centres at integers), in
    top-left, top-right, bottom-right, bottom-left order."""
    h, w = texture.shape[:2]
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]],
                    dtype=np.float32)


@dataclass(frozen=True)
class _Box:
    """A rectangle of pixels, columns ``[x0, x1)``, rows ``[y0, y1)``."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def width(self) -> int:
        return self.x1 - self.x0

    @property
    def height(self) -> int:
        return self.y1 - self.y0


def _composite(lens: _Lens, floor_canvas: Image, out: Image,
               hull_cam: FloatArray | None, hull_grey: float,
               squares: Sequence[tuple[Image, FloatArray]], supersample: int) -> None:
    """Draw, anti-aliased, a dark convex silhouette and textured 3-D squares over ``out``.

    ``hull_cam`` (N, 3): camera-frame points whose projections' convex hull is filled with
    ``hull_grey``; ``squares``: (texture, its corners (4, 3) in the camera frame, texture
    order). Only the region the robot covers is redrawn: the scene is drawn in the ideal
    canvas at ``supersample`` times the resolution, area-averaged, blended over the floor
    canvas and seen through the lens.
    """
    t = np.linspace(0.0, 1.0, 9, endpoint=False)[:, None, None]  # edges bend through a lens
    edges = [(c + t * (np.roll(c, -1, axis=0) - c)).reshape(-1, 3) for _, c in squares]
    p_cam = np.concatenate(([] if hull_cam is None else [hull_cam]) + edges)
    if np.any(p_cam[:, 2] <= 1e-6):
        raise ValueError("part of the robot is behind the camera")
    boxes = _redrawn_boxes(lens, lens.image_px(p_cam))
    if boxes is None:
        return  # out of view
    image_box, canvas_box = boxes
    grey, alpha = _draw_supersampled(lens, canvas_box, hull_cam, hull_grey, squares, supersample)
    cb = canvas_box
    patch = floor_canvas[cb.y0:cb.y1, cb.x0:cb.x1].astype(np.float32)
    patch = patch * (1.0 - alpha[..., None]) + grey[..., None]
    _paste(lens, out, patch, image_box, canvas_box)


def _redrawn_boxes(lens: _Lens, img_px: FloatArray) -> tuple[_Box, _Box] | None:
    """The image pixels around the points ``img_px`` (N, 2), in the image, and the canvas
    pixels they see through the lens; None when none of them is in the image."""
    x0, y0 = np.floor(img_px.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(img_px.max(axis=0)).astype(int) + 3
    image = _Box(max(int(x0), 0), max(int(y0), 0), min(int(x1), lens.width),
                 min(int(y1), lens.height))
    if image.width <= 0 or image.height <= 0:
        return None
    if lens.maps is None:
        return image, image
    mx, my = (m[image.y0:image.y1, image.x0:image.x1] for m in lens.maps)
    cw, ch = lens.canvas_size
    canvas = _Box(max(int(np.floor(mx.min())) - 2, 0), max(int(np.floor(my.min())) - 2, 0),
                  min(int(np.ceil(mx.max())) + 3, cw), min(int(np.ceil(my.max())) + 3, ch))
    return image, canvas


def _draw_supersampled(lens: _Lens, box: _Box, hull_cam: FloatArray | None, hull_grey: float,
                       squares: Sequence[tuple[Image, FloatArray]], s: int
                       ) -> tuple[NDArray[np.floating[Any]], NDArray[np.floating[Any]]]:
    """Grey level and coverage (alpha) over the canvas ``box`` of the silhouette and the
    squares (see ``_composite``), drawn at ``s`` times the resolution and area-averaged."""
    pw, ph = box.width, box.height
    shift = np.array([box.x0, box.y0], dtype=np.float64)

    def to_ss(p: FloatArray) -> FloatArray:  # canvas pixel -> supersampled patch pixel
        return s * (lens.canvas_px(p) - shift) + 0.5 * (s - 1)

    grey: NDArray[np.floating[Any]] = np.zeros((ph * s, pw * s), np.float32)
    alpha: NDArray[np.floating[Any]] = np.zeros_like(grey)
    if hull_cam is not None:
        hull = cv2.convexHull(np.round(to_ss(hull_cam) * 16).astype(np.int32))
        cv2.fillConvexPoly(grey, hull, float(hull_grey), cv2.LINE_8, 4)
        cv2.fillConvexPoly(alpha, hull, 1.0, cv2.LINE_8, 4)
    for texture, corners_cam in squares:
        M = cv2.getPerspectiveTransform(_texture_corners(texture),
                                        to_ss(corners_cam).astype(np.float32))
        tex = cv2.warpPerspective(texture.astype(np.float32), M, (pw * s, ph * s),
                                  flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        cover = cv2.warpPerspective(np.ones(texture.shape[:2], np.float32), M, (pw * s, ph * s),
                                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        grey = grey * (1.0 - cover) + tex  # tex is already weighted by its coverage
        alpha = alpha * (1.0 - cover) + cover
    if s > 1:
        grey = np.asarray(cv2.resize(grey, (pw, ph), interpolation=cv2.INTER_AREA))
        alpha = np.asarray(cv2.resize(alpha, (pw, ph), interpolation=cv2.INTER_AREA))
    return grey, alpha


def _paste(lens: _Lens, out: Image, patch: NDArray[np.floating[Any]], image_box: _Box,
           canvas_box: _Box) -> None:
    """The canvas ``patch`` (over ``canvas_box``) seen through the lens, rounded into ``out``
    over ``image_box``."""
    ib = image_box
    seen = patch
    if lens.maps is not None:
        map_x, map_y = lens.maps
        seen = np.asarray(cv2.remap(patch, map_x[ib.y0:ib.y1, ib.x0:ib.x1] - canvas_box.x0,
                                    map_y[ib.y0:ib.y1, ib.x0:ib.x1] - canvas_box.y0,
                                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
    out[ib.y0:ib.y1, ib.x0:ib.x1] = np.clip(seen + 0.5, 0, 255).astype(np.uint8)


def _floor_canvas(camera: Camera, lens: _Lens, period_m: float = 0.25) -> Image:
    """A light floor (BGR uint8) over the ideal canvas: smooth tiles of shade and a gentle
    gradient (no sharp edges: no marker candidates for the detector); the part above the
    horizon is a flat grey wall."""
    cw, ch = lens.canvas_size
    u, v = np.meshgrid(np.arange(cw, dtype=float) + lens.origin[0],
                       np.arange(ch, dtype=float) + lens.origin[1])
    q = np.stack((u, v, np.ones_like(u)), axis=-1) @ camera.H_inv.T
    floor = q[..., 2] > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(floor, q[..., 0] / q[..., 2], 0.0)
        y = np.where(floor, q[..., 1] / q[..., 2], 0.0)
    k = 2.0 * np.pi / period_m
    shade = 185.0 + 15.0 * np.sin(k * x) * np.sin(k * y) + 10.0 * np.tanh(x)
    img = np.empty((ch, cw, 3), np.float32)
    img[..., 0] = shade - 8.0
    img[..., 1] = shade
    img[..., 2] = shade + 8.0
    img[~floor] = (110.0, 110.0, 110.0)
    floor_image: Image = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return floor_image


def _marker_corners_floor(center_xyz_m: FloatArray, yaw_rad: float, half_m: float) -> FloatArray:
    """Corners (4, 3), texture order, of a horizontal square facing up, in the floor frame."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    local = np.array([[-half_m, half_m], [half_m, half_m], [half_m, -half_m], [-half_m, -half_m]])
    xy = local @ np.array([[c, s], [-s, c]]) + center_xyz_m[:2]
    return np.column_stack((xy, np.full(4, center_xyz_m[2])))


class SyntheticRenderer:
    """What the true camera sees: a textured floor, the robot (a dark cylinder of radius
    ``body_radius_m`` up to the marker's height) and its ArUco marker on top.

    ``dist_coeffs`` (OpenCV order) distorts the image; ``noise_std`` adds Gaussian noise
    of that standard deviation (grey levels, the same on the three channels, independent
    from pixel to pixel and frame to frame) drawn from ``rng``. The floor, the lens
    maps and the marker texture are precomputed and only the robot's few dozen pixels are
    redrawn (``supersample`` x ``supersample`` samples per pixel): a 640x480 frame takes
    about 0.6 ms, 2 ms with noise (``tests/realtime/test_vision.py`` prints it).
    """

    def __init__(self, camera: Camera, marker: MarkerSpec, dist_coeffs: ArrayLike | None = None,
                 noise_std: float = 0.0, rng: np.random.Generator | None = None,
                 body_radius_m: float = 0.035, supersample: int = 4) -> None:
        if not (np.isfinite(noise_std) and noise_std >= 0):
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        if not (np.isfinite(body_radius_m) and body_radius_m > 0):
            raise ValueError(f"body_radius_m must be > 0, got {body_radius_m}")
        if not (isinstance(supersample, int) and 1 <= supersample <= 8):
            raise ValueError(f"supersample must be an integer in [1, 8], got {supersample}")
        if noise_std > 0 and rng is None:
            raise ValueError("noise_std > 0 needs a numpy Generator rng")
        self.camera, self.marker = camera, marker
        self.noise_std, self.rng = float(noise_std), rng
        self.body_radius_m, self.supersample = float(body_radius_m), supersample
        intr = camera.intrinsics
        self.dist_coeffs = _check_dist(dist_coeffs)
        self._lens = _Lens(intr.K, self.dist_coeffs, intr.width_px, intr.height_px)
        self._floor_canvas = _floor_canvas(camera, self._lens)
        self.floor_image = self._lens.to_image(self._floor_canvas)
        self.floor_image.setflags(write=False)
        self._texture = marker_texture(marker.dictionary, marker.marker_id)
        cells = aruco_dictionary(marker.dictionary).markerSize + 2
        self._half_m = 0.5 * marker.size_m * (cells + 2) / cells  # with the quiet zone
        angles = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
        self._circle = body_radius_m * np.column_stack((np.cos(angles), np.sin(angles)))
        # Gaussian noise by inverse CDF of 16-bit uniforms (tails cut at 4.3 sigma): 4x
        # faster than rng.standard_normal for a whole frame
        self._noise_lut = None if noise_std == 0 else (
            noise_std * ndtri((np.arange(65536) + 0.5) / 65536)).astype(np.float32)

    def _to_cam(self, p_m: FloatArray) -> FloatArray:
        return p_m @ self.camera.R_plane_to_cam.T + self.camera.T_plane_to_cam_m

    def render(self, x_m_rad: ArrayLike, hide_marker: bool = False) -> Image:
        """The (H, W, 3) uint8 BGR image of the robot at posture ``(x, y, theta)`` (m, rad);
        ``hide_marker`` draws the robot without its marker (occlusion)."""
        x, y, th = (float(a) for a in np.asarray(x_m_rad, dtype=float).reshape(3))
        h = self.marker.height_m
        ring = self._circle + np.array([x, y])
        body = np.vstack((np.column_stack((ring, np.zeros(len(ring)))),
                          np.column_stack((ring, np.full(len(ring), h)))))
        squares: list[tuple[Image, FloatArray]] = []
        if not hide_marker:
            c, s = np.cos(th), np.sin(th)
            ox, oy = self.marker.offset_m
            centre = np.array([x + c * ox - s * oy, y + s * ox + c * oy, h])
            corners = _marker_corners_floor(centre, th, self._half_m)
            squares.append((self._texture, self._to_cam(corners)))
        out = self.floor_image.copy()
        _composite(self._lens, self._floor_canvas, out, self._to_cam(body), 40.0, squares,
                   self.supersample)
        return self._add_noise(out)

    def _add_noise(self, image: Image) -> Image:
        if self._noise_lut is None:
            return image
        assert self.rng is not None
        idx = self.rng.integers(0, self._noise_lut.size, image.shape[:2], dtype=np.uint16)
        noise = cv2.cvtColor(np.take(self._noise_lut, idx), cv2.COLOR_GRAY2BGR)
        return _u8(cv2.add(image, noise, dtype=cv2.CV_8U))  # rounded and saturated


def render_marker_on_floor(camera: Camera, size_m: float, pose_m_rad: ArrayLike = (0.0, 0.0, 0.0),
                           dictionary: str = "DICT_4X4_50", marker_id: int = 0,
                           dist_coeffs: ArrayLike | None = None, background: int = 128,
                           supersample: int = 4, height_m: float = 0.0) -> Image:
    """The (H, W, 3) uint8 image of only a marker (black square of side ``size_m``, with a
    one-bit white quiet zone) lying flat, facing up, ``height_m`` above the floor, its centre
    above ``(x, y)`` and its ``x`` axis at ``yaw`` (``pose_m_rad``), over a uniform
    ``background`` grey.

    With pose ``(0, 0, 0)`` and height 0 the marker frame is the floor frame (plane
    calibration).
    """
    if not (np.isfinite(size_m) and size_m > 0):
        raise ValueError(f"marker size_m must be > 0, got {size_m}")
    height_m = check_marker_height_m(height_m, "height_m")
    x, y, yaw = (float(a) for a in np.asarray(pose_m_rad, dtype=float).reshape(3))
    intr = camera.intrinsics
    lens = _Lens(intr.K, _check_dist(dist_coeffs), intr.width_px, intr.height_px)
    cells = aruco_dictionary(dictionary).markerSize + 2
    corners = _marker_corners_floor(np.array([x, y, height_m]), yaw,
                                    0.5 * size_m * (cells + 2) / cells)
    corners_cam = corners @ camera.R_plane_to_cam.T + camera.T_plane_to_cam_m
    if np.any(corners_cam[:, 2] <= 1e-6):
        raise ValueError("the marker is behind the camera")
    # texture cells about as large as the supersampled image's, for a sharp warp
    span = np.ptp(lens.canvas_px(corners_cam), axis=0).max() * supersample / (cells + 2)
    texture = marker_texture(dictionary, marker_id, cell_px=int(np.clip(np.ceil(span), 8, 256)))
    cw, ch = lens.canvas_size
    canvas = np.full((ch, cw, 3), background, np.uint8)
    out = lens.to_image(canvas)
    _composite(lens, canvas, out, None, 0.0, [(texture, corners_cam)], supersample)
    return out


def chessboard_texture(cols: int, rows: int, cell_px: int) -> Image:
    """A chessboard of ``cols`` x ``rows`` inner corners ((cols + 1) x (rows + 1) squares)
    with a white margin of one square, a (H, W) uint8 grey texture."""
    i, j = np.meshgrid(np.arange(cols + 3), np.arange(rows + 3))
    inside = (i >= 1) & (i <= cols + 1) & (j >= 1) & (j <= rows + 1)
    cells = np.where(inside & ((i + j) % 2 == 0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(np.kron(cells, np.ones((cell_px, cell_px), np.uint8)))


def render_chessboard_on_floor(camera: Camera, cols: int, rows: int, square_m: float,
                               dist_coeffs: ArrayLike | None = None, background: int = 128,
                               supersample: int = 4) -> Image:
    """The (H, W, 3) uint8 image of a chessboard (``cols`` x ``rows`` inner corners of
    pitch ``square_m``, white margin included) lying on the floor, centred on its origin,
    its rows along the floor's ``x``: synthetic views for camera calibration."""
    if not (np.isfinite(square_m) and square_m > 0):
        raise ValueError(f"square_m must be > 0, got {square_m}")
    intr = camera.intrinsics
    lens = _Lens(intr.K, _check_dist(dist_coeffs), intr.width_px, intr.height_px)
    hx, hy = 0.5 * square_m * (cols + 3), 0.5 * square_m * (rows + 3)
    corners = np.array([[-hx, hy, 0.0], [hx, hy, 0.0], [hx, -hy, 0.0], [-hx, -hy, 0.0]])
    corners_cam = corners @ camera.R_plane_to_cam.T + camera.T_plane_to_cam_m
    if np.any(corners_cam[:, 2] <= 1e-6):
        raise ValueError("the chessboard is behind the camera")
    span = np.ptp(lens.canvas_px(corners_cam), axis=0).max() * supersample / (cols + 3)
    texture = chessboard_texture(cols, rows, int(np.clip(np.ceil(span), 8, 128)))
    cw, ch = lens.canvas_size
    canvas = np.full((ch, cw, 3), background, np.uint8)
    out = lens.to_image(canvas)
    _composite(lens, canvas, out, None, 0.0, [(texture, corners_cam)], supersample)
    return out


# ----------------------------------------------------------------------------- detection
@dataclass(frozen=True, eq=False)
class Detection:
    """The robot's image point in one frame."""

    uv_px: Px2 | None  # (2,) axle middle on the floor, ideal pinhole pixels (eq. 2)
    found: bool
    detect_s: float  # time the detection took (s)
    corners_px: PxN2 | None = None  # (4, 2) marker corners as detected (distorted image)
    # the robot's heading on the floor (rad, in (-pi, pi]; the posture's theta, eq. 1, in the
    # floor frame of the detector's floor pose): None when not found, not measured (no
    # floor pose) or degenerate (the corners on the marker's plane are not its square)
    heading_rad: float | None = None


def aruco_detector(dictionary: str) -> cv2.aruco.ArucoDetector:
    """``cv2.aruco.ArucoDetector`` for ``dictionary`` with sub-pixel corner refinement and
    8 pixels per bit when reading the marker's bits (small markers)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.perspectiveRemovePixelPerCell = 8
    return cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)


def find_marker(detector: cv2.aruco.ArucoDetector, image: Image, marker_id: int,
                upscale: int = 1) -> PxN2 | None:
    """Corners (4, 2) of the largest marker ``marker_id`` in ``image``, or None; with
    ``upscale`` > 1 the detection runs on the image enlarged that many times (bicubic),
    which finds markers of only a few pixels per bit."""
    grey: MatLike = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    if upscale > 1:
        grey = cv2.resize(grey, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
    corners, ids, _ = detector.detectMarkers(grey)
    if ids is None:
        return None
    best: PxN2 | None = None
    best_area = 0.0
    for found, i in zip(corners, ids.reshape(-1), strict=True):
        if int(i) != marker_id:
            continue
        c = (_f64(found).reshape(4, 2) + 0.5) / upscale - 0.5  # pixel centres at integers
        area = abs(float(cv2.contourArea(c.astype(np.float32))))
        if area > best_area:
            best, best_area = c, area
    return best


def marker_pose(corners_px: FloatArray, size_m: float, K: FloatArray,
                dist: FloatArray | None) -> tuple[FloatArray, FloatArray]:
    """Marker pose ``(rvec, tvec)`` (3,), (3,) (marker frame -> camera frame) from its
    corners: ``cv2.solvePnP`` IPPE_SQUARE then ``cv2.solvePnPRefineLM``."""
    obj = marker_object_points(size_m)
    img = np.asarray(corners_px, dtype=float).reshape(4, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise ValueError("cv2.solvePnP found no marker pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    return _f64(rvec).reshape(3), _f64(tvec).reshape(3)


def back_project_to_plane(ideal_px: ArrayLike, K: FloatArray, R_plane_to_cam: FloatArray,
                          T_plane_to_cam_m: FloatArray, plane_height_m: float
                          ) -> FloatArray | None:
    """Floor-frame points (N, 3) on the plane ``z = plane_height_m`` seen at the ideal
    pinhole pixels ``ideal_px`` (N, 2): eq. (2) inverted on that plane (each pixel's ray
    ``R^T K^-1 (u, v, 1)`` from the camera centre ``-R^T T`` met with the plane). None when
    a ray misses the plane (parallel to it, or meeting it behind the camera)."""
    uv = np.asarray(ideal_px, dtype=np.float64).reshape(-1, 2)
    rays = np.column_stack((uv, np.ones(len(uv)))) @ np.linalg.inv(K).T @ R_plane_to_cam
    centre = -R_plane_to_cam.T @ T_plane_to_cam_m
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (plane_height_m - centre[2]) / rays[:, 2]
    if not (np.all(np.isfinite(s)) and np.all(s > 0)):
        return None
    points: FloatArray = centre + s[:, None] * rays
    return points


def floor_uv_px(marker_uv_px: ArrayLike, K: FloatArray, R_plane_to_cam: FloatArray,
                T_plane_to_cam_m: FloatArray, marker_height_m: float) -> Px2 | None:
    """The ideal pinhole pixel (eq. 2) of the floor point below the point seen at
    ``marker_uv_px`` (ideal pixels) on the plane ``z = marker_height_m``: the parallax of
    a marker above the floor removed. The pixel itself when the height is 0; None when
    its ray misses that plane or the floor point is behind the camera."""
    uv = np.asarray(marker_uv_px, dtype=np.float64).reshape(2)
    if marker_height_m == 0.0:
        return uv.copy()
    p = back_project_to_plane(uv, K, R_plane_to_cam, T_plane_to_cam_m, marker_height_m)
    if p is None:
        return None
    q = K @ (R_plane_to_cam @ np.array([p[0, 0], p[0, 1], 0.0]) + T_plane_to_cam_m)
    if q[2] <= 1e-9:
        return None
    floor_px: Px2 = q[:2] / q[2]
    return floor_px


#: The similarity fit of the corners on the marker's plane onto the marker's square is
#: degenerate (no heading) outside these scales, or beyond this residual (share of the
#: half diagonal): collapsed corners, a mirrored order, a quadrilateral that is no square.
SQUARE_SCALE_RANGE = (0.5, 2.0)
SQUARE_MAX_RESIDUAL = 0.3


def square_on_plane(corners_xy_m: ArrayLike, size_m: float) -> tuple[FloatArray, float, bool]:
    """The centre (2,) and yaw (rad, in (-pi, pi]) of a square of side ``size_m`` from its
    corners ``corners_xy_m`` (4, 2) on its plane, in ArUco order, and whether the fit is
    sound.

    Least squares over the rotations (the corners as complex numbers ``p_i``, the model's
    ``m_i``, centred): ``rho = sum (p_i - mean p) conj(m_i)``, yaw ``= arg rho``; its scale
    ``|rho| / sum |m_i|^2`` is 1 and the residual 0 for an exact square of that size.
    """
    xy = np.asarray(corners_xy_m, dtype=np.float64).reshape(4, 2)
    h = 0.5 * size_m
    model = np.array([-h + 1j * h, h + 1j * h, h - 1j * h, -h - 1j * h])
    pc = xy[:, 0] + 1j * xy[:, 1]
    mid = pc.mean()
    rho = complex(np.sum((pc - mid) * np.conj(model)))
    energy = float(np.sum(np.abs(model) ** 2))
    scale = abs(rho) / energy
    residual = np.sqrt(np.mean(np.abs(pc - mid - model * rho / energy) ** 2)) / (np.sqrt(2) * h)
    lo, hi = SQUARE_SCALE_RANGE
    ok = bool(np.isfinite(residual) and lo <= scale <= hi and residual <= SQUARE_MAX_RESIDUAL)
    return np.array([mid.real, mid.imag]), float(np.angle(rho)), ok


class ArucoDetector:
    """The robot's image point from its ArUco marker.

    Without ``floor`` the marker's pose comes from its four refined corners with ``K`` and
    the lens distortion ``dist`` (``cv2.solvePnP`` IPPE_SQUARE, then
    ``cv2.solvePnPRefineLM``); the axle middle on the floor, ``(-offset_x, -offset_y,
    -height)`` in the marker frame, is moved to the camera frame and projected with ``K``
    only (eq. 2). A small marker far away is seen nearly orthographically, and IPPE's two
    poses then fit the corners almost equally: the tilt may flip, which moves the axle point
    by up to about ``height * f / depth`` pixels (16 px for a 5 cm marker 3 cm high seen
    from 2 m at f = 800 px).

    With ``floor`` (a ``Camera`` from the plane calibration: only its ``R_plane_to_cam``
    and ``T_plane_to_cam_m`` are used, ``K`` stays the detector's) the marker is known to lie
    in the plane ``z = height_m``: the undistorted corner rays meet that plane at the
    corners' 3-D positions (``back_project_to_plane``), whose mean is the marker centre and
    whose least-squares rotation onto the marker model is the heading (``square_on_plane``;
    ``Detection.heading_rad``, the robot's posture theta in the floor frame: the marker's
    ``x`` is the robot's forward axis). No ambiguity, no depth from the marker's apparent
    size; the axle middle is the centre minus the rotated offset, on the floor, projected by
    eq. (2): the parallax of the marker's height is removed. Without ``floor`` there is no
    floor frame: ``heading_rad`` is None.
    """

    def __init__(self, K: ArrayLike, dist: ArrayLike | None, marker: MarkerSpec,
                 floor: Camera | None = None, upscale: int = 2) -> None:
        if not (isinstance(upscale, int) and 1 <= upscale <= 4):
            raise ValueError(f"upscale must be an integer in [1, 4], got {upscale}")
        self.upscale = upscale
        self.K = _check_K(K)
        self.dist = _check_dist(dist)
        self.marker = marker
        self.floor = floor
        self._detector = aruco_detector(marker.dictionary)
        self._axle = marker.axle_in_marker_m

    def detect(self, image: Image) -> Detection:
        t0 = time.perf_counter()
        corners = find_marker(self._detector, image, self.marker.marker_id, self.upscale)
        if corners is None:
            return Detection(None, False, time.perf_counter() - t0, None)
        uv_px, heading = self.locate(corners)
        return Detection(uv_px, uv_px is not None, time.perf_counter() - t0, corners,
                         heading if uv_px is not None else None)

    def locate(self, corners_px: ArrayLike) -> tuple[Px2 | None, float | None]:
        """The axle middle's ideal pinhole pixel (eq. 2) and the robot's heading (rad, None
        without ``floor`` or when degenerate) from the marker's corners (4, 2) as detected
        (distorted image, ArUco order); (None, None) when the axle point cannot be had (a
        corner ray misses the marker's plane, the point is behind the camera)."""
        corners = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
        heading: float | None = None
        if self.floor is None:
            p: FloatArray | None = self._axle_pnp(corners)
        else:
            p, heading = self._axle_floor(corners)
        if p is None or not np.all(np.isfinite(p)) or p[2] <= 1e-9:
            return None, None
        q = self.K @ p
        uv_px: Px2 = q[:2] / q[2]
        return uv_px, heading

    def _axle_pnp(self, corners: FloatArray) -> FloatArray:
        """The axle middle on the floor in the camera frame (3,), from the marker's pose."""
        rvec, tvec = marker_pose(corners, self.marker.size_m, self.K, self.dist)
        axle: FloatArray = _f64(cv2.Rodrigues(rvec)[0]) @ self._axle + tvec
        return axle

    def _axle_floor(self, corners: FloatArray) -> tuple[FloatArray | None, float | None]:
        """The axle middle on the floor in the camera frame (3,) and the robot's heading
        (rad; None when the fit is degenerate), from the corner rays met with the marker's
        plane; (None, None) if a ray misses it."""
        assert self.floor is not None
        R, T = self.floor.R_plane_to_cam, self.floor.T_plane_to_cam_m
        ideal = _f64(cv2.undistortPoints(corners.reshape(4, 1, 2), self.K, self.dist, P=self.K,
                                         criteria=UNDISTORT_CRITERIA)).reshape(4, 2)
        on_plane = back_project_to_plane(ideal, self.K, R, T, self.marker.height_m)
        if on_plane is None:
            return None, None
        centre, yaw, ok = square_on_plane(on_plane[:, :2], self.marker.size_m)
        ox, oy = self._axle[0], self._axle[1]
        if not ok and (ox != 0.0 or oy != 0.0):
            # the axle is offset from the marker along a yaw that the corners do not give
            # (a mirrored order, a wrong marker size): its point would be off by up to
            # twice the offset, so the marker is not found rather than found wrong
            return None, None
        c, s = np.cos(yaw), np.sin(yaw)
        axle = centre + np.array([c * ox - s * oy, s * ox + c * oy])
        p_cam: FloatArray = R @ np.array([axle[0], axle[1], 0.0]) + T
        return p_cam, (yaw if ok else None)


class BlobDetector:
    """The robot's image point as the centroid of the largest blob of colour.

    Pixels whose HSV (OpenCV ranges: H in [0, 180), S, V in [0, 255]) lie in
    ``[hsv_low, hsv_high]`` form the blob (a hue range with ``low > high`` wraps around red);
    the centroid of the largest contour of at least ``min_area_px`` is undistorted with
    ``cv2.undistortPoints(P=K)``. The blob is above the axle middle: on the floor, or
    ``marker_height_m`` above it, where ``floor`` (the plane calibration's ``Camera``)
    removes the parallax (``floor_uv_px``: the centroid back-projected on the plane
    ``z = h``, the floor point below it projected by eq. 2).
    """

    def __init__(self, K: ArrayLike, dist: ArrayLike | None, hsv_low: Sequence[int],
                 hsv_high: Sequence[int], min_area_px: float = 30,
                 floor: Camera | None = None, marker_height_m: float = 0.0) -> None:
        self.K = _check_K(K)
        self.dist = _check_dist(dist)
        self.marker_height_m = check_marker_height_m(marker_height_m)
        if self.marker_height_m > 0 and floor is None:
            raise ValueError("a blob above the floor (marker_height_m > 0) needs the floor's "
                             "pose (floor)")
        self.floor = floor
        lo, hi = np.asarray(hsv_low, dtype=int), np.asarray(hsv_high, dtype=int)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError("hsv_low and hsv_high need three values (H, S, V)")
        if np.any(lo[1:] > hi[1:]):
            raise ValueError(f"hsv_low {lo.tolist()} exceeds hsv_high {hi.tolist()} in S or V")
        if not min_area_px >= 0:
            raise ValueError(f"min_area_px must be >= 0, got {min_area_px}")
        self.hsv_low, self.hsv_high, self.min_area_px = lo, hi, float(min_area_px)

    def mask(self, image: Image) -> Image:
        """The uint8 mask (H, W) of the pixels in the colour range."""
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
        lo, hi = self.hsv_low, self.hsv_high
        if lo[0] <= hi[0]:
            return _u8(cv2.inRange(hsv, lo, hi))
        return _u8(cv2.inRange(hsv, lo, np.array([179, hi[1], hi[2]]))) | _u8(cv2.inRange(
            hsv, np.array([0, lo[1], lo[2]]), hi))

    def detect(self, image: Image) -> Detection:
        t0 = time.perf_counter()
        contours, _ = cv2.findContours(self.mask(image), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        best = max(contours, key=cv2.contourArea, default=None)
        if best is None or cv2.contourArea(best) < max(self.min_area_px, 1e-9):
            return Detection(None, False, time.perf_counter() - t0, None)
        m = cv2.moments(best)
        uv = np.array([[m["m10"] / m["m00"], m["m01"] / m["m00"]]])
        if self.dist is not None:
            uv = cv2.undistortPoints(uv.reshape(1, 1, 2), self.K, self.dist, P=self.K,
                                     criteria=UNDISTORT_CRITERIA)
        uv_px: Px2 | None = np.asarray(uv, dtype=float).reshape(2)
        if self.floor is not None and uv_px is not None:
            uv_px = floor_uv_px(uv_px, self.K, self.floor.R_plane_to_cam,
                                self.floor.T_plane_to_cam_m, self.marker_height_m)
        if uv_px is None:
            return Detection(None, False, time.perf_counter() - t0, None)
        return Detection(uv_px, True, time.perf_counter() - t0, None)
