"""The compiled control step (``control/compiled``) against the pure-Python reference
step: the same solution, status and iterations on sampled problems that use every cost
and constraint it covers; its fallback to the reference, and the one-line notices."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatvpc.control import (
    CostWeights,
    FlatModel,
    Globalization,
    HessianApprox,
    ImageBounds,
    InputPenalty,
    InputTransform,
    Limits,
    NonlinearModel,
    QPSolverKind,
    SolverOptions,
    StepData,
    StepState,
    VisualPredictiveController,
)
from flatvpc.control.compiled import CompiledStep
from flatvpc.control.compiled.jit import UNAVAILABLE
from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse
from flatvpc.control.problem import StepProblem, terms_for
from flatvpc.control.qp import qp_solver
from flatvpc.control.solver import SolveOutcome, SolveStatus, solve_sqp
from flatvpc.control.vpc import FailurePolicy, SolveFailedError, StepResult
from flatvpc.models import unicycle
from tests.control.common import config
from tests.control.test_solver import _random_camera

pytestmark = pytest.mark.skipif(UNAVAILABLE is not None, reason=f"numba: {UNAVAILABLE}")

TE = 0.1
#: theta agrees to this, relative to 1 + max|theta| (the issue's 1e-8)
TOL = 1e-8


def _spd(rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(size=(2, 2))
    return A @ A.T + 0.5 * np.eye(2)


def _scene(rng: np.random.Generator):
    """A camera, a robot posture in its view, a running command and a target arc."""
    while True:
        cam = _random_camera(rng)
        centre = cam.back_project([cam.intrinsics.u0_px, cam.intrinsics.v0_px])
        xy = centre + rng.uniform(-0.2, 0.2, 2) * cam.height_m
        x = np.array([*xy, rng.uniform(-np.pi, np.pi)])
        u_prev = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-1.0, 1.0)])
        if rng.uniform() < 0.15:
            u_prev[0] = 0.0  # from rest (Flat-MPC's creeping start)
        heading = x[2] + rng.uniform(-0.6, 0.6)
        steps = (1 + np.arange(20)) * TE * rng.uniform(0.05, 0.35)
        arc = x[:2] + np.column_stack((np.cos(heading) * steps, np.sin(heading) * steps))
        arc += rng.normal(0.0, 0.01, arc.shape)
        if cam.sees(x[:2]) and np.all(cam.depth_m(arc) > 0.2):
            return cam, x, u_prev, cam.project(arc)


def _limits(rng: np.random.Generator, cam, target: np.ndarray) -> Limits:
    """Random actuator, rate, image, forbidden-area and terminal constraints."""
    kw: dict = {}
    if rng.uniform() < 0.5:
        kw.update(du_min=np.array([-0.1, -1.5]), du_max=np.array([0.1, 1.5]))
    if rng.uniform() < 0.6:
        kw["image_bounds"] = ImageBounds.image(cam.intrinsics.width_px, cam.intrinsics.height_px)
    areas = []
    mid = target[len(target) // 2] + rng.normal(0.0, 15.0, 2)
    for kind in rng.choice(3, size=rng.integers(0, 3), replace=False):
        centre = mid + rng.normal(0.0, 30.0, 2)
        if kind == 0:
            areas.append(Circle(centre, rng.uniform(5.0, 25.0)))
        elif kind == 1:
            areas.append(Ellipse(centre, rng.uniform(5.0, 30.0, 2), rng.uniform(-np.pi, np.pi)))
        else:
            a = np.sort(rng.uniform(0.0, 2 * np.pi, 5))
            areas.append(ConvexPolygon(centre + 20.0 * np.column_stack((np.cos(a), np.sin(a)))))
    kw["forbidden"] = tuple(areas)
    if rng.uniform() < 0.2:
        kw["terminal_tol_px"] = float(rng.uniform(2.0, 20.0))
    return Limits(**kw)


def _config(rng: np.random.Generator, cam, target: np.ndarray, well_posed: bool = False):
    """A random configuration: model, horizons, weights, limits and solver options
    (``well_posed``: Nc < Np, where the moves cannot zigzag freely)."""
    Np = int(rng.choice([5, 10, 15]))
    Nc = int(rng.choice([1, 2, 3] if well_posed else [1, 2, 3, Np]))
    kind = rng.choice(["flat", "nonlinear", "tanh"])
    model = (FlatModel(RV=float(10 ** rng.uniform(-4, -2))) if kind == "flat"
             else NonlinearModel(InputTransform.TANH if kind == "tanh" else InputTransform.NONE))
    R = None if rng.uniform() < 0.4 else np.diag(rng.uniform(0.01, 10.0, 2))
    cost = CostWeights(Q=np.eye(2) if rng.uniform() < 0.5 else _spd(rng), R=R,
                       penalty_on=InputPenalty.U if rng.uniform() < 0.5 else InputPenalty.DELTA_U,
                       Q_terminal=_spd(rng) if rng.uniform() < 0.3 else None)
    solver = SolverOptions(globalization=Globalization(rng.choice([g.value for g in Globalization])),
                           hessian_approx=HessianApprox(rng.choice([h.value for h in HessianApprox])),
                           second_order_correction=bool(rng.uniform() < 0.8),
                           bfgs_after=int(rng.integers(1, 9)), max_iter=int(rng.integers(5, 40)))
    return config(Np, Nc, model, cost=cost, limits=_limits(rng, cam, target[:Np]), solver=solver)


def _compare(rng: np.random.Generator, well_posed: bool = False) -> tuple[str, str] | None:
    """One sampled problem solved both ways; None when they agree, else what differs."""
    cam, x, u_prev, target = _scene(rng)
    cfg = _config(rng, cam, target, well_posed)
    Np, Nc = cfg.horizon.Np, cfg.horizon.Nc
    predictor = cfg.model.build(cam, cfg.horizon, cfg.limits)
    target = target[:Np]
    prediction = predictor.prepare(StepState(x, cam.project(x[:2]), u_prev, target))
    if prediction is None:
        return None
    dist = rng.normal(0.0, 3.0, (Np, 2))
    data = StepData(target - dist, dist, u_prev)
    costs, rows = terms_for(cfg, predictor)
    theta0 = prediction.initial_guess(None if rng.uniform() < 0.5
                                      else rng.normal(0.0, 0.3, 2 * Nc))
    problem = StepProblem(prediction, costs, rows, data)
    try:
        ref = solve_sqp(problem, theta0, cfg.solver, qp_solver(cfg.solver.qp_solver))
    except ValueError:
        ref = None
    fast = CompiledStep.build(cfg, predictor, costs, rows)
    assert fast is not None
    got = fast.solve(prediction, data, theta0)
    if ref is None or got is None:
        return None if ref is got else (repr(cfg), f"start: {ref} vs {got}")
    if _same(ref, got):
        return None
    # both converged, to points within the solver's own stopping tolerance of each other
    # (a slowly converging run stops anywhere within tol_step of the optimum)
    scale = 1.0 + np.abs(ref.theta).max()
    if (ref.status is got.status is SolveStatus.CONVERGED
            and np.abs(got.theta - ref.theta).max() <= 10.0 * cfg.solver.tol_step * scale):
        CONVERGED_WITHIN_TOL.append(repr(cfg))
        return None
    # a run that does not converge (the iteration limit, a stall) can amplify rounding
    # over tens of iterations: there the compiled step must not converge either (the
    # controller treats both the same way: its failure policy); its iterate is recorded
    if ref.status is not SolveStatus.CONVERGED and got.status in _NOT_CONVERGED:
        UNCONVERGED_APART.append(repr(cfg))
        return None
    # one converged and the other stalled or hit the limit: on a hard problem (Nc = Np,
    # theta in the hundreds) rounding decides where a line search gives up, and which CPU
    # rounds which way is not ours to ask (measured: 1 of 600 on AMD EPYC, 0 on others). The
    # one that says CONVERGED must then be right by the reference's own stopping rule
    if _split_decision(ref, got) and _certified(problem, cfg, ref if
                                                 ref.status is SolveStatus.CONVERGED else got):
        SPLIT_DECISIONS.append(repr(cfg))
        return None
    return (repr(cfg), f"{ref.status} {ref.iterations} {ref.theta} vs "
            f"{got.status} {got.iterations} {got.theta}")


#: non-converged sampled problems whose iterate differs by more than TOL
UNCONVERGED_APART: list[str] = []
#: problems that one step solved (its point certified) and the other did not
SPLIT_DECISIONS: list[str] = []
#: converged problems whose solutions differ by more than TOL, within 10 tol_step
CONVERGED_WITHIN_TOL: list[str] = []
_NOT_CONVERGED = (SolveStatus.MAX_ITER, SolveStatus.STALLED)


def _split_decision(ref: SolveOutcome, got: SolveOutcome) -> bool:
    """One converged, the other stalled or reached its iteration limit."""
    return {ref.status, got.status} in ({SolveStatus.CONVERGED, s} for s in _NOT_CONVERGED)


def _certified(problem: StepProblem, cfg, outcome: SolveOutcome) -> bool:
    """The reference's stopping rule applied at ``outcome.theta``, independently of the run
    that reached it: one Gauss-Newton SQP step from there is within 10 tol_step (the slack
    of a Hessian other than the run's own, as for two converged runs above)."""
    opts = replace(cfg.solver, max_iter=1, hessian_approx=HessianApprox.GAUSS_NEWTON,
                   tol_step=10.0 * cfg.solver.tol_step)
    check = solve_sqp(problem, outcome.theta, opts, qp_solver(cfg.solver.qp_solver))
    return check.status is SolveStatus.CONVERGED


def _same(ref: SolveOutcome, got: SolveOutcome) -> bool:
    """The same status, iterations (within one), theta (to TOL), cost and first command."""
    scale = 1.0 + np.abs(ref.theta).max()
    # the last step of a converged run is at the tolerance: rounding may stop one
    # iteration earlier or later, at the same point
    return (got.status is ref.status and abs(got.iterations - ref.iterations) <= 1
            and np.abs(got.theta - ref.theta).max() <= TOL * scale
            and abs(got.lin.cost - ref.lin.cost) <= TOL * max(1.0, ref.lin.cost)
            and np.abs(got.lin.evaluation.commands[0]
                       - ref.lin.evaluation.commands[0]).max() <= TOL)


def test_compiled_step_equals_the_reference_on_600_sampled_problems() -> None:
    """Every cost and constraint the compiled step covers, both models, every globalisation
    and Hessian option, warm and cold starts: theta to 1e-8 with the same status (and
    iterations within one) on every problem whose reference converges; where it does not
    (the iteration limit or a stall: rounding grows over tens of iterations), not
    converged either (measured: theta apart on 13 of 600, all at Nc = Np). Where one
    converged and the other did not, the converged point must pass the reference's own
    stopping rule, and such split decisions stay rare (measured: 1 of 600 on AMD EPYC)."""
    rng = np.random.default_rng(20261219)
    UNCONVERGED_APART.clear()
    CONVERGED_WITHIN_TOL.clear()
    SPLIT_DECISIONS.clear()
    mismatches = [m for m in (_compare(rng) for _ in range(600)) if m is not None]
    assert mismatches == [], f"{len(mismatches)} of 600 differ, first: {mismatches[0]}"
    # converged pairs apart by more than 1e-8 but within the solver's tolerance: a slowly
    # converging run stops anywhere within tol_step (measured: 0 of 600 on Intel, 1 on AMD EPYC)
    assert len(CONVERGED_WITHIN_TOL) <= 6, CONVERGED_WITHIN_TOL
    assert len(UNCONVERGED_APART) <= 30, "the sample must stay a test of agreement"
    assert len(SPLIT_DECISIONS) <= 6, SPLIT_DECISIONS  # 1 %: a test of agreement still


@given(st.integers(0, 2**32 - 1))
def test_compiled_step_equals_the_reference_on_any_seed(seed: int) -> None:
    """The same on any draw with Nc < Np (at Nc = Np, NL-MPC without a rate penalty has
    bang-bang moves that converge within a few iterations of the limit, where rounding
    can decide between CONVERGED and MAX_ITER); a slowly converging pair may stop at points
    within the solver's tolerance (10 tol_step) of each other."""
    assert _compare(np.random.default_rng(seed), well_posed=True) is None


def _exp1_controller(**solver: object) -> VisualPredictiveController:
    from flatvpc.sim.scenario import load_shipped

    sc = load_shipped("exp1")
    cfg = sc.config
    from dataclasses import replace

    cfg = replace(cfg, solver=replace(cfg.solver, **solver))
    return VisualPredictiveController(cfg, sc.model_camera, sc.model_x0_m_rad)


def test_a_controller_uses_the_compiled_step_where_it_covers_the_problem() -> None:
    assert _exp1_controller().compiled is not None
    assert _exp1_controller(compiled=False).compiled is None


def test_uncovered_problems_fall_back_to_the_reference_with_a_notice(capfd) -> None:
    """ProxQP is not covered: the controller runs the pure-Python step, after one line."""
    pytest.importorskip("proxsuite")
    from flatvpc.control.compiled import notice

    notice.cache_clear()  # once per process: forget what earlier tests were told
    capfd.readouterr()
    controller = _exp1_controller(qp_solver=QPSolverKind.PROXQP)
    assert controller.compiled is None
    _exp1_controller(qp_solver=QPSolverKind.PROXQP)  # a second controller: no second line
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not cover the QP solver proxqp" in err[0], err


def test_without_numba_the_package_runs_the_reference_step_and_says_so_once() -> None:
    """FLATVPC_COMPILED=0 (as when numba cannot be imported): one line on stderr, and the
    closed loop gives the compiled step's numbers."""
    code = ("from flatvpc.sim.scenario import load_shipped\n"
            "from flatvpc.sim.runner import simulate\n"
            "sc = load_shipped('exp1')\n"
            "a = simulate(sc); b = simulate(sc)\n"
            "print(repr(a.criterion_px))\n")
    env = {**os.environ, "FLATVPC_COMPILED": "0"}
    off = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)
    lines = off.stderr.strip().splitlines()
    assert len(lines) == 1 and "pure-Python" in lines[0] and "FLATVPC_COMPILED=0" in lines[0]
    on = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert on.stderr.strip() == ""
    assert float(off.stdout) == pytest.approx(float(on.stdout), rel=1e-12)


def test_each_kernels_cache_key_follows_the_modules_it_calls() -> None:
    """numba keys a cached function on its own source file: a module that calls another
    names that module's hash, so that editing the callee recompiles the caller (else the
    cache would keep the old callee's machine code)."""
    import hashlib
    from pathlib import Path

    from flatvpc.control.compiled import daqp_c, layout, predict, sqp, step, terms

    folder = Path(sqp.__file__).parent

    def digest(*names: str) -> str:
        return " ".join(f"{n} {hashlib.sha256((folder / n).read_bytes()).hexdigest()[:16]}"
                        for n in names)

    for module, callees in ((predict, ("jit.py",)), (daqp_c, ("jit.py",)),
                            (terms, ("predict.py",)), (sqp, ("daqp_c.py", "terms.py")),
                            (layout, ("predict.py", "sqp.py", "terms.py")),
                            (step, ("layout.py", "sqp.py"))):
        expected = digest(*callees)  # in this order: a callee's own line changes its hash
        assert expected == module.DEPENDS_ON, f'{module.__name__}: DEPENDS_ON = "{expected}"'


# --------------------------------------------------------------------------- whole steps
def _both(sc):
    """The scenario's closed loop with the compiled step and with the reference step."""
    from flatvpc.sim.runner import simulate

    reference = replace(sc.config, solver=replace(sc.config.solver, compiled=False))
    return simulate(sc), simulate(replace(sc, config=reference))


def _agree(a, b) -> None:
    """Every step's result the same (``_same_step``)."""
    assert len(a.results) == len(b.results)
    for ra, rb in zip(a.results, b.results, strict=True):
        _same_step(ra, rb)


@pytest.mark.parametrize("name", ["exp1", "exp2", "exp3"])
def test_whole_compiled_steps_equal_the_reference_steps_on_the_experiments(name: str) -> None:
    """``imc_step`` (IMC update, prepare, solve, policy, clip, commit in one call) against
    ``VisualPredictiveController.step`` in Python, over the paper's closed loops."""
    from flatvpc.sim.scenario import load_shipped

    a, b = _both(load_shipped(name))
    assert a.results[0].solve_time_s < 0.5  # the compiled path ran (a cold one would not)
    _agree(a, b)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_whole_compiled_steps_equal_the_reference_steps_on_any_loop(seed: int) -> None:
    """Random controllers on a random loop: either model, tanh, Nc < Np, rate bounds, a
    forbidden area, the disturbance rate, the flat tail; a lead, applied commands that
    differ from those returned, lost measurements (None or NaN), every failure policy.
    The reference controller runs the loop; before each of its steps the compiled one is
    set to its state, and both steps agree (``_same_step``; so do the errors raised)."""
    rng = np.random.default_rng(seed)
    config, camera, reference = _random_controller(rng)
    x0 = np.array([0.0, 0.0, 0.3])
    fast, slow = (VisualPredictiveController(replace(config, solver=replace(
        config.solver, compiled=c)), camera, x0) for c in (True, False))
    assert fast.compiled is not None and slow.compiled is None
    x, u_applied = x0.copy(), None
    lead = float(rng.uniform(0.0, 0.05)) if rng.random() < 0.5 else 0.0
    policy = rng.choice(list(FailurePolicy))
    for k in range(40):
        y = camera.project(x[:2]) + rng.normal(0.0, 0.3, 2)
        y = None if rng.random() < 0.1 else np.full(2, np.nan) if rng.random() < 0.1 else y
        ref = reference[k + 1:k + 1 + config.horizon.Np]
        _sync(fast, slow)
        got = [_step_or_error(c, y, ref, u_applied, lead, policy) for c in (fast, slow)]
        if any(isinstance(g, SolveFailedError) for g in got):  # not converged (RAISE)
            assert (all(isinstance(g, SolveFailedError) or _hard(g) for g in got)
                    or abs(got[0].iterations - got[1].iterations) <= 1)
        elif isinstance(got[1], Exception):
            assert type(got[0]) is type(got[1]) and str(got[0]) == str(got[1])
            break
        else:
            _same_step(*got, whole=True)
        applied = got[1].u if isinstance(got[1], StepResult) else slow.last_command
        u_applied = np.round(applied, 3) if rng.random() < 0.5 else None
        x = unicycle.step_exact(x, applied if u_applied is None else u_applied, config.Te_s)


def _sync(fast: VisualPredictiveController, slow: VisualPredictiveController) -> None:
    """The compiled controller's state buffer (``compiled/step.py``) set to the reference
    controller's state."""
    from flatvpc.control.compiled import step as S

    s, d = fast._state, slow._disturbance
    s[S.S_X:S.S_X + 3], s[S.S_U:S.S_U + 2] = slow._x, slow._u_prev
    s[S.S_HAS_X_PREV] = slow._x_prev is not None
    s[S.S_X_PREV:S.S_X_PREV + 3] = 0.0 if slow._x_prev is None else slow._x_prev
    s[S.S_LEAD_PREV] = slow._lead_prev
    s[S.S_D:S.S_D + 2], s[S.S_RATE:S.S_RATE + 2] = d.d_px, d.rate_px
    s[S.S_SEEN], s[S.S_AGE] = d.seen, d.age
    s[S.S_DIRECTION] = getattr(slow.predictor, "_direction", 1.0)
    s[S.S_HAS_THETA] = slow._theta is not None
    if slow._theta is not None:
        s[S.S_THETA:] = slow._theta


def _step_or_error(controller, y, ref, u_applied, lead, policy):
    try:
        return controller.step(y, ref, u_applied, lead, policy)
    except (ValueError, SolveFailedError) as exc:
        return exc


def _random_controller(rng: np.random.Generator):
    """A configuration on exp1's camera with a figure-eight reference around the robot."""
    from flatvpc.control import Horizon, IMCOptions
    from flatvpc.control.predictors import FlatTail
    from flatvpc.sim.scenario import load_shipped

    sc = load_shipped("exp1")
    cfg, camera = sc.config, sc.model_camera
    Np = int(rng.choice([5, 10]))
    Nc = int(rng.choice([1, 2, 3]))
    flat = bool(rng.random() < 0.5)
    model = (FlatModel(flat_tail=rng.choice(list(FlatTail))) if flat
             else NonlinearModel(InputTransform.TANH if rng.random() < 0.3 else
                                 InputTransform.NONE))
    rate = rng.random() < 0.5
    start = camera.project(np.zeros(2))
    t = np.arange(200) * cfg.Te_s
    reference = start + np.stack([60 * np.sin(0.3 * t), 30 * np.sin(0.6 * t)], axis=1)
    limits = Limits(cfg.limits.u_min, cfg.limits.u_max,
                    np.array([-0.05, -0.5]) if rate else None,
                    np.array([0.05, 0.5]) if rate else None, cfg.limits.image_bounds,
                    (Circle(start + np.array([40.0, 25.0]), 10.0),) if rng.random() < 0.5
                    else ())
    gain = float(rng.uniform(0.1, 0.9)) if rng.random() < 0.5 else None
    R = np.diag([10.0, 0.1]) if Nc > 1 and not flat else None
    config = replace(cfg, horizon=Horizon(Np, Nc, cfg.Te_s), model=model, limits=limits,
                     cost=CostWeights(cfg.cost.Q, R, InputPenalty.DELTA_U),
                     imc=IMCOptions(disturbance_rate_gain=gain))
    return config, camera, reference


#: the reference step's iterations up to which a step is well-conditioned. Beyond, or
#: without convergence, the last bits of the arithmetic (loops against BLAS) decide where
#: the iterations stop, as on the non-converging problems of the sample above
_WELL_POSED_ITERATIONS = 6


def _hard(result) -> bool:
    """An ill-conditioned step (``_WELL_POSED_ITERATIONS``)."""
    return (result.solver_status is not SolveStatus.CONVERGED
            or result.iterations > _WELL_POSED_ITERATIONS)


def _same_step(a, b, whole: bool = False) -> None:
    """Two step results: the same IMC update; the same statuses and iterations, and
    numbers to 1e-8 (relative to 1 + |value|, as the issue's test of the solutions).
    ``whole``: steps of a random loop, whose ill-conditioned solves are not compared and
    whose predictions and costs are compared to the solver's tolerance."""
    np.testing.assert_allclose(a.model_uv_px, b.model_uv_px, rtol=TOL, atol=TOL)
    np.testing.assert_allclose(a.disturbance_px, b.disturbance_px, rtol=TOL, atol=TOL)
    assert a.measurement_valid == b.measurement_valid
    if whole and (_hard(a) or _hard(b)):
        return
    if whole and (a.solver_status, a.iterations) != (b.solver_status, b.iterations):
        # one stops an iteration before the other (converged against stalled, say): the
        # stop test's last bits, at the solver's tolerance
        assert abs(a.iterations - b.iterations) <= 1
        return
    assert (a.status, a.solver_status, a.iterations) == (b.status, b.solver_status,
                                                         b.iterations)
    # the moves of a converged solve are fixed only to the solver's tolerance (1e-6 on
    # theta): over 400 random loops one step had the same command (to 5e-17) but
    # predictions 5e-6 px and a cost 1.4e-7 apart, and one (seed 43890762) commands 5e-7
    # apart where a soft image row was active by 4e-9 px in one and not in the other; the
    # whole loops' runs are compared to 10 tol_step there, as converged pairs above
    tol = 10 * 1e-6 if whole else TOL
    np.testing.assert_allclose(a.u, b.u, rtol=tol, atol=tol)
    np.testing.assert_allclose(a.predicted_uv_px, b.predicted_uv_px, rtol=tol, atol=tol)
    for x, y in ((a.cost, b.cost), (a.max_violation, b.max_violation),
                 (a.soft_violation_px, b.soft_violation_px)):
        assert np.isnan(x) == np.isnan(y)
        assert np.isnan(x) or abs(x - y) <= tol * (1.0 + abs(y))


@pytest.mark.parametrize("policy", list(FailurePolicy))
def test_the_compiled_steps_failure_policies_are_the_references(policy) -> None:
    """One SQP iteration towards far targets (NL-MPC, whose problem is smooth enough to
    compare): the same command, status and diagnostics, or the same SolveFailedError."""
    from tests.control.common import CAM, X0, Y0

    rng = np.random.default_rng(7)
    for _ in range(20):
        target = Y0 + rng.uniform(-150.0, 150.0, 2)
        u_prev = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-4.0, 4.0)])
        cfg = config(model=NonlinearModel(), limits=Limits(du_min=(-0.1, -1.0),
                                                           du_max=(0.1, 1.0)),
                     solver=SolverOptions(max_iter=1))
        fast, slow = (VisualPredictiveController(replace(cfg, solver=replace(
            cfg.solver, compiled=c)), CAM, X0, u_prev) for c in (True, False))
        ref = np.tile(target, (10, 1))
        got = [_step_or_error(c, Y0, ref, None, 0.0, policy) for c in (fast, slow)]
        if isinstance(got[1], Exception):
            assert type(got[0]) is type(got[1]) and str(got[0]) == str(got[1])
            np.testing.assert_array_equal(fast.last_command, slow.last_command)
        else:
            _same_step(*got)


# --------------------------------------------------------------------------- background compile
class _Kernel:
    """What ``_compile_in_background`` reads of a numba dispatcher: its cache folder."""

    def __init__(self, folder) -> None:
        self._cache = type("Cache", (), {"_cache_path": str(folder)})()


@pytest.fixture
def started(monkeypatch):
    """The processes ``_compile_in_background`` would start (none is)."""
    from flatvpc.control import compiled

    calls: list[list[str]] = []
    monkeypatch.setattr(compiled.subprocess, "Popen", lambda args, **kw: calls.append(args))
    compiled.notice.cache_clear()
    yield calls
    compiled.notice.cache_clear()


def test_a_cold_cache_starts_one_background_compilation_and_says_so(tmp_path, started, capfd):
    from flatvpc.control.compiled import _compile_in_background

    _compile_in_background(_Kernel(tmp_path))
    assert len(started) == 1 and started[0][1:4] == ["-m", "flatvpc.control.compiled", "--lock"]
    assert (tmp_path / "flatvpc-compile.lock").exists()
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "being compiled in the background" in err[0]


def test_a_compilation_under_way_is_not_started_again_but_said(tmp_path, started, capfd):
    """Another process holds the lock: this one runs the pure-Python step and says so."""
    from flatvpc.control.compiled import _compile_in_background

    (tmp_path / "flatvpc-compile.lock").touch()
    _compile_in_background(_Kernel(tmp_path))
    assert started == []
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "being compiled in the background" in err[0]


def test_the_background_compile_is_said_once_in_a_process(tmp_path, started, capfd):
    """The demo's second experiment found the lock its first had taken: before, a second,
    different line ("being compiled ...") followed the first ("compiling ...")."""
    from flatvpc.control.compiled import _compile_in_background

    _compile_in_background(_Kernel(tmp_path))
    _compile_in_background(_Kernel(tmp_path))  # the lock is now this process's own
    assert len(started) == 1
    assert len(capfd.readouterr().err.strip().splitlines()) == 1


def test_a_stale_lock_is_taken_over_and_a_failed_compilation_is_said_not_retried(
        tmp_path, started, capfd):
    from flatvpc.control import compiled

    lock = tmp_path / "flatvpc-compile.lock"
    lock.touch()
    old = lock.stat().st_mtime - compiled._STALE_LOCK_S - 1.0
    os.utime(lock, (old, old))
    compiled._compile_in_background(_Kernel(tmp_path))
    assert len(started) == 1  # the dead compilation's lock was removed
    compiled.notice.cache_clear()
    lock.unlink()
    lock.with_suffix(".failed").write_text("LLVM ran out of memory")
    compiled._compile_in_background(_Kernel(tmp_path))
    assert len(started) == 1  # not retried
    err = capfd.readouterr().err.strip().splitlines()
    assert "its compilation failed: LLVM ran out of memory" in err[-1]
