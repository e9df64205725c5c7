"""Arc-based RRT planner for bevel-tip needles (the paper's Alg. 1), grown backwards from the target."""

from .planner import PlanResult, RRTOptions, RRTPlanner, Tree

__all__ = ["RRTPlanner", "RRTOptions", "PlanResult", "Tree"]
