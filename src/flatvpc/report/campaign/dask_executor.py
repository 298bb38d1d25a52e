"""Campaign runs on a Dask distributed cluster (the ``cluster`` extra).

``DaskExecutor("local", n)`` starts a ``distributed.LocalCluster`` of ``n`` single-threaded
worker processes on this machine; any other address (``tcp://host:8786``, or the
``scheduler_address`` of a dask-jobqueue ``SLURMCluster``) connects a ``Client`` to a
running scheduler. Each run travels as data, its ``RunSpec`` (the drawn scenario, the
controller's name and the seed), and the run function (``execute``, a top-level function
pickled by reference) builds the scenario and the controller on the worker. A worker
therefore needs flatvpc installed, at the same version as the client.

The results come back in the order the runs finish (``as_completed``). A run whose task
fails on the cluster itself (a worker killed by the system, lost too often, a flatvpc
missing there) is yielded as a ``failed`` row with the error, like a run that failed in
``execute``: it never stops the campaign.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator
from types import ModuleType, TracebackType
from typing import Any

from flatvpc.report.campaign.executors import RunFn
from flatvpc.report.campaign.runs import RunSpec, failed_row

#: How the ``cluster`` extra is installed; named by the ImportError of a missing ``distributed``.
INSTALL_HINT = 'pip install "flatvpc[cluster]"'
#: Runs submitted ahead per worker, and at least this many in all (see ``map_unordered``).
IN_FLIGHT_PER_WORKER = 4
MIN_IN_FLIGHT = 64


def _distributed() -> ModuleType:
    """The ``distributed`` module, imported only when a Dask executor is made."""
    try:
        import distributed
    except ImportError as exc:  # a ModuleNotFoundError still, naming the module missing
        raise ModuleNotFoundError(f"--dask needs Dask distributed, of the cluster extra: "
                                  f"{INSTALL_HINT} ({exc})", name=exc.name or "distributed") from exc
    return distributed


class DaskExecutor:
    """The campaign executor protocol (``map_unordered``, ``close``) on Dask distributed.

    ``address``: ``"local"`` starts a ``LocalCluster`` of ``workers`` (default 2) processes
    with one thread each, closed by ``close()`` or on leaving the ``with`` block; any other
    value is the address of a running scheduler, whose workers are the cluster's own
    (``workers`` is then ignored). ``dashboard``: the local cluster serves Dask's dashboard
    (it needs ``bokeh``); off by default.
    """

    def __init__(self, address: str, workers: int | None = None, dashboard: bool = False) -> None:
        if not isinstance(address, str) or not address.strip():
            raise ValueError("--dask: give a scheduler address (tcp://host:8786) or 'local'")
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                    or workers < 1):
            raise ValueError(f"--workers: a positive whole number, not {workers!r}")
        distributed = _distributed()
        self.address = address
        self._cluster: Any = None
        if address == "local":
            self._cluster = distributed.LocalCluster(
                n_workers=workers or 2, threads_per_worker=1, processes=True,
                dashboard_address=":0" if dashboard else None)
            try:
                self._client: Any = distributed.Client(self._cluster)
            except BaseException:
                self._cluster.close()
                raise
        else:
            self._client = distributed.Client(address)
        self._as_completed: Any = distributed.as_completed

    @property
    def workers(self) -> int:
        """The number of workers the scheduler knows now."""
        info = self._client.scheduler_info()
        return len(info.get("workers", {}))

    @property
    def dashboard_link(self) -> str | None:
        """The dashboard's address, where one is served."""
        link = getattr(self._client, "dashboard_link", None)
        return link if isinstance(link, str) else None

    def map_unordered(self, fn: RunFn, runs: Iterable[RunSpec]) -> Iterator[dict[str, Any]]:
        """``fn(run)`` for every run, on the cluster; the rows as the runs finish.

        The runs are submitted in batches, at most ``IN_FLIGHT_PER_WORKER`` per worker (and
        at least ``MIN_IN_FLIGHT``) at a time: the scheduler is never sent a whole campaign
        of 10^6 runs, and an interruption has little to cancel. ``pure=False``: every run
        is a task of its own, never merged with another by Dask's hashing of the
        arguments, nor taken from a result another client left on a shared scheduler.
        Abandoning the iterator (an interruption) cancels the runs not yet done.
        """
        todo = iter(runs)
        window = max(MIN_IN_FLIGHT, IN_FLIGHT_PER_WORKER * self.workers)
        pending: dict[str, tuple[Any, RunSpec]] = {}
        completed = self._as_completed(loop=self._client.loop)

        def submit(count: int) -> None:
            batch = list(itertools.islice(todo, count))
            if batch:
                futures = self._client.map(fn, batch, pure=False)
                pending.update({f.key: (f, run) for f, run in zip(futures, batch, strict=True)})
                completed.update(futures)

        submit(window)
        try:
            while pending:
                future = next(completed)
                _, run = pending.pop(future.key)
                if future.status == "finished":
                    row: dict[str, Any] = future.result()
                else:
                    exc = future.exception()
                    row = failed_row(run, f"{type(exc).__name__}: {exc}")
                future.release()  # its result is freed on the cluster
                del future
                if len(pending) <= window // 2:
                    submit(window - len(pending))
                yield row
        finally:
            if pending:
                self._client.cancel([f for f, _ in pending.values()])
                pending.clear()

    def close(self) -> None:
        """Close the client, and the local cluster if this executor started it."""
        try:
            self._client.close()
        finally:
            if self._cluster is not None:
                self._cluster.close()
                self._cluster = None

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
