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

Best effort and the closed-form no-tree decision: :mod:`rrt.best_effort`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from needle_opt._validation import as_float, as_int, strict_options
from needle_opt.errors import OptionsError
from needle_opt.interfaces import ReplanResult
from needle_opt.model.kinematics import Pose, Triplet, move_arrays, triplets_arrays
from needle_opt.plan import Plan
from needle_opt.model.reach import OUT_OF_REACH, nearest_reachable
from needle_opt.loop.replanning import estimated_curvature_scale

from rrt.best_effort import _check_best_effort, _checked, _no_tree_reason, _sigma, best_effort_plan

__all__ = ["ReplanOptions", "ArcReplanner"]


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


class ArcReplanner:
    """Plans from the estimated tip to the target of the current plan (a
    :class:`~needle_opt.interfaces.Replanner`).

    Parameters
    ----------
    options : ReplanOptions, optional

    Notes
    -----
    The scene, needle and target are the current plan's; the curvature limit is the estimate's
    effective κmax (``curvature_scale × κmax`` when the estimate carries one, capped at the
    needle's nominal κmax, the largest a :class:`~needle_opt.Plan` may hold) less the reserve.
    """

    name = "arc RRT from the tip"
    kind = "arc"
    summary = "a forward arc tree from the estimated tip"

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
