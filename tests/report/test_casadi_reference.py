"""Our CasADi statement of the step (``report.casadi_reference``) against flatvpc's own: the
same predictions term by term, the same first-step solution, the same commands along a
closed loop given the same inputs, the same criterion; and ``flatvpc bench --against
casadi`` (its missing-extra line, its strict JSON)."""

from __future__ import annotations

import json
import sys
from dataclasses import replace

import numpy as np
import pytest

ca = pytest.importorskip("casadi")

from flatvpc.cli import main  # noqa: E402
from flatvpc.control.controllers import make_controller  # noqa: E402
from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse  # noqa: E402
from flatvpc.control.options import CostWeights, Horizon, InputPenalty, SolverKind  # noqa: E402
from flatvpc.control.predictors import (  # noqa: E402
    FlatModel,
    InputTransform,
    NonlinearModel,
    StepState,
)
from flatvpc.control.solver import SolveStatus  # noqa: E402
from flatvpc.control.vpc import StepResult, VisualPredictiveController  # noqa: E402
from flatvpc.report import bench_casadi  # noqa: E402
from flatvpc.report.bench import _variant  # noqa: E402
from flatvpc.report.casadi_reference import (  # noqa: E402
    CasadiController,
    CasadiQP,
    _clearance,
    _status,
    _symbols,
    pack,
)
from flatvpc.sim.process import Process  # noqa: E402
from flatvpc.sim.runner import simulate  # noqa: E402
from flatvpc.sim.scenario import Scenario, load_shipped  # noqa: E402

TIGHT = {"method": SolverKind.SQP, "tol_step": 1e-10, "max_iter": 200}
MODELS = {"flat": (FlatModel(), True), "nonlinear": (NonlinearModel(), False)}


def _scenario(name: str, model: str, Nc: int, steps: int, solver: dict | None = None) -> Scenario:
    spec, smooths = MODELS[model]
    return _variant(load_shipped(name), steps, 10, Nc, spec, smooths,
                    solver or {"method": SolverKind.SQP})


def _symbolic(predictor):
    """The CasADi prediction of ``predictor`` as a function (xi, p) -> uv, commands, w_end."""
    xi, P, ev = _symbols(ca, predictor)
    outs = [ev.uv, ev.commands] + ([ev.turn_end] if ev.turn_end is not None else [])
    return ca.Function("prediction", [xi, P.vector(ca)], outs)


# ------------------------------------------------------------------ the predictions
@pytest.mark.parametrize("v0_mps", [0.15, -0.15])  # backward: the headings are unwrapped
def test_symbolic_flat_prediction_is_flat_predictors_evaluate(v0_mps):
    sc = _scenario("exp1", "flat", 3, 10)
    predictor = FlatModel().build(sc.model_camera, Horizon(10, 3, 0.1), sc.config.limits)
    x = sc.model_x0_m_rad
    target = sc.reference(0.1 * np.arange(1, 11))
    state = StepState(x, predictor.output(x), np.array([v0_mps, 0.5]), target)
    pred = predictor.prepare(state)
    assert pred is not None and pred.direction == np.sign(v0_mps)
    f = _symbolic(predictor)
    rng = np.random.default_rng(3)
    for _ in range(5):
        theta = pred.initial_guess(None) + rng.normal(0.0, 20.0, 6)
        ev = pred.evaluate(theta, False)
        p = np.append(pack([pred.z_base_px, pred.dz_base_pxps, np.array([pred.direction])],
                           target, np.zeros((10, 2)), state.u_prev), 1.0)
        uv, commands, w_end = (np.asarray(o.full()) for o in f(theta, p))
        np.testing.assert_allclose(uv, ev.uv_px, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(commands, ev.commands, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(w_end.reshape(-1), ev.turn_end, rtol=1e-9, atol=1e-9)


def test_symbolic_nonlinear_prediction_is_the_global_model():
    sc = _scenario("exp1", "nonlinear", 3, 10)
    predictor = NonlinearModel().build(sc.model_camera, Horizon(10, 3, 0.1), sc.config.limits)
    f = _symbolic(predictor)
    x0 = sc.model_x0_m_rad
    rng = np.random.default_rng(4)
    for _ in range(5):
        theta = rng.uniform([-0.5, -4.0] * 3, [0.5, 4.0] * 3)
        ev = predictor.evaluate(x0, theta, False)
        p = np.append(pack([x0.reshape(3, 1)], np.zeros((10, 2)), np.zeros((10, 2)),
                           np.zeros(2)), 1.0)
        uv, commands = (np.asarray(o.full()) for o in f(theta, p))
        np.testing.assert_allclose(uv, ev.uv_px, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(commands, ev.commands, rtol=0, atol=0)


@pytest.mark.parametrize("area", [
    Circle(np.array([320.0, 140.0]), 45.0),
    Ellipse(np.array([300.0, 200.0]), np.array([60.0, 25.0]), 0.6),
    ConvexPolygon(np.array([[420.0, 200.0], [470.0, 210.0], [450.0, 260.0], [410.0, 240.0]])),
], ids=["circle", "ellipse", "polygon"])
def test_symbolic_clearance_is_the_areas_own(area):
    uv = np.random.default_rng(5).uniform([200.0, 100.0], [500.0, 300.0], (40, 2))
    X = ca.SX.sym("uv", 40, 2)
    g = ca.Function("g", [X], [_clearance(ca, area, X)])(uv)
    np.testing.assert_allclose(np.asarray(g).reshape(-1), area.clearance(uv)[0], atol=1e-9)


# ------------------------------------------------------------------ the solutions
@pytest.mark.parametrize("qp", list(CasadiQP), ids=lambda q: q.value)
@pytest.mark.parametrize("Nc", [1, 3])
@pytest.mark.parametrize("model", ["nonlinear", "flat"])
def test_first_step_is_flatvpcs_sqp_solution(model, Nc, qp):
    sc = _scenario("exp1", model, Nc, 10, TIGHT)
    ours = VisualPredictiveController(sc.config, sc.model_camera, sc.model_x0_m_rad)
    theirs = CasadiController(sc.config, sc.model_camera, sc.model_x0_m_rad, qp=qp)
    y = sc.true_camera.project(sc.x0_m_rad[:2])
    ref = sc.reference(0.1 * np.arange(1, 11))
    a, b = ours.step(y, ref), theirs.step(y, ref)
    assert isinstance(b, StepResult) and b.solve_time_s > 0
    np.testing.assert_allclose(b.u, a.u, rtol=1e-5, atol=1e-7)
    assert b.cost == pytest.approx(a.cost, rel=1e-9)
    np.testing.assert_allclose(b.predicted_uv_px, a.predicted_uv_px, rtol=1e-6)
    np.testing.assert_allclose(theirs.model_state, ours.model_state, atol=1e-9)


def _lockstep(sc: Scenario, qp: CasadiQP, steps: int) -> tuple[float, float]:
    """Both controllers fed the same measurement, reference and executed command at every
    step (the process driven by ours): the largest relative difference of the commands, and
    how close to the forbidden areas ours predicted the process (px)."""
    ours = VisualPredictiveController(sc.config, sc.model_camera, sc.model_x0_m_rad)
    theirs = CasadiController(sc.config, sc.model_camera, sc.model_x0_m_rad, qp=qp)
    rng = np.random.default_rng(sc.spec.seed)
    process = Process(sc.true_camera, sc.x0_m_rad, 0.1, sc.actuator, sc.measurement)
    executed, worst, closest = None, 0.0, np.inf
    for k in range(steps):
        y = process.measure(rng)
        ref = sc.reference(0.1 * (k + np.arange(1, 11)))
        a, b = ours.step(y, ref, executed), theirs.step(y, ref, executed)
        worst = max(worst, float((np.abs(b.u - a.u) / np.maximum(np.abs(a.u), 1.0)).max()))
        for area in sc.config.limits.forbidden:
            closest = min(closest, float(area.clearance(a.predicted_uv_px)[0].min()))
        executed = process.advance(a.u)
    return worst, closest


#: exp3's obstacle (a circle of 45 px hiding part of the reference), and an ellipse and a
#: hexagon in its place that hold it.
_ANGLES = np.linspace(0.2, 2.0 * np.pi + 0.2, 6, endpoint=False)
OBSTACLES = {
    "circle": None,
    "ellipse": Ellipse(np.array([320.0, 140.0]), np.array([60.0, 47.0]), 0.3),
    "polygon": ConvexPolygon(np.array([320.0, 140.0])
                             + 55.0 * np.column_stack((np.cos(_ANGLES), np.sin(_ANGLES)))),
}


@pytest.mark.parametrize("obstacle", list(OBSTACLES))
@pytest.mark.parametrize("Nc", [1, 3])
@pytest.mark.parametrize("model", ["nonlinear", "flat"])
def test_commands_agree_along_a_loop_with_every_kind_of_term(model, Nc, obstacle):
    """exp3 (its obstacle, or an ellipse or a polygon in its place) with rate bounds, R on
    u and a terminal weight: every term the CasADi statement translates."""
    sc = _scenario("exp3", model, Nc, 20, TIGHT)
    cfg = sc.config
    area = OBSTACLES[obstacle]
    limits = replace(cfg.limits, du_min=np.array([-0.05, -1.5]), du_max=np.array([0.05, 1.5]),
                     forbidden=cfg.limits.forbidden if area is None else (area,))
    cost = CostWeights(cfg.cost.Q, np.diag([5.0, 0.05]), InputPenalty.U, 2.0 * np.eye(2))
    sc = replace(sc, config=replace(cfg, limits=limits, cost=cost))
    worst, closest_px = _lockstep(sc, CasadiQP.QPOASES, 20)
    assert worst < 1e-5
    assert closest_px < 2.0  # the area's rows are active on some steps


@pytest.mark.parametrize("model", ["nonlinear", "flat"])
def test_a_short_closed_loop_has_flatvpcs_criterion(model):
    sc = _scenario("exp1", model, 1, 30)
    ours = simulate(sc)
    for qp in CasadiQP:
        log = bench_casadi.closed_loop(
            sc, CasadiController(sc.config, sc.model_camera, sc.model_x0_m_rad, qp=qp), sc.steps)
        assert log.completed and len(log.results) == 30
        assert log.criterion_px == pytest.approx(ours.criterion_px, rel=0.01)
        assert sum(r.solver_status is not SolveStatus.CONVERGED for r in log.results) <= 1


def test_the_bench_loop_after_a_warm_up_is_simulates_loop():
    sc = _scenario("exp1", "flat", 1, 15)
    run = bench_casadi._timed_run(
        sc, lambda: make_controller(sc.config, sc.model_camera, sc.model_x0_m_rad))
    np.testing.assert_array_equal(run.u, simulate(sc).u)


def test_only_the_stated_models_are_accepted():
    sc = _scenario("exp1", "nonlinear", 1, 10)
    for spec in (NonlinearModel(InputTransform.TANH),):
        with pytest.raises(ValueError, match="CasADi reference"):
            CasadiController(replace(sc.config, model=spec), sc.model_camera, sc.model_x0_m_rad)
    with pytest.raises(TypeError, match="qp"):
        CasadiController(sc.config, sc.model_camera, sc.model_x0_m_rad, qp="daqp")


def test_sqpmethods_endings_as_flatvpcs_statuses():
    assert _status("Solve_Succeeded", 0, 3) is SolveStatus.CONVERGED
    assert _status("Search_Direction_Becomes_Too_Small", 2, 4) is SolveStatus.CONVERGED
    # the last line search used all its trials: the tiny step it took is a stall
    assert _status("Search_Direction_Becomes_Too_Small", 19, 4) is SolveStatus.STALLED
    assert _status("Maximum_Iterations_Exceeded", 0, 30) is SolveStatus.MAX_ITER
    assert _status("User_Requested_Stop", 0, 1) is SolveStatus.QP_FAILED


# ------------------------------------------------------------------ the command
def test_without_casadi_the_command_says_which_extra_in_one_line(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "casadi", None)  # import casadi -> ModuleNotFoundError
    path = tmp_path / "b.json"
    assert main(["bench", "--against", "casadi", "--steps", "10", "--json", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and not path.exists()
    assert err.splitlines() == [
        'flatvpc: error: this command needs the bench extra: pip install "flatvpc[bench]"']


def test_no_reference_does_not_apply_against_casadi(capsys):
    assert main(["bench", "--against", "casadi", "--no-reference"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def _raise(name: str) -> None:
    raise ValueError(f"not strict JSON: {name}")


def test_bench_rows_table_and_strict_json(tmp_path, capsys):
    path = tmp_path / "out" / "casadi.json"
    assert main(["bench", "--against", "casadi", "--steps", "10", "--repeats", "1",
                 "--json", str(path)]) == 0
    out = capsys.readouterr().out
    data = json.loads(path.read_text(), parse_constant=_raise)
    rows = data["rows"]
    assert [(r["controller"], r["Np"], r["Nc"]) for r in rows] == [
        ("flat", 10, 1), ("nonlinear", 10, 1), ("flat", 10, 10), ("nonlinear", 10, 10)]
    assert "casadi" in data["machine"] and data["criterion_rtol"] == 0.01
    for r in rows:
        for engine in bench_casadi.ENGINES:
            s = r[engine]
            assert 0 < s["median_ms"] <= s["p99_ms"] <= s["max_ms"] and s["criterion_px"] > 0
        assert r["ratio"] > 0 and r["steps"] == 10 and r["repeats"] == 1
        assert r["criteria_agree"] == (r["criterion_rel_diff"] <= 0.01)
    assert rows[0]["ratio_best_model"] > 0
    assert all(r["ratio_best_model"] is None for r in rows[1:])
    lines = out.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("| controller "))
    assert lines[head + 2].replace(" ", "").startswith("|flat|10|1|")  # under its rule
    assert any("best CasADi median at Nc = 1" in line for line in lines)
    assert lines[-1] == f"wrote {path}"
