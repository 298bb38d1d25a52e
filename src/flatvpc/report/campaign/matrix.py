"""The plant-mismatch matrix of a campaign with named rows (``robustness.toml``): per row,
controller, period, reference and estimator, the image error after the transient, the
exits from the image, the forbidden-area violations, the change of w and the mean v; and,
for the MPCs with the estimator, whether each row meets its target.

Everything here is pure: it reads the results' rows (dicts, as ``Table.to_pylist()``
gives them) and the campaign's cases (``campaign.json``'s ``campaign.case``), so that the
matrix can be written again from a campaign's folder alone
(``benchmarks/robustness_matrix.py --campaign-dir DIR``).

A row's *kind* comes from the keys its case sets (``row_kind``): ``perfect`` (none),
``kinematic`` (slip, wheel radius, w bias, the model's heading), ``intrinsics``,
``noise``, ``combined`` (keys of more than one of those kinds, or of one of them and any
other) and ``other`` (lag, delay, marker height: no target of its own). The targets
(``targets``), judged against the cell's *own perfect plant* (the same controller,
reference, period and estimator, no mismatch):

* kinematic: rms <= max(1.0, 1.25 x own rms), max <= max(3, 1.25 x own max), no exit from
  the image, no step in a forbidden area;
* combined: rms <= max(1.5, 1.5 x own rms);
* intrinsics: max <= 5 px;
* noise of 0.3 px, on exp1 at Te 0.1 s: dw_rms <= 0.12 rad/s and rms <= 0.5 px;
* any row at Te 0.02 s on exp1: mean v > 0 (forward) and dw_rms <= 0.5 rad/s.

A run that did not complete (a fault, a failure) meets no target.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from flatvpc.report.campaign.spec import flatten

#: The results columns the matrix reads (besides the case groups and the estimator).
RMS, MAX = "rms_px_after_transient", "max_px_after_transient"
EXITS, FORBIDDEN = "violations_image_bounds", "violations_forbidden"
DW, MEAN_V = "dw_rms_radps", "mean_v_mps"
#: The case groups and the grid column the matrix is made of.
ROW, REFERENCE, PERIOD = "row", "reference", "period"
ESTIMATOR = "controller_estimator"
#: The estimators, as the grid names them, and as the tables title them.
ESTIMATORS = {"none": "the paper's IMC (estimator none)", "ekf": "the estimator (ekf)"}
#: The controllers whose targets are judged, with the estimator.
TARGET_CONTROLLERS = ("flat", "nonlinear")
TARGET_ESTIMATOR = "ekf"
#: The reference case that is exp1 (the noise and fast-period targets are judged on it).
EXP1_REFERENCE = "exp1 ellipse"
#: The keys of each row kind.
KINEMATIC_KEYS = frozenset({"plant.slip_left", "plant.slip_right", "plant.radius_scale",
                            "plant.w_bias_radps", "robot.model_theta0_error_deg"})
INTRINSICS_KEYS = frozenset({"model_error.intrinsics_rel"})
NOISE_KEYS = frozenset({"measurement.noise_px"})
#: Target numbers (px, rad/s, s).
KINEMATIC_RMS_PX, KINEMATIC_MAX_PX, KINEMATIC_FACTOR = 1.0, 3.0, 1.25
COMBINED_RMS_PX, COMBINED_FACTOR = 1.5, 1.5
INTRINSICS_MAX_PX = 5.0
NOISE_PX, NOISE_TE_S, NOISE_DW_RADPS, NOISE_RMS_PX = 0.3, 0.1, 0.12, 0.5
FAST_TE_S, FAST_DW_RADPS = 0.02, 0.5
#: Two periods are one when they differ by less than this (s).
TE_TOLERANCE_S = 1e-9


def row_kind(keys: Mapping[str, Any]) -> str:
    """The kind of a row from the dotted keys its case sets: ``perfect``, ``kinematic``,
    ``intrinsics``, ``noise``, ``combined`` or ``other`` (see the module's notes)."""
    names = set(keys)
    if not names:
        return "perfect"
    kinds = {"kinematic" if k in KINEMATIC_KEYS else "intrinsics" if k in INTRINSICS_KEYS
             else "noise" if k in NOISE_KEYS else "other" for k in names}
    if len(kinds) > 1:
        return "combined"
    return kinds.pop()


@dataclass(frozen=True)
class RowInfo:
    """A row of the matrix: its name, kind and the keys its case sets."""

    name: str
    kind: str
    keys: Mapping[str, Any]


def rows_of(cases: Iterable[Mapping[str, Any]], group: str = ROW) -> list[RowInfo]:
    """The rows of a campaign's cases (``campaign.json``'s ``campaign.case``: dicts with
    ``group``, ``name``, ``set``), those of ``group``, in file order."""
    out = []
    for case in cases:
        if case.get("group", "case") != group:
            continue
        keys = flatten(case.get("set") or {})
        out.append(RowInfo(str(case["name"]), row_kind(keys), keys))
    return out


@dataclass(frozen=True)
class Cell:
    """One run of the matrix: where it is, and what it measured (NaN: not measured)."""

    row: str
    controller: str
    Te_s: float
    reference: str
    estimator: str
    completed: bool
    rms_px: float
    max_px: float
    exits: float
    forbidden: float
    dw_rms_radps: float
    mean_v_mps: float

    @property
    def where(self) -> tuple[str, float, str, str]:
        """The cell's own perfect plant is the one of the same ``where``."""
        return (self.controller, round(self.Te_s, 9), self.reference, self.estimator)


def _number(value: Any) -> float:
    if value is None or isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    return float(value)


def periods_of(cases: Iterable[Mapping[str, Any]], group: str = PERIOD) -> dict[str, float]:
    """The period (s) each case of ``group`` sets (``controller.Te_s``), by case name."""
    return {str(c["name"]): _number(flatten(c.get("set") or {}).get("controller.Te_s"))
            for c in cases if c.get("group", "case") == group}


def cells_of(rows: Iterable[Mapping[str, Any]],
             periods: Mapping[str, float] | None = None) -> list[Cell]:
    """The matrix's cells from results rows (a campaign without the estimator grid is
    all ``none``). A run's period is its metric's, else its period case's (``periods``,
    ``periods_of``: a failed run has no metrics, and must still meet its own targets)."""
    out = []
    for r in rows:
        Te_s = _number(r.get("Te_s"))
        if not math.isfinite(Te_s) and periods:
            Te_s = periods.get(str(r.get(PERIOD)), math.nan)
        out.append(Cell(
            row=str(r.get(ROW) or ""), controller=str(r.get("controller") or ""),
            Te_s=Te_s, reference=str(r.get(REFERENCE) or ""),
            estimator=str(r.get(ESTIMATOR) or "none"), completed=r.get("status") == "completed",
            rms_px=_number(r.get(RMS)), max_px=_number(r.get(MAX)), exits=_number(r.get(EXITS)),
            forbidden=_number(r.get(FORBIDDEN)), dw_rms_radps=_number(r.get(DW)),
            mean_v_mps=_number(r.get(MEAN_V))))
    return out


@dataclass(frozen=True)
class Check:
    """One target of a cell: what it asks, and whether the cell meets it."""

    text: str
    met: bool


def _le(x: float, bound: float) -> bool:
    return math.isfinite(x) and x <= bound


def _same_te(a: float, b: float) -> bool:
    return abs(a - b) < TE_TOLERANCE_S + 1e-6 * max(abs(a), abs(b))


def targets(cell: Cell, info: RowInfo | None, perfect: Cell | None,
            exp1_reference: str = EXP1_REFERENCE) -> list[Check]:
    """The targets that apply to ``cell`` (none: an empty list), each judged;
    ``perfect``: its own perfect plant's cell (None: not run; a relative target then
    fails, as it cannot be judged)."""
    if cell.controller not in TARGET_CONTROLLERS or cell.estimator != TARGET_ESTIMATOR \
            or info is None:
        return []
    out: list[Check] = []
    own_rms = perfect.rms_px if perfect is not None and perfect.completed else math.nan
    own_max = perfect.max_px if perfect is not None and perfect.completed else math.nan
    own = Check("own perfect plant measured", math.isfinite(own_rms) and math.isfinite(own_max))
    if info.kind == "kinematic":
        rms_bound = max(KINEMATIC_RMS_PX, KINEMATIC_FACTOR * own_rms)
        max_bound = max(KINEMATIC_MAX_PX, KINEMATIC_FACTOR * own_max)
        out += [Check(f"rms <= {rms_bound:.2f}", _le(cell.rms_px, rms_bound)),
                Check(f"max <= {max_bound:.2f}", _le(cell.max_px, max_bound)),
                Check("0 exits", cell.exits == 0), Check("0 forbidden", cell.forbidden == 0),
                own]
    elif info.kind == "combined":
        rms_bound = max(COMBINED_RMS_PX, COMBINED_FACTOR * own_rms)
        out += [Check(f"rms <= {rms_bound:.2f}", _le(cell.rms_px, rms_bound)), own]
    elif info.kind == "intrinsics":
        out.append(Check(f"max <= {INTRINSICS_MAX_PX:g}", _le(cell.max_px, INTRINSICS_MAX_PX)))
    elif (info.kind == "noise" and cell.reference == exp1_reference
          and _same_te(cell.Te_s, NOISE_TE_S)
          and _number(info.keys.get("measurement.noise_px")) == NOISE_PX):
        out += [Check(f"dw <= {NOISE_DW_RADPS:g}", _le(cell.dw_rms_radps, NOISE_DW_RADPS)),
                Check(f"rms <= {NOISE_RMS_PX:g}", _le(cell.rms_px, NOISE_RMS_PX))]
    if cell.reference == exp1_reference and _same_te(cell.Te_s, FAST_TE_S):
        out += [Check("mean v > 0", math.isfinite(cell.mean_v_mps) and cell.mean_v_mps > 0),
                Check(f"dw <= {FAST_DW_RADPS:g}", _le(cell.dw_rms_radps, FAST_DW_RADPS))]
    if out and not cell.completed:
        out.append(Check("completed", False))
    return out


@dataclass(frozen=True)
class Judged:
    """A cell with its targets."""

    cell: Cell
    checks: tuple[Check, ...]

    @property
    def verdict(self) -> str:
        """``yes``, ``no (what failed)`` or ``""`` where no target applies."""
        if not self.checks:
            return ""
        failed = [c.text for c in self.checks if not c.met]
        return "yes" if not failed else "no (" + ", ".join(failed) + ")"


def _order(values: Iterable[str], first: Sequence[str]) -> list[str]:
    seen = list(dict.fromkeys(values))
    return [v for v in first if v in seen] + [v for v in seen if v not in first]


def judge(cells: Sequence[Cell], rows: Sequence[RowInfo],
          exp1_reference: str = EXP1_REFERENCE) -> list[Judged]:
    """Every cell with its targets, ordered by row (the campaign's order), controller,
    period (longest first), reference and estimator."""
    info = {r.name: r for r in rows}
    perfect_rows = {r.name for r in rows if r.kind == "perfect"}
    perfect = {c.where: c for c in cells if c.row in perfect_rows}
    row_order = {name: i for i, name in enumerate(_order((c.row for c in cells),
                                                         [r.name for r in rows]))}
    ctrl_order = {n: i for i, n in enumerate(_order((c.controller for c in cells),
                                                    list(CONTROLLER_NAMES)))}
    ref_order = {n: i for i, n in enumerate(dict.fromkeys(c.reference for c in cells))}
    ordered = sorted(cells, key=lambda c: (row_order[c.row], ctrl_order[c.controller],
                                           -c.Te_s if math.isfinite(c.Te_s) else 0.0,
                                           ref_order[c.reference], c.estimator))
    return [Judged(c, tuple(targets(c, info.get(c.row), perfect.get(c.where), exp1_reference)))
            for c in ordered]


def fmt_number(x: float, spec: str = ".2f") -> str:
    """``x`` formatted, or ``n/a`` (not measured)."""
    return "n/a" if not math.isfinite(x) else format(x, spec)


def fmt_count(x: float) -> str:
    """A count, or ``n/a`` (not measured)."""
    return "n/a" if not math.isfinite(x) else str(round(x))


CONTROLLER_NAMES = {"flat": "Flat-MPC", "nonlinear": "NL-MPC", "ibvs": "IBVS",
                    "flat_feedback": "flat feedback"}


def matrix_table(judged: Sequence[Judged], estimator: str, with_targets: bool) -> list[str]:
    """The markdown table of one estimator's cells (``with_targets``: the target column)."""
    head = ["row", "controller", "Te (s)", "reference", "rms px", "max px", "exits",
            "forbidden", "dw rms (rad/s)", "mean v (m/s)", "status"]
    if with_targets:
        head.append("target met")
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for j in judged:
        c = j.cell
        if c.estimator != estimator:
            continue
        cells = [c.row, CONTROLLER_NAMES.get(c.controller, c.controller), fmt_number(c.Te_s, "g"),
                 c.reference, fmt_number(c.rms_px, ".2f"), fmt_number(c.max_px, ".2f"), fmt_count(c.exits),
                 fmt_count(c.forbidden), fmt_number(c.dw_rms_radps, ".3f"), fmt_number(c.mean_v_mps, ".3f"),
                 "completed" if c.completed else "**not completed**"]
        if with_targets:
            cells.append(j.verdict or "—")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def matrix_markdown(judged: Sequence[Judged], title: str = "Plant-mismatch matrix") -> str:
    """The matrix twice, the paper's IMC then the estimator (with the targets), and a count
    of the targets met."""
    estimators = _order((j.cell.estimator for j in judged), list(ESTIMATORS))
    lines = [f"# {title}", "",
             "rms and max of the image error after the transient (px); exits: steps with the "
             "robot's image point outside the image; forbidden: steps inside a forbidden area "
             "(beyond 3 x the noise); dw rms: the rms change of w per period after 5 s; mean v: "
             "the mean commanded v after the transient (< 0: driving backwards).", ""]
    for est in estimators:
        with_targets = est == TARGET_ESTIMATOR
        lines += [f"## {ESTIMATORS.get(est, est)}", "",
                  *matrix_table(judged, est, with_targets), ""]
    applied = [j for j in judged if j.checks]
    if applied:
        met = [j for j in applied if j.verdict == "yes"]
        lines += ["## Targets", "",
                  f"{len(met)} of {len(applied)} cells with a target meet it (Flat-MPC and "
                  f"NL-MPC with the estimator; see `report/campaign/matrix.py`).", ""]
        missed = [j for j in applied if j.verdict != "yes"]
        for j in missed:
            c = j.cell
            lines.append(f"- {c.row}, {CONTROLLER_NAMES.get(c.controller, c.controller)}, Te "
                         f"{c.Te_s:g} s, {c.reference}: {j.verdict}")
        if missed:
            lines.append("")
    return "\n".join(lines)


@dataclass(frozen=True)
class FigureSeries:
    """What the figure draws for one controller and estimator: per row, the value on the
    headline reference and period (NaN: none), and the range over every reference and
    period."""

    controller: str
    estimator: str
    value: tuple[float, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]


def figure_series(cells: Sequence[Cell], rows: Sequence[str], reference: str = EXP1_REFERENCE,
                  Te_s: float = 0.1, metric: str = "rms_px") -> list[FigureSeries]:
    """The series of ``report.figures.robustness_figure``: per controller and estimator,
    ``metric`` of the completed runs per row."""
    out = []
    controllers = _order((c.controller for c in cells), list(CONTROLLER_NAMES))
    estimators = _order((c.estimator for c in cells), list(ESTIMATORS))
    for ctrl in controllers:
        for est in estimators:
            value, low, high = [], [], []
            for row in rows:
                mine = [c for c in cells if c.controller == ctrl and c.estimator == est
                        and c.row == row and c.completed and math.isfinite(getattr(c, metric))]
                ys = [float(getattr(c, metric)) for c in mine]
                head = [float(getattr(c, metric)) for c in mine
                        if c.reference == reference and _same_te(c.Te_s, Te_s)]
                value.append(head[0] if head else math.nan)
                low.append(min(ys) if ys else math.nan)
                high.append(max(ys) if ys else math.nan)
            out.append(FigureSeries(ctrl, est, tuple(value), tuple(low), tuple(high)))
    return out
