"""Scenes: anatomy only — a cuboid workspace, obstacles (:mod:`needle_opt.world.shapes.primitives`), an entry zone
and a target. Needles, plans and moved targets are arguments, never scene state.

:meth:`Scene.clearance` is the exact signed distance to the nearest obstacle surface (negative
inside). :attr:`Scene.digest` is a content hash: equal for equal scenes (a reloaded TOML, a copy),
so caches key on it. Swept-needle checks live in :mod:`needle_opt.world.collision` (which never imports
this module) and are reached through :meth:`Scene.arc_is_free` / :meth:`Scene.path_is_free`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from needle_opt import _toml
from needle_opt._files import MAX_TEXT_FILE_BYTES, parse_toml, read_text_file
from needle_opt._validation import _fmt, MAX_COORDINATE, FrozenState, as_array, as_float, as_int, frozen
from needle_opt.errors import ScenarioError
from needle_opt.needle import Needle
from needle_opt.world.shapes.primitives import SHAPES, Box, Cylinder, Shape, Sphere, TruncatedCone, check_name, distances_by_kind, group_by_kind, points_array, shape_from_dict


__all__ = [
    "Box",
    "Sphere",
    "Cylinder",
    "TruncatedCone",
    "Obstacle",
    "Scene",
    "load_scene",
    "scene_from_dict",
    "dbs_scene",
    "random_scene",
]

Obstacle = Shape
#: Largest scene file read (bytes): scene files are small; a huge one is a mistake, not anatomy.
MAX_SCENE_FILE_BYTES = MAX_TEXT_FILE_BYTES


def _vec(name: str, value: Any) -> np.ndarray:
    return frozen(as_array(name, value, (3,), ScenarioError))


_points = points_array


#: Axis labels of a scene that does not say what its axes mean.
DEFAULT_AXES = ("x", "y", "z")


@dataclass(frozen=True, eq=False)
class Scene(FrozenState):
    """A needle-steering scene (all lengths in mm).

    Parameters
    ----------
    workspace : Box
        Cuboid the needle must stay inside.
    obstacles : sequence of Shape
        Structures to avoid (any kind registered in :mod:`needle_opt.world.shapes.primitives`).
    entry_zone : Sphere or Box
        Where the insertion may start (the paper's relaxed entry); must lie inside the workspace.
    target : array_like, shape (3,)
        The point to reach; inside the workspace and outside every obstacle.
    target_region : Box, optional
        Region random targets are drawn from (studies); inside the workspace.
    name : str
        Label for reports.
    axes : tuple of 3 str
        What the world x, y and z axes mean, for figure labels (``("x: depth", "y: lateral", "z")``
        in the DBS frame, RAS directions in the MNI one); like ``name``, not part of the digest.
    """

    # fcl objects cannot be pickled; the checker is rebuilt on first use
    _transient = ("collision_checker",)

    workspace: Box
    obstacles: tuple[Shape, ...]
    entry_zone: Sphere | Box
    target: np.ndarray
    target_region: Box | None = None
    name: str = ""
    axes: tuple[str, str, str] = DEFAULT_AXES

    def __post_init__(self) -> None:
        if not isinstance(self.workspace, Box):
            raise ScenarioError(f"workspace must be a Box, got {type(self.workspace).__name__}")
        if isinstance(self.obstacles, (str, bytes, Shape)) or not hasattr(self.obstacles, "__iter__"):
            raise ScenarioError(f"obstacles must be a sequence of shapes, got {type(self.obstacles).__name__}")
        obstacles = tuple(self.obstacles)
        kinds = ", ".join(cls.__name__ for cls in SHAPES.values())
        for i, obstacle in enumerate(obstacles):
            if not isinstance(obstacle, Shape):
                raise ScenarioError(f"obstacles[{i}] must be a shape ({kinds}), got {type(obstacle).__name__}")
        object.__setattr__(self, "obstacles", obstacles)
        if not isinstance(self.entry_zone, (Sphere, Box)):
            raise ScenarioError(f"entry_zone must be a Sphere or Box, got {type(self.entry_zone).__name__}")
        lo, hi = self.entry_zone.bounds()
        if np.any(lo < self.workspace.lower) or np.any(hi > self.workspace.upper):
            raise ScenarioError(
                f"entry_zone must lie inside the workspace, got bounds {lo.tolist()}..{hi.tolist()} "
                f"outside {self.workspace.lower.tolist()}..{self.workspace.upper.tolist()}"
            )
        target = _vec("target", self.target)
        object.__setattr__(self, "target", target)
        if not bool(self.workspace.contains(target)):
            raise ScenarioError(f"target {target.tolist()} lies outside the workspace {self.workspace.lower.tolist()}..{self.workspace.upper.tolist()}")
        for obstacle in obstacles:
            at_target = float(obstacle._sdf(target[None])[0])
            if at_target < 0.0:
                raise ScenarioError(f"target {target.tolist()} lies inside obstacle {obstacle.label!r}")
            if at_target - obstacle.distance_error < 0.0:
                # the obstacle's distance is only known within distance_error: the target may be inside
                raise ScenarioError(
                    f"target {target.tolist()} may lie inside obstacle {obstacle.label!r}: its distance {at_target:.3g} mm "
                    f"is within that obstacle's error bound {obstacle.distance_error:.3g} mm of its surface; move the target away"
                )
        _check_units(self.workspace, target, self.entry_zone)
        center = self.entry_zone.center
        if float(np.linalg.norm(target - center)) <= 1e-6:
            raise ScenarioError(f"target {target.tolist()} coincides with the entry-zone centre {center.tolist()}: there is nothing to insert")
        # Signed distances are 1-Lipschitz: an obstacle deeper than the zone's bounding radius at
        # its centre contains the whole zone, and no insertion can ever start (say so now, not
        # after a planner's time limit).
        zone_radius = float(self.entry_zone.radius) if isinstance(self.entry_zone, Sphere) else 0.5 * float(np.linalg.norm(hi - lo))
        for obstacle in obstacles:
            if float(obstacle._sdf(center[None])[0]) + obstacle.distance_error + zone_radius < 0.0:
                raise ScenarioError(f"entry_zone (centre {center.tolist()}, bounding radius {zone_radius:.6g} mm) lies entirely inside obstacle {obstacle.label!r}")
        if self.target_region is not None:
            if not isinstance(self.target_region, Box):
                raise ScenarioError(f"target_region must be a Box or None, got {type(self.target_region).__name__}")
            if np.any(self.target_region.lower < self.workspace.lower) or np.any(self.target_region.upper > self.workspace.upper):
                raise ScenarioError("target_region must lie inside the workspace")
        check_name("scene", self.name)
        object.__setattr__(self, "axes", _axes(self.axes))

    # ------------------------------------------------------------------------- identity
    def content(self, with_target: bool = True) -> dict[str, Any]:
        """Geometry-only plain data (names left out): what :attr:`digest` hashes."""
        d: dict[str, Any] = {
            "workspace": [self.workspace.lower.tolist(), self.workspace.upper.tolist()],
            "entry_zone": self.entry_zone.content(),
            "obstacles": [o.content() for o in self.obstacles],
        }
        if with_target:
            d["target"] = self.target.tolist()
            d["target_region"] = None if self.target_region is None else [self.target_region.lower.tolist(), self.target_region.upper.tolist()]
        return d

    @cached_property
    def digest(self) -> str:
        """Content hash (hex sha256) of the geometry and target: equal for equal scenes."""
        return _hash(self.content(with_target=True))

    @cached_property
    def anatomy_digest(self) -> str:
        """Content hash of the anatomy alone (workspace, entry zone, obstacles; no target): the
        key of caches that take the target as a parameter (the smoothing NLP)."""
        return _hash(self.content(with_target=False))

    # ------------------------------------------------------------------------- geometry
    def clearance(self, points: Any) -> np.ndarray:
        """Signed distance (mm) from points (..., 3) to the nearest obstacle surface.

        Negative inside an obstacle; ``+inf`` when the scene has no obstacles. Exact for exact
        kinds; never more than :attr:`distance_error` above the truth otherwise.
        """
        p = _points(points)
        if not np.all(np.isfinite(p)):
            raise ScenarioError("points must be finite")
        return self._clearance(p)

    @cached_property
    def _groups(self) -> dict[type, np.ndarray]:
        return group_by_kind(self.obstacles)

    @cached_property
    def distance_error(self) -> float:
        """Largest distance error (mm) of any obstacle kind in the scene (0 when all are exact)."""
        return max((o.distance_error for o in self.obstacles), default=0.0)

    def _clearance(self, p: np.ndarray) -> np.ndarray:
        if not self.obstacles:
            return np.full(p.shape[:-1], np.inf)
        flat = p.reshape(-1, 3)
        return distances_by_kind(self.obstacles, flat, self._groups).min(axis=1).reshape(p.shape[:-1])

    def obstacle_distances(self, points: Any) -> np.ndarray:
        """Signed distance of points (M, 3) to each obstacle, shape (M, n_obstacles), mm."""
        p = _points(points)
        if not np.all(np.isfinite(p)):
            raise ScenarioError("points must be finite")
        if not self.obstacles:
            return np.zeros(p.shape[:-1] + (0,))
        flat = p.reshape(-1, 3)
        return distances_by_kind(self.obstacles, flat, self._groups).reshape(p.shape[:-1] + (len(self.obstacles),))

    def in_workspace(self, points: Any, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 3) lie inside the workspace shrunk by ``margin`` mm."""
        return self.workspace.contains(points, as_float("margin", margin, ScenarioError, low=-MAX_COORDINATE, high=MAX_COORDINATE))

    def in_entry_zone(self, points: Any, tolerance: float = 1e-9) -> np.ndarray:
        """Whether points (..., 3) lie inside the entry zone (within ``tolerance`` mm)."""
        return self.entry_zone.distance(points) <= as_float("tolerance", tolerance, ScenarioError, nonnegative=True, high=MAX_COORDINATE)

    @property
    def entry_center(self) -> np.ndarray:
        """Centre of the entry zone, mm."""
        return self.entry_zone.center

    # ------------------------------------------------------------------------- collision (fcl)
    @cached_property
    def collision_checker(self):
        """The swept-needle checker of this scene (built on first use)."""
        from needle_opt.world.collision import CollisionChecker

        return CollisionChecker(self.workspace, self.obstacles)

    def arc_is_free(self, pose, triplet, margin: float = 0.0, method: str = "hybrid", *, needle: Needle | None = None) -> bool:
        """Whether the needle (``needle.radius`` + ``margin``) swept along one arc stays clear and in the workspace.

        Conservative: never reports a colliding arc as free. See
        :meth:`~needle_opt.world.collision.CollisionChecker.arc_is_free` for ``method`` and the bound.
        ``needle`` defaults to ``Needle()`` (radius 0.5 mm). ``triplet`` is ``(theta rad, length mm
        in [0, MAX_NEEDLE_LENGTH], curvature 1/mm in [0, MAX_CURVATURE])``; ``margin`` is in mm (>= 0).
        """
        pose, triplet, margin, needle = _check_arc_query(pose, triplet, margin, method, needle)
        return self.collision_checker.arc_is_free(pose, triplet, needle.radius, margin, method)

    def path_is_free(self, path, margin: float = 0.0, method: str = "hybrid", *, needle: Needle | None = None) -> bool:
        """Whether every arc of ``path`` is free (see :meth:`arc_is_free`)."""
        if not (hasattr(path, "triplets") and hasattr(path, "positions") and hasattr(path, "quaternions")):
            raise ScenarioError(f"path must be a needle_opt.Path, got {type(path).__name__}")
        _, _, margin, needle = _check_arc_query(None, None, margin, method, needle)
        return self.collision_checker.path_is_free(path, needle.radius, margin, method)

    # ------------------------------------------------------------------------- variants / sampling
    def with_target(self, target: Any) -> "Scene":
        """A copy of this scene with another target (validated; same :attr:`anatomy_digest`)."""
        return dataclasses.replace(self, target=target)

    def sample_target(self, rng: np.random.Generator, min_clearance: float = 1.5, max_tries: int = 10000) -> np.ndarray:
        """A random target in :attr:`target_region` with obstacle clearance ``>= min_clearance`` mm
        (default: a 0.5 mm needle radius plus the default 1 mm planning margin)."""
        if self.target_region is None:
            raise ScenarioError(f"scene {self.name!r} has no target_region to sample targets from")
        _check_rng(rng)
        need = as_float("min_clearance", min_clearance, ScenarioError, high=MAX_COORDINATE)
        max_tries = as_int("max_tries", max_tries, ScenarioError, low=1, high=1_000_000)
        for _ in range(max_tries):
            point = self.target_region.sample(rng)
            if float(self._clearance(point[None])[0]) >= need:
                return point
        raise ScenarioError(f"no point of target_region has clearance >= {need} mm after {max_tries} draws")

    # ------------------------------------------------------------------------- files
    def to_dict(self, base_dir: FilePath | None = None) -> dict[str, Any]:
        """Plain-data form matching the TOML schema (file paths relative to ``base_dir``)."""
        d: dict[str, Any] = {"name": self.name, "target": self.target.tolist()}
        if self.axes != DEFAULT_AXES:
            d["axes"] = list(self.axes)
        d["workspace"] = _with_name({"lower": self.workspace.lower.tolist(), "upper": self.workspace.upper.tolist()}, self.workspace.name)
        d["entry_zone"] = self.entry_zone.to_dict(base_dir)
        if self.target_region is not None:
            d["target_region"] = _with_name({"lower": self.target_region.lower.tolist(), "upper": self.target_region.upper.tolist()}, self.target_region.name)
        d["obstacles"] = [o.to_dict(base_dir) for o in self.obstacles]
        return d

    def to_toml(self, file: str | FilePath | None = None) -> str:
        """Serialise to TOML (the format :func:`load_scene` reads); also written to ``file`` if given
        (file-backed obstacles are then referenced relative to that file's folder)."""
        base = None if file is None else FilePath(file).resolve().parent
        text = _toml.dumps(self.to_dict(base))
        if file is not None:
            FilePath(file).write_text(text, encoding="utf-8")
        return text

    def summary(self) -> dict[str, Any]:
        """Key facts for reports: obstacle count, entry-to-target depth, straight-line clearance
        of the centre line (mm; subtract the needle radius for the shaft's clearance)."""
        line = np.linspace(self.entry_center, self.target, 2001)
        per_obstacle = self.obstacle_distances(line).min(axis=0) if self.obstacles else np.zeros(0)
        return {
            "name": self.name,
            "obstacles": len(self.obstacles),
            "obstacle_kinds": sorted({o.kind for o in self.obstacles}),
            "entry_to_target_mm": float(np.linalg.norm(self.target - self.entry_center)),
            "straight_line_clearance_mm": float(per_obstacle.min()) if self.obstacles else math.inf,
            "straight_line_blocked_by": self.obstacles[int(np.argmin(per_obstacle))].label if self.obstacles else "",
            "target_clearance_mm": float(self._clearance(self.target[None])[0]) if self.obstacles else math.inf,
            "digest": self.digest[:12],
        }


def _check_arc_query(pose: Any, triplet: Any, margin: Any, method: Any, needle: Any) -> tuple[Any, Any, float, Needle]:
    """Validate the arguments of :meth:`Scene.arc_is_free` / :meth:`Scene.path_is_free` once, at
    the boundary (the checker's array-level methods trust their inputs)."""
    from needle_opt.model.kinematics import Pose, Triplet, check_controls

    if pose is not None and not isinstance(pose, Pose):
        raise ScenarioError(f"pose must be a needle_opt.Pose, got {type(pose).__name__}")
    if triplet is not None:
        if isinstance(triplet, (str, bytes)) or not hasattr(triplet, "__len__") or len(triplet) != 3:
            raise ScenarioError(f"triplet must be (theta, length, curvature), got {_fmt(triplet)}")
        try:
            triplet = Triplet(*check_controls(*triplet, where="triplet "))
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None
    margin = as_float("margin", margin, ScenarioError, nonnegative=True, high=1000.0)
    if method not in ("hybrid", "fcl"):
        raise ScenarioError(f"method must be 'hybrid' or 'fcl', got {method!r:.40}")
    if needle is None:
        needle = Needle()
    elif not isinstance(needle, Needle):
        raise ScenarioError(f"needle must be a needle_opt.Needle, got {type(needle).__name__}")
    return pose, triplet, margin, needle


def _check_rng(rng: Any) -> None:
    if not isinstance(rng, np.random.Generator):
        raise ScenarioError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")


#: Smallest workspace extent (mm) a scene may have: a needle insertion is millimetres to decimetres
#: long, so a scene smaller than this was written in metres (a 90 mm brain as 0.09).
MIN_SCENE_EXTENT_MM = 5.0
#: Largest plausible entry-to-target distance, mm (longer: metres written as millimetres ... or a
#: typing mistake; a needle is at most this long).
MAX_SCENE_DEPTH_MM = 2000.0


def _check_units(workspace: Box, target: np.ndarray, entry_zone: Any) -> None:
    """Refuse a scene whose sizes say another unit than mm (see the two limits above)."""
    extent = float(np.max(workspace.upper - workspace.lower))
    if extent < MIN_SCENE_EXTENT_MM:
        raise ScenarioError(
            f"the workspace is only {extent:.3g} mm across (largest side); needle-opt works in millimetres: "
            f"a scene written in metres must be scaled by 1000 (a brain is about 150 mm, not 0.15)"
        )
    depth = float(np.linalg.norm(target - entry_zone.center))
    if depth > MAX_SCENE_DEPTH_MM:
        raise ScenarioError(f"the target lies {depth:.4g} mm from the entry zone, more than any needle ({MAX_SCENE_DEPTH_MM:g} mm); are the sizes in mm?")


def _hash(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _axes(value: Any) -> tuple[str, str, str]:
    """Three printable one-line, non-empty labels (the ``axes`` field)."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)) or len(value) != 3:
        raise ScenarioError(f"scene axes must be three labels (x, y, z), got {value!r:.80}")
    for label in value:
        if not check_name("scene axes", label).strip():
            raise ScenarioError(f"scene axes labels must not be empty, got {list(value)!r:.80}")
    return tuple(value)


def _with_name(d: dict[str, Any], name: str) -> dict[str, Any]:
    return {"name": name, **d} if name else d


# ----------------------------------------------------------------------------------- TOML I/O

_SCENE_KEYS = {"name", "axes", "target", "workspace", "entry_zone", "target_region", "obstacles"}


def _check_keys(where: str, table: Any, allowed: set[str], required: set[str]) -> None:
    if not isinstance(table, dict):
        raise ScenarioError(f"{where} must be a table, got {table!r:.80}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ScenarioError(f"unknown key {unknown[0]!r} in {where} (allowed: {', '.join(sorted(allowed))})")
    missing = sorted(required - set(table))
    if missing:
        keys = ", ".join(repr(k) for k in missing)
        raise ScenarioError(f"missing key{'s' if len(missing) > 1 else ''} {keys} in {where}")


def _region(where: str, table: Any, default_name: str) -> Box:
    _check_keys(where, table, {"lower", "upper", "name"}, {"lower", "upper"})
    return Box(table["lower"], table["upper"], name=check_name(where, table.get("name", default_name)))


def scene_from_dict(data: dict[str, Any], base_dir: str | FilePath | None = None) -> Scene:
    """Build a :class:`Scene` from plain data (the TOML schema); unknown keys raise :class:`ScenarioError`.

    File-backed obstacles (meshes, label maps) resolve relative paths from ``base_dir``.
    """
    if isinstance(data, dict) and "needle_radius" in data:
        raise ScenarioError(
            "scene key 'needle_radius' is no longer part of a scene: the radius belongs to the needle "
            "(needle_opt.Needle(radius=...), CLI --needle-radius); remove it from the scene file"
        )
    _check_keys("scene", data, _SCENE_KEYS, {"workspace", "entry_zone", "target"})
    base = None if base_dir is None else FilePath(base_dir)
    workspace = _region("workspace", data["workspace"], "workspace")
    entry = shape_from_dict("entry_zone", data["entry_zone"], ("sphere", "box"), base)
    region = _region("target_region", data["target_region"], "target_region") if "target_region" in data else None
    raw_obstacles = data.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise ScenarioError("obstacles must be an array of tables ([[obstacles]])")
    obstacles = tuple(shape_from_dict(f"obstacles[{i}]", o, None, base) for i, o in enumerate(raw_obstacles))
    return Scene(
        workspace=workspace,
        obstacles=obstacles,
        entry_zone=entry,
        target=data["target"],
        target_region=region,
        name=check_name("scene", data.get("name", "")),
        axes=data.get("axes", DEFAULT_AXES),
    )


def load_scene(file: str | FilePath) -> Scene:
    """Read a scene TOML file (see ``needle_opt/scenes/dbs.toml`` for the schema)."""
    text = read_text_file(file, "scene file")
    return _load_scene_text(text, str(file), FilePath(file).resolve().parent)


def _load_scene_text(text: str, where: str, base_dir: FilePath | None = None) -> Scene:
    return scene_from_dict(parse_toml(text, where), base_dir)


def random_scene(
    rng: np.random.Generator,
    n_obstacles: int = 12,
    depth: float = 80.0,
    spread: float = 18.0,
    entry_radius: float = 5.0,
    keep_clear: float = 4.0,
) -> Scene:
    """A random obstacle field between an entry zone at the origin and a target ``depth`` mm along x.

    Spheres, cylinders and truncated cones (radii 2–7 mm) are scattered in the corridor
    ``x in [10, depth - 5]``, ``|y|, |z| <= spread``; any obstacle closer than ``keep_clear`` mm to the
    entry zone or the target is redrawn. Used by tests and studies as scenes unlike the DBS one.
    """
    _check_rng(rng)
    n_obstacles = as_int("n_obstacles", n_obstacles, ScenarioError, low=0, high=1000)
    depth = as_float("depth", depth, ScenarioError, low=20.0, high=MAX_COORDINATE)
    spread = as_float("spread", spread, ScenarioError, positive=True, high=MAX_COORDINATE)
    entry_radius = as_float("entry_radius", entry_radius, ScenarioError, positive=True, high=MAX_COORDINATE)
    keep_clear = as_float("keep_clear", keep_clear, ScenarioError, nonnegative=True, high=MAX_COORDINATE)
    target = np.array([depth, 0.0, 0.0])
    zone = Sphere([0.0, 0.0, 0.0], entry_radius, name="entry zone")
    obstacles: list[Obstacle] = []
    draws = 0
    while len(obstacles) < n_obstacles:
        draws += 1
        if draws > 1000 * (n_obstacles + 1):  # the corridor cannot hold them: say so, do not spin
            raise ScenarioError(f"random_scene placed only {len(obstacles)} of {n_obstacles} obstacles in {draws - 1} draws (spread {spread:g} mm, keep_clear {keep_clear:g} mm)")
        center = rng.uniform([10.0, -spread, -spread], [depth - 5.0, spread, spread])
        kind = rng.integers(3)
        radius = float(rng.uniform(2.0, 7.0))
        if kind == 0:
            obstacle: Obstacle = Sphere(center, radius, name=f"sphere {len(obstacles)}")
        else:
            axis = rng.normal(size=3)
            axis *= rng.uniform(4.0, 15.0) / np.linalg.norm(axis)
            if kind == 1:
                obstacle = Cylinder(center - axis, center + axis, radius, name=f"cylinder {len(obstacles)}")
            else:
                obstacle = TruncatedCone(center - axis, center + axis, radius, float(rng.uniform(1.0, 6.0)), name=f"cone {len(obstacles)}")
        if float(obstacle._sdf(target[None])[0]) < keep_clear or float(obstacle._sdf(zone.center[None])[0]) < entry_radius + keep_clear:
            continue
        obstacles.append(obstacle)
    return Scene(
        workspace=Box([-10.0, -40.0, -40.0], [depth + 15.0, 40.0, 40.0], name="workspace"),
        obstacles=tuple(obstacles),
        entry_zone=zone,
        target=target,
        target_region=Box([depth - 4.0, -4.0, -4.0], [depth + 4.0, 4.0, 4.0], name="target_region"),
        name="random",
        axes=("x: depth", "y", "z"),
    )


def dbs_scene() -> Scene:
    """The default deep-brain-stimulation scene: Kocher's point → subthalamic nucleus (see dbs.toml)."""
    text = resources.files("needle_opt").joinpath("world/scenes/dbs.toml").read_text()
    return _load_scene_text(text, "needle_opt/scenes/dbs.toml")
