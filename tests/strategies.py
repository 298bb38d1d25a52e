"""Hypothesis strategies shared by the tests: cameras in any posture that sees the floor,
and robot states and motions in front of them."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from flatvpc.models.camera import Camera, Intrinsics

finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def cameras(draw: st.DrawFn, max_tilt_ratio: float = 8.0) -> Camera:
    """A camera at height 0.3-3 m, looking at a floor point up to ``max_tilt_ratio`` heights
    away (from straight down to ~83 degrees from the vertical), any yaw and any roll."""
    h = draw(st.floats(0.3, 3.0))
    yaw = draw(st.floats(-np.pi, np.pi))
    reach = draw(st.floats(0.0, max_tilt_ratio)) * h
    roll = draw(st.floats(-np.pi, np.pi))
    cx, cy = draw(st.floats(-2.0, 2.0)), draw(st.floats(-2.0, 2.0))
    f = draw(st.floats(300.0, 1500.0))
    aspect = draw(st.floats(0.8, 1.25))
    intr = Intrinsics(f, f * aspect, draw(st.floats(200.0, 440.0)), draw(st.floats(150.0, 330.0)))
    target = [cx + reach * np.cos(yaw), cy + reach * np.sin(yaw)]
    return Camera.from_look_at(intr, [cx, cy, h], target, roll)


@st.composite
def camera_and_state(draw: st.DrawFn) -> tuple[Camera, np.ndarray]:
    """A camera and a robot posture near the floor point on its optical axis."""
    cam = draw(cameras())
    # the optical axis meets the floor at the principal point
    centre = cam.back_project([cam.intrinsics.u0_px, cam.intrinsics.v0_px])
    r = 0.2 * cam.height_m
    x = centre[0] + draw(st.floats(-r, r))
    y = centre[1] + draw(st.floats(-r, r))
    th = draw(st.floats(-np.pi, np.pi))
    return cam, np.array([x, y, th])


def speeds(min_abs: float = 0.05, max_abs: float = 0.5) -> st.SearchStrategy[float]:
    """Linear speeds bounded away from zero, both signs (m/s)."""
    mag = st.floats(min_abs, max_abs)
    return st.tuples(mag, st.sampled_from([-1.0, 1.0])).map(lambda t: t[0] * t[1])
