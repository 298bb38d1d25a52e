"""Argument checks shared by the public constructors (``Intrinsics``, ``VPCConfig``, ...).

A value of the wrong type raises ``TypeError`` and one out of range ``ValueError``; both
messages name the parameter. ``bool`` (a subclass of ``int``) and ``str`` are never numbers
here; numpy integers and floats are accepted and returned as plain Python numbers.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np


def _type_name(value: Any) -> str:
    return type(value).__name__


def check_int(name: str, value: Any, min_value: int | None = None,
              max_value: int | None = None) -> int:
    """``value`` as an ``int`` (Python or numpy integer, not bool) within the bounds."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {_type_name(value)} {value!r}")
    out = int(value)
    if min_value is not None and out < min_value:
        raise ValueError(f"{name} must be >= {min_value}, got {out}")
    if max_value is not None and out > max_value:
        raise ValueError(f"{name} must be <= {max_value}, got {out}")
    return out


def check_real(name: str, value: Any, min_value: float | None = None,
               max_value: float | None = None, *, strict_min: bool = False,
               finite: bool = True) -> float:
    """``value`` as a ``float`` (Python or numpy real, not bool or str) within the bounds.

    ``strict_min``: the lower bound is excluded (``value > min_value``); ``finite``: NaN and
    infinities are refused (NaN always is when a bound is given).
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {_type_name(value)} {value!r}")
    out = float(value)
    if finite and not math.isfinite(out):
        raise ValueError(f"{name} must be finite, got {out}")
    if math.isnan(out) and (min_value is not None or max_value is not None):
        raise ValueError(f"{name} must be a number, got nan")
    if min_value is not None:
        if strict_min and not out > min_value:
            raise ValueError(f"{name} must be > {min_value}, got {out}")
        if not strict_min and not out >= min_value:
            raise ValueError(f"{name} must be >= {min_value}, got {out}")
    if max_value is not None and not out <= max_value:
        raise ValueError(f"{name} must be <= {max_value}, got {out}")
    return out


def check_optional_real(name: str, value: Any, min_value: float | None = None,
                        max_value: float | None = None, *,
                        strict_min: bool = False) -> float | None:
    """``None``, or ``check_real`` of ``value`` (finite)."""
    if value is None:
        return None
    return check_real(name, value, min_value, max_value, strict_min=strict_min)
