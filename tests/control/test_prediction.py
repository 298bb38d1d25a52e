"""Prediction models of the controller (NL-MPC: global model; Flat-MPC: Brunovsky model with
arc matching): analytic Jacobians against finite differences and values against the model
layer computed independently."""

import numpy as np
import pytest

from flatvpc.control.config import FlatTail
from flatvpc.control.prediction import FlatPredictor, NonlinearPredictor, blocking_matrix
from flatvpc.models import flatness, unicycle
from flatvpc.models.global_model import rollout
from tests.control.common import TE, assert_jacobian_close, fd_jacobian, typical_camera

NP = 10
CAM = typical_camera()
POSTURES = [np.array([0.25, 0.35, 1.0]), np.array([-0.2, 0.6, -2.5]), np.array([0.1, 0.2, 3.0])]


def _flat_context(pred, x, v0, target=None):
    """The flat state initialised on posture x rolling at speed v0 along its heading."""
    z0, J = CAM.project_jacobian(x[:2])
    dz0 = J @ (v0 * np.array([np.cos(x[2]), np.sin(x[2])]))
    return pred.context(z0, dz0, 1.0 if v0 > 0 else -1.0, target), z0, dz0


def _target(x, n=NP):
    """A smooth image target ahead of posture x (the image of a floor arc)."""
    t = (1 + np.arange(n)) * TE
    a = x[2] + 0.4 * t
    pts = x[:2] + 0.25 * np.column_stack((np.cos(a), np.sin(a))) * t[:, None]
    return CAM.project(pts)


def test_blocking_matrix_holds_the_last_free_move():
    B = blocking_matrix(5, 2)
    assert np.array_equal(B, [[1, 0], [0, 1], [0, 1], [0, 1], [0, 1]])
    assert np.array_equal(blocking_matrix(3, 3), np.eye(3))


# --------------------------------------------------------------------------- NL-MPC
@pytest.mark.parametrize("Nc", [1, 3])
@pytest.mark.parametrize("tanh", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nonlinear_jacobians_match_finite_differences(Nc, tanh, seed):
    rng = np.random.default_rng(seed)
    bounds = (np.array([-0.5, -4.0]), np.array([0.5, 4.0])) if tanh else None
    pred = NonlinearPredictor(CAM, NP, Nc, TE, bounds)
    x0 = POSTURES[seed]
    theta = (rng.uniform(-1.5, 1.5, 2 * Nc) if tanh
             else np.column_stack((rng.uniform(-0.5, 0.5, Nc), rng.uniform(-3, 3, Nc))).reshape(-1))
    ev = pred.evaluate(x0, theta)
    assert ev.duv.shape == (NP, 2, 2 * Nc) and ev.dcommands.shape == (Nc, 2, 2 * Nc)
    assert_jacobian_close(ev.duv, fd_jacobian(lambda t: pred.evaluate(x0, t, False).uv_px, theta),
                          rtol=1e-7, atol=1e-6)
    assert_jacobian_close(ev.dcommands,
                          fd_jacobian(lambda t: pred.evaluate(x0, t, False).commands, theta),
                          rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("Nc", [1, 3])
def test_nonlinear_evaluation_is_the_global_model_rollout_of_the_blocked_commands(Nc):
    rng = np.random.default_rng(10 + Nc)
    pred = NonlinearPredictor(CAM, NP, Nc, TE)
    x0 = POSTURES[0]
    moves = np.column_stack((rng.uniform(-0.5, 0.5, Nc), rng.uniform(-4, 4, Nc)))
    ev = pred.evaluate(x0, moves.reshape(-1))
    U = np.vstack([moves[min(j, Nc - 1)] for j in range(NP)])
    ref = rollout(CAM, x0, U, TE)
    assert np.allclose(ev.uv_px, ref.uv_px, rtol=0, atol=1e-9)
    assert np.array_equal(ev.commands, moves)
    # each free move lasts one period, the last one the rest of the horizon
    assert np.array_equal(ev.weights, [1.0] * (Nc - 1) + [NP - Nc + 1.0])
    # sanity: the prediction is really the unicycle driven by U, stepped one by one
    x = x0.copy()
    for j in range(NP):
        x = unicycle.step_exact(x, U[j], TE)
        assert np.allclose(CAM.project(x[:2]), ev.uv_px[j], atol=1e-9)


def test_nonlinear_tanh_transform_maps_theta_into_the_open_box_and_back():
    lo, hi = np.array([-0.5, -4.0]), np.array([0.5, 4.0])
    pred = NonlinearPredictor(CAM, NP, 2, TE, (lo, hi))
    theta = np.array([0.3, -1.0, 20.0, -20.0])
    moves, dmoves = pred.commands_of(theta)
    assert np.allclose(moves[0], [0.5 * np.tanh(0.3), 4.0 * np.tanh(-1.0)], atol=1e-15)
    assert np.all(moves <= hi) and np.all(moves >= lo)
    assert np.allclose(dmoves[0], [0.5 * (1 - np.tanh(0.3) ** 2), 4.0 * (1 - np.tanh(-1.0) ** 2)])
    back = pred.theta_of(np.array([[0.1, -2.0], [0.0, 3.5]]))
    assert np.allclose(pred.commands_of(back)[0], [[0.1, -2.0], [0.0, 3.5]], atol=1e-12)


# --------------------------------------------------------------------------- Flat-MPC
@pytest.mark.parametrize("Nc", [1, 3])
@pytest.mark.parametrize("tail", list(FlatTail))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flat_jacobians_match_finite_differences(Nc, tail, seed):
    rng = np.random.default_rng(100 + seed)
    pred = FlatPredictor(CAM, NP, Nc, TE, tail)
    x0 = POSTURES[seed]
    v0 = (0.3, -0.2, 0.15)[seed]
    ctx, _, _ = _flat_context(pred, x0, v0, _target(x0))
    theta = rng.normal(0.0, 60.0, 2 * Nc)
    ev = pred.evaluate(ctx, theta)

    def val(t):
        return pred.evaluate(ctx, t, False)

    eps = 1e-3  # theta is in px/s^2, of order 100
    assert_jacobian_close(ev.duv, fd_jacobian(lambda t: val(t).uv_px, theta, eps), rtol=1e-9, atol=1e-9)
    assert_jacobian_close(ev.dcommands, fd_jacobian(lambda t: val(t).commands, theta, eps),
                          rtol=1e-6, atol=1e-10)
    assert_jacobian_close(ev.dturn_end, fd_jacobian(lambda t: val(t).turn_end, theta, eps),
                          rtol=1e-6, atol=1e-10)
    # the values-only path gives the same numbers as the path with derivatives
    v = val(theta)
    assert np.allclose(v.uv_px, ev.uv_px, rtol=0, atol=1e-12)
    assert np.allclose(v.commands, ev.commands, rtol=1e-13, atol=1e-13)
    assert np.allclose(v.turn_end, ev.turn_end, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("Nc", [1, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flat_applied_command_lands_on_the_first_predicted_point(Nc, seed):
    """Arc matching: command 0 drives the posture that produced the context exactly onto
    the floor point of the first predicted image point."""
    rng = np.random.default_rng(200 + seed)
    pred = FlatPredictor(CAM, NP, Nc, TE)
    x0 = POSTURES[seed]
    v0 = (0.3, -0.25, 0.05)[seed]
    ctx, _, _ = _flat_context(pred, x0, v0, _target(x0))
    for _ in range(3):
        theta = rng.normal(0.0, 80.0, 2 * Nc)
        ev = pred.evaluate(ctx, theta)
        landed = unicycle.step_exact(x0, ev.commands[0], TE)
        assert np.linalg.norm(landed[:2] - CAM.back_project(ev.uv_px[0])) <= 1e-9
        # the direction of motion is the one of the context
        assert np.sign(ev.commands[0, 0]) == np.sign(v0)


@pytest.mark.parametrize("Nc", [1, 3])
def test_flat_every_command_joins_consecutive_predicted_floor_points(Nc):
    """Each held command drives the flat posture of sample j onto the floor point of sample
    j+1; the chord leaves at th_j + w Te/2 and th_{j+1} = chord + w_end Te/2, so the flat
    heading turns by (w + w_end) Te/2 over the period."""
    rng = np.random.default_rng(7)
    pred = FlatPredictor(CAM, NP, Nc, TE)
    x0 = POSTURES[0]
    ctx, _, _ = _flat_context(pred, x0, 0.3, _target(x0))
    theta = rng.normal(0.0, 50.0, 2 * Nc)
    ev = pred.evaluate(ctx, theta)
    z, dz = pred.flat_trajectory(ctx, theta)
    post = flatness.state_from_flat(CAM, z, dz, flatness.Direction.FORWARD)
    assert np.allclose(post[0], [x0[0], x0[1], unicycle.wrap_angle(x0[2])], atol=1e-12)
    for j in range(NP):
        end = unicycle.step_exact(post[j], ev.commands[j], TE)
        assert np.linalg.norm(end[:2] - post[j + 1, :2]) <= 1e-9
        # chord direction phi = th_j + w Te/2 and th_{j+1} = phi + w_end Te / 2
        turn = unicycle.wrap_angle(post[j + 1, 2] - post[j, 2])
        assert turn == pytest.approx(0.5 * TE * (ev.commands[j, 1] + ev.turn_end[j]), abs=1e-9)


@pytest.mark.parametrize("Nc", [1, 3])
def test_flat_hold_tail_positions_are_the_brunovsky_rollout_of_the_blocked_inputs(Nc):
    rng = np.random.default_rng(300 + Nc)
    pred = FlatPredictor(CAM, NP, Nc, TE, FlatTail.HOLD)
    x0 = POSTURES[1]
    ctx, z0, dz0 = _flat_context(pred, x0, 0.2, _target(x0))  # the target is ignored by HOLD
    theta = rng.normal(0.0, 100.0, 2 * Nc)
    ev = pred.evaluate(ctx, theta)
    V = blocking_matrix(NP, Nc) @ theta.reshape(Nc, 2)
    Z = flatness.brunovsky_rollout(flatness.flat_state(z0, dz0), V, TE)
    assert np.allclose(ev.uv_px, Z[:, [0, 2]], rtol=0, atol=1e-9)
    z, dz = pred.flat_trajectory(ctx, theta)
    assert np.allclose(dz[1:], Z[:, [1, 3]], rtol=0, atol=1e-9)
    assert np.allclose(z[0], z0, atol=0) and np.allclose(dz[0], dz0, atol=0)
    # the image Jacobian is the constant matrix of the Brunovsky model
    assert np.allclose(ev.duv, pred.evaluate(ctx, np.zeros(2 * Nc)).duv, atol=0)


@pytest.mark.parametrize("Nc", [1, 3])
def test_flat_reference_tails_follow_the_target_acceleration(Nc):
    """For a target of constant image acceleration A the REFERENCE tail equals HOLD and the
    REFERENCE_VELOCITY tail holds V_j = A after the free moves."""
    A = np.array([30.0, -20.0])
    t = (1 + np.arange(NP)) * TE
    target = np.array([300.0, 250.0]) + np.outer(t, [40.0, 10.0]) + 0.5 * np.outer(t**2, A)
    x0 = POSTURES[0]
    rng = np.random.default_rng(400 + Nc)
    theta = rng.normal(0.0, 50.0, 2 * Nc)
    out = {}
    for tail in FlatTail:
        pred = FlatPredictor(CAM, NP, Nc, TE, tail)
        ctx, z0, dz0 = _flat_context(pred, x0, 0.3, target)
        out[tail] = pred.evaluate(ctx, theta).uv_px
    assert np.allclose(out[FlatTail.REFERENCE], out[FlatTail.HOLD], rtol=0, atol=1e-9)
    V = blocking_matrix(NP, Nc) @ theta.reshape(Nc, 2)
    V[Nc:] = A
    Z = flatness.brunovsky_rollout(flatness.flat_state(z0, dz0), V, TE)
    assert np.allclose(out[FlatTail.REFERENCE_VELOCITY], Z[:, [0, 2]], rtol=0, atol=1e-8)
