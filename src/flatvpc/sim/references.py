"""Reference trajectories in the image: ``image_d(t)`` as a callable of time (s) -> px.

Shapes are sampled densely, parametrised by arc length and run at constant speed (px/s
in the image, or m/s on the floor for floor paths); a C2 cubic spline of time (periodic
for closed shapes) gives the reference and its derivatives. ``check_trackable`` uses the
flatness maps to find the (v, w) the reference needs.
"""

from __future__ import annotations

import csv
import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from flatvpc.files import check_regular_file, open_regular
from flatvpc.models import flatness
from flatvpc.models.camera import MIN_DEPTH_M, Camera
from flatvpc.models.checks import check_real

FloatArray = NDArray[np.float64]
_DENSE = 2000

#: Largest reference CSV file read (bytes), checked before and while reading.
MAX_REFERENCE_BYTES = 50 * 1024 * 1024
#: Longest line of a reference CSV file (characters, without the line end).
MAX_LINE_CHARS = 1024
#: Largest |u|, |v| of a reference CSV row (px) and |t| (s).
MAX_ABS_PX = 1e6
MAX_ABS_TIME_S = 1e6
#: Most instants sampled by ``check_in_image`` besides the spline's knots.
_MAX_CHECK_SAMPLES = 1_000_000
#: The reference file in the messages of ``flatvpc.files`` ("no such reference file").
READ_WHAT = "reference file"


class ReferenceParameterError(ValueError):
    """A builder parameter that cannot be used; ``parameter`` names it (e.g. ``waypoints_m``)."""

    def __init__(self, parameter: str, message: str) -> None:
        super().__init__(message)
        self.parameter = parameter


@dataclass(frozen=True, eq=False)
class ImageReference:
    """A reference trajectory in the image: a cubic spline of time.

    Before ``t = 0`` the reference waits at its start; after the end it waits at its end,
    or wraps around for a closed (periodic) path.
    """

    spline: CubicSpline
    duration_s: float
    periodic: bool
    name: str = "reference"

    def _t(self, t_s: ArrayLike) -> FloatArray:
        t = np.asarray(t_s, dtype=np.float64)
        if self.periodic:
            return np.mod(t, self.duration_s)
        return np.clip(t, 0.0, self.duration_s)

    def __call__(self, t_s: ArrayLike) -> FloatArray:
        uv: FloatArray = self.spline(self._t(t_s))
        return uv

    def derivative(self, t_s: ArrayLike, order: int = 1) -> FloatArray:
        """Time derivative of the reference (px/s, px/s^2); zero where it waits."""
        t = np.asarray(t_s, dtype=np.float64)
        d: FloatArray = self.spline(self._t(t), order)
        if not self.periodic:
            d = np.where(((t < 0) | (t > self.duration_s))[..., None], 0.0, d)
        return d


def _from_polyline(points_px: FloatArray, speed_pxps: float, closed: bool,
                   name: str) -> ImageReference:
    if not speed_pxps > 0:
        raise ValueError(f"reference speed must be > 0, got {speed_pxps}")
    pts = np.asarray(points_px, dtype=float)
    if closed and np.allclose(pts[0], pts[-1]):
        pts = pts[:-1]
    loop = np.vstack((pts, pts[:1])) if closed else pts
    seg = np.linalg.norm(np.diff(loop, axis=0), axis=1)
    keep = np.concatenate(([True], seg > 1e-12))
    loop, seg = loop[keep], seg[seg > 1e-12]
    s = np.concatenate(([0.0], np.cumsum(seg)))
    if s[-1] <= 0:
        raise ValueError("reference path has zero length")
    t = s / speed_pxps
    spline = CubicSpline(t, loop, bc_type="periodic" if closed else "natural", axis=0)
    return ImageReference(spline, float(t[-1]), closed, name)


def _angles(n: int = _DENSE) -> FloatArray:
    return np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)


def ellipse(center_px: ArrayLike, axes_px: ArrayLike, speed_pxps: float, angle_rad: float = 0.0,
            start_rad: float = 0.0, clockwise: bool = False) -> ImageReference:
    """Ellipse of semi-axes ``axes_px`` (a along the direction ``angle_rad`` from u)."""
    c = np.asarray(center_px, float)
    a, b = np.asarray(axes_px, float)
    if a <= 0 or b <= 0:
        raise ValueError(f"ellipse axes must be > 0 px, got {[a, b]}")
    th = start_rad + (-1.0 if clockwise else 1.0) * _angles()
    local = np.column_stack((a * np.cos(th), b * np.sin(th)))
    ca, sa = np.cos(angle_rad), np.sin(angle_rad)
    pts = c + local @ np.array([[ca, sa], [-sa, ca]])
    return _from_polyline(pts, speed_pxps, True, "ellipse")


def circle(center_px: ArrayLike, radius_px: float, speed_pxps: float, start_rad: float = 0.0,
           clockwise: bool = False) -> ImageReference:
    ref = ellipse(center_px, [radius_px, radius_px], speed_pxps, 0.0, start_rad, clockwise)
    return ImageReference(ref.spline, ref.duration_s, True, "circle")


def lemniscate(center_px: ArrayLike, half_width_px: float, speed_pxps: float,
               angle_rad: float = 0.0) -> ImageReference:
    """Figure eight (lemniscate of Gerono) of half-width ``half_width_px``."""
    if half_width_px <= 0:
        raise ValueError("lemniscate half-width must be > 0 px")
    th = _angles()
    local = half_width_px * np.column_stack((np.sin(th), np.sin(th) * np.cos(th)))
    ca, sa = np.cos(angle_rad), np.sin(angle_rad)
    pts = np.asarray(center_px, float) + local @ np.array([[ca, sa], [-sa, ca]])
    return _from_polyline(pts, speed_pxps, True, "lemniscate")


def line(start_px: ArrayLike, end_px: ArrayLike, speed_pxps: float) -> ImageReference:
    pts = np.linspace(np.asarray(start_px, float), np.asarray(end_px, float), 50)
    return _from_polyline(pts, speed_pxps, False, "line")


def rounded_rectangle(center_px: ArrayLike, size_px: ArrayLike, corner_radius_px: float,
                      speed_pxps: float) -> ImageReference:
    """Axis-aligned rectangle of ``size_px`` (width, height) with rounded corners."""
    w, h = np.asarray(size_px, float)
    r = float(corner_radius_px)
    if not (0 < r <= min(w, h) / 2):
        raise ValueError(f"corner radius must be in (0, min(size)/2], got {r}")
    c = np.asarray(center_px, float)
    pts = []
    corners = [(w / 2 - r, h / 2 - r, 0.0), (-w / 2 + r, h / 2 - r, np.pi / 2),
               (-w / 2 + r, -h / 2 + r, np.pi), (w / 2 - r, -h / 2 + r, 1.5 * np.pi)]
    for cx, cy, a0 in corners:
        a = a0 + np.linspace(0.0, np.pi / 2, 100)
        pts.append(np.column_stack((cx + r * np.cos(a), cy + r * np.sin(a))))
    return _from_polyline(c + np.vstack(pts), speed_pxps, True, "rounded_rectangle")


def _check_waypoints(waypoints_m: ArrayLike, closed: bool) -> FloatArray:
    """Finite (K >= 2, 2) waypoints, consecutive ones distinct (for a closed path, a last
    waypoint equal to the first is dropped)."""
    wp = np.asarray(waypoints_m, dtype=float)
    if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 2:
        raise ReferenceParameterError(
            "waypoints_m", f"waypoints must have shape (K >= 2, 2), got {wp.shape}")
    if not np.isfinite(wp).all():
        raise ReferenceParameterError("waypoints_m", "waypoints must be finite")
    if closed and wp.shape[0] > 2 and np.array_equal(wp[0], wp[-1]):
        wp = wp[:-1]
    loop = np.vstack((wp, wp[:1])) if closed else wp
    seg = np.linalg.norm(np.diff(loop, axis=0), axis=1)
    if np.any(seg <= 1e-12):
        i = int(np.argmax(seg <= 1e-12))
        j = (i + 1) % wp.shape[0]
        raise ReferenceParameterError(
            "waypoints_m", f"waypoints {i + 1} and {j + 1} coincide at "
            f"{np.round(wp[i], 6).tolist()} m; consecutive waypoints must differ")
    return wp


def _check_in_front(camera: Camera, points_m: FloatArray, t_s: FloatArray) -> None:
    """Floor points (N, 2) at times ``t_s`` in front of the camera, else the first instant."""
    depth = camera.depth_m(points_m)
    bad = ~(depth > MIN_DEPTH_M)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"above the horizon at t = {t_s[i]:.2f} s: floor point "
                         f"{np.round(points_m[i], 6).tolist()} m is behind the camera")


def floor_path(camera: Camera, waypoints_m: ArrayLike, speed_mps: float,
               closed: bool = False) -> ImageReference:
    """The image of a floor path through ``waypoints_m`` (K, 2), run at ``speed_mps`` on the
    floor: a smooth spline through the waypoints, mapped by the camera.

    Consecutive waypoints must differ (``ReferenceParameterError`` naming ``waypoints_m``);
    a path that passes behind the camera raises ``ValueError`` with the first such instant.
    """
    wp = _check_waypoints(waypoints_m, closed)
    if not speed_mps > 0:
        raise ReferenceParameterError("speed_mps", f"floor speed must be > 0, got {speed_mps}")
    loop = np.vstack((wp, wp[:1])) if closed else wp
    s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(loop, axis=0), axis=1))))
    path = CubicSpline(s, loop, bc_type="periodic" if closed else "natural", axis=0)
    ss = np.linspace(0.0, s[-1], _DENSE, endpoint=not closed)
    dense = path(ss)
    # re-parametrise by true floor arc length, then time = s / speed
    seg = np.linalg.norm(np.diff(np.vstack((dense, dense[:1])) if closed else dense, axis=0), axis=1)
    length = np.concatenate(([0.0], np.cumsum(seg)))
    pts = np.vstack((dense, dense[:1])) if closed else dense
    t = length / speed_mps
    _check_in_front(camera, pts, t)
    uv = camera.project(pts)
    spline = CubicSpline(t, uv, bc_type="periodic" if closed else "natural", axis=0)
    return ImageReference(spline, float(t[-1]), closed, "floor_path")


def floor_circle(camera: Camera, center_m: ArrayLike, radius_m: float, speed_mps: float,
                 start_rad: float = 0.0) -> ImageReference:
    """The image of a floor circle run at ``speed_mps``."""
    th = start_rad + _angles(400)
    c = np.asarray(center_m, float)
    wp = np.column_stack((c[0] + radius_m * np.cos(th), c[1] + radius_m * np.sin(th)))
    ref = floor_path(camera, wp, speed_mps, closed=True)
    return ImageReference(ref.spline, ref.duration_s, True, "floor_circle")


def _csv_lines(path: Path) -> Iterator[tuple[int, str]]:
    """``(line number, line without its end)`` of a UTF-8 text file, with the file size and
    each line's length bounded while reading (a file without line ends, or one that grows,
    fails fast); each line is decoded on its own, so a bad byte is reported on its line.
    Only a regular file is opened (``flatvpc.files``): a FIFO, a device or a directory is
    refused before ``open()``, which could block."""
    size = check_regular_file(path, READ_WHAT).stat().st_size
    if size > MAX_REFERENCE_BYTES:
        raise ValueError(f"{path}: {size} bytes, larger than the limit of "
                         f"{MAX_REFERENCE_BYTES} bytes")
    total = 0
    with open_regular(path, READ_WHAT) as fh:
        for number in itertools.count(1):
            raw = fh.readline(MAX_LINE_CHARS + 2)  # room for "\r\n"
            if not raw:
                return
            body = raw.rstrip(b"\r\n")
            if len(body) > MAX_LINE_CHARS:
                raise ValueError(f"{path}: line {number} longer than {MAX_LINE_CHARS} characters")
            total += len(raw)
            if total > MAX_REFERENCE_BYTES:
                raise ValueError(f"{path}: larger than the limit of {MAX_REFERENCE_BYTES} bytes")
            try:
                text = body.decode("utf-8-sig" if number == 1 else "utf-8")
            except UnicodeDecodeError as exc:
                raise ValueError(f"{path}: line {number}: not UTF-8 text (byte "
                                 f"0x{body[exc.start]:02x} at column {exc.start + 1})") from None
            yield number, text


def _csv_row(path: Path, number: int, fields: list[str]) -> list[float] | None:
    """The row's ``t, u, v`` checked finite and in range; None for a non-numeric row."""
    if len(fields) < 3:
        raise ValueError(f"{path}: line {number}: expected 3 columns t, u_px, v_px")
    try:
        row = [float(x) for x in fields[:3]]
    except ValueError:
        return None
    t, u, v = row
    if not (abs(t) <= MAX_ABS_TIME_S and abs(u) <= MAX_ABS_PX and abs(v) <= MAX_ABS_PX):
        raise ValueError(f"{path}: line {number}: (t, u, v) = ({t:.10g}, {u:.10g}, {v:.10g}) out of range "
                         f"(finite, |t| <= {MAX_ABS_TIME_S:g} s, |u|, |v| <= {MAX_ABS_PX:g} px)")
    return row


def from_csv(path: str | Path) -> ImageReference:
    """Reference from a CSV file with columns t, u_px, v_px (header optional); its own time law.

    The file is a regular file (a FIFO, a device, a directory or a missing path raises
    before anything is opened), at most ``MAX_REFERENCE_BYTES`` and its lines
    ``MAX_LINE_CHARS`` long; values are finite, ``|t| <= MAX_ABS_TIME_S`` and
    ``|u|, |v| <= MAX_ABS_PX``. Every error is a one-line ``ValueError`` naming the file
    (and the line): ``"traj.csv: not a regular file (a FIFO)"``, ``"traj.csv: no such
    reference file"``, ``"traj.csv: line 3: ..."``.
    """
    path = Path(path)
    rows: list[list[float]] = []
    numbers: list[int] = []
    seen_line = False
    for number, line in _csv_lines(path):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            fields = next(csv.reader([line]))
        except csv.Error as exc:
            raise ValueError(f"{path}: line {number}: {exc}") from None
        first, seen_line = not seen_line, True
        row = _csv_row(path, number, fields)
        if row is None:
            if first:
                continue  # a header line
            raise ValueError(f"{path}: line {number}: expected numbers t, u_px, v_px")
        rows.append(row)
        numbers.append(number)
    data = np.asarray(rows, dtype=float)
    if data.ndim != 2 or data.shape[0] < 2 or data.shape[1] != 3:
        raise ValueError(f"{path}: needs at least two rows of t, u_px, v_px")
    t = data[:, 0] - data[0, 0]
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0)) + 1
        raise ValueError(f"{path}: line {numbers[i]}: times must increase strictly "
                         f"({data[i, 0]:g} s after {data[i - 1, 0]:g} s)")
    return ImageReference(CubicSpline(t, data[:, 1:], bc_type="natural", axis=0), float(t[-1]),
                          False, path.stem)


@dataclass(frozen=True)
class Visibility:
    """Where a sampled reference is first not seen: ``t_s`` None when it always is;
    ``problem`` is ``"leaves the image"`` or ``"above the horizon"``."""

    t_s: float | None
    uv_px: FloatArray | None
    problem: str = ""

    @property
    def ok(self) -> bool:
        return self.t_s is None

    def describe(self, camera_name: str = "") -> str:
        """``"leaves the image at t = 4.25 s (u, v) = (640.2, 250.0) px"`` (``camera_name``,
        e.g. ``" of the model camera"``, follows ``"above the horizon"``); ``""`` when ok."""
        if self.t_s is None or self.uv_px is None:
            return ""
        u, v = self.uv_px
        where = self.problem + (camera_name if self.problem == "above the horizon" else "")
        return f"{where} at t = {self.t_s:.2f} s (u, v) = ({u:.1f}, {v:.1f}) px"


def _check_times(reference: ImageReference, t_end_s: float, dt_s: float) -> FloatArray:
    """Instants covering ``[0, t_end_s]``: every ``dt_s`` (at most ``_MAX_CHECK_SAMPLES``)
    and every spline knot; past its end a reference waits or repeats, so its duration bounds
    the span."""
    span = max(0.0, min(float(t_end_s), reference.duration_s))
    n = int(min(span / dt_s, _MAX_CHECK_SAMPLES)) + 2
    knots = np.asarray(reference.spline.x, dtype=float)
    return np.union1d(np.linspace(0.0, span, n), knots[(knots >= 0) & (knots <= span)])


def check_in_image(reference: ImageReference, camera: Camera, t_end_s: float,
                   dt_s: float = 0.02, horizon_only: bool = False) -> Visibility:
    """The first sampled instant in ``[0, t_end_s]`` where the reference is outside the image
    ``0 <= u <= width, 0 <= v <= height`` of ``camera`` or on/above its horizon (no finite
    floor point in front of the camera is seen there). ``horizon_only``: skip the image box."""
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    t = _check_times(reference, t_end_s, dt_s)
    uv = reference(t)
    w, h = camera.intrinsics.width_px, camera.intrinsics.height_px
    with np.errstate(all="ignore"):
        inside: NDArray[np.bool_] = np.all(np.isfinite(uv), axis=1)
        if not horizon_only:
            inside &= (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h)
        a, b, c = camera.horizon_line
        floor = (a * uv[:, 0] + b * uv[:, 1] + c > 0)
        floor &= np.isfinite(camera.back_project(uv, check=False)).all(axis=1)
    bad = ~(inside & floor)
    if not bad.any():
        return Visibility(None, None)
    i = int(np.argmax(bad))
    return Visibility(float(t[i]), uv[i].copy(),
                      "leaves the image" if not inside[i] else "above the horizon")


def check_reference_in_image(reference: ImageReference, camera: Camera, t_end_s: float,
                             what: str, *, dt_s: float = 0.02) -> None:
    """Raise ``ValueError`` unless ``reference`` stays in ``camera``'s image, below its
    horizon, over ``[0, t_end_s]`` (sampled every ``dt_s`` s and at every spline knot, as
    ``check_in_image`` does; past its end a reference waits or repeats).

    The one-line message starts with ``what`` (the file, e.g. ``"traj.csv"``) and gives the
    first instant: ``"traj.csv: leaves the image at t = 4.25 s (u, v) = (640.2, 250.0) px"``
    or ``"traj.csv: above the horizon at t = ..."``. For a bench trajectory, ``t_end_s`` is
    the run's duration plus the controller's horizon ``Np * Te_s``.
    """
    if not isinstance(reference, ImageReference):
        raise TypeError(f"reference must be an ImageReference, got {type(reference).__name__}")
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a Camera, got {type(camera).__name__}")
    if not isinstance(what, str):
        raise TypeError(f"what must be a str, got {type(what).__name__} {what!r}")
    t_end_s = check_real("t_end_s", t_end_s, 0.0)
    dt_s = check_real("dt_s", dt_s, 0.0, strict_min=True)
    vis = check_in_image(reference, camera, t_end_s, dt_s)
    if not vis.ok:
        raise ValueError(" ".join(f"{what}: {vis.describe()}".split()))


@dataclass(frozen=True)
class Trackability:
    """What the reference needs from the robot, sampled at ``t_s``."""

    t_s: FloatArray
    v_mps: FloatArray
    w_radps: FloatArray
    first_infeasible_s: float | None

    @property
    def ok(self) -> bool:
        return self.first_infeasible_s is None


def check_trackable(reference: ImageReference, camera: Camera, v_max_mps: float,
                    w_max_radps: float, t_end_s: float, dt_s: float = 0.02) -> Trackability:
    """Speeds the reference needs (flatness maps eq. 16-17 on the reference's spline
    derivatives); the first instant that exceeds ``|v| <= v_max`` or ``|w| <= w_max``.
    Instants where the reference stands still (v = 0, w undefined) are skipped."""
    t = np.arange(0.0, t_end_s + 1e-12, dt_s)
    z = reference(t)
    dz, ddz = reference.derivative(t, 1), reference.derivative(t, 2)
    v = np.zeros(t.size)
    w = np.zeros(t.size)
    moving = np.linalg.norm(dz, axis=1) > 1e-9
    if moving.any():
        pt = flatness.inputs_from_flat(camera, z[moving], dz[moving], ddz[moving],
                                       v_eps_mps=1e-12)
        v[moving], w[moving] = pt.v_mps, pt.w_radps
    bad = (np.abs(v) > v_max_mps * (1 + 1e-9)) | (np.abs(w) > w_max_radps * (1 + 1e-9))
    first = float(t[np.argmax(bad)]) if bad.any() else None
    return Trackability(t, v, w, first)
