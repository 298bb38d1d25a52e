"""Argument checks shared by the public constructors (``Intrinsics``, ``VPCConfig``, ...).

A value of the wrong type raises ``TypeError`` and one out of range ``ValueError``; both
messages name the parameter. ``bool`` (a subclass of ``int``) and ``str`` are never numbers
here; numpy integers and floats are accepted and returned as plain Python numbers.
"""

from __future__ import annotations

import math
import numbers
import types
import typing
from typing import Any, Literal, TypeVar, overload

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_T = TypeVar("_T")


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


def _short_repr(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


@overload
def check_instance(name: str, value: Any, cls: type[_T], *,
                   allow_none: Literal[False] = False) -> _T: ...


@overload
def check_instance(name: str, value: Any, cls: type[_T], *,
                   allow_none: Literal[True]) -> _T | None: ...


@overload
def check_instance(name: str, value: Any, cls: types.UnionType | tuple[type, ...], *,
                   allow_none: bool = False) -> Any: ...


def check_instance(name: str, value: Any, cls: type | types.UnionType | tuple[type, ...], *,
                   allow_none: bool = False) -> Any:
    """``value`` itself if it is an instance of ``cls`` (a class, a ``X | Y`` union or a
    tuple of classes; or ``None`` with ``allow_none``), else a ``TypeError`` naming ``name``
    and the expected and given types."""
    if (allow_none and value is None) or isinstance(value, cls):
        return value
    classes = (cls if isinstance(cls, tuple) else typing.get_args(cls)
               if isinstance(cls, types.UnionType) else (cls,))
    expected = " or ".join(dict.fromkeys(c.__name__ for c in classes))
    expected += " or None" if allow_none else ""
    article = "an" if expected[0].lower() in "aeiou" else "a"
    raise TypeError(f"{name} must be {article} {expected}, got {_type_name(value)} "
                    f"{_short_repr(value)}")


def _shape_text(shape: tuple[Any, ...]) -> str:
    dims = ["..." if d is Ellipsis else "n" if d is None else str(d) for d in shape]
    return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


def _shape_ok(actual: tuple[int, ...], shape: tuple[Any, ...]) -> bool:
    if shape[:1] == (Ellipsis,):
        shape = shape[1:]
        if len(actual) < len(shape):
            return False
        actual = actual[len(actual) - len(shape):] if shape else ()
    if len(actual) != len(shape):
        return False
    if None not in shape:
        return actual == shape
    return all(d is None or d == a for a, d in zip(actual, shape, strict=True))


def _all_finite(arr: FloatArray) -> bool:
    if arr.size <= 32:  # a Python loop is faster than numpy's for the small arrays here
        return all(map(math.isfinite, arr.ravel().tolist()))
    return bool(np.isfinite(arr).all())


def _not_real(name: str, value: Any, dtype: np.dtype[Any] | None = None) -> TypeError:
    of = "" if dtype is None else f" of dtype {dtype}"
    return TypeError(f"{name} must be an array of real numbers, got {_type_name(value)}{of} "
                     f"{_short_repr(value)}")


def _real_array(name: str, value: Any) -> FloatArray:
    """``value`` as a new float64 array; bool, str, None, complex and objects that are not
    real numbers raise a ``TypeError`` naming ``name``, a ragged nesting a ``ValueError``."""
    if type(value) is np.ndarray and value.dtype.kind in "iuf":  # the fast path
        return value.astype(np.float64)
    if value is None or isinstance(value, str | bytes | bool | np.bool_ | dict | set):
        raise _not_real(name, value)
    try:
        raw = np.asarray(value)
    except ValueError:
        raise ValueError(f"{name} must be a regular array of real numbers (no ragged "
                         f"nesting), got {_short_repr(value)}") from None
    except TypeError:
        raise _not_real(name, value) from None
    if raw.dtype.kind == "O":
        if not all(isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_)
                   for v in raw.reshape(-1)):
            raise _not_real(name, value)
    elif raw.dtype.kind not in "iuf":
        raise _not_real(name, value, raw.dtype)
    try:
        return np.array(raw, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise _not_real(name, value) from None


def check_array(name: str, value: Any, shape: tuple[Any, ...] | None = None, *,
                size: int | None = None, finite: bool = True,
                allow_inf: bool = False) -> FloatArray:
    """``value`` as a new float64 array, checked: a ``TypeError`` for bool, str, None,
    complex, dicts or objects that are not real numbers, a ``ValueError`` for a ragged
    nesting, a wrong shape or non-finite entries; both messages name ``name``.

    ``shape``: the expected shape, ``None`` entries match any length and a leading
    ``...`` any number of leading dimensions, e.g. ``(..., 2)`` or ``(None, 2)``;
    ``size``: instead, the number of entries (any shape), the array returned flat.
    ``finite``: NaN and infinities are refused (only NaN with ``allow_inf``).
    """
    arr = _real_array(name, value)
    if size is not None:
        if arr.size != size:
            raise ValueError(f"{name} must have {size} entries, got shape {arr.shape}")
        arr = arr.reshape(-1)
    if shape is not None and not _shape_ok(arr.shape, shape):
        raise ValueError(f"{name} must have shape {_shape_text(shape)}, got shape {arr.shape}")
    ok = not finite or (not np.isnan(arr).any() if allow_inf else _all_finite(arr))
    if not ok:
        what = "must not contain NaN" if allow_inf else "must be finite"
        raise ValueError(f"{name} {what}, got {_short_repr(arr.tolist())}")
    return arr
