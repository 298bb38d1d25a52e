"""The predictor contract: one test body run over every prediction model.

In the style of crocoddyl's ``ActionModelAbstractTestCase``: every registered model (and
its variants: NL-MPC with the tanh transform of eq. 21, Flat-MPC with each ``FlatTail``)
is built for hypothesis-drawn cameras, postures, speeds and targets, and must

* give an ``Evaluation`` of the documented shapes, float64 and finite;
* give Jacobians equal to central finite differences of its values-only evaluation, and
  values-only numbers equal to those of the evaluation with Jacobians;
* shift the last solution by one sample for the warm start;
* run an internal model that is the unicycle (checked against a fine RK4 simulation) and
  is seen through the camera;
* prepare a sample without changing what it remembers (that is ``commit``'s);
* apply its first command so that the internal model lands on the first predicted point.

Then the model equations against independent computations (Flat-MPC: arc matching with
``unicycle.step_exact``, the Brunovsky double integrator, the tails; NL-MPC: the global
model's rollout of the held commands), and a short closed loop of a shipped scenario per
registered model.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from flatvpc.control import Horizon, Limits, ModelSpec, StepState
from flatvpc.control.predictors import (
    FlatModel,
    FlatPredictor,
    FlatTail,
    InputTransform,
    NonlinearModel,
    NonlinearPredictor,
    build_model,
    model_names,
)
from flatvpc.control.rows import Evaluation
from flatvpc.control.vpc import StepStatus
from flatvpc.models import flatness, unicycle
from flatvpc.models.camera import Camera
from flatvpc.models.global_model import rollout
from flatvpc.sim.runner import simulate
from flatvpc.sim.scenario import load_shipped
from tests.control.common import assert_jacobian_close, typical_camera
from tests.numerics import fd_jacobian
from tests.strategies import camera_and_state, speeds

TE = 0.1
LIMITS = Limits()  # u in [-0.5, 0.5] m/s x [-4, 4] rad/s (the tanh transform needs a box)
NC = [1, 2, 3]
EXAMPLES = settings(max_examples=20, deadline=None)


def prediction_models() -> tuple[str, ...]:
    """The registered models that build a predictor: every name but those of the
    baselines, whose spec builds its own controller (``build_controller``)."""
    return tuple(n for n in model_names() if not hasattr(build_model(n), "build_controller"))


def _variants() -> dict[str, ModelSpec]:
    """Every registered prediction model with its default options, then the variants; a
    variant equal to a model already listed (``FlatModel()`` is the REFERENCE_VELOCITY
    tail) is left out."""
    out: dict[str, ModelSpec] = {name: build_model(name) for name in prediction_models()}
    extra: dict[str, ModelSpec] = {"nonlinear-tanh": NonlinearModel(InputTransform.TANH)}
    extra |= {f"flat-{tail.value}": FlatModel(flat_tail=tail) for tail in FlatTail}
    for key, spec in extra.items():
        if all(spec != known for known in out.values()):
            out[key] = spec
    return out


VARIANTS = _variants()


def test_the_variants_cover_every_registered_model_and_option():
    names = {type(spec).name for spec in VARIANTS.values()}
    assert names == set(prediction_models()) and {"flat", "nonlinear"} <= names
    tails = {spec.flat_tail for spec in VARIANTS.values() if isinstance(spec, FlatModel)}
    assert tails == set(FlatTail)
    transforms = {spec.input_transform for spec in VARIANTS.values()
                  if isinstance(spec, NonlinearModel)}
    assert transforms == set(InputTransform)
    # every one of them builds a predictor of the protocol
    for spec in VARIANTS.values():
        predictor = spec.build(typical_camera(), Horizon(5, 2, TE), LIMITS)
        for method in ("initial_state", "advance", "posture", "output", "reset", "prepare",
                       "commit", "costs", "constraints"):
            assert callable(getattr(predictor, method)), method
        assert isinstance(predictor.bounds_amplitude, bool)
        assert predictor.horizon == Horizon(5, 2, TE)


# --------------------------------------------------------------------------- drawn cases
@dataclass(frozen=True)
class Case:
    """One drawn sample: a predictor, its step state, its prediction and a decision."""

    camera: Camera
    horizon: Horizon
    predictor: object
    posture: np.ndarray
    state: StepState
    prediction: object
    theta: np.ndarray
    scale: float  # the decision's typical size (its units): the finite-difference step


def _target(camera: Camera, x: np.ndarray, v: float, w: float, offset: np.ndarray,
            Np: int) -> np.ndarray:
    """The image of the floor arc driven from ``x`` at (v, w), shifted by ``offset`` (m)."""
    pts, p = [], x.copy()
    for _ in range(Np):
        p = unicycle.step_exact(p, [v, w], TE)
        pts.append(p[:2] + offset)
    return camera.project(np.array(pts))


def _decision(draw: st.DrawFn, predictor, prediction, state: StepState, x: np.ndarray,
              camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """A decision vector in the model's own units, and the size of the perturbation of
    each entry: moves that keep the direction of motion over the horizon (the maps are
    smooth there; a reversal is a cusp of the flat arcs)."""
    n = 2 * predictor.horizon.Nc
    d = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=n, max_size=n)))
    if isinstance(predictor, NonlinearPredictor):
        # around the running command: (v m/s, w rad/s), or unit-free through tanh
        guess = prediction.initial_guess(None)
        v = abs(float(state.u_prev[0]))
        scale = np.full(n, 1.5) if predictor.bounds_amplitude else np.tile([0.5 * v, 1.5], n // 2)
        return guess + scale * d, scale
    if isinstance(predictor, FlatPredictor):
        # image accelerations (px/s^2) around 0 (the image point moving at constant
        # velocity) that change the image velocity by less than half over the horizon
        _, J = camera.project_jacobian(x[:2])
        dz0 = J @ (float(state.u_prev[0]) * np.array([np.cos(x[2]), np.sin(x[2])]))
        scale = np.full(n, float(np.linalg.norm(dz0)) / (3.0 * predictor.horizon.Np * TE))
        return scale * d, scale
    guess = prediction.initial_guess(None)  # a model this table does not know yet
    scale = 0.1 * np.maximum(1.0, np.abs(guess))
    return guess + scale * d, scale


@st.composite
def cases(draw: st.DrawFn, spec: ModelSpec, Nc: int) -> Case:
    camera, x = draw(camera_and_state())
    v = draw(speeds())
    w = draw(st.floats(-1.5, 1.5))
    Np = draw(st.integers(max(Nc, 1), 10))
    horizon = Horizon(Np, Nc, TE)
    predictor = spec.build(camera, horizon, LIMITS)
    u_prev = np.array([v, w])
    w_target = w + draw(st.floats(-0.5, 0.5))
    offset = 0.05 * camera.height_m * np.array([draw(st.floats(-1, 1)), draw(st.floats(-1, 1))])
    try:
        target = _target(camera, x, v, w_target, offset, Np)
        x_m = predictor.initial_state(x, u_prev)
        state = StepState(x_m, predictor.output(x_m), u_prev, target)
    except ValueError:  # behind the camera
        assume(False)
    prediction = predictor.prepare(state)
    assume(prediction is not None)
    theta, scale = _decision(draw, predictor, prediction, state, x, camera)
    try:
        prediction.evaluate(theta, False)
    except ValueError:  # the prediction crosses the horizon line
        assume(False)
    return Case(camera, horizon, predictor, x, state, prediction, theta, float(scale.min()))


def fd(f, x: np.ndarray, h: float) -> np.ndarray:
    """Central differences with one Richardson extrapolation (error O(h^4)): the flat
    commands are strongly curved at tight turns, and a plain central difference would need
    a step where round-off already shows."""
    return (4.0 * fd_jacobian(f, x, 0.5 * h) - fd_jacobian(f, x, h)) / 3.0


def smooth(ev: Evaluation) -> bool:
    """Is ``ev`` where the prediction is smooth, so that finite differences apply? The arcs
    keep their direction of motion (a reversal is a cusp of the flat arcs) and turn by less
    than +-pi/2 over a period (the arc matching wraps there)."""
    ok = bool(np.all(ev.commands[:, 0] * ev.commands[0, 0] > 0))
    ok &= bool(np.abs(ev.commands[:, 1]).max() * TE / 2 < 1.2)
    return ok and (ev.turn_end is None or bool(np.abs(ev.turn_end).max() * TE / 2 < 1.2))


def contract(test):
    """Run ``test(case)`` over every variant and Nc with drawn cases (named as ``test``,
    also for hypothesis' example database)."""

    def run(variant: str, Nc: int, data: st.DataObject) -> None:
        test(data.draw(cases(VARIANTS[variant], Nc)))

    run.__name__ = run.__qualname__ = test.__name__
    run.__doc__ = test.__doc__
    run = EXAMPLES(given(data=st.data())(run))
    return pytest.mark.parametrize("Nc", NC)(pytest.mark.parametrize("variant", sorted(VARIANTS))(run))


# --------------------------------------------------------------------------- the contract
def _nu(ev: Evaluation) -> int:
    return ev.commands.shape[0]


@contract
def test_evaluation_shapes_dtypes_and_finite_values(case: Case):
    Np, n = case.horizon.Np, 2 * case.horizon.Nc
    ev = case.prediction.evaluate(case.theta, True)
    Nu = _nu(ev)
    assert ev.theta.shape == (n,) and np.array_equal(ev.theta, case.theta)
    expected = {"uv_px": (Np, 2), "duv": (Np, 2, n), "commands": (Nu, 2),
                "dcommands": (Nu, 2, n), "weights": (Nu,)}
    if ev.turn_end is not None or ev.dturn_end is not None:
        expected |= {"turn_end": (Np,), "dturn_end": (Np, n)}
    for name, shape in expected.items():
        value = getattr(ev, name)
        assert isinstance(value, np.ndarray), name
        assert value.shape == shape, (name, value.shape, shape)
        assert value.dtype == np.float64, (name, value.dtype)
        assert np.all(np.isfinite(value)), name
    # one command per held period at least, and the commands last the whole horizon
    assert 1 <= Nu <= Np
    assert np.all(ev.weights >= 1.0) and ev.weights.sum() == pytest.approx(Np, abs=1e-12)


@contract
def test_jacobians_match_central_finite_differences(case: Case):
    ev = case.prediction.evaluate(case.theta, True)
    assume(smooth(ev))
    h = 1e-3 * case.scale

    def values(t):
        return case.prediction.evaluate(t, False)

    assert_jacobian_close(ev.duv, fd(lambda t: values(t).uv_px, case.theta, h),
                          rtol=1e-5, atol=1e-6)
    assert_jacobian_close(ev.dcommands, fd(lambda t: values(t).commands, case.theta, h),
                          rtol=1e-5, atol=1e-9)
    if ev.turn_end is not None:
        assert_jacobian_close(ev.dturn_end, fd(lambda t: values(t).turn_end, case.theta, h),
                              rtol=1e-5, atol=1e-9)


@contract
def test_values_only_evaluation_equals_the_one_with_jacobians(case: Case):
    full = case.prediction.evaluate(case.theta, True)
    vals = case.prediction.evaluate(case.theta, False)
    assert vals.duv is None and vals.dcommands is None and vals.dturn_end is None
    np.testing.assert_allclose(vals.uv_px, full.uv_px, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(vals.commands, full.commands, rtol=1e-14, atol=1e-14)
    np.testing.assert_array_equal(vals.weights, full.weights)
    assert (vals.turn_end is None) == (full.turn_end is None)
    if full.turn_end is not None:
        np.testing.assert_allclose(vals.turn_end, full.turn_end, rtol=1e-14, atol=1e-14)


@contract
def test_initial_guess_cold_and_shifted(case: Case):
    Nc = case.horizon.Nc
    cold = case.prediction.initial_guess(None)
    assert cold.shape == (2 * Nc,) and cold.dtype == np.float64 and np.all(np.isfinite(cold))
    previous = case.theta
    warm = case.prediction.initial_guess(previous)
    assert warm.shape == (2 * Nc,)
    moves, prev = warm.reshape(Nc, 2), previous.reshape(Nc, 2)
    np.testing.assert_array_equal(moves[:-1], prev[1:])  # moved by one sample
    np.testing.assert_array_equal(moves[-1], prev[-1])  # the last one repeated
    assert warm is not previous  # the caller's array is not aliased
    # and the shifted guess is a decision the prediction can evaluate
    assert np.all(np.isfinite(case.prediction.evaluate(warm, False).uv_px))


@contract
def test_internal_model_is_the_unicycle_seen_by_the_camera(case: Case):
    """``advance`` against an independent fine RK4 simulation of eq. (1), for a whole
    period and for a fraction of one (the delay compensation's lead)."""
    pred, x = case.predictor, case.posture
    u = case.state.u_prev
    x_m = pred.initial_state(x, u)
    np.testing.assert_allclose(pred.posture(x_m), x, rtol=0, atol=1e-15)
    for dt in (TE, 0.37 * TE):
        ref = unicycle.step_rk4(x, u, dt, substeps=50)
        got = pred.posture(pred.advance(x_m, u, dt))
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    x_next = pred.advance(x_m, u, TE)
    y = pred.output(x_next)
    assert y.shape == (2,)
    np.testing.assert_allclose(y, case.camera.project(pred.posture(x_next)[:2]), rtol=0, atol=1e-12)
    # the step state's model output is the same map
    np.testing.assert_allclose(case.state.y_m_px, case.camera.project(x[:2]), rtol=0, atol=1e-12)


@contract
def test_prepare_changes_nothing(case: Case):
    """``prepare`` is a function of the step state: what a predictor remembers between
    samples changes only by ``commit``. Also at rest, where Flat-MPC picks its direction of
    motion from the target (here ahead or behind the robot as the drawn speed's sign)."""
    for state in (case.state, case.state._replace(u_prev=np.array([0.0, case.state.u_prev[1]]))):
        first = case.predictor.prepare(state)
        second = case.predictor.prepare(state)
        assert (first is None) == (second is None)
        if first is None:
            continue
        theta = first.initial_guess(None)
        np.testing.assert_array_equal(second.initial_guess(None), theta)
        try:
            a = first.evaluate(theta, False)
        except ValueError:  # the cold start of a creeping robot may cross the horizon
            continue
        b = second.evaluate(theta, False)
        np.testing.assert_array_equal(a.uv_px, b.uv_px)
        np.testing.assert_array_equal(a.commands, b.commands)
    # and the moving state's prediction is still the one prepared first
    again = case.predictor.prepare(case.state).evaluate(case.theta, False)
    np.testing.assert_array_equal(again.uv_px, case.prediction.evaluate(case.theta, False).uv_px)


@contract
def test_first_command_moves_the_internal_model_onto_the_first_predicted_point(case: Case):
    """What the controller applies (command 0 over one period) is what it predicted."""
    pred = case.predictor
    ev = case.prediction.evaluate(case.theta, False)
    landed = pred.output(pred.advance(case.state.x, ev.commands[0], TE))
    np.testing.assert_allclose(landed, ev.uv_px[0], rtol=0, atol=1e-6)


# --------------------------------------------------------------------------- the equations
FLAT = sorted(k for k, s in VARIANTS.items() if isinstance(s, FlatModel))
NONLINEAR = sorted(k for k, s in VARIANTS.items() if isinstance(s, NonlinearModel))


def _flat_base(case: Case) -> tuple[np.ndarray, np.ndarray]:
    """The flat state at sample k computed here: z0 = h(p), z0' = J_h(p) v0 (cos th, sin th)."""
    x, v0 = case.posture, float(case.state.u_prev[0])
    z0, J = case.camera.project_jacobian(x[:2])
    return z0, J @ (v0 * np.array([np.cos(x[2]), np.sin(x[2])]))


@pytest.mark.parametrize("Nc", NC)
@pytest.mark.parametrize("variant", FLAT)
@EXAMPLES
@given(data=st.data())
def test_flat_arc_matching_lands_exactly_on_the_predicted_floor_points(variant, Nc, data):
    """Command 0 applied with ``unicycle.step_exact`` from the internal model's posture
    lands on the floor point of the first predicted image point; every later command joins
    the flat postures of samples j and j+1, and the heading turns by (w + w_end) Te / 2."""
    case = data.draw(cases(VARIANTS[variant], Nc))
    ev = case.prediction.evaluate(case.theta, False)
    x0 = case.predictor.posture(case.state.x)
    landed = unicycle.step_exact(x0, ev.commands[0], TE)
    assert np.linalg.norm(landed[:2] - case.camera.back_project(ev.uv_px[0])) <= 1e-9
    # the direction of motion is the running one
    assert np.sign(ev.commands[0, 0]) == np.sign(case.state.u_prev[0])
    z, dz = case.predictor.flat_trajectory(case.prediction.z_base_px,
                                           case.prediction.dz_base_pxps, case.theta)
    # the flat postures (eq. 13, 15); the robot's axis is the flat velocity's modulo pi
    # (it points backwards where the motion reverses), so both headings are candidates
    post = flatness.state_from_flat(case.camera, z, dz, flatness.Direction.FORWARD)
    np.testing.assert_allclose(post[0, :2], x0[:2], rtol=0, atol=1e-12)
    assert abs(_mod_pi(post[0, 2] - x0[2])) <= 1e-12
    for j in range(case.horizon.Np):
        ends = [unicycle.step_exact(post[j] + [0.0, 0.0, flip], ev.commands[j], TE)
                for flip in (0.0, np.pi)]
        assert min(np.linalg.norm(e[:2] - post[j + 1, :2]) for e in ends) <= 1e-9
        turn = post[j + 1, 2] - post[j, 2] - 0.5 * TE * (ev.commands[j, 1] + ev.turn_end[j])
        assert abs(_mod_pi(turn)) <= 1e-9


def _mod_pi(a: float) -> float:
    """An angle between two directions of the same axis, in [-pi/2, pi/2)."""
    return float((a + 0.5 * np.pi) % np.pi - 0.5 * np.pi)


def _blocked(moves: np.ndarray, Np: int) -> np.ndarray:
    """The Nc free moves held: sample j uses move min(j, Nc - 1)."""
    return np.array([moves[min(j, len(moves) - 1)] for j in range(Np)])


@pytest.mark.parametrize("Nc", NC)
@EXAMPLES
@given(data=st.data())
def test_flat_hold_prediction_is_the_brunovsky_double_integrator(Nc, data):
    """FlatTail.HOLD: the image points are the exact discretisation of z'' = V (eq. 19-20)
    from the flat state of the internal model, V held after the free moves."""
    case = data.draw(cases(FlatModel(flat_tail=FlatTail.HOLD), Nc))
    ev = case.prediction.evaluate(case.theta, True)
    z0, dz0 = _flat_base(case)
    V = _blocked(case.theta.reshape(Nc, 2), case.horizon.Np)
    Z = flatness.brunovsky_rollout(flatness.flat_state(z0, dz0), V, TE)
    np.testing.assert_allclose(ev.uv_px, Z[:, [0, 2]], rtol=0, atol=1e-9)
    # the image is affine in V: its Jacobian does not depend on theta
    other = case.prediction.evaluate(np.zeros_like(case.theta), True)
    np.testing.assert_allclose(ev.duv, other.duv, rtol=0, atol=0)


@pytest.mark.parametrize("Nc", NC)
@EXAMPLES
@given(data=st.data(), A=st.tuples(st.floats(-40, 40), st.floats(-40, 40)))
def test_flat_tails_follow_the_target_acceleration(Nc, data, A):
    """For a target of constant image acceleration A, REFERENCE equals HOLD and
    REFERENCE_VELOCITY holds V_j = A after the free moves (Brunovsky rollout)."""
    case = data.draw(cases(FlatModel(flat_tail=FlatTail.HOLD), Nc))
    Np = case.horizon.Np
    assume(Np >= 3 and Nc < Np)  # a target acceleration needs 3 points, a tail one sample
    A = np.array(A)
    t = (1 + np.arange(Np)) * TE
    start = case.state.y_m_px
    target = start + np.outer(t, [40.0, 10.0]) + 0.5 * np.outer(t**2, A)
    state = case.state._replace(target_px=target)
    z0, dz0 = _flat_base(case)
    out = {}
    for tail in FlatTail:
        pred = FlatModel(flat_tail=tail).build(case.camera, case.horizon, LIMITS)
        try:
            out[tail] = pred.prepare(state).evaluate(case.theta, False).uv_px
        except ValueError:
            assume(False)
    np.testing.assert_allclose(out[FlatTail.REFERENCE], out[FlatTail.HOLD], rtol=0, atol=1e-8)
    V = _blocked(case.theta.reshape(Nc, 2), Np)
    V[Nc:] = A
    Z = flatness.brunovsky_rollout(flatness.flat_state(z0, dz0), V, TE)
    np.testing.assert_allclose(out[FlatTail.REFERENCE_VELOCITY], Z[:, [0, 2]], rtol=0, atol=1e-8)


@pytest.mark.parametrize("Nc", NC)
@pytest.mark.parametrize("variant", NONLINEAR)
@EXAMPLES
@given(data=st.data())
def test_nonlinear_prediction_is_the_global_model_rollout_of_the_held_commands(variant, Nc, data):
    case = data.draw(cases(VARIANTS[variant], Nc))
    ev = case.prediction.evaluate(case.theta, False)
    Np = case.horizon.Np
    if case.predictor.bounds_amplitude:  # eq. (21): u = mid + half tanh(theta)
        lo, hi = LIMITS.u_min, LIMITS.u_max
        moves = 0.5 * (hi + lo) + 0.5 * (hi - lo) * np.tanh(case.theta.reshape(Nc, 2))
        assert np.all(ev.commands > lo) and np.all(ev.commands < hi)
    else:  # the decision is the commands themselves
        moves = case.theta.reshape(Nc, 2)
    np.testing.assert_allclose(ev.commands, moves, rtol=0, atol=1e-14)
    ref = rollout(case.camera, case.posture, _blocked(moves, Np), TE)
    np.testing.assert_allclose(ev.uv_px, ref.uv_px, rtol=0, atol=1e-9)
    # each free move lasts one period, the last one the rest of the horizon
    np.testing.assert_array_equal(ev.weights, [1.0] * (Nc - 1) + [Np - Nc + 1.0])
    # the cold start holds the running command (through tanh: within 1 - tanh(5) of the
    # half-range of a bound it is on)
    cold = case.prediction.evaluate(case.prediction.initial_guess(None), False).commands
    np.testing.assert_allclose(cold, np.tile(LIMITS.clip(case.state.u_prev, None), (Nc, 1)),
                               rtol=0, atol=1e-4 if case.predictor.bounds_amplitude else 0.0)


# --------------------------------------------------------------------------- closed loop
#: Largest image error (px) over the last second of a 3 s run of exp1 (0.3 px noise, the
#: Khepera actuator): measured 2.8 px (flat) and 1.8 px (nonlinear), at most 3.0 px over
#: seeds 1-4; the bound leaves a margin. The start is 42 px off the reference.
TRACKING_BOUND_PX = 4.0


@pytest.mark.parametrize("name", prediction_models())
def test_closed_loop_on_a_shipped_scenario_tracks_the_reference(name):
    sc = load_shipped("exp1")
    sc = dataclasses.replace(sc, spec=sc.spec.model_copy(update={"duration_s": 3.0}))
    sc = sc.with_model(name)
    assert type(sc.config.model).name == name
    log = simulate(sc)
    assert log.completed and len(log.results) == 30
    statuses = {r.status for r in log.results}
    assert StepStatus.NOT_CONVERGED not in statuses and StepStatus.SOLVER_FAILED not in statuses
    last = log.error_px[log.t_s >= 2.0]
    assert last.size == 10
    assert float(last.max()) < TRACKING_BOUND_PX, last
    # the transient really is one: the robot starts far from the reference
    assert float(log.error_px[0]) > 3 * float(last.max())
