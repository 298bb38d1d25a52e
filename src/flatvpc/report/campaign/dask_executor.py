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

Connecting is bounded: a scheduler's address needs a port (``tcp://host:8786``); the TCP
connection must open within ``CONNECT_TIMEOUT_S`` and the server must answer Dask's
handshake within ``HANDSHAKE_TIMEOUT_S`` (Dask's own handshake has no deadline: an HTTP
server, an SSH server or one that accepts and never answers would hold the command
forever, or have the banner it sends read as a message size). Every failure to connect is
a ``DaskAddressError``, one line naming ``--dask``.
"""

from __future__ import annotations

import asyncio
import itertools
import socket
from collections.abc import Iterable, Iterator
from types import ModuleType, TracebackType
from typing import Any

from flatvpc.report.campaign.executors import RunFn, group_signals_blocked
from flatvpc.report.campaign.runs import RunSpec, failed_row

#: How the ``cluster`` extra is installed; named by the ImportError of a missing ``distributed``.
INSTALL_HINT = 'pip install "flatvpc[cluster]"'
#: Runs submitted ahead per worker, and at least this many in all (see ``map_unordered``).
IN_FLIGHT_PER_WORKER = 4
MIN_IN_FLIGHT = 64
#: Seconds for the scheduler's TCP connection to open, then for it to answer the handshake.
CONNECT_TIMEOUT_S = 10.0
HANDSHAKE_TIMEOUT_S = 10.0
#: The schemes whose addresses are HOST:PORT.
HOST_PORT_SCHEMES = ("tcp", "tls", "ws", "wss")


class DaskAddressError(OSError):
    """A ``--dask`` address with no Dask scheduler behind it; one line naming ``--dask``."""


def check_address(address: str) -> tuple[str, str, int | None]:
    """``(scheme, host, port)`` of a scheduler address (``tcp://`` when none is given;
    ``port`` None for a scheme without one); a missing or bad port is a ``ValueError``
    naming ``--dask``."""
    scheme, sep, loc = address.strip().partition("://")
    if not sep:
        scheme, loc = "tcp", address.strip()
    if scheme not in HOST_PORT_SCHEMES:
        return scheme, loc, None
    host, colon, port = loc.rpartition(":")
    if not colon or not host or "/" in port:
        raise ValueError(f"--dask {address}: no port: give the scheduler's address with its port, "
                         f"e.g. {scheme}://{loc.split('/')[0] or 'HOST'}:8786, or 'local'")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"--dask {address}: the port must be a number from 1 to 65535, got "
                         f"'{port}'")
    return scheme, host.strip("[]"), int(port)


def _tcp_open(address: str, host: str, port: int, timeout_s: float) -> None:
    """Open and close a TCP connection: a closed port or an unknown host is said at once
    (Dask retries a refused connection until its timeout)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except TimeoutError:
        raise DaskAddressError(f"--dask {address}: no answer from {host}:{port} within "
                               f"{timeout_s:g} s (a firewall, or no such machine?)") from None
    except ConnectionRefusedError:
        raise DaskAddressError(f"--dask {address}: nothing listens at {host}:{port} (is the Dask "
                               "scheduler running, on that port?)") from None
    except socket.gaierror as exc:
        raise DaskAddressError(f"--dask {address}: unknown host '{host}' ({exc.strerror or exc})"
                               ) from None
    except OSError as exc:
        raise DaskAddressError(f"--dask {address}: cannot connect to {host}:{port} "
                               f"({exc.strerror or exc})") from None


def _handshake(distributed: ModuleType, address: str, connect_s: float, handshake_s: float) -> None:
    """Dask's handshake with the server, within ``connect_s + handshake_s`` seconds."""

    async def probe() -> None:
        comm = await distributed.comm.connect(address, timeout=connect_s)
        await comm.close()

    not_dask = (f"--dask {address}: the server there does not answer as a Dask scheduler "
                "(is it the scheduler's address? its dashboard, on HTTP, is another port)")
    total_s = connect_s + handshake_s
    try:
        asyncio.run(asyncio.wait_for(probe(), total_s))
    except TimeoutError:  # asyncio's since Python 3.11
        raise DaskAddressError(f"{not_dask}: no answer to the handshake within {total_s:g} s"
                               ) from None
    except (OSError, ValueError, MemoryError, EOFError, TypeError, KeyError) as exc:
        # a banner (SSH's, an HTTP reply) read as a message size asks for exabytes: the
        # MemoryError says nothing of the address
        what = ("what it sent is not a Dask message" if isinstance(exc, MemoryError)
                else " ".join(str(exc).split())[:120] or type(exc).__name__)
        raise DaskAddressError(f"{not_dask}: {what}") from None


def connect_client(distributed: ModuleType, address: str,
                   connect_s: float | None = None, handshake_s: float | None = None) -> Any:
    """A ``Client`` of the scheduler at ``address``, every step bounded (see the module's
    notes); a failure is a ``DaskAddressError`` or a ``ValueError`` naming ``--dask``."""
    connect_s = CONNECT_TIMEOUT_S if connect_s is None else connect_s
    handshake_s = HANDSHAKE_TIMEOUT_S if handshake_s is None else handshake_s
    scheme, host, port = check_address(address)
    full = address.strip() if "://" in address else f"tcp://{address.strip()}"
    if port is not None and scheme in ("tcp", "tls"):
        _tcp_open(address, host, port, connect_s)
    _handshake(distributed, full, connect_s, handshake_s)
    try:  # the Client's own steps after the handshake are bounded by its timeout
        return distributed.Client(full, timeout=connect_s + handshake_s)
    except (OSError, ValueError, TimeoutError, MemoryError) as exc:
        what = " ".join(str(exc).split())[:160] or type(exc).__name__
        raise DaskAddressError(f"--dask {address}: cannot connect a client ({what})") from None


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
            with group_signals_blocked():  # the nannies and the loop's thread inherit it
                self._cluster = distributed.LocalCluster(
                    n_workers=workers or 2, threads_per_worker=1, processes=True,
                    dashboard_address=":0" if dashboard else None)
            try:
                self._client: Any = distributed.Client(self._cluster)
            except BaseException:
                self._cluster.close()
                raise
        else:
            self._client = connect_client(distributed, address)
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
