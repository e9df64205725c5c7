"""Scenes that are solvable by construction, for planner benchmarks and tests.

Each generator first *plants* a feasible curved insertion (an entry pose and forward arcs with
curvature at most ``bend`` × κmax), then places obstacles only where they keep at least ``keep`` mm
between the planted centre line and every obstacle surface (densely sampled and checked with the
exact signed distance). A planner that fails on such a scene has failed, not met an impossible one.

* :func:`crowded_scene` — vessels (cylinders, cones, spheres) within a few mm of a bent approach,
  and blockers on the straight line from the entry zone to the target;
* :func:`uniform_scene` — small obstacles spread uniformly around the entry–target corridor;
* :func:`walls_scene` — two sealed walls across the whole workspace, each with one square hole
  where the bent planted path crosses it.

All lengths in mm, curvatures in 1/mm. The entry zone is a 5 mm sphere at the origin and the target
lies roughly ``depth`` mm along +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from needle_opt._validation import as_float, as_int
from needle_opt.errors import ScenarioError
from needle_opt.model.kinematics import Pose, Triplet, move_arrays
from needle_opt.model.rotations import quat_rotate
from needle_opt.world.scene import Box, Cylinder, Scene, Sphere, TruncatedCone

__all__ = ["PlantedScene", "crowded_scene", "uniform_scene", "walls_scene"]

_EX = np.array([1.0, 0.0, 0.0])
_ENTRY_RADIUS = 5.0
#: Largest needle curvature the planted paths are designed for, 1/mm (the default needle's κmax).
DESIGN_CURVATURE = 1.0 / 25.0


@dataclass(frozen=True, eq=False)
class PlantedScene:
    """A scene and the feasible insertion planted in it.

    Attributes
    ----------
    scene : Scene
    entry : Pose
        Forward entry pose of the planted insertion (inside the entry zone).
    triplets : tuple of Triplet
        Forward controls from ``entry`` that end at ``scene.target``.
    clearance : float
        Smallest exact distance from the planted centre line to any obstacle surface, mm.
    """

    scene: Scene
    entry: Pose
    triplets: tuple[Triplet, ...]
    clearance: float

    def dense(self, spacing: float = 0.25) -> np.ndarray:
        """Points along the planted centre line every ``spacing`` mm, shape (M, 3)."""
        return _dense(self.entry, self.triplets, spacing)


def _dense(entry: Pose, triplets, spacing: float) -> np.ndarray:
    p, q = entry.position, entry.quaternion
    out = [p[None]]
    for theta, length, curvature in triplets:
        s = np.linspace(0.0, length, max(2, math.ceil(length / spacing) + 1))[1:]
        pts, _ = move_arrays(p, q, theta, s, curvature)
        out.append(pts)
        p, q = move_arrays(p, q, theta, length, curvature)
    return np.vstack(out)


class _Builder:
    """Appends arcs given by a world bending direction (the roll follows from it)."""

    def __init__(self, position: np.ndarray, heading: np.ndarray) -> None:
        self.entry = Pose.looking_along(position, heading)
        self.p, self.q = self.entry.position, self.entry.quaternion
        self.triplets: list[Triplet] = []

    @property
    def heading(self) -> np.ndarray:
        return quat_rotate(self.q, _EX)

    def arc(self, bend: np.ndarray | None, length: float, curvature: float) -> None:
        theta = 0.0
        if bend is not None and curvature > 0.0:
            y_body, z_body = quat_rotate(self.q, np.array([0.0, 1.0, 0.0])), quat_rotate(self.q, np.array([0.0, 0.0, 1.0]))
            theta = math.atan2(float(bend @ z_body), float(bend @ y_body))
        else:
            curvature = 0.0
        self.triplets.append(Triplet(theta, float(length), float(curvature)))
        self.p, self.q = move_arrays(self.p, self.q, theta, length, curvature)

    def turn_to(self, direction: np.ndarray, curvature: float) -> None:
        """A planar arc at ``curvature`` that ends heading exactly along ``direction``."""
        h = self.heading
        angle = math.acos(float(np.clip(h @ direction, -1.0, 1.0)))
        if angle < 1e-9:
            return
        bend = direction - (direction @ h) * h
        self.arc(bend / np.linalg.norm(bend), angle / curvature, curvature)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _perpendicular(rng: np.random.Generator, d: np.ndarray) -> np.ndarray:
    v = rng.normal(size=3)
    v -= (v @ d) * d
    return _unit(v)


def _tilted(rng: np.random.Generator, axis: np.ndarray, angle: float) -> np.ndarray:
    return _unit(math.cos(angle) * axis + math.sin(angle) * _perpendicular(rng, axis))


def _bent_path(rng: np.random.Generator, depth: float, bend: float) -> _Builder:
    """Entry heading 20–30° off +x, one arc swinging through +x, one arc in a random plane; redrawn
    until the entry heading is within 45° of the entry-to-target direction (the planner's entry cone
    is 60°)."""
    kmax = DESIGN_CURVATURE * bend
    while True:
        start = rng.uniform(-1.5, 1.5, size=3)
        b = _Builder(start, _tilted(rng, _EX, math.radians(rng.uniform(20.0, 30.0))))
        k1 = kmax * rng.uniform(0.7, 1.0)
        h = b.heading
        b.arc(_unit(_EX - (_EX @ h) * h), 2.0 * math.acos(float(h @ _EX)) / k1, k1)
        remaining = depth - float(b.p[0])
        k2 = kmax * rng.uniform(0.3, 0.6)
        b.arc(_perpendicular(rng, b.heading), min(remaining / max(0.5, float(b.heading[0])), 1.2 / k2), k2)
        if float(_unit(b.p) @ b.entry.tangent) >= math.cos(math.radians(45.0)):
            return b


def _workspace(depth: float) -> Box:
    return Box([-10.0, -40.0, -40.0], [depth + 20.0, 40.0, 40.0], name="workspace")


def _finish(name: str, builder: _Builder, obstacles: list, depth: float) -> PlantedScene:
    target = builder.p.copy()
    scene = Scene(
        workspace=_workspace(depth),
        obstacles=tuple(obstacles),
        entry_zone=Sphere([0.0, 0.0, 0.0], _ENTRY_RADIUS, name="entry zone"),
        target=target,
        name=name,
        axes=("x: depth", "y", "z"),
    )
    triplets = tuple(builder.triplets)
    dense = _dense(builder.entry, triplets, 0.1)
    clearance = float(scene.clearance(dense).min()) if obstacles else math.inf
    return PlantedScene(scene, builder.entry, triplets, clearance)


def _check(rng, bend: float, n_obstacles: int | None = None, depth: float | None = None, **lengths: float) -> None:
    """Validate a generator's arguments once (every length in mm, ``>= 0`` and at most 1000)."""
    if not isinstance(rng, np.random.Generator):
        raise ScenarioError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    as_float("bend", bend, ScenarioError, positive=True, high=1.0)
    if n_obstacles is not None:
        as_int("n_obstacles", n_obstacles, ScenarioError, low=0, high=100_000)
    if depth is not None:
        as_float("depth", depth, ScenarioError, low=20.0, high=1000.0)
    for name, value in lengths.items():
        as_float(name, value, ScenarioError, nonnegative=True, high=1000.0)


def _accept(shape, dense: np.ndarray, keep: float, zone_keep: float) -> bool:
    """The shape keeps ``keep`` mm from the planted line and does not swallow the entry-zone centre."""
    return float(shape._sdf(dense).min()) >= keep and float(shape._sdf(np.zeros((1, 3)))[0]) >= zone_keep


def _vessel(rng: np.random.Generator, center: np.ndarray, radius: float, axis: np.ndarray, half: float, index: int):
    kind = rng.integers(3)
    if kind == 0:
        return Sphere(center, radius, name=f"sphere {index}")
    if kind == 1:
        return Cylinder(center - half * axis, center + half * axis, radius, name=f"vessel {index}")
    return TruncatedCone(center - half * axis, center + half * axis, radius, float(rng.uniform(0.3, 1.0)) * radius, name=f"cone {index}")


def crowded_scene(
    rng: np.random.Generator,
    n_obstacles: int = 200,
    depth: float = 80.0,
    keep: float = 3.0,
    crowd: float = 5.0,
    bend: float = 0.8,
    vessel_radius: tuple[float, float] = (0.5, 1.5),
    vessel_length: tuple[float, float] = (2.0, 8.0),
) -> PlantedScene:
    """Vessels crowding a bent approach: every obstacle surface lies ``keep``–``keep + crowd`` mm from the
    planted centre line (so the good path is a tube of radius ``keep`` among them), and up to four
    spheres block the straight line from the entry-zone centre to the target.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_obstacles : int
        Number of obstacles (blockers included).
    depth : float
        Approximate x of the target, mm.
    keep : float
        Smallest distance from the planted centre line to any obstacle surface, mm (the default needle
        with a 1 mm margin needs 1.5).
    crowd : float
        Width of the band beyond ``keep`` where the vessels' surfaces lie, mm.
    bend : float
        Planted curvatures are at most ``bend`` × 1/25 1/mm.
    """
    _check(rng, bend, n_obstacles, depth, keep=keep, crowd=crowd)
    builder = _bent_path(rng, depth, bend)
    dense = _dense(builder.entry, builder.triplets, 0.25)
    tangents = np.gradient(dense, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    obstacles: list = []
    target = builder.p
    for t in np.linspace(0.25, 0.75, 4):  # blockers on the straight chord
        center = t * target
        radius = float(min(5.0, Sphere(center, 1.0)._sdf(dense).min() + 1.0 - keep - 0.2))
        if radius >= 1.0 and len(obstacles) < n_obstacles:
            obstacles.append(Sphere(center, radius, name=f"blocker {len(obstacles)}"))
    tries = 0
    while len(obstacles) < n_obstacles:
        tries += 1
        if tries > 200 * n_obstacles:
            raise RuntimeError("crowded_scene could not place the obstacles")  # pragma: no cover
        i = int(rng.integers(len(dense)))
        radius = float(rng.uniform(*vessel_radius))
        side = _perpendicular(rng, tangents[i])
        center = dense[i] + side * (radius + keep + float(rng.uniform(0.0, crowd)))
        axis = _perpendicular(rng, side)  # vessels run alongside the path, not into it
        shape = _vessel(rng, center, radius, axis, 0.5 * float(rng.uniform(*vessel_length)), len(obstacles))
        if _accept(shape, dense, keep, 1.0):
            obstacles.append(shape)
    return _finish(f"crowded-{n_obstacles}", builder, obstacles, depth)


def uniform_scene(rng: np.random.Generator, n_obstacles: int = 500, depth: float = 80.0, keep: float = 2.0, bend: float = 0.8) -> PlantedScene:
    """Small obstacles (radius 0.5–2.5 mm) spread uniformly over the box around the entry zone and
    the target (padded 15 mm), none closer than ``keep`` mm to the planted bent centre line."""
    _check(rng, bend, n_obstacles, depth, keep=keep)
    builder = _bent_path(rng, depth, bend)
    dense = _dense(builder.entry, builder.triplets, 0.25)
    lo = np.minimum(dense.min(axis=0), -_ENTRY_RADIUS) - 15.0
    hi = np.maximum(dense.max(axis=0), _ENTRY_RADIUS) + 15.0
    obstacles: list = []
    tries = 0
    while len(obstacles) < n_obstacles:
        tries += 1
        if tries > 200 * n_obstacles:  # keep too large for the box: say so rather than spin
            raise ScenarioError(f"uniform_scene placed only {len(obstacles)} of {n_obstacles} obstacles in {tries - 1} draws (keep {keep:g} mm)")
        center = rng.uniform(lo, hi)
        shape = _vessel(rng, center, float(rng.uniform(0.5, 2.5)), _unit(rng.normal(size=3)), float(rng.uniform(1.0, 6.0)), len(obstacles))
        if _accept(shape, dense, keep, _ENTRY_RADIUS):
            obstacles.append(shape)
    return _finish(f"uniform-{n_obstacles}", builder, obstacles, depth)


def walls_scene(rng: np.random.Generator, hole_width: float = 4.0, thickness: float = 1.0, bend: float = 0.8) -> PlantedScene:
    """Two walls perpendicular to x sealing the whole workspace, each with one square hole of side
    ``hole_width`` mm centred where the planted path crosses it (heading exactly +x there).

    Between the walls the planted path shifts sideways by two opposite arcs (about 8–11 mm), so the
    holes are not aligned along x. The default needle with a 1 mm margin needs a 3 mm hole.
    """
    _check(rng, bend, hole_width=hole_width, thickness=thickness)
    if not hole_width > 0.0 or not thickness > 0.0:
        raise ScenarioError(f"hole_width and thickness must be > 0 mm, got {hole_width!r} and {thickness!r}")
    kmax = DESIGN_CURVATURE * bend
    b = _Builder(rng.uniform(-1.5, 1.5, size=3), _tilted(rng, _EX, math.radians(rng.uniform(20.0, 30.0))))
    b.turn_to(_EX, kmax * rng.uniform(0.7, 1.0))
    run = 10.0
    b.arc(None, run, 0.0)
    wall1 = b.p - 0.5 * run * _EX
    k = kmax * rng.uniform(0.8, 1.0)
    beta = math.radians(rng.uniform(30.0, 38.0))
    b.arc(_perpendicular(rng, _EX), beta / k, k)
    b.turn_to(_EX, k)
    b.arc(None, run, 0.0)
    wall2 = b.p - 0.5 * run * _EX
    b.arc(_perpendicular(rng, _EX), 15.0, kmax * rng.uniform(0.3, 0.8))
    depth = float(b.p[0])
    obstacles: list = []
    half = 0.5 * hole_width
    far = 45.0  # beyond the workspace's ±40 mm: the walls seal it
    for w, centre in enumerate((wall1, wall2)):
        x0, x1 = centre[0] - 0.5 * thickness, centre[0] + 0.5 * thickness
        cy, cz = centre[1], centre[2]
        parts = [
            ([x0, -far, -far], [x1, cy - half, far]),
            ([x0, cy + half, -far], [x1, far, far]),
            ([x0, cy - half, -far], [x1, cy + half, cz - half]),
            ([x0, cy - half, cz + half], [x1, cy + half, far]),
        ]
        obstacles += [Box(lo, hi, name=f"wall {w + 1} part {j + 1}") for j, (lo, hi) in enumerate(parts)]
    return _finish(f"walls-{hole_width:g}mm", b, obstacles, depth)
