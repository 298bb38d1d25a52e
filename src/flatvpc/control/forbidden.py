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

from flatvpc.models.checks import check_array, check_real

FloatArray = NDArray[np.float64]


def _as_xy(name: str, value: ArrayLike) -> FloatArray:
    """Two finite numbers (px), any shape with 2 entries; errors name ``name``."""
    return check_array(name, value, size=2)


def _margin(margin_px: float) -> float:
    return check_real("margin_px", margin_px)


@dataclass(frozen=True, eq=False)
class Circle:
    """Disc of centre ``center_px`` and radius ``radius_px``."""

    center_px: FloatArray
    radius_px: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_px", _as_xy("center_px", self.center_px))
        object.__setattr__(self, "radius_px", check_real("radius_px", self.radius_px, 0.0,
                                                         strict_min=True))

    def inflated(self, margin_px: float) -> Circle:
        """The same area grown by ``margin_px`` (a safety margin for planning); a negative
        margin shrinks it, down to (not including) a zero radius."""
        margin_px = _margin(margin_px)
        if not self.radius_px + margin_px > 0:
            raise ValueError(f"margin_px {margin_px} would shrink the circle of radius "
                             f"{self.radius_px} px to nothing")
        return Circle(self.center_px, self.radius_px + margin_px)

    def outline_px(self, n: int = 128) -> FloatArray:
        """(n, 2) points on the boundary (for drawing)."""
        a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        out: FloatArray = self.center_px + self.radius_px * np.column_stack((np.cos(a), np.sin(a)))
        return out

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
        object.__setattr__(self, "center_px", _as_xy("center_px", self.center_px))
        axes = _as_xy("axes_px", self.axes_px)
        if np.any(axes <= 0):
            raise ValueError(f"axes_px (the semi-axes) must be > 0 px, got {axes.tolist()}")
        object.__setattr__(self, "axes_px", axes)
        object.__setattr__(self, "angle_rad", check_real("angle_rad", self.angle_rad))

    def inflated(self, margin_px: float) -> Ellipse:
        """The ellipse with both semi-axes grown by ``margin_px`` (negative: shrunk, while
        both stay > 0)."""
        margin_px = _margin(margin_px)
        if np.any(self.axes_px + margin_px <= 0):
            raise ValueError(f"margin_px {margin_px} would shrink the ellipse of semi-axes "
                             f"{self.axes_px.tolist()} px to nothing")
        return Ellipse(self.center_px, self.axes_px + margin_px, self.angle_rad)

    def outline_px(self, n: int = 128) -> FloatArray:
        """(n, 2) points on the boundary (for drawing)."""
        a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        c, s = np.cos(self.angle_rad), np.sin(self.angle_rad)
        local = np.column_stack((self.axes_px[0] * np.cos(a), self.axes_px[1] * np.sin(a)))
        return np.asarray(self.center_px + local @ np.array([[c, s], [-s, c]]), dtype=np.float64)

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
        V = check_array("vertices_px", self.vertices_px, (None, 2))
        if V.shape[0] < 3:
            raise ValueError(f"vertices_px: a polygon needs >= 3 vertices (M, 2), "
                             f"got shape {V.shape}")
        edges = np.roll(V, -1, axis=0) - V
        nxt = np.roll(edges, -1, axis=0)
        turn = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
        if not (np.all(turn > 0) or np.all(turn < 0)):
            raise ValueError("vertices_px must describe a strictly convex polygon")
        if turn[0] < 0:  # make it counter-clockwise
            V = V[::-1].copy()
            edges = np.roll(V, -1, axis=0) - V
        normals = np.column_stack((edges[:, 1], -edges[:, 0]))  # outward for counter-clockwise
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        object.__setattr__(self, "vertices_px", V)
        object.__setattr__(self, "_normals", normals)
        object.__setattr__(self, "_offsets", np.einsum("ij,ij->i", normals, V))

    def inflated(self, margin_px: float) -> ConvexPolygon:
        """The polygon with every face moved out by ``margin_px`` (corners stay sharp).

        A negative margin moves the faces in; it is refused once a face would vanish or the
        polygon turn inside out (every edge must keep its direction).
        """
        margin_px = _margin(margin_px)
        normals: FloatArray = self._normals  # type: ignore[attr-defined]
        offsets = self._offsets + margin_px  # type: ignore[attr-defined]
        n = len(normals)
        verts = []
        for i in range(n):  # vertex i joins faces i-1 and i
            A = np.vstack((normals[i - 1], normals[i]))
            verts.append(np.linalg.solve(A, [offsets[i - 1], offsets[i]]))
        V = np.array(verts)
        old, new = (np.roll(P, -1, axis=0) - P for P in (self.vertices_px, V))
        if np.any(np.einsum("ij,ij->i", old, new) <= 1e-9 * np.einsum("ij,ij->i", old, old)):
            raise ValueError(f"margin_px {margin_px} shrinks the polygon past its faces: a "
                             "face would vanish or the polygon turn inside out")
        return ConvexPolygon(V)

    def outline_px(self, n: int = 128) -> FloatArray:
        """The vertices (M, 2) (``n`` is ignored: the corners are the outline)."""
        return self.vertices_px.copy()

    def clearance(self, uv_px: FloatArray) -> tuple[FloatArray, FloatArray]:
        normals: FloatArray = self._normals  # type: ignore[attr-defined]
        dist = uv_px @ normals.T - self._offsets  # type: ignore[attr-defined]
        face = np.argmax(dist, axis=-1)
        return np.take_along_axis(dist, face[..., None], axis=-1)[..., 0], normals[face]


ForbiddenArea = Circle | Ellipse | ConvexPolygon
