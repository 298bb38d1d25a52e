"""Scenario files (TOML): validated description of one closed-loop simulation.

A wrong key, a wrong type or an out-of-range value raises ``ScenarioError`` with one line
that names the file and the key. The shipped scenarios live in ``flatvpc/scenarios``.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from flatvpc.control.config import VPCConfig
from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse, ForbiddenArea
from flatvpc.control.options import (
    MAX_NP,
    MIN_TE_S,
    CostWeights,
    EstimatorKind,
    EstimatorNoise,
    Globalization,
    HessianApprox,
    Horizon,
    ImageBounds,
    IMCOptions,
    InputPenalty,
    Limits,
    SolverOptions,
    default_of,
)
from flatvpc.control.predictors import build_model, model_names
from flatvpc.control.qp import QPSolverKind
from flatvpc.files import read_bytes_bounded
from flatvpc.models.camera import MAX_MARKER_HEIGHT_M, Camera, Intrinsics
from flatvpc.models.checks import check_int
from flatvpc.models.khepera import KheperaActuator
from flatvpc.sim import references as refs
from flatvpc.sim.plant import PlantModel
from flatvpc.sim.process import FloorDetector, MeasurementModel

T = TypeVar("T")

#: Default limit on the number of samples (duration_s / Te_s) of a scenario.
MAX_STEPS_DEFAULT = 1_000_000
#: Largest scenario file read (bytes).
MAX_SCENARIO_BYTES = 1024 * 1024
#: A scenario name is a safe file-name slug (it names output folders).
NAME_PATTERN = r"^[A-Za-z0-9._-]+$"


def _usable_name(name: str) -> str:
    """A slug that is not '.' or '..' (it names an output folder)."""
    if name in (".", ".."):
        raise ValueError(f"'{name}' is not a usable name (letters, digits, '.', '_', '-')")
    return name


#: The name of a scenario or a campaign: a file-name slug (it names output folders).
SafeName = Annotated[str, Field(pattern=NAME_PATTERN, max_length=128), AfterValidator(_usable_name)]
#: Step (s) of the sampled geometry checks of the reference (finer when Te_s is).
CHECK_DT_S = 0.02

# Bounds of every number of the schema: physically sane (far beyond any bench), and small
# enough that numpy computes every derived quantity without overflow or underflow warnings.
#: Floor and camera positions, floor offsets and radii (m): |x| <= 1 km.
MAX_ABS_M = 1e3
#: Angles (deg): |a| <= 3600 (ten turns).
MAX_ABS_DEG = 3600.0
#: Image coordinates, sizes and radii (px): |u| <= 1e5 px; radii and sizes >= 0.1 px.
MAX_ABS_PX = 1e5
MIN_SIZE_PX = 0.1
#: Focal lengths (px): 1 px to 1e6 px (also for the model camera, errors applied).
MIN_FOCAL_PX = 1.0
MAX_FOCAL_PX = 1e6
#: Image width and height (px).
MAX_IMAGE_PX = 100_000
#: Relative errors of the model camera's intrinsics: |e| <= 100.
MAX_ABS_REL = 100.0
#: Measurement noise (px, standard deviation) and outlier size (px).
MAX_NOISE_PX = 1e3
MAX_OUTLIER_PX = 1e4
#: Reference speeds: 1e-3 to 1e5 px/s in the image, 1e-5 to 100 m/s on the floor.
MIN_SPEED_PXPS, MAX_SPEED_PXPS = 1e-3, 1e5
MIN_SPEED_MPS, MAX_SPEED_MPS = 1e-5, 100.0
#: Floor circle radius (m): 0.1 mm to MAX_ABS_M.
MIN_RADIUS_M = 1e-4
#: Entries of the controller weights Q and R: |q| <= 1e12.
MAX_WEIGHT = 1e12
#: Controller margins (px): 0 to 1e4 px.
MAX_MARGIN_PX = 1e4
#: Input bounds: speeds 1e-6 to 100 m/s, turn rates 1e-6 to 1e3 rad/s.
MIN_INPUT, MAX_V_MPS, MAX_W_RADPS = 1e-6, 100.0, 1e3
#: Sampling period (s): MIN_TE_S to 60 s; transient (s): up to 1e7 s. ``duration_s`` is
#: bounded by ``max_steps * Te_s``.
MAX_TE_S = 60.0
MAX_TIME_S = 1e7
#: Khepera actuator: wheel base 1 mm to 10 m, pulse 1e-6 to 1 m/s, wheel speed <= 100 m/s.
WHEEL_BASE_M = (1e-3, 10.0)
PULSE_MPS = (1e-6, 1.0)
#: Most polygon vertices, floor waypoints and forbidden areas.
MAX_VERTICES = 1000
MAX_WAYPOINTS = 10_000
MAX_FORBIDDEN = 100
#: Longest reference file name (characters).
MAX_FILE_CHARS = 4096

Meters = Annotated[float, Field(ge=-MAX_ABS_M, le=MAX_ABS_M)]
Degrees = Annotated[float, Field(ge=-MAX_ABS_DEG, le=MAX_ABS_DEG)]
Pixels = Annotated[float, Field(ge=-MAX_ABS_PX, le=MAX_ABS_PX)]
Weight = Annotated[float, Field(ge=-MAX_WEIGHT, le=MAX_WEIGHT)]
PairM = Annotated[list[Meters], Field(min_length=2, max_length=2)]
TripleM = Annotated[list[Meters], Field(min_length=3, max_length=3)]
PairPx = Annotated[list[Pixels], Field(min_length=2, max_length=2)]
#: Semi-axes and sizes (px): MIN_SIZE_PX to MAX_ABS_PX.
SizesPx = Annotated[list[Annotated[float, Field(ge=MIN_SIZE_PX, le=MAX_ABS_PX)]],
                    Field(min_length=2, max_length=2)]
PairW = Annotated[list[Weight], Field(min_length=2, max_length=2)]
Rel = Annotated[float, Field(ge=-MAX_ABS_REL, le=MAX_ABS_REL)]


def _size_px(default: float | None = None) -> Any:
    """A radius or a half-width (px): MIN_SIZE_PX to MAX_ABS_PX."""
    return Field(default, ge=MIN_SIZE_PX, le=MAX_ABS_PX)


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message is one line naming file and key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class IntrinsicsSpec(_Strict):
    """Focal lengths MIN_FOCAL_PX..MAX_FOCAL_PX px, principal point |.| <= MAX_ABS_PX px,
    image 1..MAX_IMAGE_PX px."""

    alpha_u_px: float = Field(800.0, ge=MIN_FOCAL_PX, le=MAX_FOCAL_PX)
    alpha_v_px: float = Field(800.0, ge=MIN_FOCAL_PX, le=MAX_FOCAL_PX)
    u0_px: Pixels = 320.0
    v0_px: Pixels = 240.0
    width_px: int = Field(640, gt=0, le=MAX_IMAGE_PX)
    height_px: int = Field(480, gt=0, le=MAX_IMAGE_PX)


class CameraSpec(_Strict):
    """The true camera: intrinsics and a look-at pose above the floor (positions |.| <=
    MAX_ABS_M m, roll |.| <= MAX_ABS_DEG deg)."""

    intrinsics: IntrinsicsSpec = IntrinsicsSpec()
    position_m: TripleM = [0.0, -1.2, 1.5]
    look_at_m: PairM = [0.0, 0.5]
    roll_deg: Degrees = 0.0


class ModelErrorSpec(_Strict):
    """How the controller's camera differs from the true one (bench calibration errors):
    relative intrinsics errors |.| <= MAX_ABS_REL (the resulting focal lengths must still be
    MIN_FOCAL_PX..MAX_FOCAL_PX), offsets |.| <= MAX_ABS_M m, roll |.| <= MAX_ABS_DEG deg."""

    intrinsics_rel: Annotated[list[Rel], Field(min_length=4, max_length=4)] = [0.0, 0.0, 0.0, 0.0]
    position_m: TripleM = [0.0, 0.0, 0.0]
    look_at_m: PairM = [0.0, 0.0]
    roll_deg: Degrees = 0.0


class RobotSpec(_Strict):
    """Initial posture and the model's error on it: |.| <= MAX_ABS_M m, MAX_ABS_DEG deg."""

    x0_m: PairM = [0.25, 0.35]
    theta0_deg: Degrees = 60.0
    model_x0_error_m: PairM = [0.0, 0.0]
    model_theta0_error_deg: Degrees = 0.0


class ActuatorSpec(_Strict):
    """Khepera wheels: base WHEEL_BASE_M m, pulse PULSE_MPS m/s, wheel speed <= MAX_V_MPS."""

    khepera: bool = True
    wheel_base_m: float = Field(0.052, ge=WHEEL_BASE_M[0], le=WHEEL_BASE_M[1])
    pulse_mps: float = Field(0.008, ge=PULSE_MPS[0], le=PULSE_MPS[1])
    wheel_max_mps: float = Field(1.0, gt=0, le=MAX_V_MPS)


class MeasurementSpec(_Strict):
    """Noise 0..MAX_NOISE_PX px, outliers 0..MAX_OUTLIER_PX px, probabilities 0..1."""

    noise_px: float = Field(0.0, ge=0, le=MAX_NOISE_PX)
    outlier_prob: float = Field(0.0, ge=0, le=1)
    outlier_px: float = Field(30.0, ge=0, le=MAX_OUTLIER_PX)
    dropout_prob: float = Field(0.0, ge=0, le=1)
    delay_steps: int = Field(0, ge=0, le=1)
    #: the marker's height above the floor the detector is told (m): it then reports the
    #: floor point's image point (``sim.process.FloorDetector``); the true height is
    #: ``[plant] marker_height_m``
    marker_height_m: float = Field(0.0, ge=0, le=MAX_MARKER_HEIGHT_M)


class PlantSpec(_Strict):
    """How the true robot is off the unicycle (``sim/plant.py``): per-wheel slip 0..0.5, a
    wheel-radius scale 0.5..1.5, a bias on w (|.| <= 1 rad/s), a first-order motor lag
    0..1 s, a transport delay of 0..5 periods, the marker's height above the floor
    0..0.5 m (seen with parallax)."""

    slip_left: float = Field(0.0, ge=0, le=0.5)
    slip_right: float = Field(0.0, ge=0, le=0.5)
    radius_scale: float = Field(1.0, ge=0.5, le=1.5)
    w_bias_radps: float = Field(0.0, ge=-1.0, le=1.0)
    motor_lag_s: float = Field(0.0, ge=0, le=1.0)
    delay_steps: int = Field(0, ge=0, le=5)
    marker_height_m: float = Field(0.0, ge=0, le=MAX_MARKER_HEIGHT_M)


class ReferenceSpec(_Strict):
    """The reference: image points |.| <= MAX_ABS_PX px, radii, semi-axes and sizes
    MIN_SIZE_PX..MAX_ABS_PX px, speeds MIN_SPEED_PXPS..MAX_SPEED_PXPS px/s or
    MIN_SPEED_MPS..MAX_SPEED_MPS m/s, floor points |.| <= MAX_ABS_M m, angles |.| <=
    MAX_ABS_DEG deg."""

    kind: Literal["circle", "ellipse", "lemniscate", "line", "rounded_rectangle",
                  "floor_path", "floor_circle", "csv"]
    center_px: PairPx | None = None
    radius_px: float | None = _size_px()
    axes_px: SizesPx | None = None
    angle_deg: Degrees = 0.0
    half_width_px: float | None = _size_px()
    size_px: SizesPx | None = None
    corner_radius_px: float | None = _size_px()
    start_px: PairPx | None = None
    end_px: PairPx | None = None
    speed_pxps: float | None = Field(None, ge=MIN_SPEED_PXPS, le=MAX_SPEED_PXPS)
    waypoints_m: Annotated[list[PairM], Field(max_length=MAX_WAYPOINTS)] | None = None
    closed: bool = False
    center_m: PairM | None = None
    radius_m: float | None = Field(None, ge=MIN_RADIUS_M, le=MAX_ABS_M)
    speed_mps: float | None = Field(None, ge=MIN_SPEED_MPS, le=MAX_SPEED_MPS)
    start_deg: Degrees = 0.0
    clockwise: bool = False
    file: str | None = Field(None, max_length=MAX_FILE_CHARS)

    @field_validator("file")
    @classmethod
    def _file_named(cls, file: str | None) -> str | None:
        if file is not None and not file.strip():
            raise ValueError("an empty file name (give the path of a CSV file t, u_px, v_px)")
        return file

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


def convexity_problem(vertices: Any) -> str | None:
    """Why the polygon ``vertices`` (M, 2) is not strictly convex, or None if it is: fewer
    than 3 vertices, a repeated vertex, three consecutive vertices in a line or turning the
    other way (the cross products of consecutive edges must all have one sign), or vertices
    that wind around more than once (a star, whose turns all have one sign)."""
    V = np.asarray(vertices, dtype=float)
    n = len(V)
    if n < 3:
        return f"a polygon needs at least 3 vertices, got {n}"
    seen: dict[tuple[float, ...], int] = {}
    for i, vertex in enumerate(map(tuple, V.tolist())):
        if vertex in seen:
            return f"vertices {seen[vertex]} and {i} coincide at {list(vertex)}"
        seen[vertex] = i
    edges = np.roll(V, -1, axis=0) - V
    nxt = np.roll(edges, -1, axis=0)
    turn = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
    sign = 1.0 if np.count_nonzero(turn > 0) >= np.count_nonzero(turn < 0) else -1.0
    bad = ~(sign * turn > 0)
    if bad.any():
        k = int(np.argmax(bad))
        corner = [k, (k + 1) % n, (k + 2) % n]
        how = "are in a line" if turn[k] == 0 else "turn the other way"
        return f"vertices {corner[0]}, {corner[1]}, {corner[2]} {how}"
    winding = abs(float(np.sum(np.arctan2(turn, np.einsum("ij,ij->i", edges, nxt))))) / (2 * np.pi)
    if round(winding) != 1:
        return f"the vertices wind {round(winding)} times around (a star, self-intersecting)"
    return None


class ForbiddenSpec(_Strict):
    """A forbidden area: centres and vertices |.| <= MAX_ABS_PX px (at most MAX_VERTICES, a
    strictly convex polygon), radii and semi-axes MIN_SIZE_PX..MAX_ABS_PX px, angle |.| <=
    MAX_ABS_DEG deg."""

    kind: Literal["circle", "ellipse", "polygon"]
    center_px: PairPx | None = None
    radius_px: float | None = _size_px()
    axes_px: SizesPx | None = None
    angle_deg: Degrees = 0.0
    vertices_px: Annotated[list[PairPx], Field(max_length=MAX_VERTICES)] | None = None

    @field_validator("vertices_px")
    @classmethod
    def _convex(cls, vertices: list[list[float]] | None) -> list[list[float]] | None:
        problem = None if vertices is None else convexity_problem(vertices)
        if problem is not None:
            raise ValueError(f"not convex ({problem})")
        return vertices

    @model_validator(mode="after")
    def _needs(self) -> ForbiddenSpec:
        need = {"circle": ("center_px", "radius_px"), "ellipse": ("center_px", "axes_px"),
                "polygon": ("vertices_px",)}[self.kind]
        missing = [k for k in need if getattr(self, k) is None]
        if missing:
            raise ValueError(f"kind '{self.kind}' needs {', '.join(missing)}")
        return self


_U_MAX = default_of(Limits, "u_max")
#: The options of the prediction models: unset (None), each takes its model's own default.
MODEL_OPTIONS = ("input_transform", "flat_tail", "RV")


class ControllerSpec(_Strict):
    """The controller: Q, R entries |.| <= MAX_WEIGHT, Te_s MIN_TE_S..MAX_TE_S s, input
    bounds MIN_INPUT..MAX_V_MPS m/s and MIN_INPUT..MAX_W_RADPS rad/s, margins
    0..MAX_MARGIN_PX px. Every default is the Python API's (``control.options``,
    ``control.predictors``); the model options left out take their model's default."""

    model: str = default_of(VPCConfig, "model").name
    Np: int = Field(default_of(Horizon, "Np"), ge=1, le=MAX_NP)
    #: the prediction horizon in seconds instead of samples: Np = round(Tp_s / Te_s)
    Tp_s: float | None = Field(None, gt=0, le=MAX_TIME_S)
    Nc: int = Field(default_of(Horizon, "Nc"), ge=1)
    Te_s: float = Field(default_of(Horizon, "Te_s"), ge=MIN_TE_S, le=MAX_TE_S)
    Q: Annotated[list[PairW], Field(min_length=2, max_length=2)] | None = None
    R: PairW | None = None
    penalty_on: Literal["u", "delta_u"] = default_of(CostWeights, "penalty_on").value
    v_max_mps: float = Field(float(_U_MAX[0]), ge=MIN_INPUT, le=MAX_V_MPS)
    w_max_radps: float = Field(float(_U_MAX[1]), ge=MIN_INPUT, le=MAX_W_RADPS)
    dv_max_mps: float | None = Field(None, ge=MIN_INPUT, le=MAX_V_MPS)
    dw_max_radps: float | None = Field(None, ge=MIN_INPUT, le=MAX_W_RADPS)
    image_bounds: bool = True
    image_margin_px: float = Field(0.0, ge=0, le=MAX_MARGIN_PX)
    forbidden_margin_px: float = Field(0.0, ge=0, le=MAX_MARGIN_PX)
    input_transform: Literal["none", "tanh"] | None = None
    flat_tail: Literal["hold", "reference", "reference_velocity"] | None = None
    RV: float | None = Field(None, gt=0, le=MAX_WEIGHT)
    predictor_options: dict[str, float | int | str | bool] = Field(default_factory=dict,
                                                                  max_length=32)
    qp_solver: Literal["daqp", "proxqp"] = default_of(SolverOptions, "qp_solver").value
    globalization: Literal["merit_backtracking", "nonmonotone_merit", "fixed_step"] = \
        default_of(SolverOptions, "globalization").value
    hessian_approx: Literal["gauss_newton", "gauss_newton_bfgs"] = \
        default_of(SolverOptions, "hessian_approx").value
    max_iter: int = Field(default_of(SolverOptions, "max_iter"), ge=1)
    compiled: bool = default_of(SolverOptions, "compiled")
    disturbance_rate_gain: float | None = Field(default_of(IMCOptions, "disturbance_rate_gain"),
                                                gt=0, le=1)
    #: what corrects the internal model from the measurement ("none": the paper's IMC)
    estimator: Literal["none", "ekf"] = default_of(IMCOptions, "estimator").value
    #: the estimator's measurement noise (px, per axis; the EKF's R)
    estimator_noise_px: float = Field(default_of(EstimatorNoise, "meas_px"), gt=0,
                                      le=MAX_NOISE_PX)

    @field_validator("model")
    @classmethod
    def _known_model(cls, name: str) -> str:
        if name not in model_names():
            raise ValueError(f"unknown model '{name}' (known: {', '.join(model_names())})")
        return name

    @model_validator(mode="before")
    @classmethod
    def _samples_of_Tp(cls, data: Any) -> Any:
        """``Tp_s`` gives Np (both set: refused, as they could disagree)."""
        if not isinstance(data, dict) or data.get("Tp_s") is None:
            return data
        if "Np" in data:
            raise ValueError("give the horizon as Np or as Tp_s, not both")
        Tp, Te = data["Tp_s"], data.get("Te_s", default_of(Horizon, "Te_s"))
        numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (Tp, Te))
        if not (numbers and Te > 0 and math.isfinite(Tp / Te)):
            return data  # the fields' own checks name what is wrong
        Np = max(1, round(Tp / Te))
        if Np > MAX_NP:
            raise ValueError(f"Tp_s = {Tp} s is {Np} samples of Te_s = {Te} s, more than "
                             f"{MAX_NP}")
        return {**data, "Np": Np}

    @model_validator(mode="after")
    def _horizons(self) -> ControllerSpec:
        if self.Nc > self.Np:
            raise ValueError(f"Nc ({self.Nc}) must not exceed Np ({self.Np})")
        # a value of its own without the estimator would be ignored (a file that spells
        # out every default stays valid)
        default = default_of(EstimatorNoise, "meas_px")
        if self.estimator == "none" and self.estimator_noise_px != default:
            raise ValueError('estimator_noise_px is the estimator\'s: it needs estimator = "ekf"')
        build_model(self.model, self.model_settings())  # an option of another model: named
        return self

    def model_settings(self) -> dict[str, object]:
        """The model options the file sets: the named keys, then ``[controller.predictor_options]``
        (any option of a registered model, e.g. one added by a user's package)."""
        named = {k: getattr(self, k) for k in MODEL_OPTIONS if getattr(self, k) is not None}
        return {**named, **self.predictor_options}


class ScenarioSpec(_Strict):
    """A whole scenario (see the bounds of each table); ``duration_s`` is bounded by
    ``max_steps * Te_s`` (``build``), ``transient_s`` by MAX_TIME_S s."""

    name: SafeName
    description: str = ""
    duration_s: float = Field(gt=0)
    transient_s: float = Field(2.0, ge=0, le=MAX_TIME_S)
    seed: int = Field(0, ge=0)
    camera: CameraSpec = CameraSpec()
    model_error: ModelErrorSpec = ModelErrorSpec()
    robot: RobotSpec = RobotSpec()
    actuator: ActuatorSpec = ActuatorSpec()
    measurement: MeasurementSpec = MeasurementSpec()
    plant: PlantSpec = PlantSpec()
    reference: ReferenceSpec
    controller: ControllerSpec = ControllerSpec()
    forbidden: Annotated[list[ForbiddenSpec], Field(max_length=MAX_FORBIDDEN)] = []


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
    plant: PlantModel | None = None  # the robot off its unicycle (None: it executes exactly)

    @property
    def detector(self) -> FloorDetector | None:
        """The detector's correction of the marker's parallax, through the model camera
        (None: it is told the marker is on the floor)."""
        h = self.spec.measurement.marker_height_m
        return FloorDetector(self.model_camera, h) if h > 0.0 else None

    @property
    def steps(self) -> int:
        return round(self.spec.duration_s / self.config.Te_s)

    def with_model(self, name: str) -> Scenario:
        """The scenario run with the registered prediction model ``name``; the file's model
        options that ``name`` does not have are left out."""
        from dataclasses import replace as dc_replace

        model = build_model(name, self.spec.controller.model_settings(), strict=False)
        return dc_replace(self, config=dc_replace(self.config, model=model))


def _camera(spec: CameraSpec, err: ModelErrorSpec | None = None) -> Camera:
    i = spec.intrinsics
    rel = np.zeros(4) if err is None else np.asarray(err.intrinsics_rel)
    intr = Intrinsics(i.alpha_u_px * (1 + rel[0]), i.alpha_v_px * (1 + rel[1]),
                      i.u0_px * (1 + rel[2]), i.v0_px * (1 + rel[3]), i.width_px, i.height_px)
    focal = (intr.alpha_u_px, intr.alpha_v_px)
    if not all(MIN_FOCAL_PX <= f <= MAX_FOCAL_PX for f in focal):
        raise ValueError(f"focal lengths must be {MIN_FOCAL_PX:g} to {MAX_FOCAL_PX:g} px, got "
                         f"alpha_u={focal[0]:.6g}, alpha_v={focal[1]:.6g}")
    if not all(abs(c) <= MAX_ABS_PX for c in (intr.u0_px, intr.v0_px)):
        raise ValueError(f"the principal point must be within {MAX_ABS_PX:g} px, got "
                         f"({intr.u0_px:.6g}, {intr.v0_px:.6g})")
    pos = np.asarray(spec.position_m) + (0 if err is None else np.asarray(err.position_m))
    look = np.asarray(spec.look_at_m) + (0 if err is None else np.asarray(err.look_at_m))
    roll = spec.roll_deg + (0 if err is None else err.roll_deg)
    return Camera.from_look_at(intr, pos, look, np.deg2rad(roll))


def _given(value: T | None) -> T:
    """A field that the schema's validator requires for this kind (never None here)."""
    assert value is not None
    return value


def build_reference(spec: ReferenceSpec, camera: Camera,
                    base: Path | None) -> refs.ImageReference:
    k = spec.kind
    if k == "circle":
        return refs.circle(_given(spec.center_px), _given(spec.radius_px), _given(spec.speed_pxps),
                           np.deg2rad(spec.start_deg), spec.clockwise)
    if k == "ellipse":
        return refs.ellipse(_given(spec.center_px), _given(spec.axes_px), _given(spec.speed_pxps),
                            np.deg2rad(spec.angle_deg), np.deg2rad(spec.start_deg), spec.clockwise)
    if k == "lemniscate":
        return refs.lemniscate(_given(spec.center_px), _given(spec.half_width_px), _given(spec.speed_pxps),
                               np.deg2rad(spec.angle_deg))
    if k == "line":
        return refs.line(_given(spec.start_px), _given(spec.end_px), _given(spec.speed_pxps))
    if k == "rounded_rectangle":
        return refs.rounded_rectangle(_given(spec.center_px), _given(spec.size_px),
                                      _given(spec.corner_radius_px), _given(spec.speed_pxps))
    if k == "floor_path":
        return refs.floor_path(camera, _given(spec.waypoints_m), _given(spec.speed_mps), spec.closed)
    if k == "floor_circle":
        return refs.floor_circle(camera, _given(spec.center_m), _given(spec.radius_m), _given(spec.speed_mps),
                                 np.deg2rad(spec.start_deg))
    path = Path(_given(spec.file))
    if not path.is_absolute() and base is not None:
        path = base / path
    try:
        return refs.from_csv(path)  # a FIFO or a device is refused before it is opened
    except (ValueError, OSError) as exc:
        raise refs.ReferenceParameterError("file", str(exc)) from None


def _forbidden(spec: ForbiddenSpec) -> ForbiddenArea:
    if spec.kind == "circle":
        return Circle(np.asarray(spec.center_px), _given(spec.radius_px))
    if spec.kind == "ellipse":
        return Ellipse(np.asarray(spec.center_px), np.asarray(spec.axes_px), np.deg2rad(spec.angle_deg))
    return ConvexPolygon(np.asarray(spec.vertices_px))


def _config(c: ControllerSpec, camera: Camera, forbidden: tuple[ForbiddenArea, ...]) -> VPCConfig:
    du_max = None
    if c.dv_max_mps is not None or c.dw_max_radps is not None:
        du_max = np.array([c.dv_max_mps or np.inf, c.dw_max_radps or np.inf])
    i = camera.intrinsics
    u_max = np.array([c.v_max_mps, c.w_max_radps])
    limits = Limits(
        u_min=-u_max, u_max=u_max, du_min=None if du_max is None else -du_max, du_max=du_max,
        image_bounds=(ImageBounds.image(i.width_px, i.height_px, c.image_margin_px)
                      if c.image_bounds else None),
        forbidden=tuple(f.inflated(c.forbidden_margin_px) if c.forbidden_margin_px else f
                        for f in forbidden))
    return VPCConfig(
        horizon=Horizon(c.Np, c.Nc, c.Te_s),
        model=build_model(c.model, c.model_settings()),
        cost=CostWeights(Q=None if c.Q is None else np.asarray(c.Q),
                         R=None if c.R is None else np.diag(c.R),
                         penalty_on=InputPenalty(c.penalty_on)),
        limits=limits,
        solver=SolverOptions(qp_solver=QPSolverKind(c.qp_solver), max_iter=c.max_iter,
                             globalization=Globalization(c.globalization),
                             hessian_approx=HessianApprox(c.hessian_approx),
                             compiled=c.compiled),
        imc=IMCOptions(c.disturbance_rate_gain, EstimatorKind(c.estimator),
                       EstimatorNoise(meas_px=c.estimator_noise_px)))


def validation_message(exc: ValidationError) -> tuple[str, str, str]:
    """The first error of a schema validation as (dotted key, message, pydantic type), in
    this package's words ("unknown key", "missing key", a validator's own message)."""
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
    return loc, msg, str(err["type"])


def _format(exc: ValidationError, source: str) -> str:
    loc, msg, _ = validation_message(exc)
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
            raise _error(source, "reference", vis.describe(what))


def _check_start_clear(spec: ScenarioSpec, source: str, true_cam: Camera, x0: np.ndarray,
                       forbidden: tuple[ForbiddenArea, ...], config: VPCConfig) -> None:
    """The robot's start (its image point in the true camera) lies outside every forbidden
    area, and outside every area the controller plans with (grown by
    ``forbidden_margin_px``), none of which may cover the whole image either."""
    uv = np.asarray(true_cam.project(x0[:2]), dtype=float).reshape(1, 2)
    at = f"at (u, v) = ({uv[0, 0]:.1f}, {uv[0, 1]:.1f}) px"
    for index, area in enumerate(forbidden):
        if area.clearance(uv)[0][0] < 0:
            raise _error(source, "robot.x0_m", f"the robot starts inside forbidden area {index} {at}")
    margin = spec.controller.forbidden_margin_px
    i = true_cam.intrinsics
    corners = np.array([[0.0, 0.0], [i.width_px, 0.0], [i.width_px, i.height_px],
                        [0.0, i.height_px]])
    for index, area in enumerate(config.limits.forbidden):
        grown = f"forbidden area {index} grown by {margin:g} px"
        if np.all(area.clearance(corners)[0] < 0):  # a convex area: the whole image
            raise _error(source, "controller.forbidden_margin_px", f"{grown} covers the whole image")
        if area.clearance(uv)[0][0] < 0:
            raise _error(source, "controller.forbidden_margin_px",
                         f"{grown} covers the robot's start {at}")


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
        reference = build_reference(spec.reference, true_cam, base)
    _check_reference(spec, source, reference, true_cam, model_cam)
    forbidden = []
    for index, area in enumerate(spec.forbidden):
        with _stage(source, f"forbidden.{index}"):
            forbidden.append(_forbidden(area))
    with _stage(source, "controller"):
        config = _config(spec.controller, model_cam, tuple(forbidden))
    _check_start_clear(spec, source, true_cam, x0, tuple(forbidden), config)
    a = spec.actuator
    actuator = (KheperaActuator(a.wheel_base_m, a.pulse_mps, a.wheel_max_mps) if a.khepera else None)
    m = spec.measurement
    meas = MeasurementModel(m.noise_px, m.outlier_prob, m.outlier_px, m.dropout_prob)
    return Scenario(spec, source, true_cam, model_cam, x0, mx0, reference, config, actuator, meas,
                    m.delay_steps, tuple(forbidden), _plant(spec))


def _plant(spec: ScenarioSpec) -> PlantModel | None:
    """The ``[plant]`` section as a ``PlantModel`` on the actuator's wheel base (None when
    the robot executes its commands exactly)."""
    plant = PlantModel(**spec.plant.model_dump(), wheel_base_m=spec.actuator.wheel_base_m)
    return None if plant.is_exact else plant


def _read_text(path: Path) -> str:
    """The UTF-8 text of a regular scenario file of at most ``MAX_SCENARIO_BYTES``; a FIFO, a
    device, a directory or a missing path is refused before anything is opened."""
    try:
        raw = read_bytes_bounded(path, MAX_SCENARIO_BYTES, "scenario file")
    except ValueError as exc:
        raise ScenarioError(_one_line(str(exc))) from None
    try:
        return raw.decode("utf-8-sig")  # a BOM (Windows editors) is not part of the TOML
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not UTF-8 text ({exc.reason}: byte "
                            f"0x{raw[exc.start]:02x} at offset {exc.start})") from None


def load(path: str | Path, *, max_steps: int = MAX_STEPS_DEFAULT) -> Scenario:
    """Load a scenario file, or a shipped scenario when ``path`` is exactly one of the names
    ``shipped()`` lists and no such file exists (a folder of that name, e.g. the output of
    ``--out exp1``, does not hide the shipped scenario)."""
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"path must be a str or a path, got {type(path).__name__} {path!r}")
    name = os.fspath(path)
    if isinstance(name, str) and name in shipped() and not os.path.isfile(name):
        return load_shipped(name, max_steps=max_steps)
    p = Path(path)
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
    """The TOML text of the shipped scenario ``name``: exactly one of the names ``shipped()``
    lists (never a path: ``"../x"`` is refused), else ``ScenarioError``."""
    if not isinstance(name, str) or name not in shipped():
        shown = repr(name[:100]) + ("..." if len(name) > 100 else "") if isinstance(name, str) \
            else f"{name!r:.100}"
        raise ScenarioError(f"no shipped scenario named {shown} (see 'flatvpc scenarios')")
    return _shipped_dir().joinpath(f"{name}.toml").read_text(encoding="utf-8")


def load_shipped(name: str, *, max_steps: int = MAX_STEPS_DEFAULT) -> Scenario:
    """A shipped scenario by name (``flatvpc scenarios`` lists them)."""
    return parse(shipped_text(name), f"{name}.toml", max_steps=max_steps)
