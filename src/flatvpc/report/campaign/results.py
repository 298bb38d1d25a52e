"""A campaign's folder and ``results.parquet``: one row per finished run.

The columns come in a fixed order: the identity columns (``run_id``, ``index``, ``draw``,
``controller``, ``seed``), the varied values (``Campaign.value_columns``: the vary keys,
then the grid keys, list-valued ones split into ``key[0]``, ``key[1]``...), every metric
of ``metrics.json`` flattened with dots (``METRIC_COLUMNS``, always present, null where a
run has none; a metric unknown here follows, by name), then ``status``, ``error`` and
``wall_s``. The rows are sorted by ``index`` (then ``controller``), so the file does not
depend on the order in which the runs finished. The schema's metadata holds the campaign's
``spec_hash``: a folder resumes only the campaign that wrote it.

Written atomically (a temporary file renamed over it), every ``flush_every`` runs or
``flush_s`` seconds: an interrupted campaign resumes from what was flushed. The folder
follows ``report.atomic``'s rules: it is created whole with its marker, never mixed with
another campaign's results, replaced only with ``--overwrite``.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa  # type: ignore[import-untyped]
import pyarrow.parquet as pq  # type: ignore[import-untyped]

from flatvpc.realtime.signals import SignalGuard
from flatvpc.report.atomic import (
    MARKER,
    OutputError,
    atomic_dir,
    atomic_file,
    check_out,
    dumps,
    write_file_atomic,
)
from flatvpc.report.campaign.runs import RunSpec
from flatvpc.report.campaign.spec import Campaign, CampaignError

RESULTS_FILE = "results.parquet"
#: The campaign as plain data (``Campaign.describe()``), beside the results.
CAMPAIGN_FILE = "campaign.json"
IDENTITY_COLUMNS = ("run_id", "index", "draw", "controller", "seed")
STATUS_COLUMNS = ("status", "error", "wall_s")
#: The metrics of ``metrics.json`` as columns, in its order, with their types.
METRIC_COLUMNS: tuple[tuple[str, str], ...] = (
    ("steps", "int"), ("Te_s", "float"), ("Np", "int"), ("Nc", "int"), ("rms_px", "float"),
    ("max_px", "float"), ("criterion_px", "float"), ("transient_s", "float"),
    ("rms_px_after_transient", "float"), ("max_px_after_transient", "float"),
    ("model_rms_px_after_transient", "float"), ("model_max_px_after_transient", "float"),
    ("violations.actuator", "int"), ("violations.rate", "int"),
    ("violations.image_bounds", "int"), ("violations.forbidden", "int"),
    ("forbidden_tolerance_px", "float"), ("infeasible_steps", "int"),
    ("not_converged_steps", "int"), ("invalid_measurements", "int"), ("solve_ms.mean", "float"),
    ("solve_ms.median", "float"), ("solve_ms.p95", "float"), ("solve_ms.max", "float"),
    ("mean_iterations", "float"), ("obstacle_margin_px", "float"),
    ("max_px_away_from_obstacles", "float"), ("rms_px_away_from_obstacles", "float"),
    ("min_clearance_px", "float"),
)
#: Columns measured on the wall clock: never the same twice (left out of comparisons).
TIMING_PREFIXES = ("wall_s", "solve_ms.")
#: The schema metadata keys.
META_HASH = b"flatvpc.spec_hash"
META_CAMPAIGN = b"flatvpc.campaign"
META_FORMAT = b"flatvpc.results_format"
RESULTS_FORMAT = b"1"
#: Defaults of the partial writes.
FLUSH_EVERY = 200
FLUSH_S = 5.0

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
    for i, entry in enumerate(campaign.entries):
        t = _value_type(campaign, i)
        fields += [pa.field(c, t) for c in entry.columns]
    fields += [pa.field(name, _TYPES[kind]) for name, kind in METRIC_COLUMNS]
    fields += [pa.field("status", pa.string()), pa.field("error", pa.string()),
               pa.field("wall_s", pa.float64())]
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
    """The rows without the wall-clock columns, NaN as the text ``"nan"``: what two runs of
    one campaign must have equal, on any executor."""
    keep = [c for c in table.column_names if not is_timing(c)]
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
                guard: SignalGuard | None = None, option: str = "--out") -> Path:
    """The campaign's folder, ready to write: the same campaign's folder is resumed as it
    is; a new one is created whole (marker and ``campaign.json``), and an earlier flatvpc
    output replaced whole only with ``overwrite``. Anything else is an ``OutputError``."""
    p = check_out(out, True, option, campaign.inputs)  # refuses a folder flatvpc did not write
    try:
        nonempty = p.is_dir() and any(p.iterdir())
    except OSError as exc:
        raise OutputError(f"{option}: {p}: {exc.strerror or exc}") from None
    if nonempty and not overwrite:
        found = _folder_hash(p)
        if found == campaign.spec_hash or (found is None and _ours_and_empty(p)):
            write_file_atomic(p / CAMPAIGN_FILE, dumps(campaign.describe()))
            return p.resolve()
        what = ("the results of another campaign (or of this one, changed)" if found
                else "another flatvpc output")
        raise OutputError(f"{option}: {p} holds {what}: give --overwrite to replace it whole, "
                          "or choose another folder")
    with atomic_dir(p, overwrite, guard, campaign.inputs, option) as tmp:
        (tmp / CAMPAIGN_FILE).write_text(dumps(campaign.describe()))
    return p.resolve()


class ResultsStore:
    """The rows of a campaign's folder: those read back, and those added since, written to
    ``results.parquet`` (atomically) by ``flush``."""

    def __init__(self, folder: Path, campaign: Campaign, runs: list[RunSpec], *,
                 flush_every: int = FLUSH_EVERY, flush_s: float = FLUSH_S) -> None:
        self.folder = Path(folder)
        self.path = self.folder / RESULTS_FILE
        self.campaign = campaign
        self.flush_every = max(1, int(flush_every))
        self.flush_s = float(flush_s)
        self._pending: list[dict[str, Any]] = []
        self._last = time.monotonic()
        for stale in self.folder.glob(f".{RESULTS_FILE}.partial-*"):
            with contextlib.suppress(OSError):
                stale.unlink()
        self._table = self._read(runs)
        self.finished: set[str] = set(self._table.column("run_id").to_pylist())
        self.read_back = len(self.finished)

    def _read(self, runs: list[RunSpec]) -> Any:
        if not self.path.is_file():
            return to_table([], self.campaign)
        hint = "give --overwrite to start again"
        try:
            table = pq.read_table(self.path)
        except Exception as exc:
            raise CampaignError(f"{self.path}: cannot be read ({' '.join(str(exc).split())[:200]}): "
                                f"{hint}") from None
        meta = table.schema.metadata or {}
        if meta.get(META_HASH, b"").decode() != self.campaign.spec_hash:
            raise CampaignError(f"{self.path}: holds the results of another campaign (or of this one, "
                                f"changed): {hint}")
        missing = [c for c in (*IDENTITY_COLUMNS, *STATUS_COLUMNS) if c not in table.column_names]
        if missing:
            raise CampaignError(f"{self.path}: no column {missing[0]}: {hint}")
        planned = {r.run_id: r for r in runs}
        ids = table.column("run_id").to_pylist()
        seeds = table.column("seed").to_pylist()
        for run_id, seed in zip(ids, seeds, strict=True):
            run = planned.get(run_id)
            if run is None:
                raise CampaignError(f"{self.path}: holds {len(set(ids) - set(planned))} runs this plan "
                                    f"has not (run {run_id}: was it run with more --samples?): give "
                                    f"--samples {max(self._draws(ids))} or more, or --overwrite")
            if run.seed != seed:
                raise CampaignError(f"{self.path}: run {run_id} has seed {seed}, the plan {run.seed}: "
                                    f"{hint}")
        if len(set(ids)) != len(ids):
            raise CampaignError(f"{self.path}: a run appears twice: {hint}")
        return _canonical(table, self.campaign)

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
        both = pa.concat_tables([self._table, new], promote_options="permissive")
        return _canonical(both, self.campaign)

    def flush(self) -> bool:
        """Write the rows added since the last write (nothing to do: the file is left as it
        is); True if it wrote."""
        self._last = time.monotonic()
        if not self._pending:
            return False
        table = self.table()
        with atomic_file(self.path) as tmp:
            pq.write_table(table, tmp)
        self._table, self._pending = table, []
        return True
