"""The compiled control step: ``solver.solve_sqp`` with the NL-MPC and Flat-MPC
predictions, the built-in costs and constraints and DAQP, compiled by numba into one call
per step (``docs/solver.md``, "The compiled step").

``CompiledStep.build`` returns None, after a one-line notice, when the step cannot be
compiled: numba missing or disabled (``FLATVPC_COMPILED=0``), or a problem it does not
cover (a caller's own term, a registered model, the SLSQP reference, another QP solver).
The controller then runs the pure-Python step, which stays the reference: both give the
same solution (``tests/control/test_compiled.py``).

The kernels (``kernels()``) are the step's two and the estimator's two
(``control/estimators/ekf_kernels.py``), compiled, cached and checked together.

numba compiles the kernels once per machine and caches them in a per-user folder that every
venv finds (``shared_cache``; loading it takes about a second). Until the cache exists, a
controller does not wait for the compiler: the first build starts it in a background
process (``python -m flatvpc.control.compiled``, one at a time per machine) and runs the
pure-Python step, saying so once; controllers built after it finished load the cache.
``compile_foreground`` (``flatvpc compile``, ``bench``, ``campaign``, the test suite)
compiles while the caller waits: one line before, the elapsed time after, in a child
process so that a signal ends the wait at once (``compile_now`` compiles in this process).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from flatvpc.control.config import VPCConfig
from flatvpc.control.constraints import Constraint
from flatvpc.control.costs import Cost
from flatvpc.control.predictors.base import Prediction, Predictor
from flatvpc.control.problem import Linearisation
from flatvpc.control.rows import Evaluation, StepData
from flatvpc.control.solver import SolveOutcome, SolveStatus
from flatvpc.types import FloatArray, IntArray, Theta

if TYPE_CHECKING:  # numba is imported only when a controller is built
    from flatvpc.control.compiled.pack import SampleArrays

_STATUS = tuple(SolveStatus)  # the kernel's status codes are these, in this order
_EMPTY = np.zeros(0)
_ZERO2 = np.zeros(2)  # the applied command's slot when there is none


@cache
def notice(message: str) -> None:
    """Print ``message`` on stderr, once per process."""
    print(f"flatvpc: {message}", file=sys.stderr, flush=True)


#: The values of ``FLATVPC_COMPILED`` (case and spaces aside) that turn the step off, and
#: those that keep it on (empty: as unset); ``jit.py`` reads it.
COMPILED_OFF = ("0", "false", "no", "off")
COMPILED_ON = ("1", "true", "yes", "on", "")
#: What a failure to compile or load points at: the cache rebuilt whole.
FORCE_HINT = "`flatvpc compile --force` rebuilds numba's cache"


def compiled_setting_problem() -> str | None:
    """Why ``FLATVPC_COMPILED`` is refused (None: unset or a known value). ``jit.py``
    takes every value but the off ones as on, so a typo (``banana``) would pass unsaid."""
    value = os.environ.get("FLATVPC_COMPILED")
    if value is None or value.strip().lower() in COMPILED_OFF + COMPILED_ON:
        return None
    return (f"FLATVPC_COMPILED={value!r} is not a known value (accepted: "
            f"{', '.join(COMPILED_OFF)} to disable the compiled step; "
            f"{', '.join(v for v in COMPILED_ON if v)} to enable it)")


def _check_environment() -> None:
    """One line each (once: ``cache_problem`` is cached) for a setting that numba or
    ``jit.py`` would otherwise ignore without a word: an unknown ``FLATVPC_COMPILED``
    (taken as on) and a ``NUMBA_CACHE_DIR`` that is not a folder (numba then caches
    elsewhere, so the folder the user chose never fills)."""
    problem = compiled_setting_problem()
    if problem is not None:
        notice(f"warning: {problem}; taken as on")
    cache_dir = os.environ.get("NUMBA_CACHE_DIR", "")
    if cache_dir and os.path.exists(cache_dir) and not os.path.isdir(cache_dir):
        notice(f"warning: NUMBA_CACHE_DIR={cache_dir} is not a folder: numba ignores it and "
               "caches the compiled step in its default folder")


def _probe() -> None:
    """A function of this folder for ``cache_problem`` to ask numba where it would cache."""


@cache
def cache_problem() -> str | None:
    """Why the compiled step cannot be used here (None when it can): numba missing or
    disabled (``jit.UNAVAILABLE``), or no writable folder for numba's cache (the package
    read-only, no writable user cache, an unusable ``NUMBA_CACHE_DIR``). numba refuses
    ``cache=True`` there when a function is decorated, so the step's modules could not even
    be imported: this asks first, on a function of this folder (decorating compiles
    nothing), so that the pure-Python step runs after one line instead."""
    from flatvpc.control.compiled.jit import UNAVAILABLE

    _check_environment()
    if UNAVAILABLE is not None:
        return UNAVAILABLE
    import numba

    try:
        numba.njit(cache=True)(_probe)
    except RuntimeError:  # "cannot cache function ...: no locator available for file ..."
        return ("numba has no writable folder for its cache (the user cache and the "
                "package's __pycache__ are read-only; NUMBA_CACHE_DIR can name a writable one)")
    return None


def _fallback(reason: str) -> None:
    notice(f"the compiled control step is not used ({reason}); running the pure-Python "
           "step (8-28x slower per step, docs/solver.md)")


def _cached(kernel: object) -> bool:
    """Whether numba's cache holds the kernel for these sources (False when that cannot
    be told: then the kernel is compiled in the background). An index numba cannot read
    (truncated, overwritten) is removed with the cache's other unreadable files, in one
    line (``numba_cache.repair``), so that the compilation started next can write it again."""
    from flatvpc.control.compiled import numba_cache

    try:
        return bool(kernel._cache._cache_file._load_index())  # type: ignore[attr-defined]
    except AttributeError:
        return False
    except Exception:  # a damaged pickle raises about anything
        folder = numba_cache.cache_folder(kernel)
        bad = numba_cache.repair(folder) if folder is not None and folder.is_dir() else []
        if bad and folder is not None:
            notice(numba_cache.describe(folder, bad))
        return False


def _lock_path(kernel: object) -> Path:
    """The lock file of a background compilation, next to numba's cache."""
    try:
        folder = Path(kernel._cache._cache_path)  # type: ignore[attr-defined]
    except AttributeError:
        folder = Path(tempfile.gettempdir())
    return folder / "flatvpc-compile.lock"


_STALE_LOCK_S = 1800.0  # a compilation that has not finished by then died


def _take_lock(lock: Path) -> None:
    """Create ``lock`` (the right to compile; a stale one is taken over): FileExistsError
    while another process compiles, OSError when it cannot be written."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    if lock.exists() and time.time() - lock.stat().st_mtime > _STALE_LOCK_S:
        lock.unlink(missing_ok=True)
    os.close(os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY))


def _child_command(lock: Path) -> list[str]:
    """The process that compiles into the cache and removes ``lock`` when done."""
    return [sys.executable, "-m", "flatvpc.control.compiled", "--lock", str(lock)]


def _compile_in_background(kernel: object) -> None:
    """Start ``python -m flatvpc.control.compiled`` unless one is running already."""
    from flatvpc.control.compiled import numba_cache

    lock = _lock_path(kernel)
    failed = lock.with_suffix(".failed")
    bad = numba_cache.repair(lock.parent) if failed.exists() and lock.parent.is_dir() else []
    if bad:  # it failed on an unreadable cache, now removed (with the marker): retry
        notice(numba_cache.describe(lock.parent, bad))
    if failed.exists():  # it failed on this machine: say why, do not retry every build
        _fallback(f"its compilation failed: {failed.read_text(errors='replace').strip()}")
        return
    try:
        _take_lock(lock)
    except FileExistsError:  # another process (or this one, for an earlier controller)
        notice(BACKGROUND_NOTICE)  # the same line: said once in a process
        return
    except OSError as exc:
        notice(f"cannot compile the control step in the background ({exc})")
        return
    subprocess.Popen(_child_command(lock), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True)
    notice(BACKGROUND_NOTICE)


#: What a controller says when the compiled step is being compiled in the background.
BACKGROUND_NOTICE = ("the fast control step is being compiled in the background (once per "
                     "machine, a few minutes); until it is ready, controllers run the "
                     "pure-Python step")


def kernels() -> tuple[Any, ...]:
    """The compiled functions called from Python, in ``sample_arguments``' order:
    ``step.solve_step``, ``step.imc_step`` and the estimator's ``ekf_kernels.ekf_period``
    and ``ekf_kernels.sent_command`` (cached in the same folder: ``ekf_kernels``)."""
    from flatvpc.control.compiled import step
    from flatvpc.control.estimators import ekf_kernels

    return step.solve_step, step.imc_step, ekf_kernels.ekf_period, ekf_kernels.sent_command


def sample_arguments() -> tuple[tuple[Any, ...], ...]:
    """Arguments of ``kernels()`` of the types every controller passes (a flat, Np = 10,
    Nc = 1 problem on zeros; the EKF's period): calling each once compiles its one
    signature."""
    from flatvpc.control.compiled import layout
    from flatvpc.control.estimators import ekf_kernels

    Np, z, K = 10, np.zeros((10, 2)), np.zeros((11, 1))
    f = [np.eye(3), K, K, np.ones(Np), np.zeros((2, 2)), np.zeros(18), np.zeros((3, 2, 2)),
         np.zeros((0, 7)), np.zeros((0, 2)), np.zeros(0), np.zeros(2), np.zeros(64),
         np.eye(3), np.zeros(5), np.zeros((4, 2)), np.eye(2), np.zeros(3),
         np.zeros((11, Np)), np.zeros((11, Np))]
    i = [np.zeros(0, dtype=np.int64), np.zeros(9, dtype=np.int64),
         np.zeros(5, dtype=np.int64), np.zeros(3, dtype=np.int64)]
    sf, si = layout.pack(f, i)
    solve = (sf, si, np.zeros(3), np.zeros((11, 2)), np.zeros((11, 2)), 1.0, z, z,
             np.zeros(2), np.zeros(2))
    state = np.zeros(step_state_size(1))
    imc = (sf, si, state, z, np.full(2, np.nan), np.zeros(2), False, 0.0, 0,
           np.zeros(13 + 2 * Np))
    return solve, imc, *ekf_kernels.sample_arguments()


def step_state_size(Nc: int) -> int:
    """The length of a controller's state buffer (``step.py``)."""
    return 18 + 2 * Nc


def compile_now(force: bool = False, rebuild: bool = True) -> float:
    """Compile (or load) the kernel in this process, in the foreground; the seconds it
    took. Raises ``RuntimeError`` when numba cannot be used.

    A cache numba cannot read is repaired (``numba_cache.call_repairing``, one line) and, with
    ``rebuild``, compiled again here; without it ``numba_cache.CacheRepairedError`` is raised (a
    controller then compiles in the background rather than for minutes in the
    foreground). ``force``: the cache is emptied first, everything compiled afresh."""
    unavailable = cache_problem()
    if unavailable is not None:
        raise RuntimeError(f"the compiled control step is unavailable: {unavailable}")
    from flatvpc.control.compiled import numba_cache, step

    compiled = kernels()
    folder = numba_cache.cache_folder(step.imc_step)
    if force and folder is not None and folder.is_dir():
        notice(f"removed {numba_cache.clear(folder)} files of numba's cache in {folder}; compiling "
               "the control step afresh (a few minutes)")
    t0 = time.perf_counter()
    try:
        numba_cache.call_repairing(list(zip(compiled, sample_arguments(), strict=True)), folder,
                             rebuild, notice)
    except numba_cache.CacheRepairedError:
        raise
    except Exception as exc:  # numba's own errors (typing, lowering, LLVM)
        from flatvpc.realtime.signals import interruption

        if interruption(exc) is not None:  # a signal numba wrapped: no failure to report
            raise
        first = (str(exc).splitlines() or [""])[0][:200]
        hint = "" if force else f" ({FORCE_HINT})"
        raise RuntimeError(f"numba could not compile the control step: "
                           f"{type(exc).__name__}: {first}{hint}") from exc
    for kernel in compiled:
        kernel.disable_compile()  # one signature: a stray layout must not compile
    if folder is not None:  # a marker of an earlier failure is obsolete now
        (folder / numba_cache.FAILED_MARKER).unlink(missing_ok=True)
    return time.perf_counter() - t0


class Readiness(NamedTuple):
    """What ``compile_foreground`` did: its seconds, whether it compiled (else it loaded
    the cache) and the cache's folder."""

    seconds: float
    compiled: bool
    folder: Path | None


def _all_cached() -> bool:
    """Whether the cache holds every kernel for these sources (reads their indexes)."""
    return all(_cached(kernel) for kernel in kernels())


def compile_foreground(say: Callable[[str], None] = notice, *, force: bool = False,
                       live: bool | None = None, done_line: bool = True) -> Readiness:
    """Load the kernels, compiling them first when the cache is cold (``force``: afresh,
    the cache emptied), for a caller that must not run the pure-Python step meanwhile.

    A compilation is said with ``say`` before it starts, and its elapsed time after it
    (``done_line``); ``live`` (default: stderr is a terminal) also shows a spinner with
    the elapsed time. It runs in a child process (``_child_command``): a signal ends the
    wait at once, the child with it, and is raised here (numba interrupted in this
    process could swallow the exception, "Exception ignored", and report a failure).
    Raises ``RuntimeError`` when the step cannot be compiled (its reason)."""
    unavailable = cache_problem()
    if unavailable is not None:
        raise RuntimeError(f"the compiled control step is unavailable: {unavailable}")
    from flatvpc.control.compiled import numba_cache, step

    folder = numba_cache.cache_folder(step.imc_step)
    t0 = time.perf_counter()
    afresh = ""
    if force and folder is not None and folder.is_dir():
        afresh = f" afresh (removed {numba_cache.clear(folder)} files of its cache)"
    elif _all_cached():
        with contextlib.suppress(numba_cache.CacheRepairedError):  # repaired: compiled below
            return Readiness(compile_now(rebuild=False), False, folder)
    say(f"compiling the fast control step{afresh} (once per machine: 2-5 minutes on 2 "
        f"cores) into {folder}")
    _compile_in_child(_lock_path(step.imc_step), sys.stderr.isatty() if live is None else live)
    if not _all_cached():
        raise RuntimeError(f"the compiled control step is not in its cache {folder} after "
                           "its compilation")
    try:
        compile_now(rebuild=False)  # loads what the child wrote
    except numba_cache.CacheRepairedError as exc:
        raise RuntimeError(str(exc)) from None
    seconds = time.perf_counter() - t0
    if done_line:
        say(f"compiled the fast control step in {seconds:.1f} s")
    return Readiness(seconds, True, folder)


def _compile_in_child(lock: Path, live: bool) -> None:
    """Compile in ``_child_command`` and wait for it (or, when another process holds
    ``lock``, for that one); a failure raises ``RuntimeError`` with the child's reason, an
    interruption of the wait stops the child and is raised."""
    try:
        _take_lock(lock)
    except FileExistsError:
        _wait(lambda timeout: _gone(lock, timeout),
              "waiting for the compilation under way in another process", live)
        return
    except OSError as exc:
        raise RuntimeError(f"cannot compile the control step ({exc})") from None
    with tempfile.TemporaryFile() as err:
        try:
            child = subprocess.Popen(_child_command(lock), stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=err)
        except BaseException:
            lock.unlink(missing_ok=True)
            raise
        try:
            _wait(lambda timeout: _exited(child, timeout), "compiling the fast control step",
                  live)
        except BaseException:  # a signal: the child ends with it, no failure is recorded
            _stop(child)
            lock.unlink(missing_ok=True)
            raise
        if child.returncode != 0:
            err.seek(0)
            lines = err.read().decode(errors="replace").strip().splitlines()
            raise RuntimeError(lines[-1] if lines else "the compilation of the control step "
                               f"ended with exit code {child.returncode}")


def _exited(child: subprocess.Popen[bytes], timeout: float) -> bool:
    try:
        child.wait(timeout)
    except subprocess.TimeoutExpired:
        return False
    return True


def _gone(lock: Path, timeout: float) -> bool:
    """Whether ``lock`` is gone, looked at again after ``timeout`` (another process's)."""
    if lock.exists():
        time.sleep(timeout)
    return not lock.exists()


def _stop(child: subprocess.Popen[bytes]) -> None:
    """End ``child`` (SIGTERM: it removes its lock and exits), killed if it lingers."""
    with contextlib.suppress(OSError):
        child.terminate()
    if not _exited(child, 5.0):
        with contextlib.suppress(OSError):
            child.kill()
        child.wait()


def _wait(done: Callable[[float], bool], label: str, live: bool) -> None:
    """Call ``done(1 s)`` until it is true; on a terminal, a spinner shows ``label`` and
    the elapsed time meanwhile (rich, on stderr, erased at the end)."""
    t0 = time.monotonic()
    with _spinner(label, live) as update:
        while not done(1.0):
            update(f"{label}: {time.monotonic() - t0:.0f} s")


@contextlib.contextmanager
def _spinner(label: str, live: bool) -> Iterator[Callable[[str], None]]:
    if not live:
        yield lambda text: None
        return
    from rich.console import Console

    with Console(stderr=True).status(label) as status:
        yield lambda text: status.update(text)


class CompiledStep:
    """The compiled steps of one controller (its static data packed once): ``solve`` (one
    sample's SQP) and ``step`` (a whole IMC step on a state buffer, ``state``)."""

    def __init__(self, sf: FloatArray, si: IntArray,
                 sample: Callable[[Prediction], SampleArrays], Nc: int) -> None:
        from flatvpc.control.compiled import step

        self._solve: Any = step.solve_step  # numba dispatchers (their signatures, cache)
        self._step: Any = step.imc_step
        self._sf, self._si, self._sample, self._Nc = sf, si, sample, Nc

    @classmethod
    def build(cls, config: VPCConfig, predictor: Predictor, costs: Sequence[Cost],
              constraints: Sequence[Constraint]) -> CompiledStep | None:
        """The compiled step for this controller, or None (after a notice) when there is
        none; the first build of a process loads (or compiles, once) the kernels."""
        unavailable = cache_problem()
        if unavailable is not None:
            _fallback(unavailable)
            return None
        from flatvpc.control.compiled import daqp_c, pack

        packed = pack.pack_all(config, predictor, costs, constraints, daqp_c.default_settings())
        if isinstance(packed, str):
            _fallback(f"it does not cover {packed}")
            return None
        compiled = cls(*packed, config.horizon.Nc)
        return compiled if compiled._ready() else None

    def _ready(self) -> bool:
        """Whether the kernels are loaded, or cached and now loaded (about a second);
        otherwise their compilation is started in the background."""
        if all(kernel.signatures for kernel in kernels()):
            return True
        if not _all_cached():
            _compile_in_background(self._step)
            return False
        from flatvpc.control.compiled.numba_cache import CacheRepairedError

        try:
            compile_now(rebuild=False)  # loads the cached machine code
        except CacheRepairedError:  # unreadable files removed: compiled again in the background
            _compile_in_background(self._step)
            return False
        except RuntimeError as exc:
            _fallback(str(exc))
            return False
        return True

    def new_state(self, x: FloatArray, u_prev: FloatArray) -> FloatArray:
        """A state buffer at the model state ``x`` with ``u_prev`` running, as after
        ``reset``: no disturbance, no warm start, moving forward (``step.py``'s layout)."""
        from flatvpc.control.compiled import step

        state = np.zeros(step_state_size(self._Nc))
        state[step.S_X:step.S_X + 3], state[step.S_U:step.S_U + 2] = x, u_prev
        state[step.S_AGE], state[step.S_DIRECTION] = 1.0, 1.0
        return state

    def step(self, state: FloatArray, reference_px: FloatArray, y_px: FloatArray,
             u_applied: FloatArray | None, lead_s: float, policy: int,
             out: FloatArray) -> int:
        """``step.imc_step`` (``y_px`` NaN: no measurement): its return code."""
        has_ua = u_applied is not None
        args = (self._sf, self._si, state, reference_px, y_px,
                u_applied if u_applied is not None else _ZERO2, has_ua, lead_s, policy, out)
        try:
            code: int = self._step(*args)
        except TypeError:  # an array of another layout (read-only, strided): never compile
            code = self._step(*(np.require(a, requirements=("C", "W"))
                                if isinstance(a, np.ndarray) and a is not state and a is not out
                                else a for a in args))
        return code

    def solve(self, prediction: Prediction, data: StepData, theta0: Theta) -> SolveOutcome | None:
        """``solver.solve_sqp`` on this step's problem; None when the prediction is
        undefined at the initial guess (where the reference raises ValueError)."""
        args = (self._sf, self._si, *self._sample(prediction), data.target_px,
                data.disturbance_px, data.u_prev, theta0)
        try:
            status, it, theta, cost, hv, sv, cmd, uv = self._solve(*args)
        except TypeError:  # as in ``step``
            status, it, theta, cost, hv, sv, cmd, uv = self._solve(
                *(np.require(a, requirements=("C", "W")) if isinstance(a, np.ndarray) else a
                  for a in args))
        if status >= len(_STATUS):
            return None
        ev = Evaluation(theta, uv, None, cmd, None, _EMPTY)
        lin = Linearisation(cost, _EMPTY, None, _EMPTY, None, _EMPTY, None, ev, hv, sv)
        return SolveOutcome(theta, _STATUS[status], it, lin)
