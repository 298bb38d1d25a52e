"""``flatvpc campaign``: run a campaign's missing runs, write its results and summary.

``run_campaign`` plans the runs, opens (or resumes) the folder, runs what is missing on an
executor (a local process pool, or Dask with ``dask``), flushes the rows as they come, and
writes the summary at the end. A terminating signal stops the submissions; what finished
is flushed, and the same command resumes from there.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flatvpc.cli_common import UserError
from flatvpc.realtime.signals import Interrupted, SignalGuard, interruption
from flatvpc.report.campaign.executors import Executor, PoolExecutor, SerialExecutor
from flatvpc.report.campaign.runs import RunSpec, execute, plan
from flatvpc.report.campaign.spec import Campaign, load_campaign

#: The default folder of a campaign's outputs (``--out``): ``flatvpc-campaigns/NAME``.
DEFAULT_ROOT = Path("flatvpc-campaigns")
#: The most workers ``--workers`` takes.
MAX_WORKERS = 4096
#: The module that writes ``summary.md`` and ``figures/`` (optional).
SUMMARY_MODULE = "flatvpc.report.campaign.summary"
DASK_MODULE = "flatvpc.report.campaign.dask_executor"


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

    @property
    def missing(self) -> int:
        return self.planned - self.skipped - self.ran

    def line(self, name: str) -> str:
        workers = f"{self.workers} worker{'' if self.workers == 1 else 's'}"
        rate = f", {self.ran / self.wall_s:.1f} runs/s on {workers}" if self.ran and self.wall_s > 0 \
            else ""
        return (f"{name}: {self.planned} runs: {self.skipped} already done, {self.ran} run now in "
                f"{self.wall_s:.1f} s{rate}; {self.completed} completed, {self.fault} fault, "
                f"{self.failed} failed")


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
    path = module.write_summary(table, campaign, folder)
    return Path(path), None


def _run_missing(todo: list[RunSpec], total: int, store: Any, executor: Executor,
                 label: str, progress: bool, guard: SignalGuard | None) -> tuple[int, Interrupted | None]:
    """Run ``todo`` on ``executor``, adding each row to ``store`` (flushed when due, and at
    the end whatever happens); returns the runs finished and the interruption, if any."""
    defer = guard.defer if guard is not None else contextlib.nullcontext
    stopped: Interrupted | None = None
    ran = 0
    bar = _Bar(label, total, total - len(todo), progress)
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
            close = getattr(rows, "close", None)
            if close is not None:  # a generator left at a yield: stop its submissions
                with contextlib.suppress(Exception):
                    close()
            bar.stop()
            store.flush()
    return ran, stopped


def run_campaign(campaign: Campaign, out: str | Path, workers: int | None = None,
                 dask: str | None = None, samples_override: int | None = None,
                 progress: bool = True, guard: SignalGuard | None = None, *,
                 overwrite: bool = False, executor: Executor | None = None,
                 flush_every: int | None = None, flush_s: float | None = None) -> Summary:
    """Run the campaign's missing runs into ``out`` and return what was done.

    ``workers``: the pool's processes (default every core; 0: in this process); ``dask``: a
    scheduler's address or ``local``; ``samples_override``: ``--samples``; ``overwrite``:
    replace an earlier output whole; ``executor``: run on this one (left open);
    ``flush_every``, ``flush_s``: how often the partial results are written. An
    interruption (a signal, KeyboardInterrupt) stops the submissions: the finished rows are
    flushed, and ``Summary.interrupted`` says which signal it was (nothing is raised).
    """
    extra("pyarrow", "campaign")
    if dask is not None:  # before the output folder is made: a missing extra leaves nothing
        extra("distributed", "cluster")
    from flatvpc.report.campaign import results as R

    t0 = time.monotonic()
    if samples_override is not None:
        campaign = campaign.with_samples(samples_override)
    runs = plan(campaign)
    folder = R.open_folder(out, campaign, overwrite, guard)
    store = R.ResultsStore(folder, campaign, runs,
                           flush_every=R.FLUSH_EVERY if flush_every is None else flush_every,
                           flush_s=R.FLUSH_S if flush_s is None else flush_s)
    todo = [r for r in runs if r.run_id not in store.finished]
    stopped: Interrupted | None = None
    ran, used = 0, 0
    if todo:
        own = executor is None
        run_on = make_executor(workers, dask) if executor is None else executor
        try:
            t0 = time.monotonic()
            ran, stopped = _run_missing(todo, len(runs), store, run_on, campaign.name, progress,
                                        guard)
            with contextlib.suppress(Exception):
                used = int(getattr(run_on, "workers", 1))
        finally:
            if own:
                with contextlib.suppress(Exception):
                    run_on.close()
    wall_s = time.monotonic() - t0
    table = store.table()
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
    return Summary(folder, store.path, len(runs), store.read_back, ran,
                   statuses.count("completed"), statuses.count("fault"), statuses.count("failed"),
                   wall_s, used, stopped, summary_path, note)


def _count(name: str, value: int | None, low: int, high: int) -> int | None:
    if value is not None and not low <= value <= high:
        raise UserError(f"{name} must be {low} to {high}, got {value}")
    return value


def campaign_command(args: argparse.Namespace, guard: SignalGuard) -> int:
    """The CLI's ``campaign`` command."""
    extra("pyarrow", "campaign")
    workers = _count("--workers", args.workers, 0, MAX_WORKERS)
    samples = _count("--samples", args.samples, 1, 1_000_000)
    campaign = load_campaign(args.campaign, samples=samples)
    out = Path(args.out) if args.out is not None else DEFAULT_ROOT / campaign.name
    s = run_campaign(campaign, out, workers, args.dask, None, not args.quiet, guard,
                     overwrite=args.overwrite)
    if s.interrupted is not None:
        done = s.skipped + s.ran
        kept = f"kept in {s.results}" if done else "none kept"
        print(f"flatvpc: interrupted by {s.interrupted.name}: {done} of {s.planned} runs done, "
              f"{kept}; the same command resumes", file=sys.stderr)
        return s.interrupted.exit_code
    print(s.line(campaign.name))
    if s.failed:
        print(f"flatvpc: warning: {s.failed} runs failed (their error is in the 'error' column)",
              file=sys.stderr)
    wrote = f"wrote {s.results}"
    if s.summary is not None:
        wrote += f", {s.summary} and {s.out / 'figures'}"
    print(wrote)
    if s.note:
        print(f"flatvpc: note: {s.note}", file=sys.stderr)
    return 0
