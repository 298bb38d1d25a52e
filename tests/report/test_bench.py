"""``flatvpc bench``: the rows it times and the JSON it writes (the timings themselves are
measured by running it, not asserted here)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flatvpc.cli import main
from flatvpc.report import bench


@pytest.fixture(scope="module")
def rows():
    return bench.run_bench(steps=12, horizons=((10, 1), (10, 3)), reference_solver=True, repeats=2)


def test_rows_cover_every_controller_and_horizon_plus_the_reference(rows):
    labels = [(r.controller, r.Np, r.Nc) for r in rows]
    assert labels == [("flat", 10, 1), ("nonlinear", 10, 1), ("nonlinear-tanh", 10, 1),
                      ("flat", 10, 3), ("nonlinear", 10, 3), ("nonlinear-tanh", 10, 3),
                      ("flat-slsqp", 10, 1), ("nonlinear-slsqp", 10, 1)]
    for r in rows:
        assert r.steps == 12 and r.repeats == 2
        assert 0 < r.median_ms <= r.p95_ms <= r.p99_ms <= r.max_ms
        assert r.mean_ms <= r.max_ms and r.criterion_px > 0
        assert 0 <= r.not_converged <= r.steps and r.mean_iterations >= 1


def test_the_reference_solver_rows_track_like_the_fast_solver(rows):
    """Same problem, same closed loop: SLSQP and the SQP reach the same criterion at Nc = 1."""
    by = {(r.controller, r.Nc): r for r in rows}
    for model in ("flat", "nonlinear"):
        assert by[(f"{model}-slsqp", 1)].criterion_px == pytest.approx(by[(model, 1)].criterion_px,
                                                                       rel=1e-3)


def test_json_has_the_issue_fields(rows, tmp_path):
    path = tmp_path / "b" / "bench.json"
    bench.write_json(rows, path)
    data = json.loads(path.read_text())
    assert isinstance(data["machine"], str) and data["machine"]
    assert len(data["rows"]) == len(rows)
    for row in data["rows"]:
        for key in ("controller", "Np", "Nc", "criterion_px", "mean_ms", "median_ms",
                    "p95_ms", "p99_ms", "max_ms", "steps"):
            assert key in row
        assert np.isfinite(row["median_ms"])


def test_table_has_a_line_per_row(rows):
    lines = bench.table(rows).splitlines()
    assert len(lines) == 2 + len(rows)
    assert lines[2].startswith("| flat | 10 | 1 |") and "12 x 2" in lines[2]


def test_bad_repeats_are_rejected():
    with pytest.raises(ValueError, match="repeats"):
        bench.run_bench(steps=10, repeats=0)


@pytest.mark.parametrize("argv, message", [(["bench", "--steps", "5"], "--steps must be >= 10"),
                                           (["bench", "--repeats", "0"], "--repeats must be >= 1")])
def test_cli_rejects_bad_bench_options_in_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_the_cpu_steal_is_the_stolen_share_of_the_ticks_between_two_readings():
    assert bench.steal_share((10.0, 100.0), (40.0, 400.0)) == pytest.approx(0.1)
    assert bench.steal_share(None, (40.0, 400.0)) is None
    assert bench.steal_share((10.0, 100.0), (10.0, 100.0)) is None  # no time passed
    now = bench.cpu_times()
    if now is not None:  # Linux: steal is one of the ticks
        assert 0.0 <= now[0] <= now[1]
        assert "CPU steal during the run 25%" in bench.describe_run(0.25)
