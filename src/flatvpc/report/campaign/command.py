"""``flatvpc campaign``: run a campaign's missing runs, write its results and summary.

``run_campaign`` plans the runs, opens (or resumes) the folder, runs what is missing on an
executor (a local process pool, or Dask with ``dask``), flushes the rows as they come, and
writes the summary at the end. A terminating signal stops the submissions; what finished
is flushed, and the same command resumes from there.

Resuming runs what is missing, and runs again every run whose row is ``failed`` (it could
not run: a worker lost, a transient error); the summary line says how many. A ``fault``
(the run ended early) is a result, and is kept. While a command writes a folder, the folder
is locked (``lock``): a second command on the same ``--out`` is refused.

The command ends within ``EXIT_GRACE_S`` of a terminating signal whatever it is doing:
past that, a watchdog kills the workers and helpers left and ends the process with the
signal's exit code, once any flush under way has finished (the results file is never torn).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flatvpc.cli_common import UserError
from flatvpc.realtime.signals import Interrupted, SignalGuard, interruption
from flatvpc.report.campaign.executors import Executor, PoolExecutor, SerialExecutor
from flatvpc.report.campaign.lock import FolderLock
from flatvpc.report.campaign.runs import RunSpec, execute, iter_plan
from flatvpc.report.campaign.spec import Campaign, load_campaign

#: The default folder of a campaign's outputs (``--out``): ``flatvpc-campaigns/NAME``.
DEFAULT_ROOT = Path("flatvpc-campaigns")
#: The most workers ``--workers`` takes.
MAX_WORKERS = 4096
#: The module that writes ``summary.md`` and ``figures/`` (optional).
SUMMARY_MODULE = "flatvpc.report.campaign.summary"
DASK_MODULE = "flatvpc.report.campaign.dask_executor"
#: Seconds from a terminating signal to the end of the command, at the most (a flush under
#: way is let finish first, for at most FLUSH_GRACE_S more).
EXIT_GRACE_S = 10.0
FLUSH_GRACE_S = 60.0


@dataclass(frozen=True)
class Summary:
    """What a campaign command did. ``skipped``: runs found finished in the folder;
    ``ran``: runs finished now; ``completed``, ``fault``, ``failed``: the statuses of every
    row in the file; ``interrupted``: the signal that stopped it, if any; ``summary``:
    ``summary.md`` if it was written; ``note``: why it was not, if it was not."""

    out: Path
    results: Path
    planned: int
    skipped: int
    ran: int
    completed: int
    fault: int
    failed: int
    wall_s: float
    workers: int
    interrupted: Interrupted | None = None
    summary: Path | None = None
    note: str | None = None
    retried: int = 0

    @property
    def missing(self) -> int:
        return self.planned - self.skipped - self.ran

    def line(self, name: str) -> str:
        workers = f"{self.workers} worker{'' if self.workers == 1 else 's'}"
        rate = f", {self.ran / self.wall_s:.1f} runs/s on {workers}" if self.ran and self.wall_s > 0 \
            else ""
        again = (f" (of them {self.retried} that had failed, run again)" if self.retried else "")
        return (f"{name}: {self.planned} runs: {self.skipped} already done, {self.ran} run now"
                f"{again} in {self.wall_s:.1f} s{rate}; {self.completed} completed, {self.fault} "
                f"fault, {self.failed} failed")


def extra(module: str, name: str) -> Any:
    """Import ``module`` from an optional extra; missing, a ``UserError`` naming the extra."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] != module.split(".")[0]:
            raise
        raise UserError(f'this command needs the {name} extra: pip install "flatvpc[{name}]"') from None


def make_executor(workers: int | None, dask: str | None) -> Executor:
    """``PoolExecutor(workers)``; ``SerialExecutor`` for ``workers == 0``; with ``dask``
    (an address or ``local``) the Dask executor."""
    if dask is not None:
        try:
            module = importlib.import_module(DASK_MODULE)
            executor: Executor = module.DaskExecutor(dask, workers)
        except (OSError, ValueError) as exc:  # the address: one line naming --dask
            text = " ".join(str(exc).split())
            raise UserError(text if text.startswith("--") else f"--dask {dask}: {text}") from None
        except ModuleNotFoundError as exc:
            top = (exc.name or "").split(".")[0]
            if top in ("distributed", "dask"):
                raise UserError('--dask needs the cluster extra: pip install "flatvpc[cluster]"') from None
            if exc.name == DASK_MODULE:
                raise UserError("--dask: this flatvpc has no Dask executor") from None
            raise
        return executor
    if workers == 0:
        return SerialExecutor()
    return PoolExecutor(workers)


class _Bar:
    """A rich progress bar on stderr: runs done, runs per second, the time left."""

    def __init__(self, label: str, total: int, done: int, enabled: bool) -> None:
        self._bar: Any = None
        self._task: Any = None
        if not enabled or total == done:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            ProgressColumn,
            TextColumn,
            TimeRemainingColumn,
        )
        from rich.text import Text

        class Rate(ProgressColumn):
            def render(self, task: Any) -> Text:
                speed = task.finished_speed or task.speed
                return Text("? runs/s" if speed is None else f"{speed:.1f} runs/s")

        self._bar = Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), Rate(),
                             TimeRemainingColumn(), console=Console(stderr=True), transient=True)
        self._bar.start()
        self._task = self._bar.add_task(label, total=total, completed=done)

    def advance(self) -> None:
        if self._bar is not None:
            self._bar.advance(self._task)

    def stop(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


def _write_summary(table: Any, campaign: Campaign, folder: Path) -> tuple[Path | None, str | None]:
    try:
        module = importlib.import_module(SUMMARY_MODULE)
    except ModuleNotFoundError as exc:
        if exc.name != SUMMARY_MODULE:
            raise
        return None, "no summary: this flatvpc has no campaign summary module"
    try:
        path = module.write_summary(table, campaign, folder)
    except OSError as exc:  # a full disk: the results are whole, the summary is not written
        from flatvpc.report.campaign.results import write_error

        raise write_error(folder, exc) from None
    return Path(path), None


def _run_missing(todo: Iterator[RunSpec], total: int, done: int, store: Any, executor: Executor,
                 label: str, progress: bool, guard: SignalGuard | None) -> tuple[int, Interrupted | None]:
    """Run ``todo`` on ``executor``, adding each row to ``store`` (flushed when due, and at
    the end whatever happens); returns the runs finished and the interruption, if any."""
    defer = guard.defer if guard is not None else contextlib.nullcontext
    stopped: Interrupted | None = None
    ran = 0
    bar = _Bar(label, total, done, progress)
    rows = executor.map_unordered(execute, todo)
    try:
        for row in rows:
            store.add(row)
            ran += 1
            bar.advance()
            if store.due():
                with defer():
                    store.flush()
            if guard is not None and guard.first is not None:  # a signal during a flush
                stopped = guard.first
                break
    except BaseException as exc:
        stopped = interruption(exc)
        if stopped is None:
            raise
        if guard is not None:
            guard.record(exc)
    finally:
        with defer():
            try:
                store.flush()  # first: what finished is kept, whatever stopping the rest does
            finally:
                close = getattr(rows, "close", None)
                if close is not None:  # a generator left at a yield: stop its submissions
                    with contextlib.suppress(Exception):
                        close()
                bar.stop()
    return ran, stopped


def run_campaign(campaign: Campaign, out: str | Path, workers: int | None = None,
                 dask: str | None = None, samples_override: int | None = None,
                 progress: bool = True, guard: SignalGuard | None = None, *,
                 overwrite: bool = False, executor: Executor | None = None,
                 flush_every: int | None = None, flush_s: float | None = None,
                 retry_failed: bool = True) -> Summary:
    """Run the campaign's missing runs into ``out`` and return what was done.

    ``workers``: the pool's processes (default every core; 0: in this process); ``dask``: a
    scheduler's address or ``local``; ``samples_override``: ``--samples``; ``overwrite``:
    replace an earlier output whole; ``executor``: run on this one (left open);
    ``flush_every``, ``flush_s``: how often the partial results are written;
    ``retry_failed``: run the runs read back as ``failed`` again (the default). An
    interruption (a signal, KeyboardInterrupt) stops the submissions: the finished rows are
    flushed, and ``Summary.interrupted`` says which signal it was (nothing is raised). The
    folder is locked while this runs: another command on it is refused (``OutputError``).
    """
    extra("pyarrow", "campaign")
    if dask is not None:  # before the output folder is made: a missing extra leaves nothing
        extra("distributed", "cluster")
    from flatvpc.report.campaign import results as R

    if samples_override is not None:
        campaign = campaign.with_samples(samples_override)
    lock = FolderLock()
    try:
        return _run_locked(campaign, out, workers, dask, progress, guard, overwrite, executor,
                           flush_every, flush_s, retry_failed, lock, R)
    finally:
        lock.release()


def _run_locked(campaign: Campaign, out: str | Path, workers: int | None, dask: str | None,
                progress: bool, guard: SignalGuard | None, overwrite: bool,
                executor: Executor | None, flush_every: int | None, flush_s: float | None,
                retry_failed: bool, lock: FolderLock, R: Any) -> Summary:
    """``run_campaign``'s work, with ``lock`` taken on the folder as it is opened."""
    t0 = time.monotonic()
    folder = R.open_folder(out, campaign, overwrite, guard, lock=lock)
    store = R.ResultsStore(folder, campaign,
                           flush_every=R.FLUSH_EVERY if flush_every is None else flush_every,
                           flush_s=R.FLUSH_S if flush_s is None else flush_s,
                           retry_failed=retry_failed)
    finished = frozenset(store.finished)
    missing = campaign.runs - len(finished)
    todo = (r for r in iter_plan(campaign) if r.run_id not in finished)
    stopped: Interrupted | None = None
    ran, used = 0, 0
    if missing:
        own = executor is None
        run_on = make_executor(workers, dask) if executor is None else executor
        try:
            t0 = time.monotonic()
            ran, stopped = _run_missing(todo, campaign.runs, len(finished), store, run_on,
                                        campaign.name, progress, guard)
            with contextlib.suppress(Exception):
                used = int(getattr(run_on, "workers", 1))
        finally:
            if own:
                with contextlib.suppress(Exception):
                    run_on.close()
    wall_s = time.monotonic() - t0
    table = store.table()
    R.write_provenance(folder, campaign, table)
    statuses = table.column("status").to_pylist()
    summary_path, note = None, None
    if stopped is None:
        summary_path = folder / "summary.md"
        if ran or not summary_path.exists():
            try:
                summary_path, note = _write_summary(table, campaign, folder)
            except BaseException as exc:  # the results are whole: only the summary is missing
                stopped = interruption(exc)
                if stopped is None:
                    raise
                summary_path = None
    return Summary(folder, store.path, campaign.runs, store.read_back, ran,
                   statuses.count("completed"), statuses.count("fault"), statuses.count("failed"),
                   wall_s, used, stopped, summary_path, note, store.retried)


class ExitDeadline:
    """A watchdog: once ``guard`` has received a terminating signal, the process ends within
    ``grace_s``, whatever the main thread is stuck in (a worker pool that does not shut down,
    a cluster that does not answer, an exit handler that joins a dead thread).

    When the time is up, it waits for a flush under way (``results.WRITING``, for at most
    ``FLUSH_GRACE_S``), kills the child processes left (workers, forkserver, Dask's
    nannies), prints ``message`` and ends the process with the signal's exit code
    (``os._exit``: no exit handler can hold it). A daemon thread: a command that ends in
    time ends as usual, and the watchdog with it.
    """

    def __init__(self, guard: SignalGuard, grace_s: float, message: str) -> None:
        self._guard, self._grace_s, self._message = guard, grace_s, message
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="flatvpc-exit-deadline",
                                        daemon=True)

    def __enter__(self) -> ExitDeadline:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._guard.first is None:  # after a signal, it watches the process's exit too
            self._done.set()

    def _watch(self) -> None:
        while self._guard.first is None:
            if self._done.wait(0.1):
                return
        first = self._guard.first
        if self._done.wait(self._grace_s):
            return
        from flatvpc.report.campaign.results import WRITING

        WRITING.acquire(timeout=FLUSH_GRACE_S)  # never tear a flush: held until os._exit
        for child in multiprocessing.active_children():
            with contextlib.suppress(Exception):
                child.kill()
        with contextlib.suppress(Exception):
            sys.stderr.write(f"flatvpc: interrupted by {first.name}: {self._message}\n")
            sys.stderr.flush()
        os._exit(first.exit_code)


def _count(name: str, value: int | None, low: int, high: int) -> int | None:
    if value is not None and not low <= value <= high:
        raise UserError(f"{name} must be {low} to {high}, got {value}")
    return value


def _compile_first(dask: str | None, out: Path, campaign: Campaign) -> None:
    """Compile the control step now when the cache is cold (one line before, its elapsed
    time after), so that the workers load it: else every run of a first campaign ran the
    pure-Python step while a background compilation went on (1.2 runs/s against 5.5), and
    each worker said so. The extra and ``--out`` are checked first: minutes of compiling
    never precede a refusal. A remote cluster's workers have caches of their own; when the
    step cannot be compiled, each run falls back with its line."""
    if dask is not None:
        extra("distributed", "cluster")
        if dask != "local":
            return
    from flatvpc.control.compiled import compile_foreground
    from flatvpc.report.atomic import check_out

    check_out(out, True, "--out", campaign.inputs)
    with contextlib.suppress(RuntimeError):
        compile_foreground()


def _as_given(path: Path, s: Summary, out: Path) -> Path:
    """A file of the campaign's folder spelled from ``out`` as the user gave it (relative
    stays relative, as the other commands print): the folder itself is resolved, to be
    locked."""
    try:
        return out / path.relative_to(s.out)
    except ValueError:
        return path


def campaign_command(args: argparse.Namespace, guard: SignalGuard) -> int:
    """The CLI's ``campaign`` command."""
    extra("pyarrow", "campaign")
    workers = _count("--workers", args.workers, 0, MAX_WORKERS)
    samples = _count("--samples", args.samples, 1, 1_000_000)
    campaign = load_campaign(args.campaign, samples=samples)
    out = Path(args.out) if args.out is not None else DEFAULT_ROOT / campaign.name
    late = (f"the workers did not stop within {EXIT_GRACE_S:g} s and were killed; the runs "
            f"flushed are kept in {out}; the same command resumes")
    _compile_first(args.dask, out, campaign)
    with ExitDeadline(guard, EXIT_GRACE_S, late):
        s = run_campaign(campaign, out, workers, args.dask, None, not args.quiet, guard,
                         overwrite=args.overwrite)
    if s.interrupted is not None:
        done = s.skipped + s.ran
        kept = f"kept in {_as_given(s.results, s, out)}" if done else "none kept"
        print(f"flatvpc: interrupted by {s.interrupted.name}: {done} of {s.planned} runs done, "
              f"{kept}; the same command resumes", file=sys.stderr)
        return s.interrupted.exit_code
    print(s.line(campaign.name))
    if s.failed:
        print(f"flatvpc: warning: {s.failed} runs failed (their error is in the 'error' column; "
              "the same command runs them again)", file=sys.stderr)
    wrote = f"wrote {_as_given(s.results, s, out)}"
    if s.summary is not None:
        wrote += f", {_as_given(s.summary, s, out)} and {out / 'figures'}"
    print(wrote)
    if s.note:
        print(f"flatvpc: note: {s.note}", file=sys.stderr)
    return 0
