"""The controller's options, one frozen dataclass per concern: the horizon, the cost (eq. 6),
the constraints (eq. 7-8, forbidden areas), the solver and the IMC loop.

Every field is checked on construction (``TypeError`` / ``ValueError`` naming it), and
every default lives here only: the scenario schema reads its defaults from these classes.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse, ForbiddenArea
from flatvpc.control.qp import QPSolverKind
from flatvpc.models.checks import (
    check_array,
    check_instance,
    check_int,
    check_optional_real,
    check_real,
)
from flatvpc.types import FloatArray, Weight2

#: Longest accepted prediction horizon (samples): the dense QP grows as Np * Nc.
MAX_NP = 200
#: Shortest accepted sample time (s): 1 ms.
MIN_TE_S = 1e-3


def default_of(cls: type, name: str) -> Any:
    """The default of field ``name`` of the dataclass ``cls`` (for schemas that must agree)."""
    f = next(f for f in fields(cls) if f.name == name)
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    raise KeyError(f"{cls.__name__}.{name} has no default")


def _set(obj: object, name: str, value: object) -> None:
    """Set a field of a frozen dataclass during its validation."""
    object.__setattr__(obj, name, value)


def check_enum(obj: object, name: str, enum: type[Enum]) -> None:
    """``TypeError`` naming the field ``name`` of ``obj`` unless it is a member of ``enum``."""
    if not isinstance(getattr(obj, name), enum):
        first = next(iter(enum))
        raise TypeError(f"{name} must be a member of {enum.__name__} (e.g. {enum.__name__}."
                        f"{first.name}), got {getattr(obj, name)!r}")


@dataclass(frozen=True)
class Horizon:
    """``Np >= 1`` predicted samples of ``Te_s`` seconds; ``1 <= Nc <= Np`` free moves: the
    model's input at samples k .. k+Nc-1 is free and held at its k+Nc-1 value after."""

    Np: int = 10
    Nc: int = 1
    Te_s: float = 0.1

    def __post_init__(self) -> None:
        _set(self, "Np", check_int("Np", self.Np, 1, MAX_NP))
        _set(self, "Nc", check_int("Nc", self.Nc, 1))
        if self.Nc > self.Np:
            raise ValueError(f"control horizon Nc must satisfy 1 <= Nc <= Np={self.Np}, "
                             f"got {self.Nc}")
        _set(self, "Te_s", check_real("Te_s", self.Te_s, MIN_TE_S))

    @property
    def n_free(self) -> int:
        """Number of decision variables (2 per free move)."""
        return 2 * self.Nc


class InputPenalty(Enum):
    """What the optional weight R penalises (remark after eq. 6)."""

    U = "u"
    DELTA_U = "delta_u"


def _weight(name: str, value: ArrayLike | None) -> Weight2 | None:
    """None, or a finite symmetric positive-definite 2x2 matrix."""
    if value is None:
        return None
    M = check_array(name, value)
    if M.shape != (2, 2):
        raise ValueError(f"{name} must be a finite 2x2 matrix, got shape {M.shape}")
    if not np.allclose(M, M.T, rtol=1e-12, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")
    eig = np.linalg.eigvalsh(M)
    if eig.min() <= 0:
        raise ValueError(f"{name} must be positive definite (eigenvalues {eig})")
    return M


@dataclass(frozen=True, eq=False)
class CostWeights:
    """Eq. (6) and its remarks: ``sum_j e_j' Q e_j`` (``e_j = r_j - y_m(j)``, Q = I if
    None), plus ``u_j' R u_j`` or ``du_j' R du_j`` (``penalty_on``), plus the terminal
    ``e_Np' Q_terminal e_Np``."""

    Q: Weight2 | None = None
    R: Weight2 | None = None
    penalty_on: InputPenalty = InputPenalty.DELTA_U
    Q_terminal: Weight2 | None = None

    def __post_init__(self) -> None:
        _set(self, "Q", _weight("Q", self.Q))
        _set(self, "R", _weight("R", self.R))
        _set(self, "Q_terminal", _weight("Q_terminal", self.Q_terminal))
        check_enum(self, "penalty_on", InputPenalty)

    @property
    def Q_matrix(self) -> Weight2:
        return np.eye(2) if self.Q is None else self.Q


@dataclass(frozen=True, eq=False)
class ImageBounds:
    """Eq. (8): box the predicted process image point must stay in (px)."""

    u_min_px: float
    v_min_px: float
    u_max_px: float
    v_max_px: float

    def __post_init__(self) -> None:
        for name in ("u_min_px", "v_min_px", "u_max_px", "v_max_px"):
            _set(self, name, check_real(name, getattr(self, name)))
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
    seq = check_instance("forbidden", value, (tuple, list))
    for i, area in enumerate(seq):
        check_instance(f"forbidden[{i}]", area, (Circle, Ellipse, ConvexPolygon))
    return tuple(seq)


@dataclass(frozen=True, eq=False)
class Limits:
    """The constraints, each optional: ``u_min <= u_j <= u_max`` and ``du_min <= u_j -
    u_{j-1} <= du_max`` (eq. 7, ``u_{-1}`` the command applied at k-1; infinite entries
    leave a side free), ``image_bounds`` (eq. 8) and ``forbidden`` areas on the predicted
    process point, and a terminal box ``|e_Np|_inf <= terminal_tol_px``."""

    u_min: FloatArray | None = field(default_factory=lambda: np.array([-0.5, -4.0]))
    u_max: FloatArray | None = field(default_factory=lambda: np.array([0.5, 4.0]))
    du_min: FloatArray | None = None
    du_max: FloatArray | None = None
    image_bounds: ImageBounds | None = None
    forbidden: tuple[ForbiddenArea, ...] = ()
    terminal_tol_px: float | None = None

    def __post_init__(self) -> None:
        for name in ("u_min", "u_max", "du_min", "du_max"):
            _set(self, name, _pair(name, getattr(self, name)))
        self._check_order()
        check_instance("image_bounds", self.image_bounds, ImageBounds, allow_none=True)
        _set(self, "forbidden", _areas(self.forbidden))
        _set(self, "terminal_tol_px", check_optional_real(
            "terminal_tol_px", self.terminal_tol_px, 0.0, strict_min=True))

    def _check_order(self) -> None:
        """Eq. (7): the bounds must allow holding a command and stopping."""
        for lo, hi in (("u_min", "u_max"), ("du_min", "du_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            if a is not None and b is not None and np.any(a > b):
                raise ValueError(f"{lo} > {hi}: {a.tolist()} > {b.tolist()}")
        if self.du_min is not None and np.any(self.du_min > 0):
            raise ValueError(f"du_min must be <= 0 so that holding a command is allowed, "
                             f"got {self.du_min}")
        if self.du_max is not None and np.any(self.du_max < 0):
            raise ValueError(f"du_max must be >= 0 so that holding a command is allowed, "
                             f"got {self.du_max}")
        if (self.u_min is not None and np.any(self.u_min > 0)) or (
                self.u_max is not None and np.any(self.u_max < 0)):
            raise ValueError("the actuator bounds must contain u = 0 (the robot must be able "
                             "to stop)")

    @property
    def finite_box(self) -> bool:
        """Are both amplitude bounds given and finite, with u_min < u_max?"""
        return (self.u_min is not None and self.u_max is not None
                and bool(np.all(np.isfinite(self.u_min)) and np.all(np.isfinite(self.u_max)))
                and not bool(np.any(self.u_min >= self.u_max)))

    def clip(self, u: FloatArray, u_prev: FloatArray | None) -> FloatArray:
        """Eq. (7) applied exactly: ``u`` within the rate bounds from ``u_prev`` (when
        given) and the amplitude bounds; a non-finite entry becomes 0 first."""
        out = []
        for i in range(2):  # two scalars: plain floats beat numpy calls here
            x = float(u[i])
            x = x if math.isfinite(x) else 0.0
            if u_prev is not None and self.du_min is not None:
                x = max(x, float(u_prev[i] + self.du_min[i]))
            if u_prev is not None and self.du_max is not None:
                x = min(x, float(u_prev[i] + self.du_max[i]))
            if self.u_min is not None:
                x = max(x, float(self.u_min[i]))
            if self.u_max is not None:
                x = min(x, float(self.u_max[i]))
            out.append(x)
        return np.array(out)


class SolverKind(Enum):
    """Optimiser behind the controller."""

    SQP = "sqp"  # Gauss-Newton SQP over a dense QP solver (``qp_solver``)
    SLSQP = "slsqp"  # scipy's SLSQP on the exact problem: the reference (like fmincon)


class Globalization(Enum):
    """How an SQP step is accepted (named as in acados)."""

    MERIT_BACKTRACKING = "merit_backtracking"  # exact-penalty merit, halving the step
    NONMONOTONE_MERIT = "nonmonotone_merit"  # the same against the largest recent merit
    FIXED_STEP = "fixed_step"  # every full QP step is taken (real-time iteration)


class HessianApprox(Enum):
    """The QP's Hessian (named as in acados)."""

    GAUSS_NEWTON = "gauss_newton"  # 2 Jr'Jr: exact for Flat-MPC's quadratic tracking cost
    GAUSS_NEWTON_BFGS = "gauss_newton_bfgs"  # 2 Jr'Jr, then damped BFGS after bfgs_after


@dataclass(frozen=True)
class SolverOptions:
    """The optimiser and its named options.

    The defaults are measured (``docs/solver.md``): on the Table 1 closed loops plain
    Gauss-Newton with a monotone search leaves 11 of 1,800 steps unconverged (large
    residuals at start-up for NL-MPC, a crawl along curved turn-rate rows for Flat-MPC);
    with ``GAUSS_NEWTON_BFGS`` (BFGS from iteration ``bfgs_after``) and
    ``NONMONOTONE_MERIT`` none is, and both change nothing in the first ``bfgs_after``
    iterations, where almost every step ends.

    ``second_order_correction``: when the merit rejects a full step, re-solve the QP once
    with the constraint values seen at the trial point (the Maratos effect along the curved
    flat turn-rate rows). ``soft_penalty``: the exact penalty on the visibility slack.
    ``visibility_tol_px``: slack above which a step is flagged ``INFEASIBLE``.
    ``compiled``: run the SQP as one compiled call (``control/compiled``) where it covers
    the problem (NL-MPC and Flat-MPC with the built-in terms, DAQP); False: the
    pure-Python step, the reference (same solution, 8-28x slower per step).
    """

    method: SolverKind = SolverKind.SQP
    qp_solver: QPSolverKind = QPSolverKind.DAQP
    globalization: Globalization = Globalization.NONMONOTONE_MERIT
    hessian_approx: HessianApprox = HessianApprox.GAUSS_NEWTON_BFGS
    second_order_correction: bool = True
    bfgs_after: int = 8
    max_iter: int = 30
    tol_step: float = 1e-6
    soft_penalty: float = 1e6
    visibility_tol_px: float = 1e-3
    compiled: bool = True

    def __post_init__(self) -> None:
        check_instance("compiled", self.compiled, bool)
        for name, enum in (("method", SolverKind), ("qp_solver", QPSolverKind),
                           ("globalization", Globalization), ("hessian_approx", HessianApprox)):
            check_enum(self, name, enum)
        check_instance("second_order_correction", self.second_order_correction, bool)
        _set(self, "max_iter", check_int("max_iter", self.max_iter, 1))
        _set(self, "bfgs_after", check_int("bfgs_after", self.bfgs_after, 1))
        for name in ("tol_step", "soft_penalty", "visibility_tol_px"):
            _set(self, name, check_real(name, getattr(self, name), 0.0, strict_min=True))


class EstimatorKind(Enum):
    """What corrects the internal model from the measurement (``control/estimators``)."""

    NONE = "none"  # the paper's IMC: the internal model driven by the commands alone
    EKF = "ekf"  # an extended Kalman filter on the posture, the scales of v, w and w's bias


@dataclass(frozen=True)
class EstimatorNoise:
    """The estimator's noise model: the measurement's standard deviation (px, per axis),
    random walks per square-root second of the position (m), the heading (rad), the
    scales (1) and the bias (rad/s), the prior's standard deviations, and the standard
    deviation of a measured floor heading (rad, ``Detection.heading_rad``)."""

    # chosen on exp1 with Flat-MPC over a grid (docs/robustness.md) across a 60 ms motor
    # lag, slip 2 %/4 %, and the perfect plant: a posture walk this large lets the
    # correction absorb what the model does not have (the lag), where a smaller one
    # (2-3 mm) pushed it into the scales and drifted (6-23 px rms under the lag alone)
    meas_px: float = 0.7
    walk_xy_m: float = 5e-3
    walk_theta_rad: float = 2e-2
    walk_scale: float = 2e-3
    walk_bias_radps: float = 2e-3
    prior_xy_m: float = 0.01
    prior_theta_rad: float = math.radians(10.0)
    prior_scale: float = 0.05
    prior_bias_radps: float = 0.05
    heading_rad: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            _set(self, f.name, check_real(f.name, getattr(self, f.name), 0.0, strict_min=True))


@dataclass(frozen=True)
class IMCOptions:
    """The IMC disturbance over the horizon: ``d_k`` held constant (the paper, ``None``),
    or with ``disturbance_rate_gain = a`` extrapolated as ``d_k + j r_k`` with the rate
    ``r_k = (1 - a) r_{k-1} + a (d_k - d_{k-1})`` (exponential smoothing): this removes the
    tracking lag that a constant d leaves when the model's gain is wrong.

    ``estimator``: what corrects the internal model from the measurement every period
    (``EstimatorKind.NONE``: the paper's IMC), with its ``noise`` model."""

    disturbance_rate_gain: float | None = None
    estimator: EstimatorKind = EstimatorKind.NONE
    noise: EstimatorNoise = field(default_factory=EstimatorNoise)

    def __post_init__(self) -> None:
        _set(self, "disturbance_rate_gain", check_optional_real(
            "disturbance_rate_gain", self.disturbance_rate_gain, 0.0, 1.0, strict_min=True))
        check_instance("estimator", self.estimator, EstimatorKind)
        check_instance("noise", self.noise, EstimatorNoise)
