"""Where a campaign's runs execute: the ``Executor`` protocol and the local ones.

An executor maps ``execute`` (or any top-level, picklable ``RunSpec -> row`` function) over
runs and yields one row per run, in any order. When its consumer stops iterating (an
interruption, or the generator closed), it submits nothing more and cancels what is
pending. ``close()`` frees its workers. ``PoolExecutor`` is a local process pool
(``concurrent.futures``); ``SerialExecutor`` runs in this process (tests, debugging); the
Dask one is ``flatvpc.report.campaign.dask_executor.DaskExecutor``.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing
import os
import signal
import warnings
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from flatvpc.report.campaign.runs import RunSpec, failed_row

#: A run's function: a RunSpec to its row.
RunFn = Callable[[RunSpec], dict[str, Any]]
#: Runs submitted ahead per worker (so that a worker never waits for the next one).
AHEAD_PER_WORKER = 2
#: Seconds given to the workers to end after an interruption, before they are killed.
STOP_GRACE_S = 2.0
#: Signals that a closed terminal (SIGHUP) or Ctrl-\ (SIGQUIT) sends to the whole process
#: group: blocked in the helper processes (see ``group_signals_blocked``).
GROUP_SIGNALS = (signal.SIGHUP, signal.SIGQUIT)


@contextlib.contextmanager
def group_signals_blocked() -> Iterator[None]:
    """Processes and threads started inside inherit SIGHUP and SIGQUIT blocked.

    A closed terminal signals the whole process group: multiprocessing's resource tracker
    and forkserver (and Dask's nannies) would die of it at once, while the parent is still
    stopping its workers, and print tracebacks on their way out. The parent alone decides
    to stop (it still receives both signals), and ends its helpers and workers itself.
    """
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, GROUP_SIGNALS)
    except (AttributeError, OSError, ValueError):  # no sigmask here (not POSIX)
        old = None
    try:
        yield
    finally:
        if old is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def start_helpers(ctx: Any) -> None:
    """Start multiprocessing's resource tracker, and the forkserver of ``ctx`` if it is
    one, with the group's signals blocked (``group_signals_blocked``): started here, once,
    rather than by whichever pool or queue needs them first."""
    from multiprocessing import forkserver, resource_tracker

    with group_signals_blocked():
        resource_tracker.ensure_running()
        if ctx.get_start_method() == "forkserver":
            forkserver.ensure_running()


class Executor(Protocol):
    """What runs a campaign: ``map_unordered(fn, runs)`` yields ``fn(run)`` for each run,
    in any order; ``close()`` frees the workers."""

    def map_unordered(self, fn: RunFn, runs: Iterable[RunSpec]) -> Iterator[dict[str, Any]]: ...

    def close(self) -> None: ...


class SerialExecutor:
    """Every run in this process, in order (tests, debugging: ``--workers 0``)."""

    workers = 1

    def map_unordered(self, fn: RunFn, runs: Iterable[RunSpec]) -> Iterator[dict[str, Any]]:
        for run in runs:
            yield fn(run)

    def close(self) -> None:
        pass


def _worker_init() -> None:
    """A worker ignores the terminal's signals (Ctrl-C, a closed terminal reach the whole
    process group): the parent alone decides to stop, and ends its workers."""
    for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGQUIT):
        with contextlib.suppress(ValueError, OSError):
            signal.signal(sig, signal.SIG_IGN)
    with contextlib.suppress(ValueError, OSError):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    warnings.simplefilter("ignore", RuntimeWarning)


def _ready() -> bool:
    """A worker's first task: it started and imported the runs' code."""
    return True


def _context() -> Any:
    """A start method without fork's hazards in a threaded parent (the progress bar, the
    pool's own threads): forkserver, its server preloaded with the runs' code."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["flatvpc.report.campaign.runs"])
        return ctx
    return multiprocessing.get_context("spawn")


class PoolExecutor:
    """A local pool of ``workers`` processes (default: every core), started by forkserver
    (spawn where there is none): a script that uses it needs the main-module guard
    ``if __name__ == "__main__":``, as with any non-fork start method."""

    def __init__(self, workers: int | None = None) -> None:
        count = (os.cpu_count() or 1) if workers is None else workers
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        self.workers = count
        self._pool: ProcessPoolExecutor | None = None

    def _start(self) -> ProcessPoolExecutor:
        """The pool, started and checked: a worker that cannot even start (an import that
        fails there, a script without ``if __name__ == "__main__":``) is an error, never a
        campaign of failed runs."""
        if self._pool is None:
            ctx = _context()
            start_helpers(ctx)
            pool = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_worker_init)
            try:
                pool.submit(_ready).result()
            except BrokenProcessPool:
                pool.shutdown(wait=False, cancel_futures=True)
                raise RuntimeError("the campaign's worker processes die as they start (a script "
                                   "that runs a campaign needs 'if __name__ == \"__main__\":')") from None
            self._pool = pool
        return self._pool

    def map_unordered(self, fn: RunFn, runs: Iterable[RunSpec]) -> Iterator[dict[str, Any]]:
        """``fn(run)`` for every run, ``2 * workers`` submitted ahead. A worker that dies
        breaks the whole pool without telling which run killed it: the runs in flight then
        go again one at a time on a new pool, and the one that kills its worker alone gets a
        ``failed`` row."""
        todo = iter(runs)
        suspects: collections.deque[RunSpec] = collections.deque()
        pending: dict[Future[dict[str, Any]], RunSpec] = {}
        alone = False  # whether the run in flight is a suspect, run by itself
        ahead = AHEAD_PER_WORKER * self.workers

        def fill() -> None:
            nonlocal alone
            pool = self._start()
            if suspects:
                if not pending:
                    run = suspects.popleft()
                    pending[pool.submit(fn, run)] = run
                    alone = True
                return
            alone = False
            while len(pending) < ahead:
                nxt = next(todo, None)
                if nxt is None:
                    return
                pending[pool.submit(fn, nxt)] = nxt

        stopped = True
        try:
            fill()
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                broken = False
                for future in sorted(done, key=lambda f: pending[f].index):
                    run = pending[future]
                    try:
                        row = future.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    except Exception as exc:  # the run could not be sent or returned
                        row = failed_row(run, f"{type(exc).__name__}: {exc}")
                    del pending[future]
                    yield row
                if broken:
                    lost = sorted(pending.values(), key=lambda r: r.index)
                    pending.clear()
                    self._kill()
                    if alone:
                        yield failed_row(lost[0], "the worker process running it died (it may "
                                         "have run out of memory or crashed)")
                    else:
                        suspects.extend(lost)
                fill()
            stopped = False
        finally:
            if stopped:
                self._stop(pending)

    def _stop(self, pending: dict[Future[dict[str, Any]], RunSpec]) -> None:
        for future in pending:
            future.cancel()
        self._kill()

    def _kill(self) -> None:
        """End the pool now: queued runs cancelled, running workers terminated."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        processes = list((getattr(pool, "_processes", None) or {}).values())
        for p in processes:  # first: the pool's shutdown below then finds them gone
            with contextlib.suppress(Exception):
                p.terminate()
        with contextlib.suppress(Exception):
            pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            with contextlib.suppress(Exception):
                p.join(STOP_GRACE_S)
                if p.is_alive():
                    p.kill()

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)
