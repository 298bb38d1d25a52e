"""Extending the control layer through its public interfaces only (see docs/extending.md).

* a new prediction model: a unicycle whose wheel speeds follow the commands through a
  first-order lag ``tau_s`` (``LaggedUnicycleModel``, registered as ``"lagged_unicycle"``),
  predicted with the exact global model over substeps and an analytic Jacobian;
* a new constraint: the heading change over the horizon, ``|Te sum_j n_j w_j| <= max``
  (``HeadingChange``), given to the controller through ``extra_constraints``;
* their checks: Jacobians against finite differences, the internal model against an
  independent integration of the lag ODE, the constraint against a direct computation,
  and the closed loop on a lagged plant, where the lag-aware model beats NL-MPC.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flatvpc.control import (
    Constraint,
    Cost,
    Evaluation,
    Horizon,
    Limits,
    ModelSpec,
    NonlinearModel,
    Prediction,
    Rows,
    StepData,
    StepResult,
    StepState,
    VisualPredictiveController,
    VPCConfig,
    build_model,
    model_names,
    register_model,
    unregister_model,
)
from flatvpc.control.predictors import MovesPrediction, blocking_matrix
from flatvpc.models import unicycle
from flatvpc.models.camera import Camera
from flatvpc.models.global_model import rollout
from flatvpc.types import Command, FloatArray, Posture, Px2, Theta
from tests.control.common import (
    TE,
    X0,
    LoopLog,
    assert_jacobian_close,
    circle_reference,
    fd_jacobian,
    typical_camera,
)

CAM = typical_camera()
TAU = 0.3
NP = 10


# =========================================================================== the model
@dataclass(frozen=True)
class LaggedUnicycleModel:
    """A unicycle whose speeds ``(v, w)`` follow the commanded ``(v_c, w_c)`` (held per
    period) through a first-order lag: ``v' = (v_c - v) / tau_s``, same for w. The
    prediction runs ``substeps`` exact arcs per period (see ``LaggedUnicyclePredictor``)."""

    name: ClassVar[str] = "lagged_unicycle"
    tau_s: float
    substeps: int = 10

    def __post_init__(self) -> None:
        if not (isinstance(self.tau_s, int | float) and self.tau_s > 0.0):
            raise ValueError(f"tau_s must be a positive number, got {self.tau_s!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps!r}")

    def build(self, camera: Camera, horizon: Horizon, limits: Limits) -> LaggedUnicyclePredictor:
        return LaggedUnicyclePredictor(camera, horizon, self.tau_s, self.substeps)


def _lag_factors(h: float, tau: float) -> tuple[float, float]:
    """Over a substep h from speed s under command c: the end speed is ``c + a (s - c)``
    and the mean speed ``c + g (s - c)`` (the exact integral of the exponential, over h)."""
    a = math.exp(-h / tau)
    return a, -math.expm1(-h / tau) * tau / h


class LaggedUnicyclePredictor:
    """State ``(x, y, theta, v, w)``. Over substep n of ``h = Te / M`` the speeds are exact
    exponentials; the posture moves along the exact arc of their mean over the substep.
    The mean speeds of the ``Np M`` substeps are affine in the free moves and the initial
    speeds, ``U_fine = phi s0' + K moves``, so the prediction is the global model's rollout
    of ``U_fine`` sampled every M substeps and its Jacobian ``d uv / d U_fine @ K``."""

    def __init__(self, camera: Camera, horizon: Horizon, tau_s: float, substeps: int) -> None:
        self.camera, self.horizon, self.tau_s, self.M = camera, horizon, tau_s, substeps
        Np, Nc = horizon.Np, horizon.Nc
        self.h = horizon.Te_s / substeps
        self.blocking = blocking_matrix(Np, Nc)
        self.weights = self.blocking.sum(axis=0)
        a, g = _lag_factors(self.h, tau_s)
        N = Np * substeps
        phi, gain = np.zeros(N), np.zeros((N, Np))  # mean_n = phi_n s0 + gain_n @ C_periods
        s0, sC = 1.0, np.zeros(Np)  # the speed at the start of substep n, the same way
        for n in range(N):
            p = n // substeps
            phi[n], gain[n] = g * s0, g * sC
            gain[n, p] += 1.0 - g
            s0, sC = a * s0, a * sC
            sC[p] += 1.0 - a
        self.phi, self.K = phi, gain @ self.blocking  # (N,), (N, Nc)
        self.samples = np.arange(substeps - 1, N, substeps)  # the ends of the periods

    # ----------------------------------------------------------- the internal model
    def initial_state(self, posture: Posture, u_prev: Command) -> FloatArray:
        return np.concatenate((posture, u_prev)).astype(float)

    def advance(self, x: FloatArray, u: Command, dt_s: float) -> FloatArray:
        n = max(1, math.ceil(dt_s / self.h - 1e-9))
        h = dt_s / n
        a, g = _lag_factors(h, self.tau_s)
        pose, s = x[:3], x[3:]
        for _ in range(n):
            pose = unicycle.step_exact(pose, u + g * (s - u), h, check=False)
            s = u + a * (s - u)
        return np.concatenate((pose, s))

    def posture(self, x: FloatArray) -> Posture:
        return x[:3].copy()

    def output(self, x: FloatArray) -> Px2:
        return self.camera.project(x[:2])

    def reset(self) -> None:
        """Nothing is remembered between samples."""

    def commit(self, prediction: Prediction) -> None:
        """Nothing is remembered between samples."""

    # ----------------------------------------------------------- the problem's terms
    def costs(self) -> list[Cost]:
        return []

    def constraints(self, limits: Limits) -> list[Constraint]:
        return []

    @property
    def bounds_amplitude(self) -> bool:
        return False  # the free moves are the commands: the amplitude rows apply

    # ----------------------------------------------------------- one sample
    def theta_of(self, moves: Command) -> Theta:
        """The decision vector holds the commanded moves themselves."""
        return np.array(moves, dtype=float).reshape(-1)

    def prepare(self, state: StepState) -> MovesPrediction:
        return MovesPrediction(self, state.x, state.u_prev)

    def evaluate(self, x0: FloatArray, theta: Theta, jacobian: bool) -> Evaluation:
        Np, Nc = self.horizon.Np, self.horizon.Nc
        moves = theta.reshape(Nc, 2)
        U_fine = self.phi[:, None] * x0[3:] + self.K @ moves
        pred = rollout(self.camera, x0[:3], U_fine, self.h, jacobian=jacobian)
        uv = pred.uv_px[self.samples]
        if not jacobian or pred.duv_dU is None:
            return Evaluation(theta, uv, None, moves, None, self.weights)
        # each channel (v, w) of U_fine depends on the same channel of the moves, through K
        duv = np.einsum("janc,nm->jamc", pred.duv_dU[self.samples], self.K)
        dcmd = np.eye(2 * Nc).reshape(Nc, 2, 2 * Nc)
        return Evaluation(theta, uv, duv.reshape(Np, 2, 2 * Nc), moves, dcmd, self.weights)


# =========================================================================== the constraint
@dataclass(frozen=True, slots=True)
class HeadingChange:
    """The commanded heading change over the horizon within ``max_rad``:
    ``|Te sum_j n_j w_j| <= max_rad`` (``n_j`` = ``Evaluation.weights``); hard."""

    soft: ClassVar[bool] = False
    max_rad: float
    Te_s: float

    def rows(self, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
        turn = self.Te_s * float(ev.weights @ ev.commands[:, 1])
        values = np.array([turn - self.max_rad, -self.max_rad - turn])
        if not jacobian or ev.dcommands is None:
            return Rows(values, None)
        d = self.Te_s * (ev.weights @ ev.dcommands[:, 1, :])
        return Rows(values, np.stack((d, -d)))


# =========================================================================== references
def lag_ode(tau: float, u: Command):
    """The lagged unicycle's right-hand side under the held command u."""
    def f(t: float, s: FloatArray) -> list[float]:
        return [s[3] * math.cos(s[2]), s[3] * math.sin(s[2]), s[4],
                (u[0] - s[3]) / tau, (u[1] - s[4]) / tau]
    return f


def plant_step(x: FloatArray, u: Command, dt: float, tau: float = TAU) -> FloatArray:
    """The lagged unicycle integrated independently (DOP853, rtol 1e-10)."""
    sol = solve_ivp(lag_ode(tau, np.asarray(u, float)), (0.0, dt), x, method="DOP853",
                    rtol=1e-10, atol=1e-12)
    return sol.y[:, -1]


def _predictor(Nc: int, tau: float = TAU, substeps: int = 10) -> LaggedUnicyclePredictor:
    return LaggedUnicycleModel(tau, substeps).build(CAM, Horizon(NP, Nc, TE), Limits())


def _random(rng: np.random.Generator, Nc: int) -> tuple[FloatArray, Theta]:
    x0 = np.array([*X0, rng.uniform(-0.3, 0.3), rng.uniform(-2.0, 2.0)])
    theta = np.column_stack((rng.uniform(-0.4, 0.4, Nc), rng.uniform(-3, 3, Nc))).reshape(-1)
    return x0, theta


# =========================================================================== the model's tests
@pytest.fixture(autouse=True, scope="module")
def registered() -> Iterator[None]:
    """The model is known by its name while this module runs, and forgotten after (the
    registry is the package's: other modules must not see a test's model)."""
    register_model(LaggedUnicycleModel)
    yield
    unregister_model(LaggedUnicycleModel.name)


def test_the_model_is_registered_and_named():
    assert "lagged_unicycle" in model_names()
    assert build_model("lagged_unicycle", {"tau_s": 0.2}) == LaggedUnicycleModel(0.2)
    with pytest.raises(ValueError, match="tau_s"):
        LaggedUnicycleModel(0.0)


@pytest.mark.parametrize("Nc", [1, 3])
@pytest.mark.parametrize("seed", [0, 1])
def test_lagged_jacobians_match_finite_differences(Nc, seed):
    pred = _predictor(Nc)
    x0, theta = _random(np.random.default_rng(seed), Nc)
    ev = pred.evaluate(x0, theta, True)
    assert ev.duv.shape == (NP, 2, 2 * Nc) and ev.dcommands.shape == (Nc, 2, 2 * Nc)
    assert_jacobian_close(ev.duv, fd_jacobian(lambda t: pred.evaluate(x0, t, False).uv_px, theta),
                          rtol=1e-7, atol=1e-6)
    assert_jacobian_close(ev.dcommands,
                          fd_jacobian(lambda t: pred.evaluate(x0, t, False).commands, theta),
                          rtol=1e-9, atol=1e-9)


def test_prediction_is_the_internal_model_run_over_the_horizon():
    """The prediction and ``advance`` are the same discretisation (the IMC loop relies on
    it): chaining ``advance`` over the blocked moves gives the predicted points."""
    Nc = 3
    pred = _predictor(Nc)
    x0, theta = _random(np.random.default_rng(3), Nc)
    moves = theta.reshape(Nc, 2)
    x, points = x0, []
    for j in range(NP):
        x = pred.advance(x, moves[min(j, Nc - 1)], TE)
        points.append(pred.output(x))
    np.testing.assert_allclose(pred.evaluate(x0, theta, False).uv_px, points, rtol=0, atol=1e-9)


@pytest.mark.parametrize("dt", [TE, 0.037])
def test_advance_matches_an_independent_integration_of_the_lag(dt):
    """Speeds exact; the posture's error is second order in the substep (x4 less for 2M)."""
    x0 = np.array([0.25, 0.35, 1.0, 0.1, -1.5])
    u = np.array([0.4, 2.5])
    exact = plant_step(x0, u, dt)
    err = {}
    for M in (10, 20):
        x = _predictor(1, substeps=M).advance(x0, u, dt)
        np.testing.assert_allclose(x[3:], exact[3:], rtol=0, atol=1e-10)
        err[M] = np.abs(x[:3] - exact[:3]).max()
    assert err[10] < 5e-6  # measured 1.6e-6 m (Te) and 5.8e-7 m (0.037 s)
    assert 3.5 < err[10] / err[20] < 4.5  # measured 4.0


# =========================================================================== the constraint's tests
def _evaluation(Nc: int, seed: int) -> Evaluation:
    x0, theta = _random(np.random.default_rng(seed), Nc)
    return _predictor(Nc).evaluate(x0, theta, True)


@pytest.mark.parametrize("Nc", [1, 3])
def test_heading_change_rows_and_jacobian(Nc):
    con = HeadingChange(0.8, TE)
    data = StepData(np.zeros((NP, 2)), np.zeros(2), np.zeros(2))
    ev = _evaluation(Nc, 4)
    rows = con.rows(ev, data, True)
    # directly: the blocked turn rates over the Np periods, summed
    w = [ev.commands[min(j, Nc - 1), 1] for j in range(NP)]
    turn = TE * sum(w)
    np.testing.assert_allclose(rows.values, [turn - 0.8, -0.8 - turn], rtol=0, atol=1e-12)
    assert con.rows(ev, data, False).jacobian is None
    pred = _predictor(Nc)
    x0, _ = _random(np.random.default_rng(4), Nc)
    fd = fd_jacobian(lambda t: con.rows(pred.evaluate(x0, t, False), data, False).values, ev.theta)
    assert_jacobian_close(rows.jacobian, fd, rtol=1e-9, atol=1e-12)
    assert not HeadingChange.soft


# =========================================================================== the closed loop
MAX_TURN = 0.9  # rad over the 1 s horizon: |w_c| <= 0.9 rad/s with Nc = 1 (needs ~0.6)
STEPS = 120
LIMITS = Limits(u_min=np.array([-0.5, -4.0]), u_max=np.array([0.5, 4.0]))


def _lagged_loop(model: ModelSpec) -> LoopLog:
    """The plant: the lagged unicycle (tau = TAU) from X0 at rest, integrated by
    ``plant_step``, seen by the typical camera; the reference: the floor circle."""
    cfg = VPCConfig(horizon=Horizon(Np=NP, Nc=1, Te_s=TE), model=model, limits=LIMITS)
    ctrl = VisualPredictiveController(cfg, CAM, X0, (0.0, 0.0),
                                      extra_constraints=[HeadingChange(MAX_TURN, TE)])
    x = np.array([*X0, 0.0, 0.0])
    xs, ys, refs, results = [x], [], [], []
    for k in range(STEPS):
        y = CAM.project(x[:2])
        res: StepResult = ctrl.step(y, circle_reference(CAM, k, NP))
        ys.append(y)
        refs.append(circle_reference(CAM, k - 1, 1)[0])
        results.append(res)
        x = plant_step(x, res.u, TE)
        xs.append(x)
    return LoopLog(np.array(xs)[:, :3], np.array(ys), np.array(refs), results)


@pytest.fixture(scope="module")
def loops() -> dict[str, LoopLog]:
    return {"lagged": _lagged_loop(LaggedUnicycleModel(tau_s=TAU)),
            "plain": _lagged_loop(NonlinearModel())}


def _tail_error_px(log: LoopLog) -> float:
    """The largest image error over the last half (after the transient)."""
    e = (log.y - log.ref_now)[STEPS // 2:]
    return float(np.linalg.norm(e, axis=1).max())


def _tail_criterion_px(log: LoopLog) -> float:
    """The paper's criterion sqrt(sum |y_p(k) - image_d(k)|^2) over the last half."""
    e = (log.y - log.ref_now)[STEPS // 2:]
    return float(np.sqrt(np.sum(e * e)))


def test_lag_aware_model_tracks_the_lagged_plant_within_its_heading_bound(loops):
    log = loops["lagged"]
    assert all(not r.flagged for r in log.results)
    assert _tail_error_px(log) < 0.5  # measured 0.17 px over the last half
    con = HeadingChange(MAX_TURN, TE)
    data = StepData(np.zeros((NP, 2)), np.zeros(2), np.zeros(2))
    turns = []
    for r in log.results:  # Nc = 1: the applied command is the whole horizon's
        ev = Evaluation(r.u, np.zeros((NP, 2)), None, r.u[None], None, np.array([float(NP)]))
        g = con.rows(ev, data, False).values
        assert g.max() <= 1e-6 and r.max_violation <= 1e-6
        turns.append(abs(TE * NP * r.u[1]))
    assert max(turns) > MAX_TURN - 1e-6  # the bound was reached: it is in force


def test_lag_aware_model_beats_nl_mpc_on_the_lagged_plant(loops):
    """NL-MPC, blind to the lag, oscillates about the circle (5-8 px); the lag-aware model
    settles. The transient, the same for both (the heading bound active), dominates the
    whole run's criterion."""
    lagged, plain = loops["lagged"], loops["plain"]
    assert _tail_criterion_px(plain) > 20.0 * _tail_criterion_px(lagged)  # 51.4 / 0.44 = 116
    assert _tail_error_px(plain) > 3.0  # measured 8.0 px
    assert plain.criterion_px > 1.03 * lagged.criterion_px  # 149.4 / 135.9 = 1.10
