"""Bench calibration files: camera intrinsics (ROS or OpenCV YAML) and the floor's pose.

The floor frame is the frame of a square ArUco marker lying on the floor, facing up: its
centre is the floor origin, its ``x`` axis (towards the printed marker's right) the floor's
``x``, ``z`` up. ``calibrate_plane`` gives the floor's pose as ``cv2.solvePnP`` returns it
(``p_cam = R(rvec) p_floor + tvec``), the convention of ``flatvpc.models.camera``.

A marker ``h`` above the floor (on the robot, on a block), flat and facing up: the floor
frame is then the marker's moved down by ``h``, its origin the floor point below the
marker's centre (``p_marker = p_floor - h e_z``, so ``tvec_floor = tvec - h R e_z``); the
same ``marker_height_m`` as the detector's (``vision.MarkerSpec.height_m``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from flatvpc.files import check_output_file, check_regular_file, read_bytes_bounded
from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.models.checks import check_real
from flatvpc.realtime.vision import (
    _check_dist,
    _check_K,
    _f64,
    aruco_detector,
    check_marker_height_m,
    find_marker,
    marker_object_points,
    marker_pose,
)
from flatvpc.report.atomic import FILE_MARKER

FloatArray = NDArray[np.float64]

#: Largest calibration file read (bytes).
MAX_CALIBRATION_BYTES = 10 * 1024 * 1024
#: The smallest image side read for a calibration (px): a chessboard's or a marker's corners
#: need a few pixels per square and cornerSubPix's 11 px search window; OpenCV's calls
#: fail with internal errors on a 1 x 1 image
MIN_IMAGE_SIDE_PX = 32
#: The most pixels of an image read for a calibration (a 50 Mpx still; an 8K frame is 33
#: Mpx): decoded as BGR and grey it takes 4 bytes a pixel, 200 MB at the limit, where a
#: 16,000 x 16,000 PNG of a few kilobytes would take a gigabyte
MAX_IMAGE_PIXELS = 50_000_000
#: The widest or tallest image an intrinsics file may describe (px): above any sensor made,
#: and far below what a float read for an integer turns into (``image_width: wide`` was
#: read by ``cv2.FileStorage`` as 1.8e308 and accepted)
MAX_IMAGE_SIDE_PX = 65_536
#: The largest distortion coefficient accepted (absolute value): real lenses, the rational
#: model's included, stay within tens; 1e9 put every corner off the image and solvePnP then
#: "found no marker pose", an error naming the image for a fault of the intrinsics file
MAX_DISTORTION = 1e3
#: The first line of every calibration file flatvpc writes after any format header:
#: ``--overwrite`` only replaces a file holding it
WRITTEN_BY = FILE_MARKER


def _read_bytes(path: Path, what: str) -> bytes:
    """The bytes of the regular calibration file ``path`` of at most ``MAX_CALIBRATION_BYTES``:
    a FIFO, a device, a directory or a missing path raises a ``ValueError`` naming the file
    before anything is opened (``flatvpc.files``), e.g. ``"{path}: not a regular file (a
    FIFO)"``, ``"{path}: no such plane file"``."""
    return read_bytes_bounded(path, MAX_CALIBRATION_BYTES, f"{what} file")


def _load_yaml(path: Path, text: str) -> Any:
    """``yaml.safe_load`` with its errors (nesting too) as one ``ValueError`` naming the file."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not a YAML file ({str(exc).splitlines()[0]})") from None
    except RecursionError:
        raise ValueError(f"{path}: not a YAML file (nested too deeply)") from None


# ----------------------------------------------------------------------------- images
def image_size_from_header(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` of the image file ``path`` read from its header alone (Pillow's
    lazy open decodes no pixel), or None when Pillow does not know the format (OpenCV may:
    it then decodes, under the checks of ``read_image``)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():  # Pillow's bomb warning: ours is the error below
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                width, height = im.size
    except Image.DecompressionBombError as exc:  # Pillow's own refusal, over ours too
        raise ValueError(f"{path}: larger than the limit of {MAX_IMAGE_PIXELS / 1e6:g} Mpx "
                         f"({str(exc).split(',')[0]})") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
        return None
    return int(width), int(height)


def check_image_size(name: str, width: int, height: int) -> None:
    """A ``ValueError`` naming the image when it is too small or too big to calibrate with
    (``MIN_IMAGE_SIDE_PX``, ``MAX_IMAGE_PIXELS``)."""
    if min(width, height) < MIN_IMAGE_SIDE_PX:
        raise ValueError(f"{name}: {width}x{height} px, too small to calibrate with (at least "
                         f"{MIN_IMAGE_SIDE_PX} px each way)")
    if width * height > MAX_IMAGE_PIXELS:
        raise ValueError(f"{name}: {width}x{height} px, larger than the limit of "
                         f"{MAX_IMAGE_PIXELS / 1e6:g} Mpx")


def read_image(path: str | Path) -> NDArray[np.uint8]:
    """The BGR pixels of the image file ``path``, for a calibration: a regular file only (a
    FIFO would block ``cv2.imread``), its size checked from the header before anything is
    decoded (``check_image_size``), and again once decoded; every error is one
    ``ValueError`` naming the file, never OpenCV's own."""
    name = str(check_regular_file(path, "image file"))
    size = image_size_from_header(Path(name))
    if size is not None:
        check_image_size(name, *size)
    try:
        read = cv2.imread(name, cv2.IMREAD_COLOR)
    except (cv2.error, MemoryError) as exc:
        detail = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise ValueError(f"{name}: cannot be decoded ({detail})") from None
    if read is None:
        raise ValueError(f"{name}: cannot be read as an image")
    pixels = np.asarray(read, dtype=np.uint8)
    check_image_size(name, pixels.shape[1], pixels.shape[0])
    return pixels


# ----------------------------------------------------------------------------- intrinsics
def _image_side(path: Path, key: str, value: Any) -> int:
    """``value`` of ``key`` as a whole number of pixels in 1 .. ``MAX_IMAGE_SIDE_PX`` (an
    integral float such as ``640.0`` too, as ``cv2.FileStorage`` reads every number), else a
    one-line error naming the file and the key: a word, a boolean, 0, 1e308 are no size."""
    ok = isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_)
    side = float(value) if ok else float("nan")
    if not (np.isfinite(side) and side.is_integer() and 1 <= side <= MAX_IMAGE_SIDE_PX):
        raise ValueError(f"{path}: {key} must be a whole number of pixels from 1 to "
                         f"{MAX_IMAGE_SIDE_PX}, got {value!r}")
    return int(side)


def _intrinsics_checked(path: Path, K: Any, dist: Any, w: Any, h: Any,
                        keys: tuple[str, str, str] = ("distortion_coefficients", "image_width",
                                                      "image_height")
                        ) -> tuple[FloatArray, FloatArray, int, int]:
    """The values read, checked as ``Intrinsics.from_matrix`` checks them; every error names
    the file (and the key: ``keys`` are the file's names of dist, width and height)."""
    try:
        K = np.asarray(K, dtype=float).reshape(3, 3)
        dist = np.asarray(dist, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: malformed intrinsics ({exc})") from None
    width, height = _image_side(path, keys[1], w), _image_side(path, keys[2], h)
    if not np.isfinite(K).all() or not np.isfinite(dist).all():
        raise ValueError(f"{path}: camera_matrix and distortion_coefficients must be finite")
    if dist.size not in (0, 4, 5, 8, 12, 14):
        raise ValueError(f"{path}: distortion_coefficients has {dist.size} entries, "
                         "expected 4, 5, 8, 12 or 14")
    if dist.size and np.abs(dist).max() > MAX_DISTORTION:
        raise ValueError(f"{path}: {keys[0]}: {dist[np.argmax(np.abs(dist))]:g} is no lens's "
                         f"distortion (at most {MAX_DISTORTION:g} in absolute value)")
    try:
        Intrinsics.from_matrix(K, width, height)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: camera_matrix: {exc}") from None
    return K, dist, width, height


#: ROS distortion models of the pinhole camera with OpenCV's radial-tangential
#: distortion (what ``cv2.undistortPoints`` and the rest of flatvpc use)
PINHOLE_MODELS = ("plumb_bob", "rational_polynomial")
#: fisheye models, whose coefficients mean something else: read as radial-tangential they
#: would be silently wrong, so they are refused
FISHEYE_MODELS = ("equidistant", "fisheye", "kannala_brandt")


def _check_model(path: Path, model: Any) -> None:
    """A ROS ``distortion_model`` flatvpc can use (none given: plumb_bob), else a one-line
    error naming the file and the model."""
    if model is None or model == "":
        return
    if not isinstance(model, str):
        raise ValueError(f"{path}: distortion_model must be a name, got {model!r}")
    if model.lower() in FISHEYE_MODELS:
        raise ValueError(f"{path}: distortion_model '{model}' is a fisheye model, which flatvpc "
                         f"does not support (its coefficients are not OpenCV's "
                         f"radial-tangential ones); calibrate with {' or '.join(PINHOLE_MODELS)}")
    if model.lower() not in PINHOLE_MODELS:
        raise ValueError(f"{path}: distortion_model '{model}' is not supported (expected "
                         f"{' or '.join(PINHOLE_MODELS)})")


def _read_ros(path: Path, text: str) -> tuple[FloatArray, FloatArray, int, int]:
    """ROS 1 camera_info YAML (``camera_matrix.data``, ``image_width``...) or a ROS 2
    ``sensor_msgs/CameraInfo`` dump (lower-case ``k``, ``d``, ``width``, ``height``)."""
    doc = _load_yaml(path, text)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a ROS camera_info or OpenCV intrinsics YAML file")

    def get(key: str, sub: str | None = None) -> Any:
        node = doc.get(key)
        if node is None:
            raise ValueError(f"{path}: missing key '{key}'")
        if sub is None:
            return node
        if not isinstance(node, dict) or node.get(sub) is None:
            raise ValueError(f"{path}: missing key '{key}.{sub}'")
        return node[sub]

    _check_model(path, doc.get("distortion_model"))
    if "camera_matrix" not in doc and "k" in doc:  # ROS 2 CameraInfo
        return _intrinsics_checked(path, get("k"), doc.get("d") or [], get("width"),
                                   get("height"), ("d", "width", "height"))
    return _intrinsics_checked(path, get("camera_matrix", "data"),
                               get("distortion_coefficients", "data"),
                               get("image_width"), get("image_height"))


def _read_opencv(path: Path) -> tuple[FloatArray, FloatArray, int, int]:
    try:
        values = _read_opencv_nodes(path)
    except (cv2.error, SystemError) as exc:
        inner = exc.__cause__ or exc.__context__ or exc  # a SystemError wraps the cv2.error
        detail = " ".join(str(inner).split()) or type(inner).__name__
        raise ValueError(f"{path}: cannot be read by cv2.FileStorage ({detail})") from None
    return _intrinsics_checked(path, *values)


def _read_opencv_nodes(path: Path) -> list[Any]:
    """K, dist, width, height as ``cv2.FileStorage`` reads them (may raise ``cv2.error``)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_AUTO)
    try:
        if not fs.isOpened():
            raise ValueError(f"{path}: cannot be read by cv2.FileStorage")
        values: list[Any] = []
        for key in ("camera_matrix", "distortion_coefficients", "image_width", "image_height"):
            node = fs.getNode(key)
            if node.empty() or node.isNone():
                raise ValueError(f"{path}: missing key '{key}'")
            if key.endswith(("matrix", "coefficients")):
                values.append(node.mat())
            else:  # node.real() of a word is 1.8e308: the word is passed on, to be refused
                values.append(node.string() if node.isString() else node.real())
            if values[-1] is None:
                raise ValueError(f"{path}: '{key}' is not an !!opencv-matrix")
    finally:
        fs.release()
    return values


def read_intrinsics(path: str | Path) -> tuple[FloatArray, FloatArray, int, int]:
    """``(K (3, 3), dist (N,), width_px, height_px)`` from a ROS camera_info YAML
    (``image_width``, ``image_height``, ``camera_matrix.data``,
    ``distortion_coefficients.data``), a ROS 2 ``CameraInfo`` dump (``width``, ``height``,
    ``k``, ``d``), either with a pinhole ``distortion_model`` (a fisheye one is refused,
    never misread), or an OpenCV ``cv2.FileStorage`` file (``%YAML:1.0``
    with ``!!opencv-matrix`` ``camera_matrix`` and ``distortion_coefficients``, as
    OpenCV's calibration sample writes it; OpenCV 5 writes ``%YAML 1.2``; XML and JSON
    too). An ``opencv-matrix`` type or a ``%YAML:``/XML header tells the OpenCV format."""
    path = Path(path)
    text = _read_bytes(path, "intrinsics").decode("utf-8", errors="replace")
    head = text.lstrip()
    if head.startswith(("%YAML:", "<?xml", "<opencv_storage")) or "opencv-matrix" in text:
        return _read_opencv(path)
    return _read_ros(path, text)


def write_intrinsics_opencv(path: str | Path, K: ArrayLike, dist: ArrayLike | None,
                            width_px: int, height_px: int) -> None:
    """Write intrinsics as an OpenCV FileStorage YAML file (what ``read_intrinsics`` reads);
    an existing ``path`` that is not a regular file (a FIFO, a device) raises ``ValueError``."""
    path = check_output_file(path, "intrinsics file")
    K = _check_K(K)
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=float).reshape(-1)
    _check_dist(d)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:  # the marker after FileStorage's %YAML header, which must come first
        fs.writeComment(f"{WRITTEN_BY[2:]}; --overwrite may replace this file")
        fs.write("image_width", int(width_px))
        fs.write("image_height", int(height_px))
        fs.write("camera_matrix", K)
        fs.write("distortion_coefficients", d.reshape(-1, 1))
    finally:
        fs.release()


# ----------------------------------------------------------------------------- floor pose
def check_image_fits_intrinsics(image: str, pixels: NDArray[Any], intrinsics: str,
                                width_px: int, height_px: int) -> None:
    """A ``ValueError`` naming the image and the intrinsics file when their sizes differ: the
    principal point and focal lengths are in the pixels of the calibrated size, so a pose
    solved from another size is wrong, with no error (1280x960 against 640x480 intrinsics
    gave a plane file, exit 0)."""
    h, w = pixels.shape[:2]
    if (w, h) != (width_px, height_px):
        raise ValueError(f"{image}: {w}x{h} px, but --intrinsics {intrinsics} is for "
                         f"{width_px}x{height_px} px images: use an image of the calibrated "
                         "camera at its calibrated size")


@dataclass(frozen=True, eq=False)
class PlaneCalibration:
    """The floor's pose in the camera frame (Rodrigues ``rvec`` (3,), ``tvec`` (3,) in m)
    and the RMS reprojection error of the marker's corners (px)."""

    rvec: FloatArray
    tvec: FloatArray
    reprojection_error_px: float

    def __post_init__(self) -> None:
        for name in ("rvec", "tvec"):
            v = np.array(getattr(self, name), dtype=float).reshape(-1)  # a copy
            if v.shape != (3,) or not np.isfinite(v).all():
                raise ValueError(f"{name} must be 3 finite numbers, got {v.tolist()}")
            object.__setattr__(self, name, v)
        err = float(self.reprojection_error_px)
        if not (np.isfinite(err) and err >= 0):
            raise ValueError(f"reprojection_error_px must be >= 0, got {err}")
        object.__setattr__(self, "reprojection_error_px", err)

    @property
    def R_plane_to_cam(self) -> FloatArray:
        return _f64(cv2.Rodrigues(self.rvec)[0])

    @property
    def camera_center_m(self) -> FloatArray:
        """The camera centre in the floor frame (3,), ``-R^T t``."""
        centre: FloatArray = -self.R_plane_to_cam.T @ self.tvec
        return centre


def calibrate_plane(image: NDArray[Any] | str | Path, K: ArrayLike, dist: ArrayLike | None,
                    marker_size_m: float, dictionary: str = "DICT_4X4_50",
                    marker_id: int = 0, marker_height_m: float = 0.0) -> PlaneCalibration:
    """The floor's pose from one image of a marker (black square side ``marker_size_m``)
    lying flat, facing up, ``marker_height_m`` above the floor (0: on it): its corners
    (ArUco detection, sub-pixel refinement), then ``cv2.solvePnP`` IPPE_SQUARE and
    ``cv2.solvePnPRefineLM`` with ``K`` and ``dist``, then the marker's frame moved down
    to the floor (``floor_from_marker_pose``).

    The floor frame is the marker's, on the floor (see the module docstring); ``image`` is
    an array (BGR or grey) or an image file. The reprojection error is the marker's.
    """
    K = _check_K(K)
    d = _check_dist(dist)
    if not (np.isfinite(marker_size_m) and marker_size_m > 0):
        raise ValueError(f"marker_size_m must be > 0, got {marker_size_m}")
    marker_height_m = check_marker_height_m(marker_height_m)
    name = "the image"
    if isinstance(image, str | Path):
        name = str(image)
        pixels: NDArray[Any] = read_image(image)
    else:
        pixels = np.asarray(image)
    if pixels.ndim not in (2, 3) or pixels.size == 0:
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {pixels.shape}")
    if pixels.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {pixels.dtype}")
    corners = find_marker(aruco_detector(dictionary), pixels, marker_id, upscale=1)
    if corners is None:
        raise ValueError(f"no marker {marker_id} ({dictionary}) found in {name}")
    rvec, tvec = marker_pose(corners, marker_size_m, K, d)
    proj = cv2.projectPoints(marker_object_points(marker_size_m), rvec, tvec, K, d)[0]
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(4, 2) - corners) ** 2, axis=1))))
    return PlaneCalibration(rvec, floor_from_marker_pose(rvec, tvec, marker_height_m), err)


def floor_from_marker_pose(rvec: ArrayLike, tvec_m: ArrayLike, marker_height_m: float
                           ) -> FloatArray:
    """The floor's ``tvec`` (3,) from a marker's pose ``(rvec, tvec)`` (marker frame ->
    camera frame) when the marker lies flat ``marker_height_m`` above the floor: the floor
    frame is the marker's moved by ``-h e_z``, so ``p_cam = R (p_floor - h e_z) + t`` and
    ``tvec_floor = t - h R e_z`` (the rotation is the same)."""
    R = _f64(cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))[0])
    t_floor: FloatArray = np.asarray(tvec_m, dtype=np.float64).reshape(3) - marker_height_m * R[:, 2]
    return t_floor


def write_plane(path: str | Path, calib: PlaneCalibration) -> None:
    """Write the floor's pose as YAML: ``rvec``, ``tvec`` lists and ``reprojection_error_px``;
    an existing ``path`` that is not a regular file (a FIFO, a device) raises ``ValueError``."""
    path = check_output_file(path, "plane file")
    doc = {"rvec": [float(v) for v in calib.rvec], "tvec": [float(v) for v in calib.tvec],
           "reprojection_error_px": float(calib.reprojection_error_px)}
    path.write_text(f"{WRITTEN_BY} calibrate-plane; --overwrite may replace this file\n"
                    + yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")


def _plane_vector(path: Path, doc: dict, key: str) -> FloatArray:
    """``doc[key]`` as a list of real numbers (bool and str refused), errors naming the file."""
    value = doc.get(key)
    if value is None:
        raise ValueError(f"{path}: missing key '{key}'")
    if not isinstance(value, list):
        raise ValueError(f"{path}: {key} must be a list of 3 numbers, got {value!r}")
    try:
        return np.array([check_real(f"{key}[{i}]", v) for i, v in enumerate(value)])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def read_plane(path: str | Path) -> PlaneCalibration:
    """The floor's pose written by ``write_plane``; every error names the file."""
    path = Path(path)
    raw = _read_bytes(path, "plane")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset "
                         f"{exc.start})") from None
    doc = _load_yaml(path, text)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a plane calibration file")
    rvec, tvec = _plane_vector(path, doc, "rvec"), _plane_vector(path, doc, "tvec")
    try:
        err = check_real("reprojection_error_px", doc.get("reprojection_error_px", 0.0))
        return PlaneCalibration(rvec, tvec, err)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def camera_from_files(intrinsics_path: str | Path, plane_path: str | Path) -> Camera:
    """The controller's ``Camera`` (eq. 2, 3) from an intrinsics file and a plane file,
    via ``Camera.from_opencv(K, rvec, tvec, w, h)``.

    The lens distortion in the intrinsics file is not part of this pinhole model: the
    detectors undistort what they measure (``ArucoDetector(K, dist, ...)``), so their image
    points are ideal pinhole pixels of this camera.
    """
    K, _, w, h = read_intrinsics(intrinsics_path)
    calib = read_plane(plane_path)
    try:
        return Camera.from_opencv(K, calib.rvec, calib.tvec, w, h)
    except ValueError as exc:  # the intrinsics are valid: the pose is not (with them)
        raise ValueError(f"{plane_path}: {exc} (with the intrinsics of {intrinsics_path})") from None


# ----------------------------------------------------------------------------- intrinsics from images
#: The square sides a printed chessboard can have (m): 0.1 mm to 10 m. Outside, OpenCV's
#: calibration breaks down numerically, silently (1e30 m: an RMS error of 44,000 px, a file
#: written) or with an internal error (1e-30 m).
MIN_SQUARE_M = 1e-4
MAX_SQUARE_M = 10.0


@dataclass(frozen=True)
class Board:
    """A chessboard of ``cols`` x ``rows`` inner corners, ``square_m`` apart."""

    cols: int
    rows: int
    square_m: float

    @classmethod
    def parse(cls, text: str) -> Board:
        """``chessboard:COLSxROWS:SQUARE_M`` (e.g. ``chessboard:9x6:0.025``); a
        ``ValueError`` that quotes ``text`` otherwise."""
        parts = text.split(":") if isinstance(text, str) else []
        try:
            if len(parts) != 3 or parts[0] != "chessboard":
                raise ValueError
            cols, rows = (int(n) for n in parts[1].lower().split("x"))
            square = float(parts[2])
        except ValueError:
            raise ValueError(f"board {text!r}: expected chessboard:COLSxROWS:SQUARE_M, e.g. "
                             "chessboard:9x6:0.025 (inner corners, square side in m)") from None
        if not (2 <= cols <= 100 and 2 <= rows <= 100 and cols != rows):
            raise ValueError(f"board {text!r}: 2 to 100 inner corners each way, not as many "
                             "columns as rows (a square board's orientation is ambiguous)")
        if not (np.isfinite(square) and square > 0):
            raise ValueError(f"board {text!r}: the square side must be > 0 m")
        if not MIN_SQUARE_M <= square <= MAX_SQUARE_M:
            raise ValueError(f"board {text!r}: the square side must be from {MIN_SQUARE_M:g} "
                             f"to {MAX_SQUARE_M:g} m (a side in mm or a typo?)")
        return cls(cols, rows, square)

    def object_points(self) -> NDArray[np.float32]:
        """The inner corners (cols * rows, 3) in the board's frame, OpenCV's row order."""
        i, j = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        xy = np.column_stack((i.ravel(), j.ravel())) * self.square_m
        return np.column_stack((xy, np.zeros(len(xy)))).astype(np.float32)


@dataclass(frozen=True)
class CameraCalibration:
    """``cv2.calibrateCamera``'s intrinsics (plumb_bob distortion) from views of a board."""

    K: FloatArray
    dist: FloatArray  # (5,) k1 k2 p1 p2 k3
    width_px: int
    height_px: int
    rms_px: float  # RMS reprojection error over every corner of every view used
    views_used: int
    views: int
    distinct_views: int = 0  # views of the board's plane in distinct orientations


def find_board(image: NDArray[np.uint8], board: Board) -> NDArray[np.float32] | None:
    """The board's inner corners (N, 1, 2) refined to subpixel, or None when not found."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(grey, (board.cols, board.rows), flags=flags)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    return np.asarray(cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), criteria),
                      dtype=np.float32)


#: fewer views with the board than this cannot fix focal lengths and distortion
MIN_VIEWS = 3
#: Board planes whose orientations differ by less than this (degrees) count as one view.
#: A view of a plane constrains the intrinsics only through the plane's orientation (the
#: images of its circular points, Zhang 2000): views that differ by a shift, or by a few
#: degrees, repeat the same constraints, and the estimate is then wrong whatever its RMS
#: (three copies of one view gave fx 652 for 812.5 at RMS 0.05 px; three views 2 to 7
#: degrees apart put cy 24 px off; 13 to 21 degrees apart gave fx within 1 %).
MIN_TILT_DEG = 10.0
#: The largest RMS reprojection error of a calibration that is written (px). A calibration
#: whose corners are found reprojects within a pixel (0.04 px on rendered views; real
#: cameras 0.1 to 1 px); beyond a few pixels the model does not describe the images (a wrong
#: board, a board that is not flat, images of different cameras or zooms) and its
#: intrinsics would make every later measurement wrong.
MAX_RMS_PX = 5.0


def calibrate_camera(images: list[tuple[str, NDArray[np.uint8]]], board: Board
                     ) -> CameraCalibration:
    """Intrinsics from named images of ``board`` (all of one size): a ``ValueError``
    naming the image of another size, or saying how few views showed the board."""
    if not images:
        raise ValueError("no images given")
    h, w = images[0][1].shape[:2]
    image_points, used = [], []
    for name, image in images:
        if image.shape[:2] != (h, w):
            raise ValueError(f"{name}: {image.shape[1]}x{image.shape[0]} px, the others are "
                             f"{w}x{h}")
        corners = find_board(image, board)
        if corners is not None:
            image_points.append(corners)
            used.append(name)
    if len(image_points) < MIN_VIEWS:
        raise ValueError(f"the board was found in {len(image_points)} of {len(images)} images; "
                         f"at least {MIN_VIEWS} views of it are needed")
    objects = [board.object_points()] * len(image_points)
    try:
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objects, image_points, (w, h), None,
                                                         None)
    except cv2.error as exc:
        detail = " ".join(str(exc).split())[-160:]
        raise ValueError(f"cv2.calibrateCamera failed on the board's corners in "
                         f"{', '.join(used)} ({detail})") from None
    _check_rms(float(rms), used, _view_rms(objects, image_points, rvecs, tvecs, K, dist))
    distinct = distinct_orientations([np.asarray(r, dtype=float) for r in rvecs], MIN_TILT_DEG)
    if distinct < MIN_VIEWS:
        raise ValueError(
            f"the {len(image_points)} views of the board show its plane in {distinct} distinct "
            f"orientation{'s' if distinct != 1 else ''} (at least {MIN_TILT_DEG:g} degrees "
            f"apart); at least {MIN_VIEWS} distinct views are needed: tilt or turn the board "
            "differently in each (the same view repeated, or shifted, fixes nothing new)")
    return CameraCalibration(_f64(K), _f64(dist).reshape(-1)[:5], w, h, float(rms),
                             len(image_points), len(images), distinct)


def _view_rms(objects: list[Any], image_points: list[Any], rvecs: Any, tvecs: Any, K: Any,
              dist: Any) -> list[float]:
    """Each view's RMS reprojection error (px), to name the view that fits worst."""
    errors = []
    for obj, corners, rvec, tvec in zip(objects, image_points, rvecs, tvecs, strict=True):
        proj = cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2)
        errors.append(float(np.sqrt(np.mean(np.sum((proj - corners.reshape(-1, 2)) ** 2,
                                                   axis=1)))))
    return errors


def _check_rms(rms: float, names: list[str], per_view: list[float]) -> None:
    """A ``ValueError`` naming the view that fits worst (first: a long list of names would be
    cut from the one-line message) and how many others, when the calibration's RMS
    reprojection error is over ``MAX_RMS_PX`` (or not a number)."""
    if np.isfinite(rms) and rms <= MAX_RMS_PX:
        return
    worst = int(np.nanargmax(per_view)) if np.isfinite(per_view).any() else 0
    others = f" and the {len(names) - 1} other images" if len(names) > 1 else ""
    raise ValueError(f"{names[worst]} ({per_view[worst]:.4g} px, the worst){others}: the "
                     f"calibration's RMS reprojection error is {rms:.4g} px, over "
                     f"{MAX_RMS_PX:g} px: the model does not fit them (a wrong --board, a board "
                     "that is not flat, images of different cameras or zooms?); nothing was "
                     "written")


def distinct_orientations(rvecs: list[FloatArray], min_angle_deg: float) -> int:
    """How many of the board poses (Rodrigues rotations, board to camera) have planes at
    least ``min_angle_deg`` apart: each pose counts when its plane's normal is that far from
    the normal of every pose counted before it (a greedy count, in the order given)."""
    cos_max = np.cos(np.radians(min_angle_deg))
    kept: list[FloatArray] = []
    for rvec in rvecs:
        normal = _f64(cv2.Rodrigues(rvec.reshape(3))[0])[:, 2]
        if all(abs(float(normal @ other)) < cos_max for other in kept):
            kept.append(normal)
    return len(kept)


def camera_info_yaml(calib: CameraCalibration, name: str = "camera") -> str:
    """ROS camera_info YAML of ``calib`` (what ``read_intrinsics`` reads)."""
    P = np.column_stack((calib.K, np.zeros(3)))

    def matrix(rows: int, cols: int, data: FloatArray) -> dict[str, Any]:
        return {"rows": rows, "cols": cols, "data": [float(x) for x in data.reshape(-1)]}

    doc = {"image_width": calib.width_px, "image_height": calib.height_px, "camera_name": name,
           "camera_matrix": matrix(3, 3, calib.K), "distortion_model": "plumb_bob",
           "distortion_coefficients": matrix(1, calib.dist.size, calib.dist),
           "rectification_matrix": matrix(3, 3, np.eye(3)),
           "projection_matrix": matrix(3, 4, P)}
    return (f"{WRITTEN_BY} calibrate-camera; --overwrite may replace this file\n"
            + yaml.safe_dump(doc, sort_keys=False))
