import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.models import unicycle
from flatvpc.models.global_model import GlobalModel, output, rollout, step
from tests.strategies import camera_and_state


def commands(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.column_stack((rng.uniform(-0.3, 0.3, n), rng.uniform(-2, 2, n)))


@given(camera_and_state(), st.integers(1, 12), st.integers(0, 2**32 - 1))
def test_rollout_matches_repeated_exact_steps_and_projection(cs, Np, seed):
    cam, x0 = cs
    U = commands(Np, np.random.default_rng(seed)) * 0.2 * cam.height_m
    pred = rollout(cam, x0, U, 0.1)
    x = x0
    for j in range(Np):
        x, uv = step(cam, x, U[j], 0.1)
        assert np.allclose(pred.states_m_rad[j + 1], x, atol=1e-14)
        assert np.allclose(pred.uv_px[j], uv, atol=1e-9)
    # independent path: fine RK4 of eq. (1), then eq. (2)-(3) by hand
    xr = x0
    for j in range(Np):
        xr = unicycle.step_rk4(xr, U[j], 0.1, substeps=100)
    p = cam.R_plane_to_cam @ [xr[0], xr[1], 0.0] + cam.T_plane_to_cam_m
    i = cam.intrinsics
    uv_ref = [i.alpha_u_px * p[0] / p[2] + i.u0_px, i.alpha_v_px * p[1] / p[2] + i.v0_px]
    assert np.allclose(pred.uv_px[-1], uv_ref, atol=1e-6)


@given(camera_and_state(), st.integers(1, 8), st.integers(0, 2**32 - 1))
def test_rollout_jacobian_matches_finite_differences(cs, Np, seed):
    cam, x0 = cs
    U = commands(Np, np.random.default_rng(seed)) * 0.2 * cam.height_m
    pred = rollout(cam, x0, U, 0.1, jacobian=True)
    eps = 1e-6
    fd = np.zeros_like(pred.duv_dU)
    for i in range(Np):
        for c in range(2):
            d = np.zeros_like(U)
            d[i, c] = eps
            fd[:, :, i, c] = (rollout(cam, x0, U + d, 0.1).uv_px
                              - rollout(cam, x0, U - d, 0.1).uv_px) / (2 * eps)
    scale = np.abs(pred.duv_dU).max()
    assert np.allclose(pred.duv_dU, fd, rtol=1e-5, atol=1e-6 * scale)
    # causality: commands at i >= j+1 do not move the image at sample j+1
    for j in range(Np):
        assert np.all(pred.duv_dU[j, :, j + 1:, :] == 0.0)
    assert np.array_equal(pred.uv_px, rollout(cam, x0, U, 0.1).uv_px)


def test_rollout_vectorised_over_states_and_sequences():
    from flatvpc.models.camera import Camera, Intrinsics

    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0, -1.5, 1.5], [0, 0.3], 0.2)
    rng = np.random.default_rng(3)
    X0 = np.column_stack((rng.uniform(-0.2, 0.2, (4, 2)), rng.uniform(-3, 3, 4)))
    U = commands(4 * 6, rng).reshape(4, 6, 2)
    pred = rollout(cam, X0, U, 0.1, jacobian=True)
    assert pred.uv_px.shape == (4, 6, 2) and pred.duv_dU.shape == (4, 6, 2, 6, 2)
    one = rollout(cam, X0[2], U[2], 0.1, jacobian=True)
    assert np.allclose(one.uv_px, pred.uv_px[2]) and np.allclose(one.duv_dU, pred.duv_dU[2])
    model = GlobalModel(cam, 0.1)
    assert np.allclose(model.rollout(X0[1], U[1]).uv_px, pred.uv_px[1])
    assert np.allclose(model.output(X0), output(cam, X0))


def test_bad_shapes_and_sample_time_rejected():
    from flatvpc.models.camera import Camera, Intrinsics

    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0, -1.5, 1.5], [0, 0.3])
    with pytest.raises(ValueError, match="state"):
        rollout(cam, [0, 0], np.zeros((3, 2)), 0.1)
    with pytest.raises(ValueError, match="commands"):
        rollout(cam, [0, 0, 0], np.zeros((3, 3)), 0.1)
    with pytest.raises(ValueError, match="Te_s"):
        GlobalModel(cam, 0.0)
