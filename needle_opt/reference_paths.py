"""The two reference paths A and B in the DBS scene (used by Table 2, the controller comparison and
the demo), shipped as data so that every study follows exactly the same paths.

Both were planned by :class:`rrt.RRTPlanner` with default options and smoothed by
:func:`needle_opt.smoothing.smooth` with default options (κmax = 1/25 1/mm, 1 mm clearance margin),
from the RRT seeds in :data:`SEEDS`. Path A passes below the caudate head and path B above it.
``studies/make_reference_paths.py`` regenerates the files and checks that they are unchanged.
"""

from __future__ import annotations

from importlib import resources

from needle_opt._validation import _fmt
from needle_opt.errors import InvalidInputError
from needle_opt.model.path import Path

__all__ = ["SEEDS", "dbs_path", "dbs_plan", "reference_file"]

#: RRT seeds (``numpy.random.default_rng(seed)``) of the shipped paths.
SEEDS = {"A": 1, "B": 4}


def reference_file(name: str):
    """The packaged CSV file of reference path ``name`` ("A" or "B")."""
    if name not in SEEDS:
        raise InvalidInputError(f"reference path must be one of {sorted(SEEDS)}, got {_fmt(name)}")
    return resources.files("needle_opt") / "world" / "scenes" / f"dbs_path_{name}.csv"


def dbs_path(name: str) -> Path:
    """Reference path ``"A"`` or ``"B"`` from Kocher's point to the STN target of :func:`dbs_scene`.

    Poses are 1 mm apart along exact arcs, forward from entry to target.
    """
    with resources.as_file(reference_file(name)) as file:
        return Path.from_csv(file)


def dbs_plan(name: str) -> "Plan":
    """Reference path ``"A"`` or ``"B"`` as a :class:`~needle_opt.plan.Plan` in :func:`dbs_scene`
    for the default :class:`~needle_opt.needle.Needle` (the one it was planned for)."""
    from needle_opt.needle import Needle
    from needle_opt.plan import Plan
    from needle_opt.world.scene import dbs_scene

    return Plan.from_path(dbs_path(name), Needle(), dbs_scene())
