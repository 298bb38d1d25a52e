"""DAQP's C solver called from compiled code (no Python between the iterations).

The ``daqp`` wheel exports its C API; ``daqp_quadprog`` is bound once as an external symbol,
so that the compiled functions that call it can be cached. The problem and result structs
of DAQP are filled in place in int64 buffers (their layout: ``daqp/include/types.h`` and
``api.h``; the same fields ``daqp.solve`` fills), and the settings are DAQP's own defaults,
as with ``daqp.solve`` without keywords: the same QP gives the same solution bit for bit.
"""

from __future__ import annotations

import ctypes
from typing import Any

import daqp
import numpy as np

from flatvpc.control.compiled.jit import UNAVAILABLE, njit
from flatvpc.types import FloatArray, Int32Array

#: numba keys a cached function on its own file only: this line changes whenever the
#: compiler's options (``jit.py``) change (``tests/control/test_compiled.py`` checks it),
#: so that the machine code of every kernel module is compiled again
DEPENDS_ON = "jit.py e66c3dd32b8f575c"

DAQP_INF = 1e30
_lib = ctypes.CDLL(daqp.__file__)


def _bind() -> Any:
    import llvmlite.binding as llvm
    from numba import types

    address = ctypes.cast(_lib.daqp_quadprog, ctypes.c_void_p).value
    llvm.add_symbol("daqp_quadprog", address)
    return types.ExternalFunction(
        "daqp_quadprog", types.void(types.voidptr, types.voidptr, types.voidptr))


quadprog: Any = _bind() if UNAVAILABLE is None else None


def default_settings() -> FloatArray:
    """DAQP's default settings struct, as a float buffer (room to spare)."""
    buf = np.zeros(64)
    fn = _lib.daqp_default_settings
    fn.argtypes, fn.restype = [ctypes.c_void_p], None
    fn(buf.ctypes.data)
    return buf


@njit
def solve_qp(H: FloatArray, f: FloatArray, A: FloatArray, bu: FloatArray, bl: FloatArray,
             settings: FloatArray, warm: Int32Array) -> tuple[int, FloatArray, FloatArray]:
    """``blower <= [x; A x] <= bupper`` (the first ``f.size`` entries of the bounds are simple
    bounds): DAQP's exit flag, x and the multipliers (bounds then rows).

    ``warm`` (int32, one per bound and row, or empty): DAQP's ``sense`` flags of the
    working set to start from (1 upper active, 3 lower active), updated to the solution's
    active set. The QP is strictly convex: the start changes the path, not the solution."""
    n, m = f.size, bu.size
    x, lam = np.empty(n), np.empty(m)
    sense = warm.copy() if warm.size == m else np.zeros(m, dtype=np.int32)
    prob = np.zeros(16, dtype=np.int64)  # DAQPProblem (int n, m, ms; pointers; nh; type)
    p32 = prob.view(np.int32)
    p32[0], p32[1], p32[2] = n, m, m - A.shape[0]
    prob[2], prob[3], prob[4] = H.ctypes.data, f.ctypes.data, A.ctypes.data
    prob[5], prob[6], prob[7] = bu.ctypes.data, bl.ctypes.data, sense.ctypes.data
    res = np.zeros(16, dtype=np.int64)  # DAQPResult (x, lam, fval, slack, exitflag, iter)
    res[0], res[1] = x.ctypes.data, lam.ctypes.data
    # DAQP may change its settings while it solves (e.g. switch on the proximal
    # regularisation for a singular Hessian): every QP starts from the defaults, as each
    # ``daqp.solve`` call does (a shared struct corrupted the heap on later QPs)
    fresh = settings.copy()
    quadprog(res.ctypes, prob.ctypes, fresh.ctypes)
    # numba frees an array after its last use in the function, and taking its address is
    # one: read every buffer DAQP holds a pointer to after it returns, so that none is
    # freed while DAQP writes into it (that corrupted the heap)
    if sense[0] + prob[0] + fresh[0] + res[0] == -1.0:
        return -1, x, lam
    flag = res.view(np.int32)[8]
    if warm.size == m and (flag == 1 or flag == 2):
        for i in range(m):
            warm[i] = 0 if lam[i] == 0.0 else (1 if lam[i] > 0.0 else 3)
    return flag, x, lam
