"""Metrics and log of a closed-loop run, on hand-made logs with known answers."""

import csv
import json
import math

import numpy as np
import pytest

from flatvpc.control import ImageBounds, Limits, VPCConfig
from flatvpc.control.forbidden import Circle
from flatvpc.control.solver import SolveStatus
from flatvpc.control.vpc import StepResult, StepStatus
from flatvpc.report.metrics import (
    LOG_COLUMNS,
    horizon_columns,
    metrics,
    violations,
    write_log,
    write_metrics,
    write_timing,
)
from flatvpc.sim.closed_loop import ClosedLoopLog

AREA = Circle(np.array([320.0, 140.0]), 45.0)


def result(u, status=StepStatus.OK, solver=SolveStatus.CONVERGED, ms=1.0, iterations=3,
           valid=True, cost=0.0, model_px=(0.0, 0.0)) -> StepResult:
    return StepResult(np.asarray(u, float), status, solver, np.zeros((10, 2)), np.asarray(model_px, float),
                      np.zeros(2), cost, iterations, 0.0, 0.0, ms * 1e-3, valid)


def make_log(u, process_px, reference_px=None, model_px=None, results=None, Te=0.1) -> ClosedLoopLog:
    u = np.asarray(u, float)
    n = len(u)
    p = np.asarray(process_px, float)
    ref = p.copy() if reference_px is None else np.asarray(reference_px, float)
    mod = p.copy() if model_px is None else np.asarray(model_px, float)
    results = results or tuple(result(ui, model_px=mi) for ui, mi in zip(u, mod, strict=True))
    return ClosedLoopLog(np.arange(n) * Te, ref, p, p.copy(), mod, np.zeros((n, 3)), u, u.copy(),
                         tuple(results))


def config(**kw) -> VPCConfig:
    base = {"du_min": [-0.1, -1.0], "du_max": [0.1, 1.0], "image_bounds": ImageBounds.image(640, 480),
            "forbidden": (AREA,)}
    base.update(kw)
    return VPCConfig(limits=Limits(**base))


U = [[0.05, 0.5],   # first command, judged against the rest command (0, 0): within rates
     [0.10, 0.5],
     [0.60, 0.5],   # beyond v_max = 0.5 (actuator) and a jump of +0.5 m/s (rate)
     [0.50, 0.5],   # back: dv = -0.1, exactly at the rate bound
     [0.50, 2.0],   # dw = +1.5 > 1 rad/s (rate)
     [0.50, 2.0]]
P = [[100.0, 100.0],
     [650.0, 200.0],           # beyond the right image border
     [320.0, 140.0 + 40.0],    # 5 px inside the forbidden circle
     [320.0, 140.0 + 44.5],    # 0.5 px inside: within 3 x 0.3 px of noise
     [-1.0, 479.0],            # beyond the left border
     [640.0, 480.0]]           # on the corner: inside the bounds


def test_violations_count_a_synthetic_log():
    log = make_log(U, P)
    assert violations(log, config(), 0.9, (AREA,)) == {
        "actuator": 1, "rate": 2, "image_bounds": 2, "forbidden": 1}
    # no tolerance: the shallow entry counts too
    assert violations(log, config(), 0.0, (AREA,))["forbidden"] == 2
    # no areas given: nothing forbidden
    assert violations(log, config(), 0.0, ())["forbidden"] == 0


def test_violations_without_bounds_are_zero():
    cfg = VPCConfig(limits=Limits(u_min=None, u_max=None))
    assert violations(make_log(U, P), cfg, 0.0, ()) == {
        "actuator": 0, "rate": 0, "image_bounds": 0, "forbidden": 0}


def test_rate_of_the_first_command_is_judged_from_rest():
    log = make_log([[0.2, 0.0], [0.2, 0.0]], [[100, 100], [100, 100]])
    assert violations(log, config(), 0.0, ())["rate"] == 1  # 0 -> 0.2 m/s > 0.1
    assert violations(log, config(du_min=None, du_max=None), 0.0, ())["rate"] == 0


def test_lower_bounds_count():
    log = make_log([[-0.6, 0.0], [-0.6, -4.5]], [[100, 100], [100, 100]])
    v = violations(log, config(du_min=[-1.0, -1.0]), 0.0, ())
    assert v["actuator"] == 2
    assert v["rate"] == 1  # dv = -0.6 is allowed, dw = -4.5 < -1 is not


def test_criterion_and_errors_by_hand():
    p = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 0.0], [1.0, 1.0], [5.0, 5.0]])
    r = np.array([[3.0, 4.0], [10.0, 2.0], [0.0, 0.0], [1.0, 2.0], [5.0, 5.0]])  # errors 5, 2, 0, 1, 0
    mod = r + np.array([[0.0, 0.0], [0.0, 0.0], [30.0, 40.0], [0.0, 0.0], [6.0, 8.0]])  # 0 0 50 0 10
    statuses = [StepStatus.OK, StepStatus.INFEASIBLE, StepStatus.OK, StepStatus.INVALID_MEASUREMENT,
                StepStatus.INFEASIBLE]
    solvers = [SolveStatus.CONVERGED, SolveStatus.MAX_ITER, SolveStatus.CONVERGED,
               SolveStatus.STALLED, SolveStatus.CONVERGED]
    ms = [1.0, 2.0, 3.0, 4.0, 10.0]
    res = [result([0.0, 0.0], s, q, t, iterations=i, valid=s is not StepStatus.INVALID_MEASUREMENT)
           for s, q, t, i in zip(statuses, solvers, ms, [1, 2, 3, 4, 5], strict=True)]
    log = make_log(np.zeros((5, 2)), p, r, mod, res)
    assert log.criterion_px == pytest.approx(math.sqrt(25 + 4 + 0 + 1 + 0), rel=1e-15)
    m = metrics(log, VPCConfig(), "syn", "flat", transient_s=0.2)
    assert m["scenario"] == "syn" and m["controller"] == "flat" and m["steps"] == 5
    assert m["criterion_px"] == pytest.approx(math.sqrt(30.0), rel=1e-15)
    assert m["rms_px"] == pytest.approx(math.sqrt(30.0 / 5), rel=1e-15)
    assert m["max_px"] == pytest.approx(5.0)
    # after 0.2 s: samples k = 2, 3, 4 (errors 0, 1, 0)
    assert m["max_px_after_transient"] == pytest.approx(1.0)
    assert m["rms_px_after_transient"] == pytest.approx(math.sqrt(1.0 / 3), rel=1e-15)
    assert m["model_max_px_after_transient"] == pytest.approx(50.0)
    assert m["model_rms_px_after_transient"] == pytest.approx(math.sqrt(2600.0 / 3), rel=1e-15)
    assert m["infeasible_steps"] == 2
    assert m["not_converged_steps"] == 2
    assert m["invalid_measurements"] == 1
    assert m["mean_iterations"] == pytest.approx(3.0)
    assert m["solve_ms"]["mean"] == pytest.approx(4.0)
    assert m["solve_ms"]["median"] == pytest.approx(3.0)
    assert m["solve_ms"]["max"] == pytest.approx(10.0)
    assert m["solve_ms"]["p95"] == pytest.approx(4.0 + 0.8 * 6.0)  # linear interpolation
    assert m["forbidden_tolerance_px"] == pytest.approx(1e-6)
    assert "max_px_away_from_obstacles" not in m


def test_transient_longer_than_the_run_gives_nan():
    log = make_log(np.zeros((3, 2)), np.zeros((3, 2)) + 100)
    m = metrics(log, VPCConfig(), "s", "flat", transient_s=10.0)
    assert math.isnan(m["max_px_after_transient"]) and math.isnan(m["rms_px_after_transient"])


def test_metrics_near_and_away_from_obstacles():
    # the reference passes through the circle; errors are large only near it
    ref = np.array([[100.0, 300.0], [200.0, 300.0], [320.0, 140.0], [320.0, 200.0], [320.0, 186.0],
                    [500.0, 300.0]])
    err = np.array([[2.0, 0.0], [0.0, 3.0], [0.0, 60.0], [0.0, 25.0], [20.0, 0.0], [0.0, 4.0]])
    log = make_log(np.zeros((6, 2)), ref + err, ref)
    m = metrics(log, config(), "s", "flat", transient_s=0.0, noise_px=0.5)
    # clearances of the reference: >30, >30, -45, 15, 1, >30 -> away: k = 0, 1, 5
    assert m["max_px_away_from_obstacles"] == pytest.approx(4.0)
    assert m["rms_px_away_from_obstacles"] == pytest.approx(math.sqrt((4 + 9 + 16) / 3))
    assert m["max_px_after_transient"] == pytest.approx(60.0)
    # the process point closest to the circle: k = 4 at (340, 186)
    assert m["min_clearance_px"] == pytest.approx(math.hypot(20.0, 46.0) - 45.0, rel=1e-12)
    assert m["forbidden_tolerance_px"] == pytest.approx(1.5 + 1e-6)
    assert m["violations"]["forbidden"] == 0
    # the true areas override the controller's
    m2 = metrics(log, config(), "s", "flat", 0.0, 0.5, forbidden=(Circle(np.array([500.0, 300.0]), 10.0),))
    assert m2["violations"]["forbidden"] == 1
    assert m2["max_px_away_from_obstacles"] == pytest.approx(60.0)  # k = 0 .. 4 are away now
    assert m2["rms_px_away_from_obstacles"] == pytest.approx(math.sqrt((4 + 9 + 3600 + 625 + 400) / 5))


def test_write_metrics_and_log(tmp_path):
    log = make_log(U, P)
    m = metrics(log, config(), "syn", "nonlinear", 0.0, 0.3)
    write_metrics(m, tmp_path / "metrics.json")
    back = json.loads((tmp_path / "metrics.json").read_text())
    assert back["violations"] == {"actuator": 1, "rate": 2, "image_bounds": 2, "forbidden": 1}
    assert back["controller"] == "nonlinear" and back["steps"] == 6
    write_log(log, tmp_path / "log.csv")
    rows = list(csv.reader((tmp_path / "log.csv").open()))
    Np = log.results[0].predicted_uv_px.shape[0]
    assert tuple(rows[0]) == LOG_COLUMNS + horizon_columns(Np)
    assert rows[0][-2:] == [f"pred_u_px_{Np}", f"pred_v_px_{Np}"]
    assert len(rows) == 1 + 6
    col = {name: i for i, name in enumerate(rows[0])}
    for r, res in zip(rows[1:], log.results, strict=True):  # the horizon, point by point
        assert [float(r[col[f"pred_{a}_px_{j + 1}"]]) for j in range(Np) for a in "uv"] == \
            res.predicted_uv_px.reshape(-1).tolist()
    assert [int(r[col["k"]]) for r in rows[1:]] == list(range(6))
    assert [float(r[col["v_mps"]]) for r in rows[1:]] == [u[0] for u in U]
    assert float(rows[2][col["proc_u_px"]]) == 650.0
    assert rows[1][col["status"]] == "ok" and rows[1][col["solver_status"]] == "converged"
    write_timing(log, tmp_path / "timing.csv")
    timing = list(csv.reader((tmp_path / "timing.csv").open()))
    assert timing[0] == ["k", "t_s", "solve_ms"] and len(timing) == 1 + 6
    assert float(timing[1][2]) == pytest.approx(1.0)


def test_the_figures_leave_matplotlibs_backend_and_pyplot_alone(tmp_path):
    """Importing and writing the figures never chooses a backend nor opens pyplot
    figures (a notebook's plots stay as they were); six files are written."""
    import subprocess
    import sys

    code = ("import matplotlib\n"
            "matplotlib.use('svg')\n"
            "import matplotlib.pyplot as plt\n"
            "from dataclasses import replace\n"
            "from pathlib import Path\n"
            "from flatvpc.report.figures import write_figures\n"
            "from flatvpc.sim.runner import simulate\n"
            "from flatvpc.sim.scenario import load_shipped\n"
            "sc = load_shipped('exp3')\n"
            "sc = replace(sc, spec=sc.spec.model_copy(update={'duration_s': 2.0}))\n"
            "log = simulate(sc)\n"
            "paths = write_figures(log, sc.config, sc.true_camera, sc.forbidden, 1.0,\n"
            f"                      Path({str(tmp_path)!r}), 'exp3')\n"
            "assert matplotlib.get_backend() == 'svg', matplotlib.get_backend()\n"
            "assert plt.get_fignums() == []\n"
            "print(len(paths))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "6"
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["commands.png", "cost.png", "floor_path.png", "image_plane.png",
                     "pixel_error.png", "solve_time.png"]
    assert all((tmp_path / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)


def test_the_matrix_metrics_on_a_constructed_log():
    """rms and max after the transient, exits, forbidden steps, the change of w after 5 s and
    the mean v, each known by construction."""
    from flatvpc.report.metrics import dw_rms_radps, mean_v_mps

    n = 80  # 8 s at 0.1 s
    t = np.arange(n) * 0.1
    w = np.where(np.arange(n) % 2 == 0, 0.3, 0.1)   # w alternates: |dw| = 0.2 every period
    w[:50] = np.where(np.arange(50) % 2 == 0, 3.0, -3.0)  # before 5 s: |dw| = 6 (cut off)
    v = np.where(t < 2.0, -0.2, 0.1)                 # backwards in the transient, forwards after
    u = np.column_stack((v, w))
    ref = np.column_stack((np.full(n, 320.0), np.full(n, 400.0)))
    p = ref.copy()
    p[t >= 2.0 - 1e-9, 0] += 3.0                     # 3 px off after the transient
    p[40, 0] += 4.0                                  # one step 7 px off
    p[50] = [700.0, 400.0]                           # one step outside the image (640 px)
    p[60] = [320.0, 150.0]                           # one step inside the disc
    log = make_log(u, p, reference_px=ref)
    m = metrics(log, config(du_min=None, du_max=None), "t", "flat", 2.0)
    # after 2 s: 57 steps 3 px off, one 7 px, one 380 px (the exit), one 250 px (the disc)
    assert m["rms_px_after_transient"] == pytest.approx(
        math.sqrt((57 * 9.0 + 49.0 + 380.0 ** 2 + 250.0 ** 2) / 60))
    assert m["max_px_after_transient"] == pytest.approx(380.0)
    assert m["violations"]["image_bounds"] == 1 and m["violations"]["forbidden"] == 1
    assert m["dw_rms_radps"] == pytest.approx(0.2)
    assert m["mean_v_mps"] == pytest.approx(0.1)
    assert dw_rms_radps(log, after_s=7.8) == pytest.approx(0.2)  # k = 78, 79: one change
    assert math.isnan(dw_rms_radps(log, after_s=7.9))            # one command: no change
    assert mean_v_mps(log, 0.0) == pytest.approx((20 * -0.2 + 60 * 0.1) / 80)
    assert math.isnan(mean_v_mps(log, 9.0))
    back = json.loads(json.dumps(m, allow_nan=False, default=str))  # finite: strict JSON
    assert back["dw_rms_radps"] == pytest.approx(0.2)
