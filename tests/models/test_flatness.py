import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from flatvpc.models import flatness as F
from flatvpc.models import unicycle
from flatvpc.models.camera import Camera, Intrinsics
from tests.numerics import fd_jacobian
from tests.strategies import camera_and_state, speeds


def angle_diff(a, b):
    return np.abs(unicycle.wrap_angle(np.asarray(a) - np.asarray(b)))


# ------------------------------------------------------------------ round trips
@given(camera_and_state(), speeds(), st.floats(-4, 4), st.floats(-2, 2))
def test_state_to_flat_to_state(cs, v, w, dv):
    cam, x = cs
    z, dz, ddz = F.flat_from_state(cam, x, v, w, dv)
    back = F.inputs_from_flat(cam, z, dz, ddz, direction=np.sign(v))
    scale = cam.height_m
    assert np.allclose(back.state_m_rad[:2], x[:2], rtol=1e-9, atol=1e-9 * scale)
    assert angle_diff(back.state_m_rad[2], x[2]) < 1e-9
    assert back.v_mps == pytest.approx(v, rel=1e-9)
    assert back.w_radps == pytest.approx(w, rel=1e-9, abs=1e-9 * (abs(w) + abs(v) / scale))
    assert back.dv_mps2 == pytest.approx(dv, rel=1e-9, abs=1e-9 * (abs(dv) + abs(v)))
    x_only = F.state_from_flat(cam, z, dz, F.Direction(int(np.sign(v))))
    assert np.allclose(x_only, back.state_m_rad)


@given(camera_and_state(), st.floats(20, 300), st.floats(-np.pi, np.pi),
       st.tuples(st.floats(-500, 500), st.floats(-500, 500)), st.sampled_from([1, -1]))
def test_flat_to_state_to_flat(cs, speed_px, heading, ddz, direction):
    cam, x = cs
    z = cam.project(x[:2])
    dz = speed_px * np.array([np.cos(heading), np.sin(heading)])
    ddz = np.asarray(ddz)
    got = F.inputs_from_flat(cam, z, dz, ddz, direction)
    assert np.sign(got.v_mps) == direction
    z2, dz2, ddz2 = F.flat_from_state(cam, got.state_m_rad, got.v_mps, got.w_radps, got.dv_mps2)
    assert np.allclose(z2, z, rtol=1e-9, atol=1e-9)
    assert np.allclose(dz2, dz, rtol=1e-9, atol=1e-9 * speed_px)
    assert np.allclose(ddz2, ddz, rtol=1e-9, atol=1e-9 * (np.abs(ddz).max() + speed_px))


def test_round_trip_vectorised_with_mixed_directions():
    cam = Camera.from_look_at(Intrinsics(700, 700, 320, 240), [0.5, -2, 1.2], [0, 0.4], -0.7)
    rng = np.random.default_rng(5)
    X = np.column_stack((rng.uniform(-0.2, 0.2, (6, 2)) + np.array([0.0, 0.4]), rng.uniform(-3, 3, 6)))
    v = np.array([0.2, -0.3, 0.1, -0.1, 0.5, -0.45])
    w, dv = rng.uniform(-3, 3, 6), rng.uniform(-1, 1, 6)
    z, dz, ddz = F.flat_from_state(cam, X, v, w, dv)
    back = F.inputs_from_flat(cam, z, dz, ddz, np.sign(v))
    assert np.allclose(back.v_mps, v) and np.allclose(back.w_radps, w)
    assert np.all(angle_diff(back.state_m_rad[:, 2], X[:, 2]) < 1e-9)


# ------------------------------------------------------------------ against simulation
def simulate(x0, v_of_t, w_of_t, t_end):
    sol = solve_ivp(lambda t, x: unicycle.dynamics(x, [v_of_t(t), w_of_t(t)]), (0, t_end), x0,
                    method="DOP853", rtol=1e-13, atol=1e-13, dense_output=True)
    return sol.sol


def fd5(f, t, h):
    """Five-point central first and second derivatives of f at t."""
    fm2, fm1, f0, fp1, fp2 = (f(t + k * h) for k in (-2, -1, 0, 1, 2))
    d1 = (fm2 - 8 * fm1 + 8 * fp1 - fp2) / (12 * h)
    d2 = (-fm2 + 16 * fm1 - 30 * f0 + 16 * fp1 - fp2) / (12 * h * h)
    return f0, d1, d2


@given(camera_and_state(), speeds(0.1, 0.4), st.floats(0.0, 0.08), st.floats(-2.0, 2.0),
       st.floats(-1.5, 1.5))
def test_psi3_to_psi5_and_eq18_against_finite_differences_of_simulation(cs, v0, a, w0, b):
    cam, x0 = cs
    s = np.sign(v0)
    v_of_t = lambda t: v0 + s * a * np.sin(3 * t)  # noqa: E731
    dv_of_t = lambda t: s * 3 * a * np.cos(3 * t)  # noqa: E731
    w_of_t = lambda t: w0 + b * np.cos(2 * t)  # noqa: E731
    t0, h = 0.3, 1e-3
    traj = simulate(x0, v_of_t, w_of_t, 0.6)
    image = lambda t: cam.project(traj(t)[:2])  # noqa: E731
    z, dz, ddz = fd5(image, t0, h)
    got = F.inputs_from_flat(cam, z, dz, ddz, direction=s)
    x_true = traj(t0)
    w_scale = abs(w_of_t(t0)) + abs(v0) / cam.height_m
    assert np.allclose(got.state_m_rad[:2], x_true[:2], atol=1e-9 * cam.height_m)
    assert angle_diff(got.state_m_rad[2], x_true[2]) < 1e-6
    assert got.v_mps == pytest.approx(v_of_t(t0), rel=1e-6)
    assert got.w_radps == pytest.approx(w_of_t(t0), abs=1e-5 * w_scale)
    # eq. (18): image acceleration affine in (v', w)
    M, c = F.image_acceleration_affine(cam, x_true, v_of_t(t0))
    pred = M @ [dv_of_t(t0), w_of_t(t0)] + c
    assert np.allclose(pred, ddz, atol=1e-5 * (np.abs(ddz).max() + np.abs(dz).max()))


@given(camera_and_state(), speeds())
def test_eq18_matrix_is_the_derivative_of_the_image_acceleration(cs, v):
    cam, x = cs
    M, c = F.image_acceleration_affine(cam, x, v)
    ddz = lambda q: F.flat_from_state(cam, x, v, q[1], q[0])[2]  # noqa: E731
    assert np.allclose(M, fd_jacobian(ddz, np.array([0.3, 0.7]), 1e-4), rtol=1e-6,
                       atol=1e-8 * np.abs(M).max())
    assert np.allclose(c, ddz(np.zeros(2)), rtol=1e-12, atol=1e-9)
    _, Jh, _ = cam.project_derivatives(x[:2])
    assert np.linalg.det(M) == pytest.approx(v * np.linalg.det(Jh), rel=1e-9)


@given(camera_and_state(), speeds(), st.tuples(st.floats(-300, 300), st.floats(-300, 300)))
def test_linearising_feedback_inverts_eq18(cs, v, V):
    cam, x = cs
    dv, w = F.linearising_feedback(cam, x, v, V)
    _z, _dz, ddz = F.flat_from_state(cam, x, v, w, dv)
    assert np.allclose(ddz, V, rtol=1e-9, atol=1e-9 * 300)


# ------------------------------------------------------------------ Brunovsky
def test_brunovsky_discretisation_is_the_matrix_exponential():
    A, B = F.brunovsky_continuous()
    Te = 0.1
    big = np.zeros((6, 6))
    big[:4, :4], big[:4, 4:] = A, B
    E = expm(big * Te)
    Ad, Bd = F.brunovsky_discrete(Te)
    assert np.allclose(Ad, E[:4, :4], atol=1e-15) and np.allclose(Bd, E[:4, 4:], atol=1e-15)
    with pytest.raises(ValueError, match="Te_s"):
        F.brunovsky_discrete(-0.1)


def rk4_extended(cam, xe, V, dt, n):
    """Fine RK4 of the robot with its speed as a state, under the linearising feedback."""

    def f(s):
        dv, w = F.linearising_feedback(cam, s[:3], s[3], V)
        return np.array([s[3] * np.cos(s[2]), s[3] * np.sin(s[2]), w, dv])

    for _ in range(n):
        k1 = f(xe)
        k2 = f(xe + 0.5 * dt * k1)
        k3 = f(xe + 0.5 * dt * k2)
        k4 = f(xe + dt * k3)
        xe = xe + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return xe


# 20 draws: each integrates the extended model with 1,000 RK4 steps in Python (2/3 s a
# draw); the suite's other 60-draw properties cover the same maps
@settings(max_examples=20)
@given(camera_and_state(), speeds(0.15, 0.4), st.integers(0, 2**32 - 1))
def test_brunovsky_prediction_matches_nonlinear_model_under_linearising_feedback(cs, v0, seed):
    cam, x0 = cs
    rng = np.random.default_rng(seed)
    Te, N, sub = 0.1, 10, 100  # 1 s, RK4 step 1 ms
    # image accelerations of a gentle motion: those of (v', w) ~ small, perturbed per sample
    M, c = F.image_acceleration_affine(cam, x0, v0)
    V = M @ [0.0, rng.uniform(-1, 1)] + c + rng.normal(0, 0.05, (N, 2)) * np.abs(c).max()
    z0, dz0, _ = F.flat_from_state(cam, x0, v0, 0.0, 0.0)
    Z = F.brunovsky_rollout(F.flat_state(z0, dz0), V, Te)
    xe = np.append(x0, v0)
    for k in range(N):
        try:
            xe = rk4_extended(cam, xe, V[k], Te / sub, sub)
        except F.FlatSingularityError:
            assume(False)
        assume(abs(xe[3]) > 0.05 and cam.depth_m(xe[:2]) > 0.2 * cam.height_m)
        uv = cam.project(xe[:2])
        assert np.allclose(uv, Z[k, [0, 2]], rtol=0, atol=1e-6)


# ------------------------------------------------------------------ singularity v = 0
def test_v_zero_is_reported_not_nan():
    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0, -1.5, 1.5], [0, 0.3])
    x = np.array([0.0, 0.3, 0.4])
    z = cam.project(x[:2])
    with pytest.raises(F.FlatSingularityError, match="singular"):
        F.state_from_flat(cam, z, [0.0, 0.0])
    with pytest.raises(F.FlatSingularityError, match="v"):
        F.inputs_from_flat(cam, z, [0.0, 0.0], [10.0, 0.0])
    with pytest.raises(F.FlatSingularityError, match="sample 1"):
        F.inputs_from_flat(cam, [z, z], [[10.0, 0.0], [0.0, 0.0]], [[0, 0], [0, 0]])
    with pytest.raises(F.FlatSingularityError):
        F.linearising_feedback(cam, x, 0.0, [1.0, 2.0])
    with pytest.raises(ValueError):  # a FlatSingularityError is a ValueError
        F.linearising_feedback(cam, x, np.nan, [1.0, 2.0])
    # just above the threshold everything is finite
    dv, w = F.linearising_feedback(cam, x, 1e-3, [1.0, 2.0])
    assert np.isfinite(dv) and np.isfinite(w)


def test_bad_direction_rejected():
    cam = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0, -1.5, 1.5], [0, 0.3])
    with pytest.raises(ValueError, match="direction"):
        F.state_from_flat(cam, [320, 240], [10.0, 0.0], direction=0)
