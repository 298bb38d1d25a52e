"""What the command modules share: the user-error type (one line, exit code 2), the
input files of a scenario."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from flatvpc.sim.scenario import Scenario


class UserError(Exception):
    """A mistake in what the user asked for: reported in one line, exit code 2."""


def scenario_inputs(arg: str, scenario: Scenario) -> tuple[Path, ...]:
    """The files a scenario was read from: the TOML file and its reference CSV, if any."""
    path = Path(arg)
    if not path.is_file():
        return ()  # a shipped scenario
    files = [path]
    ref = scenario.spec.reference
    if ref.kind == "csv" and ref.file:
        csv_path = Path(ref.file)
        files.append(csv_path if csv_path.is_absolute() else path.parent / csv_path)
    return tuple(files)
