"""The cost and constraint contract: one test body run over every term.

Every cost class of ``costs.py`` and every constraint class of ``constraints.py`` is built
with representative parameters (non-diagonal SPD weights, forbidden circle, ellipse and
polygon, bounds with infinite sides) and evaluated on the ``Evaluation`` of a real
predictor (every registered model and NL-MPC with the tanh transform, Nc = 1..3,
hypothesis-drawn cameras and states). Each term must give rows of the documented count,
float64, the same values with and without Jacobians, and a Jacobian equal to finite
differences through the predictor, ``theta -> term(prediction.evaluate(theta))``; a
constraint says by its ``soft`` class variable whether the visibility slack softens it.

Then ``StepProblem.linearise`` against an independent stacking of the terms, the terms
that ``costs_for``/``constraints_for``/``terms_for`` pick for each option, and the terms'
equations computed here directly.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from flatvpc.control import (
    Circle,
    ConvexPolygon,
    CostWeights,
    Ellipse,
    Horizon,
    ImageBounds,
    InputPenalty,
    Limits,
    NonlinearModel,
    StepState,
    build_model,
)
from flatvpc.control import constraints as constraints_module
from flatvpc.control import costs as costs_module
from flatvpc.control.constraints import (
    Amplitude,
    DecisionBox,
    Forbidden,
    ImageBox,
    Rate,
    TerminalBox,
    TurnRateEnd,
    constraints_for,
)
from flatvpc.control.costs import (
    CommandPenalty,
    RatePenalty,
    Smoothing,
    Terminal,
    Tracking,
    costs_for,
)
from flatvpc.control.predictors import InputTransform
from flatvpc.control.problem import StepProblem, terms_for
from flatvpc.control.rows import Evaluation, Rows, StepData
from tests.control.common import assert_jacobian_close, config, typical_camera

# the drawn predictor cases of the predictor contract (cameras, states, decisions)
from tests.control.test_predictor_contract import (
    LIMITS,
    TE,
    Case,
    cases,
    fd,
    prediction_models,
    smooth,
)

EXAMPLES = settings(max_examples=20, deadline=None)
NC = [1, 2, 3]
MODELS = {**{name: build_model(name) for name in prediction_models()},
          "nonlinear-tanh": NonlinearModel(InputTransform.TANH)}

Q = np.array([[2.0, 0.5], [0.5, 1.0]])
R = np.array([[30.0, 1.0], [1.0, 0.4]])
QT = np.array([[5.0, -1.0], [-1.0, 3.0]])
RV = 1e-2
INF = np.inf
#: An infinite bound becomes this in the rows (the QP solver and the merit want numbers):
#: a row at or below -BIG_ROW is a side that is not bounded.
BIG_ROW = 1e20


# --------------------------------------------------------------------------- the terms
def _areas(proc: np.ndarray) -> tuple[Circle, Ellipse, ConvexPolygon]:
    """A circle, an ellipse and a polygon next to the predicted process points, each
    holding one of them (so their rows have both signs over the horizon)."""
    a, b, c = proc[0], proc[len(proc) // 2], proc[-1]
    return (Circle(a + np.array([8.0, -3.0]), 10.0),
            Ellipse(b + np.array([-5.0, 4.0]), [14.0, 6.0], 0.4),
            ConvexPolygon(c + np.array([[-7.0, -9.0], [11.0, -6.0], [9.0, 8.0], [-10.0, 5.0]])))


def _image_bounds(proc: np.ndarray) -> ImageBounds:
    """A box that the process points leave on two sides (u below, v above)."""
    lo, hi = proc.min(axis=0), proc.max(axis=0)
    return ImageBounds(lo[0] + 2.0, lo[1] - 5.0, hi[0] + 5.0, hi[1] - 2.0)


Factory = Callable[[Evaluation, StepData], object]

#: id -> (build the term from the nominal evaluation and the data, is it soft?)
COSTS: dict[str, Factory] = {
    "tracking": lambda ev, data: Tracking(Q),
    "tracking-identity": lambda ev, data: Tracking(np.eye(2)),
    "terminal": lambda ev, data: Terminal(QT),
    "command-penalty": lambda ev, data: CommandPenalty(R),
    "rate-penalty": lambda ev, data: RatePenalty(R),
    "smoothing": lambda ev, data: Smoothing(RV),
}
CONSTRAINTS: dict[str, tuple[Factory, bool]] = {
    "amplitude": (lambda ev, data: Amplitude(LIMITS.u_min, LIMITS.u_max), False),
    "amplitude-half-open": (lambda ev, data: Amplitude(np.array([-0.3, -INF]),
                                                       np.array([INF, 1.0])), False),
    "amplitude-upper-only": (lambda ev, data: Amplitude(None, np.array([0.2, 0.5])), False),
    "rate": (lambda ev, data: Rate(np.array([-0.1, -INF]), np.array([0.1, 0.5])), False),
    "turn-rate-end": (lambda ev, data: TurnRateEnd(-4.0, 4.0), False),
    "turn-rate-end-half-open": (lambda ev, data: TurnRateEnd(-INF, 1.0), False),
    "decision-box": (lambda ev, data: DecisionBox(2.0), False),
    "image-box": (lambda ev, data: ImageBox(_image_bounds(data.process_px(ev))), True),
    "forbidden-circle": (lambda ev, data: Forbidden(_areas(data.process_px(ev))[0]), True),
    "forbidden-ellipse": (lambda ev, data: Forbidden(_areas(data.process_px(ev))[1]), True),
    "forbidden-polygon": (lambda ev, data: Forbidden(_areas(data.process_px(ev))[2]), True),
    "terminal-box": (lambda ev, data: TerminalBox(3.0), True),
}
TERMS = sorted(COSTS) + sorted(CONSTRAINTS)


def _rows(term, ev: Evaluation, data: StepData, jacobian: bool) -> Rows:
    """A cost's residual rows or a constraint's rows."""
    return term.residuals(ev, data, jacobian) if hasattr(term, "residuals") \
        else term.rows(ev, data, jacobian)


def _expected_rows(term, ev: Evaluation, Np: int, Nc: int) -> int:
    """How many rows each kind of term gives, counted from its definition."""
    Nu = ev.commands.shape[0]
    return {Tracking: 2 * Np, Terminal: 2, CommandPenalty: 2 * Nu, RatePenalty: 2 * Nu,
            Smoothing: 2 * (Nc - 1), Amplitude: 4 * Nu, Rate: 4 * Nu,
            TurnRateEnd: 0 if ev.turn_end is None else 2 * Np, DecisionBox: 4 * Nc,
            ImageBox: 4 * Np, Forbidden: Np, TerminalBox: 4}[type(term)]


def _defined_classes(module, method: str) -> set[type]:
    """The concrete classes ``module`` defines with ``method`` (not its Protocol)."""
    return {cls for _, cls in inspect.getmembers(module, inspect.isclass)
            if cls.__module__ == module.__name__ and hasattr(cls, method)
            and not getattr(cls, "_is_protocol", False)}


def test_the_tables_cover_every_cost_and_constraint_class():
    ev, data = _nominal()
    costs = {type(f(ev, data)) for f in COSTS.values()}
    rows = {type(f(ev, data)) for f, _ in CONSTRAINTS.values()}
    assert costs == _defined_classes(costs_module, "residuals")
    assert rows == _defined_classes(constraints_module, "rows")
    assert len(costs) == 5 and len(rows) == 7


def _nominal() -> tuple[Evaluation, StepData]:
    """A fixed NL-MPC evaluation (for the table tests)."""
    cam = typical_camera()
    pred = NonlinearModel().build(cam, Horizon(6, 2, TE), LIMITS)
    x = np.array([0.25, 0.35, 1.0])
    u = np.array([0.2, 0.3])
    target = cam.project(x[:2] + np.outer(np.arange(1, 7) * TE, [0.1, 0.1]))
    prediction = pred.prepare(StepState(x, pred.output(x), u, target))
    return prediction.evaluate(np.array([0.2, 0.3, 0.25, -0.5]), True), \
        StepData(target, np.array([3.0, -2.0]), u)


# --------------------------------------------------------------------------- drawn cases
@st.composite
def problems(draw: st.DrawFn, Nc: int) -> tuple[Case, StepData]:
    """A predictor case (any model) and the step's data: its target, a disturbance held
    (2,) or varying over the horizon (Np, 2), and the running command."""
    name = draw(st.sampled_from(sorted(MODELS)))
    case = draw(cases(MODELS[name], Nc))
    Np = case.horizon.Np
    d = st.floats(-5.0, 5.0)
    if draw(st.booleans()):
        dist = np.array([draw(d), draw(d)])
    else:
        dist = np.array(draw(st.lists(st.tuples(d, d), min_size=Np, max_size=Np)))
    return case, StepData(case.state.target_px, dist, case.state.u_prev)


def _build(term_id: str, ev: Evaluation, data: StepData):
    if term_id in COSTS:
        return COSTS[term_id](ev, data)
    return CONSTRAINTS[term_id][0](ev, data)


def _finite_rows(values: np.ndarray) -> np.ndarray:
    """The rows of bounded sides (an infinite side's row is -BIG, and its finite
    difference is lost in round-off)."""
    return values > -BIG_ROW


def _no_face_switch(term, case: Case, step: StepData, h: float) -> bool:
    """A polygon's clearance is the largest over its faces: a kink where the largest face
    changes. Are the finite-difference points all on the same faces as theta?"""
    if not (isinstance(term, Forbidden) and isinstance(term.area, ConvexPolygon)):
        return True
    faces = []
    for k in range(-1, case.theta.size):
        t = case.theta.copy()
        if k >= 0:
            t[k] += h
        for sign in (1.0, -1.0) if k >= 0 else (1.0,):
            tk = case.theta + sign * (t - case.theta)
            proc = step.process_px(case.prediction.evaluate(tk, False))
            faces.append(term.area.clearance(proc)[1])
    return all(np.array_equal(f, faces[0]) for f in faces)


@pytest.mark.parametrize("Nc", NC)
@pytest.mark.parametrize("term_id", TERMS)
@EXAMPLES
@given(data=st.data())
def test_rows_shapes_values_and_jacobian(term_id, Nc, data):
    case, step = data.draw(problems(Nc))
    ev = case.prediction.evaluate(case.theta, True)
    term = _build(term_id, ev, step)
    n, Np = case.theta.size, case.horizon.Np
    full = _rows(term, ev, step, True)
    vals = _rows(term, case.prediction.evaluate(case.theta, False), step, False)
    m = _expected_rows(term, ev, Np, Nc)
    # shapes and dtypes: (m,) values, (m, n) Jacobian, float64, finite
    assert full.values.shape == (m,) and full.jacobian is not None
    assert full.jacobian.shape == (m, n)
    assert full.values.dtype == np.float64 and full.jacobian.dtype == np.float64
    assert np.all(np.isfinite(full.values)) and np.all(np.isfinite(full.jacobian))
    # the values-only rows are the same numbers, without a Jacobian
    assert vals.jacobian is None
    np.testing.assert_allclose(vals.values, full.values, rtol=1e-13, atol=1e-12)
    # the Jacobian through the predictor, against finite differences: the predictor
    # contract's step, or one that moves the image points by at most 0.01 px (the
    # clearance of an ellipse is curved near its centre)
    h = min(1e-3 * case.scale, 1e-2 / float(np.abs(ev.duv).max()))
    assume(smooth(ev) and _no_face_switch(term, case, step, h))
    keep = _finite_rows(full.values)
    assert np.all(full.values[~keep] <= -BIG_ROW)  # an unbounded side is never active

    def values(t):
        return _rows(term, case.prediction.evaluate(t, False), step, False).values[keep]

    assert_jacobian_close(full.jacobian[keep], fd(values, case.theta, h),
                          rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("term_id", sorted(CONSTRAINTS))
def test_soft_is_a_bool_class_variable_visibility_soft_actuators_hard(term_id):
    factory, soft = CONSTRAINTS[term_id]
    ev, data = _nominal()
    term = factory(ev, data)
    cls = type(term)
    hints = typing.get_type_hints(cls)
    assert typing.get_origin(hints["soft"]) is typing.ClassVar
    assert typing.get_args(hints["soft"]) == (bool,)
    assert type(cls.soft) is bool and cls.soft is soft and term.soft is soft
    assert "soft" not in {f.name for f in dataclasses.fields(cls)}  # not per instance


# --------------------------------------------------------------------------- the problem
def _cost_value(term, ev: Evaluation, data: StepData) -> float:
    """Each cost's value computed here from its equation (eq. 6 and its remarks)."""
    e = ev.uv_px - data.target_px
    if isinstance(term, Tracking):  # the table's two: Q, or the identity (no factor)
        W = np.eye(2) if term.L is None else Q
        return float(sum(ej @ W @ ej for ej in e))
    if isinstance(term, Terminal):
        return float(e[-1] @ QT @ e[-1])
    if isinstance(term, CommandPenalty):  # every period of the horizon, its command held
        U = np.repeat(ev.commands, ev.weights.astype(int), axis=0)
        assert U.shape == (len(e), 2)
        return float(sum(u @ R @ u for u in U))
    if isinstance(term, RatePenalty):
        du = np.diff(ev.commands, axis=0, prepend=data.u_prev[None])
        return float(sum(d @ R @ d for d in du))
    if isinstance(term, Smoothing):
        V = ev.theta.reshape(-1, 2)
        return float(RV * np.sum((V[1:] - V[:-1]) ** 2))
    raise AssertionError(f"no equation for {term!r}")


@pytest.mark.parametrize("Nc", NC)
@EXAMPLES
@given(data=st.data())
def test_step_problem_stacks_exactly_the_terms_rows(Nc, data):
    """``linearise``: the cost is the sum of the costs' values; ``r``/``Jr`` the costs'
    rows one under the other; ``g_hard``/``g_soft`` the hard/soft constraints' rows in the
    order given. Any subset of the terms in any order, one term, or none."""
    case, step = data.draw(problems(Nc))
    ev = case.prediction.evaluate(case.theta, True)
    chosen = data.draw(st.lists(st.sampled_from(TERMS), unique=True, max_size=len(TERMS)))
    terms = [_build(t, ev, step) for t in chosen]
    costs = [t for t in terms if hasattr(t, "residuals")]
    rows = [t for t in terms if not hasattr(t, "residuals")]
    problem = StepProblem(case.prediction, costs, rows, step)
    lin = problem.linearise(case.theta, True)
    n = case.theta.size

    def stacked(parts: list[Rows]) -> tuple[np.ndarray, np.ndarray]:
        if not parts:
            return np.zeros(0), np.zeros((0, n))
        return (np.concatenate([p.values for p in parts]),
                np.concatenate([p.jacobian for p in parts]))

    r, Jr = stacked([c.residuals(ev, step, True) for c in costs])
    g_hard, G_hard = stacked([c.rows(ev, step, True) for c in rows if not c.soft])
    g_soft, G_soft = stacked([c.rows(ev, step, True) for c in rows if c.soft])
    for got, want in ((lin.r, r), (lin.Jr, Jr), (lin.g_hard, g_hard), (lin.G_hard, G_hard),
                      (lin.g_soft, g_soft), (lin.G_soft, G_soft)):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-12)
    expected_cost = sum(_cost_value(c, ev, step) for c in costs)
    assert lin.cost == pytest.approx(expected_cost, rel=1e-11, abs=1e-12)
    assert lin.cost == pytest.approx(float(r @ r), rel=1e-12, abs=1e-12)
    assert lin.hard_violation == pytest.approx(max([0.0, *g_hard.tolist()]), abs=1e-12)
    assert lin.soft_violation == pytest.approx(max([0.0, *g_soft.tolist()]), abs=1e-12)
    np.testing.assert_array_equal(lin.evaluation.uv_px, ev.uv_px)
    # values only: the same numbers, no Jacobians
    only = problem.linearise(case.theta, False)
    assert only.Jr is None and only.G_hard is None and only.G_soft is None
    np.testing.assert_allclose(only.r, r, rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(only.g_hard, g_hard, rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(only.g_soft, g_soft, rtol=1e-13, atol=1e-12)


# --------------------------------------------------------------------------- the options
@settings(max_examples=30, deadline=None)
@given(weighted=st.booleans(), penalty=st.sampled_from([None, *InputPenalty]),
       terminal=st.booleans())
def test_costs_for_picks_the_terms_the_weights_ask_for(weighted, penalty, terminal):
    weights = CostWeights(Q=Q if weighted else None, R=None if penalty is None else R,
                          penalty_on=penalty or InputPenalty.DELTA_U,
                          Q_terminal=QT if terminal else None)
    terms = costs_for(weights)
    expected = [Tracking]
    if penalty is InputPenalty.U:
        expected.append(CommandPenalty)
    elif penalty is InputPenalty.DELTA_U:
        expected.append(RatePenalty)
    if terminal:
        expected.append(Terminal)
    assert [type(t) for t in terms] == expected
    # each weight is the one given: L'L reproduces it (Q = I needs no factor)
    tracking = terms[0]
    if weighted:
        np.testing.assert_allclose(tracking.L.T @ tracking.L, Q, rtol=1e-14, atol=1e-14)
    else:
        assert tracking.L is None
    for t in terms[1:]:
        np.testing.assert_allclose(t.L.T @ t.L, QT if isinstance(t, Terminal) else R,
                                   rtol=1e-14, atol=1e-14)


_AREAS = (Circle([100.0, 80.0], 12.0), Ellipse([300.0, 200.0], [20.0, 8.0], 0.3),
          ConvexPolygon([[10.0, 10.0], [40.0, 12.0], [30.0, 45.0]]))


@settings(max_examples=40, deadline=None)
@given(u=st.sampled_from(["none", "both", "lower", "upper"]), du=st.booleans(),
       image=st.booleans(), n_areas=st.integers(0, 3), tol=st.booleans(), amplitude=st.booleans())
def test_constraints_for_picks_the_rows_the_limits_ask_for(u, du, image, n_areas, tol, amplitude):
    lo, hi = np.array([-0.5, -4.0]), np.array([0.5, 4.0])
    limits = Limits(u_min=lo if u in ("both", "lower") else None,
                    u_max=hi if u in ("both", "upper") else None,
                    du_min=np.array([-0.1, -INF]) if du else None,
                    du_max=np.array([0.1, 1.0]) if du else None,
                    image_bounds=ImageBounds.image(640, 480, 10.0) if image else None,
                    forbidden=_AREAS[:n_areas], terminal_tol_px=2.5 if tol else None)
    rows = constraints_for(limits, amplitude=amplitude)
    expected = ([Amplitude] if amplitude and u != "none" else []) + ([Rate] if du else []) \
        + ([ImageBox] if image else []) + [Forbidden] * n_areas + ([TerminalBox] if tol else [])
    assert [type(r) for r in rows] == expected
    by_type = {type(r): r for r in rows}
    if Amplitude in by_type:  # a missing side is unbounded: its rows are never active
        a = by_type[Amplitude]
        np.testing.assert_array_equal(a.lo[0] <= -BIG_ROW, u == "upper")
        np.testing.assert_array_equal(a.hi[0] >= BIG_ROW, u == "lower")
        if u != "upper":
            np.testing.assert_array_equal(a.lo, lo)
    if Rate in by_type:
        r = by_type[Rate]
        assert r.lo[0] == -0.1 and r.lo[1] <= -BIG_ROW and np.array_equal(r.hi, [0.1, 1.0])
    if ImageBox in by_type:
        np.testing.assert_array_equal(by_type[ImageBox].lo, [10.0, 10.0])
        np.testing.assert_array_equal(by_type[ImageBox].hi, [630.0, 470.0])
    assert [r.area for r in rows if isinstance(r, Forbidden)] == list(_AREAS[:n_areas])
    if tol:
        np.testing.assert_array_equal(by_type[TerminalBox].tol, [2.5, 2.5])


@pytest.mark.parametrize("Nc", NC)
@pytest.mark.parametrize("name", sorted(MODELS))
def test_terms_for_adds_the_models_own_terms(name, Nc):
    """The options' terms first, then the model's own; the amplitude rows are left out
    exactly when the model's commands cannot leave the bounds."""
    cfg = config(Np=8, Nc=Nc, model=MODELS[name],
                 cost=CostWeights(Q=Q, R=R, penalty_on=InputPenalty.DELTA_U),
                 limits=Limits(du_min=np.array([-0.2, -1.0]), du_max=np.array([0.2, 1.0]),
                               terminal_tol_px=2.0))
    predictor = cfg.model.build(typical_camera(), cfg.horizon, cfg.limits)
    costs, rows = terms_for(cfg, predictor)
    n_options = len(costs_for(cfg.cost))
    assert [type(c) for c in costs[:n_options]] == [type(c) for c in costs_for(cfg.cost)]
    assert [type(c) for c in costs[n_options:]] == [type(c) for c in predictor.costs()]
    own = predictor.constraints(cfg.limits)
    assert [type(r) for r in rows[len(rows) - len(own):]] == [type(r) for r in own]
    assert (Amplitude in {type(r) for r in rows}) is (not predictor.bounds_amplitude)
    assert {Rate, TerminalBox} <= {type(r) for r in rows}
    if type(cfg.model).name == "flat":  # the V smoothing between free moves, the arcs' ends
        assert (Smoothing in {type(c) for c in costs}) is (Nc > 1)
        assert TurnRateEnd in {type(r) for r in rows}
    if predictor.bounds_amplitude:
        # the property that lets the amplitude rows go: every decision the model's own rows
        # allow gives commands strictly inside the bounds, still movable (slope > 0)
        box = next(r for r in own if isinstance(r, DecisionBox))
        x = np.array([0.25, 0.35, 1.0])
        prediction = predictor.prepare(StepState(x, predictor.output(x), np.zeros(2),
                                                 np.tile(predictor.output(x), (8, 1))))
        for sign in (-1.0, 1.0):
            theta = np.full(2 * Nc, sign * box.limit)
            ev = prediction.evaluate(theta, True)
            assert np.all(box.rows(ev, None, False).values <= 0.0)
            assert np.all(ev.commands > cfg.limits.u_min) and np.all(ev.commands < cfg.limits.u_max)
            assert np.all(np.einsum("jaja->ja", ev.dcommands.reshape(Nc, 2, Nc, 2)) > 0)


# --------------------------------------------------------------------------- the equations
@pytest.mark.parametrize("Nc", NC)
@EXAMPLES
@given(data=st.data())
def test_constraint_rows_are_their_equations(Nc, data):
    """Each constraint's rows computed here: boxes as ``x - hi`` then ``lo - x``; a
    forbidden circle ``radius - distance``; an ellipse and a polygon positive exactly
    inside; the image box non-positive exactly for the points inside it."""
    case, step = data.draw(problems(Nc))
    ev = case.prediction.evaluate(case.theta, False)
    proc = ev.uv_px + step.disturbance_px
    circle, ellipse, polygon = _areas(proc)
    # circle: radius - distance from the centre
    g = Forbidden(circle).rows(ev, step, False).values
    np.testing.assert_allclose(g, circle.radius_px - np.linalg.norm(proc - circle.center_px, axis=1),
                               rtol=0, atol=1e-9)
    assert g[0] > 0  # the first point is inside it
    # ellipse: inside iff (q_a / a)^2 + (q_b / b)^2 < 1 in the ellipse's axes
    g = Forbidden(ellipse).rows(ev, step, False).values
    c, s = np.cos(ellipse.angle_rad), np.sin(ellipse.angle_rad)
    q = (proc - ellipse.center_px) @ np.array([[c, -s], [s, c]])
    inside = np.sum((q / ellipse.axes_px) ** 2, axis=1) < 1.0
    np.testing.assert_array_equal(g > 0, inside)
    # polygon: inside iff on the inner side of every edge; inside, the row is the distance
    # to the nearest edge's line
    g = Forbidden(polygon).rows(ev, step, False).values
    V = polygon.vertices_px
    E = np.roll(V, -1, axis=0) - V
    cross = E[None, :, 0] * (proc[:, None, 1] - V[None, :, 1]) \
        - E[None, :, 1] * (proc[:, None, 0] - V[None, :, 0])  # > 0: left of the edge (CCW)
    area2 = np.sum(V[:, 0] * np.roll(V[:, 1], -1) - np.roll(V[:, 0], -1) * V[:, 1])
    inner = cross * np.sign(area2) / np.linalg.norm(E, axis=1)[None]
    inside = np.all(inner > 0, axis=1)
    np.testing.assert_array_equal(g > 0, inside)
    np.testing.assert_allclose(g[inside], inner[inside].min(axis=1), rtol=0, atol=1e-9)
    # image box: the rows of a point are all <= 0 exactly when it is inside
    bounds = _image_bounds(proc)
    g = ImageBox(bounds).rows(ev, step, False).values
    np.testing.assert_allclose(g, np.concatenate(((proc - bounds.upper).ravel(),
                                                  (bounds.lower - proc).ravel())), rtol=0, atol=0)
    per_point = np.concatenate((g[:proc.size].reshape(-1, 2), g[proc.size:].reshape(-1, 2)), axis=1)
    within = np.all((proc >= bounds.lower) & (proc <= bounds.upper), axis=1)
    np.testing.assert_array_equal(np.all(per_point <= 0, axis=1), within)
    assert not np.all(within)  # the box is left on two sides
    # terminal box: every row <= 0 exactly when |e_Np|_inf <= tol
    e = ev.uv_px[-1] - step.target_px[-1]  # the model's error (the target is r - d)
    for tol in (0.5 * np.abs(e).max() + 1e-9, 2.0 * np.abs(e).max() + 1e-9):
        g = TerminalBox(tol).rows(ev, step, False).values
        np.testing.assert_allclose(g, np.concatenate((e - tol, -tol - e)), rtol=0, atol=1e-9)
        assert (g.max() <= 0) is (np.abs(e).max() <= tol)
    # actuator boxes, from the commands and their increments
    u = ev.commands
    du = np.diff(u, axis=0, prepend=step.u_prev[None])
    lo, hi = np.array([-0.3, -4.0]), np.array([0.2, 4.0])
    np.testing.assert_allclose(Amplitude(lo, hi).rows(ev, step, False).values,
                               np.concatenate(((u - hi).ravel(), (lo - u).ravel())), rtol=0, atol=0)
    np.testing.assert_allclose(Rate(-hi, hi).rows(ev, step, False).values,
                               np.concatenate(((du - hi).ravel(), (-hi - du).ravel())),
                               rtol=0, atol=1e-15)
    theta = ev.theta
    np.testing.assert_allclose(DecisionBox(2.0).rows(ev, step, False).values,
                               np.concatenate((theta - 2.0, -2.0 - theta)), rtol=0, atol=0)
    g = TurnRateEnd(-1.0, 3.0).rows(ev, step, False).values
    if ev.turn_end is None:
        assert g.shape == (0,)
    else:
        np.testing.assert_allclose(g, np.concatenate((ev.turn_end - 3.0, -1.0 - ev.turn_end)),
                                   rtol=0, atol=0)


@pytest.mark.parametrize("Nc", NC)
@EXAMPLES
@given(data=st.data())
def test_cost_values_are_their_equations(Nc, data):
    """|r|^2 of each cost against its sum computed directly: tracking sum_j e_j' Q e_j,
    terminal e_Np' Q_T e_Np, command penalty sum_j n_j u_j' R u_j, rate penalty
    sum_j du_j' R du_j, smoothing RV sum |V_j - V_{j-1}|^2."""
    case, step = data.draw(problems(Nc))
    ev = case.prediction.evaluate(case.theta, False)
    for term_id, factory in COSTS.items():
        term = factory(ev, step)
        r = term.residuals(ev, step, False).values
        assert float(r @ r) == pytest.approx(_cost_value(term, ev, step), rel=1e-12, abs=1e-12), term_id
    # the data's target is the model's (r_j - d_j): the tracking error is y_m(j) - target_j
    e = ev.uv_px - step.target_px
    r = Tracking(np.eye(2)).residuals(ev, step, False).values
    np.testing.assert_allclose(r, e.ravel(), rtol=0, atol=0)
