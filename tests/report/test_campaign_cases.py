"""Named cases (``[[case]]``): the rows of a matrix, crossed by group with the grid; their
validation at load (one line naming the case's key), their names in the results, and the
shipped ``robustness`` campaign's plan."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib

import pytest

pa = pytest.importorskip("pyarrow")

from flatvpc import __version__  # noqa: E402
from flatvpc.report.campaign import runs as R  # noqa: E402
from flatvpc.report.campaign.command import run_campaign  # noqa: E402
from flatvpc.report.campaign.executors import SerialExecutor  # noqa: E402
from flatvpc.report.campaign.results import read_results  # noqa: E402
from flatvpc.report.campaign.spec import (  # noqa: E402
    PLAN_FORMAT,
    CampaignError,
    from_data,
    load_campaign,
    spec_hash,
)

#: Two groups of cases crossed with a grid of two values and two controllers: 3 x 2 x 2 x 2.
CASES = """
name = "cases"
base = "exp1"
seed = 5
controllers = ["flat", "ibvs"]

[set]
duration_s = 1.0
transient_s = 0.5
measurement.noise_px = 0.0

[[grid]]
key = "controller.estimator"
values = ["none", "ekf"]

[[case]]
group = "row"
name = "perfect"

[[case]]
group = "row"
name = "slip"
description = "wheels that slip"
[case.set]
plant.slip_left = 0.02
plant.slip_right = 0.04

[[case]]
group = "row"
name = "noisy"
[case.set]
measurement.noise_px = 0.5

[[case]]
group = "period"
name = "slow"

[[case]]
group = "period"
name = "fast"
[case.set]
controller.Te_s = 0.05
controller.Np = "unset"
controller.Tp_s = 1.0
"""


def data(text: str = CASES) -> dict:
    return tomllib.loads(text)


def load(d: dict):
    return from_data(d, "c.toml")


def test_cases_cross_by_group_with_the_grid_and_the_controllers():
    c = load(data())
    assert c.runs == 3 * 2 * 2 * 2
    assert c.case_columns == ("row", "period")
    plan = R.plan(c)
    assert [r.index for r in plan] == list(range(c.runs))
    # the controllers fastest, then the grid, then the last group, then the first
    assert [(r.cases["row"], r.cases["period"], r.values["controller.estimator"], r.controller)
            for r in plan[:6]] == [
        ("perfect", "slow", "none", "flat"), ("perfect", "slow", "none", "ibvs"),
        ("perfect", "slow", "ekf", "flat"), ("perfect", "slow", "ekf", "ibvs"),
        ("perfect", "fast", "none", "flat"), ("perfect", "fast", "none", "ibvs")]
    assert plan[8].cases == {"row": "slip", "period": "slow"}
    for i in (0, 7, 13, c.runs - 1):
        assert R.run_at(c, i) == plan[i]
    # the controllers of one scenario share its seed; the scenarios have their own
    assert plan[0].seed == plan[1].seed != plan[2].seed


def test_a_case_sets_its_keys_over_the_set_table_and_unset_removes_one():
    c = load(data())
    by = {(r.cases["row"], r.cases["period"], r.controller, r.values["controller.estimator"]): r
          for r in R.plan(c)}
    slip = by[("slip", "slow", "flat", "none")].scenario
    assert slip["plant"] == {"slip_left": 0.02, "slip_right": 0.04}
    assert slip["measurement"]["noise_px"] == 0.0  # [set]'s
    assert by[("noisy", "slow", "flat", "none")].scenario["measurement"]["noise_px"] == 0.5
    fast = by[("perfect", "fast", "flat", "ekf")].scenario["controller"]
    assert "Np" not in fast and fast["Tp_s"] == 1.0 and fast["Te_s"] == 0.05
    assert fast["estimator"] == "ekf"
    assert by[("perfect", "slow", "flat", "none")].scenario["controller"]["Np"] == 10
    # the templates are left as they were
    assert "plant" not in c.templates["flat"]


def test_the_rows_carry_the_case_names_and_the_summary_writes_the_matrix(tmp_path):
    c = load(data())
    s = run_campaign(c, tmp_path / "out", progress=False, executor=SerialExecutor())
    assert s.completed == c.runs and s.failed == 0
    table = read_results(tmp_path / "out")
    names = table.column_names
    assert names[5:7] == ["row", "period"]
    rows = table.to_pylist()
    assert [r["row"] for r in rows][:8] == ["perfect"] * 8
    assert {r["period"] for r in rows} == {"slow", "fast"}
    assert {r["Np"] for r in rows if r["period"] == "fast"} == {20}
    # 1 s runs: no command after 5 s, no change of w measured; v forward after 0.5 s
    assert all(math.isnan(r["dw_rms_radps"]) for r in rows)
    assert all(r["mean_v_mps"] > 0 for r in rows)
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "## Per controller and `row`" in summary and "matrix.md" in summary
    matrix = (tmp_path / "out" / "matrix.md").read_text()
    assert "## the paper's IMC (estimator none)" in matrix
    assert "## the estimator (ekf)" in matrix
    assert "| slip | Flat-MPC | 0.1 |  | " in matrix  # no reference group: an empty column
    assert (tmp_path / "out" / "figures" / "robustness.png").stat().st_size > 10_000
    described = json.loads((tmp_path / "out" / "campaign.json").read_text())
    assert described["case_columns"] == ["row", "period"]
    assert [k["name"] for k in described["campaign"]["case"]][:3] == ["perfect", "slip", "noisy"]


def _with_case(case: dict, text: str = CASES) -> dict:
    d = data(text)
    d["case"] = [*d["case"], case]
    return d


@pytest.mark.parametrize("change, expected", [
    (lambda d: _with_case({"group": "row", "name": "slip"}),
     "c.toml: case.5.name: 'slip' is listed twice in group 'row'"),
    (lambda d: _with_case({"group": "status", "name": "x"}),
     "c.toml: case.5.group: 'status' is the name of another results column"),
    (lambda d: _with_case({"group": "controller_estimator", "name": "x"}),
     "c.toml: case.5.group: 'controller_estimator' is the name of another results column"),
    (lambda d: _with_case({"group": "Row", "name": "x"}),
     "c.toml: case.5.group: must be snake_case"),
    (lambda d: _with_case({"group": "row", "name": "x", "set": {"controller": {"estimator": "ekf"}}}),
     "c.toml: case.5.set.controller.estimator: 'controller.estimator' is also set by grid.0.key"),
    (lambda d: _with_case({"group": "other", "name": "x", "set": {"plant": {"slip_left": 0.1}}}),
     "c.toml: case.5.set.plant.slip_left: 'plant.slip_left' is also set by case.1.set.plant."
     "slip_left (group 'row')"),
    (lambda d: _with_case({"group": "row", "name": "x", "set": {"seed": 3}}),
     "c.toml: case.5.set.seed: 'seed' cannot be set by a campaign"),
    (lambda d: _with_case({"group": "row", "name": "x", "colour": "red"}),
     "c.toml: case.5.colour: unknown key (a case entry takes: group, name, description, set)"),
    (lambda d: _with_case({"group": "row", "name": "x", "set": {"plant": {"slip_left": 2.0}}}),
     "c.toml: case.5.set.plant.slip_left: run "),
    (lambda d: _with_case({"group": "row", "name": "x", "set": {"forbidden": {"3": {"radius_px": 9.0}}}}),
     "c.toml: case.5.set.forbidden.3.radius_px: run "),
    (lambda d: _with_case({"group": "row", "name": ""}),
     "c.toml: case.5.name: String should have at least 1 character"),
])
def test_a_bad_case_is_refused_at_load_in_one_line_naming_it(change, expected):
    with pytest.raises(CampaignError) as exc:
        load(change(data()))
    message = str(exc.value)
    assert message.startswith(expected), message
    assert "\n" not in message


def test_a_campaign_without_cases_keeps_its_spec_hash():
    """Results folders written before cases existed still resume: the hash is as it was."""
    text = CASES.split("[[case]]")[0]
    c = load(data(text))
    assert c.runs == 4 and c.case_columns == ()
    old = {"plan_format": PLAN_FORMAT, "flatvpc": __version__, "base": c.base_data,
           "campaign": c.spec.model_dump(mode="json", by_alias=True, exclude={
               "samples": True, "description": True, "vary": {"__all__": {"description"}},
               "grid": {"__all__": {"description"}}, "cases": True})}
    digest = hashlib.sha256(json.dumps(old, sort_keys=True, default=str).encode()).hexdigest()
    assert c.spec_hash == digest
    # a case's description is text for the reader: the hash ignores it, not its settings
    d = data()
    changed = copy.deepcopy(d)
    changed["case"][1]["description"] = "other words"
    assert load(changed).spec_hash == load(d).spec_hash
    changed["case"][1]["set"]["plant"]["slip_left"] = 0.03
    assert spec_hash(load(changed).spec, c.base_data) != load(d).spec_hash


def test_the_shipped_robustness_campaign_plans_the_matrix():
    c = load_campaign("robustness")
    groups = c.groups
    assert list(groups) == ["reference", "period", "row"]
    assert [k.name for k in groups["reference"]] == ["exp1 ellipse", "figure eight", "exp3 disc"]
    rows = [k.name for k in groups["row"]]
    assert rows[0] == "perfect plant" and rows[-1] == "real robot" and len(rows) == 20
    assert c.controllers == ("flat", "nonlinear", "ibvs", "flat_feedback")
    assert c.runs == 20 * 3 * 2 * 2 * 4
    plan = {(r.cases["reference"], r.cases["period"], r.cases["row"], r.controller,
             r.values["controller.estimator"]): r for r in
            (R.run_at(c, i) for i in range(0, c.runs, 7))}
    some = next(r for k, r in plan.items() if k[1] == "Te 0.02 s")
    assert some.scenario["controller"]["Tp_s"] == 1.0 and "Np" not in some.scenario["controller"]
    eight = next(r for k, r in plan.items() if k[0] == "figure eight")
    assert eight.scenario["reference"]["kind"] == "lemniscate"
    disc = next(r for k, r in plan.items() if k[0] == "exp3 disc")
    exp3 = tomllib.loads(__import__("flatvpc.sim.scenario", fromlist=["x"]).shipped_text("exp3"))
    assert disc.scenario["forbidden"] == exp3["forbidden"]
    real = next(k for k in groups["row"] if k.name == "real robot")
    assert real.overrides["plant"]["delay_steps"] == 1
