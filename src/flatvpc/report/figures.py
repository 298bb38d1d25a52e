"""Figures of a closed-loop run: image plane, pixel error, commands, cost, floor path."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon as PolygonPatch
from matplotlib.patches import Rectangle

from flatvpc.control.config import VPCConfig
from flatvpc.control.forbidden import ForbiddenArea
from flatvpc.models.camera import Camera
from flatvpc.sim.closed_loop import ClosedLoopLog

RED, BLUE, GREEN = "#d62728", "#1f77b4", "#2ca02c"


def _area_patch(area: ForbiddenArea) -> PolygonPatch:
    """The area's outline, filled and hatched."""
    return PolygonPatch(area.outline_px(), closed=True, facecolor="0.6", edgecolor="0.2",
                        alpha=0.5, hatch="//")


def _save(fig: plt.Figure, out: Path, name: str, pdf: bool) -> list[Path]:
    fig.tight_layout()
    paths = [out / f"{name}.png"]
    fig.savefig(paths[0], dpi=120)
    if pdf:
        paths.append(out / f"{name}.pdf")
        fig.savefig(paths[1])
    plt.close(fig)
    return paths


def image_plane(log: ClosedLoopLog, camera: Camera, forbidden: tuple[ForbiddenArea, ...],
                title: str) -> plt.Figure:
    w, h = camera.intrinsics.width_px, camera.intrinsics.height_px
    fig, ax = plt.subplots(figsize=(7.5, 6))
    ax.add_patch(Rectangle((0, 0), w, h, fill=False, edgecolor="k", lw=1.5, label="image borders"))
    for i, area in enumerate(forbidden):
        patch = _area_patch(area)
        if i == 0:
            patch.set_label("forbidden area")
        ax.add_patch(patch)
    ax.plot(*log.reference_px.T, color=RED, lw=1.5, label="reference")
    ax.plot(*log.process_px.T, color=BLUE, lw=1.2, label="process (robot)")
    ax.plot(*log.model_px.T, color=GREEN, lw=1.0, ls="--", label="internal model")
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
    ax.legend(loc="best", fontsize=8)
    return fig


def pixel_error(log: ClosedLoopLog, transient_s: float, title: str) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(7.5, 3.5))
    err = log.reference_px - log.process_px
    ax.plot(log.t_s, err[:, 0], lw=1, label="u error")
    ax.plot(log.t_s, err[:, 1], lw=1, label="v error")
    ax.plot(log.t_s, log.error_px, color="k", lw=1.2, label="|error|")
    ax.axvline(transient_s, color="0.5", ls=":", label="end of transient")
    ax.axhspan(-5, 5, color="0.9", zorder=0, label="±5 px")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("image error (px)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    return fig


def commands(log: ClosedLoopLog, config: VPCConfig, title: str) -> plt.Figure:
    fig, axes = plt.subplots(2, 1, figsize=(7.5, 5), sharex=True)
    for i, (ax, label) in enumerate(zip(axes, ("v (m/s)", "w (rad/s)"), strict=True)):
        ax.step(log.t_s, log.u[:, i], where="post", color=BLUE, lw=1.2, label="command")
        for bound in (config.limits.u_min, config.limits.u_max):
            if bound is not None and np.isfinite(bound[i]):
                ax.axhline(bound[i], color=RED, ls="--", lw=1)
        ax.set_ylabel(label)
    axes[0].set_title(title)
    axes[1].set_xlabel("t (s)")
    axes[0].legend(["command", "bounds"], fontsize=8, loc="upper right")
    return fig


def cost(log: ClosedLoopLog, title: str) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(7.5, 3.5))
    c = np.array([r.cost for r in log.results])
    ax.semilogy(log.t_s, np.maximum(c, 1e-6), color="k", lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("cost J (px²)")
    ax.set_title(title)
    return fig


def floor_path(log: ClosedLoopLog, camera: Camera, title: str) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(6.5, 6))
    ref_floor = camera.back_project(log.reference_px)
    ax.plot(*ref_floor.T, color=RED, lw=1.5, label="reference (seen by the true camera)")
    ax.plot(log.state_m_rad[:, 0], log.state_m_rad[:, 1], color=BLUE, lw=1.2, label="robot")
    x0 = log.state_m_rad[0]
    ax.arrow(x0[0], x0[1], 0.05 * np.cos(x0[2]), 0.05 * np.sin(x0[2]), color=BLUE, width=0.004)
    c = camera.center_m
    ax.plot(c[0], c[1], "k^", ms=9, label=f"camera ({c[2]:.2f} m high)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    return fig


def write_figures(log: ClosedLoopLog, config: VPCConfig, camera: Camera,
                  forbidden: tuple[ForbiddenArea, ...], transient_s: float, out: Path,
                  title: str, pdf: bool = False) -> list[Path]:
    """Write the five figures into ``out``; returns the files written."""
    paths = []
    paths += _save(image_plane(log, camera, forbidden, f"{title}: image plane"), out, "image_plane", pdf)
    paths += _save(pixel_error(log, transient_s, f"{title}: pixel error"), out, "pixel_error", pdf)
    paths += _save(commands(log, config, f"{title}: commands"), out, "commands", pdf)
    paths += _save(cost(log, f"{title}: cost"), out, "cost", pdf)
    paths += _save(floor_path(log, camera, f"{title}: floor path"), out, "floor_path", pdf)
    return paths
