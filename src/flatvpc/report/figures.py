"""Figures of a closed-loop run: image plane, pixel error, commands, cost, floor path, solve
time.

Drawn on ``matplotlib.figure.Figure`` objects with the Agg canvas, never through pyplot:
importing this module (or writing figures) leaves matplotlib's backend and a notebook's
figures alone. The reference is drawn dashed, on top of the curves that follow it, except
in the image plane, where it lies beneath the robot's path (so that the path's excursions
into a forbidden area, marked, stay in sight); the legends sit outside the data.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon as PolygonPatch
from matplotlib.patches import Rectangle
from numpy.typing import NDArray

from flatvpc.control.config import VPCConfig
from flatvpc.control.forbidden import ForbiddenArea
from flatvpc.models.camera import Camera
from flatvpc.sim.closed_loop import ClosedLoopLog

RED, BLUE, GREEN, GREY = "#d62728", "#1f77b4", "#2ca02c", "0.45"
#: the reference over what follows it: dashed, drawn last
REFERENCE = {"color": RED, "lw": 1.6, "ls": (0, (5, 3)), "zorder": 5}
#: the image plane's reference: beneath the paths, thinner and faint, still seen
REFERENCE_BENEATH = {"color": RED, "lw": 1.0, "ls": (0, (4, 3)), "alpha": 0.7, "zorder": 2}
#: the robot's steps inside a forbidden area
VIOLATION = {"marker": "x", "color": "#7b2cbf", "s": 22, "lw": 1.2, "zorder": 6}
LEGEND_OUTSIDE = {"loc": "upper left", "bbox_to_anchor": (1.02, 1.0), "fontsize": 8,
                  "borderaxespad": 0.0}


def _figure(width_in: float, height_in: float, rows: int = 1,
            sharex: bool = False) -> tuple[Figure, Any]:
    """A figure on its own Agg canvas and its axes (an array of ``rows`` when > 1)."""
    fig = Figure(figsize=(width_in, height_in))
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, 1, sharex=sharex)


def _area_patch(area: ForbiddenArea) -> PolygonPatch:
    """The area's outline, filled and hatched."""
    return PolygonPatch(area.outline_px(), closed=True, facecolor="0.6", edgecolor="0.2",
                        alpha=0.5, hatch="//")


def _save(fig: Figure, out: Path, name: str, pdf: bool) -> list[Path]:
    """PNG (and PDF), cropped to what is drawn: the legends outside the axes included."""
    paths = [out / f"{name}.png"] + ([out / f"{name}.pdf"] if pdf else [])
    for path in paths:
        fig.savefig(path, dpi=120, bbox_inches="tight", pad_inches=0.1)
    return paths


def forbidden_steps(process_px: NDArray[np.float64], forbidden: tuple[ForbiddenArea, ...],
                    tol_px: float) -> NDArray[np.bool_]:
    """The steps whose true image point is deeper than ``tol_px`` inside an area: the
    rule ``metrics.violations`` counts by, so that the marks match ``violations.forbidden``."""
    inside = np.zeros(len(process_px), bool)
    for area in forbidden:
        inside |= area.clearance(process_px)[0] < -tol_px
    return inside


def image_plane(log: ClosedLoopLog, camera: Camera, forbidden: tuple[ForbiddenArea, ...],
                title: str, model_label: str = "internal model",
                tol_forbidden_px: float = 1e-6) -> Figure:
    """The image: borders, forbidden areas, the reference beneath, the internal model
    (``model_label`` says why it is off, e.g. a calibration error), the robot on top and
    its steps inside a forbidden area marked (deeper than ``tol_forbidden_px``)."""
    w, h = camera.intrinsics.width_px, camera.intrinsics.height_px
    fig, ax = _figure(9.0, 5.6)
    ax.add_patch(Rectangle((0, 0), w, h, fill=False, edgecolor="k", lw=1.5, label="image borders"))
    for i, area in enumerate(forbidden):
        patch = _area_patch(area)
        if i == 0:
            patch.set_label("forbidden area")
        ax.add_patch(patch)
    ax.plot(*log.reference_px.T, label="reference", **REFERENCE_BENEATH)
    ax.plot(*log.model_px.T, color=GREEN, lw=1.0, zorder=3, label=model_label)
    ax.plot(*log.process_px.T, color=BLUE, lw=1.4, zorder=4, label="process (robot)")
    inside = forbidden_steps(log.process_px, forbidden, tol_forbidden_px)
    if inside.any():
        ax.scatter(*log.process_px[inside].T, label=f"in a forbidden area ({int(inside.sum())} "
                   "steps)", **VIOLATION)
    x0 = log.state_m_rad[0]
    p0 = camera.project(x0[:2])
    p1 = camera.project(x0[:2] + 0.05 * np.array([np.cos(x0[2]), np.sin(x0[2])]))
    ax.annotate("", xy=(float(p1[0]), float(p1[1])), xytext=(float(p0[0]), float(p0[1])),
                arrowprops={"arrowstyle": "->", "color": BLUE, "lw": 2})
    ax.plot(*p0, "o", color=BLUE, ms=7, label="start posture")
    ax.set_xlim(-0.05 * w, 1.05 * w)
    ax.set_ylim(1.05 * h, -0.05 * h)  # v axis down, as in the image
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(title)
    ax.legend(**LEGEND_OUTSIDE)
    return fig


def pixel_error(log: ClosedLoopLog, transient_s: float, title: str) -> Figure:
    fig, ax = _figure(9.0, 3.6)
    err = log.reference_px - log.process_px
    ax.plot(log.t_s, err[:, 0], lw=1, label="u error")
    ax.plot(log.t_s, err[:, 1], lw=1, label="v error")
    ax.plot(log.t_s, log.error_px, color="k", lw=1.2, label="|error|")
    ax.axvline(transient_s, color="0.5", ls=":", label="end of transient")
    ax.axhspan(-5, 5, color="0.9", zorder=0, label="±5 px")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("image error (px)")
    ax.set_title(title)
    ax.legend(**LEGEND_OUTSIDE)
    return fig


def commands(log: ClosedLoopLog, config: VPCConfig, title: str) -> Figure:
    fig, axes = _figure(9.0, 5.0, rows=2, sharex=True)
    for i, (ax, label) in enumerate(zip(axes, ("v (m/s)", "w (rad/s)"), strict=True)):
        ax.step(log.t_s, log.u[:, i], where="post", color=BLUE, lw=1.2, label="command")
        drawn = False
        for bound in (config.limits.u_min, config.limits.u_max):
            if bound is not None and np.isfinite(bound[i]):
                ax.axhline(bound[i], color=RED, ls="--", lw=1,
                           label=None if drawn else "bounds (eq. 7)")
                drawn = True
        ax.set_ylabel(label)
        ax.legend(**LEGEND_OUTSIDE)
    axes[0].set_title(title)
    axes[1].set_xlabel("t (s)")
    return fig


def cost(log: ClosedLoopLog, title: str) -> Figure:
    fig, ax = _figure(9.0, 3.6)
    c = np.array([r.cost for r in log.results])
    ax.semilogy(log.t_s, np.maximum(c, 1e-6), color="k", lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("cost J (px²)")
    ax.set_title(title)
    return fig


def floor_path(log: ClosedLoopLog, camera: Camera, title: str) -> Figure:
    """The floor seen from above; the axes fit the paths (the camera, often far off, is
    an arrow at the border towards it when it is outside them)."""
    fig, ax = _figure(8.0, 5.6)
    ref_floor = camera.back_project(log.reference_px)
    xy = log.state_m_rad[:, :2]
    ax.plot(*xy.T, color=BLUE, lw=1.2, label="robot")
    ax.plot(*ref_floor.T, label="reference (seen by the true camera)", **REFERENCE)
    x0 = log.state_m_rad[0]
    ax.arrow(x0[0], x0[1], 0.05 * np.cos(x0[2]), 0.05 * np.sin(x0[2]), color=BLUE, width=0.004)
    pts = np.vstack((xy, ref_floor[np.all(np.isfinite(ref_floor), axis=1)]))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.08 * max(float(np.max(hi - lo)), 0.1)
    lo, hi = lo - pad, hi + pad
    c = camera.center_m
    shown = np.clip(c[:2], lo, hi)
    off = c[:2] - shown  # where the camera is beyond the view: a border arrow towards it
    marker = ("k^" if not off.any() else
              ("k>" if off[0] > 0 else "k<") if abs(off[0]) >= abs(off[1]) else
              ("k^" if off[1] > 0 else "kv"))
    where = "" if not off.any() else f", off this view at ({c[0]:.2f}, {c[1]:.2f}) m"
    ax.plot(*shown, marker, ms=9, clip_on=False, label=f"camera ({c[2]:.2f} m high{where})")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(**LEGEND_OUTSIDE)
    return fig


def solve_time(log: ClosedLoopLog, Te_s: float, title: str) -> Figure:
    """Each step's controller time against the period's budget ``Te_s`` (log scale)."""
    fig, ax = _figure(9.0, 3.6)
    ms = np.asarray(log.solve_ms)
    step = f" ({log.step})" if log.step else ""  # compiled or pure Python: 8-28x apart
    ax.semilogy(log.t_s[:ms.size], ms, color=BLUE, lw=0.8, label=f"controller step{step}")
    ax.axhline(1e3 * Te_s, color=RED, ls="--", lw=1.2, label=f"period Te = {1e3 * Te_s:g} ms")
    ax.axhline(float(np.median(ms)), color=GREY, ls=":", lw=1.2,
               label=f"median {np.median(ms):.3f} ms{step}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("time per step (ms)")
    ax.set_title(title)
    ax.legend(**LEGEND_OUTSIDE)
    return fig


def table1_figure(rows: list[dict[str, Any]], title: str = "Table 1") -> Figure:
    """Table 1 as bars: the criterion and the median time per step of each simulation,
    NL-MPC beside Flat-MPC (``rows``: ``table1.json``'s)."""
    fig, axes = _figure(9.0, 5.0, rows=2, sharex=True)
    sims = list(dict.fromkeys(r["simulation"] for r in rows))
    by = {(r["simulation"], r["controller"]): r for r in rows}
    x = np.arange(len(sims))
    for i, (model, color, label) in enumerate((("nonlinear", GREEN, "NL-MPC"),
                                               ("flat", BLUE, "Flat-MPC"))):
        for ax, key in zip(axes, ("criterion_px", "median_ms"), strict=True):
            values = [by[(s, model)][key] for s in sims]
            bars = ax.bar(x + (i - 0.5) * 0.38, values, 0.38, color=color, label=label)
            ax.bar_label(bars, fmt="%.3g", fontsize=7, padding=1)
    for ax in axes:
        ax.margins(y=0.15)  # room for the bars' labels
    axes[0].set_ylabel("criterion (px)")
    axes[1].set_ylabel("median time per step (ms)")
    axes[1].set_xticks(x, sims)
    axes[0].set_title(title)
    axes[0].legend(**LEGEND_OUTSIDE)
    return fig


#: the robustness figure: the smallest value a log axis shows (0 px is drawn there)
ROBUSTNESS_FLOOR_PX = 1e-2
#: the robustness figure's look of each estimator: (colour, marker, legend's name)
ROBUSTNESS_STYLE = {"none": (RED, "o", "paper's IMC"), "ekf": (BLUE, "s", "estimator (EKF)")}


def robustness_figure(series: Sequence[Any], rows: Sequence[str], title: str,
                      headline: str, ylabel: str = "rms image error after the transient (px)",
                      target_px: float | None = 1.0) -> Figure:
    """The plant-mismatch matrix in one figure: a panel per controller, the rows along x,
    per estimator a marker at the headline cell (``headline``: which reference and period)
    and a bar over the range of every reference and period, on a log axis; a dashed line at
    ``target_px``. ``series``: ``report.campaign.matrix.FigureSeries``."""
    controllers = list(dict.fromkeys(s.controller for s in series))
    cols = 2 if len(controllers) > 1 else 1
    nrows = (len(controllers) + cols - 1) // cols
    fig = Figure(figsize=(6.2 * cols, 3.6 * nrows + 1.6))
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(nrows, cols, sharey=True, squeeze=False)).ravel()
    x = np.arange(len(rows))
    estimators = list(dict.fromkeys(s.estimator for s in series))
    for ax, ctrl in zip(axes, controllers, strict=False):
        for i, est in enumerate(estimators):
            mine = [s for s in series if s.controller == ctrl and s.estimator == est]
            if not mine:
                continue
            s = mine[0]
            color, marker, name = ROBUSTNESS_STYLE.get(est, (GREY, "^", est))
            shift = 0.18 * (i - (len(estimators) - 1) / 2)
            floor = ROBUSTNESS_FLOOR_PX
            low = np.maximum(np.asarray(s.low, float), floor)
            high = np.maximum(np.asarray(s.high, float), floor)
            ok = np.isfinite(low) & np.isfinite(high)
            ax.vlines(x[ok] + shift, low[ok], high[ok], color=color, alpha=0.45, lw=2.5)
            value = np.maximum(np.asarray(s.value, float), floor)
            ax.plot(x + shift, value, marker, color=color, ms=5, ls="none", label=name)
        if target_px is not None:
            ax.axhline(target_px, color="0.3", ls="--", lw=1, label=f"{target_px:g} px")
        ax.set_yscale("log")
        ax.set_title(ctrl, fontsize=10)
        ax.set_xticks(x, rows, rotation=60, ha="right", fontsize=7)
        ax.grid(True, axis="y", alpha=0.3, which="both")
    for ax in axes[len(controllers):]:
        ax.set_visible(False)
    for ax in axes[::cols]:
        ax.set_ylabel(ylabel, fontsize=8)
    axes[0].legend(fontsize=8, loc="upper left")
    fig.suptitle(f"{title}\nmarker: {headline}; bar: the range over every reference and "
                 "period", fontsize=10)
    fig.tight_layout()
    return fig


#: the loop's modes, bottom to top, on the realtime figure's state axis
MODES = ("link_down", "stopped", "coasting", "tracking")


def realtime_figure(rows: list[dict[str, Any]], Te_s: float, speedup: float,
                    title: str) -> Figure:
    """A realtime run from its ``log.csv`` rows: the latency and the lateness of each
    period against the period, the image error, and the loop's mode (link state)."""
    fig, axes = _figure(9.0, 7.0, rows=3, sharex=True)
    t = np.array([r["t_s"] for r in rows])
    period_ms = 1e3 * Te_s / speedup
    axes[0].plot(t, [r["latency_ms"] for r in rows], color=BLUE, lw=1, label="latency")
    axes[0].plot(t, [abs(r["lateness_ms"]) for r in rows], color=GREY, lw=1,
                 label="jitter (start lateness)")
    axes[0].axhline(period_ms, color=RED, ls="--", lw=1.2, label=f"period {period_ms:g} ms")
    over = [r["t_s"] for r in rows if r["overrun"]]
    if over:
        axes[0].plot(over, np.full(len(over), period_ms), "x", color=RED,
                     label=f"overrun ({len(over)})")
    axes[0].set_ylabel("ms")
    err = [float(np.hypot(r["ref_u_px"] - r["meas_u_px"], r["ref_v_px"] - r["meas_v_px"]))
           for r in rows]
    axes[1].plot(t, err, color="k", lw=1, label="|reference - detection|")
    axes[1].set_ylabel("image error (px)")
    levels = [MODES.index(r["mode"]) if r["mode"] in MODES else -1 for r in rows]
    axes[2].step(t, levels, where="post", color=BLUE, lw=1.2, label="mode")
    axes[2].set_yticks(range(len(MODES)), MODES)
    axes[2].set_ylim(-0.5, len(MODES) - 0.5)
    axes[2].set_xlabel("t (s, loop time)")
    axes[0].set_title(title)
    for ax in axes:
        ax.legend(**LEGEND_OUTSIDE)
    return fig


def write_figures(log: ClosedLoopLog, config: VPCConfig, camera: Camera,
                  forbidden: tuple[ForbiddenArea, ...], transient_s: float, out: Path,
                  title: str, pdf: bool = False,
                  model_label: str = "internal model",
                  tol_forbidden_px: float = 1e-6) -> list[Path]:
    """Write the six figures into ``out``; returns the files written. ``tol_forbidden_px``:
    ``metrics.json``'s ``forbidden_tolerance_px``."""
    figures = {
        "image_plane": image_plane(log, camera, forbidden, f"{title}: image plane", model_label,
                                   tol_forbidden_px),
        "pixel_error": pixel_error(log, transient_s, f"{title}: pixel error"),
        "commands": commands(log, config, f"{title}: commands"),
        "cost": cost(log, f"{title}: cost"),
        "floor_path": floor_path(log, camera, f"{title}: floor path"),
        "solve_time": solve_time(log, config.Te_s, f"{title}: time per step"),
    }
    return [p for name, fig in figures.items() for p in _save(fig, out, name, pdf)]
