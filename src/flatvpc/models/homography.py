"""Planar homographies and their first two derivatives (pure array functions).

A homography ``M`` (3x3) maps a 2-D point ``p`` to ``q = (m1/m3, m2/m3)`` with
``m = M @ (p, 1)``. Both the floor-to-image map of eq. (12) and its inverse (eq. 13)
are homographies, so one set of derivatives serves both.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def homogeneous_image(M: FloatArray, p: ArrayLike) -> FloatArray:
    """``M @ (p, 1)`` for points ``p`` of shape (..., 2); returns shape (..., 3)."""
    p = np.asarray(p, dtype=float)
    out: FloatArray = p @ M[:, :2].T + M[:, 2]
    return out


def _reciprocal(m3: FloatArray) -> FloatArray:
    """1/m3, and NaN where m3 == 0 (a point at infinity), without a floating-point warning;
    callers check m3 and report such points."""
    if m3.all():
        return 1.0 / m3
    out = np.full(np.shape(m3), np.nan)
    return np.reciprocal(m3, out=out, where=m3 != 0)


def apply(M: FloatArray, p: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Image of ``p`` (..., 2) under ``M``: ``(q (..., 2), m3 (...))``; m3 is the scale."""
    m = homogeneous_image(M, p)
    m3 = m[..., 2]
    return m[..., :2] * _reciprocal(m3)[..., None], m3


def jacobian(M: FloatArray, p: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Image, scale and Jacobian ``J[i, a] = (M[i, a] - q_i M[2, a]) / m3`` (..., 2, 2)."""
    m = homogeneous_image(M, p)
    m3 = m[..., 2]
    inv = _reciprocal(m3)
    q = m[..., :2] * inv[..., None]
    J = (M[:2, :2] - q[..., :, None] * M[2, :2]) * inv[..., None, None]
    return q, m3, J


def derivatives(
    M: FloatArray, p: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Image, Jacobian and Hessian of the homography at ``p``.

    Returns ``(q (...,2), m3 (...), J (...,2,2), Hq (...,2,2,2))`` with
    ``J[i, a] = dq_i/dp_a = (M[i, a] - q_i M[2, a]) / m3`` and
    ``Hq[i, a, b] = -(J[i, b] M[2, a] + J[i, a] M[2, b]) / m3``.
    """
    q, m3, J = jacobian(M, p)
    inv = _reciprocal(m3)
    row3 = M[2, :2]
    Hq = -(J[..., :, None, :] * row3[:, None] + J[..., :, :, None] * row3[None, :])
    Hq = Hq * inv[..., None, None, None]
    return q, m3, J, Hq


def directional(M: FloatArray, p: ArrayLike, dp: ArrayLike
                ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Image, scale, Jacobian, and the first two derivatives along ``dp`` at ``p``.

    Returns ``(q, m3, J, J dp, N)`` with ``N[i, a] = Hq[i, a, b] dp_b
    = -((J dp)_i M[2, a] + J[i, a] (M[2, :2] . dp)) / m3`` (..., 2, 2): the derivative of
    ``J(p) dp`` with respect to ``p``. Cheaper than ``derivatives`` when only these
    contractions are needed (the velocity of an image point and its sensitivity).
    """
    m = homogeneous_image(M, p)
    m3 = m[..., 2]
    inv = _reciprocal(m3)[..., None]
    q = m[..., :2] * inv
    dp = np.asarray(dp, dtype=float)
    # J dp = (M[:2, :2] dp - q (M[2, :2] . dp)) / m3, written without forming J first
    c = (dp @ M[2, :2])[..., None]
    Jdp = (dp @ M[:2, :2].T - q * c) * inv
    J = (M[:2, :2] - q[..., :, None] * M[2, :2]) * inv[..., None]
    N = -(Jdp[..., :, None] * M[2, :2] + J * c[..., None]) * inv[..., None]
    return q, m3, J, Jdp, N
