"""The EKF's arithmetic (``ekf.py``), written once as small functions on arrays.

Each function is compiled by numba (``compiled.jit.njit``) with the control step, and the
same code is the pure-Python path: ``compiled.twin.python_twin(fn)`` is ``fn.py_func`` with every
compiled function it calls replaced by that function's own ``py_func`` (recursively), so
Python never waits for the compiler and no hand-kept copy of the filter exists.

State ``z = (x_m, y_m, theta_rad, s_v, s_w, b_w)``, covariance ``P`` (6, 6):

* ``transition``: the exact arc of eq. (1) over ``dt_s`` with the executed command
  ``(s_v v, s_w w + b_w)``, and its Jacobian chained through the scales and the bias;
* ``observation``: the image point of the posture through the camera homography, eq. (2)
  (``m = H (x, y, 1)``, ``(u, v) = (m_1, m_2) / m_3``), and its Jacobian;
* ``propagate``: ``F P F' + Q dt`` (Q: the random walks' variances per second);
* ``joseph_update``: the measurement update in Joseph form, behind a chi-square gate on
  the normalised innovation squared (NIS);
* ``ekf_period``: one period fused (time update with the command sent last, image point,
  optional heading), the one call per period of ``EstimatingController`` before the
  inner controller's step;
* ``sent_command``: the inner controller's command compensated for the estimated scales
  and bias, within the actuator bounds (``Limits.clip``), the one call after it.

The functions are cached in the control step's folder (``compiled/shared_cache``),
stamped with the hash of this file and of the step's sources (the compiler's options in
``jit.py`` among them): editing either compiles them again. They call nothing outside
this file (``compiled/predict.py`` has a ``sinc`` and a projection too, but cannot be
imported where numba has no cache folder, ``compiled.cache_problem``; these then stay
Python functions).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from flatvpc.control.compiled import cache_problem
from flatvpc.types import Command, FloatArray, Px2

Fn = TypeVar("Fn", bound=Callable[..., Any])

#: 99.9 % quantiles of the chi-square distribution with 2 and 1 degrees of freedom.
CHI2_2_999 = 13.815510557964274
CHI2_1_999 = 10.827566170662733
#: Indices of the parameters in the state.
S_V, S_W, B_W = 3, 4, 5
N_STATE = 6
#: ``ekf_period``'s output buffer: the posture (3), the image point it predicts (2, NaN
#: behind the camera), the image point's and the heading's outcome (``ACCEPTED``,
#: ``REJECTED`` by the gate, ``ABSENT``: none given), their NIS (NaN: none), whether the
#: posture is finite and in front of the camera (1/0) and the parameters (s_v, s_w, b_w).
O_POSTURE, O_IMAGE_PX, O_IMAGE, O_HEADING, O_NIS_PX, O_NIS_HEADING = 0, 3, 5, 6, 7, 8
O_IN_FRONT, O_PARAMETERS, OUT_SIZE = 9, 10, 13
ACCEPTED, REJECTED, ABSENT = 1.0, 0.0, -1.0
#: The smallest scale the compensation divides by (a robot that executes less than a
#: fifth of its command is broken, not miscalibrated).
MIN_SCALE = 0.2

_COMPILABLE = cache_problem() is None
_SINC_SERIES_BELOW = 1e-3  # models.unicycle._SINC_SERIES_BELOW
_MIN_DEPTH_M = 1e-9  # models.camera.MIN_DEPTH_M


if _COMPILABLE:
    from flatvpc.control.compiled import jit, shared_cache
    from flatvpc.control.compiled.jit import njit as _njit

    # cached beside the control step's kernels (one folder for ``flatvpc compile --force``,
    # the repair of an unreadable cache and the "all cached" checks); before any function
    # is decorated
    shared_cache.register_beside(Path(__file__), Path(jit.__file__).parent)


def njit(fn: Fn) -> Fn:
    """``compiled.jit.njit`` where the compiled step can be used, else ``fn`` itself (no
    numba, ``FLATVPC_COMPILED=0``, no folder for numba's cache)."""
    return _njit(fn) if _COMPILABLE else fn


# ----------------------------------------------------------------------------- helpers
@njit
def sinc(a: float) -> float:
    """sin(a)/a, 1 at 0 (``unicycle.sinc`` of one number)."""
    return 1.0 if a == 0.0 else math.sin(a) / a


@njit
def dsinc(a: float) -> float:
    """d/da sin(a)/a, by its series below 1e-3 (``unicycle.dsinc`` of one number)."""
    if abs(a) < _SINC_SERIES_BELOW:
        a2 = a * a
        return -a / 3.0 + a * a2 / 30.0 - a * a2 * a2 / 840.0
    return (a * math.cos(a) - math.sin(a)) / (a * a)


# ----------------------------------------------------------------------------- the model
@njit
def executed(z: FloatArray, u: Command) -> tuple[float, float]:
    """What the robot executes, (v_mps, w_radps), for the command ``u`` under the
    state's scales and bias: ``(s_v v, s_w w + b_w)``."""
    return z[S_V] * u[0], z[S_W] * u[1] + z[B_W]


@njit
def transition(z: FloatArray, u: Command, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """The state after ``dt_s`` with ``u`` held and its Jacobian ``F`` (6, 6).

    Eq. (1) integrated exactly: a chord of length ``v dt sinc(w dt / 2)`` in the direction
    ``theta + w dt / 2``, with ``(v, w)`` the executed command; the parameters are random
    walks (their rows of ``F`` are the identity). ``F``'s parameter columns are the chain
    rule ``d posture / d (v, w)`` times ``d (v, w) / d (s_v, s_w, b_w) = [[u_v, 0, 0],
    [0, u_w, 1]]``."""
    v_mps, w_radps = executed(z, u)
    half_rad = 0.5 * dt_s * w_radps
    s, ds = sinc(half_rad), dsinc(half_rad)
    chord_m = v_mps * dt_s * s
    phi_rad = z[2] + half_rad
    c, sn = math.cos(phi_rad), math.sin(phi_rad)
    z_next = z.copy()
    z_next[0] += chord_m * c
    z_next[1] += chord_m * sn
    z_next[2] += w_radps * dt_s
    F = np.zeros((N_STATE, N_STATE))
    for i in range(N_STATE):
        F[i, i] = 1.0
    F[0, 2], F[1, 2] = -chord_m * sn, chord_m * c
    # d posture / d v and d posture / d w (unicycle.step_exact_jacobians' B)
    dchord_dw = v_mps * dt_s * ds * 0.5 * dt_s
    bv0, bv1 = dt_s * s * c, dt_s * s * sn
    bw0 = dchord_dw * c - chord_m * sn * 0.5 * dt_s
    bw1 = dchord_dw * sn + chord_m * c * 0.5 * dt_s
    F[0, S_V], F[1, S_V] = bv0 * u[0], bv1 * u[0]
    F[0, S_W], F[1, S_W], F[2, S_W] = bw0 * u[1], bw1 * u[1], dt_s * u[1]
    F[0, B_W], F[1, B_W], F[2, B_W] = bw0, bw1, dt_s
    return z_next, F


@njit
def observation(z: FloatArray, H_floor_to_px: FloatArray) -> tuple[bool, Px2, FloatArray]:
    """The image point of the state's posture, eq. (2): ``m = H (x, y, 1)``,
    ``(u, v) = (m_1, m_2) / m_3``, and its Jacobian (2, 6) in px/m, zero but for x and y:
    ``(H[a, b] - q_a H[2, b]) / m_3``. False when the point is not finite or not in front
    of the camera (``m_3`` its depth; then the point and the Jacobian are NaN and 0)."""
    M, x_m, y_m = H_floor_to_px, z[0], z[1]
    uv, H = np.empty(2), np.zeros((2, N_STATE))
    uv[0] = uv[1] = math.nan
    m3 = M[2, 0] * x_m + M[2, 1] * y_m + M[2, 2]
    if not (math.isfinite(x_m) and math.isfinite(y_m) and m3 > _MIN_DEPTH_M):
        return False, uv, H
    for a in range(2):
        uv[a] = (M[a, 0] * x_m + M[a, 1] * y_m + M[a, 2]) / m3
        for b in range(2):
            H[a, b] = (M[a, b] - uv[a] * M[2, b]) / m3
    return True, uv, H


@njit
def wrap_pi(angle_rad: float) -> float:
    """``angle_rad`` wrapped to (-pi, pi]."""
    return angle_rad - 2.0 * math.pi * math.ceil((angle_rad - math.pi) / (2.0 * math.pi))


# ----------------------------------------------------------------------------- the filter
@njit
def propagate(P: FloatArray, F: FloatArray, walk_var: FloatArray, dt_s: float) -> FloatArray:
    """The time update of the covariance, ``F P F' + diag(walk_var) dt_s``, symmetrised,
    for ``transition``'s ``F``: the identity below its first 3 rows and in its first 2
    columns (so only its columns 2.. of rows ..2 are multiplied)."""
    n = N_STATE
    FP = P.copy()  # rows 3.. of F P are those of P
    for i in range(3):
        for j in range(n):
            acc = P[i, j] if i < 2 else 0.0
            for k in range(2, n):
                acc += F[i, k] * P[k, j]
            FP[i, j] = acc
    out = FP.copy()  # columns 3.. of (F P) F' are those of F P
    for i in range(n):
        for j in range(3):
            acc = FP[i, j] if j < 2 else 0.0
            for k in range(2, n):
                acc += FP[i, k] * F[j, k]
            out[i, j] = acc
    for i in range(n):
        for j in range(i):
            out[i, j] = out[j, i] = 0.5 * (out[i, j] + out[j, i])
        out[i, i] += walk_var[i] * dt_s
    return out


@njit
def _inverse(S: FloatArray) -> FloatArray:
    """The inverse of a 1x1 or 2x2 matrix, in closed form."""
    inv = np.empty((S.shape[0], S.shape[0]))
    if S.shape[0] == 1:
        inv[0, 0] = 1.0 / S[0, 0]
        return inv
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    inv[0, 0], inv[1, 1] = S[1, 1] / det, S[0, 0] / det
    inv[0, 1], inv[1, 0] = -S[0, 1] / det, -S[1, 0] / det
    return inv


@njit
def joseph_update(z: FloatArray, P: FloatArray, r: FloatArray, H: FloatArray,
                  R_var: FloatArray, gate: float) -> tuple[FloatArray, FloatArray, float]:
    """The measurement update of ``m`` (1 or 2) independent components: innovation ``r``
    (m,), Jacobian ``H`` (m, 6), noise variances ``R_var`` (m,). Returns the state, its
    covariance and the NIS ``r' S^-1 r`` (``S = H P H' + R``); beyond ``gate`` the state
    and covariance are returned as they were (an outlier).

    ``K = P H' S^-1``, ``P+ = (I - K H) P (I - K H)' + K R K'`` (Joseph form: right for any
    gain, so rounding in ``K`` does not break it), expanded as ``P - K (P H')' - (P H') K'
    + (K S) K'``, whose upper triangle is computed and mirrored (exactly symmetric)."""
    n, m = N_STATE, r.shape[0]
    PHt = np.zeros((n, m))
    for i in range(n):
        for a in range(m):
            for k in range(n):
                PHt[i, a] += P[i, k] * H[a, k]
    S = np.zeros((m, m))
    for a in range(m):
        for b in range(m):
            for k in range(n):
                S[a, b] += H[a, k] * PHt[k, b]
        S[a, a] += R_var[a]
    Sinv = _inverse(S)
    nis = 0.0
    for a in range(m):
        for b in range(m):
            nis += r[a] * Sinv[a, b] * r[b]
    if not nis <= gate:  # beyond the gate (or NaN): the measurement is rejected
        return z, P, nis
    K, KS = np.zeros((n, m)), np.zeros((n, m))
    for i in range(n):
        for a in range(m):
            for b in range(m):
                K[i, a] += PHt[i, b] * Sinv[b, a]
        for a in range(m):
            for b in range(m):
                KS[i, a] += K[i, b] * S[b, a]
    z_new = z.copy()
    for i in range(n):
        for a in range(m):
            z_new[i] += K[i, a] * r[a]
    P_new = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            acc = P[i, j]
            for a in range(m):
                acc += (KS[i, a] - PHt[i, a]) * K[j, a] - K[i, a] * PHt[j, a]
            P_new[i, j] = P_new[j, i] = acc
    return z_new, P_new, nis


@njit
def image_innovation(z: FloatArray, y_px: Px2, H_floor_to_px: FloatArray,
                     meas_var_px2: float) -> tuple[bool, FloatArray, FloatArray, FloatArray]:
    """A measured image point's innovation ``y - h(z)`` (eq. 2), its Jacobian (2, 6) and
    noise variances, for ``joseph_update``; False when the posture's point is not in
    front of the camera (every measurement is then rejected)."""
    ok, uv, H = observation(z, H_floor_to_px)
    r, R_var = np.empty(2), np.empty(2)
    r[0], r[1] = y_px[0] - uv[0], y_px[1] - uv[1]
    R_var[0] = R_var[1] = meas_var_px2
    return ok, r, H, R_var


@njit
def heading_innovation(z: FloatArray, heading_rad: float,
                       heading_var_rad2: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A measured floor heading's innovation (``h(z) = theta``, wrapped to (-pi, pi]),
    its Jacobian (1, 6) and noise variance, for ``joseph_update``."""
    H, r, R_var = np.zeros((1, N_STATE)), np.empty(1), np.empty(1)
    H[0, 2], r[0], R_var[0] = 1.0, wrap_pi(heading_rad - z[2]), heading_var_rad2
    return r, H, R_var


@njit
def ekf_period(z: FloatArray, P: FloatArray, walk_var: FloatArray, meas_var_px2: float,
               heading_var_rad2: float, H_floor_to_px: FloatArray, u_sent: Command,
               dt_s: float, y_px: Px2, heading_rad: float, out: FloatArray) -> None:
    """One period of the filter, in place on ``z`` and ``P``: the time update over
    ``dt_s`` with ``u_sent`` (skipped when not finite: no command sent yet), the update
    with the image point ``y_px`` and then with ``heading_rad`` (each skipped when not
    finite: not measured); ``out`` (``OUT_SIZE``) receives the results (``O_*``)."""
    if math.isfinite(u_sent[0]) and math.isfinite(u_sent[1]):
        z_next, F = transition(z, u_sent, dt_s)
        _store(z, P, z_next, propagate(P, F, walk_var, dt_s))
    out[O_IMAGE], out[O_NIS_PX] = ABSENT, math.nan
    if math.isfinite(y_px[0]) and math.isfinite(y_px[1]):  # gated at the 2-dof 99.9 % bound
        ok, r, H, R_var = image_innovation(z, y_px, H_floor_to_px, meas_var_px2)
        out[O_IMAGE] = REJECTED
        if ok:
            z_new, P_new, out[O_NIS_PX] = joseph_update(z, P, r, H, R_var, CHI2_2_999)
            if out[O_NIS_PX] <= CHI2_2_999:
                out[O_IMAGE] = ACCEPTED
                _store(z, P, z_new, P_new)
    out[O_HEADING], out[O_NIS_HEADING] = ABSENT, math.nan
    if math.isfinite(heading_rad):  # gated at the 1-dof 99.9 % bound
        r, H, R_var = heading_innovation(z, heading_rad, heading_var_rad2)
        z_new, P_new, out[O_NIS_HEADING] = joseph_update(z, P, r, H, R_var, CHI2_1_999)
        out[O_HEADING] = REJECTED
        if out[O_NIS_HEADING] <= CHI2_1_999:
            out[O_HEADING] = ACCEPTED
            _store(z, P, z_new, P_new)
    ok, uv, _ = observation(z, H_floor_to_px)
    for i in range(3):
        out[O_POSTURE + i] = z[i]
        out[O_PARAMETERS + i] = z[S_V + i]
    out[O_IMAGE_PX], out[O_IMAGE_PX + 1] = uv[0], uv[1]
    out[O_IN_FRONT] = 1.0 if ok and math.isfinite(z[2]) else 0.0


@njit
def _store(z: FloatArray, P: FloatArray, z_new: FloatArray, P_new: FloatArray) -> None:
    """``z[:], P[:] = z_new, P_new`` as loops (numba compiles slice assignments slowly)."""
    for i in range(N_STATE):
        z[i] = z_new[i]
        for j in range(N_STATE):
            P[i, j] = P_new[i, j]


# ----------------------------------------------------------------------------- the command
@njit
def compensate(parameters: FloatArray, u: Command) -> Command:
    """The command that makes a robot of these scales and bias (s_v, s_w, b_w) execute
    ``u``: ``(v / s_v, (w - b_w) / s_w)``, the scales no smaller than ``MIN_SCALE``."""
    out = np.empty(2)
    out[0] = u[0] / max(parameters[0], MIN_SCALE)
    out[1] = (u[1] - parameters[2]) / max(parameters[1], MIN_SCALE)
    return out


@njit
def sent_command(parameters: FloatArray, u: Command, bounds: FloatArray,
                 u_prev: Command) -> Command:
    """``compensate``, then ``Limits.clip`` (eq. 7) from ``u_prev`` (NaN: none, no rate
    bound): ``bounds`` (4, 2) are the rows du_min, du_max, u_min, u_max, infinite where
    there is none (``bounds_of``). A non-finite entry becomes 0 first, as there."""
    c = compensate(parameters, u)
    for a in range(2):
        x = c[a] if math.isfinite(c[a]) else 0.0
        if math.isfinite(u_prev[a]):
            x = min(max(x, u_prev[a] + bounds[0, a]), u_prev[a] + bounds[1, a])
        c[a] = min(max(x, bounds[2, a]), bounds[3, a])
    return c


def loaded() -> bool:
    """Whether ``ekf_period`` and ``sent_command`` are compiled and loaded
    (``compiled.compile_now`` loads them with the control step's kernels)."""
    return bool(getattr(ekf_period, "signatures", None)) and bool(
        getattr(sent_command, "signatures", None))


def sample_arguments() -> tuple[tuple[Any, ...], tuple[Any, ...]]:
    """Arguments of ``ekf_period`` and ``sent_command`` of the types ``ekf.EKF`` and
    ``EstimatingController`` pass: calling each once compiles its one signature
    (``compiled.compile_now``)."""
    nan2 = np.full(2, np.nan)
    period = (np.array([0.0, 0.5, 0.0, 1.0, 1.0, 0.0]), np.eye(N_STATE), np.ones(N_STATE), 1.0,
              1.0, np.eye(3), nan2, 0.1, nan2.copy(), math.nan, np.zeros(OUT_SIZE))
    command = (np.array([1.0, 1.0, 0.0]), np.zeros(2), np.zeros((4, 2)), nan2.copy())
    return period, command


def bounds_of(du_min: FloatArray | None, du_max: FloatArray | None, u_min: FloatArray | None,
              u_max: FloatArray | None) -> FloatArray:
    """``sent_command``'s bounds (4, 2) from ``Limits``' (None: infinite)."""
    rows = [(du_min, -np.inf), (du_max, np.inf), (u_min, -np.inf), (u_max, np.inf)]
    return np.array([np.full(2, inf) if b is None else np.asarray(b, dtype=np.float64)
                     for b, inf in rows])
