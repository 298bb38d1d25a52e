"""One step's optimisation problem: residuals, cost (eq. 6 + penalties), constraints and
their Jacobians."""

import numpy as np
import pytest

from flatvpc.control import (
    Circle,
    ConvexPolygon,
    Ellipse,
    ImageBounds,
    InputPenalty,
    InputTransform,
    PredictionModel,
    VPCConfig,
)
from flatvpc.control.config import FlatTail
from flatvpc.control.prediction import FlatPredictor, NonlinearPredictor, blocking_matrix
from flatvpc.control.problem import StepProblem
from flatvpc.models import flatness
from flatvpc.models.global_model import rollout
from tests.control.common import TE, X0, assert_jacobian_close, circle_reference, fd_jacobian, typical_camera

NP = 8
CAM = typical_camera()
Q = np.array([[2.0, 0.5], [0.5, 1.0]])
R = np.array([[30.0, 1.0], [1.0, 0.4]])
QT = np.array([[5.0, -1.0], [-1.0, 3.0]])
D = np.array([3.0, -2.0])
U_PREV = np.array([0.2, 0.3])
V0 = 0.25


def _predictor(model, Nc, tail=FlatTail.REFERENCE_VELOCITY, tanh=False):
    """evaluate(theta, jacobian) for the model, the model's target, and a nominal theta."""
    target = circle_reference(CAM, 0, NP) - D
    if model is PredictionModel.NONLINEAR:
        bounds = (np.array([-0.5, -4.0]), np.array([0.5, 4.0])) if tanh else None
        pred = NonlinearPredictor(CAM, NP, Nc, TE, bounds)
        theta = pred.theta_of(np.tile([0.3, 0.8], (Nc, 1)) + 0.05 * np.arange(Nc)[:, None])
        return pred, (lambda t, jac: pred.evaluate(X0, t, jac)), target, theta, None
    pred = FlatPredictor(CAM, NP, Nc, TE, tail)
    z0, J = CAM.project_jacobian(X0[:2])
    dz0 = J @ (V0 * np.array([np.cos(X0[2]), np.sin(X0[2])]))
    ctx = pred.context(z0, dz0, 1.0, target)
    theta = np.random.default_rng(Nc).normal(0.0, 40.0, 2 * Nc)
    return pred, (lambda t, jac: pred.evaluate(ctx, t, jac)), target, theta, (z0, dz0)


def _areas_near(points):
    """A circle, an ellipse and a polygon next to the predicted process points, each crossed
    by some of them (so their clearances have both signs over the horizon)."""
    a, b, c = points[1], points[NP // 2], points[-1]
    return (Circle(a + np.array([8.0, -3.0]), 10.0),
            Ellipse(b + np.array([-5.0, 4.0]), [14.0, 6.0], 0.4),
            ConvexPolygon(c + np.array([[-7.0, -9.0], [11.0, -6.0], [9.0, 8.0], [-10.0, 5.0]])))


def _full_config(model, Nc, penalty, tanh=False, tail=FlatTail.REFERENCE_VELOCITY):
    _, evaluate, target, theta, _ = _predictor(model, Nc, tail, tanh)
    proc = evaluate(theta, False).uv_px + D
    lo, hi = proc.min(axis=0), proc.max(axis=0)
    bounds = ImageBounds(lo[0] + 2.0, lo[1] - 5.0, hi[0] + 5.0, hi[1] - 2.0)  # two sides active
    cfg = VPCConfig(Np=NP, Nc=Nc, Te_s=TE, model=model, Q=Q, R=R, input_penalty=penalty, Q_terminal=QT,
                    terminal_tol_px=3.0, du_min=(-0.1, -0.5), du_max=(0.1, 0.5), image_bounds=bounds,
                    forbidden=_areas_near(proc),
                    input_transform=InputTransform.TANH if tanh else InputTransform.NONE,
                    flat_tail=tail)
    problem = StepProblem(cfg, evaluate, target, D, U_PREV, StepProblem.factors(cfg))
    return cfg, problem, theta


CASES = [(PredictionModel.NONLINEAR, False), (PredictionModel.NONLINEAR, True), (PredictionModel.FLAT, False)]


@pytest.mark.parametrize(("model", "tanh"), CASES)
@pytest.mark.parametrize("Nc", [1, 3])
@pytest.mark.parametrize("penalty", list(InputPenalty))
def test_linearisation_jacobians_match_finite_differences(model, tanh, Nc, penalty):
    _, problem, theta = _full_config(model, Nc, penalty, tanh)
    lin = problem.linearise(theta)
    # all kinds of rows are there: R and terminal residuals, hard and soft constraints
    n_r = 2 * NP + 2 * (Nc if model is PredictionModel.NONLINEAR else NP) + 2
    assert lin.r.shape == (n_r,) and lin.Jr.shape == (n_r, 2 * Nc)
    n_cmd = lin.evaluation.commands.shape[0]
    n_hard = (0 if tanh else 4 * n_cmd) + 4 * n_cmd  # amplitude (not with tanh) and rate rows
    if model is PredictionModel.FLAT:
        n_hard += 2 * NP  # arc-end turn rate
    if tanh:  # a box on theta may come on top (it keeps tanh out of its flat tails)
        assert lin.g_hard.shape[0] in (n_hard, n_hard + 4 * Nc)
    else:
        assert lin.g_hard.shape == (n_hard,)
    assert lin.G_hard.shape == (lin.g_hard.shape[0], 2 * Nc)
    assert lin.g_soft.shape == (4 * NP + 3 * NP + 4,)
    assert lin.soft_violation > 0  # the areas and the bounds are crossed at this theta
    eps = 1e-6 if model is PredictionModel.NONLINEAR else 1e-3

    def vals(t):
        return problem.linearise(t, jacobian=False)

    assert_jacobian_close(lin.Jr, fd_jacobian(lambda t: vals(t).r, theta, eps), rtol=1e-6, atol=1e-7)
    assert_jacobian_close(lin.G_hard, fd_jacobian(lambda t: vals(t).g_hard, theta, eps),
                          rtol=1e-6, atol=1e-9)
    assert_jacobian_close(lin.G_soft, fd_jacobian(lambda t: vals(t).g_soft, theta, eps),
                          rtol=1e-6, atol=1e-7)
    # the values-only path agrees with the full one
    v = vals(theta)
    assert v.Jr is None and v.G_hard is None and v.G_soft is None
    assert np.allclose(v.r, lin.r, atol=1e-12) and v.cost == pytest.approx(lin.cost, rel=1e-13)
    assert np.allclose(v.g_hard, lin.g_hard, atol=1e-12)
    assert np.allclose(v.g_soft, lin.g_soft, atol=1e-12)


def _hand_nl(theta_moves, Nc):
    """Eq. (6) + penalties for NL-MPC from the global model directly."""
    U = blocking_matrix(NP, Nc) @ theta_moves.reshape(Nc, 2)
    uv = rollout(CAM, X0, U, TE).uv_px
    return uv, U


@pytest.mark.parametrize("Nc", [1, 3])
@pytest.mark.parametrize("penalty", list(InputPenalty))
def test_nonlinear_cost_is_eq6_plus_penalties_by_hand(Nc, penalty):
    _, problem, theta = _full_config(PredictionModel.NONLINEAR, Nc, penalty)
    lin = problem.linearise(theta)
    uv, U = _hand_nl(theta, Nc)
    target = circle_reference(CAM, 0, NP) - D
    e = target - uv  # error(j) of eq. (6), sign irrelevant
    tracking = sum(float(ej @ Q @ ej) for ej in e)
    if penalty is InputPenalty.U:
        inputs = sum(float(u @ R @ u) for u in U)  # every sample of the horizon
    else:
        dU = np.diff(U, axis=0, prepend=U_PREV[None])
        inputs = sum(float(du @ R @ du) for du in dU)
    terminal = float(e[-1] @ QT @ e[-1])
    assert lin.cost == pytest.approx(tracking + inputs + terminal, rel=1e-12)
    assert lin.cost == pytest.approx(float(lin.r @ lin.r), rel=1e-14)
    # and without the optional terms it is eq. (6) alone
    bare = VPCConfig(Np=NP, Nc=Nc, Te_s=TE, model=PredictionModel.NONLINEAR, Q=Q)
    lin0 = StepProblem(bare, problem.evaluate, target, D, U_PREV, StepProblem.factors(bare)).linearise(theta)
    assert lin0.cost == pytest.approx(tracking, rel=1e-12)


@pytest.mark.parametrize("Nc", [1, 3])
@pytest.mark.parametrize("penalty", list(InputPenalty))
def test_flat_cost_is_eq6_plus_penalties_by_hand(Nc, penalty):
    _, problem, theta = _full_config(PredictionModel.FLAT, Nc, penalty, tail=FlatTail.HOLD)
    lin = problem.linearise(theta)
    _, _, target, _, (z0, dz0) = _predictor(PredictionModel.FLAT, Nc, FlatTail.HOLD)
    V = blocking_matrix(NP, Nc) @ theta.reshape(Nc, 2)
    uv = flatness.brunovsky_rollout(flatness.flat_state(z0, dz0), V, TE)[:, [0, 2]]
    e = target - uv
    U = lin.evaluation.commands  # one arc per period
    assert U.shape == (NP, 2)
    tracking = sum(float(ej @ Q @ ej) for ej in e)
    dU = np.diff(U, axis=0, prepend=U_PREV[None])
    inputs = sum(float(u @ R @ u) for u in (U if penalty is InputPenalty.U else dU))
    terminal = float(e[-1] @ QT @ e[-1])
    assert lin.cost == pytest.approx(tracking + inputs + terminal, rel=1e-11)


@pytest.mark.parametrize(("model", "tanh"), CASES)
def test_constraint_values_by_hand(model, tanh):
    Nc = 2
    cfg, problem, theta = _full_config(model, Nc, InputPenalty.U, tanh)
    lin = problem.linearise(theta)
    ev = lin.evaluation
    U = ev.commands
    dU = np.diff(U, axis=0, prepend=U_PREV[None])
    hard = [] if tanh else [U - cfg.u_max, cfg.u_min - U]
    hard += [dU - cfg.du_max, cfg.du_min - dU]
    hard = [h.reshape(-1) for h in hard]
    if model is PredictionModel.FLAT:
        hard += [ev.turn_end - 4.0, -4.0 - ev.turn_end]
    proc = ev.uv_px + D
    b = cfg.image_bounds
    soft = [(proc - b.upper).reshape(-1), (b.lower - proc).reshape(-1)]
    for area in cfg.forbidden:
        soft.append(-area.clearance(proc)[0])
    err = proc[-1] - (problem.ref[-1] + D)
    soft += [err - 3.0, -3.0 - err]
    hard, soft = np.concatenate(hard), np.concatenate(soft)
    extra = _unmatched(lin.g_hard, hard)
    if tanh:  # only a box on theta itself may come on top of the rows of eq. (7)
        for i in extra:
            row = lin.G_hard[i]
            assert np.count_nonzero(row) == 1 and abs(np.abs(row).max() - 1.0) < 1e-15
            assert lin.g_hard[i] - row @ theta < 0  # +-theta_k <= limit: a box around theta = 0
    else:
        assert extra == []
    assert lin.g_hard.size == hard.size + len(extra)
    assert _unmatched(lin.g_soft, soft) == [] and lin.g_soft.size == soft.size
    assert lin.hard_violation == pytest.approx(max(0.0, hard.max(), *lin.g_hard[extra]), abs=1e-12)
    assert lin.soft_violation == pytest.approx(max(0.0, soft.max()), abs=1e-12)


def _unmatched(values, expected, tol=1e-12):
    """Indices of ``values`` left once every ``expected`` entry is matched (multiset);
    fails if some expected entry has no match."""
    left = list(range(len(values)))
    for e in expected:
        hit = next((i for i in left if abs(values[i] - e) <= tol * (1.0 + abs(e))), None)
        assert hit is not None, f"expected constraint value {e} not found"
        left.remove(hit)
    return left


def test_no_constraints_gives_empty_rows():
    cfg = VPCConfig(Np=NP, Nc=2, Te_s=TE, model=PredictionModel.NONLINEAR, u_min=None, u_max=None)
    pred = NonlinearPredictor(CAM, NP, 2, TE)
    problem = StepProblem(cfg, lambda t, j: pred.evaluate(X0, t, j), circle_reference(CAM, 0, NP),
                          np.zeros(2), np.zeros(2), StepProblem.factors(cfg))
    lin = problem.linearise(np.array([0.1, 0.2, 0.1, 0.2]))
    assert lin.g_hard.shape == (0,) and lin.G_hard.shape == (0, 4)
    assert lin.g_soft.shape == (0,) and lin.G_soft.shape == (0, 4)
    assert lin.hard_violation == 0.0 and lin.soft_violation == 0.0
