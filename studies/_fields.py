"""Random obstacle fields in the DBS workspace, for studies on anatomy no planner was tuned on.

Unlike :mod:`needle_opt.world.planted` (a feasible path planted first, obstacles kept off it) and
:func:`needle_opt.world.scene.random_scene` (spheres, cylinders and cones around an on-axis
target), :func:`dbs_field` keeps the DBS scene's workspace and entry zone, draws the target
uniformly in the DBS target region, and places spheres, boxes and cylinders uniformly between the
entry zone and the target. Nothing guarantees a path: a study plans on each field and counts the
fields where no plan was found.
"""

from __future__ import annotations

import numpy as np

from needle_opt.world.scene import Box, Cylinder, Scene, Sphere, dbs_scene

__all__ = ["dbs_field"]

#: Clearance an obstacle keeps from the target and from the entry zone's surface, mm.
KEEP_CLEAR = 4.0


def dbs_field(rng: np.random.Generator, n_obstacles: int = 8, spread: float = 10.0, blocked: bool = True) -> Scene:
    """A random field of ``n_obstacles`` spheres, boxes and cylinders in the DBS workspace.

    The target is uniform in the DBS target region; obstacle centres are uniform in
    ``x in [12, target_x - 6]`` mm and within ``spread`` mm of the entry-to-target line's bounding
    box sideways (y, z). Sizes: sphere radius 3-7 mm, box half-sides 2-6 mm, cylinder radius
    1.5-4 mm and half-length 5-15 mm along a uniformly random axis. An obstacle within
    :data:`KEEP_CLEAR` mm of the target or of the entry zone's surface is redrawn. With
    ``blocked`` the first obstacle is placed on the straight line from the entry-zone centre to
    the target (as the caudate head in the DBS scene), so the needle must curve or enter off-centre.
    """
    base = dbs_scene()
    region = base.target_region
    target = rng.uniform(region.lower, region.upper)
    zone = base.entry_zone
    lo = np.array([12.0, min(0.0, target[1]) - spread, min(0.0, target[2]) - spread])
    hi = np.array([target[0] - 6.0, max(0.0, target[1]) + spread, max(0.0, target[2]) + spread])
    obstacles = []
    while len(obstacles) < n_obstacles:
        centre = rng.uniform(lo, hi)
        if blocked and not obstacles:  # on the line, between 30 % and 70 % of the way
            centre = zone.center + rng.uniform(0.3, 0.7) * (target - zone.center)
        kind = int(rng.integers(3))
        name = f"{('sphere', 'box', 'cylinder')[kind]} {len(obstacles)}"
        if kind == 0:
            shape = Sphere(centre, float(rng.uniform(3.0, 7.0)), name=name)
        elif kind == 1:
            half = rng.uniform(2.0, 6.0, size=3)
            shape = Box(centre - half, centre + half, name=name)
        else:
            axis = rng.normal(size=3)
            axis *= rng.uniform(5.0, 15.0) / np.linalg.norm(axis)
            shape = Cylinder(centre - axis, centre + axis, float(rng.uniform(1.5, 4.0)), name=name)
        if float(shape._sdf(target[None])[0]) < KEEP_CLEAR or float(shape._sdf(zone.center[None])[0]) < zone.radius + KEEP_CLEAR:
            continue
        obstacles.append(shape)
    return Scene(workspace=base.workspace, obstacles=tuple(obstacles), entry_zone=zone, target=target, target_region=region, name="dbs field", axes=base.axes)
