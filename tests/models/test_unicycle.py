import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flatvpc.models import unicycle
from tests.numerics import fd_jacobian

states = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-np.pi, np.pi)).map(np.array)
inputs = st.tuples(st.floats(-0.5, 0.5), st.floats(-4, 4)).map(np.array)


def test_sinc_and_derivative_near_zero_match_exact_formula():
    a = np.array([1e-6, 1e-4, 9.9e-4, 1.1e-3, 0.1, 1.0, -0.5])
    big = a[np.abs(a) >= 1e-3]
    assert np.allclose(unicycle.sinc(big), np.sin(big) / big, rtol=1e-15, atol=0)
    # series against the exact formula where the latter is still accurate
    assert unicycle.sinc(9.9e-4) == pytest.approx(np.sin(9.9e-4) / 9.9e-4, rel=1e-15)
    assert unicycle.dsinc(0.5) == pytest.approx((0.5 * np.cos(0.5) - np.sin(0.5)) / 0.25, rel=1e-14)
    h = 1e-5
    for x in (0.0, 5e-4, 2e-3, 0.7):
        fd = (unicycle.sinc(x + h) - unicycle.sinc(x - h)) / (2 * h)
        assert unicycle.dsinc(x) == pytest.approx(fd, abs=1e-9)


@given(states, inputs, st.floats(0.01, 0.5))
def test_exact_step_matches_fine_rk4(x, u, Te):
    exact = unicycle.step_exact(x, u, Te)
    rk4 = unicycle.step_rk4(x, u, Te, substeps=400)
    assert np.allclose(exact, rk4, rtol=0, atol=1e-11)


def test_exact_step_known_arc():
    # quarter circle of radius 1 m: v = 1, w = 1, t = pi/2
    x = unicycle.step_exact([0.0, 0.0, 0.0], [1.0, 1.0], np.pi / 2)
    assert np.allclose(x, [1.0, 1.0, np.pi / 2], atol=1e-15)


@pytest.mark.parametrize("w", [0.0, 1e-12, 1e-9, 1e-6, -1e-7])
def test_straight_line_limit_is_precise(w):
    x0, v, Te = np.array([0.3, -0.2, 0.7]), 0.4, 0.1
    exact = unicycle.step_exact(x0, [v, w], Te)
    # independent: second-order Taylor expansion of the arc in w, exact to O(w^2)
    phi = x0[2] + 0.5 * w * Te
    ref = x0 + np.array([v * Te * np.cos(phi), v * Te * np.sin(phi), w * Te])
    assert np.allclose(exact, ref, rtol=0, atol=1e-17 + abs(w) ** 2 * 1e-2)
    assert np.allclose(exact, unicycle.step_rk4(x0, [v, w], Te, substeps=200), atol=1e-15)


@given(states, inputs, st.floats(0.01, 0.5))
def test_step_jacobians_match_finite_differences(x, u, Te):
    _, A, B = unicycle.step_exact_jacobians(x, u, Te)
    assert np.allclose(A, fd_jacobian(lambda s: unicycle.step_exact(s, u, Te), x), atol=1e-8)
    assert np.allclose(B, fd_jacobian(lambda c: unicycle.step_exact(x, c, Te), u), atol=1e-8)


def test_vectorised_over_states_and_inputs():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (4, 5, 3))
    U = rng.uniform(-1, 1, (4, 5, 2))
    batch = unicycle.step_exact(X, U, 0.1)
    xn, A, B = unicycle.step_exact_jacobians(X, U, 0.1)
    assert batch.shape == (4, 5, 3) and A.shape == (4, 5, 3, 3) and B.shape == (4, 5, 3, 2)
    for i in range(4):
        for j in range(5):
            one, a, b = unicycle.step_exact_jacobians(X[i, j], U[i, j], 0.1)
            assert np.array_equal(batch[i, j], unicycle.step_exact(X[i, j], U[i, j], 0.1))
            assert np.allclose(one, xn[i, j]) and np.allclose(a, A[i, j]) and np.allclose(b, B[i, j])
    assert np.allclose(unicycle.step_rk4(X, U, 0.1, 50), batch, atol=1e-9)


def test_dynamics_is_eq1():
    assert np.allclose(unicycle.dynamics([0, 0, np.pi / 3], [2.0, 0.5]),
                       [2 * np.cos(np.pi / 3), 2 * np.sin(np.pi / 3), 0.5])


def test_rk4_rejects_zero_substeps():
    with pytest.raises(ValueError, match="substeps"):
        unicycle.step_rk4([0, 0, 0], [1, 0], 0.1, substeps=0)


def test_wrap_angle():
    assert np.allclose(unicycle.wrap_angle([3 * np.pi, -3.5 * np.pi, 0.1]), [-np.pi, 0.5 * np.pi, 0.1])


def test_dsinc_over_sinc_is_the_ratio():
    a = np.array([-1.4, -0.49, -0.3, -2e-3, -5e-4, 0.0, 1e-6, 8e-4, 0.01, 0.45, 0.7, 1.5])
    # independent: cot(a) - 1/a in long double where it cancels least
    aa = a.astype(np.longdouble)
    safe = np.where(aa == 0, 1, aa)
    ref = np.where(aa == 0, 0, np.cos(safe) / np.sin(safe) - 1 / safe).astype(float)
    assert np.allclose(unicycle.dsinc_over_sinc(a), ref, rtol=1e-9, atol=1e-15)
    ratio = unicycle.dsinc(a) / unicycle.sinc(a)
    assert np.allclose(unicycle.dsinc_over_sinc(a), ratio, rtol=1e-8, atol=1e-15)
