"""Exceptions raised by needle-opt.

Bad input is an exception that subclasses :class:`ValueError` and names the offending field and
value; expected failures of a search or a solver (no path, infeasible problem) are *not* exceptions
but result objects with ``success=False``.
"""

from __future__ import annotations

__all__ = ["InvalidInputError", "ScenarioError", "PathError", "OptionsError", "UnknownOptionError", "PlanningError"]


class InvalidInputError(ValueError):
    """Base class of every bad-input error in needle-opt (a :class:`ValueError`)."""


class ScenarioError(InvalidInputError):
    """A scene, obstacle, entry zone or target is malformed or inconsistent."""


class PathError(InvalidInputError):
    """A path (poses along the needle) is malformed."""


class OptionsError(InvalidInputError):
    """An options/settings object holds an invalid value."""


class PlanningError(RuntimeError):
    """An internal inconsistency in a planner or solver (a bug, never an expected failure)."""


class UnknownOptionError(OptionsError, TypeError):
    """An options object got a keyword it does not have (also a :class:`TypeError`, as Python's own)."""
