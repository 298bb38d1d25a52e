"""The controller's measurement argument (None = not detected), ``reset`` and the way out of
an internal model that left the camera's projection domain (``ModelLeftImageError``)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.control import (
    FlatModel,
    ModelLeftImageError,
    ModelSpec,
    StepStatus,
    VisualPredictiveController,
)
from flatvpc.models import unicycle
from tests.control.common import CAM, MODELS, TE, X0, Y0, circle_reference, config

#: Backwards at 40 m/s for one period from X0: 4 m back along the heading, behind the camera.
AWAY = (-40.0, 0.0)


def _run(ctrl: VisualPredictiveController, steps: int, start: int = 0) -> np.ndarray:
    """Closed loop with the controller's own camera as the process (model camera 5 % off)."""
    x = ctrl.model_state
    for k in range(start, start + steps):
        res = ctrl.step(CAM.project(x[:2]), circle_reference(CAM, k, ctrl.config.horizon.Np))
        x = unicycle.step_exact(x, res.u, TE)
    return x


def _pair(model: ModelSpec) -> tuple[VisualPredictiveController, VisualPredictiveController]:
    model_cam = CAM.with_intrinsics(CAM.intrinsics.scaled(1.05))  # d is not zero
    return (VisualPredictiveController(config(model=model), model_cam, X0),
            VisualPredictiveController(config(model=model), model_cam, X0))


# --------------------------------------------------------------------------- None measurement
@pytest.mark.parametrize("model", MODELS)
def test_none_measurement_is_a_lost_detection_like_nan(model):
    a, b = _pair(model)
    _run(a, 8)
    _run(b, 8)
    d_before = a.step(Y0, circle_reference(CAM, 8, 10)).disturbance_px
    b.step(Y0, circle_reference(CAM, 8, 10))
    ref = circle_reference(CAM, 9, 10)
    ra, rb = a.step(None, ref), b.step([np.nan, np.nan], ref)
    assert ra.status is StepStatus.INVALID_MEASUREMENT and not ra.measurement_valid
    assert np.array_equal(ra.u, rb.u) and ra.status is rb.status
    assert np.array_equal(ra.disturbance_px, d_before) and np.array_equal(rb.disturbance_px, d_before)
    assert np.array_equal(a.model_state, b.model_state)
    assert np.linalg.norm(d_before) > 1.0


@pytest.mark.parametrize(("bad", "error"), [
    ([1.0, 2.0, 3.0], ValueError), ([1.0], ValueError), ([], ValueError),
    ([[1.0, 2.0], [3.0, 4.0]], ValueError), ([[[1.0, 2.0]]], ValueError),
    ("ab", TypeError), ({"u": 1.0}, TypeError), ([True, False], TypeError),  # not numbers
])
def test_wrong_measurement_names_y_measured_px_and_changes_nothing(bad, error):
    ctrl = VisualPredictiveController(config(), CAM, X0)
    ctrl.step(Y0, circle_reference(CAM, 0, 10))
    before = (ctrl.model_state, ctrl.last_command)
    with pytest.raises(error, match=r"^y_measured_px must be 2 numbers, got"):
        ctrl.step(bad, circle_reference(CAM, 1, 10), u_applied_prev=(0.1, 0.0))
    assert np.array_equal(ctrl.model_state, before[0])
    assert np.array_equal(ctrl.last_command, before[1])


def test_wrong_applied_command_names_u_applied_prev():
    ctrl = VisualPredictiveController(config(), CAM, X0)
    with pytest.raises(ValueError, match=r"^u_applied_prev must be 2 numbers, got shape \(3,\)"):
        ctrl.step(Y0, circle_reference(CAM, 0, 10), u_applied_prev=(0.1, 0.0, 0.0))
    with pytest.raises(TypeError, match="lead_s must be a real number, got str"):
        ctrl.step(Y0, circle_reference(CAM, 0, 10), lead_s="0.01")


# --------------------------------------------------------------------------- reset
@pytest.mark.parametrize("model", MODELS)
def test_reset_makes_a_used_controller_equal_to_a_new_one(model):
    used, fresh = _pair(model)
    _run(used, 15)
    x_new = np.array([-0.1, 0.4, -0.5])
    used.reset(x_new, u_prev=(0.2, 0.5))
    fresh = VisualPredictiveController(fresh.config, fresh.camera, x_new, (0.2, 0.5))
    assert np.array_equal(used.model_state, x_new)
    assert np.array_equal(used.last_command, [0.2, 0.5])
    for k in range(5):
        y = CAM.project(used.model_state[:2]) + np.array([3.0, -2.0])
        ref = circle_reference(CAM, 20 + k, 10)
        ru, rf = used.step(y, ref), fresh.step(y, ref)
        assert np.array_equal(ru.u, rf.u) and ru.status is rf.status
        assert np.array_equal(ru.disturbance_px, rf.disturbance_px)
        assert ru.iterations == rf.iterations


@pytest.mark.parametrize(("x0", "needle"), [
    ([0.0, -5.0, 0.0], r"^x0_m_rad: floor point \[0.0, -5.0\] m is behind the camera"),
    ([0.0, np.nan, 0.0], r"^x0_m_rad \(the model posture\) must be 3 finite numbers"),
    ([0.0, 0.3], r"^x0_m_rad \(the model posture\) must be 3 finite numbers, got \[0.0, 0.3\]"),
    ("abc", r"^x0_m_rad \(the model posture\) must be 3 finite numbers, got str 'abc'"),
])
def test_reset_validates_like_the_constructor_and_changes_nothing(x0, needle):
    ctrl = VisualPredictiveController(config(), CAM, X0)
    _run(ctrl, 3)
    before = (ctrl.model_state, ctrl.last_command)
    error = TypeError if isinstance(x0, str) else ValueError  # a str is not numbers
    with pytest.raises(error, match=needle):
        ctrl.reset(x0)
    with pytest.raises(error, match=needle):
        VisualPredictiveController(config(), CAM, x0)
    assert np.array_equal(ctrl.model_state, before[0])
    assert np.array_equal(ctrl.last_command, before[1])
    with pytest.raises(ValueError, match="u_prev must be 2 numbers"):
        ctrl.reset(X0, u_prev=(0.0,))


# --------------------------------------------------------------------------- leaving the image
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("lead_s", [0.0, 0.03])
def test_model_behind_the_camera_raises_and_reset_recovers(model, lead_s):
    ctrl = VisualPredictiveController(config(model=model), CAM, X0)
    ctrl.step(Y0, circle_reference(CAM, 0, 10), lead_s=lead_s)
    before = (ctrl.model_state, ctrl.last_command)
    with pytest.raises(ModelLeftImageError, match=r"left the camera's projection domain .* "
                                                  r"behind the camera.*call reset\(x0\)") as exc:
        ctrl.step(Y0, circle_reference(CAM, 1, 10), u_applied_prev=AWAY, lead_s=lead_s)
    assert isinstance(exc.value, ValueError)
    # it really is behind the camera where the command would take effect: the last period
    # replayed with AWAY from where the first command took effect (X0: it started at rest),
    # then AWAY running for lead_s
    x_eff = unicycle.step_exact(unicycle.step_exact(X0, AWAY, TE - lead_s), AWAY, lead_s)
    assert CAM.depth_m(x_eff[:2]) < 0
    # the step that raised kept what the robot executed (the model replayed with AWAY), so
    # the controller stays unusable until reset: the same call, or one without an applied
    # command, raises again
    assert not np.array_equal(ctrl.model_state, before[0])
    assert np.allclose(ctrl.model_state, unicycle.step_exact(X0, AWAY, TE - lead_s), atol=1e-12)
    assert np.array_equal(ctrl.last_command, AWAY)
    with pytest.raises(ModelLeftImageError):
        ctrl.step(Y0, circle_reference(CAM, 1, 10), u_applied_prev=AWAY, lead_s=lead_s)
    with pytest.raises(ModelLeftImageError):
        ctrl.step(Y0, circle_reference(CAM, 1, 10), lead_s=lead_s)
    ctrl.reset(X0)
    res = ctrl.step(Y0, circle_reference(CAM, 2, 10), lead_s=lead_s)
    assert res.status is StepStatus.OK and np.all(np.isfinite(res.u))
    assert np.allclose(res.model_uv_px, Y0) and np.allclose(res.disturbance_px, 0.0)
    x = _run(ctrl, 30, start=3)
    err = np.linalg.norm(CAM.project(x[:2]) - circle_reference(CAM, 32, 1)[0])
    assert err < 10.0  # back on the circle


@pytest.mark.parametrize("model", MODELS)
def test_model_behind_the_camera_stays_unusable_until_reset(model):
    ctrl = VisualPredictiveController(config(model=model), CAM, X0)
    ctrl.step(Y0, circle_reference(CAM, 0, 10))
    with pytest.raises(ModelLeftImageError):
        ctrl.step(Y0, circle_reference(CAM, 1, 10), u_applied_prev=AWAY)
    with pytest.raises(ModelLeftImageError):
        ctrl.step(Y0, circle_reference(CAM, 2, 10))


@given(st.floats(-3000.0, -600.0), st.floats(-500.0, 1000.0))
def test_flat_target_above_the_horizon_at_rest_does_not_escape(v, u):
    """Target above the horizon: no ValueError from the flat start-from-rest logic."""
    a, b, c = CAM.horizon_line
    ctrl = VisualPredictiveController(config(model=FlatModel()), CAM, X0)
    ref = np.tile([u, v], (10, 1))
    assert not a * u + b * v + c > 0  # above the horizon indeed
    res = ctrl.step(Y0, ref)
    assert np.all(np.isfinite(res.u))
