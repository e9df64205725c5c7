"""Scenes: a cuboid workspace, obstacles built from primitives, an entry zone and a target.

Every primitive has an exact, vectorised signed distance ``distance(points) -> (N,)`` in mm
(negative inside). :meth:`Scene.clearance` is the minimum over obstacles. Swept-needle collision
checks (python-fcl) live in :mod:`needle_opt.collision` and are reached through
:meth:`Scene.arc_is_free` / :meth:`Scene.path_is_free`.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path as FilePath
from typing import Any, ClassVar, Union

import numpy as np

from ._validation import as_array, as_float
from .errors import ScenarioError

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


def _vec(name: str, value: Any) -> np.ndarray:
    v = as_array(name, value, (3,), ScenarioError)
    v.setflags(write=False)
    return v


def _points(points: Any) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.shape[-1:] != (3,):
        raise ScenarioError(f"points must have shape (..., 3), got {p.shape}")
    return p


def _segment_distance_2d(px, py, ax, ay, bx, by):
    """Distance from 2D points to the segment a–b (arrays broadcast)."""
    dx, dy = bx - ax, by - ay
    t = np.clip(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    return np.hypot(px - ax - t * dx, py - ay - t * dy)


def _frustum_sdf(points: np.ndarray, start: np.ndarray, axis: np.ndarray, height: float, r0: float, r1: float) -> np.ndarray:
    """Exact signed distance to a solid of revolution with a trapezoidal profile (flat caps).

    In the meridian half-plane (axial ``t``, radial ``rho >= 0``) the profile is the trapezoid
    (0,0)–(r0,0)–(r1,h)–(0,h); the nearest surface point lies in the same half-plane, so the
    3D distance is the 2D distance to the three non-axis edges (the axis edge is not a surface).
    """
    rel = points - start
    t = rel @ axis
    rho = np.linalg.norm(rel - t[..., None] * axis, axis=-1)
    d_bottom = _segment_distance_2d(rho, t, 0.0, 0.0, r0, 0.0)
    d_side = _segment_distance_2d(rho, t, r0, 0.0, r1, height)
    d_top = _segment_distance_2d(rho, t, r1, height, 0.0, height)
    unsigned = np.minimum(np.minimum(d_bottom, d_side), d_top)
    inside = (t >= 0.0) & (t <= height) & (rho <= r0 + (r1 - r0) * t / height)
    return np.where(inside, -unsigned, unsigned)


@dataclass(frozen=True, eq=False)
class Box:
    """Axis-aligned box ``lower <= p <= upper`` (mm). Used for workspaces, zones and obstacles."""

    lower: np.ndarray
    upper: np.ndarray
    name: str = ""
    kind: ClassVar[str] = "box"

    def __post_init__(self) -> None:
        lower, upper = _vec("box lower", self.lower), _vec("box upper", self.upper)
        if np.any(lower >= upper):
            raise ScenarioError(f"box{_label(self.name)} lower must be < upper on every axis, got lower={lower.tolist()} upper={upper.tolist()}")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)

    @property
    def center(self) -> np.ndarray:
        """Box centre, mm."""
        return 0.5 * (self.lower + self.upper)

    @property
    def size(self) -> np.ndarray:
        """Edge lengths, mm."""
        return self.upper - self.lower

    def _sdf(self, p: np.ndarray) -> np.ndarray:
        q = np.abs(p - self.center) - 0.5 * self.size
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(np.max(q, axis=-1), 0.0)

    def distance(self, points: Any) -> np.ndarray:
        """Exact signed distance (mm, negative inside) of points (..., 3)."""
        return self._sdf(_points(points))

    def contains(self, points: Any, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 3) lie inside the box shrunk by ``margin`` mm."""
        p = _points(points)
        return np.all((p >= self.lower + margin) & (p <= self.upper - margin), axis=-1)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box ``(lower, upper)``."""
        return self.lower, self.upper

    def sample(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        """Uniform random points inside the box, shape (3,) or (n, 3)."""
        size = None if n is None else (n, 3)
        return rng.uniform(self.lower, self.upper, size=size)

    def to_dict(self) -> dict[str, Any]:
        return _with_name({"type": self.kind, "lower": self.lower.tolist(), "upper": self.upper.tolist()}, self.name)


@dataclass(frozen=True, eq=False)
class Sphere:
    """Sphere with ``center`` (mm) and ``radius`` (mm, > 0)."""

    center: np.ndarray
    radius: float
    name: str = ""
    kind: ClassVar[str] = "sphere"

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec(f"sphere{_label(self.name)} center", self.center))
        object.__setattr__(self, "radius", as_float(f"sphere{_label(self.name)} radius", self.radius, ScenarioError, positive=True))

    def _sdf(self, p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - self.center, axis=-1) - self.radius

    def distance(self, points: Any) -> np.ndarray:
        """Exact signed distance (mm, negative inside) of points (..., 3)."""
        return self._sdf(_points(points))

    def contains(self, points: Any, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 3) lie inside the sphere shrunk by ``margin`` mm."""
        return self._sdf(_points(points)) <= -margin

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.center - self.radius, self.center + self.radius

    def sample(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        """Uniform random points inside the ball, shape (3,) or (n, 3)."""
        m = 1 if n is None else n
        direction = rng.normal(size=(m, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        radius = self.radius * rng.uniform(size=(m, 1)) ** (1.0 / 3.0)
        pts = self.center + direction * radius
        return pts[0] if n is None else pts

    def to_dict(self) -> dict[str, Any]:
        return _with_name({"type": self.kind, "center": self.center.tolist(), "radius": self.radius}, self.name)


class _Revolved:
    """Shared geometry of the axis-symmetric primitives (cylinder, truncated cone)."""

    start: np.ndarray
    end: np.ndarray

    @property
    def height(self) -> float:
        """Axis length, mm."""
        return float(np.linalg.norm(self.end - self.start))

    @property
    def axis(self) -> np.ndarray:
        """Unit axis from start to end."""
        return (self.end - self.start) / self.height

    def _sdf(self, p: np.ndarray) -> np.ndarray:
        return _frustum_sdf(p, self.start, self.axis, self.height, self.start_radius, self.end_radius)

    def distance(self, points: Any) -> np.ndarray:
        """Exact signed distance (mm, negative inside) of points (..., 3)."""
        return self._sdf(_points(points))

    def contains(self, points: Any, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 3) lie inside the solid (by axial and radial coordinates, not
        through the distance), with ``margin`` mm of depth on every side."""
        p = _points(points)
        rel = p - self.start
        t = rel @ self.axis
        rho = np.linalg.norm(rel - t[..., None] * self.axis, axis=-1)
        allowed = self.start_radius + (self.end_radius - self.start_radius) * t / self.height
        # the slanted side's normal is tilted: a margin measured along it shrinks the radius more
        slope = math.hypot(1.0, (self.end_radius - self.start_radius) / self.height)
        return (t >= margin) & (t <= self.height - margin) & (rho <= allowed - margin * slope)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact axis-aligned bounding box of the two end discs (half-extent ``r sqrt(1 - a_i^2)``)."""
        spread = np.sqrt(np.maximum(0.0, 1.0 - self.axis**2))
        ext0, ext1 = self.start_radius * spread, self.end_radius * spread
        return np.minimum(self.start - ext0, self.end - ext1), np.maximum(self.start + ext0, self.end + ext1)

    def _check_axis(self, label: str) -> None:
        start, end = _vec(f"{label} start", self.start), _vec(f"{label} end", self.end)
        if np.linalg.norm(end - start) < 1e-9:
            raise ScenarioError(f"{label} start and end must differ (zero-length axis), got {start.tolist()}")
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "end", end)


@dataclass(frozen=True, eq=False)
class TruncatedCone(_Revolved):
    """Truncated cone with flat caps from ``start`` (radius ``start_radius``) to ``end`` (``end_radius``), mm."""

    start: np.ndarray
    end: np.ndarray
    start_radius: float
    end_radius: float
    name: str = ""
    kind: ClassVar[str] = "truncated_cone"

    def __post_init__(self) -> None:
        label = f"{self.kind}{_label(self.name)}"
        self._check_axis(label)
        object.__setattr__(self, "start_radius", as_float(f"{label} start_radius", self.start_radius, ScenarioError, positive=True))
        object.__setattr__(self, "end_radius", as_float(f"{label} end_radius", self.end_radius, ScenarioError, positive=True))

    def to_dict(self) -> dict[str, Any]:
        return _with_name(
            {
                "type": self.kind,
                "start": self.start.tolist(),
                "end": self.end.tolist(),
                "start_radius": self.start_radius,
                "end_radius": self.end_radius,
            },
            self.name,
        )


@dataclass(frozen=True, eq=False)
class Cylinder(_Revolved):
    """Cylinder with flat caps from ``start`` to ``end`` with ``radius`` (mm)."""

    start: np.ndarray
    end: np.ndarray
    radius: float
    name: str = ""
    kind: ClassVar[str] = "cylinder"

    def __post_init__(self) -> None:
        label = f"{self.kind}{_label(self.name)}"
        self._check_axis(label)
        object.__setattr__(self, "radius", as_float(f"{label} radius", self.radius, ScenarioError, positive=True))

    @property
    def start_radius(self) -> float:
        return self.radius

    @property
    def end_radius(self) -> float:
        return self.radius

    def to_dict(self) -> dict[str, Any]:
        return _with_name(
            {"type": self.kind, "start": self.start.tolist(), "end": self.end.tolist(), "radius": self.radius}, self.name
        )


Obstacle = Union[Sphere, Cylinder, TruncatedCone, Box]
_OBSTACLE_TYPES = (Sphere, Cylinder, TruncatedCone, Box)


def _label(name: str) -> str:
    return f" {name!r}" if name else ""


def _with_name(d: dict[str, Any], name: str) -> dict[str, Any]:
    return {"name": name, **d} if name else d


@dataclass(frozen=True, eq=False)
class Scene:
    """A needle-steering scene (all lengths in mm).

    Parameters
    ----------
    workspace : Box
        Cuboid the needle must stay inside.
    obstacles : sequence of Sphere, Cylinder, TruncatedCone or Box
        Structures to avoid.
    entry_zone : Sphere or Box
        Where the insertion may start (the paper's relaxed entry); must lie inside the workspace.
    target : array_like, shape (3,)
        The point to reach; inside the workspace and outside every obstacle.
    needle_radius : float
        Needle radius, mm (> 0).
    target_region : Box, optional
        Region random targets are drawn from (studies); inside the workspace.
    name : str
        Label for reports.
    """

    workspace: Box
    obstacles: tuple[Obstacle, ...]
    entry_zone: Sphere | Box
    target: np.ndarray
    needle_radius: float = 0.5
    target_region: Box | None = None
    name: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.workspace, Box):
            raise ScenarioError(f"workspace must be a Box, got {type(self.workspace).__name__}")
        obstacles = tuple(self.obstacles)
        for i, obstacle in enumerate(obstacles):
            if not isinstance(obstacle, _OBSTACLE_TYPES):
                raise ScenarioError(f"obstacles[{i}] must be a Sphere, Cylinder, TruncatedCone or Box, got {type(obstacle).__name__}")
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
        object.__setattr__(self, "needle_radius", as_float("needle_radius", self.needle_radius, ScenarioError, positive=True))
        if not bool(self.workspace.contains(target)):
            raise ScenarioError(f"target {target.tolist()} lies outside the workspace {self.workspace.lower.tolist()}..{self.workspace.upper.tolist()}")
        for obstacle in obstacles:
            if float(obstacle._sdf(target)) < 0.0:
                raise ScenarioError(f"target {target.tolist()} lies inside obstacle {obstacle.name or obstacle.kind!r}")
        if self.target_region is not None:
            if not isinstance(self.target_region, Box):
                raise ScenarioError(f"target_region must be a Box or None, got {type(self.target_region).__name__}")
            if np.any(self.target_region.lower < self.workspace.lower) or np.any(self.target_region.upper > self.workspace.upper):
                raise ScenarioError("target_region must lie inside the workspace")
        if not isinstance(self.name, str):
            raise ScenarioError(f"name must be a string, got {self.name!r}")

    # ------------------------------------------------------------------------- geometry
    def clearance(self, points: Any) -> np.ndarray:
        """Exact signed distance (mm) from points (..., 3) to the nearest obstacle surface.

        Negative inside an obstacle; ``+inf`` when the scene has no obstacles.
        """
        p = _points(points)
        if not np.all(np.isfinite(p)):
            raise ScenarioError("points must be finite")
        return self._clearance(p)

    def _clearance(self, p: np.ndarray) -> np.ndarray:
        result = np.full(p.shape[:-1], np.inf)
        for obstacle in self.obstacles:
            result = np.minimum(result, obstacle._sdf(p))
        return result

    def obstacle_distances(self, points: Any) -> np.ndarray:
        """Signed distance of points (M, 3) to each obstacle, shape (M, n_obstacles), mm."""
        p = _points(points)
        return np.stack([o._sdf(p) for o in self.obstacles], axis=-1) if self.obstacles else np.zeros(p.shape[:-1] + (0,))

    def in_workspace(self, points: Any, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 3) lie inside the workspace shrunk by ``margin`` mm."""
        return self.workspace.contains(points, margin)

    def in_entry_zone(self, points: Any, tolerance: float = 1e-9) -> np.ndarray:
        """Whether points (..., 3) lie inside the entry zone (within ``tolerance`` mm)."""
        return self.entry_zone.distance(points) <= tolerance

    @property
    def entry_center(self) -> np.ndarray:
        """Centre of the entry zone, mm."""
        return self.entry_zone.center

    # ------------------------------------------------------------------------- collision (fcl)
    @cached_property
    def collision_checker(self):
        """The python-fcl swept-needle checker of this scene (built on first use)."""
        from .collision import CollisionChecker

        return CollisionChecker(self)

    def arc_is_free(self, pose, triplet, margin: float = 0.0, method: str = "hybrid") -> bool:
        """Whether the needle (radius + ``margin``) swept along one arc stays clear and in the workspace.

        Conservative: never reports a colliding arc as free; may report "collides" for arcs that
        pass within the sagitta inflation band (<= 0.02 mm) or the circumscribed-cone slack
        (< 0.5 % of the cone radius). See :meth:`CollisionChecker.arc_is_free` for ``method``.
        """
        return self.collision_checker.arc_is_free(pose, triplet, margin, method)

    def path_is_free(self, path, margin: float = 0.0, method: str = "hybrid") -> bool:
        """Whether every arc of ``path`` is free (see :meth:`arc_is_free`)."""
        return self.collision_checker.path_is_free(path, margin, method)

    # ------------------------------------------------------------------------- variants / sampling
    def with_target(self, target: Any) -> "Scene":
        """A copy of this scene with another target (validated)."""
        return dataclasses.replace(self, target=target)

    def sample_target(self, rng: np.random.Generator, min_clearance: float | None = None, max_tries: int = 10000) -> np.ndarray:
        """A random target in :attr:`target_region` with obstacle clearance ``>= min_clearance``.

        ``min_clearance`` defaults to the needle radius plus 1 mm (the default planning margin).
        """
        if self.target_region is None:
            raise ScenarioError(f"scene {self.name!r} has no target_region to sample targets from")
        need = self.needle_radius + 1.0 if min_clearance is None else float(min_clearance)
        for _ in range(max_tries):
            point = self.target_region.sample(rng)
            if float(self._clearance(point)) >= need:
                return point
        raise ScenarioError(f"no point of target_region has clearance >= {need} mm after {max_tries} draws")

    # ------------------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        """Plain-data form matching the TOML schema."""
        d: dict[str, Any] = {"name": self.name, "needle_radius": self.needle_radius, "target": self.target.tolist()}
        d["workspace"] = {"lower": self.workspace.lower.tolist(), "upper": self.workspace.upper.tolist()}
        d["entry_zone"] = self.entry_zone.to_dict()
        if self.target_region is not None:
            d["target_region"] = {"lower": self.target_region.lower.tolist(), "upper": self.target_region.upper.tolist()}
        d["obstacles"] = [o.to_dict() for o in self.obstacles]
        return d

    def to_toml(self, file: str | FilePath | None = None) -> str:
        """Serialise to TOML (the format :func:`load_scene` reads); also written to ``file`` if given."""
        text = _dump_toml(self.to_dict())
        if file is not None:
            FilePath(file).write_text(text)
        return text

    def summary(self) -> dict[str, Any]:
        """Key facts for reports: obstacle count, entry-to-target depth, straight-line clearance."""
        line = np.linspace(self.entry_center, self.target, 2001)
        per_obstacle = self.obstacle_distances(line).min(axis=0)  # closest approach of the line to each
        return {
            "name": self.name,
            "obstacles": len(self.obstacles),
            "obstacle_kinds": sorted({o.kind for o in self.obstacles}),
            "entry_to_target_mm": float(np.linalg.norm(self.target - self.entry_center)),
            "straight_line_clearance_mm": float(per_obstacle.min() - self.needle_radius) if self.obstacles else math.inf,
            "straight_line_blocked_by": self.obstacles[int(np.argmin(per_obstacle))].name if self.obstacles else "",
            "target_clearance_mm": float(self._clearance(self.target)) if self.obstacles else math.inf,
        }


# ----------------------------------------------------------------------------------- TOML I/O

_SCENE_KEYS = {"name", "needle_radius", "target", "workspace", "entry_zone", "target_region", "obstacles"}
_FIELDS = {
    "box": {"lower", "upper"},
    "sphere": {"center", "radius"},
    "cylinder": {"start", "end", "radius"},
    "truncated_cone": {"start", "end", "start_radius", "end_radius"},
}
_CLASSES = {"box": Box, "sphere": Sphere, "cylinder": Cylinder, "truncated_cone": TruncatedCone}


def _check_keys(where: str, table: Any, allowed: set[str], required: set[str]) -> None:
    if not isinstance(table, dict):
        raise ScenarioError(f"{where} must be a table, got {table!r}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ScenarioError(f"unknown key {unknown[0]!r} in {where} (allowed: {', '.join(sorted(allowed))})")
    missing = sorted(required - set(table))
    if missing:
        keys = ", ".join(repr(k) for k in missing)
        raise ScenarioError(f"missing key{'s' if len(missing) > 1 else ''} {keys} in {where}")


def _primitive(where: str, table: Any, allowed_types: tuple[str, ...]) -> Obstacle:
    if not isinstance(table, dict) or "type" not in table:
        raise ScenarioError(f"{where} needs a 'type' (one of {', '.join(allowed_types)})")
    kind = table["type"]
    if kind not in allowed_types:
        raise ScenarioError(f"{where} type must be one of {', '.join(allowed_types)}, got {kind!r}")
    _check_keys(where, table, _FIELDS[kind] | {"type", "name"}, _FIELDS[kind])
    kwargs = {k: v for k, v in table.items() if k != "type"}
    if "name" in kwargs and not isinstance(kwargs["name"], str):
        raise ScenarioError(f"{where} name must be a string, got {kwargs['name']!r}")
    return _CLASSES[kind](**kwargs)


def scene_from_dict(data: dict[str, Any]) -> Scene:
    """Build a :class:`Scene` from plain data (the TOML schema); unknown keys raise :class:`ScenarioError`."""
    _check_keys("scene", data, _SCENE_KEYS, {"workspace", "entry_zone", "target"})
    _check_keys("workspace", data["workspace"], {"lower", "upper", "name"}, {"lower", "upper"})
    workspace = Box(data["workspace"]["lower"], data["workspace"]["upper"], name="workspace")
    entry = _primitive("entry_zone", data["entry_zone"], ("sphere", "box"))
    region = None
    if "target_region" in data:
        _check_keys("target_region", data["target_region"], {"lower", "upper", "name"}, {"lower", "upper"})
        region = Box(data["target_region"]["lower"], data["target_region"]["upper"], name="target_region")
    raw_obstacles = data.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise ScenarioError("obstacles must be an array of tables ([[obstacles]])")
    obstacles = tuple(_primitive(f"obstacles[{i}]", o, tuple(_FIELDS)) for i, o in enumerate(raw_obstacles))
    name = data.get("name", "")
    return Scene(
        workspace=workspace,
        obstacles=obstacles,
        entry_zone=entry,
        target=data["target"],
        needle_radius=data.get("needle_radius", 0.5),
        target_region=region,
        name=name,
    )


def load_scene(file: str | FilePath) -> Scene:
    """Read a scene TOML file (see ``needle_opt/scenes/dbs.toml`` for the schema)."""
    try:
        text = FilePath(file).read_text()
    except OSError as exc:
        raise ScenarioError(f"cannot read scene file {str(file)!r}: {exc.strerror}") from None
    return _load_scene_text(text, str(file))


def _load_scene_text(text: str, where: str) -> Scene:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"malformed TOML in {where}: {exc}") from None
    return scene_from_dict(data)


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
    target = np.array([depth, 0.0, 0.0])
    zone = Sphere([0.0, 0.0, 0.0], entry_radius, name="entry zone")
    obstacles: list[Obstacle] = []
    while len(obstacles) < n_obstacles:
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
        if float(obstacle._sdf(target)) < keep_clear or float(obstacle._sdf(zone.center)) < entry_radius + keep_clear:
            continue
        obstacles.append(obstacle)
    return Scene(
        workspace=Box([-10.0, -40.0, -40.0], [depth + 15.0, 40.0, 40.0], name="workspace"),
        obstacles=tuple(obstacles),
        entry_zone=zone,
        target=target,
        needle_radius=0.5,
        target_region=Box([depth - 4.0, -4.0, -4.0], [depth + 4.0, 4.0, 4.0], name="target_region"),
        name="random",
    )


def dbs_scene() -> Scene:
    """The default deep-brain-stimulation scene: Kocher's point → subthalamic nucleus (see dbs.toml)."""
    text = resources.files("needle_opt").joinpath("scenes/dbs.toml").read_text()
    return _load_scene_text(text, "needle_opt/scenes/dbs.toml")


def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _dump_toml(d: dict[str, Any]) -> str:
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, (dict, list)) or (isinstance(v, list) and not (v and isinstance(v[0], dict)))]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    for k, v in d.items():
        if isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines += ["", f"[[{k}]]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"
