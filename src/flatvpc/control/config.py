"""Configuration of the visual predictive controller: horizons, cost (eq. 6), constraints
(eq. 7-8, forbidden areas), prediction model, input transform (eq. 21) and solver.

Everything is validated on construction with a ``ValueError`` naming the problem.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse, ForbiddenArea
from flatvpc.models.checks import (
    check_array,
    check_instance,
    check_int,
    check_optional_real,
    check_real,
)

FloatArray = NDArray[np.float64]

#: Longest accepted prediction horizon (samples): the dense QP grows as Np * Nc.
MAX_NP = 200
#: Shortest accepted sample time (s): 1 ms.
MIN_TE_S = 1e-3


class PredictionModel(Enum):
    """Which model predicts the image trajectory."""

    NONLINEAR = "nonlinear"  # global model eq. (4): NL-MPC
    FLAT = "flat"  # Brunovsky model eq. (19): Flat-MPC


class InputPenalty(Enum):
    """What the optional weight R penalises (remark after eq. 6)."""

    U = "u"
    DELTA_U = "delta_u"


class InputTransform(Enum):
    """Optional change of variable for the actuator bounds."""

    NONE = "none"
    TANH = "tanh"  # eq. (21): u = mid + half * tanh(xi); only for the nonlinear model


class FlatTail(Enum):
    """What Flat-MPC holds after its Nc free moves."""

    HOLD = "hold"  # V_j = V_{Nc-1}: the paper's blocking
    REFERENCE = "reference"  # V_j - A_j = V_{Nc-1} - A_{Nc-1}, A_j the target's acceleration
    REFERENCE_VELOCITY = "reference_velocity"  # V_j = A_j: the image velocity error is held


class SolverKind(Enum):
    """Optimiser behind the controller."""

    SQP = "sqp"  # Gauss-Newton SQP over the DAQP dense QP solver
    SLSQP = "slsqp"  # scipy's SLSQP on the exact problem: the reference (like fmincon)


def _matrix(name: str, value: ArrayLike | None, default: FloatArray | None) -> FloatArray | None:
    if value is None:
        return default
    M = check_array(name, value)
    if M.shape != (2, 2) or not np.all(np.isfinite(M)):
        raise ValueError(f"{name} must be a finite 2x2 matrix, got shape {M.shape}")
    if not np.allclose(M, M.T, rtol=1e-12, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")
    if np.linalg.eigvalsh(M).min() <= 0:
        raise ValueError(f"{name} must be positive definite (eigenvalues {np.linalg.eigvalsh(M)})")
    return M


def _pair(name: str, value: ArrayLike | None) -> FloatArray | None:
    if value is None:
        return None
    arr = check_array(name, value, finite=False)
    if arr.shape != (2,) or np.any(np.isnan(arr)):
        raise ValueError(f"{name} must be a pair (v, w) (infinite: unbounded), got "
                         f"{arr.tolist()}")
    return arr


def _areas(value: object) -> tuple[ForbiddenArea, ...]:
    """``forbidden``: a tuple or list of areas, every element checked."""
    check_instance("forbidden", value, (tuple, list))
    for i, area in enumerate(value):  # type: ignore[attr-defined]
        check_instance(f"forbidden[{i}]", area, (Circle, Ellipse, ConvexPolygon))
    return tuple(value)  # type: ignore[arg-type]


@dataclass(frozen=True, eq=False)
class ImageBounds:
    """Eq. (8): box the predicted process image point must stay in (px)."""

    u_min_px: float
    v_min_px: float
    u_max_px: float
    v_max_px: float

    def __post_init__(self) -> None:
        for name in ("u_min_px", "v_min_px", "u_max_px", "v_max_px"):
            object.__setattr__(self, name, check_real(name, getattr(self, name)))
        vals = (self.u_min_px, self.v_min_px, self.u_max_px, self.v_max_px)
        if self.u_max_px <= self.u_min_px or self.v_max_px <= self.v_min_px:
            raise ValueError(f"image bounds are empty (u_max_px must be > u_min_px and "
                             f"v_max_px > v_min_px): {vals}")

    @classmethod
    def image(cls, width_px: float, height_px: float, margin_px: float = 0.0) -> ImageBounds:
        """The whole image of ``width_px`` x ``height_px`` shrunk by ``margin_px``."""
        width_px = check_real("width_px", width_px, 0.0, strict_min=True)
        height_px = check_real("height_px", height_px, 0.0, strict_min=True)
        margin_px = check_real("margin_px", margin_px)
        return cls(margin_px, margin_px, width_px - margin_px, height_px - margin_px)

    @property
    def lower(self) -> FloatArray:
        return np.array([self.u_min_px, self.v_min_px])

    @property
    def upper(self) -> FloatArray:
        return np.array([self.u_max_px, self.v_max_px])


@dataclass(frozen=True, eq=False)
class VPCConfig:
    """Everything that defines the controller's optimisation problem.

    Horizons: ``Np >= 1`` predicted samples, ``1 <= Nc <= Np`` free moves; the input of the
    prediction model (``u`` for NL-MPC, ``V`` for Flat-MPC) at samples ``k .. k+Nc-1`` is
    free and held at its sample-``k+Nc-1`` value up to ``k+Np-1``.

    Cost (eq. 6 + remarks): ``sum_{j=1}^{Np} e_j' Q e_j`` with ``e_j = r_j - y_m(j)``, plus
    ``sum_{j=0}^{Np-1} u_j' R u_j`` (or ``du_j' R du_j``), plus ``e_Np' Q_terminal e_Np``.
    ``terminal_tol_px``: optional terminal constraint ``|e_Np|_inf <= tol``.
    ``RV`` (Flat-MPC): weight on ``|V_j - V_{j-1}|^2`` between free moves (px^2 per
    (px/s^2)^2): a smoothing term that keeps the flat cost exactly quadratic.

    Constraints (each optional): ``u_min <= u_j <= u_max`` and
    ``du_min <= u_j - u_{j-1} <= du_max`` (eq. 7, ``u_{-1}`` the command applied at k-1),
    ``image_bounds`` (eq. 8) and ``forbidden`` areas on the predicted process point.

    IMC disturbance over the horizon: ``d_k`` held constant (the paper, default), or with
    ``disturbance_rate_gain = a`` extrapolated as ``d_k + j r_k`` with the rate
    ``r_k = (1 - a) r_{k-1} + a (d_k - d_{k-1})`` (exponential smoothing): this removes the
    tracking lag that a constant d leaves when the model's gain is wrong.
    """

    Np: int = 10
    Nc: int = 1
    Te_s: float = 0.1
    model: PredictionModel = PredictionModel.FLAT
    Q: FloatArray | None = None
    R: FloatArray | None = None
    input_penalty: InputPenalty = InputPenalty.U
    Q_terminal: FloatArray | None = None
    RV: float | None = None
    terminal_tol_px: float | None = None
    u_min: FloatArray | None = field(default_factory=lambda: np.array([-0.5, -4.0]))
    u_max: FloatArray | None = field(default_factory=lambda: np.array([0.5, 4.0]))
    du_min: FloatArray | None = None
    du_max: FloatArray | None = None
    image_bounds: ImageBounds | None = None
    forbidden: tuple[ForbiddenArea, ...] = ()
    input_transform: InputTransform = InputTransform.NONE
    flat_tail: FlatTail = FlatTail.REFERENCE_VELOCITY
    solver: SolverKind = SolverKind.SQP
    max_iter: int = 30
    tol_step: float = 1e-6
    soft_penalty: float = 1e6
    v_start_mps: float = 0.01
    rest_tolerance_px: float = 1.0
    visibility_tol_px: float = 1e-3
    disturbance_rate_gain: float | None = None

    def __post_init__(self) -> None:
        self._check_scalars()
        for name, enum in (("model", PredictionModel), ("input_penalty", InputPenalty),
                           ("input_transform", InputTransform), ("solver", SolverKind),
                           ("flat_tail", FlatTail)):
            if not isinstance(getattr(self, name), enum):
                raise TypeError(f"{name} must be a {enum.__name__}, got {getattr(self, name)!r}")
        object.__setattr__(self, "Q", _matrix("Q", self.Q, np.eye(2)))
        object.__setattr__(self, "R", _matrix("R", self.R, None))
        object.__setattr__(self, "Q_terminal", _matrix("Q_terminal", self.Q_terminal, None))
        self._check_input_bounds()
        if self.RV is not None and self.model is not PredictionModel.FLAT:
            raise ValueError("RV weighs the flat input V: use it with the flat prediction model")
        check_instance("image_bounds", self.image_bounds, ImageBounds, allow_none=True)
        object.__setattr__(self, "forbidden", _areas(self.forbidden))

    def _set(self, name: str, value: object) -> None:
        """Set a field of this frozen dataclass during validation."""
        object.__setattr__(self, name, value)

    def _check_scalars(self) -> None:
        """Types and ranges of the scalar parameters (``TypeError`` / ``ValueError`` naming
        the parameter); numpy numbers are stored as Python ``int`` / ``float``."""
        self._set("Np", check_int("Np", self.Np, 1, MAX_NP))
        self._set("Nc", check_int("Nc", self.Nc, 1))
        if self.Nc > self.Np:
            raise ValueError(f"control horizon Nc must satisfy 1 <= Nc <= Np={self.Np}, "
                             f"got {self.Nc}")
        self._set("Te_s", check_real("Te_s", self.Te_s, MIN_TE_S))
        self._set("max_iter", check_int("max_iter", self.max_iter, 1))
        for name in ("tol_step", "soft_penalty", "v_start_mps", "rest_tolerance_px",
                     "visibility_tol_px"):
            self._set(name, check_real(name, getattr(self, name), 0.0, strict_min=True))
        for name in ("RV", "terminal_tol_px"):
            self._set(name, check_optional_real(name, getattr(self, name), 0.0, strict_min=True))
        self._set("disturbance_rate_gain", check_optional_real(
            "disturbance_rate_gain", self.disturbance_rate_gain, 0.0, 1.0, strict_min=True))

    def _check_input_bounds(self) -> None:
        """Eq. (7): amplitude and rate bounds, consistent with holding and stopping."""
        for name in ("u_min", "u_max", "du_min", "du_max"):
            object.__setattr__(self, name, _pair(name, getattr(self, name)))
        for lo, hi in (("u_min", "u_max"), ("du_min", "du_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            if a is not None and b is not None and np.any(a > b):
                raise ValueError(f"{lo} > {hi}: {a.tolist()} > {b.tolist()}")
        if self.du_min is not None and np.any(self.du_min > 0):
            raise ValueError(f"du_min must be <= 0 so that holding a command is allowed, got {self.du_min}")
        if self.du_max is not None and np.any(self.du_max < 0):
            raise ValueError(f"du_max must be >= 0 so that holding a command is allowed, got {self.du_max}")
        if self.u_min is not None and self.u_max is not None and (
            np.any(self.u_min > 0) or np.any(self.u_max < 0)
        ):
            raise ValueError("the actuator bounds must contain u = 0 (the robot must be able to stop)")
        if self.input_transform is InputTransform.TANH:
            if self.model is not PredictionModel.NONLINEAR:
                raise ValueError("the tanh input transform (eq. 21) needs box bounds on the decision "
                                 "variables: use it with the nonlinear prediction model")
            if self.u_min is None or self.u_max is None or not np.all(np.isfinite(self.u_min)) \
                    or not np.all(np.isfinite(self.u_max)) or np.any(self.u_min >= self.u_max):
                raise ValueError("the tanh input transform needs finite u_min < u_max")

    @property
    def n_free(self) -> int:
        """Number of decision variables (2 per free move)."""
        return 2 * self.Nc
