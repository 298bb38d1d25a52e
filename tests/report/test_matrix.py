"""The plant-mismatch matrix (``report.campaign.matrix``): the kinds of the rows, the
targets against each cell's own perfect plant, the markdown's two tables, and the figure,
on constructed results rows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flatvpc.report.campaign import matrix as M
from flatvpc.report.figures import robustness_figure

CASES = [
    {"group": "row", "name": "perfect plant", "set": {}},
    {"group": "row", "name": "slip", "set": {"plant": {"slip_left": 0.02, "slip_right": 0.04}}},
    {"group": "row", "name": "heading", "set": {"robot": {"model_theta0_error_deg": 10.0}}},
    {"group": "row", "name": "lag", "set": {"plant": {"motor_lag_s": 0.06}}},
    {"group": "row", "name": "noise 0.3", "set": {"measurement": {"noise_px": 0.3}}},
    {"group": "row", "name": "noise 1", "set": {"measurement": {"noise_px": 1.0}}},
    {"group": "row", "name": "intrinsics", "set": {"model_error": {"intrinsics_rel": [0.1] * 4}}},
    {"group": "row", "name": "real", "set": {"plant": {"slip_left": 0.02, "delay_steps": 1},
                                             "measurement": {"noise_px": 0.3}}},
    {"group": "period", "name": "Te 0.1 s", "set": {"controller": {"Te_s": 0.1}}},
]


def row(name, controller="flat", Te_s=0.1, reference="exp1 ellipse", estimator="ekf",
        rms=0.5, mx=2.0, exits=0, forbidden=0, dw=0.05, v=0.18, status="completed"):
    return {"row": name, "controller": controller, "Te_s": Te_s, "reference": reference,
            "controller_estimator": estimator, "status": status,
            "rms_px_after_transient": rms, "max_px_after_transient": mx,
            "violations_image_bounds": exits, "violations_forbidden": forbidden,
            "dw_rms_radps": dw, "mean_v_mps": v}


def verdicts(rows, reference="exp1 ellipse"):
    judged = M.judge(M.cells_of(rows), M.rows_of(CASES), reference)
    return {(j.cell.row, j.cell.controller, j.cell.Te_s, j.cell.estimator): j.verdict
            for j in judged}


def test_a_rows_kind_comes_from_the_keys_its_case_sets():
    kinds = {r.name: r.kind for r in M.rows_of(CASES)}
    assert kinds == {"perfect plant": "perfect", "slip": "kinematic", "heading": "kinematic",
                     "lag": "other", "noise 0.3": "noise", "noise 1": "noise",
                     "intrinsics": "intrinsics", "real": "combined"}
    assert M.row_kind({"plant.w_bias_radps": 0.005, "plant.radius_scale": 1.03}) == "kinematic"
    assert M.row_kind({"model_error.intrinsics_rel": [0.1] * 4, "plant.slip_left": 0.02}) == \
        "combined"


def test_a_kinematic_row_is_judged_against_its_own_perfect_plant():
    perfect = row("perfect plant", rms=2.0, mx=4.0)
    ok = row("slip", rms=2.5, mx=5.0)                 # 1.25 x 2.0 and 1.25 x 4.0: met
    assert verdicts([perfect, ok])[("slip", "flat", 0.1, "ekf")] == "yes"
    high = row("slip", rms=2.51, mx=5.01)
    assert verdicts([perfect, high])[("slip", "flat", 0.1, "ekf")] == \
        "no (rms <= 2.50, max <= 5.00)"
    # a small perfect error: the floors (1 px rms, 3 px max) hold
    small = row("perfect plant", rms=0.1, mx=0.2)
    assert verdicts([small, row("slip", rms=1.0, mx=3.0)])[("slip", "flat", 0.1, "ekf")] == "yes"
    exits = row("slip", rms=0.1, mx=0.2, exits=3, forbidden=1)
    assert verdicts([small, exits])[("slip", "flat", 0.1, "ekf")] == \
        "no (0 exits, 0 forbidden)"
    # another period's, reference's or estimator's perfect plant is not its own
    other = row("perfect plant", rms=5.0, mx=9.0, estimator="none")
    assert verdicts([other, row("slip", rms=2.0, mx=4.0)])[("slip", "flat", 0.1, "ekf")] == \
        "no (rms <= 1.00, max <= 3.00, own perfect plant measured)"
    # without its own perfect plant a cell within the floors is not judged met either
    alone = verdicts([row("slip", rms=0.9, mx=2.9)])[("slip", "flat", 0.1, "ekf")]
    assert alone == "no (own perfect plant measured)"
    failed_perfect = row("perfect plant", rms=math.nan, mx=math.nan, status="failed")
    assert verdicts([failed_perfect, row("slip", rms=0.9, mx=2.9)])[
        ("slip", "flat", 0.1, "ekf")] == "no (own perfect plant measured)"
    # a failed run (no metrics, no Te_s) still takes its period from its period case
    failed = {**row("lag", Te_s=None, status="failed"), "period": "Te 0.02 s"}
    for key in ("rms_px_after_transient", "max_px_after_transient", "dw_rms_radps",
                "mean_v_mps"):
        failed[key] = None
    cases = [*CASES, {"group": "period", "name": "Te 0.02 s",
                      "set": {"controller": {"Te_s": 0.02}}}]
    judged = M.judge(M.cells_of([failed], M.periods_of(cases)), M.rows_of(cases))
    assert judged[0].cell.Te_s == 0.02 and judged[0].verdict.startswith("no (mean v > 0")
    faulted = row("slip", rms=0.1, mx=0.2, status="fault")
    assert verdicts([small, faulted])[("slip", "flat", 0.1, "ekf")] == "no (completed)"


def test_targets_apply_to_the_mpcs_with_the_estimator_only():
    rows = [row("slip", controller=c, estimator=e, rms=50.0)
            for c in ("flat", "nonlinear", "ibvs", "flat_feedback") for e in ("none", "ekf")]
    v = verdicts(rows)
    assert v[("slip", "flat", 0.1, "ekf")].startswith("no")
    assert v[("slip", "nonlinear", 0.1, "ekf")].startswith("no")
    assert [v[("slip", c, 0.1, e)] for c, e in [("flat", "none"), ("ibvs", "ekf"),
                                                ("flat_feedback", "ekf")]] == ["", "", ""]


def test_the_combined_intrinsics_noise_and_fast_period_targets():
    perfect = row("perfect plant", rms=2.0, mx=4.0)
    v = verdicts([perfect, row("real", rms=3.0, mx=40.0), row("intrinsics", rms=9.0, mx=5.0),
                  row("noise 0.3", rms=0.5, dw=0.12), row("noise 1", rms=9.0, dw=9.0),
                  row("lag", rms=9.0)])
    assert v[("real", "flat", 0.1, "ekf")] == "yes"            # 1.5 x 2.0: the max is free
    assert v[("intrinsics", "flat", 0.1, "ekf")] == "yes"      # only the max: 5 px
    assert v[("noise 0.3", "flat", 0.1, "ekf")] == "yes"
    assert v[("noise 1", "flat", 0.1, "ekf")] == ""            # no target of its own
    assert v[("lag", "flat", 0.1, "ekf")] == ""
    v = verdicts([perfect, row("real", rms=3.01), row("intrinsics", mx=5.01),
                  row("noise 0.3", rms=0.51, dw=0.13)])
    assert v[("real", "flat", 0.1, "ekf")] == "no (rms <= 3.00)"
    assert v[("intrinsics", "flat", 0.1, "ekf")] == "no (max <= 5)"
    assert v[("noise 0.3", "flat", 0.1, "ekf")] == "no (dw <= 0.12, rms <= 0.5)"
    # the noise target is exp1's at Te 0.1 s; elsewhere it has none
    assert verdicts([row("noise 0.3", rms=9.0, reference="figure eight")])[
        ("noise 0.3", "flat", 0.1, "ekf")] == ""
    # at Te 0.02 s on exp1, every row drives forward with a smooth w
    fast = [row("perfect plant", Te_s=0.02), row("lag", Te_s=0.02, v=-0.1, dw=0.6),
            row("lag", Te_s=0.02, reference="figure eight", v=-0.1)]
    judged = {(j.cell.row, j.cell.reference): j.verdict
              for j in M.judge(M.cells_of(fast), M.rows_of(CASES))}
    assert judged == {("perfect plant", "exp1 ellipse"): "yes",
                      ("lag", "exp1 ellipse"): "no (mean v > 0, dw <= 0.5)",
                      ("lag", "figure eight"): ""}


def test_the_markdown_has_the_imc_and_the_estimator_tables_in_the_rows_order():
    rows = [row(n, estimator=e, controller=c, Te_s=te) for n in ("slip", "perfect plant")
            for c in ("nonlinear", "flat") for te in (0.02, 0.1) for e in ("ekf", "none")]
    rows.append(row("slip", controller="ibvs", estimator="none", rms=float("nan"),
                    status="fault"))
    text = M.matrix_markdown(M.judge(M.cells_of(rows), M.rows_of(CASES)))
    imc, ekf = text.split("## the paper's IMC (estimator none)")[1].split(
        "## the estimator (ekf)")
    imc_lines = [line for line in imc.splitlines() if line.startswith("| ") and "---" not in line]
    assert imc_lines[0].startswith("| row | controller | Te (s) | reference | rms px")
    assert "target met" not in imc_lines[0] and "target met" in ekf
    assert [line.split(" | ")[:3] for line in imc_lines[1:4]] == [
        ["| perfect plant", "Flat-MPC", "0.1"], ["| perfect plant", "Flat-MPC", "0.02"],
        ["| perfect plant", "NL-MPC", "0.1"]]
    assert "| slip | IBVS | 0.1 | exp1 ellipse | n/a |" in imc
    assert "**not completed**" in imc
    assert "## Targets" in text and "cells with a target meet it" in text


def test_the_figure_series_and_figure():
    rows = [row(n, controller=c, estimator=e, reference=ref, Te_s=te,
                rms=(2.0 if e == "none" else 0.5) * (1 + (ref != "exp1 ellipse")) * te * 10)
            for n in ("perfect plant", "slip") for c in ("flat", "ibvs")
            for e in ("none", "ekf") for ref in ("exp1 ellipse", "figure eight")
            for te in (0.1, 0.02)]
    series = M.figure_series(M.cells_of(rows), ["perfect plant", "slip"])
    flat_none = next(s for s in series if s.controller == "flat" and s.estimator == "none")
    assert flat_none.value == (2.0, 2.0)
    assert flat_none.low == pytest.approx((0.4, 0.4)) and flat_none.high == (4.0, 4.0)
    fig = robustness_figure(series, ["perfect plant", "slip"], "t", "exp1 ellipse, Te 0.1 s")
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == 2 and all(ax.get_yscale() == "log" for ax in axes)
    assert [t.get_text() for t in axes[0].get_xticklabels()] == ["perfect plant", "slip"]
    labels = [line.get_label() for line in axes[0].get_lines()]
    assert labels[:2] == ["paper's IMC", "estimator (EKF)"]
    marker = axes[0].get_lines()[1]
    assert np.allclose(marker.get_ydata(), [0.5, 0.5])
    assert math.isclose(axes[0].get_lines()[0].get_ydata()[0], 2.0)
