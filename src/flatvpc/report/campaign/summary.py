"""A campaign's summary: ``summary.md`` (per-controller tables) and ``figures/`` (each
metric against each varied key, one line per controller).

Everything here reads only the results table, so a summary can be written again from a
``results.parquet`` alone. matplotlib is imported when the figures are drawn, and through
its object interface (``Figure`` and the Agg canvas): no backend is chosen for the
process, and importing this module never touches matplotlib's global state.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flatvpc.report.atomic import atomic_file, write_file_atomic
from flatvpc.report.campaign.matrix import fmt_count, fmt_number

if TYPE_CHECKING:
    import pyarrow as pa  # type: ignore[import-untyped]
    from matplotlib.axes import Axes

    from flatvpc.report.campaign.spec import Campaign, Entry

#: A run succeeds when its largest image error after the transient is below this (px).
SUCCESS_PX = 5.0
#: The metrics drawn against every varied key.
FIGURE_METRICS = ("max_px_after_transient", "rms_px_after_transient")
#: Counts also drawn when some run has a non-zero one (baselines ignore the forbidden areas).
FIGURE_COUNTS = ("violations_forbidden",)
#: Band of the figures: these percentiles of the runs in each bin.
BAND_PERCENTILES = (10.0, 90.0)
#: Bins of a continuous key: about sqrt(runs per controller), within these bounds.
MIN_BINS, MAX_BINS = 3, 12

COMPLETED, FAULT, FAILED = "completed", "fault", "failed"
_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf")


# ----------------------------------------------------------------------------------------
# The table as columns


@dataclass(frozen=True)
class _Columns:
    """The results table as numpy columns: numbers as float (null -> NaN), text as str."""

    names: tuple[str, ...]
    data: dict[str, np.ndarray]

    @classmethod
    def of(cls, table: pa.Table) -> _Columns:
        import pyarrow as pa

        data: dict[str, np.ndarray] = {}
        for name in table.column_names:
            col = table.column(name)
            t = col.type
            if pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t):
                data[name] = np.array([math.nan if v is None else float(v) for v in col.to_pylist()],
                                      dtype=float)
            else:
                data[name] = np.array(["" if v is None else str(v) for v in col.to_pylist()],
                                      dtype=object)
        return cls(tuple(table.column_names), data)

    def number(self, name: str, n: int) -> np.ndarray:
        """A numeric column, or NaN everywhere when the table has none of that name."""
        col = self.data.get(name)
        if col is None or col.dtype == object:
            return np.full(n, math.nan)
        return col

    def text(self, name: str, n: int) -> np.ndarray:
        col = self.data.get(name)
        return np.full(n, "", dtype=object) if col is None else col.astype(str).astype(object)


@dataclass(frozen=True)
class Axis:
    """A varied key as the figures' horizontal axis: ``x`` per row (NaN: no value there).

    A continuous key (``uniform``, ``normal``) gives its value, or for a list-valued key
    its magnitude, the largest absolute component. A discrete key (``choice``, ``grid``)
    gives the position of its value among ``labels`` (``unset`` included: its column holds
    null), so that every level has a place on the axis.
    """

    key: str
    label: str
    x: np.ndarray
    labels: tuple[str, ...] | None = None

    @property
    def discrete(self) -> bool:
        return self.labels is not None


def _level_value(value: object) -> object:
    """A discrete key's component as a level: None for a null (``unset``), NaN included
    (NaN never equals itself, so each would be a level of its own)."""
    if (isinstance(value, float) and math.isnan(value)) or value == "":
        return None
    return value


def _level_text(value: object) -> str:
    if value is None:
        return "unset"
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else f"{value:g}"
    return str(value)


def _level_order(level: tuple[object, ...]) -> tuple[int, tuple[object, ...]]:
    """unset first, then numbers in order, then text."""
    if all(v is None for v in level):
        return (0, ())
    if all(isinstance(v, float) for v in level):
        return (1, level)
    return (2, tuple(str(v) for v in level))


def axis_of(cols: _Columns, entry: Entry, n: int) -> Axis | None:
    """The axis of a campaign entry; None where the table has none of its columns."""
    names = [c for c in entry.columns if c in cols.data]
    if not names:
        return None
    arrays = [cols.data[c] for c in names]
    if entry.law in ("choice", "grid"):
        rows = [tuple(_level_value(v) for v in r) for r in zip(*arrays, strict=True)] if n else []
        levels = sorted(set(rows), key=_level_order)
        code = {level: float(i) for i, level in enumerate(levels)}
        labels = tuple(", ".join(_level_text(v) for v in level) for level in levels)
        if len(names) > 1:
            labels = tuple(f"[{t}]" for t in labels)
        return Axis(entry.key, key_label(entry.key),
                    np.array([code[r] for r in rows], dtype=float), labels)
    numeric = [a for a in arrays if a.dtype != object]
    if not numeric:
        return None
    if entry.width is None:
        return Axis(entry.key, key_label(entry.key), numeric[0])
    with np.errstate(invalid="ignore"):
        magnitude = np.max(np.abs(np.column_stack(numeric)), axis=1)
    return Axis(entry.key, key_label(entry.key, magnitude=True), magnitude)


# ----------------------------------------------------------------------------------------
# Statistics


@dataclass(frozen=True)
class ControllerStats:
    """One row of the summary table."""

    controller: str
    runs: int
    completed: int
    faults: int
    failed: int
    successes: int
    median_px: float
    p90_px: float
    max_px: float
    violations: dict[str, float]
    not_converged_steps: float

    @property
    def success_rate(self) -> float:
        """Runs under SUCCESS_PX after the transient, among the completed runs (NaN if none)."""
        return self.successes / self.completed if self.completed else math.nan


def _finite(x: np.ndarray) -> np.ndarray:
    out: np.ndarray = x[np.isfinite(x)]
    return out


def _stat(x: np.ndarray, q: float | None) -> float:
    x = _finite(x)
    if x.size == 0:
        return math.nan
    return float(np.max(x)) if q is None else float(np.percentile(x, q))


def violation_kinds(cols: _Columns) -> list[str]:
    """The kinds of ``violations_KIND`` columns, in table order."""
    return [name.removeprefix("violations_") for name in cols.names
            if name.startswith("violations_")]


def controller_stats(cols: _Columns, n: int, controller: str, mask: np.ndarray) -> ControllerStats:
    """The statistics of the runs of ``mask`` (one controller, maybe one grid value)."""
    status = cols.text("status", n)[mask]
    done = status == COMPLETED
    err = cols.number("max_px_after_transient", n)[mask]
    err_done = err[done]
    with np.errstate(invalid="ignore"):
        successes = int(np.sum(err_done < SUCCESS_PX))
    viol = {kind: float(np.nansum(cols.number(f"violations_{kind}", n)[mask]))
            for kind in violation_kinds(cols)}
    return ControllerStats(
        controller=controller, runs=int(mask.sum()), completed=int(done.sum()),
        faults=int(np.sum(status == FAULT)), failed=int(np.sum(status == FAILED)),
        successes=successes, median_px=_stat(err_done, 50.0), p90_px=_stat(err_done, 90.0),
        max_px=_stat(err_done, None), violations=viol,
        not_converged_steps=float(np.nansum(cols.number("not_converged_steps", n)[mask])))


def _controllers(cols: _Columns, n: int, campaign: Campaign) -> list[str]:
    """The campaign's controllers in its order, then any other the table holds."""
    present = list(dict.fromkeys(cols.text("controller", n).tolist()))
    listed = list(campaign.controllers)
    return [c for c in listed if c in present] + [c for c in present if c not in listed]


# ----------------------------------------------------------------------------------------
# Markdown


def _rate(s: ControllerStats) -> str:
    if not s.completed:
        return "n/a (0 completed)"
    return f"{100.0 * s.success_rate:.1f} % ({s.successes}/{s.completed})"


def _table(stats: Sequence[ControllerStats], kinds: Sequence[str],
           first: Sequence[tuple[str, Sequence[str]]] = ()) -> list[str]:
    """A markdown table; ``first``: leading columns (header, one value per row)."""
    head = [h for h, _ in first] + [
        "controller", "runs", f"success (< {SUCCESS_PX:g} px)", "median px", "p90 px", "max px",
        *[f"violations: {k}" for k in kinds], "not converged steps", "faults", "failed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for i, s in enumerate(stats):
        cells = [vals[i] for _, vals in first] + [
            f"`{s.controller}`", str(s.runs), _rate(s), fmt_number(s.median_px), fmt_number(s.p90_px),
            fmt_number(s.max_px), *[fmt_count(s.violations.get(k, math.nan)) for k in kinds],
            fmt_count(s.not_converged_steps), str(s.faults), str(s.failed)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")


def summary_markdown(cols: _Columns, n: int, campaign: Campaign,
                     figures: Sequence[Path] = (), matrix: Path | None = None) -> str:
    """The text of ``summary.md`` (``matrix``: the matrix's file, linked, if written)."""
    controllers = _controllers(cols, n, campaign)
    kinds = violation_kinds(cols)
    ctrl = cols.text("controller", n)
    stats = [controller_stats(cols, n, c, ctrl == c) for c in controllers]
    facts = [f"{n} runs", f"base scenario `{campaign.spec.base}`", f"{campaign.samples} samples",
             f"seed {campaign.seed}"]
    if campaign.entries:
        facts.append("varied: " + ", ".join(f"`{e.key}` ({e.law})" for e in campaign.entries))
    lines = [f"# Campaign `{campaign.name}`", "", "; ".join(facts) + ".", "",
             f"A run succeeds when its largest image error after the transient "
             f"(`max_px_after_transient`) is below {SUCCESS_PX:g} px. The success rate and the "
             "error statistics are over the completed runs; a *fault* ended early (the robot "
             "left the view, the controller stopped it), a *failed* run raised an error and has "
             "no metrics. Violations and non-converged steps are summed over all runs.", "",
             "## Per controller", "", *_table(stats, kinds), ""]
    for group, cases in campaign.groups.items():
        names = cols.text(group, n)
        rows_g: list[ControllerStats] = []
        case_text: list[str] = []
        for c in controllers:
            for case in cases:
                mask = (ctrl == c) & (names == case.name)
                if mask.any():
                    rows_g.append(controller_stats(cols, n, c, mask))
                    case_text.append(case.name)
        if rows_g:
            lines += [f"## Per controller and `{group}`", "",
                      *_table(rows_g, kinds, first=[(f"`{group}`", case_text)]), ""]
    if matrix is not None:
        lines += ["## The matrix", "",
                  f"Per row, controller, period and reference, with the targets: "
                  f"[{matrix.name}]({matrix.name}), drawn in [figures/{ROBUSTNESS_FIGURE}]"
                  f"(figures/{ROBUSTNESS_FIGURE}).", ""]
    for entry in campaign.entries:
        if entry.law != "grid":
            continue
        axis = axis_of(cols, entry, n)
        if axis is None or axis.labels is None:
            continue
        rows: list[ControllerStats] = []
        level_text: list[str] = []
        for c in controllers:
            for code, label in enumerate(axis.labels):
                mask = (ctrl == c) & (axis.x == code)
                if mask.any():
                    rows.append(controller_stats(cols, n, c, mask))
                    level_text.append(label)
        lines += [f"## Per controller and `{entry.key}`", "",
                  *_table(rows, kinds, first=[(f"`{entry.key}`", level_text)]), ""]
    failed = cols.text("status", n) == FAILED
    if failed.any():
        errors = cols.text("error", n)[failed]
        ids = cols.text("run_id", n)[failed]
        lines += ["## Failed runs", ""]
        shown = 20
        for rid, err in list(zip(ids, errors, strict=True))[:shown]:
            first_line = err.splitlines()[0] if err else ""
            lines.append(f"- `{rid}`: {first_line}")
        if failed.sum() > shown:
            lines.append(f"- ... and {int(failed.sum()) - shown} more (see `results.parquet`)")
        lines.append("")
    if figures:
        lines += ["## Figures", "",
                  f"Each metric against each varied key, per controller: the median of the "
                  f"completed runs in each bin of the key, with the band from the "
                  f"{BAND_PERCENTILES[0]:g}th to the {BAND_PERCENTILES[1]:g}th percentile; dots "
                  "are single runs, crosses the runs that ended in a fault.", ""]
        lines += [f"- [{p.stem}](figures/{p.name})" for p in figures]
        lines.append("")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------
# Figures


@dataclass(frozen=True)
class Binned:
    """A binned median with its band: one entry per non-empty bin."""

    x: np.ndarray
    median: np.ndarray
    low: np.ndarray
    high: np.ndarray
    count: np.ndarray


def binned_median(x: np.ndarray, y: np.ndarray, edges: np.ndarray | None) -> Binned:
    """The median and the BAND_PERCENTILES of ``y`` in each bin of ``x``; ``edges`` None:
    one bin per distinct value of ``x``. Pairs with a NaN are left out, and so are empty
    bins."""
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    groups: list[np.ndarray]
    if edges is None:
        groups = [x == v for v in np.unique(x)]
    else:
        idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2)
        groups = [idx == i for i in range(len(edges) - 1)]
    rows = []
    for g in groups:
        if g.any():
            yy = y[g]
            lo, hi = np.percentile(yy, BAND_PERCENTILES)
            rows.append((float(np.median(x[g])), float(np.median(yy)), float(lo), float(hi),
                         int(g.sum())))
    a = np.array(rows, dtype=float).reshape(-1, 5)
    return Binned(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4].astype(int))


def _edges(x: np.ndarray, runs_per_line: int) -> np.ndarray:
    """Equal-width bins over a continuous key's range, about sqrt(runs) of them."""
    finite = _finite(x)
    nbins = int(np.clip(round(math.sqrt(max(runs_per_line, 1))), MIN_BINS, MAX_BINS))
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    return np.linspace(lo, hi, nbins + 1)


#: Axis labels of the metrics drawn, with their units.
METRIC_LABELS = {"max_px_after_transient": "largest image error after the transient (px)",
                 "rms_px_after_transient": "RMS image error after the transient (px)",
                 "violations_forbidden": "steps inside a forbidden area"}
#: Units of a key, from its name's suffix (the scenario's own convention).
KEY_UNITS = {"_deg": "°", "_px": "px", "_m": "m", "_s": "s", "_mps": "m/s", "_radps": "rad/s",
             "_rel": "relative"}


def metric_label(metric: str) -> str:
    """A metric's axis label with its unit (not its column name)."""
    return METRIC_LABELS.get(metric, metric.replace("_", " "))


def key_label(key: str, magnitude: bool = False) -> str:
    """A dotted key as words with its unit: ``robot.theta0_deg`` -> ``robot: theta0 (°)``;
    ``magnitude``: a list-valued key drawn as its largest absolute component."""
    section, _, name = key.rpartition(".")
    unit = next((u for suffix, u in KEY_UNITS.items() if name.endswith(suffix)), None)
    if unit is not None:
        name = name[:name.rindex("_")]
    words = name.replace("_", " ")
    text = f"{section.replace('_', ' ')}: {words}" if section else words
    if magnitude:
        text = f"{text}, largest |component|"
    return f"{text} ({unit})" if unit else text


#: One line of a figure: its legend's label and its rows.
Series = tuple[str, np.ndarray]


def _panels(cols: _Columns, n: int, controllers: Sequence[str], campaign: Campaign,
            axis: Axis) -> list[tuple[str | None, list[Series]]]:
    """The panels of a figure and their lines. Without another grid key, one panel, a
    line per controller; with one, a panel per controller and a line per grid value (the
    grid's values never share a band: each is a run of its own with the same draws)."""
    ctrl = cols.text("controller", n)
    grids = [a for e in campaign.entries if e.law == "grid" and e.key != axis.key
             and (a := axis_of(cols, e, n)) is not None and a.labels is not None]
    if not grids:
        return [(None, [(c, ctrl == c) for c in controllers])]
    levels: list[Series] = [("", np.ones(n, bool))]
    for g in grids:
        assert g.labels is not None
        levels = [(f"{text}{', ' if text else ''}{g.key} = {label}", mask & (g.x == code))
                  for text, mask in levels for code, label in enumerate(g.labels)]
    return [(c, [(text, (ctrl == c) & mask) for text, mask in levels if mask.any()])
            for c in controllers]


def _draw(ax: Axes, cols: _Columns, n: int, series: Sequence[Series], axis: Axis,
          metric: str, log_y: bool) -> None:
    status = cols.text("status", n)
    y = cols.number(metric, n)
    done = status == COMPLETED
    edges: np.ndarray | None = None
    if axis.labels is not None:  # a place per level; the controllers side by side
        ax.set_xticks(np.arange(len(axis.labels)), axis.labels,
                      rotation=30 if sum(map(len, axis.labels)) > 60 else 0)
        ax.set_xlim(-0.5, len(axis.labels) - 0.5)
    else:
        per_line = max((int(np.sum(mine & done)) for _, mine in series), default=0)
        edges = _edges(axis.x[done], per_line)
    for i, (c, mine) in enumerate(series):
        color = _COLORS[i % len(_COLORS)]
        shift = 0.08 * (i - (len(series) - 1) / 2) if axis.discrete else 0.0
        x = axis.x + shift
        sel = mine & done & np.isfinite(x) & np.isfinite(y)
        if log_y:
            sel &= y > 0
        ax.plot(x[sel], y[sel], ".", color=color, alpha=0.25, ms=4)
        faults = mine & (status == FAULT) & np.isfinite(x) & np.isfinite(y)
        if faults.any():
            ax.plot(x[faults], y[faults], "x", color=color, alpha=0.6, ms=5)
        if not sel.any():
            ax.plot([], [], "-", color=color, label=f"{c} (no completed run)")
            continue
        b = binned_median(x[sel], y[sel], edges)
        if axis.discrete:
            ax.errorbar(b.x, b.median, yerr=[b.median - b.low, b.high - b.median], color=color,
                        fmt="o", ms=5, lw=1.6, capsize=4, label=f"{c} ({int(sel.sum())} runs)")
        else:
            ax.fill_between(b.x, b.low, b.high, color=color, alpha=0.18, lw=0)
            ax.plot(b.x, b.median, "-o", color=color, ms=3.5, lw=1.6,
                    label=f"{c} ({int(sel.sum())} runs)")


def _figure(cols: _Columns, n: int, panels: Sequence[tuple[str | None, Sequence[Series]]],
            axis: Axis, metric: str, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0 if len(panels) == 1 else 4.2 * len(panels) + 0.6, 4.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), sharey=True, squeeze=False)[0]
    y = cols.number(metric, n)
    positive = _finite(y)
    positive = positive[positive > 0]
    is_count = metric.startswith("violations_") or metric.endswith("_steps")
    log_y = (not is_count and positive.size > 1
             and float(positive.max()) / float(positive.min()) > 100.0)
    for ax, (name, series) in zip(axes, panels, strict=True):
        _panel(ax, cols, n, series, axis, metric, log_y, name)
    axes[0].set_ylabel(metric_label(metric))
    lo, hi = BAND_PERCENTILES
    where = "per value" if axis.discrete else "per bin"
    fig.suptitle(f"{metric_label(metric)} against {axis.label}\nmedian {where}, {lo:g}-{hi:g} "
                 "% of the completed runs", fontsize=10)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)


def _panel(ax: Axes, cols: _Columns, n: int, series: Sequence[Series], axis: Axis,
           metric: str, log_y: bool, name: str | None) -> None:
    """One panel: its lines, the success threshold, the key's label, the legend."""
    _draw(ax, cols, n, series, axis, metric, log_y)
    if log_y:
        ax.set_yscale("log")
    if metric == "max_px_after_transient":
        ax.axhline(SUCCESS_PX, color="0.3", ls="--", lw=1, label=f"{SUCCESS_PX:g} px (success)")
    ax.set_xlabel(axis.label)
    if name is not None:
        ax.set_title(name, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)


def write_figures(cols: _Columns, n: int, campaign: Campaign, folder: Path) -> list[Path]:
    """``folder/METRIC_vs_KEY.png`` for each varied key and metric; the paths written."""
    controllers = _controllers(cols, n, campaign)
    metrics = [m for m in FIGURE_METRICS if m in cols.data]
    metrics += [m for m in FIGURE_COUNTS
                if m in cols.data and float(np.nansum(cols.number(m, n))) > 0]
    written: list[Path] = []
    for entry in campaign.entries:
        axis = axis_of(cols, entry, n)
        if axis is None or not np.isfinite(axis.x).any():
            continue
        for metric in metrics:
            path = folder / f"{_slug(metric)}_vs_{_slug(entry.key)}.png"
            folder.mkdir(parents=True, exist_ok=True)
            _figure(cols, n, _panels(cols, n, controllers, campaign, axis), axis, metric,
                    path)
            written.append(path)
    return written


#: A campaign with a case group of this name has its matrix written (``matrix``).
MATRIX_GROUP = "row"
MATRIX_FILE = "matrix.md"
ROBUSTNESS_FIGURE = "robustness.png"


def write_matrix(rows: list[dict[str, Any]], cases: list[dict[str, Any]], markdown: Path,
                 figure: Path | None, title: str) -> tuple[Path, Path | None]:
    """Write the plant-mismatch matrix of results ``rows`` (``matrix.md``) and its figure
    (``figure``, None: none); ``cases``: the campaign's ``[[case]]`` tables. Returns what
    was written."""
    from flatvpc.report.campaign import matrix as M

    infos = M.rows_of(cases)
    cells = M.cells_of(rows, M.periods_of(cases))
    judged = M.judge(cells, infos)
    write_file_atomic(markdown, M.matrix_markdown(judged, f"{title}: the plant-mismatch matrix"))
    if figure is None or not cells:
        return markdown, None
    from flatvpc.report.figures import robustness_figure

    names = [r.name for r in infos if any(c.row == r.name for c in cells)]
    te = 0.1 if any(abs(c.Te_s - 0.1) < 1e-9 for c in cells) else cells[0].Te_s
    reference = (M.EXP1_REFERENCE if any(c.reference == M.EXP1_REFERENCE for c in cells)
                 else cells[0].reference)
    fig = robustness_figure(M.figure_series(cells, names, reference, te), names,
                            f"{title}: rms image error after the transient per row",
                            f"{reference}, Te {te:g} s")
    figure.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(figure) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    return markdown, figure


def write_summary(table: pa.Table, campaign: Campaign, out: Path) -> Path:
    """Write ``out/summary.md`` and ``out/figures/`` (and, for a campaign with a ``row``
    case group, ``out/matrix.md`` and ``out/figures/robustness.png``); returns the
    summary's path."""
    out = Path(out)
    cols = _Columns.of(table)
    n = table.num_rows
    figures = write_figures(cols, n, campaign, out / "figures") if n else []
    matrix: Path | None = None
    if MATRIX_GROUP in campaign.case_columns:
        cases = [c.model_dump(mode="json", by_alias=True) for c in campaign.spec.cases]
        matrix, _ = write_matrix(table.to_pylist(), cases, out / MATRIX_FILE,
                                 out / "figures" / ROBUSTNESS_FIGURE if n else None,
                                 campaign.name)
    path = out / "summary.md"
    write_file_atomic(path, summary_markdown(cols, n, campaign, figures, matrix))
    return path

