"""Validators used at the public boundary: convert to float64 and raise a named error."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import InvalidInputError


def _fmt(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def as_array(
    name: str,
    value: Any,
    shape: tuple[int | None, ...],
    error: type[InvalidInputError] = InvalidInputError,
    finite: bool = True,
) -> np.ndarray:
    """Return ``value`` as a float64 array of ``shape`` (``None`` = any size), or raise ``error``.

    The message names the field, the expected shape and the bad value.
    """
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise error(f"{name} must be numeric with shape {_shape_text(shape)}, got {_fmt(value)}") from None
    if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        raise error(f"{name} must have shape {_shape_text(shape)}, got shape {array.shape}: {_fmt(value)}")
    if finite and not np.all(np.isfinite(array)):
        raise error(f"{name} must be finite, got {_fmt(value)}")
    return array


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def as_float(
    name: str,
    value: Any,
    error: type[InvalidInputError] = InvalidInputError,
    *,
    positive: bool = False,
    nonnegative: bool = False,
    low: float | None = None,
    high: float | None = None,
) -> float:
    """Return ``value`` as a finite float satisfying the given bounds, or raise ``error`` naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise error(f"{name} must be a real number, got {_fmt(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise error(f"{name} must be finite, got {_fmt(value)}")
    if positive and not number > 0.0:
        raise error(f"{name} must be > 0, got {_fmt(value)}")
    if nonnegative and not number >= 0.0:
        raise error(f"{name} must be >= 0, got {_fmt(value)}")
    if low is not None and number < low:
        raise error(f"{name} must be >= {low}, got {_fmt(value)}")
    if high is not None and number > high:
        raise error(f"{name} must be <= {high}, got {_fmt(value)}")
    return number


def as_int(name: str, value: Any, error: type[InvalidInputError] = InvalidInputError, *, low: int | None = None) -> int:
    """Return ``value`` as an int (no bools, no fractional floats) ``>= low``, or raise ``error``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise error(f"{name} must be an integer, got {_fmt(value)}")
    number = int(value)
    if low is not None and number < low:
        raise error(f"{name} must be >= {low}, got {_fmt(value)}")
    return number


_NEEDLE_FIELDS = ("max_curvature", "radius", "needle_radius", "spin_length")


def strict_options(cls):
    """Class decorator for option dataclasses: an unknown keyword raises
    :class:`~needle_opt.errors.UnknownOptionError` naming it and the allowed ones."""
    import dataclasses
    import difflib
    import functools

    from .errors import UnknownOptionError

    init = cls.__init__
    allowed = [f.name for f in dataclasses.fields(cls) if f.init]

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        unknown = [k for k in kwargs if k not in allowed]
        if unknown:
            hints = {k: difflib.get_close_matches(k, allowed, n=1) for k in unknown}
            text = ", ".join(f"{k!r}" + (f" (did you mean {h[0]!r}?)" if h else "") for k, h in hints.items())
            needle = [k for k in unknown if k in _NEEDLE_FIELDS]
            where = f" ({', '.join(needle)}: the needle's parameters live in needle_opt.Needle)" if needle else ""
            raise UnknownOptionError(f"{cls.__name__} has no option {text}{where}; options are: {', '.join(allowed)}")
        init(self, *args, **kwargs)

    cls.__init__ = __init__
    return cls
