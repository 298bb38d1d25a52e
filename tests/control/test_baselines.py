"""The baseline controllers ``"ibvs"`` and ``"flat_feedback"`` (``control.baselines``).

* their laws against independent computations: the IBVS interaction matrix against finite
  differences of the global model (the exact unicycle seen by the camera), the linearising
  feedback's command against the image acceleration it produces (finite differences of an
  independent integration), and both laws on a reference that is the robot's own motion
  (they must return the command that produced it);
* the closed loop on the shipped exp1 through ``sim.runner.simulate``, the saturation, the
  missing measurement, the forbidden area of exp3 that they do not avoid;
* the registry, ``make_controller`` and the options' errors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flatvpc.control import (
    FlatModel,
    Horizon,
    Limits,
    SolveStatus,
    StepStatus,
    VisualPredictiveController,
    build_model,
    model_names,
)
from flatvpc.control.baselines import (
    FlatFeedbackController,
    FlatFeedbackModel,
    IBVSController,
    IBVSModel,
    ReferenceFit,
)
from flatvpc.control.baselines.flat_feedback import flat_command
from flatvpc.control.baselines.ibvs import interaction_matrix
from flatvpc.control.controllers import Controller, make_controller
from flatvpc.control.predictors import model_options
from flatvpc.models import global_model, unicycle
from flatvpc.sim.runner import simulate
from flatvpc.sim.scenario import load_shipped
from tests.control.common import CAM, TE, X0, config, fd_jacobian

BASELINES = [pytest.param(IBVSModel(), id="ibvs"),
             pytest.param(FlatFeedbackModel(), id="flat_feedback")]
POSTURES = [np.array([0.25, 0.35, 1.0]), np.array([-0.3, 0.6, -2.5]), np.array([0.1, 0.1, 0.2])]


# --------------------------------------------------------------------------- the laws
@pytest.mark.parametrize("x", POSTURES)
@pytest.mark.parametrize("d", [0.0, 0.03, 0.1])
def test_interaction_matrix_is_the_global_models_image_velocity(x, d):
    """s_dot = L (v, w): L against central differences of the image of the point at d ahead
    of the axle along the exact unicycle flow (d = 0: the axle point, which w cannot move)."""
    def feature(u, h=1e-6):  # the image of the look-ahead point after h s of command u
        xn = unicycle.step_exact(x, u, h)
        return CAM.project(xn[:2] + d * np.array([np.cos(xn[2]), np.sin(xn[2])]))

    s, L = interaction_matrix(CAM, x, d)
    fd = fd_jacobian(lambda u: feature(u) / 1e-6, np.zeros(2), eps=1.0)  # (f(+e)-f(-e))/2h
    np.testing.assert_allclose(L, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    np.testing.assert_allclose(s, feature(np.zeros(2)), atol=1e-9)
    if d == 0.0:
        np.testing.assert_allclose(L[:, 1], 0.0, atol=1e-12)
        np.testing.assert_allclose(s, global_model.output(CAM, x), atol=1e-9)
    else:
        assert abs(np.linalg.det(L)) > 0.0


def _integrate(x0, v0, dv, w, t, n=2000):
    """The unicycle with v(t) = v0 + dv t and constant w over [0, t] (t may be < 0), RK4."""
    def f(s, x):
        return np.array([(v0 + dv * s) * np.cos(x[2]), (v0 + dv * s) * np.sin(x[2]), w])
    x, h, s = np.array(x0, float), t / n, 0.0
    for _ in range(n):
        k1 = f(s, x)
        k2 = f(s + h / 2, x + h / 2 * k1)
        k3 = f(s + h / 2, x + h / 2 * k2)
        k4 = f(s + h, x + h * k3)
        x, s = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), s + h
    return x


@pytest.mark.parametrize("x", POSTURES)
@pytest.mark.parametrize("v0", [0.12, -0.08])
def test_linearising_feedback_gives_the_image_acceleration_asked(x, v0):
    """Eq. (18) inverted: with v(t) = v0 + v' t and the w of ``flat_command``, the image
    point's second derivative (central differences of an RK4 integration) is V."""
    V = np.array([35.0, -20.0])
    u = flat_command(CAM, x, v0, V, TE)
    dv = (u[0] - v0) / TE
    h = 1e-3
    z = [CAM.project(_integrate(x, v0, dv, u[1], t)[:2]) for t in (-h, 0.0, h)]
    np.testing.assert_allclose((z[0] - 2 * z[1] + z[2]) / h**2, V, rtol=1e-3, atol=0.05)


def _own_motion_reference(x, u, Np):
    """image_d(k+1..k+Np): the exact unicycle from x with u held, seen by CAM."""
    return global_model.rollout(CAM, x, np.tile(u, (Np, 1)), TE).uv_px


@pytest.mark.parametrize("spec", BASELINES)
@pytest.mark.parametrize("u0", [np.array([0.1, 0.6]), np.array([0.15, -1.0])])
def test_on_its_own_motion_each_law_returns_the_command_that_made_it(spec, u0):
    """A reference that is the robot's own motion under u0 (error 0, the feed-forward
    alone): the command is u0, up to the finite differences of the reference horizon
    (O((w Te)^2): 2.3 % measured on ibvs's w at w Te = 0.1)."""
    ctrl = make_controller(config(model=spec), CAM, X0, u0)
    res = ctrl.step(CAM.project(X0[:2]), _own_motion_reference(X0, u0, 10))
    np.testing.assert_allclose(res.u, u0, rtol=0.04, atol=2e-3)


def test_reference_fit_is_exact_for_a_quadratic():
    fit = ReferenceFit(10, TE)
    t = TE * np.arange(1, 11)[:, None]
    samples = 3.0 + 2.0 * t - 7.0 * t**2 + np.zeros((1, 2))
    z, dz, ddz = fit.at_start(samples)
    np.testing.assert_allclose([z, dz, ddz], [[3.0] * 2, [2.0] * 2, [-14.0] * 2], atol=1e-9)


# --------------------------------------------------------------------------- closed loop
#: Largest image error (px) after the transient (t >= 2 s) of the first 10 s of exp1 (0.3 px
#: noise, the Khepera's quantised wheels), measured over seeds 1-6 with the default options:
#: ibvs 0.51-0.62 px, flat_feedback 0.56-0.72 px (rms 0.23-0.33 px); the start is 42 px off.
TRACKING_BOUND_PX = 1.5
TRACKING_RMS_BOUND_PX = 0.6


def _exp(name, duration_s, model):
    sc = load_shipped(name)
    return dataclasses.replace(sc, spec=sc.spec.model_copy(
        update={"duration_s": duration_s})).with_model(model)


@pytest.mark.parametrize("name", ["ibvs", "flat_feedback"])
def test_closed_loop_on_exp1_tracks_the_reference(name):
    sc = _exp("exp1", 10.0, name)
    assert type(sc.config.model).name == name
    log = simulate(sc)
    assert log.completed and len(log.results) == 100
    assert {r.status for r in log.results} == {StepStatus.OK}
    assert {r.solver_status for r in log.results} == {SolveStatus.CONVERGED}
    assert all(r.iterations == 0 and r.predicted_uv_px.shape == (10, 2) and math.isfinite(r.cost)
               and r.solve_time_s > 0 for r in log.results)
    after = log.error_px[log.t_s >= 2.0]
    assert log.error_px[0] > 30.0
    assert after.max() < TRACKING_BOUND_PX
    assert np.sqrt(np.mean(after**2)) < TRACKING_RMS_BOUND_PX


@pytest.mark.parametrize("name", ["ibvs", "flat_feedback"])
def test_the_baselines_cross_exp3s_forbidden_area(name):
    """No visibility handling: the reference passes through the forbidden circle and the
    baselines follow it (Flat-MPC goes round, ``test_forbidden.py``); their predicted
    violation is reported."""
    sc = _exp("exp3", 16.0, name)
    log = simulate(sc)
    area = sc.forbidden[0]
    inside = area.clearance(log.process_px)[0] < -1.0
    assert inside.sum() >= 5
    assert max(r.max_violation for r in log.results) > 1.0
    assert all(r.soft_violation_px == 0.0 for r in log.results)


TIGHT = Limits(u_min=np.array([-0.04, -0.6]), u_max=np.array([0.04, 0.6]),
               du_min=np.array([-0.01, -0.3]), du_max=np.array([0.01, 0.3]))


@pytest.mark.parametrize("name", ["ibvs", "flat_feedback"])
def test_saturation_respects_the_amplitude_and_rate_bounds(name):
    """Without the Khepera's quantisation (the rate bounds hold from the command the robot
    executed, as the VPC's), every command sent is within both boxes."""
    sc = _exp("exp1", 6.0, name)
    sc = dataclasses.replace(sc, actuator=None,
                             config=dataclasses.replace(sc.config, limits=TIGHT))
    log = simulate(sc)
    u, eps = log.u, 1e-12
    assert np.all(u >= TIGHT.u_min - eps) and np.all(u <= TIGHT.u_max + eps)
    du = np.diff(u, axis=0, prepend=np.zeros((1, 2)))
    assert np.all(du >= TIGHT.du_min - eps) and np.all(du <= TIGHT.du_max + eps)
    # the bounds were active: the start is 42 px off at most 0.04 m/s
    assert np.any(np.isclose(np.abs(u[:, 0]), 0.04)) or np.any(np.isclose(np.abs(du[:, 0]), 0.01))
    assert np.any(np.isclose(np.abs(u[:, 1]), 0.6)) or np.any(np.isclose(np.abs(du[:, 1]), 0.3))


@pytest.mark.parametrize("spec", BASELINES)
def test_missing_measurement_keeps_the_last_disturbance(spec):
    ctrl = make_controller(config(model=spec), CAM, X0)
    ref = _own_motion_reference(X0, np.array([0.1, 0.3]), 10) + 5.0
    first = ctrl.step(CAM.project(X0[:2]) + np.array([2.0, -1.0]), ref)
    assert first.status is StepStatus.OK and first.measurement_valid
    np.testing.assert_allclose(first.disturbance_px, [2.0, -1.0], atol=1e-9)
    for missing in (None, [np.nan, np.nan]):
        res = ctrl.step(missing, ref)
        assert res.status is StepStatus.INVALID_MEASUREMENT and not res.measurement_valid
        np.testing.assert_allclose(res.disturbance_px, [2.0, -1.0], atol=1e-9)
        assert np.all(np.isfinite(res.u)) and res.solver_status is SolveStatus.CONVERGED


@pytest.mark.parametrize("spec", BASELINES)
def test_bad_step_arguments_change_nothing_and_reset_restarts(spec):
    ctrl = make_controller(config(model=spec), CAM, X0)
    ref = _own_motion_reference(X0, np.array([0.1, 0.3]), 10)
    before = ctrl.model_state
    with pytest.raises(ValueError, match="reference_px"):
        ctrl.step(CAM.project(X0[:2]), ref[:5])
    with pytest.raises(ValueError, match="lead_s"):
        ctrl.step(CAM.project(X0[:2]), ref, lead_s=TE)
    np.testing.assert_array_equal(ctrl.model_state, before)
    res = ctrl.step(CAM.project(X0[:2]), ref)
    np.testing.assert_array_equal(ctrl.last_command, res.u)
    assert not np.allclose(ctrl.model_state, before)
    ctrl.reset(X0, (0.05, 0.0))
    np.testing.assert_array_equal(ctrl.model_state, X0)
    np.testing.assert_array_equal(ctrl.last_command, [0.05, 0.0])


# --------------------------------------------------------------------------- registry, options
def test_the_registry_knows_the_baselines_and_their_options():
    assert {"ibvs", "flat_feedback"} <= set(model_names())
    assert set(model_options("ibvs")) == {"gain_per_s", "lookahead_m"}
    assert set(model_options("flat_feedback")) == {"Kp_per_s2", "Kd_per_s", "v_start_mps",
                                                   "rest_tolerance_px"}
    spec = build_model("ibvs", {"gain_per_s": 3.0})
    assert isinstance(spec, IBVSModel) and spec.gain_per_s == 3.0
    assert isinstance(build_model("flat_feedback", {"Kd_per_s": 6}), FlatFeedbackModel)
    assert type(load_shipped("exp2").with_model("ibvs").config.model) is IBVSModel


@pytest.mark.parametrize(("spec", "cls"), [(FlatModel(), VisualPredictiveController),
                                           (IBVSModel(), IBVSController),
                                           (FlatFeedbackModel(), FlatFeedbackController)])
def test_make_controller_builds_what_the_model_spec_selects(spec, cls):
    cfg = config(model=spec)
    ctrl: Controller = make_controller(cfg, CAM, X0, (0.1, 0.0))
    assert type(ctrl) is cls and ctrl.config is cfg and ctrl.camera is CAM
    np.testing.assert_array_equal(ctrl.last_command, [0.1, 0.0])
    np.testing.assert_allclose(ctrl.model_state, X0)


@pytest.mark.parametrize("spec", BASELINES)
def test_a_baseline_is_not_a_predictor(spec):
    with pytest.raises(ValueError, match=f"{type(spec).name} is a baseline controller, not a "
                                         "predictor"):
        spec.build(CAM, Horizon(), Limits())
    with pytest.raises(ValueError, match="not a predictor"):
        VisualPredictiveController(config(model=spec), CAM, X0)


@pytest.mark.parametrize(("name", "key", "value"), [
    ("ibvs", "gain_per_s", 0.0), ("ibvs", "gain_per_s", "fast"), ("ibvs", "lookahead_m", -0.1),
    ("ibvs", "lookahead_m", math.inf), ("flat_feedback", "Kp_per_s2", 0.0),
    ("flat_feedback", "Kd_per_s", -1.0), ("flat_feedback", "v_start_mps", 0.0),
    ("flat_feedback", "rest_tolerance_px", math.nan), ("ibvs", "lambda", 2.0),
    ("flat_feedback", "Kp", 2.0)])
def test_bad_options_are_refused_naming_the_option(name, key, value):
    with pytest.raises(ValueError, match=key):
        build_model(name, {key: value})


def test_an_ibvs_gain_beyond_the_discrete_stability_limit_is_refused():
    with pytest.raises(ValueError, match="gain_per_s must be < 2 / Te_s = 20"):
        make_controller(config(model=IBVSModel(gain_per_s=20.0)), CAM, X0)
