"""Campaigns on Dask: the same rows as the process pool; and the summary of a results table.

The Dask tests are skipped only where ``distributed`` (the ``cluster`` extra) is missing.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from flatvpc.report.campaign.command import run_campaign
from flatvpc.report.campaign.executors import PoolExecutor
from flatvpc.report.campaign.results import is_timing, read_results, to_table
from flatvpc.report.campaign.runs import RunSpec, execute, failed_row, identity, plan
from flatvpc.report.campaign.spec import load_campaign
from flatvpc.report.campaign.summary import SUCCESS_PX, write_summary

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------------------
# The summary of a synthetic table


SYNTHETIC = """
name = "synthetic"
base = "exp2"
samples = {samples}
seed = 7
controllers = ["flat", "nonlinear"]

[[vary]]
key = "model_error.intrinsics_rel"
uniform = [-0.3, 0.3]
[[vary]]
key = "robot.theta0_deg"
uniform = [-180.0, 180.0]
{grid}
"""
GRID_NC = """
[[grid]]
key = "controller.Nc"
values = [1, 2]
"""


def _synthetic_table(tmp_path: Path, samples: int = 20, grid: str = GRID_NC):
    """The planned runs of a campaign (two controllers; a list-valued varied key, a scalar
    one and a grid key) with made-up metrics: some faults, and one failed run per controller
    (no metrics, null there)."""
    path = tmp_path / f"synthetic-{samples}-{len(grid)}.toml"
    path.write_text(SYNTHETIC.format(samples=samples, grid=grid))
    campaign = load_campaign(path)
    rng = np.random.default_rng(3)
    rows = []
    last = {c: max(r.index for r in plan(campaign) if r.controller == c) for c in campaign.controllers}
    for run in plan(campaign):
        rel = run.values["model_error.intrinsics_rel"]
        scale = 2.0 if run.controller == "flat" else 4.0
        err = float(scale * (1 + 10 * np.max(np.abs(rel))) * rng.uniform(0.3, 1.2))
        row = {**identity(run), "status": "fault" if run.index % 13 == 5 else "completed",
               "error": None, "wall_s": 0.5}
        if run.index == last[run.controller]:
            rows.append(failed_row(run, "ValueError: boom"))
            continue
        row.update({"max_px_after_transient": err, "rms_px_after_transient": err / 3,
                    "violations_forbidden": int(run.controller == "nonlinear" and run.draw % 4 == 0),
                    "violations_actuator": 0, "not_converged_steps": run.index % 3,
                    "solve_ms_median": 1.5})
        rows.append(row)
    return to_table(rows, campaign), campaign


def _table_rows(markdown: str, section: str) -> list[dict[str, str]]:
    """The rows of the first table after the heading ``section``, as header -> cell."""
    lines = markdown.splitlines()
    table: list[list[str]] = []
    for line in lines[lines.index(section) + 1:]:
        if line.startswith("|"):
            table.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif table:
            break
    head, rule, *body = table
    assert all(c.startswith("---") for c in rule)
    return [dict(zip(head, row, strict=True)) for row in body]


def test_summary_has_one_row_per_controller_with_its_success_rate(tmp_path):
    table, campaign = _synthetic_table(tmp_path)
    path = write_summary(table, campaign, tmp_path)
    assert path == tmp_path / "summary.md"
    text = path.read_text()
    rows = _table_rows(text, "## Per controller")
    assert [r["controller"] for r in rows] == ["`flat`", "`nonlinear`"]
    d = table.to_pydict()
    for r in rows:
        name = r["controller"].strip("`")
        mine = [i for i, c in enumerate(d["controller"]) if c == name]
        done = [i for i in mine if d["status"][i] == "completed"]
        ok = [i for i in done if d["max_px_after_transient"][i] < SUCCESS_PX]
        assert 0 < len(ok) < len(done) < len(mine)  # the rate is neither 0 nor 1
        assert r["runs"] == str(len(mine))
        m = re.fullmatch(r"([\d.]+) % \((\d+)/(\d+)\)", r["success (< 5 px)"])
        assert m, r
        assert (int(m.group(2)), int(m.group(3))) == (len(ok), len(done))
        assert float(m.group(1)) == pytest.approx(100 * len(ok) / len(done), abs=0.05)
        errs = [d["max_px_after_transient"][i] for i in done]
        assert float(r["median px"]) == pytest.approx(float(np.median(errs)), abs=0.006)
        assert float(r["p90 px"]) == pytest.approx(float(np.percentile(errs, 90)), abs=0.006)
        assert float(r["max px"]) == pytest.approx(max(errs), abs=0.006)
        forb = sum(d["violations_forbidden"][i] or 0 for i in mine)
        assert r["violations: forbidden"] == str(forb)
        assert forb > 0 if name == "nonlinear" else forb == 0
        assert r["not converged steps"] == str(sum(d["not_converged_steps"][i] or 0 for i in mine))
        assert r["faults"] == str(sum(d["status"][i] == "fault" for i in mine))
        assert r["failed"] == "1"
    grid_rows = _table_rows(text, "## Per controller and `controller.Nc`")
    assert [(r["`controller.Nc`"], r["controller"]) for r in grid_rows] == [
        ("1", "`flat`"), ("2", "`flat`"), ("1", "`nonlinear`"), ("2", "`nonlinear`")]
    assert sum(int(r["runs"]) for r in grid_rows) == table.num_rows
    for c in ("flat", "nonlinear"):
        failed = [rid for rid, st in zip(d["run_id"], d["status"], strict=True)
                  if st == "failed" and rid.endswith(c)]
        assert len(failed) == 1 and f"`{failed[0]}`: ValueError: boom" in text


def test_an_unset_grid_value_is_one_level_of_its_own(tmp_path):
    """``"unset"`` leaves null in its column: all those runs are one level, named unset."""
    grid = '[[grid]]\nkey = "controller.disturbance_rate_gain"\nvalues = [0.2, "unset", 0.5]\n'
    table, campaign = _synthetic_table(tmp_path, samples=4, grid=grid)
    assert table.column("controller_disturbance_rate_gain").null_count == table.num_rows // 3
    text = write_summary(table, campaign, tmp_path).read_text()
    rows = _table_rows(text, "## Per controller and `controller.disturbance_rate_gain`")
    assert [(r["`controller.disturbance_rate_gain`"], r["controller"], r["runs"]) for r in rows] == [
        (level, f"`{c}`", "4") for c in ("flat", "nonlinear") for level in ("unset", "0.2", "0.5")]
    assert (tmp_path / "figures" / "max_px_after_transient_vs_controller_disturbance_rate_gain.png"
            ).is_file()


def test_summary_figures_are_valid_pngs_for_every_key_and_metric(tmp_path):
    from PIL import Image

    table, campaign = _synthetic_table(tmp_path)
    text = write_summary(table, campaign, tmp_path).read_text()
    figures = sorted((tmp_path / "figures").iterdir())
    names = {p.name for p in figures}
    for key in ("model_error_intrinsics_rel", "robot_theta0_deg", "controller_Nc"):
        for metric in ("max_px_after_transient", "rms_px_after_transient", "violations_forbidden"):
            assert f"{metric}_vs_{key}.png" in names
    assert len(figures) == 9  # no partial files left behind
    for p in figures:
        assert p.read_bytes()[:8] == PNG_SIGNATURE
        with Image.open(p) as im:
            im.verify()
        with Image.open(p) as im:
            assert im.size[0] > 300 and im.size[1] > 200
        assert f"(figures/{p.name})" in text


def test_summary_of_an_empty_table_and_of_all_failed_runs(tmp_path):
    table, campaign = _synthetic_table(tmp_path, samples=1)
    failed = table.set_column(table.column_names.index("status"), "status",
                              pa.array(["failed"] * table.num_rows))
    text = write_summary(failed, campaign, tmp_path / "a").read_text()
    rows = _table_rows(text, "## Per controller")
    assert [r["success (< 5 px)"] for r in rows] == ["n/a (0 completed)"] * 2
    empty = write_summary(table.slice(0, 0), campaign, tmp_path / "b").read_text()
    assert "0 runs" in empty


def test_importing_the_summary_chooses_no_matplotlib_backend():
    code = ("import sys, flatvpc.report.campaign.summary as s; "
            "assert 'matplotlib.pyplot' not in sys.modules; "
            "assert 'matplotlib.backends' not in sys.modules; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"


# ----------------------------------------------------------------------------------------
# Dask and the pool

#: Two controllers, three draws of the calibration error and of the start heading, on
#: exp1 shortened to 2 s (20 steps): six runs.
SMALL = """
name = "dask-small"
base = "exp1"
samples = 3
seed = 11
controllers = ["flat", "nonlinear"]

[set]
duration_s = 2.0
transient_s = 1.0

[[vary]]
key = "model_error.intrinsics_rel"
uniform = [-0.2, 0.2]
[[vary]]
key = "robot.theta0_deg"
uniform = [0.0, 90.0]
"""


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = tmp_path_factory.mktemp("campaign") / "small.toml"
    path.write_text(SMALL)
    return load_campaign(path)


def _needs_distributed():
    return pytest.importorskip("distributed", reason="the Dask tests need the cluster extra "
                               "(pip install 'flatvpc[cluster]')")


def _same(a: object, b: object) -> bool:
    """Equal, NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def _assert_same_rows(a: list[dict], b: list[dict]) -> None:
    """The rows, sorted by run id, equal in every column but the wall-clock ones."""
    a = sorted(a, key=lambda r: r["run_id"])
    b = sorted(b, key=lambda r: r["run_id"])
    assert [r["run_id"] for r in a] == [r["run_id"] for r in b]
    for ra, rb in zip(a, b, strict=True):
        assert set(ra) == set(rb), ra["run_id"]
        for column in ra:
            if is_timing(column):
                continue
            assert _same(ra[column], rb[column]), (ra["run_id"], column, ra[column], rb[column])


def test_a_campaign_on_a_local_dask_cluster_gives_the_pools_rows(small, tmp_path):
    _needs_distributed()
    from flatvpc.report.campaign.dask_executor import DaskExecutor

    runs = plan(small)
    assert len(runs) == 6 and {r.controller for r in runs} == {"flat", "nonlinear"}
    with DaskExecutor("local", 2) as dask:
        assert dask.workers == 2
        on_dask = list(dask.map_unordered(execute, runs))
    pool = PoolExecutor(2)
    try:
        on_pool = list(pool.map_unordered(execute, runs))
    finally:
        pool.close()
    assert [r["status"] for r in on_pool] == ["completed"] * 6, on_pool
    assert all(math.isfinite(r["max_px_after_transient"]) for r in on_pool)
    # the drawn values differ from run to run: the rows compared are not all alike
    assert len({r["robot_theta0_deg"] for r in on_pool}) == 3
    assert len({r["max_px_after_transient"] for r in on_pool}) == 6
    timing = {c for c in on_pool[0] if is_timing(c)}
    assert timing == {"wall_s", "solve_ms_mean", "solve_ms_median", "solve_ms_p95", "solve_ms_max"}
    _assert_same_rows(on_dask, on_pool)


def test_the_campaign_command_on_dask_writes_the_pools_results(small, tmp_path):
    """Through ``run_campaign`` (``--dask local`` against ``--workers 2``): the two
    ``results.parquet`` files hold the same rows, column for column."""
    _needs_distributed()
    a = run_campaign(small, tmp_path / "dask", workers=2, dask="local", progress=False)
    b = run_campaign(small, tmp_path / "pool", workers=2, progress=False)
    assert (a.ran, a.completed, a.workers) == (6, 6, 2)
    assert (b.ran, b.completed) == (6, 6)
    ta, tb = read_results(a.out), read_results(b.out)
    assert ta.column_names == tb.column_names
    assert ta.schema.equals(tb.schema, check_metadata=True)
    _assert_same_rows(ta.to_pylist(), tb.to_pylist())
    for out in (a.out, b.out):
        assert (out / "summary.md").is_file()
    again = run_campaign(small, tmp_path / "dask", workers=2, dask="local", progress=False)
    assert (again.skipped, again.ran) == (6, 0)  # resumed: nothing to run, no cluster started


def _not_a_run_function(run: RunSpec) -> dict:
    raise RuntimeError(f"no run here ({run.run_id})")


def test_a_task_that_fails_on_the_cluster_is_a_failed_row(small):
    _needs_distributed()
    from flatvpc.report.campaign.dask_executor import DaskExecutor

    runs = plan(small)[:3]
    with DaskExecutor("local", 1) as dask:
        rows = list(dask.map_unordered(_not_a_run_function, runs))
    assert sorted(r["run_id"] for r in rows) == [r.run_id for r in runs]
    for r in rows:
        assert r["status"] == "failed"
        assert r["error"] == f"RuntimeError: no run here ({r['run_id']})"


def test_leaving_the_rows_early_cancels_the_runs_not_done(small):
    _needs_distributed()
    import time

    from flatvpc.report.campaign.dask_executor import DaskExecutor

    runs = plan(small)
    with DaskExecutor("local", 1) as dask:
        rows = dask.map_unordered(execute, runs)
        first = next(rows)
        assert first["run_id"] in {r.run_id for r in runs}
        rows.close()
        deadline = time.monotonic() + 10
        while dask._client.futures and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not dask._client.futures  # nothing left held on the cluster
        assert list(dask.map_unordered(execute, [])) == []


def test_the_runs_are_sent_in_batches_of_a_bounded_window(small, monkeypatch):
    _needs_distributed()
    from flatvpc.report.campaign import dask_executor

    monkeypatch.setattr(dask_executor, "MIN_IN_FLIGHT", 4)
    monkeypatch.setattr(dask_executor, "IN_FLIGHT_PER_WORKER", 1)
    runs = plan(small) * 3  # 18 runs (ids repeat: the identity rows are compared as a multiset)
    with dask_executor.DaskExecutor("local", 1) as dask:
        sizes: list[int] = []
        real_map = dask._client.map

        def recording_map(fn, batch, **kw):
            sizes.append(len(batch))
            assert kw.get("pure") is False
            return real_map(fn, batch, **kw)

        monkeypatch.setattr(dask._client, "map", recording_map)
        rows = list(dask.map_unordered(identity, iter(runs)))
    assert sorted(r["run_id"] for r in rows) == sorted(r.run_id for r in runs)
    assert rows[0] == identity(next(r for r in runs if r.run_id == rows[0]["run_id"]))
    assert sum(sizes) == 18 and sizes[0] == 4 and max(sizes) <= 4 and len(sizes) > 4


def test_without_distributed_the_error_names_the_cluster_extra(monkeypatch):
    from flatvpc.report.campaign import dask_executor

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(ModuleNotFoundError, match=r'pip install "flatvpc\[cluster\]"') as info:
        dask_executor.DaskExecutor("local", 2)
    assert info.value.name == "distributed"


def test_a_bad_address_or_worker_count_is_refused_before_connecting():
    _needs_distributed()
    from flatvpc.report.campaign.dask_executor import DaskExecutor

    for address in ("", "  "):
        with pytest.raises(ValueError, match="--dask"):
            DaskExecutor(address, 2)
    for workers in (0, -1, True, 1.5):
        with pytest.raises(ValueError, match="--workers"):
            DaskExecutor("local", workers)


# ----------------------------------------------------------------------------------------
# --dask at an address with no scheduler behind it (issue 23): bounded, one line naming it


def _fake_server(kind: str) -> int:
    """A local TCP server on a free port that is not a Dask scheduler: ``silent`` accepts
    and never answers, ``ssh`` sends an SSH banner, ``http`` answers 400 and closes;
    ``closed``: a port nothing listens on."""
    import socket
    import threading

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = int(sock.getsockname()[1])
    if kind == "closed":
        sock.close()
        return port
    sock.listen(8)
    held = []

    def serve() -> None:
        while True:
            conn, _ = sock.accept()
            held.append(conn)
            if kind == "ssh":
                conn.sendall(b"SSH-2.0-OpenSSH_9.6p1 Ubuntu-3ubuntu13\r\n")
            elif kind == "http":
                conn.recv(65536)
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
                conn.close()

    threading.Thread(target=serve, daemon=True).start()
    return port


@pytest.mark.parametrize("kind", ["silent", "ssh", "http", "closed", "no port"])
def test_dask_at_an_address_with_no_scheduler_ends_in_seconds_naming_dask(kind, monkeypatch):
    _needs_distributed()
    import threading
    import time

    from flatvpc.cli_common import UserError
    from flatvpc.report.campaign import dask_executor
    from flatvpc.report.campaign.command import make_executor

    monkeypatch.setattr(dask_executor, "CONNECT_TIMEOUT_S", 2.0, raising=False)
    monkeypatch.setattr(dask_executor, "HANDSHAKE_TIMEOUT_S", 1.0, raising=False)
    address = "127.0.0.1" if kind == "no port" else f"tcp://127.0.0.1:{_fake_server(kind)}"
    outcome: list[BaseException | object] = []

    def connect() -> None:
        try:
            outcome.append(make_executor(None, address))
        except BaseException as exc:  # the outcome is what is tested
            outcome.append(exc)

    t0 = time.monotonic()
    worker = threading.Thread(target=connect, daemon=True)
    worker.start()
    worker.join(20.0)
    assert not worker.is_alive(), f"--dask {address} ({kind}) still waiting after 20 s"
    assert time.monotonic() - t0 < 10.0
    error = outcome[0]
    assert isinstance(error, UserError), repr(error)
    message = str(error)
    assert message.startswith(f"--dask {address}: ") and "\n" not in message, message
    assert "memory" not in message and "allocate" not in message
    expected = {"silent": "no answer to the handshake within 3 s",
                "ssh": "does not answer as a Dask scheduler", "http": "does not answer as a Dask "
                "scheduler",
                "closed": "nothing listens at 127.0.0.1:", "no port": "no port: give the scheduler"}
    assert expected[kind] in message, message
