"""The improved planner's levels of preference (reserve + wide clearance, reserve, whole κmax): the
first level alone decides what it solves, a search stepped round by round gives the outcome of one
run, and a search that continues a stricter search's trees holds only arcs valid at its settings."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from needle_opt import Needle, dbs_scene
from needle_opt.model.kinematics import move_arrays, triplets_arrays
from needle_opt.world.planted import crowded_scene
from rrt import RRTOptions, RRTPlanner
from rrt import planner as planner_module
from rrt.arcs import ArcChecker
from rrt.search import Search, SearchSettings

NEED = 1.5  # default needle radius 0.5 + 1 mm margin


def _advance(steps):
    """One round of a Search.rounds generator: its outcome when it ended, else None."""
    try:
        next(steps)
    except StopIteration as done:
        return done.value
    return None


def _settings(planner: RRTPlanner, kappa: float, samples: int) -> SearchSettings:
    o = planner.options
    return SearchSettings(
        max_curvature=kappa, segment_length=o.segment_length, goal_bias=o.goal_bias, max_iterations=samples, time_limit=None,
        max_arc_angle=o.max_arc_angle, connect_candidates=o.connect_candidates, entry_dir=planner._entry_dir,
        entry_cos=math.cos(o.entry_cone), bidirectional=o.bidirectional, greedy=o.greedy, passage=o.passage_bias, batch=o.batch,
        forward_every=o.forward_every,
    )


def test_rounds_one_at_a_time_give_the_outcome_of_one_run():
    scene = crowded_scene(np.random.default_rng(3), 200).scene
    planner = RRTPlanner(scene, Needle(), RRTOptions())
    checker = ArcChecker(scene.workspace, scene.obstacles, NEED)
    settings = _settings(planner, 1 / 25, 3000)
    whole = Search(scene, checker, settings, planner._sampling).run(np.random.default_rng(5))
    search = Search(scene, checker, settings, planner._sampling)
    steps, outcome, turns = search.rounds(np.random.default_rng(5)), None, 0
    while outcome is None:
        outcome = _advance(steps)
        turns += 1
    assert whole.found and outcome.found
    assert outcome.iterations == whole.iterations == search.iterations
    assert np.array_equal(outcome.waypoints, whole.waypoints)
    assert turns == math.ceil(whole.iterations / settings.batch)  # one turn per round (the last returns its outcome)


def test_first_level_alone_decides_what_it_solves():
    """The DBS scene is solved by the first level: the plan is the one a single search at that level's
    settings (planning curvature, margin + reserve clearance, an eighth of the samples) finds."""
    scene, needle = dbs_scene(), Needle()
    planner = RRTPlanner(scene, needle, RRTOptions())
    result = planner.plan(np.random.default_rng(0))
    assert result.success and "clearance >= 2 mm" in result.message, result.message
    share = math.ceil(planner_module.RESERVED_SHARE / 2 * planner.options.max_iterations)
    assert result.iterations < share
    wide = ArcChecker(scene.workspace, scene.obstacles, planner._need + planner.options.reserve_clearance + scene.distance_error)
    settings = _settings(planner, needle.planning_curvature, share)
    alone = Search(scene, wide, settings, planner._sampling).run(np.random.default_rng(0))
    assert alone.found and alone.iterations == result.iterations
    assert np.array_equal(alone.waypoints, result.waypoints)


def _arc_margin(scene, p, q, child, spacing=0.01):
    """The arc from pose (p, q) to ``child`` (the planner's own closed form), its curvature and the
    least exact clearance along it, densely sampled."""
    th, ln, k = (float(v) for v in triplets_arrays(p, q, child))
    s = np.append(np.arange(0.0, ln, spacing), ln)
    pts, _ = move_arrays(p, q, th, s, k)
    return k, ln, float(scene.clearance(pts).min())


def test_continued_trees_hold_only_arcs_valid_at_the_looser_level():
    """Two strict searches (planning curvature; 2.5 mm and 1.5 mm clearance) that find nothing in 160
    samples, then a search at the whole κmax with 1.5 mm that continues both: the merged trees hold
    every node of both (the target root and the entry-zone centre root shared), and every merged node hangs
    from a node of its own tree by an arc within the planning curvature that keeps 1.5 mm (checked
    densely with the exact distance)."""
    scene = crowded_scene(np.random.default_rng(11), 300).scene
    planner = RRTPlanner(scene, Needle(), RRTOptions())
    strict = [Search(scene, ArcChecker(scene.workspace, scene.obstacles, need), _settings(planner, 0.03, 160), planner._sampling) for need in (NEED + 1.0, NEED)]
    for search, seed in zip(strict, (1, 4)):
        assert not search.run(np.random.default_rng(seed)).found and search.back.n > 20 and search.fwd.n > 8
    loose = Search(scene, ArcChecker(scene.workspace, scene.obstacles, NEED), _settings(planner, 1 / 25, 0), planner._sampling)
    steps = loose.rounds(np.random.default_rng(2), grown=strict)
    _advance(steps)  # the setup merges; max_iterations 0 then ends the search
    back, fwd = loose.back, loose.fwd
    a, b = strict
    # both trees' first roots are shared: the target, and the entry zone's centre (the forward trees' first free root)
    assert back.n == a.back.n + b.back.n - 1 and fwd.n == a.fwd.n + b.fwd.n - 1
    assert int(np.sum(back.parent[: back.n] < 0)) == 1 and back.free[0]
    assert np.array_equal(back.p[: back.n], np.vstack([a.back.p[: a.back.n], b.back.p[1 : b.back.n]]))
    assert np.array_equal(fwd.p[: fwd.n], np.vstack([a.fwd.p[: a.fwd.n], b.fwd.p[1 : b.fwd.n]]))
    assert int(np.sum(fwd.parent[: fwd.n] < 0)) == int(np.sum(a.fwd.parent[: a.fwd.n] < 0)) + int(np.sum(b.fwd.parent[: b.fwd.n] < 0)) - 1
    checked = 0
    for tree in (back, fwd):
        for i in range(tree.n):
            parent = int(tree.parent[i])
            if parent < 0 or tree.free[parent]:
                continue  # roots, and straight segments from a free-heading root
            k, ln, clearance = _arc_margin(scene, tree.p[parent], tree.q[parent], tree.p[i])
            assert k <= 0.03 * (1 + 1e-9) and ln > 0.0
            assert clearance >= NEED - 1e-6
            checked += 1
    assert checked > 40


def test_a_plan_from_a_continued_level_names_its_level_and_is_verified():
    """On a 500-obstacle planted field whose first level finds nothing, the plan (from a level that
    continued its trees) is verified, its message names the level, and its curvature and clearance
    keep that level."""
    scene = crowded_scene(np.random.default_rng(1000), 500).scene
    needle = Needle()
    result = RRTPlanner(scene, needle, RRTOptions()).plan(np.random.default_rng(0))
    assert result.success and result.verification.ok, result.message
    assert result.iterations > planner_module.RESERVED_SHARE / 2 * 20000
    v = result.verification
    if "clearance >=" in result.message:
        assert v.min_clearance >= 2.0 - 1e-6 and v.max_curvature <= needle.planning_curvature * (1 + 1e-9)
    elif "within the control reserve" in result.message and "whole kappa_max" not in result.message:
        assert v.min_clearance >= 1.0 - 1e-6 and v.max_curvature <= needle.planning_curvature * (1 + 1e-9)
    else:
        assert "at the whole kappa_max (none within the control reserve after" in result.message
        assert v.max_curvature <= needle.max_curvature * (1 + 1e-9)


def test_reserve_levels_use_their_whole_share_before_the_whole_needle():
    """An 89 % reserve leaves 1/227 mm^-1, too little to get round the DBS scene's blocked straight
    line: both reserve levels run to their eighth of 8000 samples (the second continuing the first's
    trees), and the plan at the whole κmax says that all 2 x 1000 samples within the
    reserve were spent; it bends beyond the planning curvature, within κmax, and is verified."""
    needle = Needle(max_curvature=1.0 / 25.0, control_reserve=0.89)
    result = RRTPlanner(dbs_scene(), needle, RRTOptions(max_iterations=8000)).plan(np.random.default_rng(0))
    assert result.success and result.verification.ok, result.message
    assert "at the whole kappa_max (none within the control reserve after 2000 samples)" in result.message
    assert needle.planning_curvature < result.verification.max_curvature <= needle.max_curvature * (1 + 1e-9)
    assert result.iterations > 2000
