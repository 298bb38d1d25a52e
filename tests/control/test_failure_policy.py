"""The caller's failure policy (``step(..., on_failure=...)``) on a step whose solver cannot
converge: one SQP iteration (``max_iter=1``) towards a target far from the robot.

``APPLY_BEST`` applies the best iterate's first command, clipped to the bounds; ``HOLD``
applies the running command, within the bounds; ``RAISE`` raises ``SolveFailedError`` and
leaves the controller exactly as it was. The best iterate is found independently by
running the same solver on the same problem, assembled from the controller's public parts
(``predictor``, ``costs``, ``constraints``, ``qp``).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from flatvpc.control import (
    FailurePolicy,
    FlatModel,
    Limits,
    NonlinearModel,
    SolveFailedError,
    SolverOptions,
    SolveStatus,
    StepResult,
    StepState,
    StepStatus,
    VisualPredictiveController,
)
from flatvpc.control.problem import StepProblem
from flatvpc.control.rows import StepData
from flatvpc.control.solver import SolveOutcome, solve_sqp
from flatvpc.models import unicycle
from tests.control.common import CAM, MODELS, X0, Y0, circle_reference, config

FAR = Y0 + np.array([-150.0, -80.0])  # px: a target one SQP iteration cannot reach
LIMITS = Limits(du_min=(-0.1, -1.0), du_max=(0.1, 1.0))
#: one SQP iteration towards a far target. The policies' semantics are tested on the
#: reference step: that problem is so ill-conditioned (for Flat-MPC from rest, 1e-13 px
#: in the free response moves the iterate by 1 %) that only the same arithmetic gives the
#: same iterate; ``test_compiled`` compares the compiled step's policies with these
ONE_ITERATION = SolverOptions(max_iter=1, compiled=False)
NOT_CONVERGED = (SolveStatus.MAX_ITER, SolveStatus.STALLED)

#: targets 80 px or more from the robot's image point, in the image, below the horizon
far_targets = st.tuples(st.floats(40.0, 600.0), st.floats(150.0, 460.0)).map(np.array).filter(
    lambda t: np.linalg.norm(t - Y0) >= 80.0)
running = st.tuples(st.floats(-0.5, 0.5), st.floats(-4.0, 4.0)).map(np.array)


def _controller(model, u_prev, solver=ONE_ITERATION) -> VisualPredictiveController:
    return VisualPredictiveController(config(model=model, limits=LIMITS, solver=solver), CAM, X0,
                                      u_prev)


def _best_iterate(model, u_prev, ref) -> SolveOutcome:
    """The solver's outcome on the first step's problem (same camera: d = 0), built from a
    controller's public parts (a separate one: a predictor may remember the sample)."""
    ctrl = _controller(model, u_prev)
    u = ctrl.last_command
    prediction = ctrl.predictor.prepare(StepState(X0.copy(), Y0, u, ref))  # target: ref - 0
    assert prediction is not None
    data = StepData(ref, np.zeros_like(ref), u)
    if ctrl.compiled is not None:  # the controller's own solver (same numbers to 1e-16)
        out = ctrl.compiled.solve(prediction, data, prediction.initial_guess(None))
        assert out is not None
        return out
    problem = StepProblem(prediction, ctrl.costs, ctrl.constraints, data)
    return solve_sqp(problem, prediction.initial_guess(None), ctrl.config.solver, ctrl.qp)


def _same_result(a: StepResult, b: StepResult) -> None:
    assert np.array_equal(a.u, b.u)
    assert a.status is b.status and a.solver_status is b.solver_status
    assert a.iterations == b.iterations
    assert np.array_equal(a.predicted_uv_px, b.predicted_uv_px, equal_nan=True)
    assert np.array_equal(a.model_uv_px, b.model_uv_px)
    assert np.array_equal(a.disturbance_px, b.disturbance_px)
    assert np.array_equal(np.float64(a.cost), np.float64(b.cost), equal_nan=True)


# --------------------------------------------------------------------------- APPLY_BEST / HOLD
@pytest.mark.parametrize("model", MODELS)
@settings(max_examples=25)
@given(target=far_targets, u_prev=running)
def test_apply_best_applies_the_best_iterates_first_command_clipped(model, target, u_prev):
    ref = np.tile(target, (10, 1))
    best = _best_iterate(model, u_prev, ref)
    # a running command pinned at a corner of the bounds may already be the optimum there
    # (seen: u_prev = (0.5, 4.0) towards (40, 223) px): then no policy applies
    assume(best.status is not SolveStatus.CONVERGED)
    assert best.status in NOT_CONVERGED and best.iterations == 1
    ctrl = _controller(model, u_prev)
    res = ctrl.step(Y0, ref, on_failure=FailurePolicy.APPLY_BEST)
    expected = LIMITS.clip(best.lin.evaluation.commands[0], u_prev)
    assert np.array_equal(res.u, expected)
    assert res.solver_status is best.status and res.iterations == 1
    assert res.status in (StepStatus.NOT_CONVERGED, StepStatus.INFEASIBLE)
    assert res.status is (StepStatus.INFEASIBLE if best.lin.soft_violation > 1e-3
                          else StepStatus.NOT_CONVERGED)
    assert res.cost == best.lin.cost
    # the applied command is what the internal model ran, and what runs now
    assert np.array_equal(ctrl.last_command, res.u)
    assert np.allclose(ctrl.model_state, unicycle.step_exact(X0, res.u, 0.1), atol=1e-15)


@pytest.mark.parametrize("model", MODELS)
@settings(max_examples=25)
@given(target=far_targets, u_prev=running)
def test_hold_applies_the_running_command(model, target, u_prev):
    ref = np.tile(target, (10, 1))
    ctrl = _controller(model, u_prev)
    res = ctrl.step(Y0, ref, on_failure=FailurePolicy.HOLD)
    assume(res.solver_status is not SolveStatus.CONVERGED)  # as above: no policy applies
    assert res.status is StepStatus.NOT_CONVERGED and res.solver_status in NOT_CONVERGED
    assert np.array_equal(res.u, u_prev)  # within every bound already
    assert np.array_equal(ctrl.last_command, u_prev)
    assert np.allclose(ctrl.model_state, unicycle.step_exact(X0, u_prev, 0.1), atol=1e-15)
    # the same solve as APPLY_BEST's: only the applied command is the policy's
    other = _controller(model, u_prev).step(Y0, ref, on_failure=FailurePolicy.APPLY_BEST)
    assert other.solver_status is res.solver_status and other.iterations == res.iterations
    assert np.array_equal(other.predicted_uv_px, res.predicted_uv_px)


@pytest.mark.parametrize("model", MODELS)
def test_hold_keeps_an_applied_command_beyond_the_bounds_within_them(model):
    """The running command is the one the robot executed (``u_applied_prev``): held, it is
    clipped to the amplitude bounds (the rate bounds are relative to it)."""
    ctrl = _controller(model, (0.05, 0.5))
    ref = np.tile(FAR, (10, 1))
    ctrl.step(Y0, ref, on_failure=FailurePolicy.HOLD)
    y = CAM.project(ctrl.model_state[:2])
    res = ctrl.step(y, ref, u_applied_prev=(0.7, -5.0), on_failure=FailurePolicy.HOLD)
    assert res.status is StepStatus.NOT_CONVERGED
    assert np.array_equal(res.u, [0.5, -4.0])


# --------------------------------------------------------------------------- RAISE
def _warm_pair(model):
    """Two controllers with the same non-trivial history (model camera 5 % off: d != 0)."""
    model_cam = CAM.with_intrinsics(CAM.intrinsics.scaled(1.05))
    cfg = config(model=model, limits=LIMITS, solver=ONE_ITERATION)
    a, b = (VisualPredictiveController(cfg, model_cam, X0) for _ in range(2))
    x = X0.copy()
    for k in range(6):
        y, ref = CAM.project(x[:2]), circle_reference(CAM, k, 10)
        ra, rb = a.step(y, ref), b.step(y, ref)
        _same_result(ra, rb)
        x = unicycle.step_exact(x, ra.u, 0.1)
    return a, b, x


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("far", [(-150.0, -80.0), (120.0, 150.0)])
def test_raise_raises_and_leaves_the_controller_unchanged(model, far):
    a, b, x = _warm_pair(model)
    y = CAM.project(x[:2])
    ref = np.tile(y + np.array(far), (10, 1))
    before = (a.model_state, a.last_command)
    with pytest.raises(SolveFailedError, match="the step's solver ended") as exc:
        a.step(y, ref, u_applied_prev=(0.1, 0.2), on_failure=FailurePolicy.RAISE)
    assert isinstance(exc.value, RuntimeError)
    assert exc.value.status in NOT_CONVERGED and exc.value.iterations == 1
    assert np.array_equal(a.model_state, before[0])
    assert np.array_equal(a.last_command, before[1])
    # the next step on the same inputs is the one the twin that never raised takes ...
    ra = a.step(y, ref, u_applied_prev=(0.1, 0.2))
    rb = b.step(y, ref, u_applied_prev=(0.1, 0.2))
    _same_result(ra, rb)
    assert ra.status is StepStatus.NOT_CONVERGED  # what RAISE refused
    # ... and so are the ones after it
    for k in range(7, 10):
        x = unicycle.step_exact(x, ra.u, 0.1)
        y, ref = CAM.project(x[:2]), circle_reference(CAM, k, 10)
        ra, rb = a.step(y, ref), b.step(y, ref)
        _same_result(ra, rb)


def _floor_target(ahead_m: float, left_m: float) -> np.ndarray:
    """A constant reference at the floor point ``ahead_m`` ahead of X0 and ``left_m`` to its
    left."""
    c, s = np.cos(X0[2]), np.sin(X0[2])
    p = X0[:2] + ahead_m * np.array([c, s]) + left_m * np.array([-s, c])
    return np.tile(CAM.project(p), (10, 1))


def test_raise_leaves_flat_mpcs_direction_of_motion_as_it_was():
    """At rest, a target behind makes Flat-MPC start backwards; a raised step towards it
    must not make the next step (a target to the side: no preference) start backwards."""
    a, b = (_controller(FlatModel(), (0.0, 0.0)) for _ in range(2))
    with pytest.raises(SolveFailedError):
        a.step(Y0, _floor_target(-0.3, 0.0), on_failure=FailurePolicy.RAISE)
    side = _floor_target(0.0, 0.3)
    _same_result(a.step(Y0, side), b.step(Y0, side))


@pytest.mark.parametrize("model", MODELS)
def test_raise_is_silent_when_the_solver_converges(model):
    """With iterations enough, the policy changes nothing."""
    ref = np.tile(FAR, (10, 1))
    results = [_controller(model, (0.05, 0.5), SolverOptions()).step(Y0, ref, on_failure=p)
               for p in FailurePolicy]
    assert results[0].status is StepStatus.OK and results[0].solver_status is SolveStatus.CONVERGED
    for r in results[1:]:
        _same_result(r, results[0])


def test_on_failure_must_be_a_failure_policy():
    ctrl = _controller(NonlinearModel(), (0.0, 0.0))
    with pytest.raises(TypeError, match="on_failure"):
        ctrl.step(Y0, np.tile(Y0, (10, 1)), on_failure="raise")
    assert np.array_equal(ctrl.model_state, X0)
