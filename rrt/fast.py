"""The fast improved planner: :mod:`rrt.search` behind the :class:`~rrt.planner.RRTPlanner` API.

``FastPlanner(scene, options).plan(rng)`` returns the same verified :class:`~rrt.planner.PlanResult`
as ``RRTPlanner``; ``plan(rng, start=pose)`` plans from a given forward tip pose instead of the
entry zone (the replanning use: the tip's current estimate towards the target).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from needle_opt.errors import OptionsError
from needle_opt.kinematics import Pose, Triplet, move_arrays, triplets_arrays
from needle_opt.path import Path
from needle_opt.scene import Sphere
from needle_opt.verify import verify_plan

from .arcs import ArcChecker
from .planner import PlanResult, RRTPlanner, Tree
from .search import Search, SearchSettings

__all__ = ["FastPlanner"]


class FastPlanner(RRTPlanner):
    """Bidirectional arc RRT with certified batched checks (see :mod:`rrt.search`).

    Parameters
    ----------
    scene, options
        As for :class:`~rrt.planner.RRTPlanner` (``options.variant`` must be ``"improved"``).
    bidirectional, partial, greedy, passage, batch
        Search features (for ablations): a forward tree from the entry zone joined by biarcs;
        extensions kept up to their first contact; repeated extensions towards a sample; the
        probability of drawing a retracted (narrow-passage) sample; samples per batched round.
    """

    def __init__(self, scene, options=None, *, bidirectional: bool = True, partial: bool = True, greedy: int = 4, passage: float = 0.0, batch: int = 8) -> None:
        super().__init__(scene, options)
        if self.options.variant != "improved":
            raise OptionsError(f"FastPlanner runs the improved variant, got variant={self.options.variant!r}")
        self._features = dict(bidirectional=bool(bidirectional), partial=bool(partial), greedy=int(greedy), passage=float(passage), batch=int(batch))
        self._arcs = None

    def _settings(self, time_limit) -> SearchSettings:
        o = self.options
        return SearchSettings(
            max_curvature=o.max_curvature,
            segment_length=o.segment_length,
            goal_bias=o.goal_bias,
            max_iterations=o.max_iterations,
            time_limit=time_limit,
            max_arc_angle=o.max_arc_angle,
            connect_candidates=o.connect_candidates,
            entry_dir=self._entry_dir,
            entry_cos=math.cos(o.entry_cone) if o.entry_cone is not None else -1.0,
            **self._features,
        )

    def plan(self, rng: np.random.Generator, start: Pose | None = None) -> PlanResult:
        """Search for a feasible insertion (verified); never raises for an expected failure.

        Parameters
        ----------
        rng : numpy.random.Generator
            Source of all randomness (same seed ⇒ same result).
        start : Pose, optional
            Plan from this forward tip pose (position mm, tangent = insertion direction) instead of
            from the entry zone; the entry cone does not apply.
        """
        if not isinstance(rng, np.random.Generator):
            raise OptionsError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if start is not None and not isinstance(start, Pose):
            raise OptionsError(f"start must be a needle_opt.Pose, got {type(start).__name__}")
        t0 = time.perf_counter()
        opts, scene = self.options, self.scene
        need = scene.needle_radius + opts.clearance_margin
        empty = Tree(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, dtype=int))
        for what, point in (("target", scene.target), ("start", None if start is None else start.position)):
            if point is None:
                continue
            clearance = float(scene.clearance(point)) if scene.obstacles else math.inf
            if clearance < need:
                message = f"{what} not reachable: its clearance {clearance:.3f} mm is below needle radius + margin = {need:.3f} mm"
                return PlanResult(False, message, 0, time.perf_counter() - t0, empty, variant=opts.variant)
        if self._arcs is None:
            self._arcs = ArcChecker(scene.workspace, scene.obstacles, need + getattr(scene, "distance_error", 0.0))
        settings = self._settings(opts.time_limit)
        if start is not None:
            settings = dataclasses.replace(settings, entry_dir=None)
        outcome = Search(scene, self._arcs, settings, self._sampling_for(start)).run(rng, start=start, t0=t0)
        tree = Tree(*outcome.backward)
        if not outcome.found:
            return PlanResult(False, outcome.message, outcome.iterations, time.perf_counter() - t0, tree, variant=opts.variant)
        return self._verified(tree, outcome, start, t0)

    def _sampling_for(self, start: Pose | None):
        if start is None:
            return self._sampling
        from needle_opt.scene import Box

        lo = np.minimum(self._sampling.lower, start.position - self.options.sampling_padding)
        hi = np.maximum(self._sampling.upper, start.position + self.options.sampling_padding)
        ws = self.scene.workspace
        return Box(np.maximum(lo, ws.lower), np.minimum(hi, ws.upper))

    def _verified(self, tree: Tree, outcome, start: Pose | None, t0: float) -> PlanResult:
        opts, scene = self.options, self.scene
        entry = outcome.entry
        triplets = []
        p, q = entry.position, entry.quaternion
        for point in outcome.waypoints[1:]:
            theta, length, curvature = (float(v) for v in triplets_arrays(p, q, point))
            triplets.append(Triplet(theta, length, curvature))
            p, q = move_arrays(p, q, theta, length, curvature)
        # from a given start the entry zone is that pose's position (the verifier checks the entry)
        check_scene = scene if start is None else dataclasses.replace(scene, entry_zone=Sphere(start.position, 1e-3, name="start"))
        verification = verify_plan(
            check_scene,
            entry,
            triplets,
            max_curvature=opts.max_curvature,
            margin=opts.clearance_margin,
            entry_direction=None if start is not None else self._entry_dir,
            entry_cone=None if start is not None else opts.entry_cone,
        )
        waypoints = outcome.waypoints
        if not verification.ok:
            message = "solution rejected by verification: " + "; ".join(verification.reasons)
            return PlanResult(False, message, outcome.iterations, time.perf_counter() - t0, tree, waypoints, entry, tuple(triplets), None, verification, opts.variant)
        path = Path.from_triplets(entry, triplets).interpolate(opts.path_spacing, method="arc")
        message = (
            f"connected after {outcome.iterations} samples ({len(tree)} backward + {outcome.forward[0].shape[0]} forward nodes, "
            f"{len(triplets)} arcs, {verification.length:.1f} mm)"
        )
        return PlanResult(True, message, outcome.iterations, time.perf_counter() - t0, tree, waypoints, entry, tuple(triplets), path, verification, opts.variant)
