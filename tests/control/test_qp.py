"""The QP-solver adapters' contract, one test body run over every ``QPSolverKind`` (as an
abstract test case run over each concrete solver): on random strictly convex feasible QPs
the KKT conditions hold, computed here from the problem data and the returned multipliers;
all adapters find the same point, and so does scipy's SLSQP; infeasible problems are not
reported solved; ``QP.check`` names the offending field."""

from __future__ import annotations

import itertools
import sys
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import linprog, minimize

from flatvpc.control.qp import (
    QP,
    QPSolution,
    QPSolver,
    QPSolverKind,
    QPSolverUnavailableError,
    QPStatus,
    qp_solver,
)
from tests.helpers import assert_bad_argument

TOL = 1e-6  # relative agreement asked of every adapter


def _available(kind: QPSolverKind) -> bool:
    try:
        qp_solver(kind)
    except QPSolverUnavailableError:
        return False
    return True


KINDS = [pytest.param(kind, id=kind.value,
                      marks=pytest.mark.skipif(not _available(kind), reason=f"{kind.value} not installed"))
         for kind in QPSolverKind]
AVAILABLE = [kind for kind in QPSolverKind if _available(kind)]


@pytest.fixture(params=KINDS, scope="module")
def solver(request: pytest.FixtureRequest) -> QPSolver:
    """Every adapter in turn: the tests taking ``solver`` are the contract."""
    return qp_solver(request.param)


def random_qp(rng: np.random.Generator, n: int, m: int, free_lower: list[bool], free_upper: list[bool],
              free_rows: float = 0.1, tight: float = 0.2, scale: float = 1.0) -> QP:
    """A strictly convex QP, feasible by construction: ``b = A x_feasible + slack`` with
    ``slack >= 0`` (zero for a fraction ``tight`` of the rows: several rows through one
    point), bounds around ``x_feasible``; the free bounds and a fraction ``free_rows`` of
    ``b`` infinite. ``f`` is large enough that the unconstrained minimum is often outside."""
    M = rng.standard_normal((n, n))
    H = scale * (M @ M.T + 0.1 * np.eye(n))
    f = scale * 5.0 * rng.standard_normal(n)
    x_feasible = rng.standard_normal(n)
    A = rng.standard_normal((m, n))
    slack = np.where(rng.random(m) < tight, 0.0, rng.exponential(1.0, m))
    b = A @ x_feasible + slack
    b[rng.random(m) < free_rows] = np.inf
    x_lower = np.where(free_lower, -np.inf, x_feasible - rng.exponential(1.0, n))
    x_upper = np.where(free_upper, np.inf, x_feasible + rng.exponential(1.0, n))
    return QP(H, f, A, b, x_lower, x_upper).check()


@st.composite
def convex_qps(draw: st.DrawFn) -> QP:
    n = draw(st.integers(1, 8))
    m = draw(st.integers(0, 30))
    free_lower = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    free_upper = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    scale = draw(st.sampled_from([1e-2, 1.0, 1e2]))
    seed = draw(st.integers(0, 2**32 - 1))
    return random_qp(np.random.default_rng(seed), n, m, free_lower, free_upper, scale=scale)


def assert_kkt(qp: QP, sol: QPSolution, tol: float = TOL) -> None:
    """The KKT conditions of ``qp`` at ``sol``, computed from the data: stationarity,
    primal and dual feasibility, complementarity, signs of the bound multipliers."""
    assert sol.status is QPStatus.SOLVED, sol.status
    x, lam, nu = sol.x, sol.row_multipliers, sol.bound_multipliers
    assert x.shape == (qp.n,) and lam.shape == (qp.m,) and nu.shape == (qp.n,)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(lam)) and np.all(np.isfinite(nu))
    Hx, Alam = qp.H @ x, qp.A.T @ lam
    gradient_scale = 1.0 + max(np.abs(v).max(initial=0.0) for v in (Hx, qp.f, Alam, nu))
    stationarity = Hx + qp.f + Alam + nu
    assert np.abs(stationarity).max() <= tol * gradient_scale, stationarity
    # primal feasibility (rows with b = inf are no constraint)
    x_scale = 1.0 + np.abs(x).max()
    rows = np.isfinite(qp.b)
    row_scale = x_scale * (1.0 + np.abs(qp.A).max(axis=1, initial=0.0))
    slack = np.where(rows, qp.b - qp.A @ x, np.inf)
    assert np.all(slack >= -tol * row_scale), slack
    assert np.all(x >= qp.x_lower - tol * x_scale) and np.all(x <= qp.x_upper + tol * x_scale)
    # dual feasibility and complementarity: a row's multiplier is nonnegative, and zero
    # unless the row is active (its product with the slack vanishes)
    multiplier_tol = tol * gradient_scale
    assert np.all(lam >= -multiplier_tol), lam
    assert np.all(lam[~rows] <= multiplier_tol), lam
    assert np.all(lam[rows] * slack[rows] <= tol * gradient_scale * row_scale[rows]), lam * slack
    # bound multipliers: positive only at the upper bound, negative only at the lower one
    # (and zero where that bound is infinite)
    upper_gap, lower_gap = qp.x_upper - x, x - qp.x_lower
    assert np.all(nu[np.isinf(qp.x_upper)] <= multiplier_tol), nu
    assert np.all(nu[np.isinf(qp.x_lower)] >= -multiplier_tol), nu
    upper = np.isfinite(qp.x_upper) & (nu > 0.0)
    lower = np.isfinite(qp.x_lower) & (nu < 0.0)
    assert np.all(nu[upper] * upper_gap[upper] <= tol * gradient_scale * x_scale), (nu, upper_gap)
    assert np.all(-nu[lower] * lower_gap[lower] <= tol * gradient_scale * x_scale), (nu, lower_gap)


def assert_same_x(x: np.ndarray, y: np.ndarray, tol: float = TOL) -> None:
    assert np.abs(x - y).max() <= tol * (1.0 + np.abs(y).max()), (x, y)


# --- the contract: one body per property, run over every adapter ---------------------------

@given(qp=convex_qps())
def test_kkt_conditions_hold_at_the_solution(solver: QPSolver, qp: QP) -> None:
    assert_kkt(qp, solver.solve(qp))


@pytest.mark.parametrize(("n", "m"), [(3, 44), (3, 100), (4, 60)])
def test_typical_controller_sizes(solver: QPSolver, n: int, m: int) -> None:
    """The sizes the SQP meets (3 variables and a slack, tens of rows), several seeds."""
    for seed in range(10):
        qp = random_qp(np.random.default_rng(seed), n, m, [True] * n, [True] * (n - 1) + [False])
        sol = solver.solve(qp)
        assert_kkt(qp, sol)
        assert sol.iterations >= 1


def test_only_bounds(solver: QPSolver) -> None:
    """m = 0 with a diagonal Hessian: the solution is the clipped unconstrained minimum and
    the bound multipliers are the clipped-off gradient."""
    h = np.array([1.0, 2.0, 0.5, 4.0, 3.0])
    f = np.array([-3.0, 4.0, 0.25, -1.0, 0.0])
    lower = np.array([-1.0, -1.0, -np.inf, -np.inf, -2.0])
    upper = np.array([1.0, np.inf, 1.0, np.inf, 2.0])
    qp = QP(np.diag(h), f, np.zeros((0, 5)), np.zeros(0), lower, upper).check()
    sol = solver.solve(qp)
    assert_kkt(qp, sol)
    expected = np.clip(-f / h, lower, upper)
    np.testing.assert_allclose(sol.x, expected, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sol.bound_multipliers, -(h * expected + f), rtol=0, atol=1e-7)
    assert sol.bound_multipliers[0] > 0.0 and sol.bound_multipliers[1] < 0.0  # upper, lower active


def test_no_constraints_at_all(solver: QPSolver) -> None:
    """m = 0 and every bound infinite: the Newton point ``-H^-1 f``."""
    rng = np.random.default_rng(7)
    M = rng.standard_normal((4, 4))
    H = M @ M.T + np.eye(4)
    f = rng.standard_normal(4)
    qp = QP(H, f, np.zeros((0, 4)), np.zeros(0), np.full(4, -np.inf), np.full(4, np.inf)).check()
    sol = solver.solve(qp)
    assert_kkt(qp, sol)
    np.testing.assert_allclose(sol.x, np.linalg.solve(H, -f), rtol=0, atol=1e-8)
    np.testing.assert_allclose(sol.bound_multipliers, 0.0, atol=1e-9)


def test_rows_only(solver: QPSolver) -> None:
    """All bounds infinite, one active row: the projection of the Newton point, by hand."""
    qp = QP(np.eye(2), np.array([-2.0, -2.0]), np.array([[1.0, 1.0]]), np.array([1.0]),
            np.full(2, -np.inf), np.full(2, np.inf)).check()
    sol = solver.solve(qp)
    assert_kkt(qp, sol)
    np.testing.assert_allclose(sol.x, [0.5, 0.5], atol=1e-8)
    np.testing.assert_allclose(sol.row_multipliers, [1.5], atol=1e-7)
    np.testing.assert_allclose(sol.bound_multipliers, 0.0, atol=1e-9)


def test_feasible_problem_with_a_misleading_certificate(solver: QPSolver) -> None:
    """Feasible, yet proxsuite 0.8's own test reads a certificate of infeasibility in its
    iterates (the sign of its lower-bound term): the adapter must not believe it."""
    qp = QP(np.array([[0.4256482858351993]]), np.array([6.913040709989931]),
            np.array([[-1.519366234849682], [0.12016342330057792], [0.10904085180674628]]),
            np.array([-0.18600906378240545, 3.624451910290258, 0.5467422317643471]),
            np.array([0.1308902551092504]), np.array([0.32288478502693807])).check()
    sol = solver.solve(qp)
    assert_kkt(qp, sol)
    np.testing.assert_allclose(sol.x, qp.x_lower, atol=1e-9)  # the lower bound is active
    assert sol.bound_multipliers[0] < 0.0


_FREE = (np.full(2, -np.inf), np.full(2, np.inf))
INFEASIBLE = {
    "rows": QP(np.eye(2), np.ones(2), np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0]), *_FREE),
    "rows-vs-bounds": QP(np.eye(2), np.ones(2), np.array([[1.0, 1.0]]), np.array([-3.0]),
                         np.array([-1.0, -1.0]), np.array([1.0, 1.0])),
    "three-rows": QP(np.eye(2), np.zeros(2), np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]),
                     np.array([0.0, 0.0, -1.0]), *_FREE),
    "crossed-bounds": QP(np.eye(2), np.ones(2), np.zeros((0, 2)), np.zeros(0), np.array([1.0, 0.0]),
                         np.array([0.0, 1.0])),
}




def _sqp_sized_infeasible() -> QP:
    """3 variables, 44 rows, the last variable a slack >= 0: rows drawn around a point with a
    negative slack leave no feasible point (HiGHS confirms it below)."""
    rng = np.random.default_rng(0)
    M = rng.standard_normal((3, 3))
    f = 5.0 * rng.standard_normal(3)
    x0 = rng.standard_normal(3)
    A = rng.standard_normal((44, 3))
    return QP(M @ M.T + 0.1 * np.eye(3), f, A, A @ x0 + rng.exponential(1.0, 44),
              np.array([-np.inf, -np.inf, 0.0]), np.full(3, np.inf))


INFEASIBLE["sqp-sized"] = _sqp_sized_infeasible()


def test_the_infeasible_cases_are_infeasible() -> None:
    for case, qp in INFEASIBLE.items():
        rows = np.isfinite(qp.b)
        lp = linprog(np.zeros(qp.n), A_ub=qp.A[rows], b_ub=qp.b[rows],
                     bounds=np.column_stack((qp.x_lower, qp.x_upper)), method="highs")
        assert lp.status == 2, (case, lp.message)


@pytest.mark.parametrize("case", sorted(INFEASIBLE))
def test_infeasible_is_reported(solver: QPSolver, case: str) -> None:
    sol = solver.solve(INFEASIBLE[case].check())
    assert sol.status is QPStatus.INFEASIBLE, sol.status
    np.testing.assert_array_equal(sol.row_multipliers, 0.0)
    np.testing.assert_array_equal(sol.bound_multipliers, 0.0)


def test_registry_builds_the_adapter_of_each_kind(solver: QPSolver) -> None:
    assert isinstance(solver, QPSolver)
    assert qp_solver(solver.kind).kind is solver.kind
    assert type(qp_solver(solver.kind)) is type(solver)


# --- agreement between adapters, and with an independent reference ------------------------

@pytest.mark.skipif(len(AVAILABLE) < 2, reason="one QP solver installed")
@given(qp=convex_qps())
def test_every_adapter_finds_the_same_point(qp: QP) -> None:
    solutions = {kind: qp_solver(kind).solve(qp) for kind in AVAILABLE}
    for a, b in itertools.combinations(AVAILABLE, 2):
        assert_same_x(solutions[a].x, solutions[b].x)


def _slsqp(qp: QP) -> np.ndarray:
    rows = np.isfinite(qp.b)
    A, b = qp.A[rows], qp.b[rows]
    result = minimize(
        lambda x: 0.5 * x @ qp.H @ x + qp.f @ x, np.zeros(qp.n), jac=lambda x: qp.H @ x + qp.f,
        method="SLSQP", bounds=list(zip(qp.x_lower, qp.x_upper, strict=True)),
        constraints=[{"type": "ineq", "fun": lambda x: b - A @ x, "jac": lambda x: -A}],
        options={"ftol": 1e-12, "maxiter": 1000},
    )
    assert result.success, result.message
    x: np.ndarray = result.x
    return x


@pytest.mark.parametrize(("n", "m", "seed"), [(3, 44, 0), (3, 100, 1), (5, 12, 2), (8, 30, 3), (2, 0, 4)])
def test_agrees_with_scipy_slsqp(solver: QPSolver, n: int, m: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    qp = random_qp(rng, n, m, list(rng.random(n) < 0.3), list(rng.random(n) < 0.3), tight=0.0)
    sol = solver.solve(qp)
    assert_kkt(qp, sol)
    assert_same_x(sol.x, _slsqp(qp))


# --- QP.check and the registry -------------------------------------------------------------

def _good() -> dict[str, Any]:
    return {"H": np.eye(3), "f": np.zeros(3), "A": np.ones((2, 3)), "b": np.ones(2),
            "x_lower": np.full(3, -np.inf), "x_upper": np.full(3, np.inf)}


def _checked(**fields: np.ndarray) -> QP:
    return QP(**fields).check()


def test_check_accepts_a_good_qp_and_returns_it() -> None:
    qp = QP(**_good())
    assert qp.check() is qp
    assert (qp.n, qp.m) == (3, 2)
    assert QP(**(_good() | {"A": np.zeros((0, 3)), "b": np.zeros(0)})).check().m == 0


@pytest.mark.parametrize(("field", "value"), [
    ("H", np.eye(2)), ("H", np.ones(3)), ("f", np.zeros((3, 1))), ("A", np.ones((2, 2))),
    ("A", np.ones(3)), ("b", np.ones(3)), ("b", np.ones((2, 1))), ("x_lower", np.zeros(2)),
    ("x_upper", np.zeros(4)), ("H", np.eye(3, dtype=int)),
])
def test_check_names_the_field_of_a_bad_shape(field: str, value: np.ndarray) -> None:
    assert_bad_argument(_checked, _good(), {field: value}, ValueError, f"QP.{field} ")


@pytest.mark.parametrize(("field", "bad"), [
    ("H", np.inf), ("H", np.nan), ("f", np.inf), ("f", np.nan), ("A", -np.inf), ("A", np.nan),
    ("b", np.nan), ("x_lower", np.nan), ("x_upper", np.nan),
])
def test_check_names_the_field_of_a_bad_value(field: str, bad: float) -> None:
    value = _good()[field].astype(float)
    value.flat[0] = bad
    assert_bad_argument(_checked, _good(), {field: value}, ValueError, f"QP.{field} ")


def test_construction_checks_nothing() -> None:
    """Built on every SQP iteration: no validation until ``check()``."""
    qp = QP(**(_good() | {"H": np.eye(2)}))
    with pytest.raises(ValueError, match=r"QP\.H"):
        qp.check()
    assert replace(qp, H=np.eye(3)).check().n == 3


def test_missing_backend_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "proxsuite", None)  # import proxsuite now fails
    with pytest.raises(QPSolverUnavailableError) as exc:
        qp_solver(QPSolverKind.PROXQP)
    assert isinstance(exc.value, ImportError)
    message = str(exc.value)
    assert "\n" not in message
    assert "ProxQP" in message and "pip install 'flatvpc[qp]'" in message, message


def test_registry_refuses_a_string() -> None:
    with pytest.raises(TypeError, match="QPSolverKind"):
        qp_solver("daqp")  # type: ignore[arg-type]
