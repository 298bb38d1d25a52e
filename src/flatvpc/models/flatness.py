"""Differential flatness of the robot + camera system for any camera posture (sec. 4.1-4.2).

The flat output is the image point ``z = y_m = (u_p, v_p)`` (px). Writing ``G = H^-1`` for
the image-to-floor homography, the floor point is ``p = G(z)`` (eq. 13), its velocity
``p' = J_G(z) z'`` and acceleration ``p'' = J_G(z) z'' + H_G(z)[z', z']``. Then (eq. 15-17)

* ``theta = atan2(p'_y, p'_x)`` (+ pi when driving backward),
* ``v = s |p'|`` with ``s = +1`` forward, ``-1`` backward,
* ``w = (p'_x p''_y - p'_y p''_x) / |p'|^2``.

Conversely ``z' = J_H(p) p'`` and ``z'' = J_H(p) p'' + H_H(p)[p', p']`` with
``p' = v (cos th, sin th)`` and ``p'' = v' (cos th, sin th) + v w (-sin th, cos th)``, which
is affine in ``(v', w)`` (eq. 18). All of it is closed form; see ``docs/models.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.models.camera import Camera
from flatvpc.models.checks import check_array, check_instance, check_real

FloatArray = NDArray[np.float64]

#: Floor speed (m/s) under which the flat inverse is declared singular (eq. 15, 17).
DEFAULT_V_EPS_MPS = 1e-6


class Direction(IntEnum):
    """Direction of motion along the path; the heading is ambiguous by pi without it."""

    FORWARD = 1
    BACKWARD = -1


class FlatSingularityError(ValueError):
    """The flat inverse is undefined: the robot is (nearly) at rest, v = 0 (eq. 15, 17)."""


@dataclass(frozen=True)
class FlatTrajectoryPoint:
    """State, inputs and input rate recovered from the flat output and its derivatives."""

    state_m_rad: FloatArray  # (..., 3): x_m, y_m, theta_rad  (eq. 13, 15)
    v_mps: FloatArray  # (...)  eq. (16)
    w_radps: FloatArray  # (...)  eq. (17)
    dv_mps2: FloatArray  # (...)  time derivative of eq. (16)


def _sign(direction: Direction | ArrayLike) -> FloatArray:
    s = check_array("direction", direction, finite=False)
    if not np.all(np.abs(np.abs(s) - 1.0) == 0.0):
        raise ValueError(f"direction must be +1 (forward) or -1 (backward), got {s.tolist()}")
    return s


def _quad(Hq: FloatArray, a: FloatArray) -> FloatArray:
    """``Hq[i, j, k] a_j a_k`` over leading dimensions."""
    quad: FloatArray = np.einsum("...ijk,...j,...k->...i", Hq, a, a)
    return quad


def _xy(name: str, value: ArrayLike) -> FloatArray:
    """Image or floor vectors (..., 2), finite (errors name ``name``)."""
    return check_array(name, value, (..., 2))


def _v_eps(v_eps_mps: float) -> float:
    return check_real("v_eps_mps", v_eps_mps, 0.0)


def _raise_if_singular(speed_mps: FloatArray, v_eps_mps: float) -> None:
    flat = np.reshape(speed_mps, -1)
    if not np.all(np.isfinite(flat)):
        raise ValueError(f"non-finite speed at sample {int(np.argmin(np.isfinite(flat)))}")
    bad = ~(flat > v_eps_mps)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise FlatSingularityError(
            f"flat inverse singular at sample {i}: floor speed {float(flat[i]):.3g} m/s <= "
            f"{v_eps_mps:g} m/s, so theta and w are undefined (eq. 15, 17 divide by v)"
        )


def floor_motion(camera: Camera, z_px: ArrayLike, dz_pxps: ArrayLike,
                 ddz_pxps2: ArrayLike | None = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Floor position (eq. 13), velocity and acceleration from the flat output.

    Returns ``(p_m, dp_mps, ddp_mps2)``, each (..., 2); ``ddp`` is zeros if ``ddz`` is None.
    """
    check_instance("camera", camera, Camera)
    z, dz = _xy("z_px", z_px), _xy("dz_pxps", dz_pxps)
    ddz = None if ddz_pxps2 is None else _xy("ddz_pxps2", ddz_pxps2)
    p, Jg, Hg = camera.back_project_derivatives(z)
    dp = np.einsum("...ij,...j->...i", Jg, dz)
    if ddz is None:
        return p, dp, np.zeros_like(dp)
    ddp = np.einsum("...ij,...j->...i", Jg, ddz) + _quad(Hg, dz)
    return p, dp, ddp


def state_from_flat(camera: Camera, z_px: ArrayLike, dz_pxps: ArrayLike,
                    direction: Direction | ArrayLike = Direction.FORWARD,
                    v_eps_mps: float = DEFAULT_V_EPS_MPS) -> FloatArray:
    """Eq. (13) and (15): posture (..., 3) from the image point and its velocity.

    Raises ``FlatSingularityError`` where the floor speed is below ``v_eps_mps``.
    """
    s, v_eps_mps = _sign(direction), _v_eps(v_eps_mps)
    p, dp, _ = floor_motion(camera, z_px, dz_pxps)
    _raise_if_singular(np.hypot(dp[..., 0], dp[..., 1]), v_eps_mps)
    return _posture(p, dp, s)


def _posture(p: FloatArray, dp: FloatArray, s: FloatArray) -> FloatArray:
    theta = np.arctan2(s * dp[..., 1], s * dp[..., 0])
    return np.concatenate((p, theta[..., None]), axis=-1)


def inputs_from_flat(camera: Camera, z_px: ArrayLike, dz_pxps: ArrayLike, ddz_pxps2: ArrayLike,
                     direction: Direction | ArrayLike = Direction.FORWARD,
                     v_eps_mps: float = DEFAULT_V_EPS_MPS) -> FlatTrajectoryPoint:
    """Eq. (13), (15), (16), (17): state, (v, w) and dv/dt from the flat output up to z''."""
    s, v_eps_mps = _sign(direction), _v_eps(v_eps_mps)
    if ddz_pxps2 is None:
        raise TypeError("ddz_pxps2 must be an array of real numbers, got NoneType None")
    p, dp, ddp = floor_motion(camera, z_px, dz_pxps, ddz_pxps2)
    speed2 = dp[..., 0] ** 2 + dp[..., 1] ** 2
    speed = np.sqrt(speed2)
    _raise_if_singular(speed, v_eps_mps)
    w = (dp[..., 0] * ddp[..., 1] - dp[..., 1] * ddp[..., 0]) / speed2
    dv = s * (dp[..., 0] * ddp[..., 0] + dp[..., 1] * ddp[..., 1]) / speed
    s_b = np.broadcast_to(s, speed.shape)
    return FlatTrajectoryPoint(_posture(p, dp, s), s_b * speed, w, dv)


def _floor_derivatives(x: FloatArray, v: FloatArray, w: FloatArray,
                       dv: FloatArray) -> tuple[FloatArray, FloatArray]:
    c, s = np.cos(x[..., 2]), np.sin(x[..., 2])
    dp = np.stack((v * c, v * s), axis=-1)
    ddp = np.stack((dv * c - v * w * s, dv * s + v * w * c), axis=-1)
    return dp, ddp


def flat_from_state(camera: Camera, x_m_rad: ArrayLike, v_mps: ArrayLike, w_radps: ArrayLike,
                    dv_mps2: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The converse map: ``(z, z', z'')`` (each (..., 2)) from the posture, (v, w) and v'."""
    check_instance("camera", camera, Camera)
    x = check_array("x_m_rad", x_m_rad, (..., 3))
    v, w, dv = np.broadcast_arrays(*(check_array(n, a) for n, a in (
        ("v_mps", v_mps), ("w_radps", w_radps), ("dv_mps2", dv_mps2))))
    dp, ddp = _floor_derivatives(x, v, w, dv)
    z, Jh, Hh = camera.project_derivatives(x[..., :2])
    dz = np.einsum("...ij,...j->...i", Jh, dp)
    ddz = np.einsum("...ij,...j->...i", Jh, ddp) + _quad(Hh, dp)
    return z, dz, ddz


def image_acceleration_affine(camera: Camera, x_m_rad: ArrayLike,
                              v_mps: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Eq. (18) written ``z'' = M (v', w) + c`` at posture ``x`` and speed ``v``.

    Returns ``M`` (..., 2, 2) and ``c`` (..., 2) (px/s^2 per unit input, px/s^2).
    ``det M = v det J_H``: singular at v = 0.
    """
    check_instance("camera", camera, Camera)
    return _image_acceleration_affine(camera, check_array("x_m_rad", x_m_rad, (..., 3)),
                                      check_array("v_mps", v_mps))


def _image_acceleration_affine(camera: Camera, x: FloatArray,
                               v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``image_acceleration_affine`` of checked arguments."""
    c, s = np.cos(x[..., 2]), np.sin(x[..., 2])
    _, Jh, Hh = camera.project_derivatives(x[..., :2])
    dp = np.stack((v * c, v * s), axis=-1)
    G = np.stack((np.stack((c, -v * s), axis=-1), np.stack((s, v * c), axis=-1)), axis=-2)
    return Jh @ G, _quad(Hh, dp)


def linearising_feedback(camera: Camera, x_m_rad: ArrayLike, v_mps: ArrayLike,
                         V_pxps2: ArrayLike,
                         v_eps_mps: float = DEFAULT_V_EPS_MPS) -> tuple[FloatArray, FloatArray]:
    """Inverse of eq. (18): ``(v', w)`` that make the image acceleration equal ``V``.

    Raises ``FlatSingularityError`` where ``|v| <= v_eps_mps`` (M is singular there).
    """
    check_instance("camera", camera, Camera)
    x = check_array("x_m_rad", x_m_rad, (..., 3))
    v = check_array("v_mps", v_mps)
    V = _xy("V_pxps2", V_pxps2)
    _raise_if_singular(np.abs(v), _v_eps(v_eps_mps))
    M, c = _image_acceleration_affine(camera, x, v)
    sol = cast(FloatArray, np.linalg.solve(M, (V - c)[..., None]))[..., 0]  # stubs: floating[Any]
    return sol[..., 0], sol[..., 1]


def brunovsky_continuous() -> tuple[FloatArray, FloatArray]:
    """Eq. (19)-(20): ``(A, B)`` of ``Z' = A Z + B V`` with ``Z = (u_p, u_p', v_p, v_p')``."""
    A = np.zeros((4, 4))
    A[0, 1] = A[2, 3] = 1.0
    B = np.zeros((4, 2))
    B[1, 0] = B[3, 1] = 1.0
    return A, B


def brunovsky_discrete(Te_s: float) -> tuple[FloatArray, FloatArray]:
    """Exact zero-order-hold discretisation of eq. (19): ``Z_{k+1} = Ad Z_k + Bd V_k``."""
    Te_s = check_real("Te_s", Te_s, 0.0, strict_min=True)
    Ad = np.eye(4)
    Ad[0, 1] = Ad[2, 3] = Te_s
    Bd = np.zeros((4, 2))
    Bd[0, 0] = Bd[2, 1] = 0.5 * Te_s**2
    Bd[1, 0] = Bd[3, 1] = Te_s
    return Ad, Bd


def flat_state(z_px: ArrayLike, dz_pxps: ArrayLike) -> FloatArray:
    """Brunovsky state ``Z = (u_p, u_p', v_p, v_p')`` (..., 4) from ``z`` and ``z'``."""
    z, dz = _xy("z_px", z_px), _xy("dz_pxps", dz_pxps)
    return np.stack((z[..., 0], dz[..., 0], z[..., 1], dz[..., 1]), axis=-1)


def brunovsky_rollout(Z0: ArrayLike, V: ArrayLike, Te_s: float) -> FloatArray:
    """Brunovsky states at samples 1..N (..., N, 4) for held inputs ``V`` (..., N, 2)."""
    Ad, Bd = brunovsky_discrete(Te_s)
    Z = check_array("Z0", Z0, (..., 4))
    V = check_array("V", V, (..., None, 2))
    out = np.empty((*np.broadcast_shapes(Z.shape[:-1], V.shape[:-2]), V.shape[-2], 4))
    for j in range(V.shape[-2]):
        Z = Z @ Ad.T + V[..., j, :] @ Bd.T
        out[..., j, :] = Z
    return out
