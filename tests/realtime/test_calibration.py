"""Calibration files and the floor's pose from one image of a marker lying on it."""

from __future__ import annotations

import functools
import os

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from scipy.spatial.transform import Rotation  # noqa: E402

from flatvpc.models.camera import Camera, Intrinsics  # noqa: E402
from flatvpc.realtime.calibration import (  # noqa: E402
    PlaneCalibration,
    calibrate_plane,
    camera_from_files,
    read_intrinsics,
    read_plane,
    write_intrinsics_opencv,
    write_plane,
)
from flatvpc.realtime.vision import render_marker_on_floor  # noqa: E402
from tests.helpers import finishes  # noqa: E402

K = np.array([[812.5, 0.0, 318.25], [0.0, 809.75, 241.5], [0.0, 0.0, 1.0]])
DIST = np.array([-0.21, 0.047, 0.0012, -0.0008, 0.0])

ROS_YAML = """\
image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [812.5, 0, 318.25, 0, 809.75, 241.5, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.21, 0.047, 0.0012, -0.0008, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [812.5, 0, 318.25, 0, 0, 809.75, 241.5, 0, 0, 0, 1, 0]
"""

OPENCV_YAML = """\
%YAML:1.0
---
calibration_time: "Mon 01 Jan 2024 10:00:00 CET"
nr_of_frames: 25
image_width: 640
image_height: 480
board_width: 9
board_height: 6
square_size: 25.
flags: 0
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 812.5, 0., 318.25, 0., 809.75, 241.5, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -0.21, 0.047, 0.0012, -0.0008, 0. ]
avg_reprojection_error: 0.21
"""

# a camera that sees the 0.2 m marker ~500 px wide, so that the ArUco corners' sub-pixel
# bias (~0.15 px inwards) costs well under a millimetre
CALIB_INTR = Intrinsics(2500, 2500, 640, 480, 1280, 960)
POSES = [([0.0, -0.5, 0.8], [0.0, 0.0], 0.0), ([0.3, -0.4, 0.8], [0.02, 0.02], 0.2),
         ([-0.4, 0.3, 0.8], [0.0, 0.0], -0.3)]


# ----------------------------------------------------------------------------- intrinsics
#: what ``ros2 topic echo --once /camera_info`` prints (sensor_msgs/CameraInfo), the
#: same camera as ROS_YAML
ROS2_YAML = f"""\
header:
  stamp:
    sec: 1734600000
    nanosec: 0
  frame_id: camera
height: 480
width: 640
distortion_model: plumb_bob
d:
{"".join(f"- {x}" + chr(10) for x in DIST)}k:
{"".join(f"- {x}" + chr(10) for x in K.reshape(-1))}r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
p: [812.5, 0.0, 318.25, 0.0, 0.0, 809.75, 241.5, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
"""


@pytest.mark.parametrize("text", ["ROS_YAML", "ROS2_YAML"])
def test_ros_and_ros2_camera_info_are_read(tmp_path, text) -> None:
    path = tmp_path / "camera_info.yaml"
    path.write_text({"ROS_YAML": ROS_YAML, "ROS2_YAML": ROS2_YAML}[text])
    K_r, d_r, w, h = read_intrinsics(path)
    np.testing.assert_allclose(K_r, K)
    np.testing.assert_allclose(d_r, DIST)
    assert (w, h) == (640, 480)


def test_a_ros2_camera_info_names_a_missing_key(tmp_path) -> None:
    path = tmp_path / "camera_info.yaml"
    path.write_text(ROS2_YAML.replace("width: 640\n", ""))
    with pytest.raises(ValueError, match=r"camera_info\.yaml: missing key 'width'"):
        read_intrinsics(path)


@pytest.mark.parametrize("model", ["equidistant", "fisheye", "Kannala_Brandt"])
@pytest.mark.parametrize("text", ["ROS_YAML", "ROS2_YAML"])
def test_a_fisheye_camera_info_is_refused_never_misread(tmp_path, model, text) -> None:
    """Its four coefficients read as radial-tangential ones would be silently wrong."""
    source = {"ROS_YAML": ROS_YAML, "ROS2_YAML": ROS2_YAML}[text]
    path = tmp_path / "fish.yaml"
    path.write_text(source.replace("distortion_model: plumb_bob", f"distortion_model: {model}"))
    with pytest.raises(ValueError, match=rf"fish\.yaml: distortion_model '{model}' is a "
                                         "fisheye model"):
        read_intrinsics(path)


def test_an_unknown_distortion_model_is_refused_and_a_pinhole_one_read(tmp_path) -> None:
    path = tmp_path / "cam.yaml"
    path.write_text(ROS_YAML.replace("plumb_bob", "tilted"))
    with pytest.raises(ValueError, match="distortion_model 'tilted' is not supported"):
        read_intrinsics(path)
    path.write_text(ROS_YAML.replace("plumb_bob", "rational_polynomial"))
    np.testing.assert_allclose(read_intrinsics(path)[0], K)


def test_opencv_file_storage_round_trip(tmp_path) -> None:
    path = tmp_path / "camera.yml"
    write_intrinsics_opencv(path, K, DIST, 640, 480)
    assert "!!opencv-matrix" in path.read_text()
    K_r, d_r, w, h = read_intrinsics(path)
    np.testing.assert_allclose(K_r, K)
    np.testing.assert_allclose(d_r, DIST)
    assert (w, h) == (640, 480)


def test_opencv_calibration_sample_yaml(tmp_path) -> None:
    """The %YAML:1.0 file of OpenCV's calibration sample (OpenCV <= 4 header)."""
    path = tmp_path / "out_camera_data.yml"
    path.write_text(OPENCV_YAML)
    K_r, d_r, w, h = read_intrinsics(path)
    np.testing.assert_allclose(K_r, K)
    np.testing.assert_allclose(d_r, DIST)
    assert (w, h) == (640, 480)


def test_intrinsics_errors_name_the_file_and_key(tmp_path) -> None:
    ros = tmp_path / "ros.yaml"
    ros.write_text(ROS_YAML.replace("camera_matrix:", "camera_matrixx:"))
    with pytest.raises(ValueError, match=r"ros\.yaml: missing key 'camera_matrix'"):
        read_intrinsics(ros)
    ros.write_text(ROS_YAML.replace("image_height: 480\n", ""))
    with pytest.raises(ValueError, match="missing key 'image_height'"):
        read_intrinsics(ros)
    ocv = tmp_path / "ocv.yml"
    fs = cv2.FileStorage(str(ocv), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", K)
    fs.release()
    with pytest.raises(ValueError, match=r"ocv\.yml: missing key 'distortion_coefficients'"):
        read_intrinsics(ocv)
    bad = tmp_path / "bad.yaml"
    bad.write_text("just a string")
    with pytest.raises(ValueError, match=r"bad\.yaml: not a ROS camera_info"):
        read_intrinsics(bad)
    with pytest.raises(ValueError, match=r"missing\.yaml: no such intrinsics file$"):
        read_intrinsics(tmp_path / "missing.yaml")


# ----------------------------------------------------------------------------- floor pose
def test_calibrate_plane_recovers_the_camera_pose() -> None:
    cases = [(pose, None) for pose in POSES] + [(POSES[1], np.array([-0.2, 0.05, 0, 0, 0]))]
    for (pos, look, roll), dist in cases:
        truth = Camera.from_look_at(CALIB_INTR, pos, look, roll)
        image = render_marker_on_floor(truth, 0.2, dist_coeffs=dist)
        calib = calibrate_plane(image, CALIB_INTR.K, dist, 0.2)
        centre_mm = 1e3 * np.linalg.norm(calib.camera_center_m - truth.center_m)
        rot_deg = np.degrees(Rotation.from_matrix(
            calib.R_plane_to_cam @ truth.R_plane_to_cam.T).magnitude())
        print(f"\ncamera at {pos}, distortion {dist is not None}: centre error "
              f"{centre_mm:.3f} mm, rotation error {rot_deg:.4f} deg, reprojection "
              f"{calib.reprojection_error_px:.3f} px")
        assert centre_mm < 1.0
        assert rot_deg < 0.1
        assert calib.reprojection_error_px < 0.2


def test_calibrate_plane_from_a_marker_above_the_floor() -> None:
    """A marker 10 cm above the floor (on a block, on the robot): with its height the floor
    frame is the one below it (camera centre within 1 mm, as from the floor); without it,
    the floor found is the marker's plane: the camera's height 100 mm short."""
    truth = Camera.from_look_at(CALIB_INTR, *POSES[1])
    image = render_marker_on_floor(truth, 0.2, height_m=0.1)
    calib = calibrate_plane(image, CALIB_INTR.K, None, 0.2, marker_height_m=0.1)
    assert 1e3 * np.linalg.norm(calib.camera_center_m - truth.center_m) < 1.0
    np.testing.assert_allclose(calib.R_plane_to_cam, truth.R_plane_to_cam, atol=2e-3)
    assert calib.reprojection_error_px < 0.2
    on_marker = calibrate_plane(image, CALIB_INTR.K, None, 0.2)
    short_mm = 1e3 * (truth.center_m[2] - on_marker.camera_center_m[2])
    assert short_mm == pytest.approx(100.0, abs=1.0)
    np.testing.assert_allclose(on_marker.rvec, calib.rvec)  # the same rotation
    with pytest.raises(ValueError, match=r"marker_height_m must be >= 0 and <= 0\.5"):
        calibrate_plane(image, CALIB_INTR.K, None, 0.2, marker_height_m=0.6)


@pytest.mark.parametrize("dictionary", ["DICT_APRILTAG_36h11", "DICT_6X6_250"])
def test_calibrate_plane_with_another_dictionary(dictionary) -> None:
    """Any dictionary OpenCV ships, AprilTag's included: the same pose."""
    truth = Camera.from_look_at(CALIB_INTR, *POSES[1])
    image = render_marker_on_floor(truth, 0.2, dictionary=dictionary, marker_id=7)
    calib = calibrate_plane(image, CALIB_INTR.K, None, 0.2, dictionary, marker_id=7)
    assert 1e3 * np.linalg.norm(calib.camera_center_m - truth.center_m) < 1.0
    with pytest.raises(ValueError, match=r"no marker 7 \(DICT_4X4_50\) found"):
        calibrate_plane(image, CALIB_INTR.K, None, 0.2, "DICT_4X4_50", marker_id=7)


def test_calibrate_plane_errors(tmp_path) -> None:
    truth = Camera.from_look_at(CALIB_INTR, *POSES[0])
    image = render_marker_on_floor(truth, 0.2)
    with pytest.raises(ValueError, match=r"no marker 3 \(DICT_4X4_50\) found in the image"):
        calibrate_plane(image, CALIB_INTR.K, None, 0.2, marker_id=3)
    path = tmp_path / "floor.png"
    cv2.imwrite(str(path), np.full((40, 40, 3), 128, np.uint8))
    with pytest.raises(ValueError, match=r"no marker 0 .* found in .*floor\.png"):
        calibrate_plane(path, CALIB_INTR.K, None, 0.2)
    with pytest.raises(ValueError, match="marker_size_m must be > 0"):
        calibrate_plane(image, CALIB_INTR.K, None, 0.0)


def test_plane_file_round_trip_and_errors(tmp_path) -> None:
    calib = PlaneCalibration(np.array([2.1, 0.1, -0.05]), np.array([0.01, 0.2, 0.95]), 0.031)
    path = tmp_path / "plane.yaml"
    write_plane(path, calib)
    back = read_plane(path)
    np.testing.assert_allclose(back.rvec, calib.rvec)
    np.testing.assert_allclose(back.tvec, calib.tvec)
    assert back.reprojection_error_px == pytest.approx(0.031)
    path.write_text("rvec: [1, 2, 3]\n")
    with pytest.raises(ValueError, match=r"plane\.yaml: missing key 'tvec'"):
        read_plane(path)
    path.write_text("rvec: [1, 2]\ntvec: [0, 0, 1]\n")
    with pytest.raises(ValueError, match="rvec must be 3 finite numbers"):
        read_plane(path)


def test_camera_from_files_matches_the_true_camera(tmp_path) -> None:
    """The loop's camera (640x480, f = 800 px, 2.3 m from the workspace centre) calibrated
    with a 0.4 m marker: floor points over the 1 m x 1 m workspace project within 0.5 px."""
    intr = Intrinsics(800, 800, 320, 240)
    truth = Camera.from_look_at(intr, [0, -1.2, 1.5], [0, 0.5])
    intr_path, plane_path = tmp_path / "camera.yml", tmp_path / "plane.yaml"
    write_intrinsics_opencv(intr_path, intr.K, None, 640, 480)
    K_r, d_r, _, _ = read_intrinsics(intr_path)
    write_plane(plane_path, calibrate_plane(render_marker_on_floor(truth, 0.4), K_r, d_r, 0.4))
    camera = camera_from_files(intr_path, plane_path)
    assert camera.intrinsics == intr
    grid = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 11), np.linspace(-0.5, 0.5, 11)),
                    axis=-1).reshape(-1, 2)
    grid = grid[truth.sees(grid)]
    assert len(grid) > 80
    err = np.linalg.norm(camera.project(grid) - truth.project(grid), axis=1).max()
    centre_mm = 1e3 * np.linalg.norm(camera.center_m - truth.center_m)
    print(f"\ncamera_from_files: floor projection error max {err:.3f} px over the "
          f"workspace (camera centre off by {centre_mm:.2f} mm)")
    assert err < 0.5


# ----------------------------------------------------------------------------- every error names the file
@pytest.mark.parametrize(("old", "new", "needle"), [
    ("812.5, 0, 318.25", "-812.5, 0, 318.25",
     "camera_matrix: focal lengths must be > 0 px, got alpha_u=-812.5, alpha_v=809.75"),
    ("812.5, 0, 318.25", "812.5, 5, 318.25", "camera_matrix: K has skew 5.0"),
    ("0, 0, 1]\ndistortion_model", "0, 0, 2]\ndistortion_model",
     "camera_matrix: K's last row and lower triangle must be [0, 0, 1]"),
    ("image_width: 640", "image_width: true", "image_width must be a whole number of pixels "
                                              "from 1 to 65536, got True"),
    ("image_width: 640", "image_width: [[[[[[[[[[]]]]]]]]]]", "image_width must be a whole "
                                                              "number of pixels"),
])
def test_inconsistent_intrinsics_are_refused_naming_the_file(tmp_path, old, new, needle) -> None:
    """Values that Intrinsics would refuse are refused when the file is read, with its name."""
    path = tmp_path / "ros.yaml"
    assert old in ROS_YAML
    path.write_text(ROS_YAML.replace(old, new))
    with pytest.raises(ValueError) as exc:
        read_intrinsics(path)
    assert str(exc.value).startswith(f"{path}: ")
    assert needle in str(exc.value)


def test_unparsable_opencv_file_names_the_file(tmp_path) -> None:
    path = tmp_path / "ocv.yml"
    path.write_text("%YAML:1.0\ncamera_matrix: !!opencv-matrix\n  rows: [\n")
    with pytest.raises(ValueError, match=rf"^{path}: cannot be read by cv2\.FileStorage \("):
        read_intrinsics(path)


@pytest.mark.parametrize(("text", "needle"), [
    ("rvec: [true, 0, 0]\ntvec: [0, 0, 1.5]\n", "rvec[0] must be a real number, got bool True"),
    ("rvec: [0, 0, 0]\ntvec: 1.5\n", "tvec must be a list of 3 numbers, got 1.5"),
    ("rvec: [0, 0, 0]\ntvec: [0, 0, '1.5']\n", "tvec[2] must be a real number, got str '1.5'"),
    ("rvec: [0, 0, 0]\ntvec: [0, 0, .inf]\n", "tvec[2] must be finite, got inf"),
    ("rvec: [0, 0, 0]\ntvec: [0, 0, 1]\nreprojection_error_px: [1]\n",
     "reprojection_error_px must be a real number, got list [1]"),
    ("rvec: [0, 0, 0]\ntvec: [0, 0, 1]\nreprojection_error_px: -1\n",
     "reprojection_error_px must be >= 0, got -1.0"),
    ("a: " + "[" * 20000 + "]" * 20000 + "\n", "not a YAML file ("),
])
def test_plane_file_errors_name_the_file(tmp_path, text, needle) -> None:
    path = tmp_path / "plane.yaml"
    path.write_text(text)
    with pytest.raises(ValueError) as exc:
        read_plane(path)
    assert str(exc.value).startswith(f"{path}: ") and needle in str(exc.value)


def test_plane_file_not_utf8_names_the_file(tmp_path) -> None:
    path = tmp_path / "plane.yaml"
    path.write_bytes("rvec: [0, 0, 0] # caf\u00e9\ntvec: [0, 0, 1.5]\n".encode("latin-1"))
    with pytest.raises(ValueError) as exc:
        read_plane(path)
    assert str(exc.value) == f"{path}: not UTF-8 text (byte 0xe9 at offset 21)"


def test_calibration_files_are_bounded(tmp_path) -> None:
    # a device or a directory is refused before it is opened (before: /dev/zero was read up
    # to the size limit)
    with pytest.raises(ValueError, match=r"^/dev/zero: not a regular file \(a character device\)$"):
        read_plane("/dev/zero")
    with pytest.raises(ValueError, match=r"^/dev/zero: not a regular file \(a character device\)$"):
        read_intrinsics("/dev/zero")
    with pytest.raises(ValueError, match=r": not a regular file \(a directory\)$"):
        read_plane(tmp_path)
    big = tmp_path / "big.yaml"
    with big.open("wb") as fh:
        fh.truncate(10485761)
    with pytest.raises(ValueError, match=r"big\.yaml: 10485761 bytes, larger than the limit of "
                                         r"10485760 bytes$"):
        read_plane(big)


@pytest.mark.parametrize(("rvec", "tvec", "needle"), [
    ([0.0, 0.0, 0.0], [0.0, 0.0, 1.5], "camera is below the floor plane (height -1.5 m)"),
    ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], "camera is in the floor plane"),
    ([0.0, 0.0, 0.0], [0.0, 0.0, -1.5], "the camera does not see the floor"),
])
def test_plane_pose_the_camera_cannot_have_names_the_plane_file(tmp_path, rvec, tvec,
                                                                needle) -> None:
    """A pose that puts the camera under the floor (R = I: the optical axis is the floor's z,
    so the camera is at z = -tvec_z) or looking away from it names the plane file."""
    intr_path, plane_path = tmp_path / "camera.yml", tmp_path / "plane.yaml"
    write_intrinsics_opencv(intr_path, K, None, 640, 480)
    plane_path.write_text(f"rvec: {rvec}\ntvec: {tvec}\n")
    with pytest.raises(ValueError) as exc:
        camera_from_files(intr_path, plane_path)
    msg = str(exc.value)
    assert msg.startswith(f"{plane_path}: ") and needle in msg
    assert msg.endswith(f"(with the intrinsics of {intr_path})")


# ----------------------------------------------------------------------------- special files


@pytest.mark.parametrize("reader", ["intrinsics", "plane", "camera_from_files", "image"])
def test_a_fifo_given_as_a_calibration_input_is_refused_at_once(tmp_path, reader) -> None:
    # before: read_intrinsics, read_plane and calibrate_plane (cv2.imread) blocked forever in
    # open() on a FIFO with no writer
    fifo = tmp_path / "pipe.yaml"
    os.mkfifo(fifo)
    intr = tmp_path / "camera.yml"
    write_intrinsics_opencv(intr, K, None, 640, 480)
    call = {"intrinsics": lambda: read_intrinsics(fifo), "plane": lambda: read_plane(fifo),
            "camera_from_files": lambda: camera_from_files(intr, fifo),
            "image": lambda: calibrate_plane(fifo, K, None, 0.05)}[reader]
    result = finishes(call, fifo)
    assert isinstance(result, ValueError), result
    assert str(result) == f"{fifo}: not a regular file (a FIFO)"


@pytest.mark.parametrize("writer", ["plane", "intrinsics"])
def test_a_fifo_given_as_a_calibration_output_is_refused_at_once(tmp_path, writer) -> None:
    # before: write_plane and write_intrinsics_opencv blocked in open() waiting for a reader
    fifo = tmp_path / "out.yaml"
    os.mkfifo(fifo)
    call = {"plane": lambda: write_plane(fifo, PlaneCalibration(np.zeros(3), np.ones(3), 0.1)),
            "intrinsics": lambda: write_intrinsics_opencv(fifo, K, None, 640, 480)}[writer]
    result = finishes(call, fifo)
    assert isinstance(result, ValueError), result
    assert str(result) == f"{fifo}: not a regular file (a FIFO)"


def test_missing_calibration_files_name_what_they_are(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"^.*plane\.yaml: no such plane file$"):
        read_plane(tmp_path / "plane.yaml")
    with pytest.raises(ValueError, match=r"^.*floor\.png: no such image file$"):
        calibrate_plane(tmp_path / "floor.png", K, None, 0.05)
    with pytest.raises(ValueError, match=r": not a regular file \(a directory\)$"):
        calibrate_plane(tmp_path, K, None, 0.05)


# ----------------------------------------------------------------------------- calibrate-camera
#: views of a 9 x 6 board on the floor: position, look-at point, roll (tilted, turned,
#: off-centre: the focal lengths and the distortion need varied views)
BOARD_VIEWS = [([0.0, -0.25, 0.45], [0.0, 0.0], 0.0), ([0.2, -0.25, 0.4], [0.02, 0.0], 0.3),
               ([-0.2, -0.25, 0.4], [-0.02, 0.01], -0.3), ([0.0, 0.25, 0.45], [0.0, 0.0], 0.2),
               ([0.25, 0.1, 0.4], [0.0, 0.0], 1.2), ([-0.25, 0.05, 0.35], [0.0, 0.0], -1.0),
               ([0.05, -0.1, 0.35], [0.0, 0.0], 0.1), ([0.1, 0.2, 0.5], [0.0, -0.02], 2.5)]


def _board_views(dist=None):
    from flatvpc.realtime.vision import render_chessboard_on_floor

    intr = Intrinsics.from_matrix(K, 640, 480)
    return [(f"view{k}.png", render_chessboard_on_floor(
        Camera.from_look_at(intr, pos, look, roll), 9, 6, 0.025, dist_coeffs=dist))
        for k, (pos, look, roll) in enumerate(BOARD_VIEWS)]


@pytest.mark.parametrize("dist", [None, DIST])
def test_calibrate_camera_recovers_the_intrinsics_of_rendered_views(dist) -> None:
    """Views rendered through known intrinsics (and distortion): the focal lengths within
    0.5 % (measured: 0.02 % without distortion), the principal point within 1 px."""
    from flatvpc.realtime.calibration import Board, calibrate_camera

    calib = calibrate_camera(_board_views(dist), Board.parse("chessboard:9x6:0.025"))
    assert calib.views_used == calib.views == len(BOARD_VIEWS)
    assert (calib.width_px, calib.height_px) == (640, 480)
    np.testing.assert_allclose(np.diag(calib.K)[:2], np.diag(K)[:2], rtol=5e-3)
    np.testing.assert_allclose(calib.K[:2, 2], K[:2, 2], atol=1.0)
    assert calib.rms_px < 0.3
    # the distortion by its effect (k1, k2, k3 trade off where no view reaches the corners):
    # rays over the image's middle land within 1.5 px of where the true lens puts them
    # (measured: 0.6-0.8 px, mostly the principal point's offset)
    u, v = np.meshgrid(np.linspace(120, 520, 9), np.linspace(90, 390, 7))
    rays = np.column_stack((u.ravel(), v.ravel(), np.ones(u.size))) @ np.linalg.inv(K).T
    zero = np.zeros(3)
    true_px = cv2.projectPoints(rays, zero, zero, K, DIST if dist is not None else None)[0]
    got_px = cv2.projectPoints(rays, zero, zero, calib.K, calib.dist)[0]
    assert np.abs(true_px - got_px).max() < 1.5


def test_calibrate_camera_writes_a_camera_info_that_reads_back(tmp_path) -> None:
    """The CLI end to end: images on disk, the YAML read back, the report line."""
    from flatvpc import cli

    names = []
    for name, image in _board_views():
        cv2.imwrite(str(tmp_path / name), image)
        names.append(str(tmp_path / name))
    out = tmp_path / "cam.yaml"
    assert cli.main(["calibrate-camera", *names, "--board", "chessboard:9x6:0.025",
                     "--out", str(out)]) == 0
    K_r, d_r, w, h = read_intrinsics(out)
    np.testing.assert_allclose(np.diag(K_r)[:2], np.diag(K)[:2], rtol=5e-3)
    assert (w, h) == (640, 480) and d_r.size == 5


@pytest.mark.parametrize("board, needle", [
    ("chessboard:9x6", "expected chessboard:COLSxROWS:SQUARE_M"),
    ("charuco:9x6:0.025", "expected chessboard"), ("chessboard:9x9:0.025", "square board"),
    ("chessboard:9x6:-1", "must be > 0"),
    # before: 1e30 accepted (RMS 44142 px, a file written), 1e-30 an internal OpenCV error
    ("chessboard:9x6:1e30", "from 0.0001 to 10 m"), ("chessboard:9x6:1e-30", "from 0.0001")])
def test_calibrate_camera_names_a_bad_board(board, needle, tmp_path, capsys) -> None:
    from flatvpc import cli

    assert cli.main(["calibrate-camera", "x.png", "--board", board,
                     "--out", str(tmp_path / "c.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--board" in err[0] and needle in err[0]


def test_calibrate_camera_names_a_bad_image_and_too_few_views(tmp_path, capsys) -> None:
    from flatvpc import cli

    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640, 3), 128, np.uint8))
    (tmp_path / "text.png").write_text("not an image")
    out = str(tmp_path / "c.yaml")
    args = ["--board", "chessboard:9x6:0.025", "--out", out]
    assert cli.main(["calibrate-camera", str(tmp_path / "text.png"), *args]) == 2
    assert "text.png: cannot be read as an image" in capsys.readouterr().err
    assert cli.main(["calibrate-camera", str(blank), str(blank), *args]) == 2
    assert "found in 0 of 2 images; at least 3" in capsys.readouterr().err
    assert not (tmp_path / "c.yaml").exists()


# ----------------------------------------------------------------------------- issue 23: 16-18
def _written_views(tmp_path, views):
    names = []
    for name, image in views:
        cv2.imwrite(str(tmp_path / name), image)
        names.append(str(tmp_path / name))
    return names


@pytest.mark.parametrize("how, overwrite", [("same path", False), ("same path", True),
                                            ("other spelling", True), ("symlink", True),
                                            ("hard link", True)])
def test_calibrate_camera_never_writes_over_an_input_image(tmp_path, capsys, how,
                                                           overwrite) -> None:
    from flatvpc import cli

    names = _written_views(tmp_path, _board_views()[:3])
    before = (tmp_path / "view0.png").read_bytes()
    out = {"same path": names[0], "other spelling": str(tmp_path / "." / ".." / tmp_path.name
                                                         / "view0.png"),
           "symlink": str(tmp_path / "link.png"), "hard link": str(tmp_path / "hard.png")}[how]
    if how == "symlink":
        (tmp_path / "link.png").symlink_to(names[0])
    if how == "hard link":
        os.link(names[0], tmp_path / "hard.png")
    args = ["calibrate-camera", *names, "--board", "chessboard:9x6:0.025", "--out", out]
    assert cli.main(args + (["--overwrite"] if overwrite else [])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "is the input" in err[0], err
    assert (tmp_path / "view0.png").read_bytes() == before


def test_the_same_view_three_times_is_refused_saying_how_many_are_needed(tmp_path,
                                                                          capsys) -> None:
    """Before: accepted, fx 652 fy 595 (the truth 812.5, 809.75) at RMS 0.05 px."""
    from flatvpc import cli

    names = _written_views(tmp_path, _board_views()[:1])
    out = tmp_path / "cam.yaml"
    assert cli.main(["calibrate-camera", *names * 3, "--board", "chessboard:9x6:0.025",
                     "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "in 1 distinct orientation " in err[0], err
    assert "at least 3 distinct views are needed" in err[0] and not out.exists()


def test_views_whose_board_planes_are_alike_are_refused() -> None:
    """Three views from camera positions 10 cm apart, all looking at the board's centre: its
    plane turns by 2 to 7 degrees between them, and cy came out 24 px off (fx 2 %); views
    13 to 21 degrees apart pass (fx within 1 %); so do 8 varied views, each counted."""
    from flatvpc.realtime.calibration import MIN_TILT_DEG, Board, calibrate_camera
    from flatvpc.realtime.vision import render_chessboard_on_floor

    board = Board.parse("chessboard:9x6:0.025")
    intr = Intrinsics.from_matrix(K, 640, 480)
    shifted = [(f"s{i}.png", render_chessboard_on_floor(
        Camera.from_look_at(intr, [0.1 * i, -0.25, 0.45], [0.0, 0.0], 0.0), 9, 6, 0.025))
        for i in range(3)]
    with pytest.raises(ValueError, match=r"in [12] distinct orientations? \(at least 10 degrees"):
        calibrate_camera(shifted, board)
    assert MIN_TILT_DEG == 10.0
    calib = calibrate_camera(_board_views()[:3], board)
    assert calib.distinct_views == 3
    np.testing.assert_allclose(np.diag(calib.K)[:2], np.diag(K)[:2], rtol=0.01)
    assert calibrate_camera(_board_views(), board).distinct_views >= 5


def test_distinct_orientations_counts_planes_at_least_the_angle_apart() -> None:
    from flatvpc.realtime.calibration import distinct_orientations

    def tilt(deg: float) -> np.ndarray:
        return np.array([np.radians(deg), 0.0, 0.0])

    # 0, 4 and 9 degrees: one plane; 0 and 10: two; a turn about the normal: the same plane
    assert distinct_orientations([tilt(0), tilt(4), tilt(9)], 10.0) == 1
    assert distinct_orientations([tilt(0), tilt(10.5), tilt(21), tilt(5)], 10.0) == 3
    assert distinct_orientations([tilt(0), np.array([0.0, 0.0, 1.0])], 10.0) == 1


def _png_header(width: int, height: int) -> bytes:
    """A PNG of a ``width`` x ``height`` header and no pixel data (a few bytes that claim a
    huge image: decoding it would be an image bomb)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data)))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2,
                                                              0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b""))


@pytest.mark.parametrize("command", ["calibrate-camera", "calibrate-plane"])
@pytest.mark.parametrize("size, needle", [((1, 1), "1x1 px, too small to calibrate with"),
                                          ((20, 480), "20x480 px, too small"),
                                          ((8000, 8000), "8000x8000 px, larger than the "
                                                         "limit of 50 Mpx"),
                                          ((16000, 16000), "larger than the limit of 50 Mpx "
                                                           "(Image size (256000000 pixels)")])
def test_images_too_small_or_too_big_are_refused_naming_the_file(tmp_path, capsys, monkeypatch,
                                                                 command, size, needle) -> None:
    """Before: a 1 x 1 image gave an internal error from OpenCV; a 16,000 x 16,000 PNG was
    decoded (768 MB) before anything was said. The size is read from the header: the big
    one is never decoded (cv2.imread is not called)."""
    from flatvpc import cli

    path = tmp_path / "img.png"
    if size[0] >= 8000:
        path.write_bytes(_png_header(*size))
        monkeypatch.setattr(cv2, "imread", lambda *a, **k: pytest.fail("decoded"))
    else:
        cv2.imwrite(str(path), np.full((size[1], size[0], 3), 128, np.uint8))
    write_intrinsics_opencv(tmp_path / "cam.yaml", K, None, 640, 480)
    args = (["calibrate-camera", str(path), str(path), str(path), "--board",
             "chessboard:9x6:0.025"] if command == "calibrate-camera" else
            ["calibrate-plane", str(path), "--intrinsics", str(tmp_path / "cam.yaml"),
             "--marker-size", "0.2"])
    assert cli.main([*args, "--out", str(tmp_path / "out.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{path}: {needle}" in err[0], err
    assert not (tmp_path / "out.yaml").exists()


def test_read_image_refuses_a_file_opencv_cannot_decode_in_one_line(tmp_path) -> None:
    from flatvpc.realtime.calibration import read_image

    path = tmp_path / "cut.png"
    cv2.imwrite(str(path), np.full((480, 640, 3), 128, np.uint8))
    path.write_bytes(path.read_bytes()[:60])  # the header whole, the pixels cut
    with pytest.raises(ValueError, match=r"cut\.png: cannot be read as an image$"):
        read_image(path)
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.zeros((480, 640), np.uint8))
    assert read_image(grey).shape == (480, 640, 3)  # grey read as BGR, as cv2.imread does



# ------------------------------------------------------------ the audit: outputs, sizes, options
#: a 640 x 480 camera 0.8 m over the floor that sees the 0.2 m marker ~300 px wide
PLANE_INTR = Intrinsics(1250, 1250, 320, 240, 640, 480)
BOARD = "chessboard:9x6:0.025"


@functools.cache
def _views():
    """The board views of BOARD_VIEWS, rendered once for the module (the first three are
    of distinct orientations)."""
    return tuple(_board_views())


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


def _plane_inputs(tmp_path, size=(640, 480)):
    """floor.png (PLANE_INTR's camera, the marker at the floor's origin), resized to
    ``size``, and cam.yaml, PLANE_INTR's 640 x 480 intrinsics."""
    image = render_marker_on_floor(Camera.from_look_at(PLANE_INTR, *POSES[0]), 0.2)
    if size != (640, 480):
        image = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
    floor, cam = tmp_path / "floor.png", tmp_path / "cam.yaml"
    cv2.imwrite(str(floor), image)
    write_intrinsics_opencv(cam, PLANE_INTR.K, None, 640, 480)
    return str(floor), str(cam)


@pytest.mark.parametrize("target, overwrite, needle", [
    ("view0.png", False, "is the input"), ("view0.png", True, "is the input"),
    ("other.yaml", False, "exists (give --overwrite")])
def test_an_out_through_a_folder_not_made_yet_is_checked_where_it_lands(
        tmp_path, capsys, target, overwrite, needle) -> None:
    """D1. Before: ``--out newdir/../view0.png`` was checked as spelled (no such file, so
    neither there nor an input); then newdir was made and the YAML renamed onto the input
    image, exit 0."""
    from flatvpc import cli

    names = _written_views(tmp_path, _views()[:3])
    (tmp_path / "other.yaml").write_text("mine: 1\n")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    out = str(tmp_path / "newdir" / ".." / target)
    assert cli.main(["calibrate-camera", *names, "--board", BOARD, "--out", out]
                    + (["--overwrite"] if overwrite else [])) == 2
    err = _one_error(capsys)
    assert "--out" in err and needle in err, err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # no newdir either


@pytest.mark.parametrize("overwrite", [False, True])
def test_calibrate_plane_never_writes_over_its_intrinsics_through_a_new_folder(
        tmp_path, capsys, overwrite) -> None:
    """D2. Before: ``--out nd/../cam.yaml`` replaced the intrinsics file with the plane."""
    from flatvpc import cli

    floor, cam = _plane_inputs(tmp_path)
    before = (tmp_path / "cam.yaml").read_bytes()
    args = ["calibrate-plane", floor, "--intrinsics", cam, "--marker-size", "0.2",
            "--out", str(tmp_path / "nd" / ".." / "cam.yaml")]
    assert cli.main(args + (["--overwrite"] if overwrite else [])) == 2
    err = _one_error(capsys)
    assert "--out" in err and f"is the input {cam}" in err, err
    assert (tmp_path / "cam.yaml").read_bytes() == before and not (tmp_path / "nd").exists()


@pytest.mark.parametrize("command", ["calibrate-camera", "calibrate-plane"])
def test_overwrite_replaces_only_a_file_flatvpc_wrote(tmp_path, capsys, command) -> None:
    """D3. Before: ``--out photo.png --overwrite`` replaced any file (a photo, notes) with
    the YAML. Now only a file starting with flatvpc's marker line is replaced: the command's
    own earlier output is, the photo is not."""
    from flatvpc import cli

    if command == "calibrate-camera":
        args = ["calibrate-camera", *_written_views(tmp_path, _views()[:3]), "--board", BOARD]
    else:
        floor, cam = _plane_inputs(tmp_path)
        args = ["calibrate-plane", floor, "--intrinsics", cam, "--marker-size", "0.2"]
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), np.full((48, 64, 3), 200, np.uint8))
    before = photo.read_bytes()
    assert cli.main([*args, "--out", str(photo), "--overwrite"]) == 2
    err = _one_error(capsys)
    assert "--out" in err and "is not a file flatvpc wrote" in err, err
    assert photo.read_bytes() == before
    out = tmp_path / "out.yaml"
    assert cli.main([*args, "--out", str(out)]) == 0
    first = out.read_text()
    assert cli.main([*args, "--out", str(out), "--overwrite"]) == 0  # its own output: replaced
    assert out.read_text() == first and capsys.readouterr().err == ""


def test_calibration_files_carry_the_marker_and_still_read(tmp_path) -> None:
    """D3. The marker is a YAML comment: first in the ROS camera_info and plane files, after
    the ``%YAML`` header (which must come first) in OpenCV's; every reader still reads them."""
    from flatvpc.realtime.calibration import CameraCalibration, camera_info_yaml
    from flatvpc.report.atomic import FILE_MARKER, is_flatvpc_file

    ros = tmp_path / "ros.yaml"
    ros.write_text(camera_info_yaml(CameraCalibration(K, DIST, 640, 480, 0.1, 3, 3, 3)))
    plane = tmp_path / "plane.yaml"
    write_plane(plane, PlaneCalibration(np.array([2.1, 0.1, 0.0]), np.array([0, 0.2, 1.0]), 0.0))
    ocv = tmp_path / "ocv.yml"
    write_intrinsics_opencv(ocv, K, DIST, 640, 480)
    assert ros.read_text().startswith(f"{FILE_MARKER} calibrate-camera")
    assert plane.read_text().startswith(f"{FILE_MARKER} calibrate-plane")
    assert ocv.read_text().startswith("%YAML") and all(map(is_flatvpc_file, (ros, plane, ocv)))
    import yaml

    assert yaml.safe_load(ros.read_text())["image_width"] == 640  # what ROS's parser sees
    for path in (ros, ocv):
        K_r, d_r, w, h = read_intrinsics(path)
        np.testing.assert_allclose(K_r, K)
        np.testing.assert_allclose(d_r, DIST)
        assert (w, h) == (640, 480)
    fs = cv2.FileStorage(str(ocv), cv2.FILE_STORAGE_READ)
    assert fs.getNode("image_width").real() == 640
    fs.release()
    assert read_plane(plane).tvec[2] == 1.0


def test_an_image_of_another_size_than_the_intrinsics_is_refused(tmp_path, capsys) -> None:
    """W1. Before: a 1280 x 960 image with 640 x 480 intrinsics gave a plane file, exit 0 (a
    wrong pose: the principal point and focal lengths are in the calibrated size's pixels)."""
    from flatvpc import cli

    floor, cam = _plane_inputs(tmp_path, size=(1280, 960))
    out = tmp_path / "plane.yaml"
    assert cli.main(["calibrate-plane", floor, "--intrinsics", cam, "--marker-size", "0.2",
                     "--out", str(out)]) == 2
    err = _one_error(capsys)
    assert f"{floor}: 1280x960 px, but --intrinsics {cam} is for 640x480 px" in err, err
    assert not out.exists()


_OCV_HEAD = ("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
             "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
             "   data: [ 812.5, 0., 318.25, 0., 809.75, 241.5, 0., 0., 1. ]\n"
             "distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n"
             "   data: [ -0.21, 0.047, 0.0012, -0.0008, 0. ]\n")


@pytest.mark.parametrize("text, old, new, needle", [
    # cv2.FileStorage reads a word as 1.8e308, which passed as an integer
    ("ocv", "image_width: 640", "image_width: wide", "image_width must be a whole number"),
    ("ocv", "image_height: 480", "image_height: 1e300", "image_height must be a whole number"),
    ("ocv", "-0.21,", "1e9,", "distortion_coefficients: 1e+09 is no lens's"),
    ("ros", "image_width: 640", "image_width: 1.0e+308", "image_width must be a whole number"),
    ("ros", "[-0.21,", "[-2.0e+3,", "distortion_coefficients: -2000 is no lens's"),
    ("ros2", "width: 640", "width: wide", "width must be a whole number of pixels"),
    ("ros2", "- -0.21", "- 5.0e+4", "d: 50000 is no lens's distortion (at most 1000"),
])
def test_absurd_sizes_and_distortions_are_refused_naming_the_file_and_key(
        tmp_path, text, old, new, needle) -> None:
    """W2. Before: ``image_width: wide`` (OpenCV) was read as 1.797e308 and accepted, as was
    a distortion of 1e9, which later made solvePnP "find no marker pose" naming the image."""
    source = {"ocv": _OCV_HEAD, "ros": ROS_YAML, "ros2": ROS2_YAML}[text]
    assert old in source
    path = tmp_path / "cam.yaml"
    path.write_text(source.replace(old, new, 1))
    with pytest.raises(ValueError) as exc:
        read_intrinsics(path)
    assert str(exc.value).startswith(f"{path}: ") and needle in str(exc.value), exc.value


def test_calibrate_plane_names_the_intrinsics_key_of_an_absurd_size(tmp_path, capsys) -> None:
    """W2 through the CLI: one line naming the intrinsics file and the key, not the image."""
    from flatvpc import cli

    floor, _ = _plane_inputs(tmp_path)
    cam = tmp_path / "wide.yaml"
    cam.write_text(_OCV_HEAD.replace("image_width: 640", "image_width: wide"))
    assert cli.main(["calibrate-plane", floor, "--intrinsics", str(cam), "--marker-size", "0.2",
                     "--out", str(tmp_path / "plane.yaml")]) == 2
    err = _one_error(capsys)
    assert f"{cam}: image_width must be a whole number" in err and floor not in err, err


def test_a_calibration_that_does_not_fit_its_images_is_refused_naming_them(
        tmp_path, capsys, monkeypatch) -> None:
    """T1. Corners 8 px off where a camera would see them (a board that is not flat, a
    wrong board): before, RMS 10.9 px was written as intrinsics, exit 0 (the audit's 1e30 m
    board: RMS 44,142 px). Now over MAX_RMS_PX it is refused, naming the images."""
    from flatvpc import cli
    from flatvpc.realtime import calibration

    found = calibration.find_board
    rng = np.random.default_rng(0)

    def off(image, board):
        corners = found(image, board)
        return None if corners is None else (corners + rng.normal(0, 8, corners.shape)
                                             ).astype(np.float32)

    monkeypatch.setattr(calibration, "find_board", off)
    names = _written_views(tmp_path, _views())
    out = tmp_path / "cam.yaml"
    assert cli.main(["calibrate-camera", *names, "--board", BOARD, "--out", str(out)]) == 2
    err = _one_error(capsys)
    assert "RMS reprojection error is" in err and f"over {calibration.MAX_RMS_PX:g} px" in err
    assert f"the worst) and the {len(names) - 1} other images" in err, err
    assert any(f"error: {name} (" in err for name in names) and not out.exists(), err


@pytest.mark.parametrize("size, needle", [("nan", "finite number > 0, got nan"),
                                          ("-0.2", "> 0, got -0.2"), ("0", "> 0, got 0"),
                                          ("1e300", "<= 10 m, got 1e+300")])
def test_calibrate_plane_names_a_bad_marker_size(tmp_path, capsys, size, needle) -> None:
    """V8. Before: nan and -0.2 gave "floor.png: marker_size_m must be > 0", 1e300
    "floor.png: rvec must be 3 finite numbers": the image named for an option's fault."""
    from flatvpc import cli

    floor, cam = _plane_inputs(tmp_path)
    assert cli.main(["calibrate-plane", floor, "--intrinsics", cam, "--marker-size", size,
                     "--out", str(tmp_path / "plane.yaml")]) == 2
    err = _one_error(capsys)
    assert err.startswith("flatvpc: error: --marker-size") and needle in err, err
    assert "floor.png" not in err
