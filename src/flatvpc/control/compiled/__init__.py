"""The compiled control step: ``solver.solve_sqp`` with the NL-MPC and Flat-MPC
predictions, the built-in costs and constraints and DAQP, compiled by numba into one call
per step (``docs/solver.md``, "The compiled step").

``CompiledStep.build`` returns None, after a one-line notice, when the step cannot be
compiled: numba missing or disabled (``FLATVPC_COMPILED=0``), or a problem it does not
cover (a caller's own term, a registered model, the SLSQP reference, another QP solver).
The controller then runs the pure-Python step, which stays the reference: both give the
same solution (``tests/control/test_compiled.py``).

numba compiles the kernel once per machine and caches it (loading it takes about a
second). Until the cache exists, a controller does not wait for the compiler: the first
build starts it in a background process (``python -m flatvpc.control.compiled``, one at a
time) and runs the pure-Python step, saying so once; controllers built after it finished
load the cache. ``flatvpc compile`` (or ``compile_now``) compiles in the foreground.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flatvpc.control.constraints import Constraint
from flatvpc.control.costs import Cost
from flatvpc.control.options import SolverOptions
from flatvpc.control.predictors.base import Prediction, Predictor
from flatvpc.control.problem import Linearisation
from flatvpc.control.rows import Evaluation, StepData
from flatvpc.control.solver import SolveOutcome, SolveStatus
from flatvpc.types import FloatArray, Theta

if TYPE_CHECKING:  # numba is imported only when a controller is built
    from flatvpc.control.compiled.pack import ModelArrays, SampleArrays, TermArrays

_STATUS = tuple(SolveStatus)  # the kernel's status codes are these, in this order
_EMPTY = np.zeros(0)


@cache
def notice(message: str) -> None:
    """Print ``message`` on stderr, once per process."""
    print(f"flatvpc: {message}", file=sys.stderr, flush=True)


def _fallback(reason: str) -> None:
    notice(f"the compiled control step is not used ({reason}); running the pure-Python "
           "step (3-9x slower per step, docs/solver.md)")


def _cached(kernel: object) -> bool:
    """Whether numba's cache holds the kernel for these sources (False when that cannot
    be told: then the kernel is compiled in the background)."""
    try:
        return bool(kernel._cache._cache_file._load_index())  # type: ignore[attr-defined]
    except (AttributeError, OSError, EOFError, ValueError):
        return False


def _lock_path(kernel: object) -> Path:
    """The lock file of a background compilation, next to numba's cache."""
    try:
        folder = Path(kernel._cache._cache_path)  # type: ignore[attr-defined]
    except AttributeError:
        folder = Path(tempfile.gettempdir())
    return folder / "flatvpc-compile.lock"


_STALE_LOCK_S = 1800.0  # a compilation that has not finished by then died


def _compile_in_background(kernel: object) -> None:
    """Start ``python -m flatvpc.control.compiled`` unless one is running already."""
    lock = _lock_path(kernel)
    failed = lock.with_suffix(".failed")
    if failed.exists():  # it failed on this machine: say why, do not retry every build
        _fallback(f"its compilation failed: {failed.read_text(errors='replace').strip()}")
        return
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        if lock.exists() and time.time() - lock.stat().st_mtime > _STALE_LOCK_S:
            lock.unlink(missing_ok=True)
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return  # another process compiles it
    except OSError as exc:
        notice(f"cannot compile the control step in the background ({exc})")
        return
    os.close(fd)
    subprocess.Popen([sys.executable, "-m", "flatvpc.control.compiled", "--lock", str(lock)],
                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True)
    notice("compiling the fast control step in the background (once per machine, a few "
           "minutes); until it is ready, controllers run the pure-Python step")


def sample_arguments() -> tuple[Any, ...]:
    """Arguments of ``sqp.solve_step`` of the types every controller passes (a flat,
    Np = 10, Nc = 1 problem on zeros): calling it once compiles the one signature."""
    from flatvpc.control.compiled import daqp_c

    Np, z, K = 10, np.zeros((10, 2)), np.zeros((11, 1))
    fterms = np.zeros(18)
    fterms[0] = 0.1
    return (True, np.eye(3), K, K, np.ones(Np), False, np.zeros((2, 2)), np.zeros(3),
            np.zeros((11, 2)), np.zeros((11, 2)), 1.0, z, z, np.zeros(2), np.zeros(2),
            fterms, np.zeros(9, dtype=np.int64), np.tile(np.eye(2), (3, 1, 1)),
            np.zeros(0, dtype=np.int64), np.zeros((0, 7)), np.zeros((0, 2)), np.zeros(0),
            np.array([0, 1, 8, 1, 30], dtype=np.int64), np.array([1e-6, 1e6]),
            daqp_c.default_settings())


def compile_now() -> float:
    """Compile (or load) the kernel in this process, in the foreground; the seconds it
    took. Raises ``RuntimeError`` when numba cannot be used."""
    from flatvpc.control.compiled.jit import UNAVAILABLE

    if UNAVAILABLE is not None:
        raise RuntimeError(f"the compiled control step is unavailable: {UNAVAILABLE}")
    from flatvpc.control.compiled import sqp

    t0 = time.perf_counter()
    kernel: Any = sqp.solve_step
    try:
        kernel(*sample_arguments())
    except Exception as exc:  # numba's own errors (typing, lowering, LLVM)
        raise RuntimeError(f"numba could not compile the control step: "
                           f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}") from exc
    kernel.disable_compile()  # one signature: a stray layout must not compile
    return time.perf_counter() - t0


class CompiledStep:
    """The compiled solve of one controller's steps (its static arrays packed once)."""

    def __init__(self, model: ModelArrays, sample: Callable[[Prediction], SampleArrays],
                 terms: TermArrays, opts: tuple[object, ...]) -> None:
        from flatvpc.control.compiled import sqp

        self._kernel: Any = sqp.solve_step  # a numba dispatcher (its signatures, its cache)
        self._model, self._sample, self._static = model, sample, (*terms, *opts)

    @classmethod
    def build(cls, predictor: Predictor, costs: Sequence[Cost],
              constraints: Sequence[Constraint], options: SolverOptions) -> CompiledStep | None:
        """The compiled step for this controller, or None (after a notice) when there is
        none; the first build of a process loads (or compiles, once) the kernel."""
        from flatvpc.control.compiled.jit import UNAVAILABLE

        if UNAVAILABLE is not None:
            _fallback(UNAVAILABLE)
            return None
        from flatvpc.control.compiled import daqp_c, pack

        packer = pack.model_packer(predictor)
        terms = pack.pack_terms(costs, constraints, predictor.horizon.Te_s)
        opts = pack.pack_options(options, daqp_c.default_settings())
        for part in (packer, terms, opts):
            if isinstance(part, str):
                _fallback(f"it does not cover {part}")
                return None
        assert not isinstance(packer, str) and not isinstance(terms, str)
        assert not isinstance(opts, str)
        step = cls(packer[0], packer[1], terms, opts)
        return step if step._ready() else None

    def _call(self, sample: SampleArrays, data: tuple[FloatArray, FloatArray, FloatArray],
              theta0: Theta) -> tuple[int, int, Theta, float, float, float, FloatArray, FloatArray]:
        args = (*self._model, *sample, *data, theta0, *self._static)
        try:
            result: tuple[int, int, Theta, float, float, float, FloatArray, FloatArray] = \
                self._kernel(*args)
        except TypeError:  # an array of another layout (read-only, strided): never compile
            result = self._kernel(*(np.require(a, requirements=("C", "W"))
                                    if isinstance(a, np.ndarray) else a for a in args))
        return result

    def _ready(self) -> bool:
        """Whether the kernel is loaded, or cached and now loaded (about a second);
        otherwise its compilation is started in the background."""
        if self._kernel.signatures:
            return True
        if not _cached(self._kernel):
            _compile_in_background(self._kernel)
            return False
        try:
            compile_now()  # loads the cached machine code
        except RuntimeError as exc:
            _fallback(str(exc))
            return False
        return True

    def solve(self, prediction: Prediction, data: StepData, theta0: Theta) -> SolveOutcome | None:
        """``solver.solve_sqp`` on this step's problem; None when the prediction is
        undefined at the initial guess (where the reference raises ValueError)."""
        status, it, theta, cost, hv, sv, cmd, uv = self._call(
            self._sample(prediction), (data.target_px, data.disturbance_px, data.u_prev),
            theta0)
        if status >= len(_STATUS):
            return None
        ev = Evaluation(theta, uv, None, cmd, None, _EMPTY)
        lin = Linearisation(cost, _EMPTY, None, _EMPTY, None, _EMPTY, None, ev, hv, sv)
        return SolveOutcome(theta, _STATUS[status], it, lin)
