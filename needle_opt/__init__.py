"""needle-opt: planning, smoothing and closed-loop control of bevel-tip steerable needles.

Units: mm, rad, 1/mm, s. Quaternions are scalar-last ``[x, y, z, w]`` (Hamilton product) and map
the needle body frame (x = insertion, y = bevel bending direction, z = x × y) to world coordinates.

The everyday API::

    from needle_opt import Needle, dbs_scene, smooth, simulate, SimConfig, load_plan
"""

from .errors import InvalidInputError, OptionsError, PathError, PlanningError, ScenarioError, UnknownOptionError
from .interfaces import Command, Controller, DeadReckoningEstimator, Estimator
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
from .needle import Needle
from .path import NearestPoint, Path
from .plan import Plan, load_plan
from .scene import Box, Cylinder, Scene, Sphere, TruncatedCone, dbs_scene, load_scene
from .sim import SimConfig, Trial, simulate
from .smoothing import SmoothingOptions, smooth

__version__ = "0.2.0"

__all__ = [
    "InvalidInputError",
    "OptionsError",
    "UnknownOptionError",
    "PathError",
    "PlanningError",
    "ScenarioError",
    "Command",
    "Controller",
    "Estimator",
    "DeadReckoningEstimator",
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
    "Needle",
    "Path",
    "NearestPoint",
    "Plan",
    "load_plan",
    "Box",
    "Sphere",
    "Cylinder",
    "TruncatedCone",
    "Scene",
    "load_scene",
    "dbs_scene",
    "SimConfig",
    "Trial",
    "simulate",
    "SmoothingOptions",
    "smooth",
]
