"""What the command modules share: the user-error type (one line, exit code 2), the
input files of a scenario."""

from __future__ import annotations

import os
from datetime import datetime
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


def load_scenario(arg: str, max_steps: int) -> tuple[Scenario, str]:
    """The scenario ``arg`` names, read as ``sim.scenario.load`` reads it (a shipped name
    unless a file of that name exists), and the exact TOML text that was parsed: the
    output folder keeps it as ``scenario.toml``, so that the run can be told and repeated
    even after the file was edited."""
    from flatvpc.sim import scenario as S

    if arg in S.shipped() and not os.path.isfile(arg):
        text, source, base = S.shipped_text(arg), f"{arg}.toml", None
    else:
        path = Path(arg)
        text, source, base = S._read_text(path), str(path), path.parent
    return S.parse(text, source, base, max_steps=max_steps), text


def _taken(folder: Path) -> bool:
    """A name in use: a file or folder, or the temporary folder of a run writing it now."""
    return (folder.exists() or folder.is_symlink()
            or any(folder.parent.glob(f".{folder.name}.partial-*")))


def default_out(root: Path, parts: tuple[str, ...], now: datetime | None = None) -> Path:
    """The default output folder of a command: ``root/<parts>-<YYYYmmdd-HHMMSS>``, with
    ``-2``, ``-3``... where that is taken, so that a second run (another controller, the
    same one again) never collides with the first. ``--out`` names its folder exactly."""
    stamp = (now if now is not None else datetime.now()).strftime("%Y%m%d-%H%M%S")
    base = "-".join((*parts, stamp))
    folder, n = root / base, 2
    while _taken(folder):
        folder, n = root / f"{base}-{n}", n + 1
    return folder


def check_mcap_profile(profile: str, mcap: bool) -> None:
    """``--mcap-profile`` names the form of ``run.mcap``: without ``--mcap`` it would be
    ignored, so another profile than the default is refused."""
    if profile != "foxglove" and not mcap:
        raise UserError(f"--mcap-profile {profile} needs --mcap (it is the form of run.mcap)")
