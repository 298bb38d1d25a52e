"""Solvers of one control step: the Gauss-Newton SQP over DAQP against the exact solution of
an unconstrained quadratic case and against scipy's SLSQP on sampled constrained instances."""

from __future__ import annotations

import contextlib
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pytest

from flatvpc.control import (
    CostWeights,
    FlatModel,
    FlatTail,
    ImageBounds,
    Limits,
    NonlinearModel,
    QPSolverKind,
    SolverKind,
    SolverOptions,
    SolveStatus,
    StepData,
    StepState,
    VisualPredictiveController,
)
from flatvpc.control.problem import StepProblem, terms_for
from flatvpc.control.qp import qp_solver
from flatvpc.control.solver import SolveOutcome, solve_slsqp, solve_sqp
from flatvpc.models.camera import Camera, Intrinsics
from tests.control.common import TE, X0, circle_reference, config, typical_camera

NP = 10
CAM = typical_camera()
#: The flat model's V smoothing in the sampled instances (its default; a sweep may vary it).
RV = FlatModel().RV


def _problem(cfg, camera, x, target, u_prev):
    """The controller's problem of one sample from posture ``x`` with the running command
    ``u_prev`` (for Flat-MPC its speed initialises the flat velocity), no disturbance."""
    predictor = cfg.model.build(camera, cfg.horizon, cfg.limits)
    u_prev = np.asarray(u_prev, float)
    prediction = predictor.prepare(StepState(np.asarray(x, float), camera.project(x[:2]), u_prev,
                                             target))
    costs, rows = terms_for(cfg, predictor)
    return StepProblem(prediction, costs, rows, StepData(target, np.zeros(2), u_prev))


def _sqp(problem, theta0, cfg):
    return solve_sqp(problem, theta0, cfg.solver, qp_solver(cfg.solver.qp_solver))


# --------------------------------------------------------------------------- (a) exact QP
@pytest.mark.parametrize("Nc", [1, 2, 3])
def test_unconstrained_flat_problem_is_solved_exactly(Nc):
    """Flat model, HOLD tail, no bounds: the image prediction is affine in V, so the cost is
    exactly quadratic and its minimiser solves the normal equations."""
    cfg = config(NP, Nc, FlatModel(flat_tail=FlatTail.HOLD),
                 cost=CostWeights(Q=[[2.0, 0.3], [0.3, 1.0]], Q_terminal=4.0 * np.eye(2)),
                 limits=Limits(u_min=None, u_max=None),
                 solver=SolverOptions(tol_step=1e-10, max_iter=50))
    target = circle_reference(CAM, 0, NP) + np.array([15.0, -10.0])
    problem = _problem(cfg, CAM, X0, target, (0.3, 0.0))
    n = 2 * Nc
    lin0 = problem.linearise(np.zeros(n))
    assert lin0.g_hard.size == 0 and lin0.g_soft.size == 0
    # r is affine: r(theta) = r(0) + Jr theta at any theta
    rng = np.random.default_rng(Nc)
    for _ in range(3):
        theta = rng.normal(0.0, 200.0, n)
        assert np.allclose(problem.linearise(theta, jacobian=False).r, lin0.r + lin0.Jr @ theta,
                           rtol=0, atol=1e-9 * (1 + np.abs(lin0.r).max()))
    exact = np.linalg.lstsq(lin0.Jr, -lin0.r, rcond=None)[0]
    out = _sqp(problem, np.zeros(n), cfg)
    assert out.status is SolveStatus.CONVERGED
    assert np.max(np.abs(out.theta - exact)) <= 1e-8 * np.max(np.abs(exact))
    assert out.lin.cost == pytest.approx(float(np.sum((lin0.r + lin0.Jr @ exact) ** 2)), rel=1e-12)


# --------------------------------------------------------------------------- (b) sampled instances
N_PER_CASE = 35
MODELS = ("nonlinear", "flat")
CASES = [(m, Nc) for m in MODELS for Nc in (1, 2, 3)]
REL = 1e-4
FEAS = 1e-6


def _random_camera(rng) -> Camera:
    """Like tests.strategies.cameras: any yaw and roll, 0.5-3 m high, looking at a floor
    point up to 4 heights away."""
    h = rng.uniform(0.5, 3.0)
    yaw, roll = rng.uniform(-np.pi, np.pi, 2)
    reach = rng.uniform(0.0, 4.0) * h
    cx, cy = rng.uniform(-2.0, 2.0, 2)
    f = rng.uniform(300.0, 1500.0)
    intr = Intrinsics(f, f * rng.uniform(0.8, 1.25), rng.uniform(200.0, 440.0), rng.uniform(150.0, 330.0))
    return Camera.from_look_at(intr, [cx, cy, h], [cx + reach * np.cos(yaw), cy + reach * np.sin(yaw)], roll)


def _instance(rng, model, Nc):
    """A robot seen by a random camera (near its optical axis, or anywhere in the image 40 px
    from its borders at least), rolling at a random speed and heading, and a target that is
    the image of a floor arc starting next to it (it may leave the image); actuator and image
    bounds."""
    while True:
        cam = _random_camera(rng)
        w, h = cam.intrinsics.width_px, cam.intrinsics.height_px
        if rng.uniform() < 0.5:  # near the optical axis, as tests.strategies.camera_and_state
            centre = cam.back_project([cam.intrinsics.u0_px, cam.intrinsics.v0_px])
            floor = centre + rng.uniform(-0.2, 0.2, 2) * cam.height_m
        else:  # anywhere in the image
            pixel = rng.uniform([40.0, 40.0], [w - 40.0, h - 40.0])
            if cam.horizon_line @ [*pixel, 1.0] <= 0:
                continue
            floor = cam.back_project(pixel)
        x = np.array([*floor, rng.uniform(-np.pi, np.pi)])
        v0 = rng.uniform(0.05, 0.4) * rng.choice([-1.0, 1.0])
        w0 = rng.uniform(-1.0, 1.0)
        start = x[:2] + rng.uniform(-0.03, 0.03, 2)
        heading = x[2] + (0.0 if v0 > 0 else np.pi) + rng.uniform(-0.5, 0.5)
        speed, rate = abs(v0) * rng.uniform(0.6, 1.5), rng.uniform(-1.0, 1.0)
        a = heading + rate * (1 + np.arange(NP)) * TE
        arc = start + speed / rate * np.column_stack((np.sin(a) - np.sin(heading),
                                                      np.cos(heading) - np.cos(a)))
        if cam.sees(x[:2]) and np.linalg.norm(x[:2] - cam.center_m[:2]) < 5 * cam.height_m \
                and np.all(cam.depth_m(arc) > 0.2):
            break
    target = cam.project(arc)
    bounds = ImageBounds.image(cam.intrinsics.width_px, cam.intrinsics.height_px)

    def build(scale):
        """The instance with every cost weight scaled by ``scale`` (same minimisers)."""
        spec = NonlinearModel() if model == "nonlinear" else FlatModel(RV=scale * RV)
        cfg = config(NP, Nc, spec, cost=CostWeights(Q=scale * np.eye(2)),
                     limits=Limits(image_bounds=bounds),
                     solver=SolverOptions(tol_step=1e-10, max_iter=100))
        return cfg, _problem(cfg, cam, x, target, (v0, w0))

    theta0 = np.tile([v0, w0], Nc) if model == "nonlinear" else np.zeros(2 * Nc)
    return build, theta0


@dataclass
class Record:
    model: str
    Nc: int
    index: int
    sqp: SolveOutcome
    slsqp_cost: float | None  # None when SLSQP raised
    slsqp_hard: float = 0.0  # SLSQP's largest actuator and visibility violations
    slsqp_soft: float = 0.0
    polish_cost: float | None = None  # SLSQP restarted from the SQP solution, when SQP is worse

    @property
    def compared(self) -> bool:
        """SLSQP returned a feasible point: a problem with a reference optimum to compare to
        (a target far out of the image can leave no feasible point)."""
        return self.slsqp_cost is not None and self.slsqp_hard <= FEAS and self.slsqp_soft <= FEAS

    @property
    def rel(self) -> float:
        return (self.sqp.lin.cost - self.slsqp_cost) / max(self.slsqp_cost, 1e-12)

    @property
    def feasible(self) -> bool:
        return self.sqp.lin.hard_violation <= FEAS and self.sqp.lin.soft_violation <= FEAS

    @property
    def no_worse(self) -> bool:
        return self.sqp.lin.cost <= self.slsqp_cost * (1 + REL) + 1e-9

    @property
    def local_minimum(self) -> bool:
        """SLSQP restarted from the SQP solution does not improve it: another local minimum."""
        return self.polish_cost is not None and self.sqp.lin.cost <= self.polish_cost * (1 + REL) + 1e-9

    @property
    def acceptable(self) -> bool:
        return self.feasible and (self.no_worse or self.local_minimum)


def _compare(build, theta0, model: str, Nc: int, index: int) -> Record:
    """SQP (tol_step 1e-10, 100 iterations) and SLSQP from the same initial guess. SLSQP is
    given the same problem with Q divided by the initial cost (same minimisers): on costs of
    order 1e4 px^2 and more it can stop at its initial guess (see
    test_slsqp_leaves_a_non_stationary_initial_guess)."""
    cfg, problem = build(1.0)
    sqp = _sqp(problem, theta0, cfg)
    c0 = problem.linearise(theta0, jacobian=False).cost
    _, scaled = build(1.0 / max(c0, 1.0))
    try:
        ref = solve_slsqp(scaled, theta0, maxiter=200)
    except ValueError:
        return Record(model, Nc, index, sqp, None)
    at_ref = problem.linearise(ref.theta)
    rec = Record(model, Nc, index, sqp, at_ref.cost, at_ref.hard_violation, at_ref.soft_violation)
    if not rec.no_worse:
        with contextlib.suppress(ValueError):
            polished = solve_slsqp(scaled, sqp.theta, maxiter=200)
            rec.polish_cost = problem.linearise(polished.theta).cost
    return rec


def sample(seed: int = 2024, only: tuple[str, int, int] | None = None) -> list[Record]:
    """``_compare`` on N_PER_CASE instances per (model, Nc) drawn from ``seed``; with
    ``only = (model, Nc, index)`` just that instance (the draws before it are replayed)."""
    records = []
    for case, (model, Nc) in enumerate(CASES):
        if only is not None and only[:2] != (model, Nc):
            continue
        rng = np.random.default_rng([seed, case])
        for i in range(N_PER_CASE if only is None else only[2] + 1):
            build, theta0 = _instance(rng, model, Nc)
            if only is None or i == only[2]:
                records.append(_compare(build, theta0, model, Nc, i))
    return records


@pytest.fixture(scope="module")
def sampled() -> list[Record]:
    return sample()


def _summary(records):
    return Counter((r.model, r.Nc, r.sqp.status.value, "agree" if abs(r.rel) <= REL else
                    ("sqp better" if r.rel < 0 else "sqp worse")) for r in records)


def test_sample_is_large_and_exercises_the_constraints(sampled):
    compared = [r for r in sampled if r.compared]
    assert len(sampled) == len(CASES) * N_PER_CASE
    assert len(compared) >= 200
    # the actuator bounds (or, for Flat-MPC, the arc-end turn rate) and the image bounds bind
    active_hard = sum(r.sqp.lin.g_hard.max() > -1e-6 for r in compared)
    active_soft = sum(r.sqp.lin.g_soft.max() > -1e-3 for r in compared)
    assert active_hard >= 20 and active_soft >= 5, (active_hard, active_soft)


def _bad(recs):
    return [(r.model, r.Nc, r.index, r.sqp.status.value, round(r.rel, 4), r.sqp.lin.hard_violation,
             r.sqp.lin.soft_violation) for r in recs if not r.acceptable]


def test_nonlinear_sqp_is_feasible_and_as_good_as_slsqp(sampled):
    """Hard and soft constraints within 1e-6, and the cost no more than 1e-4 above SLSQP's
    unless SLSQP restarted from the SQP solution cannot improve it (another local minimum)."""
    recs = [r for r in sampled if r.model == "nonlinear" and r.compared]
    assert len(recs) >= 100
    assert _bad(recs) == []
    # two-sided agreement: the others are minima where SLSQP ends higher (4 of 105 when written)
    agree = sum(abs(r.rel) <= REL for r in recs)
    assert agree >= 0.93 * len(recs), _summary(recs)


def test_flat_sqp_with_the_papers_horizon_is_feasible_and_as_good_as_slsqp(sampled):
    """Nc = 1, the paper's choice."""
    recs = [r for r in sampled if r.model == "flat" and r.Nc == 1 and r.compared]
    assert len(recs) >= 30
    assert _bad(recs) == []


def test_converged_flag_means_feasible_and_as_good_as_slsqp(sampled):
    recs = [r for r in sampled if r.sqp.status is SolveStatus.CONVERGED and r.compared]
    assert len(recs) >= 60
    assert _bad(recs) == []


def test_sqp_and_slsqp_agree_two_sided_on_most_instances(sampled):
    recs = [r for r in sampled if r.compared]
    agree = sum(abs(r.rel) <= REL for r in recs)
    assert agree >= 0.9 * len(recs), _summary(recs)


def test_flat_sqp_with_longer_horizons_is_feasible_and_as_good_as_slsqp(sampled):
    """Nc = 2, 3 with the flat model's V smoothing (``FlatModel.RV``): plain Gauss-Newton
    reaches SLSQP's optimum (without the smoothing the cost is nearly flat along alternating
    accelerations, pinned only by curved actuator rows; see docs/solver.md)."""
    recs = [r for r in sampled if r.model == "flat" and r.Nc > 1 and r.compared]
    assert len(recs) >= 60
    assert _bad(recs) == []


@pytest.mark.parametrize("seed, model, Nc, index, sqp_feasible", [
    (1, "flat", 1, 20, False), (4, "flat", 1, 7, False), (7, "flat", 2, 3, False),
    (3, "flat", 1, 29, True), (4, "flat", 2, 5, True)])
def test_where_slsqp_ends_infeasible_sqp_is_feasible_or_violates_the_actuators_less(
        seed, model, Nc, index, sqp_feasible):
    """Instances of other samples (see the sweep at the end of this file) where SLSQP ends
    infeasible. Over 12 samples there are 14: SQP is feasible on 6 (two here); on 8 both are
    infeasible (a target far out of the image) and, since the actuator rows are hard for SQP,
    its actuator violation is the smaller, zero on all 8 (three here)."""
    (r,) = sample(seed, only=(model, Nc, index))
    assert r.slsqp_cost is not None and not r.compared
    assert r.feasible is sqp_feasible
    assert r.sqp.lin.hard_violation <= r.slsqp_hard + FEAS


def test_slsqp_survives_trial_points_without_a_prediction(sampled):
    raised = [(r.model, r.Nc, r.index) for r in sampled if r.slsqp_cost is None]
    assert raised == []


# --------------------------------------------------------------------------- SLSQP on raw costs
def _far_target_problem():
    """Typical camera, robot at rest at X0, NL-MPC Nc = 1, target 20 px off the circle: the
    cost at theta = 0 is ~3.8e4 px^2 and its gradient ~1e5."""
    cfg = config(NP, 1, NonlinearModel())
    return cfg, _problem(cfg, CAM, X0, circle_reference(CAM, 0, NP) + np.array([20.0, 0.0]), (0.0, 0.0))


def test_sqp_leaves_the_initial_guess_on_a_far_target():
    cfg, problem = _far_target_problem()
    out = _sqp(problem, np.zeros(2), cfg)
    assert out.status is SolveStatus.CONVERGED
    assert out.lin.cost < 0.2 * problem.linearise(np.zeros(2)).cost
    assert np.linalg.norm(out.theta) > 0.3


def test_slsqp_leaves_a_non_stationary_initial_guess():
    cfg, problem = _far_target_problem()
    out = solve_slsqp(problem, np.zeros(2))
    best = _sqp(problem, np.zeros(2), cfg).lin.cost
    assert out.lin.cost <= best * (1 + REL)


def test_slsqp_controller_moves_from_rest_towards_a_far_target():
    ctrl = VisualPredictiveController(config(model=NonlinearModel(),
                                             solver=SolverOptions(method=SolverKind.SLSQP)), CAM, X0)
    res = ctrl.step(CAM.project(X0[:2]), circle_reference(CAM, 0, NP) + np.array([20.0, 0.0]))
    assert np.linalg.norm(res.u) > 0.1


if __name__ == "__main__":  # the same comparison on other samples: python -m tests.control.test_solver 1 2
    import sys

    for seed in map(int, sys.argv[1:] or ["2024"]):
        recs = sample(seed)
        compared = [r for r in recs if r.compared]
        apart = [r for r in recs if not r.compared]
        found = [r.index for r in apart if r.feasible]  # SQP found a feasible point where SLSQP did not
        worse = [(r.model, r.Nc, r.index, r.sqp.status.value, r.sqp.lin.hard_violation, r.slsqp_hard)
                 for r in apart if not r.feasible and r.sqp.lin.hard_violation > r.slsqp_hard + FEAS]
        print(f"seed {seed}: {len(compared)} compared, shortfalls {_bad(compared)}; "
              f"{len(apart)} without a feasible reference: SQP feasible on {len(found)}, "
              f"violates the actuators more on {worse}", flush=True)


# --------------------------------------------------------------------------- every QP adapter
@pytest.mark.parametrize("model", MODELS)
def test_the_closed_loop_is_the_same_over_every_qp_solver(model):
    """The SQP over each QP adapter (DAQP, ProxQP) on exp1 (2 s): the same commands to 1e-9
    (each QP is solved to its optimum, so the iterates agree)."""
    from dataclasses import replace

    from flatvpc.sim.runner import simulate
    from flatvpc.sim.scenario import load_shipped

    sc = load_shipped("exp1").with_model(model)
    sc = replace(sc, spec=sc.spec.model_copy(update={"duration_s": 2.0}))
    runs = [simulate(replace(sc, config=replace(sc.config, solver=replace(
        sc.config.solver, qp_solver=kind)))) for kind in QPSolverKind]
    commands = [np.array([r.u for r in log.results]) for log in runs]
    for log, u in zip(runs[1:], commands[1:], strict=True):
        assert np.abs(u - commands[0]).max() <= 1e-9
        assert all(r.solver_status is SolveStatus.CONVERGED for r in log.results)
