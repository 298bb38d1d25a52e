"""The plant off the unicycle (``sim/plant.py``) against independent computations: a far
finer integration of the same wheel dynamics, the unicycle itself when nothing is off, the
closed-form first-order lag, the delay line, and the marker's parallax by projecting the
raised point through the camera's own R, T."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatvpc.models import unicycle
from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.sim import plant as P
from flatvpc.sim.scenario import ScenarioError, build, shipped_text

TE = 0.1


def _fine(plant: P.PlantModel, x: np.ndarray, wheels0: np.ndarray, target: np.ndarray,
          Te: float, n: int = 20000) -> np.ndarray:
    """Euler on the wheel ODE and the unicycle with n steps: an independent integration."""
    # without a lag the wheels take their command at once
    wheels = wheels0.astype(float).copy() if plant.motor_lag_s > 0 else target.copy()
    x = x.astype(float).copy()
    h = Te / n
    for _ in range(n):
        v, w = P.ground_command(plant, wheels).tolist()
        x = x + h * np.array([v * math.cos(x[2]), v * math.sin(x[2]), w])
        if plant.motor_lag_s > 0:
            wheels = wheels + h * (target - wheels) / plant.motor_lag_s
        else:
            wheels = target.copy()
    return x


@settings(max_examples=25, deadline=None)
@given(st.floats(0, 0.1), st.floats(0, 0.1), st.floats(0.95, 1.05), st.floats(-0.02, 0.02),
       st.one_of(st.just(0.0), st.floats(0.01, 0.12)), st.floats(-0.3, 0.3), st.floats(-2.0, 2.0))
def test_a_period_matches_a_far_finer_integration(sl, sr, radius, bias, lag, v, w):
    plant = P.PlantModel(sl, sr, radius, bias, lag)
    x0 = np.array([0.1, 0.2, 0.7])
    state = P.PlantState(np.array([0.05, -0.02]), ())
    x1, new, _ = P.advance(plant, state, x0, np.array([v, w]), TE)
    target = P.wheel_commands(plant, np.array([v, w]))
    ref = _fine(plant, x0, state.wheels_mps, target, TE)
    assert np.abs(x1 - ref).max() < 1e-5  # 20 exact-arc substeps against 20,000 Euler steps
    if lag > 0:
        expect = target + (state.wheels_mps - target) * math.exp(-TE / lag)
        assert np.allclose(new.wheels_mps, expect, atol=1e-12)


@given(st.floats(-0.3, 0.3), st.floats(-3.0, 3.0))
def test_a_plant_with_nothing_off_is_the_unicycle(v, w):
    plant = P.PlantModel()
    assert plant.is_exact
    x0 = np.array([0.3, -0.1, 1.2])
    x1, _, mean = P.advance(plant, plant.initial_state(), x0, np.array([v, w]), TE)
    assert np.allclose(x1, unicycle.step_exact(x0, np.array([v, w]), TE), atol=1e-12)
    assert np.allclose(mean, [v, w], atol=1e-12)


def test_slip_and_radius_scale_the_ground_speeds_and_bias_turns():
    plant = P.PlantModel(slip_left=0.02, slip_right=0.04, radius_scale=1.01, w_bias_radps=0.005)
    u = np.array([0.2, 0.0])
    v, w = P.ground_command(plant, P.wheel_commands(plant, u)).tolist()
    assert v == pytest.approx(0.2 * 1.01 * (0.98 + 0.96) / 2)
    assert w == pytest.approx(0.2 * 1.01 * (0.96 - 0.98) / 0.052 + 0.005)


def test_a_delay_of_k_periods_acts_k_periods_later():
    plant = P.PlantModel(delay_steps=2)
    state, x = plant.initial_state(), np.array([0.0, 0.0, 0.0])
    moved = []
    for _ in range(4):
        x_new, state, mean = P.advance(plant, state, x, np.array([0.1, 0.0]), TE)
        moved.append(float(mean[0]))
        x = x_new
    assert moved == pytest.approx([0.0, 0.0, 0.1, 0.1])


@given(st.floats(0.005, 0.2))
def test_the_marker_camera_sees_the_raised_point(h):
    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.1, -1.0, 1.4], [0.0, 0.4])
    raised = P.marker_camera(cam, h)
    xy = np.array([0.05, 0.45])
    p = cam.R_plane_to_cam @ np.array([*xy, h]) + cam.T_plane_to_cam_m
    uv = cam.intrinsics.K @ p
    assert np.allclose(raised.project(xy), uv[:2] / uv[2], atol=1e-9)
    assert raised.height_m == pytest.approx(cam.height_m - h)


def test_the_plant_section_is_strict():
    text = shipped_text("exp1") + "\n[plant]\nslip_left = 0.02\nmotor_lag_s = 0.06\n"
    import tomllib

    sc = build(tomllib.loads(text), "p.toml")
    assert sc.plant is not None and sc.plant.slip_left == 0.02 and sc.plant.motor_lag_s == 0.06
    assert build(tomllib.loads(shipped_text("exp1")), "q.toml").plant is None
    for bad in ("slip_left = 0.7", "delay_steps = 9", "colour = 1", "motor_lag_s = -1"):
        with pytest.raises(ScenarioError, match=r"p\.toml: plant"):
            build(tomllib.loads(shipped_text("exp1") + f"\n[plant]\n{bad}\n"), "p.toml")
