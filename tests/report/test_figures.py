"""The figures say what they show (issue 22 point 11): the image plane's path over its
reference with the forbidden-area steps marked, Table 1's one statistic in both of its
forms, the campaign figures' labels and one line per grid value."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from flatvpc.control.forbidden import Circle
from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.report import figures
from flatvpc.report.outputs import table1_markdown


def _log(n: int = 40):
    """A path that crosses a circle of radius 30 px at (320, 240): the steps with |u - 320|
    < 30 are inside (v = 240 on the centre line)."""
    u = np.linspace(200.0, 440.0, n)
    px = np.column_stack((u, np.full(n, 240.0)))
    return SimpleNamespace(process_px=px, model_px=px + 2.0, reference_px=px + np.array([0.0, 1.0]),
                           state_m_rad=np.array([[0.0, 0.0, 0.0]]))


def _camera():
    return Camera.from_look_at(Intrinsics(800.0, 800.0, 320.0, 240.0), [0.0, -1.0, 1.2],
                               [0.0, 0.5])


def test_the_image_plane_draws_the_path_over_the_reference_and_marks_the_violations():
    log = _log()
    area = Circle((320.0, 240.0), 30.0)
    fig = figures.image_plane(log, _camera(), (area,), "t")
    ax = fig.axes[0]
    lines = {line.get_label(): line for line in ax.get_lines()}
    ref, robot = lines["reference"], lines["process (robot)"]
    # before: the reference dashed at zorder 5 over the robot's path (2), hiding it
    assert robot.get_zorder() > lines["internal model"].get_zorder() > ref.get_zorder()
    assert ref.get_linestyle() == "--" and ref.get_linewidth() < robot.get_linewidth()
    assert 0 < ref.get_alpha() < 1  # still seen beneath
    inside = np.abs(log.process_px[:, 0] - 320.0) < 30.0
    marks = [c for c in ax.collections if c.get_label().startswith("in a forbidden area")]
    assert len(marks) == 1 and marks[0].get_label() == f"in a forbidden area ({inside.sum()} steps)"
    np.testing.assert_allclose(marks[0].get_offsets(), log.process_px[inside])
    assert marks[0].get_zorder() > robot.get_zorder()
    # the tolerance of metrics.json: a step less than 10 px inside is not counted with 10 px
    deep = np.abs(log.process_px[:, 0] - 320.0) < 20.0
    assert figures.forbidden_steps(log.process_px, (area,), 10.0).sum() == deep.sum() < inside.sum()


def test_a_path_outside_every_area_has_no_marks():
    fig = figures.image_plane(_log(), _camera(), (Circle((50.0, 50.0), 10.0),), "t")
    assert not [c for c in fig.axes[0].collections if c.get_label().startswith("in a")]


def _row(sim, controller, criterion, mean, median):
    return {"simulation": sim, "controller": controller, "criterion_px": criterion,
            "mean_ms": mean, "median_ms": median, "p95_ms": 0.0, "max_ms": 0.0,
            "not_converged_steps": 0, "step": "compiled"}


def test_table1_markdown_shows_the_medians_that_its_figure_draws():
    rows = [_row("sim1", "nonlinear", 10.0, 9.0, 0.3), _row("sim1", "flat", 8.0, 5.0, 0.2)]
    text = table1_markdown(rows)  # before: 9.00 ms and 5.00 ms, the means
    head, _, line = text.splitlines()
    assert "median time per step" in head and "mean" not in head
    assert line == "| sim1 | 10.0 px / 0.30 ms | 8.0 px / 0.20 ms | 0.80 | 1.50 |"
    fig = figures.table1_figure(rows)
    assert fig.axes[1].get_ylabel() == "median time per step (ms)"
    heights = sorted(round(p.get_height(), 6) for p in fig.axes[1].patches)
    assert heights == [0.2, 0.3]


# ---------------------------------------------------------------------- campaign figures
pytest.importorskip("pyarrow")


def test_campaign_figures_have_human_labels_and_a_line_per_grid_value(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from flatvpc.report.campaign.summary import key_label, write_summary
    from tests.report.test_campaign_dask import _synthetic_table

    drawn = {}

    def savefig(self, fname, **kwargs):  # the figure kept, its file written as before
        drawn[getattr(fname, "name", str(fname))] = self
        return real(self, fname, **kwargs)

    real = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", savefig)
    table, campaign = _synthetic_table(tmp_path)
    write_summary(table, campaign, tmp_path)
    name = next(k for k in drawn if "max_px_after_transient_vs_robot_theta0_deg" in k)
    fig = drawn[name]
    # before: one panel, a band per controller holding both values of controller.Nc
    assert [ax.get_title() for ax in fig.axes] == ["flat", "nonlinear"]
    for ax in fig.axes:
        assert ax.get_xlabel() == "robot: theta0 (°)"
        labels = ax.get_legend_handles_labels()[1]
        assert [lb.split(" (")[0] for lb in labels if lb.startswith("controller")] == \
            ["controller.Nc = 1", "controller.Nc = 2"]
        assert len(ax.collections) == 2  # one band per grid value
    assert fig.axes[0].get_ylabel() == "largest image error after the transient (px)"
    # the runs of each line: one grid value each, together every completed run
    per_line = [int(lb.split("(")[1].split()[0]) for ax in fig.axes
                for lb in ax.get_legend_handles_labels()[1] if lb.startswith("controller")]
    status = np.array(table.column("status").to_pylist())
    assert sum(per_line) == int(np.sum(status == "completed"))
    assert key_label("model_error.intrinsics_rel", magnitude=True) == \
        "model error: intrinsics, largest |component| (relative)"
    assert key_label("controller.Nc") == "controller: Nc"
