"""Closed-loop acceptance on the shipped scenarios (Experiments 1-3, Table 1), loop
invariants and determinism."""

import tomllib

import numpy as np
import pytest

from flatvpc.control.vpc import VisualPredictiveController
from flatvpc.models import unicycle
from flatvpc.models.camera import MIN_DEPTH_M
from flatvpc.report.metrics import metrics, write_log
from flatvpc.sim import scenario as S
from flatvpc.sim.closed_loop import reference_rows, run_closed_loop
from flatvpc.sim.process import Process
from flatvpc.sim.runner import simulate


def run(sc: S.Scenario, seed: int | None = None):
    log = simulate(sc, seed)
    m = metrics(log, sc.config, sc.spec.name, sc.config.model.name, sc.spec.transient_s,
                sc.spec.measurement.noise_px, sc.forbidden)
    return log, m


def short(name: str, duration_s: float, **measurement) -> S.Scenario:
    data = tomllib.loads(S.shipped_text(name))
    data["duration_s"] = duration_s
    data.setdefault("measurement", {}).update(measurement)
    return S.build(data, f"{name}-short")


@pytest.fixture(scope="module")
def exp1():
    return run(S.load("exp1"))


def test_exp1_tracks_within_5_px_without_violations(exp1):
    log, m = exp1
    assert m["steps"] == len(log.t_s) == 400
    assert m["max_px_after_transient"] < 5.0
    assert m["violations"]["actuator"] == 0
    assert m["violations"]["rate"] == 0
    assert m["violations"]["image_bounds"] == 0
    assert m["infeasible_steps"] == 0
    # the robot starts off the reference and converges: the transient is where the error is
    assert m["max_px"] > 10.0 > m["max_px_after_transient"]
    assert np.all(np.abs(log.u) <= [0.5 + 1e-9, 4.0 + 1e-9])


def test_exp2_process_tracks_while_the_model_misses_the_reference():
    _, m = run(S.load("exp2"))
    assert m["max_px_after_transient"] < 5.0
    # the miscalibrated internal model's own image trajectory is clearly off the reference
    assert m["model_max_px_after_transient"] > 20.0
    assert m["violations"]["actuator"] == 0


def test_exp3_avoids_the_forbidden_area_and_tracks_elsewhere():
    sc = S.load("exp3")
    log, m = run(sc)
    assert m["violations"]["forbidden"] == 0
    assert m["violations"]["actuator"] == 0
    assert m["max_px_away_from_obstacles"] < 5.0
    assert m["min_clearance_px"] > -m["forbidden_tolerance_px"]
    # the obstacle hides part of the reference: the reference enters it, the robot does not
    (area,) = sc.forbidden
    assert area.clearance(log.reference_px)[0].min() < -10.0  # 15 px deep
    assert m["max_px_after_transient"] > 10.0


@pytest.mark.parametrize("name", ["table1-sim1", "table1-sim2", "table1-sim3"])
def test_table1_flat_criterion_within_20_percent_of_nonlinear(name):
    sc = S.load(name)
    _, flat = run(sc)
    _, nl = run(sc.with_model("nonlinear"))
    assert flat["controller"] == "flat" and nl["controller"] == "nonlinear"
    assert flat["criterion_px"] == pytest.approx(nl["criterion_px"], rel=0.2)
    assert flat["violations"]["actuator"] == nl["violations"]["actuator"] == 0


def test_same_seed_gives_a_byte_identical_log(exp1, tmp_path):
    write_log(exp1[0], tmp_path / "a.csv")
    write_log(simulate(S.load("exp1")), tmp_path / "b.csv")
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def _without_timing(path) -> list[str]:
    lines = path.read_text().splitlines()
    return [line.rsplit(",", 1)[0] for line in lines]  # solve_ms is the last column


def test_same_seed_gives_the_same_log_apart_from_solve_times(exp1, tmp_path):
    write_log(exp1[0], tmp_path / "a.csv")
    write_log(simulate(S.load("exp1")), tmp_path / "b.csv")
    write_log(simulate(S.load("exp1"), seed=2), tmp_path / "c.csv")
    a, b, c = (_without_timing(tmp_path / f) for f in ("a.csv", "b.csv", "c.csv"))
    assert "solve_ms" not in (tmp_path / "a.csv").read_text().splitlines()[0]
    assert len(a) == 401
    assert a == b
    assert a != c
    assert a[0] == c[0] and sum(x != y for x, y in zip(a, c, strict=True)) > 300


def test_different_seed_changes_the_noise_only():
    sc = short("exp1", 3.0)
    a, b = simulate(sc, seed=1), simulate(sc, seed=2)
    assert not np.array_equal(a.measured_px, b.measured_px)
    assert np.array_equal(a.reference_px, b.reference_px)
    assert np.array_equal(a.process_px[0], b.process_px[0])


def test_noise_free_run_is_seed_independent():
    sc = short("exp1", 2.0, noise_px=0.0)
    a, b = simulate(sc, seed=1), simulate(sc, seed=99)
    assert np.array_equal(a.u, b.u) and np.array_equal(a.process_px, b.process_px)


def test_log_invariants_process_integrates_the_executed_commands():
    sc = short("exp1", 3.0)
    log = simulate(sc)
    n = sc.steps
    assert n == 30 and log.u.shape == (n, 2) and log.state_m_rad.shape == (n, 3)
    assert np.allclose(log.t_s, 0.1 * np.arange(n))
    assert np.allclose(log.reference_px, sc.reference(log.t_s))
    assert np.allclose(log.process_px, sc.true_camera.project(log.state_m_rad[:, :2]))
    for k in range(n):
        assert np.array_equal(log.u_executed[k], sc.actuator.executed(log.u[k]))
        if k + 1 < n:
            assert np.array_equal(log.state_m_rad[k + 1],
                                  unicycle.step_exact(log.state_m_rad[k], log.u_executed[k], 0.1))
    # measured = true + noise of 0.3 px
    noise = log.measured_px - log.process_px
    assert np.all(np.abs(noise) < 5 * 0.3) and noise.std() > 0.1
    assert np.allclose(log.error_px, np.linalg.norm(log.reference_px - log.process_px, axis=1))
    assert log.criterion_px == pytest.approx(np.sqrt(np.sum(log.error_px**2)))
    assert log.solve_ms.shape == (n,) and np.all(log.solve_ms > 0)


def test_delayed_process_executes_the_previous_command():
    data = tomllib.loads(S.shipped_text("exp1"))
    data["duration_s"] = 3.0
    data["measurement"]["delay_steps"] = 1
    sc = S.build(data, "delay")
    log = simulate(sc)
    assert np.array_equal(log.u_executed[0], [0.0, 0.0])
    for k in range(1, sc.steps):
        assert np.array_equal(log.u_executed[k], sc.actuator.executed(log.u[k - 1]))


def test_camera_shortcut_equals_an_ideal_process():
    sc = short("exp1", 2.0, noise_px=0.0)
    steps = sc.steps

    def ctrl():
        return VisualPredictiveController(sc.config, sc.model_camera, sc.model_x0_m_rad)

    a = run_closed_loop(ctrl(), sc.true_camera, sc.x0_m_rad, sc.reference, steps)
    b = run_closed_loop(ctrl(), Process(sc.true_camera, sc.x0_m_rad, 0.1), None, sc.reference, steps)
    assert np.array_equal(a.u, b.u) and np.array_equal(a.state_m_rad, b.state_m_rad)
    assert np.array_equal(a.u, a.u_executed)  # no actuator: executed as sent
    seen = []
    run_closed_loop(ctrl(), sc.true_camera, sc.x0_m_rad, sc.reference, 5, on_step=seen.append)
    assert seen == [0, 1, 2, 3, 4]


# ---------------------------------------------------------------- fast paths: the same numbers
def plain_loop(controller, process: Process, reference, steps: int, rng: np.random.Generator):
    """The closed loop one call at a time through the checked entry points (reference at
    each instant, ``depth_m``, ``image_px``, ``measure`` and ``advance`` of lists), as
    ``run_closed_loop`` was written before its fast paths: (columns, step where it ended)."""
    Te, Np = controller.config.Te_s, controller.config.horizon.Np
    cols: dict[str, list] = {k: [] for k in ("ref", "proc", "meas", "model", "x", "u", "ue")}
    executed = None
    for k in range(steps):
        t = k * Te
        if not float(process.camera.depth_m(process.x[:2])) > MIN_DEPTH_M:
            return cols, k
        y_true = process.image_px
        y = process.measurement.measure(y_true.tolist(), rng)
        res = controller.step(y, reference(t + Te * np.arange(1, Np + 1)), executed)
        for key, row in (("ref", reference(t)), ("proc", y_true), ("meas", y),
                         ("model", res.model_uv_px), ("x", process.x.copy()), ("u", res.u)):
            cols[key].append(row)
        cols["ue"].append(process.advance(res.u.tolist()))
        executed = cols["ue"][-1] if process.actuator is not None and not process.delay_steps else None
    return cols, None


def variant(name: str, duration_s: float | None, **changes) -> S.Scenario:
    data = tomllib.loads(S.shipped_text(name))
    if duration_s is not None:
        data["duration_s"] = duration_s
    for table, values in changes.items():
        data.setdefault(table, {}).update(values)
    return S.build(data, f"{name}-variant")


@pytest.mark.parametrize("sc", [
    variant("exp1", 4.0, measurement={"outlier_prob": 0.1, "dropout_prob": 0.1}),
    variant("exp1", 4.0, measurement={"delay_steps": 1, "dropout_prob": 0.1}),
    variant("table1-sim3", 4.0, measurement={"delay_steps": 1}),
    variant("exp1", None, model_error={"roll_deg": 150.0}),  # driven behind the camera
], ids=["actuator-outliers-dropouts", "actuator-delay", "no-actuator-delay", "behind-camera"])
def test_loop_gives_the_numbers_of_the_plain_per_step_loop(sc):
    def parts():
        return (VisualPredictiveController(sc.config, sc.model_camera, sc.model_x0_m_rad),
                Process(sc.true_camera, sc.x0_m_rad, sc.config.Te_s, sc.actuator,
                        sc.measurement, sc.delay_steps), np.random.default_rng(sc.spec.seed))

    controller, process, rng = parts()
    log = run_closed_loop(controller, process, None, sc.reference, sc.steps, rng)
    controller, process, rng = parts()
    cols, ended_at = plain_loop(controller, process, sc.reference, sc.steps, rng)
    assert (log.ended_early is None) == (ended_at is None)
    if ended_at is not None:
        assert len(log.t_s) == ended_at and f"(step {ended_at}," in log.ended_early
    for key, got in (("ref", log.reference_px), ("proc", log.process_px), ("meas", log.measured_px),
                     ("model", log.model_px), ("x", log.state_m_rad), ("u", log.u),
                     ("ue", log.u_executed)):
        assert np.array_equal(got, np.array(cols[key]).reshape(got.shape), equal_nan=True), key


@pytest.mark.parametrize("name", ["exp1", "table1-sim3"])  # periodic; waits at its end
def test_reference_rows_are_the_reference_at_each_instant(name):
    sc = S.load(name)
    Te, Np, steps = 0.1, 10, 1100  # across two blocks; past the end of table1-sim3's path
    rows = list(reference_rows(sc.reference, Te, Np, steps))
    assert len(rows) == steps
    for k, row in enumerate(rows):
        t = k * Te
        assert np.array_equal(row[0], sc.reference(t))
        assert np.array_equal(row[1:], sc.reference(t + Te * np.arange(1, Np + 1)))


def test_loop_arguments_are_checked():
    sc = short("exp1", 1.0)
    ctrl = VisualPredictiveController(sc.config, sc.model_camera, sc.model_x0_m_rad)
    with pytest.raises(ValueError, match="steps"):
        run_closed_loop(ctrl, sc.true_camera, sc.x0_m_rad, sc.reference, -1)
    with pytest.raises(TypeError, match="rng"):
        run_closed_loop(ctrl, sc.true_camera, sc.x0_m_rad, sc.reference, 2, rng=1)
    with pytest.raises(ValueError, match="reference"):
        run_closed_loop(ctrl, sc.true_camera, sc.x0_m_rad, lambda t: np.zeros(3), 2)
