"""Scenario files (TOML): validated description of one closed-loop simulation.

A wrong key, a wrong type or an out-of-range value raises ``ScenarioError`` with one line
that names the file and the key. The shipped scenarios live in ``flatvpc/scenarios``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from flatvpc.control.config import (
    MAX_NP,
    MIN_TE_S,
    FlatTail,
    ImageBounds,
    InputPenalty,
    InputTransform,
    PredictionModel,
    VPCConfig,
)
from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse, ForbiddenArea
from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.models.checks import check_int
from flatvpc.models.khepera import KheperaActuator
from flatvpc.sim import references as refs
from flatvpc.sim.process import MeasurementModel

Pair = Annotated[list[float], Field(min_length=2, max_length=2)]
Triple = Annotated[list[float], Field(min_length=3, max_length=3)]

#: Default limit on the number of samples (duration_s / Te_s) of a scenario.
MAX_STEPS_DEFAULT = 1_000_000
#: Largest scenario file read (bytes).
MAX_SCENARIO_BYTES = 1024 * 1024
#: A scenario name is a safe file-name slug (it names output folders).
NAME_PATTERN = r"^[A-Za-z0-9._-]+$"
#: Step (s) of the sampled geometry checks of the reference (finer when Te_s is).
CHECK_DT_S = 0.02


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message is one line naming file and key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class IntrinsicsSpec(_Strict):
    alpha_u_px: float = Field(800.0, gt=0)
    alpha_v_px: float = Field(800.0, gt=0)
    u0_px: float = 320.0
    v0_px: float = 240.0
    width_px: int = Field(640, gt=0)
    height_px: int = Field(480, gt=0)


class CameraSpec(_Strict):
    """The true camera: intrinsics and a look-at pose above the floor."""

    intrinsics: IntrinsicsSpec = IntrinsicsSpec()
    position_m: Triple = [0.0, -1.2, 1.5]
    look_at_m: Pair = [0.0, 0.5]
    roll_deg: float = 0.0


class ModelErrorSpec(_Strict):
    """How the controller's camera differs from the true one (bench calibration errors)."""

    intrinsics_rel: Annotated[list[float], Field(min_length=4, max_length=4)] = [0.0, 0.0, 0.0, 0.0]
    position_m: Triple = [0.0, 0.0, 0.0]
    look_at_m: Pair = [0.0, 0.0]
    roll_deg: float = 0.0


class RobotSpec(_Strict):
    x0_m: Pair = [0.25, 0.35]
    theta0_deg: float = 60.0
    model_x0_error_m: Pair = [0.0, 0.0]
    model_theta0_error_deg: float = 0.0


class ActuatorSpec(_Strict):
    khepera: bool = True
    wheel_base_m: float = Field(0.052, gt=0)
    pulse_mps: float = Field(0.008, gt=0)
    wheel_max_mps: float = Field(1.0, gt=0)


class MeasurementSpec(_Strict):
    noise_px: float = Field(0.0, ge=0)
    outlier_prob: float = Field(0.0, ge=0, le=1)
    outlier_px: float = Field(30.0, ge=0)
    dropout_prob: float = Field(0.0, ge=0, le=1)
    delay_steps: int = Field(0, ge=0, le=1)


class ReferenceSpec(_Strict):
    kind: Literal["circle", "ellipse", "lemniscate", "line", "rounded_rectangle",
                  "floor_path", "floor_circle", "csv"]
    center_px: Pair | None = None
    radius_px: float | None = Field(None, gt=0)
    axes_px: Pair | None = None
    angle_deg: float = 0.0
    half_width_px: float | None = Field(None, gt=0)
    size_px: Pair | None = None
    corner_radius_px: float | None = Field(None, gt=0)
    start_px: Pair | None = None
    end_px: Pair | None = None
    speed_pxps: float | None = Field(None, gt=0)
    waypoints_m: list[Pair] | None = None
    closed: bool = False
    center_m: Pair | None = None
    radius_m: float | None = Field(None, gt=0)
    speed_mps: float | None = Field(None, gt=0)
    start_deg: float = 0.0
    clockwise: bool = False
    file: str | None = None

    @model_validator(mode="after")
    def _needs(self) -> ReferenceSpec:
        need = {
            "circle": ("center_px", "radius_px", "speed_pxps"),
            "ellipse": ("center_px", "axes_px", "speed_pxps"),
            "lemniscate": ("center_px", "half_width_px", "speed_pxps"),
            "line": ("start_px", "end_px", "speed_pxps"),
            "rounded_rectangle": ("center_px", "size_px", "corner_radius_px", "speed_pxps"),
            "floor_path": ("waypoints_m", "speed_mps"),
            "floor_circle": ("center_m", "radius_m", "speed_mps"),
            "csv": ("file",),
        }[self.kind]
        missing = [k for k in need if getattr(self, k) is None]
        if missing:
            raise ValueError(f"kind '{self.kind}' needs {', '.join(missing)}")
        return self


class ForbiddenSpec(_Strict):
    kind: Literal["circle", "ellipse", "polygon"]
    center_px: Pair | None = None
    radius_px: float | None = Field(None, gt=0)
    axes_px: Pair | None = None
    angle_deg: float = 0.0
    vertices_px: list[Pair] | None = None

    @model_validator(mode="after")
    def _needs(self) -> ForbiddenSpec:
        need = {"circle": ("center_px", "radius_px"), "ellipse": ("center_px", "axes_px"),
                "polygon": ("vertices_px",)}[self.kind]
        missing = [k for k in need if getattr(self, k) is None]
        if missing:
            raise ValueError(f"kind '{self.kind}' needs {', '.join(missing)}")
        return self


class ControllerSpec(_Strict):
    model: Literal["flat", "nonlinear"] = "flat"
    Np: int = Field(10, ge=1, le=MAX_NP)
    Nc: int = Field(1, ge=1)
    Te_s: float = Field(0.1, ge=MIN_TE_S)
    Q: Annotated[list[Pair], Field(min_length=2, max_length=2)] = [[1.0, 0.0], [0.0, 1.0]]
    R: Pair | None = None
    penalty_on: Literal["u", "delta_u"] = "delta_u"
    v_max_mps: float = Field(0.5, gt=0)
    w_max_radps: float = Field(4.0, gt=0)
    dv_max_mps: float | None = Field(None, gt=0)
    dw_max_radps: float | None = Field(None, gt=0)
    image_bounds: bool = True
    image_margin_px: float = Field(0.0, ge=0)
    forbidden_margin_px: float = Field(0.0, ge=0)
    input_transform: Literal["none", "tanh"] = "none"
    flat_tail: Literal["hold", "reference", "reference_velocity"] = "reference_velocity"
    max_iter: int = Field(30, ge=1)
    disturbance_rate_gain: float | None = Field(None, gt=0, le=1)

    @model_validator(mode="after")
    def _horizons(self) -> ControllerSpec:
        if self.Nc > self.Np:
            raise ValueError(f"Nc ({self.Nc}) must not exceed Np ({self.Np})")
        return self


class ScenarioSpec(_Strict):
    name: str = Field(pattern=NAME_PATTERN, max_length=128)
    description: str = ""
    duration_s: float = Field(gt=0)
    transient_s: float = Field(2.0, ge=0)
    seed: int = Field(0, ge=0)
    camera: CameraSpec = CameraSpec()
    model_error: ModelErrorSpec = ModelErrorSpec()
    robot: RobotSpec = RobotSpec()
    actuator: ActuatorSpec = ActuatorSpec()
    measurement: MeasurementSpec = MeasurementSpec()
    reference: ReferenceSpec
    controller: ControllerSpec = ControllerSpec()
    forbidden: list[ForbiddenSpec] = []

    @field_validator("name")
    @classmethod
    def _safe_name(cls, name: str) -> str:
        if name in (".", ".."):
            raise ValueError(f"'{name}' is not a usable name (letters, digits, '.', '_', '-')")
        return name


@dataclass(frozen=True, eq=False)
class Scenario:
    """A scenario ready to run: every object built and checked."""

    spec: ScenarioSpec
    source: str
    true_camera: Camera
    model_camera: Camera
    x0_m_rad: np.ndarray
    model_x0_m_rad: np.ndarray
    reference: refs.ImageReference
    config: VPCConfig
    actuator: KheperaActuator | None
    measurement: MeasurementModel
    delay_steps: int
    forbidden: tuple[ForbiddenArea, ...]  # the true areas (the controller may plan with margins)

    @property
    def steps(self) -> int:
        return round(self.spec.duration_s / self.config.Te_s)

    def with_model(self, model: PredictionModel) -> Scenario:
        from dataclasses import replace as dc_replace

        return dc_replace(self, config=dc_replace(self.config, model=model))


def _camera(spec: CameraSpec, err: ModelErrorSpec | None = None) -> Camera:
    i = spec.intrinsics
    rel = np.zeros(4) if err is None else np.asarray(err.intrinsics_rel)
    intr = Intrinsics(i.alpha_u_px * (1 + rel[0]), i.alpha_v_px * (1 + rel[1]),
                      i.u0_px * (1 + rel[2]), i.v0_px * (1 + rel[3]), i.width_px, i.height_px)
    pos = np.asarray(spec.position_m) + (0 if err is None else np.asarray(err.position_m))
    look = np.asarray(spec.look_at_m) + (0 if err is None else np.asarray(err.look_at_m))
    roll = spec.roll_deg + (0 if err is None else err.roll_deg)
    return Camera.from_look_at(intr, pos, look, np.deg2rad(roll))


def _reference(spec: ReferenceSpec, camera: Camera, base: Path | None) -> refs.ImageReference:
    k = spec.kind
    if k == "circle":
        return refs.circle(spec.center_px, spec.radius_px, spec.speed_pxps,
                           np.deg2rad(spec.start_deg), spec.clockwise)
    if k == "ellipse":
        return refs.ellipse(spec.center_px, spec.axes_px, spec.speed_pxps, np.deg2rad(spec.angle_deg),
                            np.deg2rad(spec.start_deg), spec.clockwise)
    if k == "lemniscate":
        return refs.lemniscate(spec.center_px, spec.half_width_px, spec.speed_pxps,
                               np.deg2rad(spec.angle_deg))
    if k == "line":
        return refs.line(spec.start_px, spec.end_px, spec.speed_pxps)
    if k == "rounded_rectangle":
        return refs.rounded_rectangle(spec.center_px, spec.size_px, spec.corner_radius_px,
                                      spec.speed_pxps)
    if k == "floor_path":
        return refs.floor_path(camera, spec.waypoints_m, spec.speed_mps, spec.closed)
    if k == "floor_circle":
        return refs.floor_circle(camera, spec.center_m, spec.radius_m, spec.speed_mps,
                                 np.deg2rad(spec.start_deg))
    path = Path(spec.file)
    if not path.is_absolute() and base is not None:
        path = base / path
    return refs.from_csv(path)


def _forbidden(spec: ForbiddenSpec) -> ForbiddenArea:
    if spec.kind == "circle":
        return Circle(np.asarray(spec.center_px), spec.radius_px)
    if spec.kind == "ellipse":
        return Ellipse(np.asarray(spec.center_px), np.asarray(spec.axes_px), np.deg2rad(spec.angle_deg))
    return ConvexPolygon(np.asarray(spec.vertices_px))


def _config(c: ControllerSpec, camera: Camera, forbidden: tuple[ForbiddenArea, ...]) -> VPCConfig:
    du_max = None
    if c.dv_max_mps is not None or c.dw_max_radps is not None:
        du_max = np.array([c.dv_max_mps or np.inf, c.dw_max_radps or np.inf])
    i = camera.intrinsics
    return VPCConfig(
        Np=c.Np, Nc=c.Nc, Te_s=c.Te_s, model=PredictionModel(c.model), Q=np.asarray(c.Q),
        R=None if c.R is None else np.diag(c.R), input_penalty=InputPenalty(c.penalty_on),
        u_min=np.array([-c.v_max_mps, -c.w_max_radps]), u_max=np.array([c.v_max_mps, c.w_max_radps]),
        du_min=None if du_max is None else -du_max, du_max=du_max,
        image_bounds=(ImageBounds.image(i.width_px, i.height_px, c.image_margin_px)
                      if c.image_bounds else None),
        forbidden=tuple(f.inflated(c.forbidden_margin_px) if c.forbidden_margin_px else f
                        for f in forbidden),
        input_transform=InputTransform(c.input_transform),
        flat_tail=FlatTail(c.flat_tail), max_iter=c.max_iter,
        disturbance_rate_gain=c.disturbance_rate_gain)


def _format(exc: ValidationError, source: str) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif err["type"] == "missing":
        msg = "missing key"
    elif err["type"] == "value_error" and "error" in err.get("ctx", {}):
        msg = str(err["ctx"]["error"])
    elif err["type"] == "string_pattern_mismatch":
        msg = "must be letters, digits, '.', '_' or '-' only (a file-name slug)"
    return _one_line(f"{source}: {loc}: {msg}")


def _one_line(message: str) -> str:
    """``message`` with its whitespace (line ends included) collapsed: one line."""
    return " ".join(str(message).split())


def _error(source: str, key: str, message: object) -> ScenarioError:
    """The one-line ``source: key: message`` error."""
    return ScenarioError(_one_line(f"{source}: {key}: {message}"))


@contextmanager
def _stage(source: str, key: str,
           errors: tuple[type[BaseException], ...] = (ValueError, ArithmeticError)
           ) -> Iterator[None]:
    """Turn the ``errors`` raised while building ``key`` into a ``ScenarioError`` naming the
    file and the key (``key.parameter`` when the error names its parameter)."""
    try:
        yield
    except ScenarioError:
        raise
    except errors as exc:
        param = getattr(exc, "parameter", None)
        raise _error(source, f"{key}.{param}" if param else key, exc) from None


def _check_steps(spec: ScenarioSpec, source: str, max_steps: int) -> None:
    """At least one and at most ``max_steps`` samples of ``Te_s`` in ``duration_s``."""
    ratio = spec.duration_s / spec.controller.Te_s
    if ratio < 0.5:
        raise _error(source, "duration_s",
                     f"shorter than one sample (Te_s = {spec.controller.Te_s} s)")
    if not ratio < max_steps + 0.5:
        n = f"{round(ratio)}" if math.isfinite(ratio) and ratio < 1e15 else f"{ratio:.3g}"
        raise _error(source, "duration_s", f"{n} steps exceeds the limit of {max_steps} "
                     "(raise it with --max-steps)")


def _start(spec: ScenarioSpec, source: str, true_cam: Camera,
           model_cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """True and model initial postures; each must project inside its camera's image."""
    r = spec.robot
    x0 = np.array([*r.x0_m, np.deg2rad(r.theta0_deg)])
    mx0 = x0 + np.array([*r.model_x0_error_m, np.deg2rad(r.model_theta0_error_deg)])
    for cam, x, image in ((true_cam, x0, "image"), (model_cam, mx0, "model camera's image")):
        with _stage(source, "robot.x0_m"):
            uv = cam.project(x[:2])
        if not cam.sees(x[:2]):
            raise _error(source, "robot.x0_m", f"the robot starts outside the {image} at "
                         f"(u, v) = ({uv[0]:.1f}, {uv[1]:.1f}) px")
    return x0, mx0


def _check_reference(spec: ScenarioSpec, source: str, reference: refs.ImageReference,
                     true_cam: Camera, model_cam: Camera) -> None:
    """The reference, sampled over the run and the last horizon, lies in the true camera's
    image and below both cameras' horizons."""
    c = spec.controller
    t_end = spec.duration_s + c.Np * c.Te_s
    dt = min(CHECK_DT_S, c.Te_s)
    for cam, what, horizon_only in ((true_cam, "", False), (model_cam, " of the model camera",
                                                            True)):
        vis = refs.check_in_image(reference, cam, t_end, dt, horizon_only)
        if not vis.ok:
            u, v = vis.uv_px
            where = vis.problem + (what if vis.problem == "above the horizon" else "")
            raise _error(source, "reference", f"{where} at t = {vis.t_s:.2f} s "
                         f"(u, v) = ({u:.1f}, {v:.1f}) px")


def _validate(data: Any, source: str) -> ScenarioSpec:
    """The schema (pydantic): the first error as ``source: key: message``."""
    try:
        return ScenarioSpec.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(_format(exc, source)) from None


def build(data: dict, source: str, base: Path | None = None, *,
          max_steps: int = MAX_STEPS_DEFAULT) -> Scenario:
    """Validate ``data`` (a parsed TOML table) and build the scenario.

    ``base``: the folder a relative reference file is found in; ``max_steps``: the largest
    accepted ``duration_s / Te_s``. Every problem raises a one-line ``ScenarioError``
    ``source: key: message``.
    """
    max_steps = check_int("max_steps", max_steps, 1)
    spec = _validate(data, source)
    _check_steps(spec, source, max_steps)
    with _stage(source, "camera"):
        true_cam = _camera(spec.camera)
    with _stage(source, "model_error"):
        model_cam = _camera(spec.camera, spec.model_error)
    x0, mx0 = _start(spec, source, true_cam, model_cam)
    with _stage(source, "reference", (ValueError, ArithmeticError, OSError)):
        reference = _reference(spec.reference, true_cam, base)
    _check_reference(spec, source, reference, true_cam, model_cam)
    with _stage(source, "forbidden"):
        forbidden = tuple(_forbidden(f) for f in spec.forbidden)
    with _stage(source, "controller"):
        config = _config(spec.controller, model_cam, forbidden)
    a = spec.actuator
    actuator = (KheperaActuator(a.wheel_base_m, a.pulse_mps, a.wheel_max_mps) if a.khepera else None)
    m = spec.measurement
    meas = MeasurementModel(m.noise_px, m.outlier_prob, m.outlier_px, m.dropout_prob)
    return Scenario(spec, source, true_cam, model_cam, x0, mx0, reference, config, actuator, meas,
                    m.delay_steps, forbidden)


def _read_text(path: Path) -> str:
    """The UTF-8 text of a scenario file of at most ``MAX_SCENARIO_BYTES``."""
    try:
        with path.open("rb") as fh:
            raw = fh.read(MAX_SCENARIO_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(_one_line(f"{path}: cannot read the scenario "
                                      f"({exc.strerror or exc})")) from None
    if len(raw) > MAX_SCENARIO_BYTES:
        raise ScenarioError(f"{path}: larger than the limit of {MAX_SCENARIO_BYTES} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not UTF-8 text ({exc.reason}: byte "
                            f"0x{raw[exc.start]:02x} at offset {exc.start})") from None


def load(path: str | Path, *, max_steps: int = MAX_STEPS_DEFAULT) -> Scenario:
    """Load a scenario file, or a shipped scenario by name."""
    p = Path(path)
    if not p.exists() and p.suffix == "" and str(path) in shipped():
        return load_shipped(str(path), max_steps=max_steps)
    return parse(_read_text(p), str(p), p.parent, max_steps=max_steps)


def parse(text: str, source: str, base: Path | None = None, *,
          max_steps: int = MAX_STEPS_DEFAULT) -> Scenario:
    """Parse TOML ``text`` (from ``source``, for the messages) and build the scenario."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(_one_line(f"{source}: not valid TOML ({exc})")) from None
    except RecursionError:
        raise ScenarioError(f"{source}: not valid TOML (nested too deeply)") from None
    return build(data, source, base, max_steps=max_steps)


def _shipped_dir() -> Traversable:
    return resources.files("flatvpc").joinpath("scenarios")


def shipped() -> dict[str, str]:
    """Shipped scenario names -> their one-line description."""
    out = {}
    for entry in sorted(_shipped_dir().iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text())
            out[entry.name[:-5]] = str(data.get("description", "")).strip().splitlines()[0:1]
    return {k: (v[0] if v else "") for k, v in out.items()}


def shipped_text(name: str) -> str:
    entry = _shipped_dir().joinpath(f"{name}.toml")
    if not entry.is_file():
        raise ScenarioError(f"no shipped scenario named '{name}' (see 'flatvpc scenarios')")
    return entry.read_text()


def load_shipped(name: str, *, max_steps: int = MAX_STEPS_DEFAULT) -> Scenario:
    """A shipped scenario by name (``flatvpc scenarios`` lists them)."""
    return parse(shipped_text(name), f"{name}.toml", max_steps=max_steps)
