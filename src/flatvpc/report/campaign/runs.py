"""A campaign's runs: what each one is (``RunSpec``, plain data), and how one runs
(``execute``, a pure top-level function that any executor ships to its workers).

Determinism: draw ``d`` takes its values from a numpy Generator seeded with
``SeedSequence([campaign.seed, d])``, so the draws do not depend on how many there are, nor
on which worker makes them. The runs are the draws crossed with the cases (one of each
group), crossed with the grid, crossed with the controllers, indexed in that order
(``index = ((d * K + k) * G + g) * C + c``): raising ``samples`` only adds runs at the
end. A run's seed derives from the campaign's seed and the run's
index through its scenario (``index // C``): the controllers compared on one drawn
scenario see the same noise (a paired comparison).
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flatvpc.report.campaign.spec import UNSET, Campaign, CaseSpec, assign, column_name, flatten
from flatvpc.report.metrics import metrics
from flatvpc.sim import scenario as S
from flatvpc.sim.runner import simulate

#: The spawn key of the runs' seeds (the draws use none: their streams never coincide).
RUN_SEED_KEY = 1
#: The most characters of a run's error kept in its row.
ERROR_CHARS = 400
#: Keys of ``metrics.json`` not kept as metric columns: the row has them already
#: (``controller``), as ``status`` (``ending``) and ``error``, or they name the base
#: scenario (``scenario``, the same for every run).
NOT_METRICS = ("scenario", "controller", "ending", "error")


@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign, as plain data (picklable, built where it runs).

    ``run_id``: ``f"{index:06d}-{controller}"``, the same every time the campaign is
    planned; ``draw``: the Monte-Carlo draw; ``values``: dotted key -> the value set (None
    where ``"unset"``; a list for a list-valued key); ``scenario``: the scenario's TOML data
    (values set, ``controller.model`` and ``seed`` set); ``source``: the base scenario's
    name, for the messages; ``cases``: case group -> the name of the run's case;
    ``error``: why the run's data could not be made (a case's key that the data cannot
    hold), None for a run that can be built.
    """

    run_id: str
    index: int
    draw: int
    controller: str
    seed: int
    values: dict[str, Any]
    scenario: dict[str, Any]
    source: str
    cases: dict[str, str] = field(default_factory=dict)
    error: str | None = None


def run_seed(campaign_seed: int, scenario_index: int) -> int:
    """The seed of the runs of scenario ``scenario_index`` (a draw and a grid point)."""
    ss = np.random.SeedSequence([campaign_seed, scenario_index], spawn_key=(RUN_SEED_KEY,))
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def draw_values(campaign: Campaign, draw: int) -> dict[str, Any]:
    """The values of the vary entries for draw ``draw`` (``UNSET`` kept as such)."""
    rng = np.random.default_rng(np.random.SeedSequence([campaign.seed, draw]))
    out: dict[str, Any] = {}
    for spec, entry in zip(campaign.spec.vary, campaign.entries, strict=False):
        pairs = spec.pairs()
        if pairs is None:
            choice = spec.choice
            assert choice is not None
            out[spec.key] = copy.deepcopy(choice[int(rng.integers(len(choice)))])
            continue
        law = rng.uniform if spec.law == "uniform" else rng.normal
        if entry.width is None:
            out[spec.key] = float(law(pairs[0][0], pairs[0][1]))
        else:
            per = pairs if len(pairs) == entry.width else pairs * entry.width
            out[spec.key] = [float(law(a, b)) for a, b in per]
    return out


def _recorded(value: Any, width: int | None) -> Any:
    """A value as the run records it: None for ``UNSET`` (one per component)."""
    if value == UNSET:
        return None if width is None else [None] * width
    return value


def _grid_point(campaign: Campaign, g: int) -> tuple[Any, ...]:
    """The grid values of grid point ``g``, in ``itertools.product``'s order (the last key
    varies fastest)."""
    point: list[Any] = []
    for spec in reversed(campaign.spec.grid):
        g, k = divmod(g, len(spec.values))
        point.append(spec.values[k])
    return tuple(reversed(point))


def _grid_points(campaign: Campaign) -> int:
    return math.prod(len(g.values) for g in campaign.spec.grid)


def _case_points(campaign: Campaign) -> int:
    return math.prod(len(c) for c in campaign.groups.values())


def _points(campaign: Campaign) -> int:
    """Scenarios per draw: the case points times the grid points."""
    return _case_points(campaign) * _grid_points(campaign)


def _case_point(campaign: Campaign, k: int) -> tuple[CaseSpec, ...]:
    """The cases of case point ``k``, one per group in order (the last group fastest)."""
    point: list[CaseSpec] = []
    for cases in reversed(campaign.groups.values()):
        k, i = divmod(k, len(cases))
        point.append(cases[i])
    return tuple(reversed(point))


def case_indices(campaign: Campaign) -> list[int]:
    """For every case, the index of the first run that has it (draw 0, the other groups at
    their first case, the first grid point and controller): what the load builds so that
    every case is built once."""
    out: list[int] = []
    stride = _grid_points(campaign) * len(campaign.controllers)
    groups = list(campaign.groups.values())
    for j, cases in enumerate(groups):
        inner = math.prod(len(c) for c in groups[j + 1:])
        out += [i * inner * stride for i in range(len(cases))]
    return sorted(set(out))


def _runs_of(campaign: Campaign, draw: int, drawn: dict[str, Any], g: int,
             controllers: range | list[int]) -> Iterator[RunSpec]:
    """The runs of draw ``draw`` (its values ``drawn``) at grid point ``g``, for the
    controllers of those positions."""
    grid = campaign.spec.grid
    k, grid_index = divmod(g, _grid_points(campaign))
    cases = _case_point(campaign, k)
    point = _grid_point(campaign, grid_index)
    widths = {e.key: e.width for e in campaign.entries}
    names = campaign.controllers
    values = {**drawn, **{spec.key: v for spec, v in zip(grid, point, strict=True)}}
    scenario_index = draw * _points(campaign) + g
    seed = run_seed(campaign.seed, scenario_index)
    recorded = {k: _recorded(v, widths[k]) for k, v in values.items()}
    names_of_cases = {case.group: case.name for case in cases}
    for c in controllers:
        controller = names[c]
        data = copy.deepcopy(campaign.templates[controller])
        error = _apply_cases(data, cases, campaign.spec.cases)
        for key, value in values.items():
            assign(data, key, copy.deepcopy(value))
        data["seed"] = seed
        index = scenario_index * len(names) + c
        yield RunSpec(f"{index:06d}-{controller}", index, draw, controller, seed,
                      copy.deepcopy(recorded), data, campaign.base_source, dict(names_of_cases),
                      error)


def _apply_cases(data: dict[str, Any], cases: tuple[CaseSpec, ...],
                 listed: list[CaseSpec]) -> str | None:
    """Set the cases' keys in a run's data, in group order; returns why one could not be
    set (a list element past the end of its list, a key inside a value) as
    ``"case.I.set.KEY: message"`` (``I``: its place in ``listed``), None if all were."""
    for case in cases:
        for key, value in flatten(case.overrides).items():
            try:
                assign(data, key, copy.deepcopy(value))
            except KeyError:
                return (f"case.{listed.index(case)}.set.{key}: case '{case.name}' (group "
                        f"'{case.group}') cannot be set in the base scenario (no such table "
                        "or list element)")
    return None


def iter_plan(campaign: Campaign) -> Iterator[RunSpec]:
    """Every run of the campaign, in index order, made as they are consumed (a campaign of
    10^6 runs is never held whole)."""
    controllers = range(len(campaign.controllers))
    for draw in range(campaign.samples):
        drawn = draw_values(campaign, draw)
        for g in range(_points(campaign)):
            yield from _runs_of(campaign, draw, drawn, g, controllers)


def plan(campaign: Campaign) -> list[RunSpec]:
    """Every run of the campaign, in index order."""
    return list(iter_plan(campaign))


def run_at(campaign: Campaign, index: int) -> RunSpec:
    """Run ``index`` of the plan alone (``plan(campaign)[index]``, without the others)."""
    if not 0 <= index < campaign.runs:
        raise IndexError(f"run {index} is not in a plan of {campaign.runs}")
    scenario_index, c = divmod(index, len(campaign.controllers))
    draw, g = divmod(scenario_index, _points(campaign))
    return next(_runs_of(campaign, draw, draw_values(campaign, draw), g, [c]))


def parse_run_id(run_id: str) -> int | None:
    """The index of a run id ``f"{index:06d}-{controller}"`` (None: not one)."""
    head, sep, _ = run_id.partition("-")
    return int(head) if sep and head.isdigit() else None


def _columns(values: dict[str, Any]) -> dict[str, Any]:
    """Varied values as columns (``column_name``): a list-valued key split into
    ``key_0``, ``key_1``..."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, list):
            out.update({column_name(key, i): v for i, v in enumerate(value)})
        else:
            out[column_name(key)] = value
    return out


def _flat(m: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``metrics.json`` as columns, nested keys joined with ``_`` (``solve_ms_median``)."""
    out: dict[str, Any] = {}
    for k, v in m.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}_"))
        else:
            out[f"{prefix}{k}"] = v.item() if isinstance(v, np.generic) else v
    return out


def _one_line(text: object) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= ERROR_CHARS else line[:ERROR_CHARS] + " ..."


def identity(run: RunSpec) -> dict[str, Any]:
    """The identity and varied-value columns of a run's row."""
    return {"run_id": run.run_id, "index": run.index, "draw": run.draw,
            "controller": run.controller, "seed": run.seed, **run.cases, **_columns(run.values)}


def failed_row(run: RunSpec, error: object, wall_s: float = 0.0) -> dict[str, Any]:
    """The row of a run that could not run (an executor uses it for a run its worker did
    not return): no metric, status ``failed``, the error in one line."""
    return {**identity(run), "status": "failed", "error": _one_line(error) or "failed",
            "wall_s": float(wall_s)}


def execute(run: RunSpec) -> dict[str, Any]:
    """Build the run's scenario here, simulate it with the run's seed and return its row:
    identity, varied values, every metric of ``metrics.json`` flattened with ``_``
    (``violations_forbidden``, ``solve_ms_median``), the ``step`` that ran (``compiled`` or
    ``pure Python``), ``status`` (``completed``, ``fault``:
    the run ended early, or ``failed``: it could not run), ``error`` (None or one line) and
    ``wall_s``. Never raises for a bad run (interruptions still propagate)."""
    t0 = time.perf_counter()
    if run.error is not None:
        return failed_row(run, run.error)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            scenario = S.build(run.scenario, run.source)
            log = simulate(scenario, run.seed)
            m = metrics(log, scenario.config, scenario.spec.name, scenario.config.model.name,
                        scenario.spec.transient_s, scenario.spec.measurement.noise_px,
                        scenario.forbidden)
    except Exception as exc:
        message = str(exc) if isinstance(exc, S.ScenarioError) else f"{type(exc).__name__}: {exc}"
        return failed_row(run, message, time.perf_counter() - t0)
    flat = {k: v for k, v in _flat(m).items() if k not in NOT_METRICS}
    completed = m.get("ending") == "completed"
    error = m.get("error")
    return {**identity(run), **flat, "step": log.step,
            "status": "completed" if completed else "fault",
            "error": None if completed else _one_line(error or "ended early"),
            "wall_s": time.perf_counter() - t0}

