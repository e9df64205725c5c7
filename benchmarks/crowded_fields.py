"""Families of crowded scenes generated unlike :mod:`needle_opt.world.planted`: clustered
Poisson-disc obstacles of mixed kinds and sizes around a planted two-arc insertion
(:func:`clustered_field`), and trees of tortuous tapering vessels crossing the volume towards a
planted three-arc insertion heading down (:func:`vessel_field`).

How it differs from the planted family (which the planner was tuned on): the obstacles are not
placed relative to the planted line (no band of vessels lining a tube, no blockers on the chord);
they fill the whole box around entry and target in clusters (cluster centres uniform, members
Gaussian around them, radii 0.6–3.5 mm log-uniform), as spheres, capsule-like cylinders and boxes
with random orientation, with Poisson-disc spacing (no two obstacle centres closer than the sum of
their radii plus 0.3 mm), and only then those within ``keep`` mm of the planted line are dropped.

How the vessel family differs from both: the insertion heads along -z from an entry zone on the
top of the box (not +x), bends in three arcs; the obstacles are chains of cylinders and truncated
cones (0.3–1.6 mm radius, 3–7 mm long, tapering, branching) that enter through the box's faces
aimed at a random point of the planted line and wander across the box by a random walk, turning away from the planted line where a segment would come
within ``keep`` mm of it (a vessel ends where no turn clears it): long thin obstacles that cross the
volume and may overlap, not compact ones spaced apart.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/crowded_fields.py [--seeds 10] [--obstacles 500]
[--family clustered|vessels]``: planning CPU time and success per seed (each success re-verified by
``verify_plan``). ``benchmarks/dense_planning.py`` runs the families side by side with a baseline.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from needle_opt import Needle
from needle_opt.model.kinematics import Pose, move
from needle_opt.world.scene import Scene
from needle_opt.model.rotations import quat_from_rotvec
from needle_opt.world.shapes import Box, Cylinder, Sphere, TruncatedCone

__all__ = ["clustered_field", "vessel_field"]


def _planted_line(rng: np.random.Generator, depth: float, kmax: float) -> tuple[Pose, np.ndarray]:
    """Entry pose at the origin heading +x (tilted up to 10°) and dense points of two arcs."""
    tilt = rng.normal(size=3) * math.radians(5.0)
    tilt[0] = 0.0
    pose = Pose(np.zeros(3), quat_from_rotvec(tilt))
    entry = pose
    points = [pose.position]
    first = float(rng.uniform(0.35, 0.65)) * depth
    for length in (first, depth - first):
        theta = float(rng.uniform(-math.pi, math.pi))
        kappa = float(rng.uniform(0.3, 0.8)) * kmax
        for _ in range(int(length / 0.25)):
            pose = move(pose, theta, 0.25, kappa)
            theta = 0.0
            points.append(pose.position)
    return entry, np.array(points)


def _field_scene(lo: np.ndarray, hi: np.ndarray, obstacles: list, target: np.ndarray, family: str, axes: tuple) -> Scene:
    """A field's scene: the obstacles' box grown by 5 mm, the entry zone a 5 mm ball at the origin."""
    return Scene(
        workspace=Box(lo - 5.0, hi + 5.0, name="workspace"),
        obstacles=tuple(obstacles),
        entry_zone=Sphere([0.0, 0.0, 0.0], 5.0, name="entry zone"),
        target=target,
        name=f"{family}-{len(obstacles)}",
        axes=axes,
    )


def clustered_field(rng: np.random.Generator, n_obstacles: int = 500, depth: float = 70.0, keep: float = 2.5, kmax: float = 1.0 / 25.0,
                    along: float = 0.0) -> Scene:
    """A crowded scene of ``n_obstacles`` clustered obstacles with a planted feasible insertion.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_obstacles : int
        Obstacles kept (after the ones too close to the planted line are dropped).
    depth : float
        Arc length of the planted insertion, mm.
    keep : float
        Smallest distance from the planted line to any obstacle surface, mm.
    kmax : float
        The needle's largest curvature, 1/mm (the planted arcs use 30–80 % of it).
    along : float
        Share of the cluster centres placed within 6 mm of the planted line (the rest uniform in
        the box): 0 fills the box evenly, 0.5 crowds the corridor the needle must use.
    """
    entry, line = _planted_line(rng, depth, kmax)
    target = line[-1]
    lo = np.minimum(line.min(axis=0), -6.0) - 12.0
    hi = line.max(axis=0) + 12.0
    n_clusters = max(8, n_obstacles // 25)
    centres = rng.uniform(lo, hi, size=(n_clusters, 3))
    n_along = int(round(along * n_clusters))
    if n_along:
        picks = line[rng.integers(len(line), size=n_along)]
        centres[:n_along] = picks + rng.normal(size=(n_along, 3)) * 6.0 / math.sqrt(3.0)
    spreads = rng.uniform(3.0, 9.0, size=n_clusters)
    placed_c: list[np.ndarray] = []
    placed_r: list[float] = []
    obstacles: list = []
    tries = 0
    while len(obstacles) < n_obstacles and tries < 400 * n_obstacles:
        tries += 1
        k = int(rng.integers(n_clusters))
        c = np.clip(centres[k] + rng.normal(size=3) * spreads[k], lo, hi)
        r = float(math.exp(rng.uniform(math.log(0.6), math.log(3.5))))
        if placed_c:
            gap = np.linalg.norm(np.array(placed_c) - c, axis=1) - np.array(placed_r) - r
            if float(gap.min()) < 0.3:  # Poisson-disc spacing
                continue
        kind = int(rng.integers(3))
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        name = f"o{len(obstacles)}"
        if kind == 0:
            shape = Sphere(c, r, name=name)
            reach = r
        elif kind == 1:
            half = float(rng.uniform(1.0, 3.0)) * r
            shape = Cylinder(c - half * axis, c + half * axis, 0.5 * r, name=name)
            reach = math.hypot(half, 0.5 * r)
        else:
            shape = Box(c - 0.6 * r, c + 0.6 * r, name=name)
            reach = 0.6 * r * math.sqrt(3.0)
        if float(shape._sdf(line).min()) < keep or float(shape._sdf(np.zeros((1, 3)))[0]) < 6.0:
            continue
        obstacles.append(shape)
        placed_c.append(c)
        placed_r.append(reach)
    return _field_scene(lo, hi, obstacles, target, "clustered", ("x: depth", "y", "z"))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _turned(rng: np.random.Generator, direction: np.ndarray, angle: float) -> np.ndarray:
    """``direction`` turned by ``angle`` rad about a random perpendicular axis."""
    axis = np.cross(direction, rng.normal(size=3))
    axis = _unit(axis)
    return _unit(direction * math.cos(angle) + np.cross(axis, direction) * math.sin(angle))


def vessel_field(rng: np.random.Generator, n_obstacles: int = 500, depth: float = 65.0, keep: float = 2.0, kmax: float = 1.0 / 25.0,
                 max_bend: float = 0.85, planted_line: bool = False) -> Scene:
    """A crowded scene of ``n_obstacles`` vessel segments crossing the volume, with a planted insertion.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_obstacles : int
        Vessel segments (cylinders and truncated cones) in the scene.
    depth : float
        Arc length of the planted insertion, mm (three arcs, heading about -z from the origin).
    keep : float
        Smallest distance from the planted centre line to any vessel surface, mm (the default
        needle with a 1 mm margin needs 1.5).
    kmax : float
        The needle's largest curvature, 1/mm (the planted arcs use up to ``max_bend`` of it).
    max_bend : float
        Largest planted curvature as a share of ``kmax``.
    planted_line : bool
        Also return the planted centre line's points every 0.25 mm, (M, 3), as ``(scene, line)``.
    """
    down = np.array([0.0, 0.0, -1.0])
    while True:  # a planted line whose entry heading is within 45 deg of the entry-to-target chord
        heading = _turned(rng, down, float(rng.uniform(0.0, math.radians(15.0))))
        pose = Pose.looking_along(np.zeros(3), heading)
        points = [pose.position]
        cuts = np.sort(rng.uniform(0.2, 0.8, size=2)) * depth
        for length in np.diff(np.concatenate([[0.0], cuts, [depth]])):
            theta = float(rng.uniform(-math.pi, math.pi))
            kappa = float(rng.uniform(0.0, max_bend)) * kmax
            for _ in range(int(length / 0.25)):
                pose = move(pose, theta, 0.25, kappa)
                theta = 0.0
                points.append(pose.position)
        line = np.array(points)
        chord = _unit(line[-1])
        if float(np.dot(chord, heading)) >= math.cos(math.radians(45.0)):
            break
    target = line[-1]
    lo = np.minimum(line.min(axis=0), -8.0) - 10.0
    hi = np.maximum(line.max(axis=0), 6.0) + 10.0
    obstacles: list = []

    def clear(shape) -> bool:
        return float(shape._sdf(line).min()) >= keep and float(shape._sdf(np.zeros((1, 3)))[0]) >= 6.0

    walks = 0
    while len(obstacles) < n_obstacles and walks < 20 * n_obstacles:
        walks += 1
        face = int(rng.integers(6))  # a vessel enters through a face of the box, towards the insertion
        axis, side = face % 3, face // 3
        start = rng.uniform(lo, hi)
        start[axis] = (lo, hi)[side][axis]
        aim = _unit(line[rng.integers(len(line))] - start)
        stack = [(start, _turned(rng, aim, float(rng.uniform(0.0, 0.35))), float(rng.uniform(0.8, 1.6)))]
        while stack and len(obstacles) < n_obstacles:
            p, d, r = stack.pop()
            for _ in range(40):
                length = float(rng.uniform(3.0, 7.0))
                r_end = max(0.3, r * float(rng.uniform(0.9, 1.0)))
                for attempt in range(6):  # turn away from the planted line if need be
                    d_new = _turned(rng, d, abs(float(rng.normal(0.0, math.radians(20.0 if attempt == 0 else 50.0)))))
                    end = p + length * d_new
                    name = f"v{len(obstacles)}"
                    shape = Cylinder(p, end, r, name=name) if r_end == r else TruncatedCone(p, end, r, r_end, name=name)
                    if clear(shape):
                        break
                else:
                    break  # no turn keeps the planted line clear: the vessel ends here
                obstacles.append(shape)
                p, d, r = end, d_new, r_end
                if len(obstacles) >= n_obstacles or np.any(p < lo) or np.any(p > hi):
                    break
                if rng.random() < 0.12:  # a branch leaves at 30-60 deg, thinner
                    stack.append((p.copy(), _turned(rng, d, float(rng.uniform(math.radians(30.0), math.radians(60.0)))), max(0.3, 0.7 * r)))
    scene = _field_scene(lo, hi, obstacles, target, "vessels", ("x", "y", "z: up"))
    return (scene, line) if planted_line else scene


FAMILIES = {"clustered": clustered_field, "vessels": vessel_field}


def main() -> None:
    from needle_opt.world.verify import verify_plan
    from rrt import RRTOptions, RRTPlanner

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--obstacles", type=int, default=500)
    parser.add_argument("--time-limit", type=float, default=None, help="wall-clock limit, s (default none: the iteration cap; deterministic under load)")
    parser.add_argument("--along", type=float, default=0.0, help="clustered family: share of clusters crowding the planted corridor")
    parser.add_argument("--family", choices=sorted(FAMILIES), default="clustered")
    args = parser.parse_args()
    rows = []
    for seed in range(args.seeds):
        rng = np.random.default_rng(5000 + seed)
        scene = clustered_field(rng, args.obstacles, along=args.along) if args.family == "clustered" else vessel_field(rng, args.obstacles)
        planner = RRTPlanner(scene, Needle(), RRTOptions(time_limit=args.time_limit))
        cpu = time.process_time()
        result = planner.plan(np.random.default_rng(seed))
        cpu = time.process_time() - cpu
        ok = result.success and verify_plan(scene, result.entry, result.triplets, needle=planner.needle,
                                           margin=planner.options.clearance_margin, entry_direction=planner._entry_dir,
                                           entry_cone=planner.options.entry_cone).ok
        rows.append((cpu, ok))
        print(f"seed {seed}: {len(scene.obstacles)} obstacles, {'ok' if ok else 'FAILED'} in {cpu:.2f} s CPU ({result.message[:60]})")
    cpus = [c for c, _ in rows]
    print(f"median CPU {statistics.median(cpus):.2f} s, success {sum(ok for _, ok in rows)}/{len(rows)}, "
          f"within 1 s: {sum(c <= 1.0 and ok for c, ok in rows)}/{len(rows)}")


if __name__ == "__main__":
    main()
