"""Forbidden areas of the image (obstacles): the predicted process point must stay outside.

Each area gives, for image points ``uv`` (N, 2), a clearance ``g`` in pixels (> 0 outside,
< 0 inside) and its gradient (N, 2). For the circle and the ellipse the linearisation
``g + grad . d uv >= 0`` is a supporting half-plane of the convex area, so the linearised
constraint is conservative; for a polygon the face of largest clearance is used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def _as_xy(name: str, value: ArrayLike) -> FloatArray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be two finite numbers (px), got {arr.tolist()}")
    return arr


@dataclass(frozen=True, eq=False)
class Circle:
    """Disc of centre ``center_px`` and radius ``radius_px``."""

    center_px: FloatArray
    radius_px: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_px", _as_xy("circle centre", self.center_px))
        if not (np.isfinite(self.radius_px) and self.radius_px > 0):
            raise ValueError(f"circle radius must be > 0 px, got {self.radius_px}")

    def inflated(self, margin_px: float) -> Circle:
        """The same area grown by ``margin_px`` (a safety margin for planning)."""
        return Circle(self.center_px, self.radius_px + margin_px)

    def clearance(self, uv_px: FloatArray) -> tuple[FloatArray, FloatArray]:
        d = uv_px - self.center_px
        n = np.hypot(d[..., 0], d[..., 1])
        safe = np.where(n > 1e-12, n, 1.0)
        grad = np.where((n > 1e-12)[..., None], d / safe[..., None], np.array([1.0, 0.0]))
        return n - self.radius_px, grad


@dataclass(frozen=True, eq=False)
class Ellipse:
    """Ellipse of centre ``center_px``, semi-axes ``axes_px`` (a, b), the a-axis turned by
    ``angle_rad`` from the image u axis (towards v)."""

    center_px: FloatArray
    axes_px: FloatArray
    angle_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_px", _as_xy("ellipse centre", self.center_px))
        axes = _as_xy("ellipse semi-axes", self.axes_px)
        if np.any(axes <= 0):
            raise ValueError(f"ellipse semi-axes must be > 0 px, got {axes.tolist()}")
        object.__setattr__(self, "axes_px", axes)

    def inflated(self, margin_px: float) -> Ellipse:
        """The ellipse with both semi-axes grown by ``margin_px``."""
        return Ellipse(self.center_px, self.axes_px + margin_px, self.angle_rad)

    def clearance(self, uv_px: FloatArray) -> tuple[FloatArray, FloatArray]:
        c, s = np.cos(self.angle_rad), np.sin(self.angle_rad)
        Rt = np.array([[c, s], [-s, c]])  # image -> ellipse axes
        scale = self.axes_px.min()
        A = (Rt / self.axes_px[:, None]) * scale  # rows scaled: q = A (uv - c), unit circle * scale
        q = (uv_px - self.center_px) @ A.T
        n = np.hypot(q[..., 0], q[..., 1])
        safe = np.where(n > 1e-12, n, 1.0)
        dq = np.where((n > 1e-12)[..., None], q / safe[..., None], np.array([1.0, 0.0]))
        return n - scale, dq @ A


@dataclass(frozen=True, eq=False)
class ConvexPolygon:
    """Convex polygon given by its vertices (M, 2) in either winding order."""

    vertices_px: FloatArray

    def __post_init__(self) -> None:
        V = np.asarray(self.vertices_px, dtype=float)
        if V.ndim != 2 or V.shape[1] != 2 or V.shape[0] < 3 or not np.all(np.isfinite(V)):
            raise ValueError(f"a polygon needs >= 3 finite vertices (M, 2), got shape {V.shape}")
        edges = np.roll(V, -1, axis=0) - V
        nxt = np.roll(edges, -1, axis=0)
        turn = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
        if not (np.all(turn > 0) or np.all(turn < 0)):
            raise ValueError("polygon vertices must describe a strictly convex polygon")
        if turn[0] < 0:  # make it counter-clockwise
            V = V[::-1].copy()
            edges = np.roll(V, -1, axis=0) - V
        normals = np.column_stack((edges[:, 1], -edges[:, 0]))  # outward for counter-clockwise
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        object.__setattr__(self, "vertices_px", V)
        object.__setattr__(self, "_normals", normals)
        object.__setattr__(self, "_offsets", np.einsum("ij,ij->i", normals, V))

    def inflated(self, margin_px: float) -> ConvexPolygon:
        """The polygon with every face moved out by ``margin_px`` (corners stay sharp)."""
        normals: FloatArray = self._normals  # type: ignore[attr-defined]
        offsets = self._offsets + margin_px  # type: ignore[attr-defined]
        n = len(normals)
        verts = []
        for i in range(n):  # vertex i joins faces i-1 and i
            A = np.vstack((normals[i - 1], normals[i]))
            verts.append(np.linalg.solve(A, [offsets[i - 1], offsets[i]]))
        return ConvexPolygon(np.array(verts))

    def clearance(self, uv_px: FloatArray) -> tuple[FloatArray, FloatArray]:
        normals: FloatArray = self._normals  # type: ignore[attr-defined]
        dist = uv_px @ normals.T - self._offsets  # type: ignore[attr-defined]
        face = np.argmax(dist, axis=-1)
        return np.take_along_axis(dist, face[..., None], axis=-1)[..., 0], normals[face]


ForbiddenArea = Circle | Ellipse | ConvexPolygon
