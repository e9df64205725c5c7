"""Leaves of needle-opt: the command line, figures and viewers.

The only part of the core package that imports :mod:`rrt`, :mod:`mpc`, matplotlib or plotly; nothing
in the core imports this package.
"""

from needle_opt.app.view import view

__all__ = ["view"]
