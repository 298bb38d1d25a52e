"""What the command modules share: the user-error type (one line, exit code 2)."""

from __future__ import annotations


class UserError(Exception):
    """A mistake in what the user asked for: reported in one line, exit code 2."""
