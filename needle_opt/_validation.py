"""Validators used at the public boundary: convert to float64 and raise a named error."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from needle_opt.errors import InvalidInputError


#: Largest magnitude (mm, rad, 1/mm) any array entry may have at the public boundary: 1 km. Larger
#: finite values are typing mistakes that would overflow squared distances, not anatomy.
MAX_COORDINATE = 1e6

_REAL_TYPES = (int, float, np.integer, np.floating)
_SMALL = 16  # arrays up to this size are checked on floats (cheaper than numpy calls)


def _fmt(value: Any) -> str:
    """A one-line, at most 80-character rendering of a bad value for an error message."""
    if isinstance(value, np.bool_):
        return f"numpy.bool {bool(value)}"  # "must be a bool, got True" would puzzle
    if isinstance(value, np.generic):
        value = value.item()
    elif isinstance(value, np.ndarray) and value.size <= 24:
        value = value.tolist()
    text = " ".join(repr(value).split())  # numpy reprs span lines; messages are one line
    return text if len(text) <= 80 else text[:77] + "..."


def _non_real(value: Any) -> Any:
    """The first entry of ``value`` that is not a real number (bools, strings, complex, None), or
    ``None`` when all are real. numpy would turn ``True`` into 1.0 and ``"1"`` into 1.0 silently."""
    if isinstance(value, np.ndarray) and value.dtype.kind in "iuf":
        return None
    if isinstance(value, (str, bytes)):
        return value
    if isinstance(value, np.ndarray) and value.dtype.kind != "O":
        return value.flat[0] if value.size else None
    entries = np.asarray(value, dtype=object)  # keeps Python objects as they are (ragged input raises)
    for entry in entries.flat:
        if isinstance(entry, (bool, np.bool_)) or not isinstance(entry, _REAL_TYPES):
            return entry
    return None


def as_array(
    name: str,
    value: Any,
    shape: tuple[int | None, ...],
    error: type[InvalidInputError] = InvalidInputError,
    finite: bool = True,
    limit: float | None = MAX_COORDINATE,
) -> np.ndarray:
    """Return ``value`` as a new float64 array of ``shape`` (``None`` = any size), or raise ``error``.

    Entries must be real numbers: booleans, strings, complex numbers and ``None`` are refused (as
    :func:`as_float` refuses them), never silently converted. With ``finite`` the entries must be
    finite and, unless ``limit`` is ``None``, at most ``limit`` in magnitude (default
    :data:`MAX_COORDINATE`). The message names the field, the expected shape and the bad value.
    """
    if type(value) is np.ndarray and value.dtype == np.float64 and value.size <= _SMALL and value.ndim == len(shape) \
            and all(s is None or s == a for s, a in zip(shape, value.shape)):
        # a small float array (a measured position, a pose's vector: every step of the loop): the
        # same checks on floats; anything they do not pass takes the full path below for its message
        entries = value.ravel().tolist()
        if not finite or (all(-limit <= v <= limit for v in entries) if limit is not None else all(math.isfinite(v) for v in entries)):
            return np.array(value, dtype=np.float64)
    try:
        bad = _non_real(value)
    except (TypeError, ValueError):
        raise error(f"{name} must be numeric with shape {_shape_text(shape)}, got {_fmt(value)}") from None
    if bad is not None or (isinstance(value, np.ndarray) and value.dtype.kind not in "iufO"):
        what = f" ({_fmt(bad)} is a {type(bad).__name__})" if bad is not None and bad is not value else ""
        raise error(f"{name} must be numeric (real numbers, no booleans, strings or complex) with shape {_shape_text(shape)}, got {_fmt(value)}{what}")
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise error(f"{name} must be numeric with shape {_shape_text(shape)}, got {_fmt(value)}") from None
    if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        raise error(f"{name} must have shape {_shape_text(shape)}, got shape {array.shape}: {_fmt(value)}")
    if finite and not np.all(np.isfinite(array)):
        raise error(f"{name} must be finite, got {_fmt(value)}")
    if finite and limit is not None and array.size and float(np.max(np.abs(array))) > limit:
        raise error(f"{name} entries must be within +-{limit:g}, got {_fmt(value)}")
    return array


def as_points(name: str, value: Any, error: type[InvalidInputError] = InvalidInputError) -> np.ndarray:
    """``value`` as a float array of points, shape (..., 3), or ``error`` naming ``name``
    (booleans, strings and complex numbers are refused, not converted; no copy for float arrays)."""
    try:
        if _non_real(value) is not None:
            raise ValueError
        p = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise error(f"{name} must be numeric with shape (..., 3), got {_fmt(value)}") from None
    if p.shape[-1:] != (3,):
        raise error(f"{name} must have shape (..., 3), got {p.shape}")
    return p


def frozen(array: np.ndarray, dtype: Any = np.float64) -> np.ndarray:
    """A read-only view of a private copy of ``array``: ``setflags(write=True)`` on it raises,
    because its base is read-only too (a plain read-only array can simply be made writable again)."""
    base = np.array(array, dtype=dtype)
    base.setflags(write=False)
    return base.view()


class FrozenState:
    """Mixin for immutable value objects: ``pickle`` and ``copy.deepcopy`` keep their read-only
    arrays read-only (by default both rebuild arrays writable) and leave out the attributes named
    in ``_transient`` (caches such as fcl objects, which cannot be pickled and are rebuilt on use)."""

    _transient: tuple[str, ...] = ()

    def __reduce__(self):
        state = {key: value for key, value in self.__dict__.items() if key not in self._transient}
        read_only = tuple(key for key, value in state.items() if isinstance(value, np.ndarray) and not value.flags.writeable)
        return (_rebuild_frozen_state, (type(self), state, read_only))


def _rebuild_frozen_state(cls: type, state: dict, read_only: tuple[str, ...]) -> Any:
    obj = object.__new__(cls)
    for key, value in state.items():
        object.__setattr__(obj, key, frozen(value, value.dtype) if key in read_only else value)
    return obj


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
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, _REAL_TYPES):
        raise error(f"{name} must be a real number, got {_fmt(value)}")
    try:
        number = float(value)
    except OverflowError:  # a Python int beyond the float range
        raise error(f"{name} must be finite, got {_fmt(value)}") from None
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


def as_int(name: str, value: Any, error: type[InvalidInputError] = InvalidInputError, *, low: int | None = None, high: int | None = None) -> int:
    """Return ``value`` as an int (no bools, no fractional floats) in ``[low, high]``, or raise ``error``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise error(f"{name} must be an integer, got {_fmt(value)}")
    number = int(value)
    if low is not None and number < low:
        raise error(f"{name} must be >= {low}, got {_fmt(value)}")
    if high is not None and number > high:
        raise error(f"{name} must be <= {high}, got {_fmt(value)}")
    return number


_NEEDLE_FIELDS = ("max_curvature", "radius", "needle_radius", "spin_length")


def strict_options(cls):
    """Class decorator for option dataclasses: an unknown keyword raises
    :class:`~needle_opt.errors.UnknownOptionError` naming it and the allowed ones."""
    import dataclasses
    import difflib
    import functools

    from needle_opt.errors import UnknownOptionError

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
