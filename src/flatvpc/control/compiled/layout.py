"""A controller's static data in two flat buffers, so that a compiled call takes few
arguments (numba's dispatch costs about 0.1 us per argument, and a step is tens of us).

``pack`` lays out named arrays: the float ones in ``sf``, the int ones after a header in
``si``; ``si[4 k : 4 k + 4]`` holds field ``k``'s offset and up to three dimensions.
The compiled ``f1``/``f2``/``f3``/``i1`` return views of a field, and ``problem`` rebuilds
one sample's ``ModelData``, ``TermData`` and ``Opts`` from the buffers and the sample's
own arrays. Field numbers are the constants below (``pack.py`` fills them in this order).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from flatvpc.control.compiled.jit import njit
from flatvpc.control.compiled.predict import ModelData
from flatvpc.control.compiled.sqp import Opts
from flatvpc.control.compiled.terms import TermData
from flatvpc.types import FloatArray, IntArray

#: numba keys a cached function on its own file only: this line changes whenever a module
#: these functions call changes (``tests/control/test_compiled.py`` checks it), so that
#: their machine code is compiled again
DEPENDS_ON = "predict.py ddbcd460a4d75360 sqp.py 1927c1cde1d3366c terms.py 22cc5364585ea9e5"

# float fields: the model (M: the homography the prediction uses, H: floor to image for
# the internal model's output), the terms (``pack.TermArrays``), the options, the IMC loop
(M, KP, KV, WEIGHTS, MID_HALF, FTERMS, L, SHAPE, NORMALS, OFFSETS, OFLOAT, SETTINGS, H,
 IMC, LIMITS, Q, HORIZON_LINE, TAIL_P, TAIL_V) = range(19)
# int fields
FORBIDDEN, ITERMS, OINT, MODEL = range(19, 23)
N_FIELDS = 23
# IMC: [Te, disturbance rate gain (NaN: none), visibility tol, v_start, rest tolerance]
TE, GAIN, VISIBILITY_TOL, V_START, REST_TOL = range(5)
# MODEL: [flat, tanh, the flat tail maps are used]
IS_FLAT, IS_TANH, HAS_TAIL = range(3)


def pack(floats: Sequence[FloatArray], ints: Sequence[IntArray]) -> tuple[FloatArray, IntArray]:
    """The buffers (sf, si) of the fields, floats then ints, in the constants' order."""
    if len(floats) + len(ints) != N_FIELDS:
        raise ValueError(f"{N_FIELDS} fields expected, got {len(floats) + len(ints)}")
    header = np.zeros(4 * N_FIELDS, dtype=np.int64)
    offset_f, offset_i = 0, header.size
    for k, a in enumerate((*floats, *ints)):
        if a.ndim > 3:
            raise ValueError(f"field {k} has {a.ndim} dimensions (3 at most)")
        dims = (*a.shape, *(1,) * (3 - a.ndim))
        is_float = k < len(floats)
        header[4 * k] = offset_f if is_float else offset_i
        header[4 * k + 1:4 * k + 4] = dims
        if is_float:
            offset_f += a.size
        else:
            offset_i += a.size
    sf = np.concatenate([np.ravel(np.asarray(a, dtype=np.float64)) for a in floats])
    si = np.concatenate([header, *(np.ravel(np.asarray(a, dtype=np.int64)) for a in ints)])
    return np.ascontiguousarray(sf), np.ascontiguousarray(si)


@njit
def f1(sf: FloatArray, si: IntArray, k: int) -> FloatArray:
    o = si[4 * k]
    return sf[o:o + si[4 * k + 1]]


@njit
def f2(sf: FloatArray, si: IntArray, k: int) -> FloatArray:
    o, a, b = si[4 * k], si[4 * k + 1], si[4 * k + 2]
    return sf[o:o + a * b].reshape((a, b))


@njit
def f3(sf: FloatArray, si: IntArray, k: int) -> FloatArray:
    o, a, b, c = si[4 * k], si[4 * k + 1], si[4 * k + 2], si[4 * k + 3]
    return sf[o:o + a * b * c].reshape((a, b, c))


@njit
def i1(si: IntArray, k: int) -> IntArray:
    o = si[4 * k]
    return si[o:o + si[4 * k + 1]]


@njit
def problem(sf: FloatArray, si: IntArray, x0: FloatArray, zb: FloatArray, dzb: FloatArray,
            direction: float, target: FloatArray, dist: FloatArray,
            u_prev: FloatArray) -> tuple[ModelData, TermData, Opts]:
    """One sample's problem: the static fields with the sample's arrays (``pack.py``)."""
    Kp, mh, fterms, chol = (f2(sf, si, KP), f2(sf, si, MID_HALF), f1(sf, si, FTERMS),
                            f3(sf, si, L))
    model, iterms, oint, ofloat = i1(si, MODEL), i1(si, ITERMS), i1(si, OINT), f1(sf, si, OFLOAT)
    md = ModelData(model[IS_FLAT] == 1, Kp.shape[0] - 1, Kp.shape[1], fterms[0],
                   f2(sf, si, M), x0, model[IS_TANH] == 1, mh[0], mh[1], zb, dzb, Kp,
                   f2(sf, si, KV), direction, f1(sf, si, WEIGHTS))
    td = TermData(target, dist, u_prev, chol[0], iterms[0] == 1, iterms[1], chol[1],
                  iterms[2] == 1, chol[2], fterms[1], iterms[3] == 1, fterms[6:8],
                  fterms[8:10], iterms[4] == 1, fterms[10:12], fterms[12:14], iterms[5] == 1,
                  fterms[2], fterms[3], iterms[6] == 1, fterms[4], iterms[7] == 1,
                  fterms[14:16], fterms[16:18], i1(si, FORBIDDEN), f2(sf, si, SHAPE),
                  f2(sf, si, NORMALS), f1(sf, si, OFFSETS), iterms[8] == 1, fterms[5])
    o = Opts(oint[0], oint[1] == 1, oint[2], oint[3] == 1, oint[4], ofloat[0], ofloat[1],
             f1(sf, si, SETTINGS))
    return md, td, o
