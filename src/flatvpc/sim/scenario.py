"""Scenario files (TOML): validated description of one closed-loop simulation.

A wrong key, a wrong type or an out-of-range value raises ``ScenarioError`` with one line
that names the file and the key. The shipped scenarios live in ``flatvpc/scenarios``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from flatvpc.control.config import (
    FlatTail,
    ImageBounds,
    InputPenalty,
    InputTransform,
    PredictionModel,
    VPCConfig,
)
from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse, ForbiddenArea
from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.models.khepera import KheperaActuator
from flatvpc.sim import references as refs
from flatvpc.sim.process import MeasurementModel

Pair = Annotated[list[float], Field(min_length=2, max_length=2)]
Triple = Annotated[list[float], Field(min_length=3, max_length=3)]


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
    Np: int = Field(10, ge=1)
    Nc: int = Field(1, ge=1)
    Te_s: float = Field(0.1, gt=0)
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
    name: str
    description: str = ""
    duration_s: float = Field(gt=0)
    transient_s: float = Field(2.0, ge=0)
    seed: int = 0
    camera: CameraSpec = CameraSpec()
    model_error: ModelErrorSpec = ModelErrorSpec()
    robot: RobotSpec = RobotSpec()
    actuator: ActuatorSpec = ActuatorSpec()
    measurement: MeasurementSpec = MeasurementSpec()
    reference: ReferenceSpec
    controller: ControllerSpec = ControllerSpec()
    forbidden: list[ForbiddenSpec] = []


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
    return f"{source}: {loc}: {msg}"


def build(data: dict, source: str, base: Path | None = None) -> Scenario:
    """Validate ``data`` (a parsed TOML table) and build the scenario."""
    try:
        spec = ScenarioSpec.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(_format(exc, source)) from None
    try:
        true_cam = _camera(spec.camera)
        model_cam = _camera(spec.camera, spec.model_error)
    except ValueError as exc:
        raise ScenarioError(f"{source}: camera: {exc}") from None
    if round(spec.duration_s / spec.controller.Te_s) < 1:
        raise ScenarioError(f"{source}: duration_s: shorter than one sample "
                            f"(Te_s = {spec.controller.Te_s} s)")
    r = spec.robot
    x0 = np.array([*r.x0_m, np.deg2rad(r.theta0_deg)])
    mx0 = x0 + np.array([*r.model_x0_error_m, np.deg2rad(r.model_theta0_error_deg)])
    try:
        true_cam.project(x0[:2])
        model_cam.project(mx0[:2])
    except ValueError as exc:
        raise ScenarioError(f"{source}: robot.x0_m: {exc}") from None
    try:
        reference = _reference(spec.reference, true_cam, base)
    except (ValueError, OSError) as exc:
        raise ScenarioError(f"{source}: reference: {exc}") from None
    try:
        forbidden = tuple(_forbidden(f) for f in spec.forbidden)
    except ValueError as exc:
        raise ScenarioError(f"{source}: forbidden: {exc}") from None
    try:
        config = _config(spec.controller, model_cam, forbidden)
    except ValueError as exc:
        raise ScenarioError(f"{source}: controller: {exc}") from None
    a = spec.actuator
    actuator = (KheperaActuator(a.wheel_base_m, a.pulse_mps, a.wheel_max_mps) if a.khepera else None)
    m = spec.measurement
    meas = MeasurementModel(m.noise_px, m.outlier_prob, m.outlier_px, m.dropout_prob)
    return Scenario(spec, source, true_cam, model_cam, x0, mx0, reference, config, actuator, meas,
                    m.delay_steps, forbidden)


def load(path: str | Path) -> Scenario:
    """Load a scenario file, or a shipped scenario by name."""
    p = Path(path)
    if not p.exists() and p.suffix == "" and str(path) in shipped():
        return load_shipped(str(path))
    try:
        text = p.read_text()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read the scenario ({exc.strerror})") from None
    return parse(text, str(p), p.parent)


def parse(text: str, source: str, base: Path | None = None) -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML ({exc})") from None
    return build(data, source, base)


def _shipped_dir():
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


def load_shipped(name: str) -> Scenario:
    return parse(shipped_text(name), f"{name}.toml")
