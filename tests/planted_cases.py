"""The planted problems the planner and the reachability tests share."""

from __future__ import annotations

import numpy as np

from needle_opt.world.planted import crowded_scene, uniform_scene, walls_scene


def planted_problem(kind: str, seed: int):
    """A planted scene of ``kind`` ("crowded": 200 obstacles, "uniform": 150, else walls) for ``seed``."""
    rng = np.random.default_rng(seed)
    if kind == "crowded":
        return crowded_scene(rng, 200)
    if kind == "uniform":
        return uniform_scene(rng, 150)
    return walls_scene(rng)
