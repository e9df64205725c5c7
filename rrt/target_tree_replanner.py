"""Replanning with the planner's own tree, grown
*from the target back* to the tip's reachable cone (:meth:`rrt.RRTPlanner.plan` with
``start=estimate``, at the estimated curvature less the reserve), then a smoothing of that seed with
the start pose held fixed (:meth:`needle_opt.smoothing.Smoother.solve` with ``fixed_start=True``),
whose NLP is built once per anatomy by :meth:`TargetTreeReplanner.prepare` before the insertion.

Best effort and the closed-form no-tree decision: :mod:`rrt.best_effort`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from needle_opt._validation import _fmt, as_float, as_int, strict_options
from needle_opt.errors import InvalidInputError, OptionsError
from needle_opt.interfaces import ReplanResult
from needle_opt.model.kinematics import Pose
from needle_opt.plan import Plan
from needle_opt.model.reach import OUT_OF_REACH, nearest_reachable
from needle_opt.loop.replanning import estimated_curvature_scale

from rrt.best_effort import _check_best_effort, _checked, _no_tree_reason, _sigma, best_effort_plan

__all__ = ["TargetTreeOptions", "TargetTreeReplanner"]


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
        results page of ``needle-opt study controllers --adaptive`` shows the replan times), the smoothing after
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
        numbers are on the results page of ``needle-opt study controllers --adaptive``). The closed-form skip of a tree that cannot connect applies either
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

    clearance_margin: float = 1.0  # as the planner's and the smoother's: 0.5 mm let the loop's tracking error touch (docs: "How the defaults were chosen")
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
                raise E(f"{name} must be a bool, got {_fmt(getattr(self, name))}")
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

    Notes
    -----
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
    kind = "target-tree"
    summary = "the planner's tree from the target back to the tip, then a fixed-start smoothing"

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
            reduced = replace(plan.needle, max_curvature=plan.needle.max_curvature * (1.0 - o.curvature_reserve), control_reserve=0.0)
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
            needle = replace(plan.needle, max_curvature=kmax, control_reserve=0.0)  # curvature_reserve is in kmax already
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
