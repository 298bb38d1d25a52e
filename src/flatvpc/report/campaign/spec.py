"""Campaign files (TOML): many closed-loop runs of one base scenario.

A campaign names a base scenario (a shipped name, or a path relative to the campaign file),
the controllers to compare, fixed overrides (``[set]``), Monte-Carlo draws (``[[vary]]``)
and a full-factorial grid (``[[grid]]``)::

    name = "calibration-robustness"
    base = "exp2"                  # a shipped scenario or a path
    samples = 200                  # Monte-Carlo draws
    seed = 7
    controllers = ["flat", "nonlinear"]

    [set]                          # fixed overrides of the base, dotted keys
    measurement.noise_px = 1.0

    [[vary]]                       # one value per draw
    key = "model_error.intrinsics_rel"
    uniform = [-0.3, 0.3]          # per component of a list-valued key
    description = "the calibration error"  # optional, any vary or grid entry
    [[vary]]
    key = "robot.theta0_deg"
    normal = [0.0, 30.0]           # mean, standard deviation
    [[vary]]
    key = "reference.speed_pxps"
    choice = [30.0, 45.0, 60.0]    # one of these, equally likely

    [[grid]]                       # every value, crossed with every draw
    key = "controller.disturbance_rate_gain"
    values = ["unset", 0.2]

Named cases (``[[case]]``): bundles of settings with a name, the rows of a matrix. The
cases of one ``group`` are alternatives; the groups are crossed with each other (in the
order they first appear, the last fastest), with the grid and with the draws::

    [[case]]
    group = "row"                  # optional: "case"; the results column of the names
    name = "slip 2 %/4 %"
    description = "wheels that slip"  # optional, free text
    [case.set]                     # dotted keys, as [set]; "unset" removes a key
    plant.slip_left = 0.02
    plant.slip_right = 0.04

    [[case]]
    group = "row"
    name = "perfect plant"         # an empty set: the base as it is

A case's ``set`` is applied after ``[set]`` (it may change a key ``[set]`` sets) and
before the draws and the grid, whose keys it must not touch; two groups must not set
related keys either (their order would decide). Every run's row holds the name of its case
of each group, in a column named after the group (``row``), which must be snake_case and
no other column's name. Every case is built at load within the first run that has it.

A key is any scenario key, dotted (a list element by its index: ``forbidden.0.radius_px``).
``uniform`` and ``normal`` take one ``[a, b]`` for a scalar key, or for every component of
a list-valued key alike, or one ``[a, b]`` per component (``[[-0.1, 0.1], [0.0, 0.3]]``).
``choice`` and grid ``values`` take scalars, or lists of one length for a list-valued key.
TOML has no null: the value ``"unset"`` removes the key from the scenario, which then takes
the schema's default (``controller.disturbance_rate_gain = "unset"``: the paper's constant
disturbance; its column holds null). ``seed`` and ``controller.model`` cannot be varied:
each run's seed derives from the campaign's, and the controllers are listed.

Every run the campaign plans is built with the scenario schema at load (``load_campaign``),
so that a bad key or range is refused before anything runs, with one line
``file: key: message`` naming the campaign's key (``vary.0.key``, ``grid.1.values``,
``set.duration_s``).
A vary or grid entry takes only its own keys (``key``, its law or ``values``, and an
optional ``description``, free text for the reader that changes no run); any other key is
refused with the list of those it takes.

The spec hash (what a results folder is resumed against) covers the campaign, the base
scenario's data and the content of every file the runs read (a reference CSV, named by the
base, by ``[set]`` or by the values of ``reference.file``): a resume after one of them was
edited is refused, naming the file, instead of mixing runs of both versions.

A campaign of at most ``VALIDATE_ALL`` runs has every run built at load; a larger one has
``VALIDATE_ALL`` of them built (the first ones, which cover every grid point and
controller of the first draws, and others spread evenly over the plan), so that
``--samples 1000000`` starts in seconds. A run of the others that cannot be built is never
a crash: it is a ``failed`` row with its error, counted in the summary.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import re
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from flatvpc import __version__
from flatvpc.control.predictors import model_names, model_options
from flatvpc.files import read_bytes_bounded
from flatvpc.sim import scenario as S

if TYPE_CHECKING:
    from flatvpc.report.campaign.runs import RunSpec

#: The value that removes a key from the scenario (TOML has no null).
UNSET = "unset"
#: Largest campaign file read (bytes).
MAX_CAMPAIGN_BYTES = 1024 * 1024
#: Most Monte-Carlo draws, grid values per key, entries, controllers, and runs in all;
#: most cases, and characters of a case's name.
MAX_CASES = 1000
MAX_CASE_NAME_CHARS = 80
MAX_SAMPLES = 1_000_000
MAX_VALUES = 10_000
MAX_ENTRIES = 100
MAX_CONTROLLERS = 32
MAX_RUNS = 1_000_000
#: Bounds of the numbers of ``uniform`` and ``normal`` (finite, and far beyond any key's).
MAX_ABS_BOUND = 1e12
#: A dotted scenario key: names (and list indices) joined by dots.
KEY_PATTERN = r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*$"
#: Keys a campaign cannot vary or set: derived from the campaign itself.
RESERVED = {"seed": "each run's seed derives from the campaign's seed and the run's index",
            "controller.model": "list the models in 'controllers'"}
#: Bumped when the meaning of a planned run changes (part of the spec hash).
PLAN_FORMAT = 1
#: Campaigns of at most this many runs have every run built at load; larger ones, a sample.
VALIDATE_ALL = 1000

Key = Annotated[str, Field(pattern=KEY_PATTERN, max_length=256)]
#: A case group: the name of its results column (snake_case).
GROUP_PATTERN = r"^[a-z][a-z0-9_]*$"
Group = Annotated[str, Field(pattern=GROUP_PATTERN, max_length=64)]
#: The results columns a case group cannot be named after (identity and status columns).
RESERVED_COLUMNS = ("run_id", "index", "draw", "controller", "seed", "step", "status", "error",
                    "wall_s")


class CampaignError(ValueError):
    """A campaign file that cannot be used; the message is one line naming file and key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


def _number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _pairs(value: list[Any], what: str) -> list[list[float]]:
    """``[a, b]`` or ``[[a, b], ...]`` as a list of pairs of finite numbers."""
    if len(value) == 2 and all(_number(x) for x in value):
        pairs = [value]
    elif value and all(isinstance(p, list) and len(p) == 2 and all(_number(x) for x in p)
                       for p in value):
        pairs = value
    else:
        raise ValueError(f"must be [{what}] or one [{what}] per component, got {value!r:.80}")
    for a, b in pairs:
        if not all(math.isfinite(x) and abs(x) <= MAX_ABS_BOUND for x in (a, b)):
            raise ValueError(f"numbers must be finite and within {MAX_ABS_BOUND:g}, got {[a, b]}")
    return [[float(a), float(b)] for a, b in pairs]


def _kind(x: object) -> str:
    """The kind of a choice or grid value's component: bool, number or str."""
    if isinstance(x, bool):
        return "bool"
    if _number(x):
        if isinstance(x, float) and not math.isfinite(x):
            raise ValueError(f"values must be finite, got {x}")
        return "number"
    if isinstance(x, str):
        return "str"
    raise ValueError(f"values must be booleans, numbers, strings or lists of them, got {x!r:.80}")


def check_values(values: list[Any]) -> list[Any]:
    """Choice and grid values: scalars of one kind, or lists of one length whose components
    are of one kind; ``UNSET`` anywhere."""
    given = [v for v in values if v != UNSET]
    lengths = {len(v) if isinstance(v, list) else None for v in given}
    if len(lengths) > 1:
        raise ValueError("values must be all scalars or all lists of one length")
    components = [x for v in given for x in (v if isinstance(v, list) else [v])]
    if 0 in lengths:
        raise ValueError("a list value must not be empty")
    kinds = {_kind(x) for x in components}
    if len(kinds) > 1:
        raise ValueError(f"values must be of one kind, got {', '.join(sorted(kinds))}")
    return values


#: The free-text key of a vary or grid entry (for the reader; left out of the spec hash).
DESCRIPTION_CHARS = 1000


class VarySpec(_Strict):
    """One Monte-Carlo key: exactly one of ``uniform = [lo, hi]``, ``normal = [mean, sd]``
    (per component, or one pair per component) and ``choice = [...]``; an optional
    ``description``."""

    key: Key
    description: str = Field("", max_length=DESCRIPTION_CHARS)
    uniform: list[Any] | None = Field(None, max_length=MAX_VALUES)
    normal: list[Any] | None = Field(None, max_length=MAX_VALUES)
    choice: list[Any] | None = Field(None, min_length=1, max_length=MAX_VALUES)

    @field_validator("uniform")
    @classmethod
    def _uniform(cls, value: list[Any] | None) -> list[Any] | None:
        if value is not None:
            for lo, hi in _pairs(value, "lo, hi"):
                if lo > hi:
                    raise ValueError(f"lo must not exceed hi, got [{lo:g}, {hi:g}]")
        return value

    @field_validator("normal")
    @classmethod
    def _normal(cls, value: list[Any] | None) -> list[Any] | None:
        if value is not None:
            for _, sd in _pairs(value, "mean, sd"):
                if sd < 0:
                    raise ValueError(f"the standard deviation must be >= 0, got {sd:g}")
        return value

    @field_validator("choice")
    @classmethod
    def _choice(cls, value: list[Any] | None) -> list[Any] | None:
        return None if value is None else check_values(value)

    @model_validator(mode="after")
    def _one_law(self) -> VarySpec:
        given = [k for k in ("uniform", "normal", "choice") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of uniform, normal or choice"
                             + (f" (got {', '.join(given)})" if given else ""))
        return self

    @property
    def law(self) -> str:
        return "uniform" if self.uniform is not None else "normal" if self.normal is not None \
            else "choice"

    def per_component(self) -> bool:
        """Whether ``uniform`` or ``normal`` gives one pair per component."""
        value = self.uniform if self.uniform is not None else self.normal
        return value is not None and len(value) > 0 and isinstance(value[0], list)

    def pairs(self) -> list[list[float]] | None:
        """The ``uniform`` or ``normal`` parameters as pairs (None for a choice)."""
        value = self.uniform if self.uniform is not None else self.normal
        return None if value is None else _pairs(value, "")


class GridSpec(_Strict):
    """One grid key: every run is repeated for each of ``values``; an optional
    ``description``."""

    key: Key
    description: str = Field("", max_length=DESCRIPTION_CHARS)
    values: list[Any] = Field(min_length=1, max_length=MAX_VALUES)

    @field_validator("values")
    @classmethod
    def _values(cls, value: list[Any]) -> list[Any]:
        return check_values(value)


class CaseSpec(_Strict):
    """A named case: ``group`` (default ``"case"``), ``name`` (unique in its group), an
    optional ``description`` and ``set``, dotted overrides (``"unset"`` removes a key)."""

    group: Group = "case"
    name: str = Field(min_length=1, max_length=MAX_CASE_NAME_CHARS, pattern=r"^[^\x00-\x1f]*$")
    description: str = Field("", max_length=DESCRIPTION_CHARS)
    overrides: dict[str, Any] = Field(default_factory=dict, alias="set")

    @field_validator("overrides")
    @classmethod
    def _set_keys(cls, table: dict[str, Any]) -> dict[str, Any]:
        for key in flatten(table):
            if not re.match(KEY_PATTERN, key):
                raise ValueError(f"'{key}' is not a dotted scenario key")
        return table

    def set_keys(self) -> list[str]:
        """The dotted keys the case sets."""
        return list(flatten(self.overrides))


def flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested TOML table as dotted keys -> leaf values (a leaf is anything but a table)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(flatten(v, f"{key}."))
        else:
            out[key] = v
    return out


class CampaignSpec(_Strict):
    """A whole campaign file."""

    name: S.SafeName
    description: str = ""
    base: str = Field(min_length=1, max_length=S.MAX_FILE_CHARS)
    samples: int = Field(1, ge=1, le=MAX_SAMPLES)
    seed: int = Field(0, ge=0, lt=2**63)
    controllers: list[str] = Field(min_length=1, max_length=MAX_CONTROLLERS)
    overrides: dict[str, Any] = Field(default_factory=dict, alias="set")
    vary: list[VarySpec] = Field(default_factory=list, max_length=MAX_ENTRIES)
    grid: list[GridSpec] = Field(default_factory=list, max_length=MAX_ENTRIES)
    cases: list[CaseSpec] = Field(default_factory=list, alias="case", max_length=MAX_CASES)

    @field_validator("controllers")
    @classmethod
    def _known(cls, names: list[str]) -> list[str]:
        for i, name in enumerate(names):
            if name not in model_names():
                raise ValueError(f"controllers.{i}: unknown model '{name}' (registered: "
                                 f"{', '.join(model_names())})")
            if name in names[:i]:
                raise ValueError(f"controllers.{i}: '{name}' is listed twice")
        return names

    @field_validator("overrides")
    @classmethod
    def _set_keys(cls, table: dict[str, Any]) -> dict[str, Any]:
        for key, value in flatten(table).items():
            if not re.match(KEY_PATTERN, key):
                raise ValueError(f"'{key}' is not a dotted scenario key")
            if value == UNSET:
                raise ValueError(f"{key}: '{UNSET}' is only for vary choices and grid values")
        return table

    @model_validator(mode="after")
    def _keys(self) -> CampaignSpec:
        seen: dict[str, str] = {}
        for label, key in self.entries():
            for reserved, why in RESERVED.items():
                if key == reserved or key.startswith(reserved + "."):
                    raise ValueError(f"{label}: '{key}' cannot be set by a campaign ({why})")
            for other, where in seen.items():
                if key == other or key.startswith(other + ".") or other.startswith(key + "."):
                    raise ValueError(f"{label}: '{key}' is also set by {where}")
            seen[key] = label
        self._check_cases(seen)
        runs = (self.samples * math.prod(len(g.values) for g in self.grid)
                * math.prod(len(c) for c in self.groups().values()) * len(self.controllers))
        if runs > MAX_RUNS:
            raise ValueError(f"samples: {runs} runs (samples x cases x grid values x controllers) "
                             f"exceeds the limit of {MAX_RUNS}")
        return self

    def _check_cases(self, seen: dict[str, str]) -> None:
        """Case names unique per group, groups named as no other column, case keys clear of
        the draws', the grid's and the other groups'."""
        columns = {column_name(key) for label, key in self.entries()
                   if not label.startswith("set.")}
        names: set[tuple[str, str]] = set()
        by_group: dict[str, dict[str, str]] = {}
        varied = {k: v for k, v in seen.items() if not v.startswith("set.")}
        for i, case in enumerate(self.cases):
            if (case.group, case.name) in names:
                raise ValueError(f"case.{i}.name: '{case.name}' is listed twice in group "
                                 f"'{case.group}'")
            names.add((case.group, case.name))
            g = case.group
            if g in RESERVED_COLUMNS or any(
                    g == c or (g.startswith(c + "_") and g[len(c) + 1:].isdigit()) for c in columns):
                raise ValueError(f"case.{i}.group: '{case.group}' is the name of another results "
                                 "column")
            for key in case.set_keys():
                label = f"case.{i}.set.{key}"
                for reserved, why in RESERVED.items():
                    if _related(key, reserved):
                        raise ValueError(f"{label}: '{key}' cannot be set by a campaign ({why})")
                for other, where in varied.items():
                    if _related(key, other):
                        raise ValueError(f"{label}: '{key}' is also set by {where}")
                for group, keys in by_group.items():
                    if group == case.group:
                        continue
                    for other, where in keys.items():
                        if _related(key, other):
                            raise ValueError(f"{label}: '{key}' is also set by {where} (group "
                                             f"'{group}')")
                by_group.setdefault(case.group, {}).setdefault(key, label)

    def groups(self) -> dict[str, tuple[CaseSpec, ...]]:
        """The case groups in the order they first appear -> their cases, in file order."""
        out: dict[str, list[CaseSpec]] = {}
        for case in self.cases:
            out.setdefault(case.group, []).append(case)
        return {g: tuple(c) for g, c in out.items()}

    def entries(self) -> Iterator[tuple[str, str]]:
        """(label, key) of every key the campaign sets: ``set.K``, ``vary.i.key``,
        ``grid.i.key``."""
        for key in flatten(self.overrides):
            yield f"set.{key}", key
        for i, v in enumerate(self.vary):
            yield f"vary.{i}.key", v.key
        for i, g in enumerate(self.grid):
            yield f"grid.{i}.key", g.key


@dataclass(frozen=True)
class Entry:
    """A varied key (a vary or a grid entry): its label, key, and width (None for a
    scalar, the number of components of a list-valued key)."""

    label: str
    key: str
    width: int | None
    law: str  # "uniform", "normal", "choice" or "grid"

    @property
    def columns(self) -> tuple[str, ...]:
        """The results columns of this key (``column_name``): ``model_error_intrinsics_rel_0``,
        ``..._1``... for a list-valued key."""
        if self.width is None:
            return (column_name(self.key),)
        return tuple(column_name(self.key, i) for i in range(self.width))


def column_name(key: str, component: int | None = None) -> str:
    """The results column of a dotted key (and of a component of a list-valued one), in
    snake_case: ``violations.forbidden`` -> ``violations_forbidden``,
    ``model_error.intrinsics_rel`` component 0 -> ``model_error_intrinsics_rel_0``. Dots
    and brackets in a column name need backticks in ``DataFrame.query`` and quotes in SQL;
    these need none (``docs/campaigns.md``, "The results")."""
    name = key.replace(".", "_")
    return name if component is None else f"{name}_{component}"


@dataclass(frozen=True, eq=False)
class Campaign:
    """A validated campaign: its spec, its base scenario's data, and what derives from them.

    ``templates``: per controller, the base scenario's data with ``[set]`` applied,
    ``controller.model`` set, and the base's model options that this model does not have
    left out. ``spec_hash``: what identifies the campaign's runs (everything but
    ``samples`` and the descriptions: a campaign run again with more samples keeps the runs
    it has), the content of the files the runs read included; ``input_digests``: those
    files -> their sha256.
    """

    spec: CampaignSpec
    source: str
    base_source: str
    base_data: dict[str, Any]
    templates: dict[str, dict[str, Any]]
    entries: tuple[Entry, ...]
    spec_hash: str
    inputs: tuple[Path, ...] = field(default=())
    input_digests: dict[str, str] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def samples(self) -> int:
        return self.spec.samples

    @property
    def seed(self) -> int:
        return self.spec.seed

    @property
    def controllers(self) -> tuple[str, ...]:
        return tuple(self.spec.controllers)

    @property
    def base(self) -> str:
        """The base scenario as the file gives it (a shipped name or a path)."""
        return self.spec.base

    @property
    def vary(self) -> tuple[VarySpec, ...]:
        return tuple(self.spec.vary)

    @property
    def grid(self) -> tuple[GridSpec, ...]:
        return tuple(self.spec.grid)

    @property
    def varied_keys(self) -> tuple[str, ...]:
        """The dotted keys of the vary entries, then of the grid entries."""
        return tuple(e.key for e in self.entries)

    @property
    def value_columns(self) -> tuple[str, ...]:
        """The results columns of the varied values, in order (list-valued keys split)."""
        return tuple(c for e in self.entries for c in e.columns)

    @property
    def groups(self) -> dict[str, tuple[CaseSpec, ...]]:
        """The case groups -> their cases (``CampaignSpec.groups``)."""
        return self.spec.groups()

    @property
    def case_columns(self) -> tuple[str, ...]:
        """The results columns of the case names: one per group, in order."""
        return tuple(self.groups)

    @property
    def runs(self) -> int:
        """How many runs the campaign plans."""
        return (self.samples * math.prod(len(g.values) for g in self.spec.grid)
                * math.prod(len(c) for c in self.groups.values()) * len(self.controllers))

    def with_samples(self, samples: int) -> Campaign:
        """The same campaign with ``samples`` draws (``--samples``), every run validated."""
        if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= MAX_SAMPLES:
            raise CampaignError(f"--samples must be an integer from 1 to {MAX_SAMPLES}, got {samples!r}")
        data = self.spec.model_dump(by_alias=True)
        data["samples"] = samples
        spec = _validate(data, self.source)
        campaign = replace(self, spec=spec)
        validate_runs(campaign)  # a sample of them past VALIDATE_ALL
        return campaign

    def describe(self) -> dict[str, Any]:
        """The campaign as plain data (``campaign.json``): the spec, the base, the hash."""
        return {"name": self.name, "spec_hash": self.spec_hash, "source": self.source,
                "base": self.base_source, "runs": self.runs, "controllers": list(self.controllers),
                "value_columns": list(self.value_columns),
                "case_columns": list(self.case_columns), "input_digests": self.input_digests,
                "campaign": self.spec.model_dump(mode="json", by_alias=True)}


# ---------------------------------------------------------------------------- data paths
def _parts(key: str) -> list[str | int]:
    return [int(p) if p.isdigit() else p for p in key.split(".")]


def lookup(data: Any, key: str) -> Any:
    """The value at dotted ``key`` in nested dicts and lists; KeyError if there is none."""
    node = data
    for part in _parts(key):
        index = isinstance(part, int) and isinstance(node, list) and part < len(node)
        name = isinstance(part, str) and isinstance(node, dict) and part in node
        if not (index or name):
            raise KeyError(key)
        node = node[part]
    return node


def assign(data: dict[str, Any], key: str, value: Any) -> None:
    """Set dotted ``key`` in ``data`` (missing tables are made); ``UNSET`` removes it."""
    parts = _parts(key)
    node: Any = data
    for part in parts[:-1]:
        if isinstance(part, int):
            if not isinstance(node, list) or part >= len(node):
                raise KeyError(key)
            node = node[part]
        else:
            if not isinstance(node, dict):
                raise KeyError(key)
            node = node.setdefault(part, {})
    last = parts[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last >= len(node) or value == UNSET:
            raise KeyError(key)
        node[last] = value
    elif not isinstance(node, dict):
        raise KeyError(key)
    elif value == UNSET:
        node.pop(last, None)
    else:
        node[last] = value


# ---------------------------------------------------------------------------- errors
def _one_line(message: object) -> str:
    return " ".join(str(message).split())


def _error(source: str, key: str, message: object) -> CampaignError:
    return CampaignError(_one_line(f"{source}: {key}: {message}"))


def _format(exc: ValidationError, source: str) -> str:
    loc, msg, kind = S.validation_message(exc)
    if kind == "value_error":
        # a validator of a table that names the key itself: "vary.0.key: ..."
        named = re.match(r"^((?:set|vary|grid|case|controllers)\.[\w.]+|samples): (.*)$", msg)
        if named and (loc == "(top level)" or named.group(1).startswith(f"{loc}.")):
            loc, msg = named.group(1), named.group(2)
    elif kind == "string_pattern_mismatch" and re.match(r"^case\.\d+\.group$", loc):
        msg = "must be snake_case (lower-case letters, digits and '_', a letter first)"
    elif kind == "string_pattern_mismatch" and re.match(r"^case\.\d+\.name$", loc):
        msg = "must be one line of printable text"
    elif kind == "string_pattern_mismatch" and loc != "name":
        msg = "must be a dotted scenario key (names and indices joined by '.')"
    elif kind == "extra_forbidden":
        msg = f"{msg} ({_takes(loc)})"
    return _one_line(f"{source}: {loc}: {msg}")


def _takes(loc: str) -> str:
    """The keys the table of ``loc`` takes (the hint of an unknown key)."""
    parts = loc.split(".")
    if len(parts) == 3 and parts[0] in ("vary", "grid", "case"):
        models: dict[str, type[BaseModel]] = {"vary": VarySpec, "grid": GridSpec,
                                              "case": CaseSpec}
        model = models[parts[0]]
        what = f"a {parts[0]} entry"
    elif len(parts) == 1:
        model, what = CampaignSpec, "a campaign"
    else:
        return "not a campaign key"
    names = [f.alias or name for name, f in model.model_fields.items()]
    return f"{what} takes: {', '.join(names)}"


def _validate(data: Any, source: str) -> CampaignSpec:
    try:
        return CampaignSpec.model_validate(data)
    except ValidationError as exc:
        raise CampaignError(_format(exc, source)) from None


def _scenario_key(exc: S.ScenarioError, source: str) -> tuple[str, str]:
    """(key, message) of a scenario error ``source: key: message``."""
    text = str(exc)
    if text.startswith(f"{source}: "):
        text = text[len(source) + 2:]
    key, sep, message = text.partition(": ")
    return (key, message) if sep else ("", text)


def _related(a: str, b: str) -> bool:
    return a == b or a.startswith(b + ".") or b.startswith(a + ".")


# ---------------------------------------------------------------------------- loading
def _campaigns_dir() -> Any:
    return resources.files("flatvpc").joinpath("campaigns")


def shipped_campaigns() -> dict[str, str]:
    """Shipped campaign names -> their one-line description."""
    out: dict[str, str] = {}
    for entry in sorted(_campaigns_dir().iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text(encoding="utf-8"))
            lines = str(data.get("description", "")).strip().splitlines()
            out[entry.name[:-5]] = lines[0] if lines else ""
    return out


def _read(path: Path, what: str) -> str:
    raw = read_bytes_bounded(path, MAX_CAMPAIGN_BYTES, what)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc.reason} at offset {exc.start})") from None


def _toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(_one_line(f"{source}: not valid TOML ({exc})")) from None
    except RecursionError:
        raise CampaignError(f"{source}: not valid TOML (nested too deeply)") from None


def _base(spec: CampaignSpec, source: str, folder: Path | None
          ) -> tuple[str, dict[str, Any], tuple[Path, ...]]:
    """The base scenario: (its source name, its TOML data, the files read)."""
    given = spec.base
    path = Path(given) if folder is None or Path(given).is_absolute() else folder / given
    if given in S.shipped() and (folder is None or not path.is_file()):
        return f"{given}.toml", tomllib.loads(S.shipped_text(given)), ()
    if folder is None:
        raise _error(source, "base", f"no shipped scenario named '{given}' (a shipped campaign "
                     f"takes one of: {', '.join(S.shipped())})")
    try:
        text = _read(path, "base scenario")
    except ValueError as exc:
        raise _error(source, "base", exc) from None
    try:
        data = _toml(text, str(path))
    except CampaignError as exc:
        raise _error(source, "base", exc) from None
    inputs: tuple[Path, ...] = (path,)
    ref = data.get("reference")
    if isinstance(ref, dict) and ref.get("kind") == "csv" and isinstance(ref.get("file"), str):
        csv_path = Path(ref["file"])
        if not csv_path.is_absolute():  # the runs are built elsewhere: an absolute path
            csv_path = (path.parent / csv_path).resolve()
            data = copy.deepcopy(data)
            data["reference"]["file"] = str(csv_path)
        inputs = (path, csv_path)
    return str(path), data, inputs


def _template(spec: CampaignSpec, base: dict[str, Any], controller: str) -> dict[str, Any]:
    """The base's data with ``controller.model`` set (options of another model left out),
    then ``[set]`` applied."""
    data = copy.deepcopy(base)
    ctrl = data.setdefault("controller", {})
    if not isinstance(ctrl, dict):
        return data  # the schema names the problem
    ctrl["model"] = controller
    own = set(model_options(controller))
    for option in S.MODEL_OPTIONS:
        if option not in own:
            ctrl.pop(option, None)
    extra = ctrl.get("predictor_options")
    if isinstance(extra, dict):
        ctrl["predictor_options"] = {k: v for k, v in extra.items() if k in own}
    for key, value in flatten(spec.overrides).items():
        try:
            assign(data, key, value)
        except KeyError:
            raise ValueError(f"set.{key}") from None
    return data


def _width(entry: VarySpec | GridSpec, current: Any) -> int | None:
    """How many components the key's values have (None: a scalar)."""
    if isinstance(entry, VarySpec) and entry.law != "choice":
        pairs = entry.pairs()
        assert pairs is not None
        if entry.per_component():
            return len(pairs)
        return len(current) if isinstance(current, list) else None
    values = entry.choice if isinstance(entry, VarySpec) else entry.values
    assert values is not None
    lists = [v for v in values if isinstance(v, list)]
    return len(lists[0]) if lists else None


def _entries(spec: CampaignSpec, source: str, dump: dict[str, Any]) -> tuple[Entry, ...]:
    """The varied keys, each checked against the scenario schema (``dump``: a validated
    template with every default)."""
    out = []
    items: list[tuple[str, VarySpec | GridSpec, str]] = [
        *((f"vary.{i}", v, v.law) for i, v in enumerate(spec.vary)),
        *((f"grid.{i}", g, "grid") for i, g in enumerate(spec.grid))]
    for label, entry, law in items:
        try:
            current = lookup(dump, entry.key)
        except KeyError:
            parent = entry.key.rpartition(".")[0]
            if parent != "controller.predictor_options":
                raise _error(source, f"{label}.key", f"'{entry.key}' is not a scenario key") from None
            current = None
        if isinstance(current, dict):
            raise _error(source, f"{label}.key", f"'{entry.key}' is a table: vary one of its keys")
        width = _width(entry, current)
        if isinstance(current, list) and width is None:
            raise _error(source, f"{label}.key", f"'{entry.key}' is a list of {len(current)}: give "
                         "lists as values, or one [a, b] for every component")
        if law in ("uniform", "normal") and isinstance(entry, VarySpec):
            pairs = entry.pairs()
            assert pairs is not None
            if entry.per_component() and isinstance(current, list) and len(pairs) != len(current):
                raise _error(source, f"{label}.{law}", f"{len(pairs)} pairs for '{entry.key}', a "
                             f"list of {len(current)}")
        out.append(Entry(f"{label}.key", entry.key, width, law))
    return tuple(out)


def spec_hash(spec: CampaignSpec, base_data: dict[str, Any],
              input_digests: Mapping[str, str] | None = None) -> str:
    """What identifies a campaign's runs: its spec less ``samples`` and the descriptions,
    the base scenario's data, the digests of the files the runs read, and the plan's
    format (a sha256, hex)."""
    no_text = {"__all__": {"description"}}
    exclude: dict[str, Any] = {"samples": True, "description": True, "vary": no_text,
                               "grid": no_text, "cases": no_text if spec.cases else True}
    data = {"plan_format": PLAN_FORMAT, "flatvpc": __version__, "base": base_data,
            "campaign": spec.model_dump(mode="json", by_alias=True, exclude=exclude)}
    if input_digests:  # absent for a campaign that reads no file: its hash is as it was
        data["inputs"] = dict(input_digests)
    text = json.dumps(data, sort_keys=True, default=str, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def reference_files(spec: CampaignSpec, templates: Mapping[str, dict[str, Any]]) -> list[Path]:
    """Every reference CSV the campaign's runs may read: the templates' (the base's, or one
    ``[set]`` names) and the values of a vary or grid ``reference.file``; relative paths as
    the runs resolve them (from the current folder)."""
    names: list[str] = []
    for data in templates.values():
        ref = data.get("reference")
        if isinstance(ref, dict) and isinstance(ref.get("file"), str):
            names.append(ref["file"])
    entries: list[VarySpec | GridSpec] = [*spec.vary, *spec.grid]
    for entry in entries:
        if entry.key == "reference.file":
            values = entry.choice if isinstance(entry, VarySpec) else entry.values
            names += [v for v in values or [] if isinstance(v, str) and v != UNSET]
    for case in spec.cases:
        value = flatten(case.overrides).get("reference.file")
        if isinstance(value, str) and value != UNSET:
            names.append(value)
    return list(dict.fromkeys(Path(n).absolute() for n in names))


def file_digest(path: Path) -> str:
    """The sha256 of a file the runs read (``"unreadable: ..."`` where it cannot be read:
    the runs then fail on it, and a file that appears later changes the hash)."""
    from flatvpc.sim.references import MAX_REFERENCE_BYTES

    try:
        return hashlib.sha256(read_bytes_bounded(path, MAX_REFERENCE_BYTES, "reference file")
                              ).hexdigest()
    except (ValueError, OSError) as exc:
        return f"unreadable: {_one_line(exc)[:200]}"


def from_data(data: Any, source: str, folder: Path | None = None, *,
              samples: int | None = None, inputs: tuple[Path, ...] = ()) -> Campaign:
    """Validate a parsed campaign table (from ``source``; ``folder``: where a base path is
    found, None for a shipped campaign) and every run it plans. ``samples`` overrides the
    file's (``--samples``)."""
    if samples is not None and isinstance(data, dict):
        data = {**data, "samples": samples}
    spec = _validate(data, source)
    base_source, base_data, base_inputs = _base(spec, source, folder)
    templates: dict[str, dict[str, Any]] = {}
    dump: dict[str, Any] = {}
    for controller in spec.controllers:
        try:
            templates[controller] = template = _template(spec, base_data, controller)
        except ValueError as exc:
            raise _error(source, str(exc), "cannot be set in the base scenario (no such table "
                         "or list element)") from None
        try:
            S.build(template, base_source)
        except S.ScenarioError as exc:
            key, message = _scenario_key(exc, base_source)
            culprits = [k for k in flatten(spec.overrides) if _related(k, key)]
            label = f"set.{culprits[0]}" if culprits else "base"
            raise _error(source, label, f"{base_source}: {key}: {message} (controller "
                         f"'{controller}')") from None
        if not dump:
            dump = S.ScenarioSpec.model_validate(template).model_dump()
    files = reference_files(spec, templates)
    digests = {str(f): file_digest(f) for f in files}
    read = (*inputs, *base_inputs)
    campaign = Campaign(spec, source, base_source, base_data, templates,
                        _entries(spec, source, dump), spec_hash(spec, base_data, digests),
                        (*read, *(f for f in files if f not in read)), digests)
    validate_runs(campaign)
    return campaign


def validation_sample(runs: int, limit: int | None = None) -> list[int]:
    """The indices of the runs built at load: all of them up to ``limit`` (default
    ``VALIDATE_ALL``); past it the first ``limit // 2`` and ``limit - limit // 2`` spread
    evenly over the rest (the last run included), in order."""
    limit = VALIDATE_ALL if limit is None else limit
    if runs <= limit:
        return list(range(runs))
    head = limit // 2
    spread = limit - head
    step = (runs - 1 - head) / max(spread - 1, 1)
    rest = {head + round(i * step) for i in range(spread)}
    return sorted({*range(head), *rest})


def validate_runs(campaign: Campaign) -> None:
    """Build the planned runs' scenarios once (a sample of ``VALIDATE_ALL`` of them past
    that many runs: see the module's notes); the first bad one is a ``CampaignError``
    naming the campaign key that set the offending value."""
    from flatvpc.report.campaign.runs import case_indices, run_at

    for index in sorted({*case_indices(campaign), *validation_sample(campaign.runs)}):
        run = run_at(campaign, index)
        if run.error is not None:  # "case.i.set.KEY: message"
            label, _, message = run.error.partition(": ")
            raise _error(campaign.source, label, f"run {run.run_id}: {message}")
        try:
            S.build(run.scenario, run.source)
        except S.ScenarioError as exc:
            raise _run_error(campaign, run, exc) from None


def _show(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:.6g}"
    return "unset" if value is None else str(value)


def _run_error(campaign: Campaign, run: RunSpec, exc: S.ScenarioError) -> CampaignError:
    key, message = _scenario_key(exc, run.source)
    for i, case in enumerate(campaign.spec.cases):
        if run.cases.get(case.group) != case.name:
            continue
        for k in case.set_keys():
            if _related(k, key):
                return _error(campaign.source, f"case.{i}.set.{k}", f"run {run.run_id} (case "
                              f"'{case.name}'): {key}: {message}")
    culprits = [e for e in campaign.entries if _related(e.key, key)]
    shown = culprits or list(campaign.entries)
    label = shown[0].label if shown else "base"
    values = ", ".join(f"{e.key} = {_show(run.values[e.key])}" for e in shown[:4])
    return _error(campaign.source, label, f"run {run.run_id} ({values or 'no varied value'}): "
                  f"{key}: {message}")


def load_campaign(name_or_path: str | os.PathLike[str], *, samples: int | None = None) -> Campaign:
    """Load a campaign file, or a shipped campaign when ``name_or_path`` is exactly one of
    the names ``shipped_campaigns()`` lists and no such file exists. ``samples`` overrides
    the file's number of draws. Every problem is a one-line ``CampaignError``
    ``file: key: message``."""
    if not isinstance(name_or_path, str | os.PathLike):
        raise TypeError(f"name_or_path must be a str or a path, got {type(name_or_path).__name__}")
    name = os.fspath(name_or_path)
    if name in shipped_campaigns() and not os.path.isfile(name):
        text = _campaigns_dir().joinpath(f"{name}.toml").read_text(encoding="utf-8")
        return from_data(_toml(text, f"{name}.toml"), f"{name}.toml", None, samples=samples)
    path = Path(name)
    try:
        text = _read(path, "campaign file")
    except ValueError as exc:
        known = ", ".join(shipped_campaigns())
        hint = f" (shipped campaigns: {known})" if not path.exists() and known else ""
        raise CampaignError(_one_line(f"{exc}{hint}")) from None
    return from_data(_toml(text, str(path)), str(path), path.parent, samples=samples,
                     inputs=(path,))
