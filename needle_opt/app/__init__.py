"""Leaves of needle-opt: the command line, figures and viewers.

The only part of the core package that imports :mod:`rrt`, :mod:`mpc`, matplotlib or plotly; nothing
in the core imports this package.
"""

from .view import view

__all__ = ["view"]
