"""Campaigns: the file's schema (one-line errors naming the key), the plan's determinism,
the rows on any executor, failures recorded, resuming, interruptions, the output folder's
rules, and the command line."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tomllib
from collections.abc import Iterable, Iterator
from importlib import resources
from pathlib import Path
from typing import Any

import pytest

pa = pytest.importorskip("pyarrow")

from flatvpc.control.predictors import model_names  # noqa: E402
from flatvpc.realtime.signals import SignalGuard  # noqa: E402
from flatvpc.report.atomic import MARKER, OutputError  # noqa: E402
from flatvpc.report.campaign import command as C  # noqa: E402
from flatvpc.report.campaign import runs as R  # noqa: E402
from flatvpc.report.campaign.command import run_campaign  # noqa: E402
from flatvpc.report.campaign.executors import PoolExecutor, SerialExecutor  # noqa: E402
from flatvpc.report.campaign.results import (  # noqa: E402
    IDENTITY_COLUMNS,
    METRIC_COLUMNS,
    STATUS_COLUMNS,
    comparable,
    read_results,
)
from flatvpc.report.campaign.spec import CampaignError, from_data, load_campaign  # noqa: E402

#: Six short runs: three draws of the start heading and an intrinsic error, two controllers.
TINY = """
name = "tiny"
base = "exp1"
samples = 3
seed = 11
controllers = ["flat", "nonlinear"]

[set]
duration_s = 2.0
transient_s = 1.0

[[vary]]
key = "robot.theta0_deg"
uniform = [0.0, 90.0]

[[vary]]
key = "model_error.intrinsics_rel"
uniform = [[-0.1, 0.1], [-0.1, 0.1], [0.0, 0.0], [0.0, 0.0]]
"""


@pytest.fixture(autouse=True)
def no_summary(monkeypatch):
    """The summary (another module's work, tested there) is left out here: a missing one."""
    monkeypatch.setattr(C, "SUMMARY_MODULE", "flatvpc.report.campaign.no_such_summary")


def write(folder: Path, text: str, name: str = "c.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


@pytest.fixture
def tiny(tmp_path):
    return load_campaign(write(tmp_path, TINY))


def run(campaign, out, executor=None, **kw):
    return run_campaign(campaign, out, progress=False,
                        executor=SerialExecutor() if executor is None else executor, **kw)


# ------------------------------------------------------------------------------ the schema
BAD = [
    ("colour = 1", "c.toml: colour: unknown key"),
    ("samples = 0", "c.toml: samples:"),
    ('controllers = ["flat", "bogus"]', "c.toml: controllers.1: unknown model 'bogus'"),
    ('controllers = ["flat", "flat"]', "listed twice"),
    ('base = "no-such.toml"', "c.toml: base: "),
    ('[[vary]]\nkey = "robot.nope"\nuniform = [0.0, 1.0]',
     "c.toml: vary.0.key: 'robot.nope' is not a scenario key"),
    ('[[vary]]\nkey = "robot theta"\nuniform = [0.0, 1.0]', "c.toml: vary.0.key: must be a dotted"),
    ('[[vary]]\nkey = "robot.theta0_deg"\nuniform = [2.0, 1.0]',
     "c.toml: vary.0.uniform: lo must not exceed hi"),
    ('[[vary]]\nkey = "robot.theta0_deg"\nnormal = [0.0, -1.0]', "c.toml: vary.0.normal:"),
    ('[[vary]]\nkey = "robot.theta0_deg"\nuniform = [0.0, 1.0]\nchoice = [1.0]',
     "c.toml: vary.0: give exactly one of uniform, normal or choice"),
    ('[[vary]]\nkey = "robot.theta0_deg"', "c.toml: vary.0: give exactly one"),
    ('[[vary]]\nkey = "robot.x0_m"\nchoice = [0.1, 0.2]', "c.toml: vary.0.key: 'robot.x0_m' is a list"),
    ('[[vary]]\nkey = "robot.x0_m"\nuniform = [[0.0, 0.1], [0.0, 0.1], [0.0, 0.1]]',
     "c.toml: vary.0.uniform: 3 pairs"),
    ('[[vary]]\nkey = "seed"\nchoice = [1, 2]', "c.toml: vary.0.key: 'seed' cannot be set"),
    ('[[grid]]\nkey = "controller.model"\nvalues = ["flat"]', "'controller.model' cannot be set"),
    ('[[grid]]\nkey = "controller.Nc"\nvalues = [1, "two"]',
     "c.toml: grid.0.values: values must be of one kind"),
    ('[[grid]]\nkey = "robot.theta0_deg"\nvalues = [1.0]\n[[vary]]\nkey = "robot.theta0_deg"\n'
     'uniform = [0.0, 1.0]', "'robot.theta0_deg' is also set by vary.0.key"),
    ('[set]\nrobot.theta0_deg = "north"', "c.toml: set.robot.theta0_deg: exp1.toml: robot.theta0_deg:"),
    ('[set]\ncontroller.flat_tail = "bogus"', "c.toml: set.controller.flat_tail:"),
    # a drawn value outside the scenario's range: named by the campaign key that drew it
    ('samples = 20\n[[vary]]\nkey = "measurement.noise_px"\nuniform = [-1.0, 1.0]',
     "c.toml: vary.0.key: run 0000"),
    ('[[vary]]\nkey = "measurement.noise_px"\nuniform = [-1.0, -0.5]',
     "(measurement.noise_px = -"),
    # valid for the schema, refused when built: the robot starts outside the image
    ('[[grid]]\nkey = "robot.x0_m"\nvalues = [[0.0, 0.3], [5.0, 0.3]]',
     "c.toml: grid.0.key: run 000001-flat (robot.x0_m = [5, 0.3]): robot.x0_m: the robot starts "
     "outside"),
    ('[[grid]]\nkey = "controller.Nc"\nvalues = [1, 50]',
     "c.toml: grid.0.key: run 000001-flat (controller.Nc = 50): controller: Nc (50) must not exceed Np"),
]


@pytest.mark.parametrize(("extra", "expected"), BAD, ids=[b[1][:40] for b in BAD])
def test_a_bad_campaign_is_refused_at_load_in_one_line_naming_the_key(tmp_path, extra, expected):
    top = ['name = "c"', 'base = "exp1"', 'controllers = ["flat"]', "samples = 2"]
    key = extra.split(" = ")[0] if not extra.startswith("[") else None
    text = "\n".join([line for line in top if key is None or not line.startswith(key + " ")]
                     + [extra]) + "\n"
    path = write(tmp_path, text)
    with pytest.raises(CampaignError) as exc:
        load_campaign(path)
    message = str(exc.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ") or message.startswith(str(path)), message
    assert expected.replace("c.toml", str(path)) in message, message


def test_unreadable_and_malformed_files_are_one_line_errors(tmp_path):
    with pytest.raises(CampaignError, match=r"no-such\.toml.*shipped campaigns: calibration-robustness"):
        load_campaign(tmp_path / "no-such.toml")
    bad = write(tmp_path, "name = [")
    with pytest.raises(CampaignError, match="not valid TOML") as exc:
        load_campaign(bad)
    assert "\n" not in str(exc.value)


# ------------------------------------------------------------------------------ the plan
def test_the_plan_is_determined_by_the_seed_and_longer_plans_extend_shorter_ones(tmp_path, tiny):
    again = load_campaign(write(tmp_path, TINY))
    assert R.plan(tiny) == R.plan(again)
    runs = R.plan(tiny)
    assert [r.run_id for r in runs] == ["000000-flat", "000001-nonlinear", "000002-flat",
                                        "000003-nonlinear", "000004-flat", "000005-nonlinear"]
    # the controllers of one drawn scenario share its values and its seed (paired runs)
    assert runs[0].values == runs[1].values and runs[0].seed == runs[1].seed
    assert len({r.seed for r in runs}) == 3
    assert runs[0].scenario["controller"]["model"] == "flat"
    assert runs[1].scenario["controller"]["model"] == "nonlinear"
    assert runs[0].scenario["duration_s"] == 2.0 and runs[0].scenario["seed"] == runs[0].seed
    rel = runs[0].values["model_error.intrinsics_rel"]
    assert len(rel) == 4 and rel[2:] == [0.0, 0.0] and all(-0.1 <= x <= 0.1 for x in rel[:2])
    longer = tiny.with_samples(5)
    assert R.plan(longer)[:6] == runs and longer.spec_hash == tiny.spec_hash
    other = load_campaign(write(tmp_path, TINY.replace("seed = 11", "seed = 12"), "d.toml"))
    assert other.spec_hash != tiny.spec_hash
    assert [r.values for r in R.plan(other)] != [r.values for r in runs]


def test_the_shipped_campaign_plans_exp2_with_and_without_the_disturbance_rate():
    text = resources.files("flatvpc").joinpath("campaigns/calibration-robustness.toml").read_text()
    data = tomllib.loads(text)
    assert data["controllers"] == ["flat", "nonlinear", "ibvs", "flat_feedback"]
    if all(c in model_names() for c in data["controllers"]):
        assert load_campaign("calibration-robustness", samples=1).runs == 8
    data["controllers"] = ["flat", "nonlinear"]
    c = from_data(data, "calibration-robustness.toml", samples=2)
    assert c.value_columns == (*(f"model_error_intrinsics_rel_{i}" for i in range(4)),
                               "robot_theta0_deg", "controller_disturbance_rate_gain")
    runs = R.plan(c)
    assert len(runs) == 2 * 2 * 2
    without, with_rate = runs[0], runs[2]
    assert without.values["controller.disturbance_rate_gain"] is None
    assert "disturbance_rate_gain" not in without.scenario["controller"]  # the schema's default
    assert with_rate.scenario["controller"]["disturbance_rate_gain"] == 0.2
    assert with_rate.values["model_error.intrinsics_rel"] == without.values["model_error.intrinsics_rel"]
    assert all(r.scenario["measurement"]["noise_px"] == 1.0 for r in runs)
    assert all(r.scenario["name"] == "exp2" for r in runs)
    assert all(abs(x) <= 0.3 for r in runs for x in r.values["model_error.intrinsics_rel"])


# ------------------------------------------------------------------------------ the rows
def test_a_row_has_identity_values_metrics_and_status(tiny):
    row = R.execute(R.plan(tiny)[0])
    assert row["status"] == "completed" and row["error"] is None and row["wall_s"] > 0
    assert [k for k in row][:5] == list(IDENTITY_COLUMNS)
    assert row["model_error_intrinsics_rel_3"] == 0.0 and "robot_theta0_deg" in row
    assert {"violations_forbidden", "solve_ms_median", "max_px_after_transient"} <= set(row)
    assert row["step"] in ("compiled", "pure Python")
    assert not {"scenario", "ending", "violations", "solve_ms"} & set(row)


def test_a_run_that_cannot_be_built_or_simulated_is_a_failed_row(tiny, monkeypatch):
    first = R.plan(tiny)[0]
    bad = R.RunSpec(**{**first.__dict__, "scenario": {**first.scenario, "duration_s": -1.0}})
    row = R.execute(bad)
    assert row["status"] == "failed" and row["error"].startswith("exp1.toml: duration_s:")
    monkeypatch.setattr(R, "simulate", lambda *a: (_ for _ in ()).throw(RuntimeError("boom\nat 3")))
    row = R.execute(first)
    assert row["status"] == "failed" and row["error"] == "RuntimeError: boom at 3"


def test_a_failing_run_is_recorded_and_the_campaign_goes_on(tmp_path, tiny, monkeypatch):
    real = R.simulate

    def flaky(scenario, seed=None, on_step=None):
        if scenario.config.model.name == "nonlinear" and seed == R.plan(tiny)[3].seed:
            raise RuntimeError("solver exploded")
        return real(scenario, seed, on_step)

    monkeypatch.setattr(R, "simulate", flaky)
    s = run(tiny, tmp_path / "out")
    assert (s.planned, s.ran, s.completed, s.failed) == (6, 6, 5, 1)
    rows = read_results(tmp_path / "out").to_pylist()
    failed = [r for r in rows if r["status"] == "failed"]
    assert [(r["run_id"], r["error"]) for r in failed] == [("000003-nonlinear",
                                                            "RuntimeError: solver exploded")]
    assert failed[0]["max_px_after_transient"] is None and failed[0]["robot_theta0_deg"] is not None


def test_the_results_have_one_row_per_run_in_a_fixed_order(tmp_path, tiny):
    run(tiny, tmp_path / "out")
    table = read_results(tmp_path / "out")
    names = table.column_names
    values = list(tiny.value_columns)
    assert names[:5] == list(IDENTITY_COLUMNS) and names[5:5 + len(values)] == values
    assert names[5 + len(values):-4] == [m for m, _ in METRIC_COLUMNS]
    assert tuple(names[-4:]) == STATUS_COLUMNS == ("step", "status", "error", "wall_s")
    assert table.column("index").to_pylist() == list(range(6))
    assert table.schema.field("violations_forbidden").type == pa.int64()
    assert table.schema.metadata[b"flatvpc.spec_hash"] == tiny.spec_hash.encode()


class Reversed(SerialExecutor):
    """The runs finish in the reverse order."""

    def map_unordered(self, fn, runs):
        yield from (fn(r) for r in reversed(list(runs)))


def test_the_rows_are_the_same_on_any_executor_and_any_completion_order(tmp_path, tiny):
    serial = run(tiny, tmp_path / "serial")
    pool = PoolExecutor(2)
    try:
        pooled = run(tiny, tmp_path / "pool", executor=pool)
    finally:
        pool.close()
    backwards = run(tiny, tmp_path / "reversed", executor=Reversed())
    assert serial.completed == pooled.completed == backwards.completed == 6
    rows = comparable(read_results(tmp_path / "serial"))
    assert rows == comparable(read_results(tmp_path / "pool"))
    assert rows == comparable(read_results(tmp_path / "reversed"))


def dies_on_run_3(run):
    """A run that kills its worker process (a crash in native code, the OOM killer)."""
    if run.index == 3:
        os._exit(3)
    return R.execute(run)


def test_a_run_that_kills_its_worker_is_failed_and_the_others_complete(tiny):
    pool = PoolExecutor(2)
    try:
        rows = list(pool.map_unordered(dies_on_run_3, R.plan(tiny)))
    finally:
        pool.close()
    by_id = {r["run_id"]: r for r in rows}
    assert sorted(by_id) == [r.run_id for r in R.plan(tiny)]
    assert by_id["000003-nonlinear"]["status"] == "failed"
    assert "worker process running it died" in by_id["000003-nonlinear"]["error"]
    others = [r for k, r in by_id.items() if k != "000003-nonlinear"]
    assert all(r["status"] == "completed" for r in others)  # those in flight with it went again


def cannot_start():
    raise ImportError("a module the runs need is missing on this worker")


def test_workers_that_cannot_start_are_an_error_not_a_campaign_of_failed_runs(tiny, monkeypatch):
    from flatvpc.report.campaign import executors

    monkeypatch.setattr(executors, "_worker_init", cannot_start)
    pool = PoolExecutor(1)
    try:
        with pytest.raises(RuntimeError, match="worker processes die as they start"):
            list(pool.map_unordered(R.execute, R.plan(tiny)))
    finally:
        pool.close()


# ------------------------------------------------------------------------------ resuming
def test_a_second_run_skips_everything_and_leaves_the_file_as_it_was(tmp_path, tiny):
    out = tmp_path / "out"
    run(tiny, out)
    before = (out / "results.parquet").read_bytes()

    class Refuses(SerialExecutor):
        def map_unordered(self, fn, runs):
            raise AssertionError("nothing should run")

    s = run(tiny, out, executor=Refuses())
    assert (s.skipped, s.ran, s.completed) == (6, 0, 6)
    assert (out / "results.parquet").read_bytes() == before


class StopsAfter(SerialExecutor):
    """Yields ``n`` rows, then interrupts: by KeyboardInterrupt, or by a real SIGINT."""

    def __init__(self, n: int, real_signal: bool = False) -> None:
        self.n, self.real_signal = n, real_signal

    def map_unordered(self, fn, runs: Iterable[Any]) -> Iterator[dict]:
        for k, r in enumerate(runs):
            if k == self.n:
                if self.real_signal:
                    os.kill(os.getpid(), signal.SIGINT)  # the guard raises here
                raise KeyboardInterrupt
            yield fn(r)


@pytest.mark.parametrize("real_signal", [False, True], ids=["KeyboardInterrupt", "SIGINT"])
def test_an_interrupted_campaign_resumes_to_the_same_rows(tmp_path, tiny, real_signal):
    whole = tmp_path / "whole"
    run(tiny, whole)
    out = tmp_path / "out"
    with SignalGuard() as guard:
        s = run(tiny, out, executor=StopsAfter(2, real_signal), guard=guard)
    assert s.interrupted is not None and s.interrupted.exit_code == 130
    assert (s.ran, s.summary) == (2, None)
    assert read_results(out).num_rows == 2  # what finished was flushed
    s = run(tiny, out, executor=Reversed())
    assert (s.skipped, s.ran, s.interrupted) == (2, 4, None)
    assert comparable(read_results(out)) == comparable(read_results(whole))


def test_partial_results_are_flushed_as_they_come(tmp_path, tiny):
    seen = []

    class Watches(SerialExecutor):
        def map_unordered(self, fn, runs):
            for r in runs:
                path = tmp_path / "out" / "results.parquet"
                seen.append(read_results(tmp_path / "out").num_rows if path.exists() else 0)
                yield fn(r)

    run(tiny, tmp_path / "out", executor=Watches(), flush_every=2)
    assert seen == [0, 0, 2, 2, 4, 4]


def test_more_samples_keep_the_runs_done_and_fewer_are_refused(tmp_path, tiny):
    out = tmp_path / "out"
    run(tiny, out, samples_override=2)
    s = run(tiny, out)
    assert (s.skipped, s.ran) == (4, 2)
    with pytest.raises(CampaignError, match=r"holds 2 runs this plan has not.*--samples 3 or more"):
        run(tiny, out, samples_override=2)


def test_the_summary_is_written_at_the_end_and_again_only_when_rows_were_added(tmp_path, tiny,
                                                                               monkeypatch):
    calls = []

    def write_summary(table, campaign, out):
        calls.append((table.num_rows, campaign.name, out))
        (out / "summary.md").write_text("# tiny\n")
        return out / "summary.md"

    monkeypatch.setattr(C, "SUMMARY_MODULE", "fake_summary")
    monkeypatch.setitem(sys.modules, "fake_summary", type(sys)("fake_summary"))
    sys.modules["fake_summary"].write_summary = write_summary  # type: ignore[attr-defined]
    out = tmp_path / "out"
    s = run(tiny, out, samples_override=2)
    assert calls == [(4, "tiny", out)] and s.summary == out / "summary.md" and s.note is None
    run(tiny, out, samples_override=2)
    assert len(calls) == 1  # nothing new: the summary is as it was
    run(tiny, out)
    assert calls[-1] == (6, "tiny", out)
    monkeypatch.setattr(C, "SUMMARY_MODULE", "flatvpc.report.campaign.no_such_summary")
    s = run(tiny, tmp_path / "other")
    assert s.summary is None and "no summary" in (s.note or "")


# ------------------------------------------------------------------------------ the folder
def test_the_output_folder_rules(tmp_path, tiny):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("mine")
    for overwrite in (False, True):
        with pytest.raises(OutputError, match="not a flatvpc output folder"):
            run(tiny, foreign, overwrite=overwrite)
    assert (foreign / "thesis.tex").read_text() == "mine"
    out = tmp_path / "out"
    run(tiny, out)
    assert (out / MARKER).is_file() and (out / "campaign.json").is_file()
    other = load_campaign(write(tmp_path, TINY.replace("seed = 11", "seed = 5"), "other.toml"))
    with pytest.raises(OutputError, match=r"holds the results of another campaign.*--overwrite"):
        run(other, out)
    s = run(other, out, overwrite=True)  # replaced whole: nothing of the first campaign is kept
    assert (s.skipped, s.ran) == (0, 6)
    assert read_results(out).schema.metadata[b"flatvpc.spec_hash"] == other.spec_hash.encode()
    with pytest.raises(OutputError, match="is not a folder"):
        run(tiny, write(tmp_path, "x", "file.txt"))
    assert not list(tmp_path.glob(".*partial*"))


# ------------------------------------------------------------------------------ the command
def cli(*args, cwd, env=None):
    return subprocess.run([sys.executable, "-m", "flatvpc.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120, env=env)


def test_the_command_runs_then_skips_and_its_errors_are_one_line(tmp_path):
    write(tmp_path, TINY)
    first = cli("campaign", "c.toml", "--out", "out", "--workers", "0", "--quiet", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    assert "tiny: 6 runs: 0 already done, 6 run now" in first.stdout
    # issue 22 point 12, before: the absolute path, where the other commands print it as given
    assert "wrote out/results.parquet, out/summary.md and out/figures" in first.stdout
    again = cli("campaign", "c.toml", "--out", "out", "--workers", "0", cwd=tmp_path)
    assert again.returncode == 0 and "6 already done, 0 run now" in again.stdout


@pytest.mark.parametrize(("args", "message"),
                         [(("nope.toml",), "nope.toml:"),
                          (("c.toml", "--workers", "-1"), "--workers must be 0 to"),
                          (("c.toml", "--samples", "0"), "--samples must be 1 to"),
                          (("c.toml", "--out", "c.toml"), "--out: c.toml exists and is not a folder")])
def test_the_command_errors_are_one_line_with_exit_code_2(tmp_path, monkeypatch, capsys, args,
                                                         message):
    from flatvpc.cli import main

    write(tmp_path, TINY)
    monkeypatch.chdir(tmp_path)
    assert main(["campaign", *args, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"flatvpc: error: {message}") and err.count("\n") == 1, err


@pytest.mark.parametrize(("module", "args", "extra"),
                         [("pyarrow", (), "campaign"), ("distributed", ("--dask", "local"), "cluster")])
def test_a_missing_extra_is_named_in_one_line(tmp_path, monkeypatch, capsys, module, args, extra):
    from flatvpc.cli import main

    write(tmp_path, TINY)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(sys.modules, module, None)
    assert main(["campaign", "c.toml", "--out", "out", "--quiet", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f'pip install "flatvpc[{extra}]"' in err, err


# ------------------------------------------------------------------------------ issue 23
class Nested(SerialExecutor):
    """While its first run goes, a second command on the same folder is tried."""

    def __init__(self, second) -> None:
        self.second, self.outcome = second, None

    def map_unordered(self, fn, runs):
        for k, r in enumerate(runs):
            if k == 0:
                try:
                    self.outcome = self.second()
                except OutputError as exc:
                    self.outcome = exc
            yield fn(r)


@pytest.mark.parametrize("overwrite", [False, True], ids=["resume", "overwrite"])
def test_a_second_command_on_a_folder_in_use_is_refused_and_the_first_loses_nothing(
        tmp_path, tiny, overwrite):
    out = tmp_path / "out"
    if overwrite:
        run(tiny, out, samples_override=1)  # a folder to resume, or to replace whole
    nested = Nested(lambda: run(tiny, out, overwrite=overwrite))
    s = run(tiny, out, executor=nested)
    assert isinstance(nested.outcome, OutputError), nested.outcome
    assert str(nested.outcome).startswith(f"--out: {out} is in use by another flatvpc campaign")
    assert (s.ran, s.completed) == (4 if overwrite else 6, 6)
    assert read_results(out).num_rows == 6
    again = run(tiny, out)  # the lock ends with the command
    assert (again.skipped, again.ran) == (6, 0)


CSV_BASE_REFERENCE = '[reference]\nkind = "csv"\nfile = "ref.csv"\n'


def _csv_campaign(tmp_path: Path, radius: float) -> Path:
    """A campaign on exp1 whose reference is a CSV file beside the base scenario."""
    exp1 = resources.files("flatvpc").joinpath("scenarios/exp1.toml").read_text()
    head, _, rest = exp1.partition("[reference]")
    tail = rest[rest.index("\n["):]
    (tmp_path / "base.toml").write_text(head + CSV_BASE_REFERENCE + tail)
    import numpy as np

    t = np.arange(0.0, 3.0, 0.1)
    u, v = 320 + radius * np.cos(t), 260 + 0.6 * radius * np.sin(t)
    (tmp_path / "ref.csv").write_text("t,u_px,v_px\n" + "".join(
        f"{a:.3f},{b:.3f},{c:.3f}\n" for a, b, c in zip(t, u, v, strict=True)))
    return write(tmp_path, TINY.replace('base = "exp1"', 'base = "base.toml"')
                 .replace("samples = 3", "samples = 1"))


def test_a_resume_after_the_reference_csv_changed_is_refused_naming_the_file(tmp_path):
    path = _csv_campaign(tmp_path, 150.0)
    first = load_campaign(path)
    out = tmp_path / "out"
    run(first, out)
    _csv_campaign(tmp_path, 100.0)  # the reference edited, nothing else
    edited = load_campaign(path)
    with pytest.raises(OutputError) as exc:
        run(edited, out)
    assert f"before {tmp_path / 'ref.csv'} changed" in str(exc.value), exc.value
    assert read_results(out).num_rows == 2  # nothing mixed in
    assert edited.spec_hash != first.spec_hash
    assert str(tmp_path / "ref.csv") in first.input_digests
    assert load_campaign(path).spec_hash == edited.spec_hash  # the same file, the same hash


def test_a_failed_run_is_run_again_on_resume_and_the_line_says_so(tmp_path, tiny, monkeypatch):
    real = R.simulate
    lost = {"worker": True}

    def transient(scenario, seed=None, on_step=None):
        if lost["worker"] and scenario.config.model.name == "nonlinear" and seed == R.plan(tiny)[3].seed:
            raise RuntimeError("worker lost")
        return real(scenario, seed, on_step)

    monkeypatch.setattr(R, "simulate", transient)
    out = tmp_path / "out"
    s = run(tiny, out)
    assert (s.ran, s.failed) == (6, 1)
    lost["worker"] = False
    s = run(tiny, out)
    assert (s.skipped, s.ran, s.completed, s.failed) == (5, 1, 6, 0)
    assert s.retried == 1
    assert "1 run now (of them 1 that had failed, run again)" in s.line("tiny")
    rows = read_results(out).to_pylist()
    assert [r["run_id"] for r in rows] == [r.run_id for r in R.plan(tiny)]  # replaced, not added
    assert {r["status"] for r in rows} == {"completed"}
    kept = run(tiny, out, retry_failed=False)
    assert (kept.ran, kept.retried) == (0, 0)


def test_a_vary_description_is_accepted_and_an_unknown_key_is_refused_with_a_hint(tmp_path, tiny):
    described = TINY.replace('key = "robot.theta0_deg"\n',
                             'key = "robot.theta0_deg"\ndescription = "the start heading"\n')
    c = load_campaign(write(tmp_path, described, "d.toml"))
    assert c.spec.vary[0].description == "the start heading"
    assert c.spec_hash == tiny.spec_hash  # a description changes no run
    bad = write(tmp_path, TINY.replace('key = "robot.theta0_deg"\n',
                                       'key = "robot.theta0_deg"\ncolour = "red"\n'), "e.toml")
    with pytest.raises(CampaignError) as exc:
        load_campaign(bad)
    assert str(exc.value) == (f"{bad}: vary.0.colour: unknown key (a vary entry takes: key, "
                              "description, uniform, normal, choice)")


def test_a_results_file_without_a_metric_column_is_one_line_exit_2(tmp_path, tiny, monkeypatch,
                                                                   capsys):
    import pyarrow.parquet as pq

    from flatvpc.cli import main

    write(tmp_path, TINY)
    monkeypatch.chdir(tmp_path)
    assert main(["campaign", "c.toml", "--out", "out", "--workers", "0", "--quiet",
                 "--samples", "1"]) == 0
    path = tmp_path / "out" / "results.parquet"
    table = pq.read_table(path)
    pq.write_table(table.drop_columns(["rms_px"]), path)  # the metadata (the hash) is kept
    capsys.readouterr()
    assert main(["campaign", "c.toml", "--out", "out", "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err == (f"flatvpc: error: {path.resolve()}: no column rms_px: give --overwrite to "
                   "start again\n"), err


def test_a_full_disk_names_the_folder_and_keeps_what_was_flushed(tmp_path, tiny, monkeypatch):
    import errno

    from flatvpc.report.campaign import results

    out = tmp_path / "out"
    real = results.pq.write_table
    writes = []

    def full_after_one(table, where):
        writes.append(table.num_rows)
        if len(writes) > 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(table, where)

    monkeypatch.setattr(results.pq, "write_table", full_after_one)
    with pytest.raises(OutputError) as exc:
        run(tiny, out, flush_every=2)
    assert str(exc.value) == (f"--out: {out}: cannot write there (No space left on device); the "
                              "runs flushed before are kept, and the same command resumes from them")
    assert writes == [2, 4, 4] and read_results(out).num_rows == 2  # the end tried once more
    assert not list(out.glob(".*partial*"))
    monkeypatch.setattr(results.pq, "write_table", real)

    def no_room_for_the_summary(table, campaign, folder):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(C, "SUMMARY_MODULE", "full_summary")
    monkeypatch.setitem(sys.modules, "full_summary", type(sys)("full_summary"))
    sys.modules["full_summary"].write_summary = no_room_for_the_summary  # type: ignore[attr-defined]
    with pytest.raises(OutputError, match=rf"^--out: {out}: cannot write there \(No space left"):
        run(tiny, out)
    assert read_results(out).num_rows == 6  # the results are whole, only the summary is not


def test_a_huge_campaign_validates_a_sample_and_starts_without_planning_every_run(
        tmp_path, monkeypatch):
    from flatvpc.report.campaign import spec
    from flatvpc.sim import scenario as S

    assert spec.validation_sample(5, 8) == [0, 1, 2, 3, 4]
    assert spec.validation_sample(1000, 6) == [0, 1, 2, 3, 501, 999]
    gridded = load_campaign(write(tmp_path, TINY.replace("samples = 3", "samples = 2") + GRID, "g.toml"))
    runs = R.plan(gridded)
    assert len(runs) == 2 * 6 * 2
    assert [R.run_at(gridded, i) for i in range(len(runs))] == runs  # one run, as planned
    monkeypatch.setattr(spec, "VALIDATE_ALL", 40)
    built = []
    real = S.build

    def counting(*a, **kw):
        built.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(S, "build", counting)
    huge = load_campaign(write(tmp_path, TINY)).with_samples(500_000)  # 10^6 runs
    assert huge.runs == 1_000_000 and 40 <= len(built) <= 2 * 40 + 2  # the templates, the samples
    last = R.run_at(huge, 999_999)
    assert (last.run_id, last.draw) == ("999999-nonlinear", 499_999)
    s = run(huge, tmp_path / "out", executor=StopsAfter(3))
    assert (s.planned, s.ran, s.interrupted.exit_code) == (1_000_000, 3, 130)
    assert read_results(tmp_path / "out").num_rows == 3


GRID = """
[[grid]]
key = "controller.Nc"
values = [1, 2]
[[grid]]
key = "measurement.noise_px"
values = [0.1, 0.2, 0.3]
"""


#: Runs the CLI with a flush every 2 runs (so that a test sees the first flush at once);
#: ``hang`` makes the pool's stop hang, as a pool that never shuts down would.
DRIVER = """
import sys, threading
from flatvpc.report.campaign import command, executors, results
results.FLUSH_EVERY = 2
if sys.argv[1] == "hang":
    command.EXIT_GRACE_S = 1.0
    executors.PoolExecutor._kill = lambda self: threading.Event().wait()
from flatvpc.cli import main
raise SystemExit(main(sys.argv[2:]))
"""


def _hangup_after_the_first_flush(tmp_path: Path, mode: str, group: bool):
    """Start a campaign (two workers) in a session of its own, send SIGHUP (to its whole
    process group, as a closed terminal does, or to it alone) once results.parquet exists;
    returns (exit code, stderr, seconds from the signal to the exit, the group's id)."""
    import time

    write(tmp_path, TINY.replace("samples = 3", "samples = 300"))
    results = tmp_path / "out" / "results.parquet"
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, mode, "campaign", "c.toml", "--out",
                             "out", "--workers", "2", "--quiet"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while not results.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert results.exists(), proc.communicate(timeout=30)
        t0 = time.monotonic()
        if group:
            os.killpg(proc.pid, signal.SIGHUP)
        else:
            proc.send_signal(signal.SIGHUP)
        _, err = proc.communicate(timeout=30)
        return proc.returncode, err, time.monotonic() - t0, proc.pid
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()


def _group_gone(pgid: int) -> bool:
    import time

    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def test_a_closed_terminal_after_the_first_flush_ends_cleanly_with_129(tmp_path):
    code, err, seconds, group = _hangup_after_the_first_flush(tmp_path, "plain", group=True)
    assert code == 129, err
    assert _group_gone(group)  # no worker or helper process is left behind
    assert "Traceback" not in err and "died unexpectedly" not in err, err  # no helper died
    # the command's exit deadline is 10 s (EXIT_GRACE_S); a loaded machine adds its exit
    assert "flatvpc: interrupted by SIGHUP: " in err and seconds < 15.0, (seconds, err)
    done = read_results(tmp_path / "out").num_rows
    assert done >= 1 and f"{done} of 600 runs done" in err  # the flushed rows, whole


def test_a_signal_ends_the_command_in_seconds_even_when_stopping_the_workers_hangs(tmp_path):
    code, err, seconds, group = _hangup_after_the_first_flush(tmp_path, "hang", group=False)
    assert _group_gone(group)
    assert code == 129, err
    assert "the workers did not stop within 1 s and were killed" in err, err
    assert seconds < 15.0, seconds
    assert read_results(tmp_path / "out").num_rows >= 1  # what was flushed is whole


# ------------------------------------------------------------------ provenance, snake_case
def test_a_campaign_says_where_its_results_came_from(tmp_path, tiny):
    import json

    import flatvpc

    s = run(tiny, tmp_path / "out")
    table = read_results(tmp_path / "out")
    steps = table.column("step").to_pylist()
    assert len(steps) == s.planned == 6 and set(steps) <= {"compiled", "pure Python"}
    p = json.loads((tmp_path / "out" / "provenance.json").read_text())
    assert p["seed"] == 11 and p["flatvpc"] == flatvpc.__version__
    assert p["steps"] == {k: steps.count(k) for k in set(steps)}
    assert p["step"] == (steps[0] if len(set(steps)) == 1 else "mixed")
    # snake_case columns: names a query takes as they are (before: violations.forbidden,
    # model_error.intrinsics_rel[2], which DataFrame.query needs in backticks)
    assert all(name.isidentifier() for name in table.column_names), table.column_names
    assert {"violations_forbidden", "solve_ms_median", "model_error_intrinsics_rel_2"} <= set(
        table.column_names)


def test_a_folder_of_an_earlier_results_format_is_refused_in_one_line(tmp_path, tiny, capsys):
    # a folder written before the snake_case names (format 1): never resumed into a mix
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = tmp_path / "out"
    run(tiny, out)
    table = read_results(out)
    meta = {**table.schema.metadata, b"flatvpc.results_format": b"1"}
    old = table.rename_columns([c.replace("violations_", "violations.") for c in table.column_names])
    pq.write_table(old.replace_schema_metadata(meta), out / "results.parquet")
    before = (out / "results.parquet").read_bytes()
    with pytest.raises(CampaignError, match=r"results format 1, dotted column names.*--overwrite"):
        run(tiny, out)
    from flatvpc.cli import main

    assert main(["campaign", str(tmp_path / "c.toml"), "--out", str(out), "--workers", "0",
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("flatvpc: error: ") and "format 1" in err
    assert (out / "results.parquet").read_bytes() == before
    run(tiny, out, overwrite=True)
    assert pa.types.is_int64(read_results(out).schema.field("violations_forbidden").type)
