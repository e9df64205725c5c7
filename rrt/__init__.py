"""Planners and replanners for bevel-tip needles, one module each, found by their ``kind``.

* :class:`RRTPlanner` (``kind = "rrt"``): the paper's arc-based RRT (Alg. 1), grown backwards
  from the target, with the improved search; ``plan(rng, start=pose)`` plans from a fixed pose.
* :class:`ArcReplanner` (``"arc"``) and :class:`TargetTreeReplanner` (``"target-tree"``): new plans
  from the estimated tip inside the closed loop (:class:`needle_opt.interfaces.Replanner`).

:func:`planners` and :func:`replanners` scan this folder: a module dropped here with a class that
declares a new ``kind`` is listed by the CLI (``needle-opt plan --planner KIND``) with no other edit.
"""

from rrt.arc_replanner import ArcReplanner, ReplanOptions
from rrt.best_effort import best_effort_plan, tree_cannot_connect
from rrt.planner import PlanResult, RRTOptions, RRTPlanner, Tree
from rrt.target_tree_replanner import TargetTreeOptions, TargetTreeReplanner

__all__ = [
    "RRTPlanner",
    "RRTOptions",
    "PlanResult",
    "Tree",
    "ArcReplanner",
    "ReplanOptions",
    "TargetTreeReplanner",
    "TargetTreeOptions",
    "best_effort_plan",
    "tree_cannot_connect",
    "planners",
    "replanners",
]


def planners() -> dict:
    """Every planner class in ``rrt/`` by ``kind`` (built as ``cls(scene, needle, options)``, ``plan(rng, start=None)``)."""
    from needle_opt.interfaces import find_family

    return find_family("rrt", ("plan",))


def replanners() -> dict:
    """Every replanner class in ``rrt/`` by ``kind`` (``replan(estimate, remaining_length, plan, rng)``)."""
    from needle_opt.interfaces import find_family

    return find_family("rrt", ("replan",))
