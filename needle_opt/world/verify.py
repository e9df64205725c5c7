"""Independent verification of an insertion plan against its scene.

Planners and the smoother call :func:`verify_plan` before they report success. It does not trust
the planner's own bookkeeping: it replays the forward controls from the entry pose, certifies the
clearance along every exact arc (:mod:`needle_opt.world.judge`) and runs the python-fcl swept check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from needle_opt._validation import as_array, as_float
from needle_opt.world.collision import SAGITTA_TOLERANCE
from needle_opt.errors import InvalidInputError
from needle_opt.world.judge import ClearanceJudge
from needle_opt.model.kinematics import Pose, Triplet, move_arrays
from needle_opt.model.motion import Motion
from needle_opt.needle import MAX_NEEDLE_LENGTH, Needle, check_needle
from needle_opt.model.path import Path

__all__ = ["Verification", "verify_plan", "replay"]


@dataclass(frozen=True)
class Verification:
    """Outcome of :func:`verify_plan`.

    Attributes
    ----------
    ok : bool
        Every check passed.
    reasons : tuple of str
        One line per failed check (empty when ``ok``).
    end_error : float
        Distance from the replayed end point to the target, mm.
    max_curvature : float
        Largest curvature among the controls, 1/mm.
    min_clearance : float
        Smallest distance between the needle *surface* and any obstacle along the densely
        sampled arcs, mm (centre-line clearance minus the needle radius).
    length : float
        Total inserted length, mm.
    """

    ok: bool
    reasons: tuple[str, ...]
    end_error: float
    max_curvature: float
    min_clearance: float
    length: float


def replay(entry: Pose, triplets: Sequence[Triplet | Sequence[float]], spacing: float | None = None) -> np.ndarray:
    """Positions along the replayed controls, shape (M, 3); with ``spacing`` (mm) dense samples of each arc."""
    p, q = entry.position, entry.quaternion
    points = [p[None]]
    for theta, length, curvature in triplets:
        if spacing is not None:
            n = max(1, math.ceil(length / spacing))
            s = np.linspace(0.0, length, n + 1)[1:]
            pts, _ = move_arrays(p, q, theta, s, curvature)
            points.append(pts)
        p, q = move_arrays(p, q, theta, length, curvature)
        if spacing is None:
            points.append(p[None])
    return np.vstack(points)


#: Largest amount (mm) by which a certified clearance may lie below the true minimum.
CERTIFY_TOLERANCE = 0.005


def certified_clearance(scene, entry: Pose, controls: np.ndarray, radius: float) -> tuple[float, bool]:
    """Certified lower bound (mm) of the shaft's clearance along the exact arcs ``controls`` (n, 3)
    from ``entry``, and whether the centre line leaves the workspace (:mod:`needle_opt.world.judge`)."""
    judge = ClearanceJudge(scene.workspace, scene.obstacles, radius, CERTIFY_TOLERANCE)
    p, q = entry.position, entry.quaternion
    left = False
    for theta, length, curvature in controls:
        verdict = judge.check(Motion.arc(Pose._trusted(p, q), float(theta), float(length), float(curvature)))
        left = left or verdict.left_workspace
        p, q = move_arrays(p, q, theta, length, curvature)
    return float(judge.minimum), left


def verify_plan(
    scene,
    entry: Pose,
    triplets: Sequence[Triplet | Sequence[float]],
    *,
    needle: Needle,
    margin: float,
    target: np.ndarray | None = None,
    target_tolerance: float = 1e-6,
    spacing: float = 0.1,
    entry_direction: np.ndarray | None = None,
    entry_cone: float | None = None,
) -> Verification:
    """Check a forward plan (entry pose + controls) against ``scene``.

    Checks: the entry lies in the entry zone (and its tangent within ``entry_cone`` rad of
    ``entry_direction`` if given); the replayed end lies within ``target_tolerance`` mm of the
    target (``target``, default ``scene.target``); every curvature is ``<= needle.max_curvature``;
    the shaft's clearance along the exact arcs is ``>= margin - spacing / 2`` mm, *certified* by
    :func:`certified_clearance` (a lower bound, never above the true minimum, for every kind:
    approximate distances have their ``distance_error`` subtracted), and the exact motion stays
    inside the workspace; and the python-fcl capsule check (conservative) finds no contact at
    ``margin - 0.1``. ``Verification.min_clearance`` is that certified lower bound (within
    ``CERTIFY_TOLERANCE`` of the true minimum).
    """
    # Every limit is validated here: a NaN limit would make each comparison below false and the
    # plan "pass" (verification must never report success on input it cannot judge).
    check_needle(needle, "verify_plan needle")
    if not (hasattr(scene, "clearance") and hasattr(scene, "entry_zone") and hasattr(scene, "target")):
        raise InvalidInputError(f"verify_plan scene must be a needle_opt.Scene, got {type(scene).__name__}")
    if not isinstance(entry, Pose):
        raise InvalidInputError(f"verify_plan entry must be a needle_opt.Pose, got {type(entry).__name__} (Pose.from_vector builds one from a 7-vector)")
    margin = as_float("verify_plan margin", margin, nonnegative=True, high=1000.0)
    target_tolerance = as_float("verify_plan target_tolerance", target_tolerance, nonnegative=True, high=1000.0)
    spacing = as_float("verify_plan spacing", spacing, low=1e-3, high=100.0)
    if entry_direction is not None or entry_cone is not None:
        if entry_direction is None or entry_cone is None:
            raise InvalidInputError("verify_plan entry_direction and entry_cone must be given together")
        entry_direction = as_array("verify_plan entry_direction", entry_direction, (3,))
        if float(np.linalg.norm(entry_direction)) < 1e-12:
            raise InvalidInputError(f"verify_plan entry_direction must be non-zero, got {entry_direction.tolist()}")
        entry_cone = as_float("verify_plan entry_cone", entry_cone, nonnegative=True, high=math.pi)
    max_curvature = needle.max_curvature
    goal = scene.target if target is None else as_array("verify_plan target", target, (3,))
    reasons: list[str] = []
    if isinstance(triplets, (str, bytes)):
        raise InvalidInputError(f"verify_plan triplets must be a sequence of (theta, length, curvature), got {triplets!r:.60}")
    try:
        rows = [tuple(t) for t in triplets]
    except TypeError:
        raise InvalidInputError(f"verify_plan triplets must be a sequence of (theta, length, curvature), got {triplets!r:.60}") from None
    controls = as_array("verify_plan triplets", rows, (None, 3), finite=False) if rows else np.zeros((0, 3))
    if controls.shape[0] == 0:
        return Verification(False, ("plan has no motion steps",), math.inf, 0.0, -math.inf, 0.0)
    if not np.all(np.isfinite(controls)) or np.any(controls[:, 1] <= 0) or np.any(controls[:, 2] < 0):
        return Verification(False, ("controls must be finite with length > 0 and curvature >= 0",), math.inf, math.nan, -math.inf, math.nan)
    if float(controls[:, 1].sum()) > MAX_NEEDLE_LENGTH:
        total = float(controls[:, 1].sum())
        return Verification(False, (f"plan inserts {total:.6g} mm, more than the {MAX_NEEDLE_LENGTH:g} mm any needle has",), math.inf, float(controls[:, 2].max()), -math.inf, total)
    kmax = float(controls[:, 2].max())
    if kmax > max_curvature * (1.0 + 1e-9):
        reasons.append(f"curvature {kmax:.6g} 1/mm exceeds the limit {max_curvature:.6g} 1/mm")
    if not bool(scene.in_entry_zone(entry.position, tolerance=1e-6)):
        reasons.append(f"entry {np.round(entry.position, 4).tolist()} is outside the entry zone")
    if entry_direction is not None and entry_cone is not None:
        angle = math.acos(float(np.clip(np.dot(entry.tangent, entry_direction) / np.linalg.norm(entry_direction), -1, 1)))
        if angle > entry_cone + 1e-9:
            reasons.append(f"entry heading is {math.degrees(angle):.2f} deg off entry_direction (limit {math.degrees(entry_cone):.2f} deg)")
    dense = replay(entry, controls, spacing)
    end_error = float(np.linalg.norm(dense[-1] - goal))
    if end_error > target_tolerance:
        reasons.append(f"replayed end is {end_error:.3g} mm from the target (tolerance {target_tolerance:.3g} mm)")
    min_clearance, left = certified_clearance(scene, entry, controls, needle.radius)
    if min_clearance < margin - 0.5 * spacing:
        reasons.append(f"needle clearance {min_clearance:.4f} mm is below the margin {margin:.4f} mm (certified lower bound; {0.5 * spacing:g} mm allowed)")
    wall = _wall_note(scene, goal)
    if left or not np.all(scene.in_workspace(dense)):
        reasons.append("the needle leaves the workspace" + wall)
    if not reasons:
        path = Path.from_triplets(entry, controls)
        # fcl inflates by the chord sagitta (<= 0.02 mm) and circumscribes cones (< 0.05 mm for
        # r <= 10 mm), so it checks a slightly looser margin: continuous, not sampled, evidence.
        if not scene.path_is_free(path, margin=max(0.0, margin - 0.1), method="fcl", needle=needle):
            if not np.all(scene.in_workspace(dense, margin=SAGITTA_TOLERANCE)):
                # the swept check keeps each chord end a sagitta inside the box: this is the wall,
                # not an obstacle
                reasons.append(f"the needle comes within {SAGITTA_TOLERANCE:g} mm of the workspace wall, too close to certify it stays inside" + wall)
            else:
                reasons.append("python-fcl swept check reports a contact")
    return Verification(not reasons, tuple(reasons), end_error, kmax, min_clearance, float(controls[:, 1].sum()))


def _wall_note(scene, goal: np.ndarray) -> str:
    """`` (the target lies on the workspace wall)`` when it does (within 1e-6 mm), else ``""``."""
    lower, upper = scene.workspace.lower, scene.workspace.upper
    gap = float(min(np.min(goal - lower), np.min(upper - goal)))
    return f" (the target {np.round(goal, 4).tolist()} lies on the workspace wall)" if gap <= 1e-6 else ""


def verify(plan, margin: float, **kwargs) -> Verification:
    """:func:`verify_plan` of a :class:`~needle_opt.plan.Plan` (its scene, needle and target)."""
    return verify_plan(plan.scene, plan.entry, plan.triplets, needle=plan.needle, margin=margin, target=plan.target, **kwargs)
