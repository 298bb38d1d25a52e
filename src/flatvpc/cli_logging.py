"""The command line's ``logging``: ``-v`` for more, ``--quiet`` for less.

flatvpc's own lines that a user must read (errors, warnings, the outputs written) are
printed; what only helps to look closer (a note on an expected fallback, the viewer SDK's
log, which a closed browser tab makes an ERROR) goes through ``logging`` under the
``flatvpc`` logger, so that a command is quiet by default and tells more when asked:

* default: warnings and errors;
* ``-v``: flatvpc's notes and debug records too; ``-vv``: every library's as well;
* ``--quiet``: errors only (and no progress bar).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import ClassVar, TextIO

#: The logger every flatvpc module logs under (``logging.getLogger("flatvpc.<part>")``).
LOGGER = "flatvpc"


def levels(verbose: int, quiet: bool) -> tuple[int, int]:
    """(flatvpc's level, every other library's) for ``-v`` given ``verbose`` times and
    ``--quiet``; ``--quiet`` wins."""
    if quiet:
        return logging.ERROR, logging.ERROR
    if verbose <= 0:
        return logging.WARNING, logging.WARNING
    return logging.DEBUG, (logging.WARNING if verbose == 1 else logging.DEBUG)


class _Stderr(logging.StreamHandler[TextIO]):
    """A handler writing to whatever ``sys.stderr`` is when a record comes (a test's
    capture, a redirection made after the start)."""

    def __init__(self) -> None:
        super().__init__()
        self.setFormatter(_Lines())

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, _value: TextIO) -> None:
        pass


class _Lines(logging.Formatter):
    """``flatvpc: note: ...`` (INFO), ``flatvpc: warning: ...``; another library's records
    say whose they are."""

    WORDS: ClassVar[dict[int, str]] = {
        logging.DEBUG: "debug", logging.INFO: "note", logging.WARNING: "warning",
        logging.ERROR: "error", logging.CRITICAL: "error"}

    def format(self, record: logging.LogRecord) -> str:
        word = self.WORDS.get(record.levelno, record.levelname.lower())
        ours = record.name == LOGGER or record.name.startswith(LOGGER + ".")
        who = "" if ours else f"{record.name}: "
        return f"flatvpc: {word}: {who}{record.getMessage()}"


@contextmanager
def configured(verbose: int, quiet: bool) -> Iterator[None]:
    """The levels of ``levels`` and one stderr handler on the root logger while a command
    runs; put back as they were after it (a test calling ``main`` many times leaves no
    handlers behind)."""
    ours, others = levels(verbose, quiet)
    root, flatvpc = logging.getLogger(), logging.getLogger(LOGGER)
    saved = (root.level, flatvpc.level)
    handler = _Stderr()
    root.addHandler(handler)
    root.setLevel(others)
    flatvpc.setLevel(ours)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(saved[0])
        flatvpc.setLevel(saved[1])
