"""Obstacle kinds: one class per kind, owning everything the rest of needle-opt asks of a shape.

Every kind implements the :class:`Shape` interface:

``_sdf(points)``
    Signed distance (mm, negative inside) of trusted points (..., 3); ``distance(points)`` is the
    validated public form. Exact for the primitives; a kind whose distance is approximate (a voxel
    label map) states the bound in :attr:`Shape.distance_error` (reported − true ≤ bound), and every
    verdict that says "free" subtracts it.
``casadi_distance(p)``
    The same distance as a CasADi expression of a 3-vector (for the smoother and the MPC).
``fcl_object()``
    A python-fcl collision object that *contains* the shape (conservative), or ``None`` when the kind
    has none (the swept checks then rely on certified distance sampling alone).
``bounds()``, ``contains(points, margin)``, ``surface_mesh()``
    Axis-aligned bounds, an inside test, and a triangle mesh for display.
``to_dict(base_dir)`` / ``from_dict(table, where, base_dir)``
    The TOML form (``type = kind``); file-backed kinds resolve relative paths from ``base_dir``.

Adding a kind is one subclass here with a unique ``kind``: it registers itself in :data:`SHAPES`, and
scene files, collision checks, verification, smoothing, the MPC, plots and the viewer use it unchanged.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path as FilePath
from typing import Any, ClassVar

import casadi as ca
import fcl
import numpy as np

from needle_opt._validation import _fmt, MAX_COORDINATE, FrozenState, as_array, as_float, as_points, frozen
from needle_opt.errors import ScenarioError
from needle_opt.model import _jit
from needle_opt.model._jit import clip01, maximum, minimum

__all__ = ["Shape", "SHAPES", "Box", "Sphere", "Cylinder", "TruncatedCone", "shape_from_dict", "check_name"]

#: Every registered obstacle kind by its TOML ``type``.
SHAPES: dict[str, type["Shape"]] = {}

#: Sides of the polygon circumscribing each end disc of a truncated cone (fcl convex).
CONE_SIDES = 32
_EPS = 1e-12


def check_name(where: str, name: Any) -> str:
    """A name that survives TOML and reports: a string of printable characters (no newlines)."""
    if not isinstance(name, str):
        raise ScenarioError(f"{where} name must be a string, got {_fmt(name)}")
    if any((not ch.isprintable()) for ch in name):
        raise ScenarioError(f"{where} name must be printable text on one line, got {name!r}")
    return name


def _vec(name: str, value: Any) -> np.ndarray:
    return frozen(as_array(name, value, (3,), ScenarioError))


def points_array(points: Any) -> np.ndarray:
    """Points as a float array of shape (..., 3); raises :class:`ScenarioError` otherwise
    (booleans, strings and complex numbers are refused, not converted)."""
    return as_points("points", points, ScenarioError)


def _label(name: str) -> str:
    return f" {name!r}" if name else ""


def _with_name(d: dict[str, Any], name: str) -> dict[str, Any]:
    return {"name": name, **d} if name else d


def rotation_z_to(direction: np.ndarray) -> np.ndarray:
    """A rotation matrix whose third column is the unit vector along ``direction`` (3,)."""
    z = np.asarray(direction, float) / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


class Shape(FrozenState, ABC):
    """Interface of an obstacle kind (see the module docstring). Subclasses are frozen dataclasses."""

    kind: ClassVar[str]
    #: TOML keys of the kind: required and optional (besides ``type`` and ``name``).
    required_keys: ClassVar[frozenset[str]] = frozenset()
    optional_keys: ClassVar[frozenset[str]] = frozenset()
    #: Upper bound (mm) on ``_sdf(p) - true signed distance(p)``; 0 for exact distances.
    distance_error: ClassVar[float] = 0.0
    name: str

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        kind = cls.__dict__.get("kind")
        if isinstance(kind, str):
            if kind in SHAPES:
                raise TypeError(f"obstacle kind {kind!r} is already registered by {SHAPES[kind].__name__}")
            SHAPES[kind] = cls

    # -- geometry -------------------------------------------------------------------------------
    @abstractmethod
    def _sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (mm) of trusted finite points (..., 3)."""

    def distance(self, points: Any) -> np.ndarray:
        """Signed distance (mm, negative inside) of points (..., 3) (exact unless ``distance_error > 0``)."""
        p = points_array(points)
        if not np.all(np.isfinite(p)):
            raise ScenarioError("points must be finite")
        return self._sdf(p)

    def contains(self, points: Any, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 3) lie inside the shape with at least ``margin`` mm of depth."""
        return self.distance(points) <= -margin

    @abstractmethod
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box ``(lower (3,), upper (3,))``, mm."""

    @abstractmethod
    def casadi_distance(self, p: Any) -> Any:
        """CasADi expression of the signed distance (mm) at the symbolic 3-vector ``p``."""

    def fcl_object(self) -> fcl.CollisionObject | None:
        """A python-fcl object containing the shape, or ``None`` (certified sampling only)."""
        return None

    @abstractmethod
    def surface_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """A display triangulation: vertices (V, 3) mm and faces (F, 3) int."""

    @classmethod
    def batch_sdf(cls, shapes: list["Shape"], p: np.ndarray) -> np.ndarray:
        """Signed distances of points (N, 3) to several shapes of this kind, shape (N, M).

        Kinds override this with one vectorised call (it is the planner's inner loop)."""
        return np.stack([s._sdf(p) for s in shapes], axis=-1)

    @classmethod
    def batch_params(cls, shapes: list["Shape"]) -> Any:
        """What :meth:`batch_sdf_with` needs of ``shapes``, gathered once for repeated queries:
        a tuple of arrays with one row per shape (kinds with a vectorised distance), or the list
        of shapes itself. :func:`subset_params` selects rows of it."""
        return list(shapes)

    @classmethod
    def batch_sdf_with(cls, params: Any, p: np.ndarray) -> np.ndarray:
        """:meth:`batch_sdf` from :meth:`batch_params` (the same values, without gathering the
        shapes' arrays again), shape (N, M)."""
        return cls.batch_sdf(params, p)

    # -- files ----------------------------------------------------------------------------------
    @abstractmethod
    def to_dict(self, base_dir: FilePath | None = None) -> dict[str, Any]:
        """The TOML table of this shape (``type`` = :attr:`kind`)."""

    @classmethod
    def from_dict(cls, table: dict[str, Any], where: str, base_dir: FilePath | None = None) -> "Shape":
        """Build from a TOML table whose keys have been checked against the kind's keys."""
        kwargs = {k: v for k, v in table.items() if k != "type"}
        return cls(**kwargs)

    def content(self) -> dict[str, Any]:
        """Geometry-only plain data (no name, absolute file content hashes) for :attr:`Scene.digest`."""
        d = self.to_dict()
        d.pop("name", None)
        return d

    @property
    def label(self) -> str:
        """Name for reports (the kind when unnamed)."""
        return self.name or self.kind


def shape_from_dict(where: str, table: Any, allowed: tuple[str, ...] | None = None, base_dir: FilePath | None = None) -> Shape:
    """Build a registered shape from its TOML table; unknown keys/types raise :class:`ScenarioError`."""
    kinds = tuple(SHAPES) if allowed is None else allowed
    if not isinstance(table, dict) or "type" not in table:
        raise ScenarioError(f"{where} needs a 'type' (one of {', '.join(kinds)})")
    kind = table["type"]
    if not isinstance(kind, str) or kind not in kinds:
        raise ScenarioError(f"{where} type must be one of {', '.join(kinds)}, got {_fmt(kind)}")
    cls = SHAPES[kind]
    allowed_keys = cls.required_keys | cls.optional_keys | {"type", "name"}
    unknown = sorted(set(table) - allowed_keys)
    if unknown:
        raise ScenarioError(f"unknown key {unknown[0]!r} in {where} (allowed: {', '.join(sorted(allowed_keys))})")
    missing = sorted(cls.required_keys - set(table))
    if missing:
        keys = ", ".join(repr(k) for k in missing)
        raise ScenarioError(f"missing key{'s' if len(missing) > 1 else ''} {keys} in {where}")
    if "name" in table:
        check_name(where, table["name"])
    try:
        return cls.from_dict(table, where, base_dir)
    except TypeError as exc:  # a constructor refusing a value type
        raise ScenarioError(f"{where}: {exc}") from None


# --------------------------------------------------------------------------------------------- box


def _box_numpy(p: np.ndarray, center: np.ndarray, half: np.ndarray) -> np.ndarray:
    q = np.abs(p - center) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return outside + np.minimum(np.max(q, axis=-1), 0.0)


def _box_one(x, y, z, cx, cy, cz, hx, hy, hz):  # pragma: no cover - compiled
    """:func:`_box_numpy` of one point and one box (centre, half sizes), on floats."""
    q0, q1, q2 = abs(x - cx) - hx, abs(y - cy) - hy, abs(z - cz) - hz
    o0, o1, o2 = maximum(q0, 0.0), maximum(q1, 0.0), maximum(q2, 0.0)
    return math.sqrt(o0 * o0 + o1 * o1 + o2 * o2) + minimum(maximum(maximum(q0, q1), q2), 0.0)


def _box_loop(p, center, half):  # pragma: no cover - compiled
    out = np.empty(p.shape[0])
    for n in range(p.shape[0]):
        out[n] = box_distance(p[n, 0], p[n, 1], p[n, 2], center[0], center[1], center[2], half[0], half[1], half[2])
    return out


box_distance = _jit.njit(_box_one)
_box_kernel = _jit.njit(_box_loop)


def _box_cases(rng):
    cases = []
    for count in (1, 2, 7, 50):
        center, half = rng.normal(size=3) * 20.0, rng.uniform(1.0, 50.0, 3)
        p = center + rng.uniform(-1.5, 1.5, (count, 3)) * half
        p[0] = center + half * np.sign(rng.normal(size=3))  # a corner
        cases.append((p, center, half))
    return cases


@dataclass(frozen=True, eq=False)
class Box(Shape):
    """Axis-aligned box ``lower <= p <= upper`` (mm). Used for workspaces, zones and obstacles."""

    lower: np.ndarray
    upper: np.ndarray
    name: str = ""
    kind: ClassVar[str] = "box"
    required_keys: ClassVar[frozenset[str]] = frozenset({"lower", "upper"})

    def __post_init__(self) -> None:
        check_name("box", self.name)
        lower, upper = _vec(f"box{_label(self.name)} lower", self.lower), _vec(f"box{_label(self.name)} upper", self.upper)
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
        if p.ndim == 2 and p.shape[1] == 3 and p.dtype == np.float64 and _jit.agrees("Box._sdf", _box_kernel, _box_numpy, _box_cases):
            return _box_kernel(p, self.center, 0.5 * self.size)
        return _box_numpy(p, self.center, 0.5 * self.size)

    @classmethod
    def batch_sdf(cls, shapes: list["Shape"], p: np.ndarray) -> np.ndarray:
        return cls.batch_sdf_with(cls.batch_params(shapes), p)

    @classmethod
    def batch_params(cls, shapes: list["Shape"]) -> tuple[np.ndarray, np.ndarray]:
        return np.array([s.center for s in shapes]), np.array([0.5 * s.size for s in shapes])

    @classmethod
    def batch_sdf_with(cls, params: tuple[np.ndarray, np.ndarray], p: np.ndarray) -> np.ndarray:
        centers, halves = params
        q = np.abs(p[:, None, :] - centers[None]) - halves[None]
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(np.max(q, axis=-1), 0.0)

    def contains(self, points: Any, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 3) lie inside the box shrunk by ``margin`` mm."""
        p = points_array(points)
        return np.all((p >= self.lower + margin) & (p <= self.upper - margin), axis=-1)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lower, self.upper

    def sample(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        """Uniform random points inside the box, shape (3,) or (n, 3)."""
        size = None if n is None else (n, 3)
        return rng.uniform(self.lower, self.upper, size=size)

    def casadi_distance(self, p: Any) -> Any:
        q = ca.fabs(p - ca.DM(self.center)) - ca.DM(0.5 * self.size)
        return _ca_norm(ca.fmax(q, 0.0)) + ca.fmin(ca.mmax(q), 0.0)

    def fcl_object(self) -> fcl.CollisionObject:
        return fcl.CollisionObject(fcl.Box(*self.size), fcl.Transform(self.center))

    def surface_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.lower, self.upper
        v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        faces = np.array([f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))])
        return v, faces

    def edges(self) -> list[np.ndarray]:
        """The 12 edges as (2, 3) point pairs (wireframes)."""
        v, _ = self.surface_mesh()
        return [v[[i, j]] for i in range(8) for j in range(i + 1, 8) if np.sum(v[i] != v[j]) == 1]

    def to_dict(self, base_dir: FilePath | None = None) -> dict[str, Any]:
        return _with_name({"type": self.kind, "lower": self.lower.tolist(), "upper": self.upper.tolist()}, self.name)


# ------------------------------------------------------------------------------------------ sphere


@dataclass(frozen=True, eq=False)
class Sphere(Shape):
    """Sphere with ``center`` (mm) and ``radius`` (mm, > 0)."""

    center: np.ndarray
    radius: float
    name: str = ""
    kind: ClassVar[str] = "sphere"
    required_keys: ClassVar[frozenset[str]] = frozenset({"center", "radius"})

    def __post_init__(self) -> None:
        check_name("sphere", self.name)
        object.__setattr__(self, "center", _vec(f"sphere{_label(self.name)} center", self.center))
        object.__setattr__(self, "radius", as_float(f"sphere{_label(self.name)} radius", self.radius, ScenarioError, positive=True, high=MAX_COORDINATE))

    def _sdf(self, p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - self.center, axis=-1) - self.radius

    @classmethod
    def batch_sdf(cls, shapes: list["Shape"], p: np.ndarray) -> np.ndarray:
        return cls.batch_sdf_with(cls.batch_params(shapes), p)

    @classmethod
    def batch_params(cls, shapes: list["Shape"]) -> tuple[np.ndarray, np.ndarray]:
        return np.array([s.center for s in shapes]), np.array([s.radius for s in shapes])

    @classmethod
    def batch_sdf_with(cls, params: tuple[np.ndarray, np.ndarray], p: np.ndarray) -> np.ndarray:
        return _jit.choose("Sphere.batch_sdf_with", _sphere_kernel, _sphere_numpy, _sphere_cases)(p, *params)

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

    def casadi_distance(self, p: Any) -> Any:
        return _ca_norm(p - ca.DM(self.center)) - self.radius

    def fcl_object(self) -> fcl.CollisionObject:
        return fcl.CollisionObject(fcl.Sphere(self.radius), fcl.Transform(self.center))

    def surface_mesh(self, n: int = 24) -> tuple[np.ndarray, np.ndarray]:
        return _revolved_mesh(self.center - [0, 0, self.radius], self.center + [0, 0, self.radius], _sphere_profile(self.radius, n // 2), n)

    def to_dict(self, base_dir: FilePath | None = None) -> dict[str, Any]:
        return _with_name({"type": self.kind, "center": self.center.tolist(), "radius": self.radius}, self.name)


# -------------------------------------------------------------------------- cylinder / truncated cone


def _segment_distance_2d(px, py, ax, ay, bx, by):
    """Distance from 2D points to the segment a–b (arrays broadcast)."""
    dx, dy = bx - ax, by - ay
    t = np.clip(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    return np.hypot(px - ax - t * dx, py - ay - t * dy)


def frustum_sdf(points: np.ndarray, start: np.ndarray, axis: np.ndarray, height, r0, r1) -> np.ndarray:
    """Exact signed distance to solids of revolution with a trapezoidal profile (flat caps).

    In the meridian half-plane (axial ``t``, radial ``rho >= 0``) the profile is the trapezoid
    (0,0)–(r0,0)–(r1,h)–(0,h); the nearest surface point lies in the same half-plane, so the
    3D distance is the 2D distance to the three non-axis edges (the axis edge is not a surface).
    ``start``/``axis`` may carry a trailing obstacle axis (broadcasting) for batched calls.
    """
    rel = points - start
    t = np.sum(rel * axis, axis=-1)
    rho = np.linalg.norm(rel - t[..., None] * axis, axis=-1)
    d_bottom = _segment_distance_2d(rho, t, 0.0, 0.0, r0, 0.0)
    d_side = _segment_distance_2d(rho, t, r0, 0.0, r1, height)
    d_top = _segment_distance_2d(rho, t, r1, height, 0.0, height)
    unsigned = np.minimum(np.minimum(d_bottom, d_side), d_top)
    inside = (t >= 0.0) & (t <= height) & (rho <= r0 + (r1 - r0) * t / height)
    return np.where(inside, -unsigned, unsigned)


# The compiled forms of the batched distances: the same operations per point and shape as the
# numpy expressions (sums of three terms left to right, numpy's NaN-propagating minimum, hypot from
# the C library), checked against them bit for bit before use (needle_opt.model._jit.agrees).
@_jit.njit
def _segment_distance_kernel(px, py, ax, ay, bx, by):  # pragma: no cover - compiled
    dx, dy = bx - ax, by - ay
    t = clip01(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy))
    return math.hypot(px - ax - t * dx, py - ay - t * dy)


@_jit.njit
def frustum_distance(ex, ey, ez, ux, uy, uz, h, r0, r1):  # pragma: no cover - compiled
    """:func:`frustum_sdf` of one point, given relative to the shape's start (``ex, ey, ez``), on floats."""
    t = ex * ux + ey * uy + ez * uz
    wx, wy, wz = ex - t * ux, ey - t * uy, ez - t * uz
    rho = math.sqrt(wx * wx + wy * wy + wz * wz)
    d_bottom = _segment_distance_kernel(rho, t, 0.0, 0.0, r0, 0.0)
    d_side = _segment_distance_kernel(rho, t, r0, 0.0, r1, h)
    d_top = _segment_distance_kernel(rho, t, r1, h, 0.0, h)
    unsigned = minimum(minimum(d_bottom, d_side), d_top)
    inside = t >= 0.0 and t <= h and rho <= r0 + (r1 - r0) * t / h
    return -unsigned if inside else unsigned


@_jit.njit
def _frustum_kernel(p, starts, axes, heights, r0s, r1s):  # pragma: no cover - compiled
    out = np.empty((p.shape[0], starts.shape[0]))
    for n in range(p.shape[0]):
        for m in range(starts.shape[0]):
            out[n, m] = frustum_distance(p[n, 0] - starts[m, 0], p[n, 1] - starts[m, 1], p[n, 2] - starts[m, 2],
                                         axes[m, 0], axes[m, 1], axes[m, 2], heights[m], r0s[m], r1s[m])
    return out


def _frustum_numpy(p, starts, axes, heights, r0, r1):
    return frustum_sdf(p[:, None, :], starts[None], axes[None], heights, r0, r1)


def _frustum_cases(rng):
    """Cones and cylinders in any pose, points around, inside, on the axis and on the caps."""
    cases = []
    for shapes, points in ((1, 1), (1, 7), (3, 1), (3, 9), (4, 40), (11, 3)):
        starts = rng.normal(size=(shapes, 3)) * 10.0
        axes = rng.normal(size=(shapes, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        heights = rng.uniform(1.0, 20.0, shapes)
        r0 = rng.uniform(0.5, 6.0, shapes)
        r1 = np.where(rng.uniform(size=shapes) < 0.3, r0, rng.uniform(0.5, 6.0, shapes))
        k = rng.integers(0, shapes, points)
        along = rng.uniform(-0.3, 1.3, points) * heights[k]
        p = starts[k] + along[:, None] * axes[k] + rng.normal(size=(points, 3)) * rng.choice([0.0, 0.5, 5.0], (points, 1))
        p[0] = starts[k[0]]  # on a cap, on the axis
        cases.append((p, starts, axes, heights, r0, r1))
    return cases


@_jit.njit
def sphere_distance(dx, dy, dz, r):  # pragma: no cover - compiled
    """Signed distance to a sphere of radius ``r`` of a point at ``dx, dy, dz`` from its centre."""
    return math.sqrt(dx * dx + dy * dy + dz * dz) - r


@_jit.njit
def _sphere_kernel(p, centers, radii):  # pragma: no cover - compiled
    out = np.empty((p.shape[0], centers.shape[0]))
    for n in range(p.shape[0]):
        for m in range(centers.shape[0]):
            out[n, m] = sphere_distance(p[n, 0] - centers[m, 0], p[n, 1] - centers[m, 1], p[n, 2] - centers[m, 2], radii[m])
    return out


def _sphere_numpy(p, centers, radii):
    return np.linalg.norm(p[:, None, :] - centers[None], axis=-1) - radii[None]


def _sphere_cases(rng):
    cases = []
    for shapes, points in ((1, 1), (2, 5), (4, 1), (4, 30), (9, 7)):
        centers = rng.normal(size=(shapes, 3)) * 10.0
        p = rng.normal(size=(points, 3)) * 12.0
        p[0] = centers[0]
        cases.append((p, centers, rng.uniform(0.5, 8.0, shapes)))
    return cases


def _ca_norm(v):
    return ca.sqrt(ca.sumsqr(v) + _EPS)


def _ca_segment_distance_2d(px, py, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    t = ca.fmin(ca.fmax(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
    ex, ey = px - ax - t * dx, py - ay - t * dy
    return ca.sqrt(ex * ex + ey * ey + _EPS)


class _Revolved(Shape):
    """Shared geometry of the axis-symmetric primitives (cylinder, truncated cone)."""

    start: np.ndarray
    end: np.ndarray
    start_radius: float
    end_radius: float

    @cached_property
    def height(self) -> float:
        """Axis length, mm (cached: the judge packs thousands of shapes per plan)."""
        return float(np.linalg.norm(self.end - self.start))

    @cached_property
    def axis(self) -> np.ndarray:
        """Unit axis from start to end (read-only)."""
        return frozen((self.end - self.start) / self.height)

    def _sdf(self, p: np.ndarray) -> np.ndarray:
        return frustum_sdf(p, self.start, self.axis, self.height, self.start_radius, self.end_radius)

    @classmethod
    def batch_sdf(cls, shapes: list["Shape"], p: np.ndarray) -> np.ndarray:
        return cls.batch_sdf_with(cls.batch_params(shapes), p)

    @classmethod
    def batch_params(cls, shapes: list["Shape"]) -> tuple[np.ndarray, ...]:
        return (
            np.array([s.start for s in shapes]),
            np.array([s.axis for s in shapes]),
            np.array([s.height for s in shapes]),
            np.array([s.start_radius for s in shapes]),
            np.array([s.end_radius for s in shapes]),
        )

    @classmethod
    def batch_sdf_with(cls, params: tuple[np.ndarray, ...], p: np.ndarray) -> np.ndarray:
        return _jit.choose("frustum_sdf", _frustum_kernel, _frustum_numpy, _frustum_cases)(p, *params)

    def contains(self, points: Any, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 3) lie inside the solid (by axial and radial coordinates, not
        through the distance), with ``margin`` mm of depth on every side."""
        p = points_array(points)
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

    def casadi_distance(self, p: Any) -> Any:
        r0, r1, height, axis = self.start_radius, self.end_radius, self.height, ca.DM(self.axis)
        rel = p - ca.DM(self.start)
        t = ca.dot(rel, axis)
        rho = _ca_norm(rel - t * axis)
        d_bottom = _ca_segment_distance_2d(rho, t, 0.0, 0.0, r0, 0.0)
        d_side = _ca_segment_distance_2d(rho, t, r0, 0.0, r1, height)
        d_top = _ca_segment_distance_2d(rho, t, r1, height, 0.0, height)
        unsigned = ca.fmin(ca.fmin(d_bottom, d_side), d_top)
        # the sign flips where unsigned = 0, so the signed distance stays continuous
        side = rho - (r0 + (r1 - r0) * t / height)
        inside = ca.logic_and(ca.logic_and(t >= 0, t <= height), side <= 0)
        return ca.if_else(inside, -unsigned, unsigned)

    def surface_mesh(self, n: int = 28) -> tuple[np.ndarray, np.ndarray]:
        profile = np.array([[0.0, 0.0], [self.start_radius, 0.0], [self.end_radius, 1.0], [0.0, 1.0]])
        return _revolved_mesh(self.start, self.end, profile, n)

    def _check_axis(self, label: str) -> None:
        start, end = _vec(f"{label} start", self.start), _vec(f"{label} end", self.end)
        if np.linalg.norm(end - start) < 1e-9:
            raise ScenarioError(f"{label} start and end must differ (zero-length axis), got {start.tolist()}")
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "end", end)


def _sphere_profile(radius: float, n: int) -> np.ndarray:
    """(radius, fraction of height) pairs from the south to the north pole."""
    polar = np.linspace(0.0, math.pi, n + 1)
    return np.column_stack([radius * np.sin(polar), 0.5 * (1.0 - np.cos(polar))])


def _revolved_mesh(start: np.ndarray, end: np.ndarray, profile: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated surface of revolution of ``profile`` rows ``(radius, t in [0, 1])`` about start→end."""
    axis = np.asarray(end, float) - np.asarray(start, float)
    rot = rotation_z_to(axis)
    angles = 2.0 * math.pi * np.arange(n) / n
    ring = np.column_stack([np.cos(angles), np.sin(angles)])
    rows = []
    for radius, t in profile:
        rows.append(start + t * axis + radius * (ring[:, :1] * rot[:, 0] + ring[:, 1:] * rot[:, 1]))
    vertices = np.vstack(rows)
    faces = []
    for r in range(len(profile) - 1):
        for i in range(n):
            j = (i + 1) % n
            a, b, c, d = r * n + i, r * n + j, (r + 1) * n + j, (r + 1) * n + i
            faces += [(a, b, c), (a, c, d)]
    return vertices, np.array(faces, dtype=int)


def _frustum_convex(start: np.ndarray, end: np.ndarray, r0: float, r1: float, sides: int = CONE_SIDES) -> fcl.Convex:
    """Convex polyhedron circumscribing a truncated cone (polygon edges tangent to the end circles)."""
    axis = end - start
    rot = rotation_z_to(axis)
    grow = 1.0 / math.cos(math.pi / sides)
    angles = 2.0 * math.pi * np.arange(sides) / sides
    ring = np.column_stack([np.cos(angles), np.sin(angles), np.zeros(sides)])
    bottom = start + (ring * r0 * grow) @ rot.T
    top = end + (ring * r1 * grow) @ rot.T
    vertices = np.vstack([bottom, top])
    faces: list[int] = []
    # fcl expects each face as [count, i0, i1, ...] with outward (counter-clockwise) winding.
    faces += [sides] + list(range(sides - 1, -1, -1))
    faces += [sides] + list(range(sides, 2 * sides))
    for i in range(sides):
        j = (i + 1) % sides
        faces += [4, i, j, sides + j, sides + i]
    return fcl.Convex(vertices, 2 + sides, faces)


@dataclass(frozen=True, eq=False)
class TruncatedCone(_Revolved):
    """Truncated cone with flat caps from ``start`` (radius ``start_radius``) to ``end`` (``end_radius``), mm."""

    start: np.ndarray
    end: np.ndarray
    start_radius: float
    end_radius: float
    name: str = ""
    kind: ClassVar[str] = "truncated_cone"
    required_keys: ClassVar[frozenset[str]] = frozenset({"start", "end", "start_radius", "end_radius"})

    def __post_init__(self) -> None:
        check_name(self.kind, self.name)
        label = f"{self.kind}{_label(self.name)}"
        self._check_axis(label)
        object.__setattr__(self, "start_radius", as_float(f"{label} start_radius", self.start_radius, ScenarioError, positive=True, high=MAX_COORDINATE))
        object.__setattr__(self, "end_radius", as_float(f"{label} end_radius", self.end_radius, ScenarioError, positive=True, high=MAX_COORDINATE))

    def fcl_object(self) -> fcl.CollisionObject:
        return fcl.CollisionObject(_frustum_convex(self.start, self.end, self.start_radius, self.end_radius), fcl.Transform())

    def to_dict(self, base_dir: FilePath | None = None) -> dict[str, Any]:
        return _with_name(
            {"type": self.kind, "start": self.start.tolist(), "end": self.end.tolist(), "start_radius": self.start_radius, "end_radius": self.end_radius},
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
    required_keys: ClassVar[frozenset[str]] = frozenset({"start", "end", "radius"})

    def __post_init__(self) -> None:
        check_name(self.kind, self.name)
        label = f"{self.kind}{_label(self.name)}"
        self._check_axis(label)
        object.__setattr__(self, "radius", as_float(f"{label} radius", self.radius, ScenarioError, positive=True, high=MAX_COORDINATE))

    @property
    def start_radius(self) -> float:
        return self.radius

    @property
    def end_radius(self) -> float:
        return self.radius

    def fcl_object(self) -> fcl.CollisionObject:
        mid = 0.5 * (self.start + self.end)
        return fcl.CollisionObject(fcl.Cylinder(self.radius, self.height), fcl.Transform(rotation_z_to(self.axis), mid))

    def to_dict(self, base_dir: FilePath | None = None) -> dict[str, Any]:
        return _with_name({"type": self.kind, "start": self.start.tolist(), "end": self.end.tolist(), "radius": self.radius}, self.name)


def distances_by_kind(shapes: tuple[Shape, ...], p: np.ndarray, groups: dict[type, np.ndarray] | None = None) -> np.ndarray:
    """Signed distances of points (N, 3) to every shape, shape (N, M): one batched call per kind."""
    out = np.empty((p.shape[0], len(shapes)))
    if groups is None:
        groups = group_by_kind(shapes)
    for cls, idx in groups.items():
        out[:, idx] = cls.batch_sdf([shapes[i] for i in idx], p)
    return out


def subset_params(params: Any, rows: np.ndarray) -> Any:
    """The :meth:`Shape.batch_params` of the shapes at ``rows`` (indices into the gathered ones)."""
    if isinstance(params, tuple):
        return tuple(a[rows] for a in params)
    return [params[i] for i in rows]


def group_by_kind(shapes: tuple[Shape, ...]) -> dict[type, np.ndarray]:
    """Indices of ``shapes`` grouped by class (for :func:`distances_by_kind`)."""
    groups: dict[type, list[int]] = {}
    for i, s in enumerate(shapes):
        groups.setdefault(type(s), []).append(i)
    return {cls: np.array(idx, dtype=int) for cls, idx in groups.items()}
