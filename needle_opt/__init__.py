"""needle-opt: planning, smoothing and closed-loop control of bevel-tip steerable needles.

Units: mm, rad, 1/mm, s. Quaternions are scalar-last ``[x, y, z, w]`` (Hamilton product) and map
the needle body frame (x = insertion, y = bevel bending direction, z = x × y) to world coordinates.
"""

from .errors import InvalidInputError, OptionsError, PathError, PlanningError, ScenarioError, UnknownOptionError
from .kinematics import (
    Pose,
    Triplet,
    curvature_from_duty_cycle,
    duty_cycle_from_curvature,
    duty_cycled_insertion,
    get_triplet,
    get_triplets,
    is_reachable,
    move,
    move_many,
    reachable_many,
)
from .path import NearestPoint, Path
from .scene import Box, Cylinder, Scene, Sphere, TruncatedCone, dbs_scene, load_scene

__version__ = "0.1.0"

__all__ = [
    "InvalidInputError",
    "OptionsError",
    "UnknownOptionError",
    "PathError",
    "PlanningError",
    "ScenarioError",
    "Pose",
    "Triplet",
    "move",
    "move_many",
    "get_triplet",
    "get_triplets",
    "is_reachable",
    "reachable_many",
    "curvature_from_duty_cycle",
    "duty_cycle_from_curvature",
    "duty_cycled_insertion",
    "Path",
    "NearestPoint",
    "Box",
    "Sphere",
    "Cylinder",
    "TruncatedCone",
    "Scene",
    "load_scene",
    "dbs_scene",
]
