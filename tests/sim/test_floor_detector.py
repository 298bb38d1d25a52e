"""The simulated detector told the marker's height (``[measurement] marker_height_m``)
reports the floor point's image point, as the camera sees the raised marker."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flatvpc.sim.plant import marker_camera
from flatvpc.sim.process import FloorDetector
from flatvpc.sim.scenario import load_shipped

CAMERA = load_shipped("exp1").true_camera


@given(x=st.floats(-0.4, 0.4), y=st.floats(0.1, 0.9), h=st.floats(0.005, 0.1))
@settings(max_examples=40, deadline=None)
def test_the_raised_marker_is_mapped_to_its_floor_point(x: float, y: float, h: float) -> None:
    floor_px = CAMERA.project(np.array([x, y]))
    marker_px = marker_camera(CAMERA, h).project(np.array([x, y]))  # independent: the pose
    got = FloorDetector(CAMERA, h).floor_px(marker_px)
    assert np.linalg.norm(got - floor_px) < 1e-6
    # what it corrects: the parallax of a marker 3 cm up is pixels, not a rounding
    if h >= 0.03:
        assert np.linalg.norm(marker_px - floor_px) > 2.0


def test_not_detected_stays_not_detected() -> None:
    assert np.all(np.isnan(FloorDetector(CAMERA, 0.03).floor_px(np.full(2, np.nan))))


def test_a_pixel_above_the_raised_planes_horizon_is_no_floor_point() -> None:
    """Before: back-projected anyway, it gave a finite, mirrored pixel ((320, -2106.7) px
    for (320, -2000) px at 5 cm on exp1's camera)."""
    detector = FloorDetector(CAMERA, 0.05)
    a, b, c = detector.raised.horizon_line
    assert not a * 320.0 + b * -2000.0 + c > 0  # the pixel is above that horizon
    assert np.all(np.isnan(detector.floor_px(np.array([320.0, -2000.0]))))
    assert np.all(np.isfinite(detector.floor_px(np.array([320.0, 300.0]))))
