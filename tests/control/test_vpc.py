"""The visual predictive controller in closed loop (IMC, Fig. 4): constraints, tracking,
infeasibility and recovery, start from rest, warm start, validation, invalid measurements,
and the tanh input transform (eq. 21)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.control import (
    Circle,
    ConvexPolygon,
    CostWeights,
    Ellipse,
    FlatModel,
    Horizon,
    ImageBounds,
    IMCOptions,
    InputTransform,
    Limits,
    NonlinearModel,
    SolverOptions,
    StepStatus,
    VisualPredictiveController,
    build_model,
)
from flatvpc.control.vpc import Disturbance
from flatvpc.models import unicycle
from flatvpc.models.camera import Camera
from tests.control.common import (
    CAM,
    MODELS,
    TE,
    X0,
    Y0,
    circle_floor,
    circle_reference,
    closed_loop,
    config,
    typical_camera,
)

V_MAX, W_MAX = 0.5, 4.0
#: A penalty on the visibility slack above the constraints' multipliers in these runs, set
#: explicitly (it is also SolverOptions' default: see
#: test_default_soft_penalty_keeps_a_feasible_image_bound).
RHO = 1e6
SOFT = SolverOptions(soft_penalty=RHO)


def _assert_commands_bounded(log):
    u = log.u
    assert np.all(np.isfinite(u))
    assert np.all(np.abs(u[:, 0]) <= V_MAX) and np.all(np.abs(u[:, 1]) <= W_MAX)  # no tolerance


def _statuses(log):
    return "".join({StepStatus.OK: "o", StepStatus.INFEASIBLE: "i", StepStatus.NOT_CONVERGED: "n",
                    StepStatus.SOLVER_FAILED: "s", StepStatus.INVALID_MEASUREMENT: "m"}[r.status]
                   for r in log.results)


# --------------------------------------------------------------------------- constraints
@pytest.mark.parametrize("model", MODELS)
def test_amplitude_bounds_hold_exactly_and_bind(model):
    """A reference at 0.6 m/s (the circle at 2 rad/s) saturates the speed."""
    log = closed_loop(config(model=model), 100, rate_radps=2.0)
    _assert_commands_bounded(log)
    assert np.abs(log.u[:, 0]).max() == V_MAX
    if model.name == "flat":  # the first arcs turn as fast as allowed
        assert np.abs(log.u[:, 1]).max() == W_MAX


@pytest.mark.parametrize("model", MODELS)
def test_rate_bounds_hold_exactly_and_bind(model):
    du_min, du_max = np.array([-0.02, -0.3]), np.array([0.02, 0.3])
    log = closed_loop(config(model=model, limits=Limits(du_min=du_min, du_max=du_max)), 150)
    _assert_commands_bounded(log)
    prev = np.vstack(([0.0, 0.0], log.u[:-1]))  # the controller starts from u_prev = (0, 0)
    assert np.all(log.u <= prev + du_max) and np.all(log.u >= prev + du_min)  # no tolerance
    du = np.abs(log.u - prev)
    assert np.any(du[:, 0] >= 0.02 - 1e-12) and np.any(du[:, 1] >= 0.3 - 1e-12)
    # and it still tracks the circle in the end
    assert np.linalg.norm(log.y[-30:] - log.ref_now[-30:], axis=1).max() < 1.0


@pytest.mark.parametrize("model", MODELS)
def test_image_bounds_hold_on_the_prediction_and_bind(model):
    """u >= 250 px cuts the left of the reference circle (its image spans u = 214..426)."""
    bounds = ImageBounds(250.0, 0.0, 640.0, 480.0)
    log = closed_loop(config(model=model, limits=Limits(image_bounds=bounds), solver=SOFT), 150)
    _assert_commands_bounded(log)
    pred = np.array([r.predicted_uv_px for r in log.results])
    assert pred[..., 0].min() >= 250.0 - 1e-3
    assert log.y[:, 0].min() >= 250.0 - 1e-3  # the process too (exact model here)
    assert pred[..., 0].min() <= 250.0 + 1e-2  # active
    assert log.ref_now[:, 0].min() < 240.0  # the reference does leave the bounds
    assert max(r.soft_violation_px for r in log.results) <= 1e-3


def _area(kind):
    c = CAM.project(circle_floor(np.array([2.5 / 0.5]))[0])  # on the reference, reached at t = 5 s
    if kind == "circle":
        return Circle(c, 15.0)
    if kind == "ellipse":
        return Ellipse(c, [25.0, 10.0], 0.7)
    return ConvexPolygon(c + np.array([[-15.0, -12.0], [14.0, -10.0], [12.0, 13.0], [-13.0, 9.0]]))


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("kind", ["circle", "ellipse", "polygon"])
def test_forbidden_area_holds_on_the_prediction_and_binds(model, kind):
    area = _area(kind)
    log = closed_loop(config(model=model, limits=Limits(forbidden=(area,)), solver=SOFT), 100)
    _assert_commands_bounded(log)
    clear_pred = np.array([area.clearance(r.predicted_uv_px)[0] for r in log.results])
    assert clear_pred.min() >= -1e-3
    assert area.clearance(log.y)[0].min() >= -1e-3
    assert clear_pred.min() <= 0.5  # the robot skirts the area
    assert area.clearance(log.ref_now)[0].min() < -5.0  # the reference crosses it


def test_default_soft_penalty_keeps_a_feasible_image_bound():
    bounds = ImageBounds(250.0, 0.0, 640.0, 480.0)
    log = closed_loop(config(model=NonlinearModel(), limits=Limits(image_bounds=bounds)), 80)
    assert log.y[:, 0].min() >= 250.0 - 1e-3 and "i" not in _statuses(log)


@pytest.mark.parametrize("model", MODELS)
def test_default_soft_penalty_keeps_out_of_a_forbidden_ellipse(model):
    area = _area("ellipse")
    log = closed_loop(config(model=model, limits=Limits(forbidden=(area,))), 100)
    assert area.clearance(log.y)[0].min() >= -1e-3


# --------------------------------------------------------------------------- tracking
def test_nl_and_flat_mpc_track_the_circle_alike():
    """The paper's criterion sqrt(sum |error|^2) over 15 s, from the same initial posture."""
    nl = closed_loop(config(model=NonlinearModel()), 150)
    flat = closed_loop(config(model=FlatModel()), 150)
    a, b = nl.criterion_px, flat.criterion_px
    assert abs(a - b) <= 0.2 * min(a, b), (a, b)
    for log in (nl, flat):
        _assert_commands_bounded(log)
        assert set(_statuses(log)) == {"o"}
        assert np.linalg.norm(log.y[-50:] - log.ref_now[-50:], axis=1).max() < 0.5
        # the transient: it starts ~17 px away
        assert np.linalg.norm(log.y[0] - log.ref_now[0]) > 10


# --------------------------------------------------------------------------- infeasibility
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("kind", ["image", "forbidden"])
def test_infeasible_start_is_flagged_bounded_and_recovers(model, kind):
    if kind == "image":  # the start point (u = 413 px) lies 13 px outside u <= 400
        cfg = config(model=model, limits=Limits(image_bounds=ImageBounds(0.0, 0.0, 400.0, 480.0)))

        def clearance(uv):
            return 400.0 - uv[..., 0]
    else:  # a forbidden disc centred on the start point
        area = Circle(Y0, 30.0)
        cfg = config(model=model, limits=Limits(forbidden=(area,)))

        def clearance(uv):
            return area.clearance(uv)[0]
    log = closed_loop(cfg, 60)
    _assert_commands_bounded(log)
    st = _statuses(log)
    assert st[0] == "i"
    assert log.results[0].soft_violation_px > 0.5
    # it gets out within a second; NL-MPC is never infeasible again. Flat-MPC riding the
    # bound may still need a slack of a fraction of a pixel where its arc-end turn-rate
    # rows (conservative) meet the bound: flagged.
    first_ok = st.index("o")
    assert first_ok <= 10
    nl = model.name == "nonlinear"
    allowed = {"o", "n"} if nl else {"o", "n", "i"}
    assert set(st[first_ok:]) <= allowed, st
    assert st[first_ok:].count("o") >= 0.8 * len(st[first_ok:]), st
    # the slack is on the prediction (Flat-MPC: a few px, a few periods ahead) ...
    assert max(r.soft_violation_px for r in log.results[first_ok:]) <= (1e-3 if nl else 10.0)
    # ... and the process itself stays inside
    assert clearance(log.y[first_ok + 1:]).min() >= (-1e-3 if nl else -1.0)
    assert clearance(log.y[0]) < -10.0


def test_robot_stopped_on_the_edge_of_a_forbidden_area_keeps_getting_solutions():
    log = closed_loop(config(model=NonlinearModel(), limits=Limits(forbidden=(Circle(Y0, 30.0),)),
                             solver=SOFT), 10)
    assert "s" not in _statuses(log)


# --------------------------------------------------------------------------- start, warm start
def test_flat_mpc_starts_from_rest():
    log = closed_loop(config(model=FlatModel()), 20, u_prev=(0.0, 0.0))
    _assert_commands_bounded(log)
    assert abs(log.u[0, 0]) > 0.005  # it moves at once
    assert np.linalg.norm(log.x[-1, :2] - X0[:2]) > 0.1  # 2 s later it has gone 10 cm at least
    assert np.all([np.all(np.isfinite(r.predicted_uv_px)) for r in log.results])
    # towards the reference
    assert np.linalg.norm(log.y[-1] - log.ref_now[-1]) < np.linalg.norm(log.y[0] - log.ref_now[0])


@pytest.mark.parametrize("model", MODELS)
def test_warm_start_needs_fewer_iterations(model):
    log = closed_loop(config(model=model), 10)
    it = [r.iterations for r in log.results]
    assert it[1] <= it[0], it
    assert max(it[2:]) <= it[0], it


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize("make", [
    lambda: Horizon(Np=3, Nc=4),
    lambda: Horizon(Np=0, Nc=1),
    lambda: Horizon(Np=-2),
    lambda: Horizon(Np=10, Nc=0),
    lambda: Horizon(Te_s=0.0),
    lambda: CostWeights(Q=[[1.0, 2.0], [2.0, 1.0]]),  # symmetric, indefinite
    lambda: CostWeights(Q=[[1.0, 0.0], [0.0, 0.0]]),  # semi-definite
    lambda: CostWeights(Q=[[1.0, 0.5], [0.0, 1.0]]),  # not symmetric
    lambda: CostWeights(R=-np.eye(2)),
    lambda: Limits(u_min=(0.1, -4.0), u_max=(0.0, 4.0)),
    lambda: Limits(u_min=(-0.5, 5.0), u_max=(0.5, 4.0)),
    # the tanh transform (eq. 21) is NL-MPC's option only ...
    lambda: build_model("flat", {"input_transform": "tanh"}),
    # ... and needs finite amplitude bounds (checked when the predictor is built)
    lambda: VisualPredictiveController(
        config(model=NonlinearModel(InputTransform.TANH), limits=Limits(u_min=None)), CAM, X0),
    lambda: VisualPredictiveController(
        config(model=NonlinearModel(InputTransform.TANH),
               limits=Limits(u_max=(np.inf, 4.0))), CAM, X0),
])
def test_degenerate_configurations_are_rejected(make):
    with pytest.raises(ValueError):
        make()


def test_short_or_bad_references_are_rejected():
    ctrl = VisualPredictiveController(config(Np=10), CAM, X0)
    with pytest.raises(ValueError):
        ctrl.step(Y0, circle_reference(CAM, 0, 9))
    bad = circle_reference(CAM, 0, 10)
    bad[3, 0] = np.nan
    with pytest.raises(ValueError):
        ctrl.step(Y0, bad)
    with pytest.raises(ValueError):
        ctrl.step(Y0, circle_reference(CAM, 0, 10)[:, :1])
    # nothing was consumed by the rejected calls: the model has not moved
    assert np.array_equal(ctrl.model_state, X0)
    # a longer reference is fine (only its first Np rows are used)
    assert np.all(np.isfinite(ctrl.step(Y0, circle_reference(CAM, 0, 25)).u))


def test_posture_behind_the_camera_is_rejected():
    with pytest.raises(ValueError):
        VisualPredictiveController(config(), CAM, [0.0, -5.0, 0.0])
    with pytest.raises(ValueError):
        VisualPredictiveController(config(), CAM, [0.0, np.nan, 0.0])


# --------------------------------------------------------------------------- measurements
@pytest.mark.parametrize("model", MODELS)
def test_nan_measurement_keeps_the_disturbance_and_runs_the_model(model):
    """Model camera 5 % off (so the IMC disturbance d is not zero); one lost detection."""
    model_cam = CAM.with_intrinsics(CAM.intrinsics.scaled(1.05))
    ctrl = VisualPredictiveController(config(model=model), model_cam, X0)
    x = X0.copy()
    for k in range(20):
        res = ctrl.step(CAM.project(x[:2]), circle_reference(CAM, k, 10))
        x = unicycle.step_exact(x, res.u, TE)
    d_before, xm_before = res.disturbance_px, ctrl.model_state
    assert np.linalg.norm(d_before) > 1.0
    lost = ctrl.step([np.nan, np.nan], circle_reference(CAM, 20, 10))
    assert lost.status is StepStatus.INVALID_MEASUREMENT and not lost.measurement_valid
    assert np.all(np.isfinite(lost.u)) and abs(lost.u[0]) <= V_MAX and abs(lost.u[1]) <= W_MAX
    assert np.array_equal(lost.disturbance_px, d_before)
    assert np.allclose(ctrl.model_state, unicycle.step_exact(xm_before, lost.u, TE), rtol=0, atol=1e-15)
    assert np.allclose(lost.model_uv_px, model_cam.project(xm_before[:2]), atol=1e-9)
    x = unicycle.step_exact(x, lost.u, TE)
    back = ctrl.step(CAM.project(x[:2]), circle_reference(CAM, 21, 10))
    assert back.status is StepStatus.OK and back.measurement_valid
    assert np.allclose(back.disturbance_px, CAM.project(x[:2]) - back.model_uv_px, atol=1e-9)
    # a half-NaN measurement is invalid too
    half = ctrl.step([float(CAM.project(x[:2])[0]), np.nan], circle_reference(CAM, 22, 10))
    assert half.status is StepStatus.INVALID_MEASUREMENT


def test_applied_command_advances_the_internal_model():
    ctrl = VisualPredictiveController(config(model=NonlinearModel()), CAM, X0)
    first = ctrl.step(Y0, circle_reference(CAM, 0, 10))
    applied = 0.5 * first.u
    ctrl.step(CAM.project(unicycle.step_exact(X0, applied, TE)[:2]), circle_reference(CAM, 1, 10),
              u_applied_prev=applied)
    # the model went X0 -> (applied) -> (second command)
    x1 = unicycle.step_exact(X0, applied, TE)
    assert np.allclose(ctrl.model_state, unicycle.step_exact(x1, ctrl.last_command, TE), atol=1e-15)


def test_applied_command_on_the_first_step_is_handled():
    ctrl = VisualPredictiveController(config(), CAM, X0)
    try:
        res = ctrl.step(Y0, circle_reference(CAM, 0, 10), u_applied_prev=(0.1, 0.0))
    except ValueError:
        return
    assert np.all(np.isfinite(res.u))


# --------------------------------------------------------------------------- tanh transform
def test_tanh_transform_keeps_commands_strictly_inside_and_tracks():
    cfg = config(model=NonlinearModel(InputTransform.TANH))
    fast = closed_loop(cfg, 60, rate_radps=2.0)  # the speed bound would bind here
    assert np.all(np.isfinite(fast.u))
    assert np.all(np.abs(fast.u[:, 0]) < V_MAX) and np.all(np.abs(fast.u[:, 1]) < W_MAX)
    assert np.abs(fast.u[:, 0]).max() > 0.49  # pushed against the bound, not beyond
    log = closed_loop(cfg, 150)
    untransformed = closed_loop(config(model=NonlinearModel()), 150)
    assert np.all(np.abs(log.u[:, 0]) < V_MAX) and np.all(np.abs(log.u[:, 1]) < W_MAX)
    assert np.linalg.norm(log.y[-50:] - log.ref_now[-50:], axis=1).max() < 0.5
    assert abs(log.criterion_px - untransformed.criterion_px) <= 0.2 * untransformed.criterion_px


def test_controller_camera_must_see_the_robot():
    """A camera the robot is behind cannot be used for the internal model."""
    cam = Camera.from_look_at(CAM.intrinsics, [0.0, 2.0, 0.5], [0.0, 5.0])  # X0 is behind it
    with pytest.raises(ValueError):
        VisualPredictiveController(config(), cam, X0)


def test_delay_compensation_predicts_to_the_instant_the_command_takes_effect():
    from flatvpc.models import unicycle as uni

    cam = typical_camera()
    cfg = config(model=NonlinearModel())
    a = VisualPredictiveController(cfg, cam, X0, u_prev=(0.1, 0.2))
    b = VisualPredictiveController(cfg, cam, X0, u_prev=(0.1, 0.2))
    ref = circle_reference(cam, 0, cfg.horizon.Np)
    ra = a.step(cam.project(X0[:2]), ref)
    assert np.allclose(a.model_state, uni.step_exact(X0, ra.u, cfg.Te_s))
    lead = 0.03
    rb = b.step(cam.project(X0[:2]), ref, lead_s=lead)
    x_eff = uni.step_exact(X0, [0.1, 0.2], lead)  # the old command runs until the new one acts
    assert np.allclose(b.model_state, uni.step_exact(x_eff, rb.u, cfg.Te_s - lead), atol=1e-15)
    assert not np.allclose(ra.u, rb.u)  # it planned from the later posture
    # the executed command of that period is re-applied from the same instant
    b.step(cam.project(b.model_state[:2]), ref, u_applied_prev=[0.05, 0.1], lead_s=lead)
    with pytest.raises(ValueError, match="lead_s"):
        b.step(cam.project(X0[:2]), ref, lead_s=cfg.Te_s)


def test_disturbance_rate_spans_a_measurement_gap():
    """With the rate extension, a gap of NaN measurements must not inflate the rate: seen
    on the predicted process points ``y_m(j) + d_k + j r_k`` of the step after the gap."""
    cam = typical_camera()
    cfg = config(model=NonlinearModel(), limits=Limits(u_min=None, u_max=None),
                 imc=IMCOptions(disturbance_rate_gain=1.0))
    ctl = VisualPredictiveController(cfg, cam, X0)
    Np = cfg.horizon.Np
    ref = circle_reference(cam, 0, Np)
    rate = np.array([1.0, -0.5])  # px per period, the true drift of the disturbance
    for k in range(12):
        x = ctl.model_state
        y_m = cam.project(x[:2])
        y = np.full(2, np.nan) if 5 <= k <= 8 else y_m + k * rate
        res = ctl.step(y, ref)
        if k in (6, 7):  # during the gap: extrapolated from the last estimate at the same rate
            assert np.allclose(res.disturbance_px, 4 * rate)
        if k >= 10:  # the model path of the held command (Nc = 1), plus d_k + j r_k
            xs = [x]
            for _ in range(Np):
                xs.append(unicycle.step_exact(xs[-1], res.u, TE))
            y_model = cam.project(np.array(xs[1:])[:, :2])
            j = np.arange(1, Np + 1)[:, None]
            assert np.allclose(res.predicted_uv_px - y_model - res.disturbance_px, j * rate,
                               atol=1e-6)


@given(rate=st.tuples(st.floats(-50, 50), st.floats(-50, 50)).map(np.array),
       d0=st.tuples(st.floats(-100, 100), st.floats(-100, 100)).map(np.array),
       seen_before=st.integers(2, 5), gap=st.integers(0, 6), Np=st.integers(1, 20))
def test_disturbance_rate_is_the_drift_per_period_across_any_gap(rate, d0, seen_before, gap,
                                                                   Np):
    """``Disturbance`` (gain 1) on a linear drift ``d0 + k rate``, with ``gap`` lost
    measurements: during the gap ``d`` is kept and extrapolated from where it was last
    seen; after it the rate is exactly the drift per period, whatever the gap."""
    d = Disturbance(np.zeros(2), np.zeros(2))
    y_m = np.array([300.0, 200.0])
    k = 0
    for k in range(seen_before):
        d = d.update(y_m + d0 + k * rate, y_m, 1.0)
    last = d.d_px
    assert np.allclose(last, d0 + k * rate, atol=1e-9)
    for i in range(gap):
        d = d.update(None, y_m, 1.0)
        assert np.array_equal(d.d_px, last) and d.age == i + 2
        assert np.allclose(d.over_horizon(np.arange(1.0, Np + 1.0)[:, None]),
                           last + (i + 1 + np.arange(1, Np + 1))[:, None] * rate, atol=1e-6)
    k += gap + 1
    d = d.update(y_m + d0 + k * rate, y_m, 1.0)
    assert np.allclose(d.rate_px, rate, atol=1e-9) and d.age == 1 and d.seen
    steps = np.arange(1.0, Np + 1.0)[:, None]
    assert np.allclose(d.over_horizon(steps), d0 + (k + steps) * rate, atol=1e-6)


def test_a_rejected_step_changes_nothing():
    cam = typical_camera()
    ctl = VisualPredictiveController(config(), cam, X0)
    ref = circle_reference(cam, 0, 10)
    ctl.step(cam.project(X0[:2]), ref)
    before = (ctl.model_state, ctl.last_command)
    with pytest.raises(ValueError, match="lead_s"):
        ctl.step(cam.project(X0[:2]), ref, u_applied_prev=[0.3, 0.0], lead_s=5.0)
    assert np.array_equal(ctl.model_state, before[0]) and np.array_equal(ctl.last_command, before[1])
