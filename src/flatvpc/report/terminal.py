"""Tables on the terminal, through rich.

The commands keep one form of each table, markdown (``table1.md``, the docs, the tests);
``print_table`` shows it with rich: aligned, with lines, on a terminal; as a markdown table
(still aligned) when the output is a pipe or a file, so that it pastes into an issue.
"""

from __future__ import annotations

import re
import sys
from typing import TextIO

#: A number alone in a cell (right-aligned): ``12``, ``-0.048``, ``1.2e-05``, ``12 x 3``.
_NUMBER = re.compile(r"[-+]?(\d+(\.\d*)?|\.\d+)([eE][-+]?\d+)?( x \d+)?")


def notes(markdown: str) -> list[str]:
    """The lines of ``markdown`` that are not table rows (notes under the table)."""
    return [line.strip() for line in markdown.strip().splitlines()
            if line.strip() and not line.strip().startswith("|")]


def cells(markdown: str) -> tuple[list[str], list[list[str]]]:
    """The header and the rows of a markdown table (its ``|---|`` line skipped; lines that
    are not rows, the notes under it, left out)."""
    lines = [line.strip() for line in markdown.strip().splitlines()
             if line.strip().startswith("|")]
    split = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    if not split:
        return [], []
    body = [row for row in split[1:] if not all(set(c) <= set("-:") and c for c in row)]
    return split[0], body


def print_table(markdown: str, title: str | None = None, file: TextIO | None = None) -> None:
    """Print the markdown table ``markdown`` through rich (see the module's docstring);
    numeric columns right-aligned."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    header, rows = cells(markdown)
    console = Console(file=file, highlight=False)
    terminal = console.is_terminal
    table = Table(title=title if terminal else None, title_justify="left",
                  box=box.ROUNDED if terminal else box.MARKDOWN)
    for i, name in enumerate(header):
        numeric = bool(rows) and all(_NUMBER.fullmatch(r[i]) for r in rows if i < len(r))
        table.add_column(name, justify="right" if numeric else "left")
    for row in rows:
        table.add_row(*row)
    if terminal:
        console.print(table)
        for note in notes(markdown):
            console.print(note)
        return
    # a pipe or a file: never wrapped at 80 columns, no padding after the lines
    plain = Console(width=10_000, no_color=True, highlight=False)
    with plain.capture() as captured:
        plain.print(table)
    lines = [line.rstrip() for line in captured.get().splitlines() if line.strip()]
    out = file if file is not None else sys.stdout
    out.write("".join(f"{line}\n" for line in ([title] if title else []) + lines
                      + notes(markdown)))
