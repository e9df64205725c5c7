"""What both replanners share: input checks, and the best-effort plan and closed-form no-tree decision.

**Best effort** (both replanners, ``best_effort=True``; off by default, see
:class:`TargetTreeOptions`): when the target is out of the tip's one-arc reach at the replan
curvature (inside the max-curvature torus, :func:`needle_opt.model.reach.nearest_reachable`), no exact
plan may exist; then :func:`best_effort_plan` returns the one arc, at the full estimated curvature
(less ``best_effort_reserve``, default 0: every bit held back moves the end away from the target),
to the point of that curvature's reach nearest the target, if it verifies with the replanner's
margin and misses by at most ``max_target_miss``. The plan keeps the original target (its
``end_error`` is the miss). A target the tree's reduced curvature cannot reach but the full one can
gets no best-effort plan (the replan fails; the controller keeps the old plan).

When the insertion left is shorter than π/κ and the target is inside the torus
(:func:`tree_cannot_connect`: by the ball lemma no curvature-bounded path that short enters it),
both replanners decide in closed form, before any tree time is spent, with or without best effort;
otherwise a best effort follows a failed tree.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from needle_opt._validation import _fmt, as_float
from needle_opt.errors import InvalidInputError, OptionsError
from needle_opt.model.kinematics import Pose
from needle_opt.plan import Plan
from needle_opt.model.reach import OUT_OF_REACH, NearestReach, nearest_reachable

__all__ = ["best_effort_plan", "tree_cannot_connect"]


def _checked(estimate: Pose, remaining_length: float, plan: Plan, rng: np.random.Generator) -> float:
    """Validate a replan's arguments; returns the remaining length (mm)."""
    if not isinstance(estimate, Pose):
        raise InvalidInputError(f"estimate must be a needle_opt.Pose, got {type(estimate).__name__}")
    if not isinstance(plan, Plan):
        raise InvalidInputError(f"plan must be a needle_opt.Plan, got {type(plan).__name__}")
    budget = as_float("remaining_length", remaining_length, InvalidInputError, nonnegative=True)
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return budget


def _sigma(estimate: Pose) -> float:
    covariance = getattr(estimate, "covariance", None)
    if covariance is None:
        return 0.0
    return math.sqrt(max(float(np.linalg.eigvalsh(np.asarray(covariance)[:3, :3])[-1]), 0.0))


def _check_best_effort(options) -> None:
    """Validate the ``best_effort`` / ``max_target_miss`` pair both option classes share."""
    if not isinstance(options.best_effort, bool):
        raise OptionsError(f"best_effort must be a bool, got {_fmt(options.best_effort)}")
    as_float("max_target_miss", options.max_target_miss, OptionsError, nonnegative=True, high=1000.0)
    as_float("best_effort_reserve", options.best_effort_reserve, OptionsError, low=0.0, high=0.99)


def tree_cannot_connect(reach: NearestReach, remaining_length: float, max_curvature: float) -> bool:
    """True when no path of curvature <= ``max_curvature`` (1/mm) and at most ``remaining_length``
    mm from the tip reaches the target: it is inside the tip's max-curvature torus
    (:data:`~needle_opt.model.reach.OUT_OF_REACH`) and the length is below π / κ (the ball lemma: such a
    path cannot enter the balls of radius 1/κ tangent at the tip), so a tree search is wasted time
    (both replanners then skip it, with or without ``best_effort``)."""
    return reach.status == OUT_OF_REACH and remaining_length < math.pi / max_curvature


def _no_tree_reason(reach: NearestReach | None, remaining_length: float, max_curvature: float) -> str | None:
    """Why no tree is grown (:func:`tree_cannot_connect`), or None when one may succeed."""
    if reach is not None and tree_cannot_connect(reach, remaining_length, max_curvature):
        return f"the target is out of reach at {max_curvature:.4f} 1/mm within the {remaining_length:.1f} mm left (closed form, no tree)"
    return None


def best_effort_plan(
    start: Pose,
    plan: Plan,
    max_curvature: float,
    margin: float,
    remaining_length: float,
    max_target_miss: float,
    *,
    reach: NearestReach | None = None,
    max_arc_angle: float = math.pi,
) -> tuple[Plan | None, str]:
    """The one-arc plan from ``start`` to the reachable point nearest ``plan.target``, if acceptable.

    Parameters
    ----------
    start : Pose
        The (estimated) tip pose the new plan starts at.
    plan : Plan
        The plan being followed: its target, needle and scene.
    max_curvature : float
        The arc's curvature limit, 1/mm (the replanners pass the estimated curvature less
        ``best_effort_reserve``); the arc runs at exactly that curvature.
    margin : float
        Needle-surface clearance the arc must keep, mm (the replanner's margin rule).
    remaining_length : float
        Insertion still allowed, mm.
    max_target_miss : float
        Largest accepted distance of the arc's end from the target, mm.
    reach : NearestReach, optional
        :func:`~needle_opt.model.reach.nearest_reachable` of ``start``, target and ``max_curvature`` when
        already computed.
    max_arc_angle : float
        Largest turning angle of the arc, rad.

    Returns
    -------
    plan : Plan or None
        ``Plan(start, (arc,), plan.needle, plan.target, plan.scene)``: it keeps the ORIGINAL target
        (the trial is judged against it; its ``end_error`` is the miss), or None.
    message : str
        "best effort: ..." with the miss in mm, or why no such plan is accepted: the target is not
        out of reach (reachable, or behind the tip), the miss is above ``max_target_miss``, the arc is
        longer than the insertion left or turns too far, or the independent verification
        (:func:`needle_opt.world.verify.verify_plan`: curvature, clearance >= ``margin``, workspace, end within
        ``max_target_miss`` of the target) refuses it.
    """
    import dataclasses

    from needle_opt.world.shapes.primitives import Sphere
    from needle_opt.world.verify import verify_plan

    target = np.asarray(plan.target, dtype=float)
    reach = nearest_reachable(start, target, max_curvature) if reach is None else reach
    if reach.status != OUT_OF_REACH:
        return None, f"no best effort at {max_curvature:.4f} 1/mm: the target is {reach.status} ({reach.miss:.2f} mm from the nearest point a forward arc offers)"
    arc = reach.arc
    if reach.miss > max_target_miss:
        return None, f"best effort refused: the nearest reachable point misses the target by {reach.miss:.2f} mm, above max_target_miss {max_target_miss:.2f} mm"
    if arc.length > remaining_length:
        return None, f"best effort refused: its arc is {arc.length:.1f} mm, longer than the {remaining_length:.1f} mm left"
    if arc.curvature * arc.length > max_arc_angle:
        return None, f"best effort refused: its arc turns {arc.curvature * arc.length:.3f} rad, above max_arc_angle {max_arc_angle:.3f} rad"
    needle = replace(plan.needle, max_curvature=max_curvature, control_reserve=0.0)  # the replanner keeps its own reserve
    # from a tip inside the tissue the verifier's "entry zone" is the tip itself (as the tree's)
    scene = dataclasses.replace(plan.scene, entry_zone=Sphere(start.position, 1e-6, name="start"))
    # the 1 nm slack: the replayed end may differ from the closed-form point by rounding
    verification = verify_plan(scene, start, [arc], needle=needle, margin=margin, target=target, target_tolerance=max_target_miss + 1e-6)
    if not verification.ok:
        return None, f"best effort refused by verification (miss {reach.miss:.2f} mm): " + "; ".join(verification.reasons)
    new = Plan(start, (arc,), plan.needle, target, plan.scene)
    return new, (
        f"best effort: one arc ({arc.length:.1f} mm at {arc.curvature:.4f} 1/mm) to the reachable point nearest the target, "
        f"missing it by {reach.miss:.2f} mm (limit {max_target_miss:.2f} mm)"
    )
