"""The command line's manners: help with defaults, default folders that never collide,
``-v``/``--quiet`` through logging, tables through rich, the bench's expected fallback."""

from __future__ import annotations

import io
import json
import logging
import re
from datetime import datetime
from pathlib import Path

import pytest

from flatvpc import cli
from flatvpc.cli_common import default_out
from flatvpc.cli_logging import configured, levels
from flatvpc.control.predictors import model_names
from flatvpc.report import bench
from flatvpc.report.terminal import cells, print_table
from flatvpc.sim.scenario import shipped_text


def help_of(*command: str) -> str:
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return " ".join(sub.choices[command[0]].format_help().split()) if command else \
        " ".join(parser.format_help().split())


def test_help_shows_the_defaults_and_every_registered_model():
    # before: --help said nothing of --live-port's 8765 or --steps' 300, and --controller
    # listed models by hand
    run = help_of("run")
    assert "(default: 8765)" in run and "(default: foxglove)" in run
    assert "(default: None)" not in run and "(default: False)" not in run
    assert f"any registered one ({', '.join(model_names())})" in run
    assert {"ibvs", "flat_feedback"} <= set(model_names())
    b = help_of("bench")
    assert "closed-loop samples per row (default: 300)" in b and "(default: 3)" in b
    assert "(default DICT_4X4_50)" in help_of("realtime")  # said once, not twice
    assert "(default: DICT_4X4_50)" not in help_of("realtime")


def test_a_default_folder_is_named_by_scenario_controller_and_time():
    now = datetime(2025, 3, 4, 5, 6, 7)
    root = Path("/nonexistent-flatvpc-root")
    assert default_out(root, ("exp3", "ibvs"), now) == root / "exp3-ibvs-20250304-050607"
    assert default_out(root, (), now) == root / "20250304-050607"


def test_a_taken_default_folder_gets_a_counter(tmp_path):
    now = datetime(2025, 3, 4, 5, 6, 7)
    (tmp_path / "exp1-flat-20250304-050607").mkdir()
    (tmp_path / ".exp1-flat-20250304-050607-2.partial-abc").mkdir()  # a run writing it now
    assert default_out(tmp_path, ("exp1", "flat"), now).name == "exp1-flat-20250304-050607-3"


def test_realtime_and_table1_default_folders(tmp_path, capsys, monkeypatch):
    # before: realtime always wrote ./flatvpc-realtime, refused the second time
    monkeypatch.chdir(tmp_path)
    for _ in range(2):
        assert cli.main(["realtime", "--sim", "exp1", "--duration", "0.5", "--speedup", "5",
                         "--quiet"]) == 0
    folders = sorted((tmp_path / "flatvpc-realtime").iterdir())
    assert len(folders) == 2 and all(re.fullmatch(r"exp1-flat-\d{8}-\d{6}(-2)?", f.name)
                                     for f in folders)
    out = capsys.readouterr().out
    assert f"wrote flatvpc-realtime/{folders[-1].name}/log.csv, metrics.json, scenario.toml" in out
    assert (folders[0] / "scenario.toml").read_text() == shipped_text("exp1")
    p = json.loads((folders[0] / "metrics.json").read_text())["provenance"]
    assert p["seed"] == 1 and p["step"] in ("compiled", "pure Python") and p["cpu"]
    assert f"latency ({p['step']} step) median" in out


def test_verbose_and_quiet_set_the_levels(capsys):
    assert levels(0, False) == (logging.WARNING, logging.WARNING)
    assert levels(1, False) == (logging.DEBUG, logging.WARNING)
    assert levels(2, False) == (logging.DEBUG, logging.DEBUG)
    assert levels(3, True) == (logging.ERROR, logging.ERROR)
    log = logging.getLogger("flatvpc.test")
    handlers = list(logging.getLogger().handlers)
    for verbose, quiet, shown in ((0, False, "W"), (1, False, "IW"), (0, True, "")):
        with configured(verbose, quiet):
            log.info("I")
            log.warning("W")
        err = capsys.readouterr().err
        assert [line.rsplit(" ", 1)[-1] for line in err.splitlines()] == list(shown)
    assert logging.getLogger().handlers == handlers  # put back as they were
    with configured(1, False):
        log.info("the note")
    assert capsys.readouterr().err == "flatvpc: note: the note\n"


def test_the_slsqp_reference_is_a_note_with_v_only(monkeypatch, capsys):
    # before: every bench printed "flatvpc: the compiled control step is not used (it does
    # not cover the SLSQP reference) ..." as if something were wrong
    reference = [opts for *_, opts in bench._plan(bench.HORIZONS, True)
                 if opts["method"] is bench.SolverKind.SLSQP]
    assert len(reference) == 2 and all(opts["compiled"] is False for opts in reference)
    monkeypatch.setattr(cli, "_compile_step", lambda force=False: 1.0)
    monkeypatch.setattr(bench, "run_bench", lambda **kw: [])
    assert cli.main(["bench", "--steps", "10", "--quiet"]) == 0
    assert "SLSQP" not in capsys.readouterr().err
    assert cli.main(["bench", "--steps", "10", "-v"]) == 0
    assert capsys.readouterr().err == f"flatvpc: note: {bench.REFERENCE_NOTE}\n"
    assert cli.main(["bench", "--steps", "10", "--quiet", "-v"]) == 0  # --quiet wins
    assert capsys.readouterr().err == ""
    assert cli.main(["bench", "--steps", "10", "--no-reference", "-v"]) == 0
    assert "SLSQP" not in capsys.readouterr().err


def test_a_table_on_a_pipe_is_aligned_markdown():
    md = "| controller | Np | time |\n|---|---|---|\n| flat | 10 | 0.048 |\n| nonlinear | 20 | n/a |"
    assert cells(md) == (["controller", "Np", "time"],
                         [["flat", "10", "0.048"], ["nonlinear", "20", "n/a"]])
    out = io.StringIO()
    print_table(md, "bench", file=out)
    assert out.getvalue().splitlines() == [
        "bench",
        "| controller | Np | time  |",
        "|------------|----|-------|",
        "| flat       | 10 | 0.048 |",
        "| nonlinear  | 20 | n/a   |"]


@pytest.mark.parametrize("arg", [["-v"], []])
def test_v_goes_before_or_after_the_command(arg, capsys):
    args = cli.build_parser().parse_args([*arg, "scenarios", *(["-v"] * 2)])
    assert args.verbose == 2
