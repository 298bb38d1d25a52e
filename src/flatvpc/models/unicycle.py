"""Unicycle robot on the floor plane, eq. (1) of the paper.

State ``x = (x_m, y_m, theta_rad)`` (shape ``(..., 3)``), input ``u = (v_mps, w_radps)``
(shape ``(..., 2)``). All functions broadcast over leading dimensions.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.models.checks import check_array, check_int, check_real

FloatArray = NDArray[np.float64]

#: Below this |a| the series of sin(a)/a and its derivative are used (error < 1e-20).
_SINC_SERIES_BELOW = 1e-3


def sinc(a: ArrayLike, check: bool = True) -> FloatArray:
    """sin(a)/a (unnormalised, unlike ``np.sinc``); 1 at a = 0.

    The quotient has no cancellation, so it is accurate to machine precision for any
    nonzero ``a``, however small; only ``a == 0`` needs its limit. ``check=False``: ``a``
    is a float array already (a hot path's own arrays).
    """
    return _sinc(check_array("a", a, finite=False) if check else np.asarray(a, dtype=np.float64))


def _sinc(a: FloatArray) -> FloatArray:
    """``sinc`` of a float array (no argument checks: the hot path's own arrays)."""
    zero = a == 0.0
    safe = np.where(zero, 1.0, a)
    return np.where(zero, 1.0, np.sin(safe) / safe)


def dsinc(a: ArrayLike) -> FloatArray:
    """d/da of sin(a)/a = (a cos a - sin a)/a^2, with its series near a = 0."""
    return _dsinc(check_array("a", a, finite=False))


def _dsinc(a: FloatArray) -> FloatArray:
    """``dsinc`` of a float array (no argument checks: the hot path's own arrays)."""
    small = np.abs(a) < _SINC_SERIES_BELOW
    a2 = a * a
    safe = np.where(small, 1.0, a)
    exact = (safe * np.cos(safe) - np.sin(safe)) / (safe * safe)
    return np.where(small, -a / 3.0 + a * a2 / 30.0 - a * a2 * a2 / 840.0, exact)


def dsinc_over_sinc(a: ArrayLike, check: bool = True) -> FloatArray:
    """``dsinc(a) / sinc(a) = cot(a) - 1/a`` for ``|a| < pi``.

    For ``|a| < 0.5`` (every turn of a period at |w| < 10 rad/s, Te = 0.1 s) the Laurent
    series of the cotangent to ``a^13`` (relative error < 2e-10, no cancellation);
    beyond, the closed form. ``check=False`` as for ``sinc``.
    """
    a = check_array("a", a, finite=False) if check else np.asarray(a, dtype=np.float64)
    a2 = a * a
    series = -a * (1.0 / 3.0 + a2 * (1.0 / 45.0 + a2 * (2.0 / 945.0 + a2 * (
        1.0 / 4725.0 + a2 * (2.0 / 93555.0 + a2 * (1382.0 / 638512875.0
                                                   + a2 * (4.0 / 18243225.0)))))))
    if np.abs(a).max(initial=0.0) < 0.5:
        return series
    small = np.abs(a) < 0.5
    safe = np.where(small, 1.0, a)
    return np.where(small, series, 1.0 / np.tan(safe) - 1.0 / safe)


def _state_and_input(x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``x`` (..., 3) and ``u`` (..., 2) as finite float arrays (errors name them)."""
    return check_array("x", x, (..., 3)), check_array("u", u, (..., 2))


def dynamics(x: ArrayLike, u: ArrayLike) -> FloatArray:
    """Eq. (1)/(5): time derivative of the posture, ``(v cos th, v sin th, w)``, shape (..., 3)."""
    x, u = _state_and_input(x, u)
    return _dynamics(x, u)


def _dynamics(x: FloatArray, u: FloatArray) -> FloatArray:
    """``dynamics`` of checked arrays."""
    v, w = u[..., 0], u[..., 1]
    th = x[..., 2]
    return np.stack(np.broadcast_arrays(v * np.cos(th), v * np.sin(th), w), axis=-1)


def step_exact(x: ArrayLike, u: ArrayLike, Te_s: float, check: bool = True) -> FloatArray:
    """Exact discretisation of eq. (1) over ``Te_s`` with (v, w) held constant.

    The robot follows a circular arc; its chord has length ``v Te sinc(w Te / 2)`` and
    direction ``theta + w Te / 2``, which stays exact as w -> 0 (straight line).
    ``check=False`` (like ``Camera.project``): ``x`` and ``u`` are already float arrays of
    the right shapes, as in the controller's own step, so the argument checks are skipped.
    """
    if check:
        xa, ua = _state_and_input(x, u)
        Te_s = check_real("Te_s", Te_s)
    else:  # the caller's promise, as documented: float arrays of the right shapes
        xa, ua = cast(FloatArray, x), cast(FloatArray, u)
    if xa.shape == (3,) and ua.shape == (2,):  # one posture: scalar maths is ~10x faster
        v_, w_ = float(ua[0]), float(ua[1])
        h = 0.5 * w_ * Te_s
        c = v_ * Te_s * (math.sin(h) / h if h != 0.0 else 1.0)
        ph = float(xa[2]) + h
        return np.array([xa[0] + c * math.cos(ph), xa[1] + c * math.sin(ph), xa[2] + w_ * Te_s])
    v, w = ua[..., 0], ua[..., 1]
    half = 0.5 * w * Te_s
    chord = v * Te_s * sinc(half)
    phi = xa[..., 2] + half
    return np.stack(
        np.broadcast_arrays(
            xa[..., 0] + chord * np.cos(phi),
            xa[..., 1] + chord * np.sin(phi),
            xa[..., 2] + w * Te_s,
        ),
        axis=-1,
    )


def step_exact_jacobians(
    x: ArrayLike, u: ArrayLike, Te_s: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Exact step and its Jacobians: ``(x_next, dx_next/dx (...,3,3), dx_next/du (...,3,2))``."""
    x, u = _state_and_input(x, u)
    Te_s = check_real("Te_s", Te_s)
    v, w = np.broadcast_arrays(u[..., 0], u[..., 1])
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    half = 0.5 * w * Te_s
    s = sinc(half)
    ds = dsinc(half)
    chord = v * Te_s * s
    phi = x[..., 2] + half
    c, sn = np.cos(phi), np.sin(phi)
    x_next = np.stack(
        np.broadcast_arrays(x[..., 0] + chord * c, x[..., 1] + chord * sn, x[..., 2] + w * Te_s),
        axis=-1,
    )
    A = np.zeros((*shape, 3, 3))
    A[..., 0, 0] = 1.0
    A[..., 1, 1] = 1.0
    A[..., 2, 2] = 1.0
    A[..., 0, 2] = -chord * sn
    A[..., 1, 2] = chord * c
    B = np.zeros((*shape, 3, 2))
    dchord_dw = v * Te_s * ds * 0.5 * Te_s
    B[..., 0, 0] = Te_s * s * c
    B[..., 1, 0] = Te_s * s * sn
    B[..., 0, 1] = dchord_dw * c - chord * sn * 0.5 * Te_s
    B[..., 1, 1] = dchord_dw * sn + chord * c * 0.5 * Te_s
    B[..., 2, 1] = Te_s
    return x_next, A, B


def step_rk4(x: ArrayLike, u: ArrayLike, Te_s: float, substeps: int = 1) -> FloatArray:
    """Classical Runge-Kutta 4 integration of eq. (1) over ``Te_s`` in ``substeps`` steps."""
    substeps = check_int("substeps", substeps, 1)
    x, u = _state_and_input(x, u)
    Te_s = check_real("Te_s", Te_s)
    h = Te_s / substeps
    for _ in range(substeps):
        k1 = _dynamics(x, u)
        k2 = _dynamics(x + 0.5 * h * k1, u)
        k3 = _dynamics(x + 0.5 * h * k2, u)
        k4 = _dynamics(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def wrap_angle(theta_rad: ArrayLike) -> FloatArray:
    """Angle wrapped to [-pi, pi)."""
    return (check_array("theta_rad", theta_rad, finite=False) + np.pi) % (2.0 * np.pi) - np.pi
