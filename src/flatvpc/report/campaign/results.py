"""A campaign's folder and ``results.parquet``: one row per finished run.

The columns come in a fixed order: the identity columns (``run_id``, ``index``, ``draw``,
``controller``, ``seed``), the case names (one column per case group, ``row``), the
varied values (``Campaign.value_columns``: the vary keys,
then the grid keys, list-valued ones split into ``key_0``, ``key_1``...), every metric
of ``metrics.json`` flattened with ``_`` (``METRIC_COLUMNS``, always present, null where a
run has none; a metric unknown here follows, by name), then ``step`` (the control step
that ran: ``compiled`` or ``pure Python``), ``status``, ``error`` and ``wall_s``. Every
name is snake_case (``spec.column_name``): ``df.query("violations_forbidden > 0")`` needs
no backticks. A folder written before (format 1, dotted names) is refused in one line.
The rows are sorted by ``index`` (then ``controller``), so the file does not depend on the
order in which the runs finished. The schema's metadata holds the campaign's
``spec_hash``: a folder resumes only the campaign that wrote it.

Written atomically (a temporary file renamed over it), every ``flush_every`` runs or
``flush_s`` seconds: an interrupted campaign resumes from what was flushed. The folder
follows ``report.atomic``'s rules: it is created whole with its marker, never mixed with
another campaign's results, replaced only with ``--overwrite``; and it is locked while a
command writes it (``lock``). A full disk is one line naming the folder; the file is then
as the last flush left it.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa  # type: ignore[import-untyped]
import pyarrow.compute as pc  # type: ignore[import-untyped]
import pyarrow.parquet as pq  # type: ignore[import-untyped]

from flatvpc.realtime.signals import SignalGuard
from flatvpc.report.atomic import (
    MARKER,
    DiskFullError,
    OutputError,
    atomic_dir,
    atomic_file,
    check_out,
    dumps,
    write_file_atomic,
)
from flatvpc.report.campaign.lock import FolderLock, parent_lock
from flatvpc.report.campaign.spec import Campaign, CampaignError

RESULTS_FILE = "results.parquet"
#: The campaign as plain data (``Campaign.describe()``), beside the results.
CAMPAIGN_FILE = "campaign.json"
#: Where the results came from (``write_provenance``), beside them.
PROVENANCE_FILE = "provenance.json"
IDENTITY_COLUMNS = ("run_id", "index", "draw", "controller", "seed")
STATUS_COLUMNS = ("step", "status", "error", "wall_s")
#: The metrics of ``metrics.json`` as columns, in its order, with their types.
METRIC_COLUMNS: tuple[tuple[str, str], ...] = (
    ("steps", "int"), ("Te_s", "float"), ("Np", "int"), ("Nc", "int"), ("rms_px", "float"),
    ("max_px", "float"), ("criterion_px", "float"), ("transient_s", "float"),
    ("rms_px_after_transient", "float"), ("max_px_after_transient", "float"),
    ("model_rms_px_after_transient", "float"), ("model_max_px_after_transient", "float"),
    ("violations_actuator", "int"), ("violations_rate", "int"),
    ("violations_image_bounds", "int"), ("violations_forbidden", "int"),
    ("dw_rms_radps", "float"), ("mean_v_mps", "float"),
    ("forbidden_tolerance_px", "float"), ("infeasible_steps", "int"),
    ("not_converged_steps", "int"), ("invalid_measurements", "int"), ("solve_ms_mean", "float"),
    ("solve_ms_median", "float"), ("solve_ms_p95", "float"), ("solve_ms_max", "float"),
    ("mean_iterations", "float"), ("obstacle_margin_px", "float"),
    ("max_px_away_from_obstacles", "float"), ("rms_px_away_from_obstacles", "float"),
    ("min_clearance_px", "float"),
)
#: Metric columns added since results were first written: a folder without them resumes,
#: its earlier rows null there.
ADDED_METRICS = ("dw_rms_radps", "mean_v_mps")
#: Columns measured on the wall clock: never the same twice (left out of comparisons).
TIMING_PREFIXES = ("wall_s", "solve_ms_")
#: Columns of the machine a run ran on, not of the campaign (left out of comparisons): the
#: step is pure Python on a machine where the compiled one is not ready yet.
MACHINE_COLUMNS = ("step",)
#: The schema metadata keys.
META_HASH = b"flatvpc.spec_hash"
META_CAMPAIGN = b"flatvpc.campaign"
META_FORMAT = b"flatvpc.results_format"
RESULTS_FORMAT = b"2"  # 2: snake_case columns and ``step``; 1: dotted names
#: Defaults of the partial writes.
FLUSH_EVERY = 200
FLUSH_S = 5.0
#: Held while ``results.parquet`` is written: the command's exit watchdog waits for it.
WRITING = threading.Lock()

_TYPES = {"int": pa.int64(), "float": pa.float64(), "bool": pa.bool_(), "str": pa.string()}


def is_timing(column: str) -> bool:
    return column.startswith(TIMING_PREFIXES)


def _value_type(campaign: Campaign, index: int) -> Any:
    """The arrow type of the entry's columns: float for a drawn number, else the values'."""
    entry = campaign.entries[index]
    if entry.law in ("uniform", "normal"):
        return pa.float64()
    n_vary = len(campaign.spec.vary)
    values = (campaign.spec.vary[index].choice if index < n_vary
              else campaign.spec.grid[index - n_vary].values) or []
    flat = [x for v in values if v != "unset" for x in (v if isinstance(v, list) else [v])]
    if flat and all(isinstance(x, bool) for x in flat):
        return pa.bool_()
    if flat and all(isinstance(x, int) and not isinstance(x, bool) for x in flat):
        return pa.int64()
    if flat and all(isinstance(x, str) for x in flat):
        return pa.string()
    return pa.float64()


def schema(campaign: Campaign) -> Any:
    """The fixed columns of the campaign's results (an arrow schema, metadata set)."""
    fields = [pa.field("run_id", pa.string()), pa.field("index", pa.int64()),
              pa.field("draw", pa.int64()), pa.field("controller", pa.string()),
              pa.field("seed", pa.int64())]
    fields += [pa.field(group, pa.string()) for group in campaign.case_columns]
    for i, entry in enumerate(campaign.entries):
        t = _value_type(campaign, i)
        fields += [pa.field(c, t) for c in entry.columns]
    fields += [pa.field(name, _TYPES[kind]) for name, kind in METRIC_COLUMNS]
    fields += [pa.field("step", pa.string()), pa.field("status", pa.string()),
               pa.field("error", pa.string()), pa.field("wall_s", pa.float64())]
    names = [f.name for f in fields]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice and twice[0] in campaign.case_columns:  # a case group named as a metric
        raise CampaignError(f"{campaign.name}: case group '{twice[0]}' is the name of a metric's "
                            "results column: name the group otherwise")
    if twice:  # two keys of one snake_case name (a.b_c and a_b.c): one line, never a mix
        raise CampaignError(f"{campaign.name}: results column {twice[0]} would hold two "
                            "keys (dots become _): vary one of them only")
    return pa.schema(fields, metadata=_metadata(campaign))


def _metadata(campaign: Campaign) -> dict[bytes, bytes]:
    return {META_HASH: campaign.spec_hash.encode(), META_CAMPAIGN: campaign.name.encode(),
            META_FORMAT: RESULTS_FORMAT}


def _infer(values: list[Any]) -> Any:
    try:
        return pa.array(values).type
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return pa.string()


def _extras(rows: list[dict[str, Any]], known: set[str]) -> list[Any]:
    """Fields for the keys of ``rows`` the schema has not (a metric added since), by name."""
    names = sorted({k for r in rows for k in r} - known)
    fields = []
    for name in names:
        t = _infer([r.get(name) for r in rows])
        fields.append(pa.field(name, t))
    return fields


def _canonical(table: Any, campaign: Campaign) -> Any:
    """Columns in the fixed order (unknown metrics by name before the status columns), rows
    by index, one chunk, the campaign's metadata."""
    base = [f.name for f in schema(campaign)]
    head = [c for c in base if c not in STATUS_COLUMNS]
    extra = sorted(set(table.column_names) - set(base))
    order = [*head, *extra, *STATUS_COLUMNS]
    table = table.select(order).sort_by([("index", "ascending"), ("controller", "ascending")])
    return table.combine_chunks().replace_schema_metadata(_metadata(campaign))


def _stringify(rows: list[dict[str, Any]], fields: list[Any]) -> list[dict[str, Any]]:
    """Rows whose extra string-typed columns hold text (a value arrow could not type)."""
    strings = [f.name for f in fields if f.type == pa.string()]
    if not strings:
        return rows
    return [{**r, **{k: None if r.get(k) is None else str(r[k]) for k in strings if k in r}}
            for r in rows]


def to_table(rows: Iterable[dict[str, Any]], campaign: Campaign) -> Any:
    """The results table of ``rows`` (``execute``'s), in the canonical form."""
    rows = list(rows)
    base = schema(campaign)
    extras = _extras(rows, set(base.names))
    full = pa.schema([*base, *extras], metadata=base.metadata)
    table = pa.Table.from_pylist(_stringify(rows, extras), schema=full)
    return _canonical(table, campaign)


def comparable(table: Any) -> list[dict[str, Any]]:
    """The rows without the wall-clock columns and the machine's (``step``), NaN as the
    text ``"nan"``: what two runs of one campaign must have equal, on any executor."""
    keep = [c for c in table.column_names if not is_timing(c) and c not in MACHINE_COLUMNS]
    return [{k: ("nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()}
            for r in table.select(keep).to_pylist()]


def read_results(folder: str | Path) -> Any:
    """``folder/results.parquet`` as an arrow table."""
    return pq.read_table(Path(folder) / RESULTS_FILE)


def _folder_hash(folder: Path) -> str | None:
    """The spec hash of the campaign that wrote ``folder`` (None: none did)."""
    path = folder / CAMPAIGN_FILE
    if path.is_file():
        import json

        with contextlib.suppress(ValueError, OSError):
            value = json.loads(path.read_text()).get("spec_hash")
            return str(value) if value is not None else None
    results = folder / RESULTS_FILE
    if results.is_file():
        with contextlib.suppress(Exception):
            meta = pq.read_schema(results).metadata or {}
            return meta.get(META_HASH, b"").decode() or None
    return None


def _ours_and_empty(folder: Path) -> bool:
    """Only the marker (and leftover partial files) in a flatvpc folder."""
    return all(p.name == MARKER or p.name.startswith(f".{RESULTS_FILE}.partial-")
               for p in folder.iterdir())


def open_folder(out: str | Path, campaign: Campaign, overwrite: bool = False,
                guard: SignalGuard | None = None, option: str = "--out",
                lock: FolderLock | None = None) -> Path:
    """The campaign's folder, ready to write: the same campaign's folder is resumed as it
    is; a new one is created whole (marker and ``campaign.json``), and an earlier flatvpc
    output replaced whole only with ``overwrite``. Anything else is an ``OutputError``.

    ``lock``: taken on the folder (see ``lock``), and kept by the caller while it writes:
    a folder another campaign command holds is refused, never resumed nor replaced."""
    p = check_out(out, True, option, campaign.inputs)  # refuses a folder flatvpc did not write
    with parent_lock(p, option):
        try:
            nonempty = p.is_dir() and any(p.iterdir())
        except OSError as exc:
            raise OutputError(f"{option}: {p}: {exc.strerror or exc}") from None
        if nonempty and not overwrite:
            found = _folder_hash(p)
            if found == campaign.spec_hash or (found is None and _ours_and_empty(p)):
                if lock is not None:
                    lock.acquire(p, option)
                _write_or_name(p, option, lambda: write_file_atomic(p / CAMPAIGN_FILE,
                                                                    dumps(campaign.describe())))
                return p.resolve()
            raise OutputError(f"{option}: {p} holds {_what(p, found, campaign)}: give --overwrite "
                              "to replace it whole, or choose another folder")
        old = FolderLock()
        if nonempty and lock is not None and (p / MARKER).is_file():
            old.acquire(p, option)  # never replace a folder another command is writing
        try:
            with atomic_dir(p, overwrite, guard, campaign.inputs, option) as tmp:
                (tmp / CAMPAIGN_FILE).write_text(dumps(campaign.describe()))
                if lock is not None:
                    lock.adopt(tmp / MARKER, p, option)
        except BaseException:
            if lock is not None:
                lock.release()
            raise
        finally:
            old.release()
    return p.resolve()


def _what(folder: Path, found: str | None, campaign: Campaign) -> str:
    """What a folder of other results holds, naming the input file that changed when that
    is why (``campaign.json`` records the digest of every file the campaign read)."""
    if not found:
        return "another flatvpc output"
    changed = changed_inputs(folder, campaign)
    if changed:
        return (f"the results of this campaign before {changed[0]} changed (their runs would "
                "be mixed with the new ones)")
    return "the results of another campaign (or of this one, changed)"


def changed_inputs(folder: Path, campaign: Campaign) -> list[str]:
    """The files whose digest in ``folder/campaign.json`` differs from the campaign's now."""
    import json

    try:
        recorded = json.loads((folder / CAMPAIGN_FILE).read_text()).get("input_digests")
    except (OSError, ValueError, AttributeError):
        return []
    if not isinstance(recorded, dict):
        return []
    now = campaign.input_digests
    return [name for name in now if name in recorded and recorded[name] != now[name]]


def campaign_provenance(campaign: Campaign, table: Any) -> dict[str, Any]:
    """``provenance.json``: the ``provenance`` object of ``metrics.json`` for the machine
    of the command (on a Dask cluster the workers' may differ), the campaign's ``seed``
    (each run's is in its row), and the step of the rows: ``steps`` counts them by kind,
    ``step`` is their one kind, ``"mixed"``, or None before any run."""
    from flatvpc.report.provenance import provenance

    steps = [s for s in table.column("step").to_pylist() if s]
    counts = {kind: steps.count(kind) for kind in sorted(set(steps))}
    step = next(iter(counts)) if len(counts) == 1 else ("mixed" if counts else None)
    return {**provenance(campaign.seed, step), "steps": counts}


def write_provenance(folder: Path, campaign: Campaign, table: Any, option: str = "--out") -> None:
    """Write ``campaign_provenance`` into the folder (atomically; a full disk is one line)."""
    text = dumps(campaign_provenance(campaign, table))
    _write_or_name(folder, option, lambda: write_file_atomic(folder / PROVENANCE_FILE, text))


def _write_or_name(folder: Path, option: str, write: Callable[[], object]) -> None:
    """Run ``write``; a full or read-only disk is an ``OutputError`` naming the folder."""
    try:
        write()
    except OSError as exc:
        raise write_error(folder, exc, option) from None


def write_error(folder: Path, exc: OSError, option: str = "--out") -> DiskFullError:
    """An error writing into the campaign's folder as one line naming it (and the option):
    a fault (exit 1), since the folder was checked and locked before the runs: the disk
    gave out, the input was good."""
    reason = exc.strerror or " ".join(str(exc).split())[:200] or type(exc).__name__
    return DiskFullError(f"{option}: {folder}: cannot write there ({reason}); the runs flushed "
                       "before are kept, and the same command resumes from them")


class ResultsStore:
    """The rows of a campaign's folder: those read back, and those added since, written to
    ``results.parquet`` (atomically) by ``flush``.

    ``finished``: the run ids that need not run again; a run read back as ``failed`` (it
    could not run: a worker lost, a transient error) is not among them, so that a resume
    runs it again (``retried`` counts those), and its new row replaces the old one. A
    ``fault`` is a result (the run ended early) and is kept. ``retry_failed=False`` keeps
    the failed rows as they are."""

    def __init__(self, folder: Path, campaign: Campaign, *, flush_every: int = FLUSH_EVERY,
                 flush_s: float = FLUSH_S,
                 retry_failed: bool = True, option: str = "--out") -> None:
        self.folder = Path(folder)
        self.path = self.folder / RESULTS_FILE
        self.campaign = campaign
        self.option = option
        self.flush_every = max(1, int(flush_every))
        self.flush_s = float(flush_s)
        self._pending: list[dict[str, Any]] = []
        self._last = time.monotonic()
        for stale in self.folder.glob(f".{RESULTS_FILE}.partial-*"):
            with contextlib.suppress(OSError):
                stale.unlink()
        self._table = self._read()  # checked against the plan without making it (_check_ids)
        ids = self._table.column("run_id").to_pylist()
        statuses = self._table.column("status").to_pylist()
        failed = {i for i, st in zip(ids, statuses, strict=True) if st == "failed"}
        self._retry: set[str] = failed if retry_failed else set()
        self.finished: set[str] = set(ids) - self._retry
        self.read_back = len(self.finished)
        #: Failed runs read back that are to run again.
        self.retried = len(self._retry)

    def _read(self) -> Any:
        if not self.path.is_file():
            return to_table([], self.campaign)
        hint = "give --overwrite to start again"
        try:
            table = pq.read_table(self.path)
        except Exception as exc:
            raise CampaignError(f"{self.path}: cannot be read ({' '.join(str(exc).split())[:200]}): "
                                f"{hint}") from None
        meta = table.schema.metadata or {}
        found = meta.get(META_FORMAT, b"1")
        if found != RESULTS_FORMAT:
            raise CampaignError(f"{self.path}: written by an earlier flatvpc (results format "
                                f"{found.decode(errors='replace')}, dotted column names; this "
                                f"one writes {RESULTS_FORMAT.decode()}): give --overwrite to "
                                "start again, or another --out")
        if meta.get(META_HASH, b"").decode() != self.campaign.spec_hash:
            raise CampaignError(f"{self.path}: holds the results of another campaign (or of this one, "
                                f"changed): {hint}")
        expected = schema(self.campaign)
        for name in ADDED_METRICS:  # written before these metrics existed: null there
            if name not in table.column_names:
                table = table.append_column(pa.field(name, pa.float64()),
                                            pa.nulls(table.num_rows, pa.float64()))
        for f in expected:  # a column missing or of another type: the file was not ours
            if f.name not in table.column_names:
                raise CampaignError(f"{self.path}: no column {f.name}: {hint}")
            found = table.schema.field(f.name).type
            if found != f.type and not pa.types.is_null(found):
                raise CampaignError(f"{self.path}: column {f.name} holds {found}, not {f.type}: "
                                    f"{hint}")
        self._check_ids(table, hint)
        try:
            return _canonical(table, self.campaign)
        except (pa.ArrowException, KeyError, ValueError) as exc:
            raise CampaignError(f"{self.path}: cannot be resumed ({' '.join(str(exc).split())[:200]}): "
                                f"{hint}") from None

    def _check_ids(self, table: Any, hint: str) -> None:
        """Every row read back is a run of this plan, with the plan's seed, once."""
        from flatvpc.report.campaign.runs import parse_run_id, run_seed

        c = self.campaign
        n_ctrl = len(c.controllers)
        ids = table.column("run_id").to_pylist()
        seeds = table.column("seed").to_pylist()
        beyond = 0
        for run_id, seed in zip(ids, seeds, strict=True):
            index = parse_run_id(run_id) if isinstance(run_id, str) else None
            if index is None or run_id != f"{index:06d}-{c.controllers[index % n_ctrl]}":
                raise CampaignError(f"{self.path}: run {run_id!r} is not a run of this campaign: "
                                    f"{hint}")
            if index >= c.runs:
                beyond += 1
                continue
            planned = run_seed(c.seed, index // n_ctrl)
            if planned != seed:
                raise CampaignError(f"{self.path}: run {run_id} has seed {seed}, the plan {planned}: "
                                    f"{hint}")
        if beyond:
            first = next(i for i in ids if (parse_run_id(i) or 0) >= c.runs)
            raise CampaignError(f"{self.path}: holds {beyond} runs this plan has not (run {first}: "
                                f"was it run with more --samples?): give --samples "
                                f"{max(self._draws(ids))} or more, or --overwrite")
        if len(set(ids)) != len(ids):
            raise CampaignError(f"{self.path}: a run appears twice: {hint}")

    def _draws(self, ids: list[str]) -> list[int]:
        per_draw = self.campaign.runs // self.campaign.samples
        return [int(i.split("-", 1)[0]) // per_draw + 1 for i in ids]

    def add(self, row: dict[str, Any]) -> None:
        self._pending.append(row)
        self.finished.add(row["run_id"])

    @property
    def added(self) -> int:
        """Rows added and not yet flushed."""
        return len(self._pending)

    def due(self) -> bool:
        """Whether enough rows or time have passed since the last write."""
        return bool(self._pending) and (len(self._pending) >= self.flush_every
                                        or time.monotonic() - self._last >= self.flush_s)

    def table(self) -> Any:
        """Every row so far (flushed or not), in the canonical form."""
        if not self._pending:
            return self._table
        new = to_table(self._pending, self.campaign)
        old = self._table
        again = {r["run_id"] for r in self._pending} & self._retry
        if again:  # a failed run run again: its new row replaces the old one
            keep = pc.invert(pc.is_in(old.column("run_id"), value_set=pa.array(sorted(again))))
            old = old.filter(keep)
        both = pa.concat_tables([old, new], promote_options="permissive")
        return _canonical(both, self.campaign)

    def flush(self) -> bool:
        """Write the rows added since the last write (nothing to do: the file is left as it
        is); True if it wrote."""
        self._last = time.monotonic()
        if not self._pending:
            return False
        table = self.table()
        try:
            with WRITING, atomic_file(self.path) as tmp:
                pq.write_table(table, tmp)
        except OSError as exc:  # a full disk: the file is as it was, the folder named
            raise write_error(self.folder, exc, self.option) from None
        self._retry -= {r["run_id"] for r in self._pending}
        self._table, self._pending = table, []
        return True
