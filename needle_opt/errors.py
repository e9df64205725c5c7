"""Exceptions raised by needle-opt.

Bad input is an exception that subclasses :class:`ValueError` and names the offending field and
value; expected failures of a search or a solver (no path, infeasible problem) are *not* exceptions
but result objects with ``success=False``.
"""

from __future__ import annotations

import re

__all__ = ["InvalidInputError", "ScenarioError", "PathError", "OptionsError", "UnknownOptionError", "PlanningError", "PluginError"]


_NUMPY_SCALAR = re.compile(r"np\.(?:float|int|uint|complex|bool|str|bytes|longdouble|double|half|single)\w*\(([^()]*)\)")
_NUMPY_BOOL = re.compile(r"np\.(True|False)_")


def plain_message(text: str) -> str:
    """``text`` with numpy's scalar reprs (``np.float64(0.5)``, ``np.True_``) written as plain
    numbers and booleans: messages are for people, not for ``eval``."""
    return _NUMPY_BOOL.sub(r"\1", _NUMPY_SCALAR.sub(r"\1", text))


class InvalidInputError(ValueError):
    """Base class of every bad-input error in needle-opt (a :class:`ValueError`)."""

    def __init__(self, *args: object) -> None:
        if args and isinstance(args[0], str):
            args = (plain_message(args[0]), *args[1:])
        super().__init__(*args)


class ScenarioError(InvalidInputError):
    """A scene, obstacle, entry zone or target is malformed or inconsistent."""


class PathError(InvalidInputError):
    """A path (poses along the needle) is malformed."""


class OptionsError(InvalidInputError):
    """An options/settings object holds an invalid value."""


class PluginError(InvalidInputError):
    """A plug-in (controller, estimator, replanner) returned something its protocol does not allow,
    or raised; the message names the plug-in."""


def plugin_name(plugin: object) -> str:
    """The name a message gives a plug-in: its ``name`` when that is a string, else its class name
    (a ``name`` that raises or is not text never hides the real error)."""
    try:
        name = getattr(plugin, "name", None)
    except Exception:
        name = None
    return name if isinstance(name, str) and name else type(plugin).__name__


class PlanningError(RuntimeError):
    """An internal inconsistency in a planner or solver (a bug, never an expected failure)."""


class UnknownOptionError(OptionsError, TypeError):
    """An options object got a keyword it does not have (also a :class:`TypeError`, as Python's own)."""
