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
