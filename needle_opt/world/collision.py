"""Swept-needle collision checks with python-fcl.

The needle along one arc is a chain of capsules on the arc's chords. Each capsule has the needle
radius plus the clearance margin plus the chord's sagitta, so it contains the true swept tube
(conservative). Obstacles live in one broad-phase manager; truncated cones are circumscribed
convex polyhedra (they contain the true cone, so the check stays conservative). The workspace test
keeps every chord end inside the workspace shrunk by the sagitta: the box is convex, so the whole
arc is then inside.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import fcl
import numpy as np

from needle_opt._validation import _fmt, as_float
from needle_opt.errors import InvalidInputError
from needle_opt.model.kinematics import Pose, Triplet, move_arrays
from needle_opt.needle import MAX_CURVATURE, MAX_NEEDLE_LENGTH
from needle_opt.model.rotations import cross

if TYPE_CHECKING:  # pragma: no cover
    from needle_opt.model.path import Path
    from needle_opt.world.shapes.primitives import Box, Shape

__all__ = ["CollisionChecker", "arc_samples", "sagitta"]

#: Largest chord of the capsule chain, mm; also bounded so that the sagitta stays <= SAGITTA_TOLERANCE.
MAX_CHORD = 2.0
#: Largest allowed chord sagitta, mm (the conservative inflation band).
SAGITTA_TOLERANCE = 0.02
#: Sides of the polygon circumscribing each end disc of a truncated cone.
CONE_SIDES = 32
#: Sample spacing (mm) of the certified distance check of obstacles without an fcl object.
CERTIFY_STEP = 0.05
#: Sample spacing (mm) of the exact-clearance pre-check in ``method="hybrid"``.
EXACT_STEP = 0.5
_METHODS = ("hybrid", "fcl")


def _check_request(radius: float, margin: float, method: str) -> float:
    """Validated ``radius + margin`` (mm) of a public check."""
    if not isinstance(method, str) or method not in _METHODS:
        raise InvalidInputError(f"method must be one of {_METHODS}, got {_fmt(method)}")
    radius = as_float("needle radius", radius, positive=True)
    margin = as_float("margin", margin, nonnegative=True, high=100.0)
    return radius + margin


def _check_arc(pose: Pose, triplet) -> tuple[float, float, float]:
    """Validated ``(theta, length, curvature)``: every accepted arc is checked soundly (a negative
    length or curvature would sample another arc than the needle's; NaN would pass every test)."""
    if not isinstance(pose, Pose):
        raise InvalidInputError(f"pose must be a needle_opt.Pose, got {type(pose).__name__}")
    try:
        theta, length, curvature = triplet
    except (TypeError, ValueError):
        raise InvalidInputError(f"triplet must be (theta, length, curvature), got {_fmt(triplet)}") from None
    return (
        as_float("theta", theta),
        as_float("length", length, nonnegative=True, high=MAX_NEEDLE_LENGTH),
        as_float("curvature", curvature, nonnegative=True, high=MAX_CURVATURE),
    )


def sagitta(chord_arc_length: np.ndarray | float, curvature: np.ndarray | float) -> np.ndarray:
    """Largest distance (mm) between an arc of the given arc length and its chord: ``2 sin^2(phi/4)/kappa``."""
    s = np.asarray(chord_arc_length, dtype=float)
    quarter = 0.25 * np.asarray(curvature, dtype=float) * s
    return 0.5 * s * np.sin(quarter) * np.sinc(quarter / np.pi)


def arc_samples(position: np.ndarray, quaternion: np.ndarray, theta: float, length: float, curvature: float) -> tuple[np.ndarray, float]:
    """Chord end points along one arc, shape (n + 1, 3), and their (common) sagitta in mm.

    ``n`` is the smallest number of equal chords with length ``<= MAX_CHORD`` and sagitta
    ``<= SAGITTA_TOLERANCE``.
    """
    step = MAX_CHORD
    if curvature > 0.0:
        step = min(step, math.sqrt(8.0 * SAGITTA_TOLERANCE / curvature))
    n = max(1, math.ceil(length / step - 1e-12))
    s = np.linspace(0.0, length, n + 1)
    points, _ = move_arrays(position, quaternion, theta, s, curvature)
    return points, float(sagitta(length / n, curvature))


def _rotations_z_to(directions: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Rotation matrices whose third column is the unit vector of each direction (n, 3) with norms ``lengths`` (n,)."""
    z = directions / np.where(lengths > 0, lengths, 1.0)[:, None]
    z[lengths <= 0] = (0.0, 0.0, 1.0)
    use_x = np.abs(z[:, 0]) < 0.9
    helper = np.where(use_x[:, None], np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    x = cross(helper, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.stack([x, cross(z, x), z], axis=-1)


class CollisionChecker:
    """Conservative swept-needle checks of one scene (python-fcl broad phase + narrow phase).

    Parameters
    ----------
    workspace : Box
        The box the needle's centre line must stay in.
    obstacles : tuple of Shape
        Registered once in a dynamic AABB tree (kinds without an fcl object are judged by their
        exact distances alone).
    """

    def __init__(self, workspace: "Box", obstacles: "tuple[Shape, ...]") -> None:
        self.workspace = workspace
        self.obstacles = tuple(obstacles)
        objects = [s.fcl_object() for s in self.obstacles]
        self._objects = [o for o in objects if o is not None]
        # kinds without an fcl object are judged by certified distance sampling instead
        self._without_fcl = [s for s, o in zip(self.obstacles, objects) if o is None]
        self._manager = fcl.DynamicAABBTreeCollisionManager()
        if self._objects:
            self._manager.registerObjects(self._objects)
            self._manager.setup()
        self._request = fcl.CollisionRequest()
        # bounding spheres (of the AABBs) let the exact pre-check skip far obstacles
        boxes = [o.bounds() for o in self.obstacles]
        self._sphere_centers = np.array([0.5 * (lo + hi) for lo, hi in boxes]).reshape(-1, 3)
        self._sphere_radii = np.array([0.5 * np.linalg.norm(hi - lo) for lo, hi in boxes])

    def capsules_collide(self, points: np.ndarray, radius: float) -> bool:
        """Whether any capsule on consecutive ``points (n + 1, 3)`` with ``radius`` (mm) hits an obstacle."""
        if not self._objects:
            return False
        chords = points[1:] - points[:-1]
        lengths = np.sqrt(np.einsum("ij,ij->i", chords, chords))
        mids = 0.5 * (points[1:] + points[:-1])
        rotations = _rotations_z_to(chords, lengths)
        request, manager, callback = self._request, self._manager, fcl.defaultCollisionCallback
        for rotation, length, mid in zip(rotations, lengths.tolist(), mids):
            geom = fcl.Capsule(radius, length) if length > 1e-12 else fcl.Sphere(radius)
            data = fcl.CollisionData(request=request)
            manager.collide(fcl.CollisionObject(geom, fcl.Transform(rotation, mid)), data, callback)
            if data.result.is_collision:
                return True
        return False

    def arc_is_free(self, pose: Pose, triplet: Triplet | tuple[float, float, float], radius: float, margin: float = 0.0, method: str = "hybrid") -> bool:
        """Whether the needle tube (``radius`` + ``margin``, mm) along the arc ``triplet`` from ``pose`` is free.

        Also requires the centre line to stay inside the workspace.

        ``method="fcl"`` runs the capsule chain through python-fcl. ``method="hybrid"`` (default)
        first samples the exact signed distance every ``EXACT_STEP`` mm: a sample closer than the
        radius + margin is a certain collision, and a minimum above radius + margin + step/2 is a
        certain pass (signed distances are 1-Lipschitz); only arcs in that thin band go to fcl.
        Both are conservative: neither ever calls a colliding arc free.

        Raises
        ------
        InvalidInputError
            For a non-finite, negative or longer-than-any-needle length (``MAX_NEEDLE_LENGTH``), a
            curvature outside ``[0, MAX_CURVATURE]``, a non-finite roll, a negative margin or an
            unknown method (the message names the field).
        """
        need = _check_request(radius, margin, method)
        theta, length, curvature = _check_arc(pose, triplet)
        return self.arc_free_arrays(pose.position, pose.quaternion, theta, length, curvature, need, method)

    def arc_free_arrays(
        self, position: np.ndarray, quaternion: np.ndarray, theta: float, length: float, curvature: float, need: float, method: str = "hybrid"
    ) -> bool:
        """:meth:`arc_is_free` on raw arrays (no validation; for planners' inner loops); ``need`` is
        the needle radius plus the margin, mm."""
        if method == "hybrid":
            verdict = self._exact_verdict(position, quaternion, theta, length, curvature, need)
            if verdict is not None:
                return verdict
        elif method != "fcl":
            raise ValueError(f"method must be 'hybrid' or 'fcl', got {method!r}")
        points, sag = arc_samples(position, quaternion, theta, length, curvature)
        return self._points_free(points, sag, need)

    def _exact_verdict(self, position, quaternion, theta, length, curvature, need) -> bool | None:
        n = max(1, math.ceil(length / EXACT_STEP))
        s = np.linspace(0.0, length, n + 1)
        points, _ = move_arrays(position, quaternion, theta, s, curvature)
        half = 0.5 * length / n
        inside = -self.workspace._sdf(points)
        if np.any(inside < 0.0):
            return False
        # An obstacle whose bounding sphere is farther than need + half from the samples' bounding
        # sphere cannot change the verdict: its clearance already exceeds the pass threshold.
        center = 0.5 * (points.min(axis=0) + points.max(axis=0))
        reach = float(np.sqrt(np.max(np.einsum("ij,ij->i", points - center, points - center))))
        gap = np.linalg.norm(self._sphere_centers - center, axis=1) - self._sphere_radii - reach
        near = np.flatnonzero(gap < need + half)
        clearance = np.full(points.shape[0], np.inf)
        for i in near:
            obstacle = self.obstacles[i]
            clearance = np.minimum(clearance, obstacle._sdf(points) - obstacle.distance_error)
        if np.any(clearance < need):
            return False
        if clearance.min() >= need + half and inside.min() >= half:
            return True
        return None

    def _points_free(self, points: np.ndarray, sag: float, need: float) -> bool:
        if not np.all(self.workspace.contains(points, margin=sag)):
            return False
        if self._without_fcl and not self._certified_free(points, need + sag):
            return False
        return not self.capsules_collide(points, need + sag)

    def _certified_free(self, points: np.ndarray, need: float) -> bool:
        """Whether the capsules of radius ``need`` on the chords ``points (n + 1, 3)`` clear every
        obstacle without an fcl object (label maps): their distance (minus its bound) is sampled
        every ``CERTIFY_STEP`` mm along the chords and must exceed ``need`` plus half a step
        (signed distances are 1-Lipschitz, so no chord point between samples can be closer)."""
        chords = points[1:] - points[:-1]
        lengths = np.linalg.norm(chords, axis=1)
        counts = np.maximum(1, np.ceil(lengths / CERTIFY_STEP).astype(int))
        t = np.concatenate([np.arange(c + 1) / c for c in counts])
        start = np.repeat(points[:-1], counts + 1, axis=0)
        step = np.repeat(chords, counts + 1, axis=0)
        samples = start + t[:, None] * step
        half = 0.5 * float(np.max(lengths / counts))
        for obstacle in self._without_fcl:
            if np.any(obstacle._sdf(samples) - obstacle.distance_error < need + half):
                return False
        return True

    def path_is_free(self, path: "Path", radius: float, margin: float = 0.0, method: str = "hybrid") -> bool:
        """Whether every arc of ``path`` (pose ``i`` to position ``i + 1``) is free."""
        need = _check_request(radius, margin, method)
        for i, (theta, length, curvature) in enumerate(path.triplets()):
            if not self.arc_free_arrays(path.positions[i], path.quaternions[i], theta, length, curvature, need, method):
                return False
        return True
