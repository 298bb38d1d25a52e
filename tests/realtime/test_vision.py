"""Vision: synthetic renders of the robot, ArUco and blob detection, frame sources."""

from __future__ import annotations

import time

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from flatvpc.models.camera import Camera, Intrinsics  # noqa: E402
from flatvpc.realtime.vision import (  # noqa: E402
    ArucoDetector,
    BlobDetector,
    FolderSource,
    Frame,
    MarkerSpec,
    SyntheticRenderer,
    VideoSource,
)

CAM = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0, -1.2, 1.5], [0, 0.5])
K = CAM.intrinsics.K
MARKER = MarkerSpec(size_m=0.05, height_m=0.03, offset_m=(0.01, 0.0))
DIST = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])


def postures(n: int, seed: int = 1) -> list[np.ndarray]:
    """Robot postures whose axle middle is seen in the lower part of the image (v >= 240
    px, where the 5 cm marker is at least ~20 px wide), with any heading."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        xy = CAM.back_project([rng.uniform(60, 580), rng.uniform(240, 440)])
        out.append(np.array([xy[0], xy[1], rng.uniform(-np.pi, np.pi)]))
    return out


def detection_errors(renderer: SyntheticRenderer, detector: ArucoDetector,
                     xs: list[np.ndarray]) -> np.ndarray:
    errs = []
    for x in xs:
        det = detector.detect(renderer.render(x))
        assert det.found, f"marker not found at posture {x}"
        assert det.corners_px is not None and det.corners_px.shape == (4, 2)
        errs.append(np.linalg.norm(det.uv_px - CAM.project(x[:2])))
    return np.array(errs)


# ----------------------------------------------------------------------------- marker
def test_marker_spec_validates() -> None:
    with pytest.raises(ValueError, match="size_m must be > 0"):
        MarkerSpec(size_m=0.0)
    with pytest.raises(ValueError, match="height_m must be >= 0"):
        MarkerSpec(height_m=-0.01)
    with pytest.raises(ValueError, match="unknown ArUco dictionary 'DICT_9X9'"):
        MarkerSpec(dictionary="DICT_9X9")
    with pytest.raises(ValueError, match=r"marker_id must be an integer in \[0, 49\]"):
        MarkerSpec(marker_id=50)
    with pytest.raises(ValueError, match="offset_m"):
        MarkerSpec(offset_m=(0.0, np.nan))
    np.testing.assert_allclose(MARKER.axle_in_marker_m, [-0.01, 0.0, -0.03])


# ----------------------------------------------------------------------------- ArUco
def test_aruco_finds_the_axle_point_within_half_a_pixel() -> None:
    renderer = SyntheticRenderer(CAM, MARKER)
    errs = detection_errors(renderer, ArucoDetector(K, None, MARKER, floor=CAM), postures(25))
    print(f"\nArUco (floor plane known), 25 postures: max {errs.max():.3f} px, "
          f"mean {errs.mean():.3f} px")
    assert errs.max() < 0.5


def test_aruco_with_lens_distortion_within_one_pixel() -> None:
    renderer = SyntheticRenderer(CAM, MARKER, dist_coeffs=DIST)
    detector = ArucoDetector(K, DIST, MARKER, floor=CAM)
    errs = detection_errors(renderer, detector, postures(15, seed=2))
    print(f"\nArUco, distortion k1=-0.2 k2=0.05: max {errs.max():.3f} px")
    assert errs.max() < 1.0
    # ignoring the distortion costs pixels: the detector does undistort
    x = np.array([0.35, -0.1, 0.4])
    naive = ArucoDetector(K, None, MARKER, floor=CAM).detect(renderer.render(x))
    assert np.linalg.norm(naive.uv_px - CAM.project(x[:2])) > 3.0


def test_aruco_with_sensor_noise_within_one_pixel() -> None:
    renderer = SyntheticRenderer(CAM, MARKER, noise_std=3.0, rng=np.random.default_rng(5))
    errs = detection_errors(renderer, ArucoDetector(K, None, MARKER, floor=CAM),
                            postures(15, seed=3))
    print(f"\nArUco, noise 3 grey levels: max {errs.max():.3f} px")
    assert errs.max() < 1.0


def test_aruco_pose_from_pnp_when_the_marker_is_large_enough() -> None:
    """Without the floor plane, IPPE_SQUARE + LM: fine when the marker spans ~40 px."""
    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0, -0.5, 0.6], [0, 0.2])
    renderer = SyntheticRenderer(cam, MARKER)
    detector = ArucoDetector(cam.intrinsics.K, None, MARKER)
    rng = np.random.default_rng(4)
    errs = []
    for _ in range(12):
        xy = cam.back_project([rng.uniform(100, 540), rng.uniform(100, 400)])
        x = np.array([xy[0], xy[1], rng.uniform(-np.pi, np.pi)])
        det = detector.detect(renderer.render(x))
        assert det.found
        errs.append(np.linalg.norm(det.uv_px - cam.project(x[:2])))
    print(f"\nArUco (PnP), camera 0.8 m away: max {max(errs):.3f} px")
    assert max(errs) < 1.0


def test_hidden_or_other_marker_is_not_found() -> None:
    renderer = SyntheticRenderer(CAM, MARKER)
    x = np.array([0.1, 0.1, 0.3])
    hidden = ArucoDetector(K, None, MARKER).detect(renderer.render(x, hide_marker=True))
    assert not hidden.found and hidden.uv_px is None and hidden.corners_px is None
    assert hidden.detect_s > 0
    other = MarkerSpec(marker_id=7, size_m=0.05, height_m=0.03, offset_m=(0.01, 0.0))
    assert not ArucoDetector(K, None, other).detect(renderer.render(x)).found
    assert ArucoDetector(K, None, MARKER).detect(renderer.render(x)).found


def test_renderer_noise_is_seeded_gaussian() -> None:
    x = np.array([0.0, 0.0, 0.0])
    clean = SyntheticRenderer(CAM, MARKER).render(x).astype(float)
    a = SyntheticRenderer(CAM, MARKER, noise_std=3.0, rng=np.random.default_rng(9)).render(x)
    b = SyntheticRenderer(CAM, MARKER, noise_std=3.0, rng=np.random.default_rng(9)).render(x)
    np.testing.assert_array_equal(a, b)
    diff = a.astype(float) - clean
    assert abs(diff.mean()) < 0.05
    assert diff.std() == pytest.approx(3.0, abs=0.1)
    with pytest.raises(ValueError, match="needs a numpy Generator"):
        SyntheticRenderer(CAM, MARKER, noise_std=1.0)


def test_detection_time_is_measured() -> None:
    """The detector reports its own time (the speed itself is measured by
    benchmarks/bench_vision.py, not asserted here)."""
    renderer = SyntheticRenderer(CAM, MARKER, noise_std=2.0, rng=np.random.default_rng(0))
    detector = ArucoDetector(K, None, MARKER, floor=CAM)
    render_s, detect_s = [], []
    for x in postures(20, seed=6):
        t0 = time.perf_counter()
        image = renderer.render(x)
        render_s.append(time.perf_counter() - t0)
        assert image.shape == (480, 640, 3) and image.dtype == np.uint8
        detect_s.append(detector.detect(image).detect_s)
    assert all(0.0 < t < 10.0 for t in detect_s) and all(t > 0.0 for t in render_s)


# ----------------------------------------------------------------------------- blob
def test_blob_detector_centroid_with_and_without_distortion() -> None:
    floor = SyntheticRenderer(CAM, MARKER).floor_image
    target = np.array([0.12, 0.05])
    for dist in (None, DIST):
        image = floor.copy()
        if dist is None:
            centre = CAM.project(target)
        else:  # where the true (distorted) camera sees the floor point
            p = CAM.R_plane_to_cam @ [*target, 0.0] + CAM.T_plane_to_cam_m
            centre = cv2.projectPoints(p.reshape(1, 1, 3), np.zeros(3), np.zeros(3), K,
                                       dist)[0].reshape(2)
        c16 = tuple(int(v) for v in np.round(centre * 16))
        cv2.circle(image, c16, 12 * 16, (0, 0, 255), -1, cv2.LINE_AA, 4)  # red disc
        det = BlobDetector(K, dist, (170, 120, 80), (10, 255, 255)).detect(image)
        assert det.found and det.corners_px is None
        err = np.linalg.norm(det.uv_px - CAM.project(target))
        print(f"\nblob centroid error ({'distorted' if dist is not None else 'pinhole'}): "
              f"{err:.3f} px")
        assert err < 0.3
    green = BlobDetector(K, None, (50, 120, 80), (70, 255, 255))
    assert not green.detect(image).found
    assert not BlobDetector(K, None, (170, 120, 80), (10, 255, 255),
                            min_area_px=1e6).detect(image).found


# ----------------------------------------------------------------------------- sources
def test_folder_source_in_sorted_order(tmp_path) -> None:
    for i in (2, 0, 1):
        cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), np.full((4, 6, 3), 10 * i, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    source = FolderSource(tmp_path)
    frames = [source.grab() for _ in range(3)]
    assert all(isinstance(f, Frame) for f in frames)
    assert [int(f.image[0, 0, 0]) for f in frames] == [0, 10, 20]
    assert frames[0].image.shape == (4, 6, 3)
    assert frames[0].t_s <= frames[1].t_s <= frames[2].t_s
    assert source.grab() is None
    source.close()
    with pytest.raises(ValueError, match="no images matching"):
        FolderSource(tmp_path, pattern="*.jpg")
    with pytest.raises(ValueError, match="is not a folder"):
        FolderSource(tmp_path / "missing")


def test_video_source(tmp_path) -> None:
    with pytest.raises(ValueError, match="cannot open video source"):
        VideoSource(str(tmp_path / "missing.avi"))
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    if not writer.isOpened():
        pytest.skip("no MJPG video writer in this OpenCV build")
    for i in range(3):
        writer.write(np.full((48, 64, 3), 60 * i, np.uint8))
    writer.release()
    with VideoSource(path) as source:
        frames = [source.grab() for _ in range(3)]
        assert all(f is not None and f.image.shape == (48, 64, 3) for f in frames)
        assert [round(float(f.image.mean()) / 60) for f in frames] == [0, 1, 2]
        assert source.grab() is None
