"""Replanning inside the closed loop: a new plan from the *estimated* tip pose to the target.

The simulator (:func:`needle_opt.loop.simulate.simulate`) calls a :class:`~needle_opt.interfaces.Replanner`
when the target leaves the estimated tip's reachable set or the rest of the plan no longer keeps
its clearance; :class:`ArcReplanner` is the implementation shipped here.

Why the tree grows *forward from the tip* (the mirror image of :class:`rrt.RRTPlanner`): the
initial planner grows from the target because the target is a point and the entry heading is the
free end (any heading within the entry cone). When replanning, the tip pose is fixed (position and
heading, the needle cannot turn in place) and the heading at the target is free, so the free end
is the target and the tree grows from the tip. Its goal test is the target's membership in a
node's reachable cone (eq. 1 at the needle's *estimated* curvature, with a reserve for control),
joined by one exact arc.

1. **Direct arc**: if the target is in the tip's own reachable cone and that arc is free, the
   plan is that one arc (most replans near the end of an insertion).
2. **RRT**: otherwise a forward arc tree (reachability-aware nearest node, steps of
   ``segment_length``, every node tries one arc into the target) within ``time_limit``.

Every arc is checked with the exact signed distance sampled every ``check_spacing`` mm and the
Lipschitz bound between samples (the clearance between two samples is at least the sampled one
minus half the spacing), against needle radius + margin + ``uncertainty_factor`` × the estimate's
position sigma: the plan must keep its margin for the true tip, not only for the estimate.

:class:`TargetTreeReplanner` is the issue's other reading of a replan: the planner's own tree grown
*from the target back* to the tip's reachable cone (:meth:`rrt.RRTPlanner.plan` with
``start=estimate``, at the estimated curvature less the reserve), then a smoothing of that seed with
the start pose held fixed (:meth:`needle_opt.smoothing.Smoother.solve` with ``fixed_start=True``),
whose NLP is built once per anatomy by :meth:`TargetTreeReplanner.prepare` before the insertion.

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
import time
from dataclasses import dataclass, replace

import numpy as np

from needle_opt._validation import as_float, as_int, strict_options
from needle_opt.errors import InvalidInputError, OptionsError
from needle_opt.interfaces import ReplanResult
from needle_opt.model.kinematics import Pose, Triplet, move_arrays, triplets_arrays
from needle_opt.plan import Plan
from needle_opt.model.reach import OUT_OF_REACH, NearestReach, nearest_reachable
from needle_opt.loop.replanning import estimated_curvature_scale

__all__ = ["ReplanOptions", "ArcReplanner", "TargetTreeOptions", "TargetTreeReplanner", "best_effort_plan", "tree_cannot_connect"]


@strict_options
@dataclass(frozen=True)
class ReplanOptions:
    """Settings of :class:`ArcReplanner`.

    Attributes
    ----------
    clearance_margin : float
        Gap the new plan keeps between needle surface and obstacles, mm (>= 0).
    uncertainty_factor : float
        The margin grows by this many position sigmas of the estimate.
    curvature_reserve : float
        Fraction of the needle's estimated curvature the plan leaves to the controller, in [0, 1).
    segment_length : float
        Arc length of one tree extension, mm.
    max_arc_angle : float
        Largest turning angle of one arc, rad.
    goal_bias : float
        Probability of sampling the target itself.
    time_limit : float
        Wall-clock budget of one replan, s (the loop must keep its pace).
    max_nodes : int
        Largest tree.
    check_spacing : float
        Sample spacing of the clearance check along each arc, mm.
    sampling_padding : float
        Padding of the sampling box around tip and target, mm.
    best_effort, max_target_miss, best_effort_reserve
        The best-effort fallback, as in :class:`TargetTreeOptions` (the arc also obeys
        ``max_arc_angle``).
    """

    clearance_margin: float = 0.5
    uncertainty_factor: float = 1.0
    curvature_reserve: float = 0.15
    segment_length: float = 4.0
    max_arc_angle: float = math.pi / 2
    goal_bias: float = 0.2
    time_limit: float = 0.15
    max_nodes: int = 2000
    check_spacing: float = 0.25
    sampling_padding: float = 10.0
    best_effort: bool = False
    max_target_miss: float = 2.0
    best_effort_reserve: float = 0.0

    def __post_init__(self) -> None:
        E = OptionsError
        _check_best_effort(self)
        as_float("clearance_margin", self.clearance_margin, E, nonnegative=True)
        as_float("uncertainty_factor", self.uncertainty_factor, E, nonnegative=True)
        as_float("curvature_reserve", self.curvature_reserve, E, low=0.0, high=0.99)
        as_float("segment_length", self.segment_length, E, positive=True)
        as_float("max_arc_angle", self.max_arc_angle, E, positive=True, high=math.pi)
        as_float("goal_bias", self.goal_bias, E, low=0.0, high=1.0)
        as_float("time_limit", self.time_limit, E, positive=True)
        as_int("max_nodes", self.max_nodes, E, low=1)
        as_float("check_spacing", self.check_spacing, E, positive=True)
        as_float("sampling_padding", self.sampling_padding, E, nonnegative=True)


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
        raise OptionsError(f"best_effort must be a bool, got {options.best_effort!r}")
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
    needle = replace(plan.needle, max_curvature=max_curvature)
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


class ArcReplanner:
    """Plans from the estimated tip to the target of the current plan (a
    :class:`~needle_opt.interfaces.Replanner`).

    Parameters
    ----------
    options : ReplanOptions, optional

    The scene, needle and target are the current plan's; the curvature limit is the estimate's
    effective κmax (``curvature_scale × κmax`` when the estimate carries one, capped at the
    needle's nominal κmax, the largest a :class:`~needle_opt.Plan` may hold) less the reserve.
    """

    name = "arc RRT from the tip"

    def __init__(self, options: ReplanOptions | None = None) -> None:
        options = ReplanOptions() if options is None else options
        if not isinstance(options, ReplanOptions):
            raise OptionsError(f"options must be ReplanOptions, got {type(options).__name__}")
        self.options = options

    def replan(self, estimate: Pose, remaining_length: float, plan: Plan, rng: np.random.Generator) -> ReplanResult:
        """A new plan from ``estimate`` to ``plan.target`` no longer than ``remaining_length`` mm.

        Returns a :class:`~needle_opt.interfaces.ReplanResult` (``success=False`` with a reason
        when the target is out of reach or the time ran out); bad input raises.
        """
        start_time = time.perf_counter()
        budget = _checked(estimate, remaining_length, plan, rng)
        o = self.options
        scene, needle, target = plan.scene, plan.needle, np.asarray(plan.target, dtype=float)
        scale = estimated_curvature_scale(estimate)
        kmax = min(scale, 1.0) * needle.max_curvature * (1.0 - o.curvature_reserve)
        need = needle.radius + o.clearance_margin + o.uncertainty_factor * _sigma(estimate)
        search = _Search(scene, need, o, kmax)
        p0, q0 = np.array(estimate.position, dtype=float), np.array(estimate.quaternion, dtype=float)

        def done(triplets: list[Triplet], how: str) -> ReplanResult:
            new = Plan(Pose(p0, q0), tuple(triplets), needle, target, scene)
            seconds = time.perf_counter() - start_time
            return ReplanResult(True, f"{how}: {len(triplets)} arcs, {new.length:.1f} mm", new, seconds)

        direct = search.arc_to(p0, q0, target)
        if direct is not None and direct.length <= budget:
            return done([direct], "direct arc")
        start = Pose(p0, q0)
        reach = nearest_reachable(start, target, kmax) if kmax > 0.0 else None
        out_of_reach = o.best_effort and reach is not None and reach.status == OUT_OF_REACH

        def best_effort(why: str) -> ReplanResult:
            margin = o.clearance_margin + o.uncertainty_factor * _sigma(estimate)
            curvature = min(scale, 1.0) * needle.max_curvature * (1.0 - o.best_effort_reserve)
            new, message = best_effort_plan(start, plan, curvature, margin, budget, o.max_target_miss, max_arc_angle=o.max_arc_angle)
            return ReplanResult(new is not None, f"{message}; {why}", new, time.perf_counter() - start_time)

        why = _no_tree_reason(reach, budget, kmax)
        if why is not None:  # the tree cannot succeed, whether or not a best effort follows
            return best_effort(why) if o.best_effort else ReplanResult(False, why, None, time.perf_counter() - start_time)
        if o.time_limit <= time.perf_counter() - start_time:
            return ReplanResult(False, "time limit reached before the search", None, time.perf_counter() - start_time)
        lo = np.minimum(p0, target) - o.sampling_padding
        hi = np.maximum(p0, target) + o.sampling_padding
        P, Q = [p0], [q0]
        parents, arcs, depth = [-1], [None], [0.0]
        while time.perf_counter() - start_time < o.time_limit and len(P) < o.max_nodes:
            sample = target if rng.random() < o.goal_bias else rng.uniform(lo, hi)
            nodes_p, nodes_q = np.array(P), np.array(Q)
            theta, length, curvature = triplets_arrays(nodes_p, nodes_q, sample)
            ok = (curvature <= kmax) & np.isfinite(length) & (length > 1e-6)
            if not np.any(ok):
                continue
            parent = int(np.flatnonzero(ok)[np.argmin(length[ok])])
            step = min(o.segment_length, float(length[parent]))
            arc = Triplet(float(theta[parent]), step, float(curvature[parent]))
            if depth[parent] + step > budget or not search.free(P[parent], Q[parent], arc):
                continue
            p_new, q_new = move_arrays(P[parent], Q[parent], arc.theta, arc.length, arc.curvature)
            P.append(p_new)
            Q.append(q_new)
            parents.append(parent)
            arcs.append(arc)
            depth.append(depth[parent] + step)
            finish = search.arc_to(p_new, q_new, target)
            if finish is not None and depth[-1] + finish.length <= budget:
                chain, node = [finish], len(P) - 1
                while parents[node] >= 0:
                    chain.append(arcs[node])
                    node = parents[node]
                return done(chain[::-1], f"RRT ({len(P)} nodes)")
        seconds = time.perf_counter() - start_time
        reason = "time limit reached" if seconds >= o.time_limit else "node limit reached"
        if out_of_reach:
            return best_effort(f"{reason} after {len(P)} nodes without reaching the target")
        return ReplanResult(False, f"{reason} after {len(P)} nodes without reaching the target", None, seconds)


class _Search:
    """Feasibility of single arcs: curvature, turning angle and exact clearance."""

    def __init__(self, scene, need: float, options: ReplanOptions, kmax: float) -> None:
        self.scene = scene
        self.need = need
        self.options = options
        self.kmax = kmax

    def free(self, p: np.ndarray, q: np.ndarray, arc: Triplet) -> bool:
        o = self.options
        n = max(1, math.ceil(arc.length / o.check_spacing))
        s = np.linspace(0.0, arc.length, n + 1)
        points, _ = move_arrays(p, q, arc.theta, s, arc.curvature)
        if not np.all(self.scene.in_workspace(points)):
            return False
        if not self.scene.obstacles:
            return True
        # 1-Lipschitz signed distance: between samples it is at least the sample's minus half the spacing
        return float(np.min(self.scene.clearance(points))) - 0.5 * arc.length / n >= self.need

    def arc_to(self, p: np.ndarray, q: np.ndarray, point: np.ndarray) -> Triplet | None:
        theta, length, curvature = (float(v) for v in triplets_arrays(p, q, point))
        if not (math.isfinite(length) and length > 1e-9 and curvature <= self.kmax and curvature * length <= self.options.max_arc_angle):
            return None
        arc = Triplet(theta, length, curvature)
        return arc if self.free(p, q, arc) else None


@strict_options
@dataclass(frozen=True)
class TargetTreeOptions:
    """Settings of :class:`TargetTreeReplanner`.

    Attributes
    ----------
    clearance_margin : float
        Gap the new plan keeps between needle surface and obstacles, mm (>= 0); it grows by
        ``uncertainty_factor`` position sigmas of the estimate, rounded up to ``margin_step``.
    uncertainty_factor : float
    margin_step : float
        The tree's margin is rounded up to a multiple of this, mm (> 0), so a few cached planners
        serve every estimate.
    curvature_reserve : float
        Fraction of the needle's estimated curvature the plan leaves to the controller, in [0, 1).
    time_limit : float
        Wall-clock budget of one replan (tree and smoothing), s.
    tree_time_limit : float
        The tree search's own limit, s (<= ``time_limit``).
    smooth : bool
        Smooth the tree's plan with the start held fixed (when time allows, below).
    smooth_single_arcs : bool
        Also smooth a one-arc plan (the tree's direct connection; it is already the shortest
        curve and smoothing it mostly buys clearance comfort at ~50–100 ms).
    smoothing_reserve : float
        Start the smoothing only when at least this much of ``time_limit`` is left, s.
    smoothing_seconds : float
        IPOPT wall-time limit of the smoothing, s (a solve stopped by it keeps the tree's plan).
    smoothing_segments : int
        Segments of the fixed-start smoothing NLP (>= 2; its segment length is free, so one NLP
        serves every remaining length). Clearance is constrained at the nodes only (the
        independent verification of the result checks the whole needle).
    smoothing_iterations : int
        IPOPT iteration limit of one fixed-start smoothing (>= 1).
    tree_iterations : int or None
        ``None`` (default): the budgets above are wall-clock ones, as a clinical loop needs, so on
        a loaded machine a replan may end differently for the same seed. An integer makes the
        replan **reproducible** (for studies): the tree stops after this many iterations (the
        README says how many fill the wall-clock limit), the smoothing after
        ``smoothing_iterations`` IPOPT iterations, and the smoothing runs whenever the plan has
        more than one arc. Its time is then measured, not bounded.
    best_effort : bool
        When the target is out of the one-arc reach at the tree's curvature, return the one arc to
        the reachable point nearest it at the full estimated curvature (less
        ``best_effort_reserve``; :func:`best_effort_plan`) instead of failing: decided in
        closed form before the tree when no plan within the remaining length can reach it (the ball
        lemma, :func:`tree_cannot_connect`), else after the tree failed. Off by default: in the
        closed-loop study's mid-insertion shift it did not lower the final error (the controllers
        chasing the old plan, whose end is the target itself, did as well or better; the measured
        numbers are in the README). The closed-form skip of a tree that cannot connect applies either
        way.
    max_target_miss : float
        The replanner's own acceptance limit for such a plan: the largest distance (mm) its end may
        lie from the target. Distinct from ``SimConfig.target_tolerance``, which judges the trial.
    best_effort_reserve : float
        Fraction of the estimated curvature the best-effort arc leaves unused, in [0, 1): its
        curvature is ``min(scale, 1) × κmax × (1 - best_effort_reserve)``. Default 0, not
        ``curvature_reserve``: the target is already out of reach, every bit of curvature held back
        moves the arc's end farther from it, and the controller following the old plan would use
        the full curvature anyway.
    """

    clearance_margin: float = 1.0  # as the planner's and the smoother's: 0.5 mm let the loop's tracking error touch (README, mid-insertion shift)
    uncertainty_factor: float = 1.0
    margin_step: float = 0.25
    curvature_reserve: float = 0.15
    time_limit: float = 0.2
    tree_time_limit: float = 0.09
    smooth: bool = True
    smooth_single_arcs: bool = False
    smoothing_reserve: float = 0.1
    smoothing_seconds: float = 0.08
    smoothing_segments: int = 8
    smoothing_iterations: int = 60
    tree_iterations: int | None = None
    best_effort: bool = False
    max_target_miss: float = 2.0
    best_effort_reserve: float = 0.0

    def __post_init__(self) -> None:
        E = OptionsError
        _check_best_effort(self)
        as_float("clearance_margin", self.clearance_margin, E, nonnegative=True)
        as_float("uncertainty_factor", self.uncertainty_factor, E, nonnegative=True)
        as_float("margin_step", self.margin_step, E, positive=True)
        as_float("curvature_reserve", self.curvature_reserve, E, low=0.0, high=0.99)
        as_float("time_limit", self.time_limit, E, positive=True)
        as_float("tree_time_limit", self.tree_time_limit, E, positive=True, high=self.time_limit)
        for name in ("smooth", "smooth_single_arcs"):
            if not isinstance(getattr(self, name), bool):
                raise E(f"{name} must be a bool, got {getattr(self, name)!r}")
        as_float("smoothing_reserve", self.smoothing_reserve, E, nonnegative=True)
        as_float("smoothing_seconds", self.smoothing_seconds, E, positive=True)
        as_int("smoothing_segments", self.smoothing_segments, E, low=2)
        as_int("smoothing_iterations", self.smoothing_iterations, E, low=1)
        if self.tree_iterations is not None:
            as_int("tree_iterations", self.tree_iterations, E, low=1)


class TargetTreeReplanner:
    """Replans with the RRT grown from the target back to the tip, then a fixed-start smoothing
    (a :class:`~needle_opt.interfaces.Replanner`).

    Parameters
    ----------
    options : TargetTreeOptions, optional

    The tree plans with a needle of curvature ``min(scale, 1) × κmax × (1 - reserve)`` (``scale``
    the estimate's curvature scale, if any) and the margin above; the new plan carries the trial's
    own needle (its curvatures are within it). The smoother's NLP (needle κmax × (1 - reserve),
    ``clearance_margin``) is built by :meth:`prepare` (the simulator calls it before the insertion,
    outside the replan timing) or on the first replan; a smoothed plan is kept only when its
    independent verification passes, its certified clearance keeps the estimate's margin and its
    curvature the estimate's limit; otherwise the tree's plan is returned. ``last`` holds the
    timing of the latest replan: ``tree_seconds``, ``smoothing_seconds`` (0 when not smoothed),
    ``smoothed`` and ``best_effort`` (1 when the plan is a best-effort arc, module docstring).
    """

    name = "RRT from the target + fixed-start smoothing"

    def __init__(self, options: TargetTreeOptions | None = None) -> None:
        options = TargetTreeOptions() if options is None else options
        if not isinstance(options, TargetTreeOptions):
            raise OptionsError(f"options must be TargetTreeOptions, got {type(options).__name__}")
        self.options = options
        self._planners: dict[tuple, object] = {}
        self._smoothers: dict[tuple, object] = {}
        self._scenes: dict[tuple, object] = {}
        self.last: dict[str, float] = {}

    # ------------------------------------------------------------------------------- caches
    def _scene(self, plan: Plan):
        key = (plan.scene.digest, np.asarray(plan.target, dtype=float).tobytes())
        if key not in self._scenes:
            self._scenes[key] = plan.scene.with_target(np.asarray(plan.target, dtype=float))
        return self._scenes[key]

    def _smoother(self, plan: Plan):
        from needle_opt.smoothing import Smoother, SmoothingOptions

        o = self.options
        key = (plan.scene.anatomy_digest, plan.needle)
        if key not in self._smoothers:
            reduced = replace(plan.needle, max_curvature=plan.needle.max_curvature * (1.0 - o.curvature_reserve))
            # no pruning re-solves and no inner points: one bounded solve (a violation found by the
            # verification keeps the tree's plan)
            options = SmoothingOptions(
                clearance_margin=o.clearance_margin, entry_cone=None, max_iterations=o.smoothing_iterations,
                max_seconds=o.smoothing_seconds if o.tree_iterations is None else None,  # reproducible: iterations only
                intermediate_points=0, pruning_rounds=0,
            )
            self._smoothers[key] = Smoother(self._scene(plan), o.smoothing_segments, options, needle=reduced)
        return self._smoothers[key]

    def _planner(self, plan: Plan, kmax: float, margin: float):
        from rrt.planner import RRTOptions, RRTPlanner

        scene = self._scene(plan)
        key = (scene.digest, kmax, margin)
        if key not in self._planners:
            if len(self._planners) >= 16:
                self._planners.pop(next(iter(self._planners)))
            needle = replace(plan.needle, max_curvature=kmax)
            o = self.options
            budget = {"time_limit": o.tree_time_limit} if o.tree_iterations is None else {"time_limit": None, "max_iterations": o.tree_iterations}
            self._planners[key] = RRTPlanner(scene, needle, RRTOptions(clearance_margin=margin, **budget))
        return self._planners[key]

    def prepare(self, plan: Plan) -> None:
        """Build what a replan of ``plan``'s anatomy and target needs (the smoothing NLP, ~0.5 s once
        per anatomy and needle)."""
        if not isinstance(plan, Plan):
            raise InvalidInputError(f"plan must be a needle_opt.Plan, got {type(plan).__name__}")
        if self.options.smooth:
            self._smoother(plan)

    # ------------------------------------------------------------------------------- replan
    def replan(self, estimate: Pose, remaining_length: float, plan: Plan, rng: np.random.Generator) -> ReplanResult:
        """A new plan from ``estimate`` to ``plan.target`` no longer than ``remaining_length`` mm
        (a :class:`~needle_opt.interfaces.ReplanResult`; ``success=False`` with the reason when the
        tree found none in time or it is too long and no best-effort arc is accepted, see the module
        docstring); bad input raises."""
        start_time = time.perf_counter()
        budget = _checked(estimate, remaining_length, plan, rng)
        o = self.options
        needle, target = plan.needle, np.asarray(plan.target, dtype=float)
        scale = min(estimated_curvature_scale(estimate), 1.0)
        kmax = scale * needle.max_curvature * (1.0 - o.curvature_reserve)
        margin = o.margin_step * math.ceil((o.clearance_margin + o.uncertainty_factor * _sigma(estimate)) / o.margin_step - 1e-9)
        start = Pose(np.array(estimate.position, dtype=float), np.array(estimate.quaternion, dtype=float))
        self.last = {"tree_seconds": 0.0, "smoothing_seconds": 0.0, "smoothed": 0.0, "best_effort": 0.0}
        reach = nearest_reachable(start, target, kmax) if kmax > 0.0 else None
        out_of_reach = o.best_effort and reach is not None and reach.status == OUT_OF_REACH

        def best_effort(why: str) -> ReplanResult:
            curvature = scale * needle.max_curvature * (1.0 - o.best_effort_reserve)
            new, message = best_effort_plan(start, plan, curvature, margin, budget, o.max_target_miss)
            self.last["best_effort"] = float(new is not None)
            return ReplanResult(new is not None, f"{message}; {why}", new, time.perf_counter() - start_time)

        why = _no_tree_reason(reach, budget, kmax)
        if why is not None:  # the tree cannot succeed, whether or not a best effort follows
            return best_effort(why) if o.best_effort else ReplanResult(False, why, None, time.perf_counter() - start_time)
        found = self._planner(plan, kmax, margin).plan(rng, start=start)
        tree_seconds = time.perf_counter() - start_time
        self.last["tree_seconds"] = tree_seconds
        if not found.success:
            if out_of_reach:
                return best_effort(f"tree from the target: {found.message}")
            return ReplanResult(False, f"tree from the target: {found.message}", None, tree_seconds)
        new = Plan(start, tuple(found.plan.triplets), needle, target, plan.scene)
        if new.length > budget:
            why = f"the tree's plan is {new.length:.1f} mm, longer than the {budget:.1f} mm left"
            if out_of_reach:
                return best_effort(why)
            return ReplanResult(False, why, None, time.perf_counter() - start_time)
        how = f"tree from the target ({len(new.triplets)} arcs, {new.length:.1f} mm)"
        left = o.time_limit - (time.perf_counter() - start_time)
        if o.smooth and (len(new.triplets) > 1 or o.smooth_single_arcs) and (o.tree_iterations is not None or left >= o.smoothing_reserve):
            smoothed, why = self._smoothed(new, plan, kmax, margin, budget)
            self.last["smoothing_seconds"] = time.perf_counter() - start_time - tree_seconds
            if smoothed is not None:
                new, how = smoothed, how + f", smoothed with the start fixed ({new.length:.1f} mm)"
                self.last["smoothed"] = 1.0
            else:
                how += f", smoothing not kept: {why}"
        elif o.smooth:
            how += ", not smoothed" + (f" ({1e3 * left:.0f} ms left)" if left < o.smoothing_reserve else " (one arc)")
        return ReplanResult(True, how, new, time.perf_counter() - start_time)

    def _smoothed(self, seed: Plan, plan: Plan, kmax: float, margin: float, budget: float) -> tuple[Plan | None, str]:
        """The fixed-start smoothing of ``seed`` (``margin``: needle-surface clearance it must keep, mm),
        or None and the reason it is not kept."""
        smoother = self._smoother(plan)
        reduced = Plan(seed.entry, seed.triplets, smoother.needle, seed.target, self._scene(plan))
        result = smoother.solve(reduced, fixed_start=True)
        if not result.success:
            return None, result.message
        if result.min_clearance < margin - 1e-9:  # certified, needle surface to obstacle
            return None, f"clearance {result.min_clearance:.3f} mm below the estimate's margin {margin:.3f} mm"
        if result.max_curvature > kmax * (1.0 + 1e-9):
            return None, f"curvature {result.max_curvature:.4f} above the estimated limit {kmax:.4f} 1/mm"
        if result.length > budget:
            return None, f"length {result.length:.1f} mm above the {budget:.1f} mm left"
        return Plan(seed.entry, tuple(result.plan.triplets), plan.needle, seed.target, plan.scene), ""
