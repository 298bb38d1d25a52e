"""A controller's Python objects as the buffers of ``layout.py`` that the compiled entry
points (``step.py``) read: the predictor (its static arrays, and per sample what its
``Prediction`` holds), the cost and constraint objects, the options, the IMC loop's
numbers.

Layouts of the fields: ``fterms`` = [Te, sqrt RV, w_min, w_max, decision
box limit, terminal box tol, amplitude lo (2), hi (2), rate lo (2), hi (2), image lo (2),
hi (2)]; ``iterms`` = [Q is I, input penalty kind, terminal cost, amplitude rows, rate
rows, end turn rate rows, decision box, image box, terminal box]; ``L`` = the Cholesky
factors (3, 2, 2) of Q, R, Q_terminal; ``oint`` = [globalization, BFGS phase, bfgs_after,
second-order correction, max_iter], ``ofloat`` = [tol_step, soft_penalty].

``pack_terms`` accepts exactly the terms that ``problem.terms_for`` builds from a
``VPCConfig`` for NL-MPC and Flat-MPC, in its order; for anything else (a caller's own
term, a registered model, another QP solver) it names what the compiled step lacks, and
the controller runs the pure-Python step instead.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from flatvpc.control.compiled import layout
from flatvpc.control.compiled.sqp import FIXED_STEP, MERIT_BACKTRACKING, NONMONOTONE_MERIT
from flatvpc.control.compiled.terms import (
    CIRCLE,
    ELLIPSE,
    PENALTY_DELTA_U,
    PENALTY_NONE,
    PENALTY_U,
    POLYGON,
)
from flatvpc.control.config import VPCConfig
from flatvpc.control.constraints import (
    Amplitude,
    Constraint,
    DecisionBox,
    Forbidden,
    ImageBox,
    Rate,
    TerminalBox,
    TurnRateEnd,
)
from flatvpc.control.costs import CommandPenalty, Cost, RatePenalty, Smoothing, Terminal, Tracking
from flatvpc.control.forbidden import Circle, ConvexPolygon, Ellipse
from flatvpc.control.options import Globalization, HessianApprox, SolverKind, SolverOptions
from flatvpc.control.predictors.base import MovesPrediction, Prediction, Predictor
from flatvpc.control.predictors.flat import FlatModel, FlatPrediction, FlatPredictor
from flatvpc.control.predictors.nonlinear import NonlinearPredictor
from flatvpc.control.qp import QPSolverKind
from flatvpc.types import FloatArray, IntArray


def _own(a: Any) -> FloatArray:
    """A writable C-ordered float copy: numba compiles a separate kernel for read-only or
    strided arrays (the camera's matrices are read-only), so every argument is one."""
    return np.array(a, dtype=np.float64, order="C")


#: the order ``StepProblem`` stacks the terms in, by class (Forbidden may repeat)
_COST_ORDER: tuple[type, ...] = (Tracking, CommandPenalty, RatePenalty, Terminal, Smoothing)
_HARD_ORDER: tuple[type, ...] = (Amplitude, Rate, TurnRateEnd, DecisionBox)
_SOFT_ORDER: tuple[type, ...] = (ImageBox, Forbidden, TerminalBox)


def _in_order(terms: Sequence[Any], order: tuple[type, ...], what: str) -> str | None:
    """None when ``terms`` are of the known classes in ``order`` (each once, Forbidden any
    number of times, penalties exclusive), else what is not supported."""
    last = -1
    for term in terms:
        if type(term) not in order:
            return f"the {what} {type(term).__name__}"
        i = order.index(type(term))
        if i < last or (i == last and type(term) is not Forbidden):
            return f"the {what} order ({type(term).__name__} again or out of place)"
        last = i
    if CommandPenalty in map(type, terms) and RatePenalty in map(type, terms):
        return "two input penalties"
    return None


def _forbidden(areas: list[Any]) -> tuple[Any, FloatArray, FloatArray, FloatArray]:
    """Kinds (F,), shapes (F, 7), polygon normals (P, 2) and offsets (P,)."""
    kinds = np.zeros(len(areas), dtype=np.int64)
    shape = np.zeros((len(areas), 7))
    normals, offsets = [np.zeros((0, 2))], [np.zeros(0)]
    first = 0
    for f, area in enumerate(areas):
        if isinstance(area, Circle):
            kinds[f] = CIRCLE
            shape[f, :3] = (*area.center_px, area.radius_px)
        elif isinstance(area, Ellipse):
            c, s = np.cos(area.angle_rad), np.sin(area.angle_rad)
            scale = area.axes_px.min()  # as Ellipse.clearance computes it
            A = (np.array([[c, s], [-s, c]]) / area.axes_px[:, None]) * scale
            kinds[f] = ELLIPSE
            shape[f] = (*area.center_px, *A.reshape(-1), scale)
        elif isinstance(area, ConvexPolygon):
            faces: FloatArray = area._normals  # type: ignore[attr-defined]
            kinds[f] = POLYGON
            shape[f, :2] = (first, len(faces))
            normals.append(faces)
            offsets.append(area._offsets)  # type: ignore[attr-defined]
            first += len(faces)
    return kinds, shape, np.ascontiguousarray(np.concatenate(normals)), np.concatenate(offsets)


class TermArrays(NamedTuple):
    """The static arguments of ``sqp.solve_step`` for the terms (see the module docstring)."""

    fterms: FloatArray
    iterms: IntArray
    L: FloatArray
    forbidden: IntArray
    shape: FloatArray
    normals: FloatArray
    offsets: FloatArray


def _cost_arrays(costs: Sequence[Cost], f: FloatArray, i: IntArray, L: FloatArray) -> None:
    i[0] = 1  # Q = I until a Tracking factor says otherwise
    for c in costs:
        if isinstance(c, Tracking) and c.L is not None:
            i[0], L[0] = 0, c.L
        elif isinstance(c, CommandPenalty | RatePenalty):
            i[1] = PENALTY_U if isinstance(c, CommandPenalty) else PENALTY_DELTA_U
            L[1] = c.L
        elif isinstance(c, Terminal):
            i[2], L[2] = 1, c.L
        elif isinstance(c, Smoothing):
            f[1] = c.sqrt_RV


def _row_arrays(constraints: Sequence[Constraint], f: FloatArray, i: IntArray) -> None:
    for c in constraints:
        if isinstance(c, Amplitude):
            i[3], f[6:8], f[8:10] = 1, c.lo, c.hi
        elif isinstance(c, Rate):
            i[4], f[10:12], f[12:14] = 1, c.lo, c.hi
        elif isinstance(c, TurnRateEnd):
            i[5], f[2], f[3] = 1, c.w_min, c.w_max
        elif isinstance(c, DecisionBox):
            i[6], f[4] = 1, c.limit
        elif isinstance(c, ImageBox):
            i[7], f[14:16], f[16:18] = 1, np.reshape(c.lo, 2), np.reshape(c.hi, 2)
        elif isinstance(c, TerminalBox):
            i[8], f[5] = 1, c.tol[0]


def pack_terms(costs: Sequence[Cost], constraints: Sequence[Constraint],
               Te_s: float) -> TermArrays | str:
    """The terms as arrays, or what the compiled step does not support."""
    hard = [c for c in constraints if not c.soft]
    soft = [c for c in constraints if c.soft]
    for terms, order, what in ((costs, _COST_ORDER, "cost"), (hard, _HARD_ORDER, "constraint"),
                               (soft, _SOFT_ORDER, "constraint")):
        reason = _in_order(terms, order, what)
        if reason is not None:
            return reason
    if not costs or type(costs[0]) is not Tracking:
        return "a cost without the tracking term first"
    f, i, L = np.zeros(18), np.zeros(9, dtype=np.int64), np.tile(np.eye(2), (3, 1, 1))
    f[0], i[1] = Te_s, PENALTY_NONE
    _cost_arrays(costs, f, i, L)
    _row_arrays(hard + soft, f, i)
    kinds, shape, normals, offsets = _forbidden(
        [c.area for c in soft if isinstance(c, Forbidden)])
    return TermArrays(f, i, L, kinds, shape, normals, offsets)


def pack_options(options: SolverOptions, settings: FloatArray
                 ) -> tuple[IntArray, FloatArray, FloatArray] | str:
    """``SolverOptions`` as (oint, ofloat, DAQP settings), or why the compiled step cannot
    follow them."""
    if options.method is not SolverKind.SQP:
        return f"the {options.method.value} method"
    if options.qp_solver is not QPSolverKind.DAQP:
        return f"the QP solver {options.qp_solver.value}"
    glob = {Globalization.NONMONOTONE_MERIT: NONMONOTONE_MERIT,
            Globalization.MERIT_BACKTRACKING: MERIT_BACKTRACKING,
            Globalization.FIXED_STEP: FIXED_STEP}[options.globalization]
    oint = np.array([glob, options.hessian_approx is HessianApprox.GAUSS_NEWTON_BFGS,
                     options.bfgs_after, options.second_order_correction, options.max_iter],
                    dtype=np.int64)
    return oint, np.array([options.tol_step, options.soft_penalty], dtype=float), settings


#: what a ``Prediction`` gives per sample: (x0, z base, z' base, direction)
SampleArrays = tuple[FloatArray, FloatArray, FloatArray, float]


class ModelFields(NamedTuple):
    """A predictor's static fields (``layout.py``) and its map from a ``Prediction`` to
    the sample's arrays."""

    floats: tuple[FloatArray, ...]  # M, Kp, Kv, weights, mid/half, tail maps, horizon, H
    ints: IntArray  # [flat, tanh, has tail]
    sample: Callable[[Prediction], SampleArrays]


def _flat(predictor: FlatPredictor) -> ModelFields:
    h = predictor.horizon
    x0 = np.zeros(3)
    tail = predictor._tail_map
    zeros = np.zeros((h.Np + 1, h.Np))
    tail_p, tail_v = (zeros, zeros) if tail is None else tail

    def sample(prediction: Prediction) -> SampleArrays:
        assert isinstance(prediction, FlatPrediction)
        return (x0, np.ascontiguousarray(prediction.z_base_px, dtype=float),
                np.ascontiguousarray(prediction.dz_base_pxps, dtype=float),
                float(prediction.direction))
    floats = (predictor.camera.H_inv, predictor.Kp, predictor.Kv, predictor.weights,
              np.zeros((2, 2)), tail_p, tail_v, predictor.camera.horizon_line,
              predictor.camera.H)
    return ModelFields(floats, np.array([1, 0, tail is not None], dtype=np.int64), sample)


def _nonlinear(predictor: NonlinearPredictor) -> ModelFields:
    h = predictor.horizon
    tanh = predictor._tanh
    mid_half = np.zeros((2, 2)) if tanh is None else np.array([tanh[0], tanh[1]], dtype=float)
    empty_k, empty_z = np.zeros((h.Np + 1, h.Nc)), np.zeros((h.Np + 1, 2))

    def sample(prediction: Prediction) -> SampleArrays:
        assert isinstance(prediction, MovesPrediction)
        return np.ascontiguousarray(prediction.x0, dtype=float), empty_z, empty_z, 1.0
    floats = (predictor.camera.H, empty_k, empty_k, predictor.weights, mid_half,
              np.zeros((h.Np + 1, h.Np)), np.zeros((h.Np + 1, h.Np)), np.zeros(3),
              predictor.camera.H)
    return ModelFields(floats, np.array([0, tanh is not None, 0], dtype=np.int64), sample)


def model_fields(predictor: Predictor) -> ModelFields | str:
    """The predictor's static fields, or why there are none."""
    if type(predictor) is FlatPredictor:
        return _flat(predictor)
    if type(predictor) is NonlinearPredictor:
        return _nonlinear(predictor)
    return f"the prediction model {type(predictor).__name__}"


def _bound(value: FloatArray | None, sign: float) -> FloatArray:
    return np.full(2, sign * np.inf) if value is None else np.asarray(value, dtype=float)


def _loop_fields(config: VPCConfig) -> tuple[FloatArray, FloatArray, FloatArray]:
    """IMC [Te, rate gain (NaN: none), visibility tol, v_start, rest tol], the limits
    (du_min, du_max, u_min, u_max rows) and Q."""
    model, gain = config.model, config.imc.disturbance_rate_gain
    flat = (model.v_start_mps, model.rest_tolerance_px) if isinstance(model, FlatModel) \
        else (0.0, 0.0)
    imc = np.array([config.Te_s, np.nan if gain is None else gain,
                    config.solver.visibility_tol_px, *flat])
    lim = config.limits
    limits = np.stack([_bound(lim.du_min, -1.0), _bound(lim.du_max, 1.0),
                       _bound(lim.u_min, -1.0), _bound(lim.u_max, 1.0)])
    return imc, limits, np.asarray(config.cost.Q_matrix, dtype=float)


def pack_all(config: VPCConfig, predictor: Predictor, costs: Sequence[Cost],
             constraints: Sequence[Constraint], settings: FloatArray
             ) -> tuple[FloatArray, IntArray, Callable[[Prediction], SampleArrays]] | str:
    """The controller's buffers (``layout.pack``) and its sample map, or what the compiled
    step does not cover."""
    model = model_fields(predictor)
    terms = pack_terms(costs, constraints, predictor.horizon.Te_s)
    opts = pack_options(config.solver, settings)
    for part in (model, terms, opts):
        if isinstance(part, str):
            return part
    assert not isinstance(model, str) and not isinstance(terms, str)
    assert not isinstance(opts, str)
    M, Kp, Kv, weights, mid_half, tail_p, tail_v, hline, H = model.floats
    imc, limits, Q = _loop_fields(config)
    floats = (M, Kp, Kv, weights, mid_half, terms.fterms, terms.L, terms.shape, terms.normals,
              terms.offsets, opts[1], opts[2], H, imc, limits, Q, hline,
              tail_p, tail_v)
    sf, si = layout.pack([_own(a) for a in floats],
                         [terms.forbidden, terms.iterms, opts[0], model.ints])
    return sf, si, model.sample
