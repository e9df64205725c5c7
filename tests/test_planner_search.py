"""The improved planner's search: certified arc checks against dense exact sampling, biarcs against
the closed-form arc motion, planted scenes, narrow passages, determinism and planning from a pose."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from needle_opt import Needle, OptionsError, Pose, Sphere, move
from needle_opt.kinematics import move_arrays, triplets_arrays
from needle_opt.planted import crowded_scene, uniform_scene, walls_scene
from needle_opt.rotations import quat_rotate
from needle_opt.scene import random_scene
from needle_opt.verify import verify_plan
from rrt import RRTOptions, RRTPlanner
from rrt.arcs import ArcChecker, biarcs, frames_along

EX = np.array([1.0, 0.0, 0.0])
NEED = 1.5  # default needle radius 0.5 + 1 mm margin


def _random_arcs(rng, n, scene):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p = rng.uniform([0.0, -15.0, -15.0], [80.0, 15.0, 15.0], size=(n, 3))
    return p, q, rng.uniform(-math.pi, math.pi, n), rng.uniform(0.5, 30.0, n), rng.uniform(0.0, 0.04, n)


def _dense_margin(scene, p, q, th, ln, k, spacing=0.005):
    """Arc lengths (M,) and the exact margin min(clearance − NEED, workspace depth) there, mm."""
    s = np.append(np.arange(0.0, ln, spacing), ln)
    pts, _ = move_arrays(p, q, th, s, k)
    return s, np.minimum(scene.clearance(pts) - NEED, -scene.workspace.distance(pts))


@pytest.mark.parametrize("seed", range(3))
def test_certified_prefix_is_sound_and_not_pessimistic(seed):
    rng = np.random.default_rng(seed)
    scene = random_scene(rng, 20)
    checker = ArcChecker(scene.workspace, scene.obstacles, NEED)
    p, q, th, ln, k = _random_arcs(rng, 40, scene)
    free = checker.free_lengths(p, q, th, ln, k)
    n_blocked = n_free = 0
    for i in range(len(ln)):
        s, margin = _dense_margin(scene, p[i], q[i], th[i], ln[i], k[i])
        bad = margin < 0.0
        first = float(s[np.argmax(bad)]) if np.any(bad) else math.inf
        # sound: no densely sampled point inside the certified prefix violates the clearance
        assert free[i] <= first + 1e-9
        # not pessimistic: where the arc clears the need by 0.01 mm up to some arc length, the
        # certificate reaches to within one 0.5 mm sampling interval of it (all of it if free)
        clear = margin >= 0.01
        good = float(s[np.argmin(clear)]) if not np.all(clear) else float(ln[i])
        if good == ln[i]:
            assert free[i] == pytest.approx(ln[i], abs=1e-12)
            n_free += 1
        else:
            assert free[i] >= good - 0.5 - 1e-9
            n_blocked += np.isfinite(first)
    assert n_blocked > 5 and n_free > 5  # the draw exercised both outcomes


def test_clearance_floor_is_exact_near_obstacles_and_a_lower_bound_elsewhere():
    scene = crowded_scene(np.random.default_rng(3), 100).scene
    checker = ArcChecker(scene.workspace, scene.obstacles, NEED)
    pts = np.random.default_rng(1).uniform([-5, -20, -20], [85, 20, 20], size=(2000, 3))
    exact = np.minimum(scene.clearance(pts) - NEED, -scene.workspace.distance(pts))
    floor = checker.clearance_floor(pts)
    assert np.all(floor <= exact + 1e-12)
    near = exact < 0.5
    np.testing.assert_allclose(floor[near], exact[near], atol=1e-12)


def test_biarcs_join_the_poses_tangentially():
    rng = np.random.default_rng(7)
    n = 200
    pa, pb = rng.normal(size=(n, 3)) * 20, rng.normal(size=(n, 3)) * 20
    ta, tb = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    ta /= np.linalg.norm(ta, axis=1, keepdims=True)
    tb /= np.linalg.norm(tb, axis=1, keepdims=True)
    checked = 0
    for ratio in (1.0, 0.5, 2.0):
        joint, tm, d1 = biarcs(pa, ta, pb, tb, ratio)
        for i in np.flatnonzero(np.isfinite(d1)):
            start = Pose(pa[i], frames_along(ta[i][None])[0])
            arc1 = triplets_arrays(start.position, start.quaternion, joint[i])
            mid = move(start, *(float(v) for v in arc1))
            np.testing.assert_allclose(mid.position, joint[i], atol=1e-8)
            np.testing.assert_allclose(mid.tangent, tm[i], atol=1e-7)
            arc2 = triplets_arrays(mid.position, mid.quaternion, pb[i])
            end = move(mid, *(float(v) for v in arc2))
            np.testing.assert_allclose(end.position, pb[i], atol=1e-7)
            np.testing.assert_allclose(end.tangent, tb[i], atol=1e-6)
            checked += 1
    assert checked > 300


def test_frames_along_points_body_x_along_the_direction():
    d = np.vstack([np.random.default_rng(0).normal(size=(100, 3)), [[-1.0, 0, 0], [1.0, 0, 0], [-1.0, 1e-13, 0]]])
    q = frames_along(d)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_rotate(q, EX), d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-9)


@pytest.mark.parametrize("make", [lambda r: crowded_scene(r, 60), lambda r: uniform_scene(r, 100), lambda r: walls_scene(r, 4.0)])
def test_planted_paths_are_feasible(make):
    planted = make(np.random.default_rng(5))
    scene = planted.scene
    direction = scene.target - scene.entry_center
    check = verify_plan(scene, planted.entry, planted.triplets, needle=Needle(), margin=1.0, entry_direction=direction / np.linalg.norm(direction), entry_cone=math.radians(60))
    assert check.ok, check.reasons
    assert planted.clearance >= 2.0 - 1e-9


def _independently_verified(scene, planner, result):
    o = planner.options
    return verify_plan(scene, result.entry, result.triplets, needle=planner.needle, margin=o.clearance_margin, entry_direction=planner._entry_dir, entry_cone=o.entry_cone).ok


@pytest.mark.parametrize("hole", [4.0, pytest.param(3.4, marks=pytest.mark.slow)])
def test_narrow_passage_walls_are_crossed(hole):
    scene = walls_scene(np.random.default_rng(1001), hole).scene
    planner = RRTPlanner(scene, Needle(), RRTOptions(max_iterations=40000))
    result = planner.plan(np.random.default_rng(1))
    assert result.success, result.message
    assert _independently_verified(scene, planner, result)
    # the plan really passes both walls: its x spans both and it ends at the target
    xs = sorted({0.5 * (o.lower[0] + o.upper[0]) for o in scene.obstacles})
    dense = result.plan.path(0.2).positions
    assert dense[0, 0] < xs[0] and dense[-1, 0] > xs[1]
    np.testing.assert_allclose(dense[-1], scene.target, atol=1e-6)


@pytest.mark.slow
def test_crowded_scene_is_solved_and_verified():
    scene = crowded_scene(np.random.default_rng(1000), 200).scene
    planner = RRTPlanner(scene, Needle(), RRTOptions(max_iterations=40000))
    result = planner.plan(np.random.default_rng(0))
    assert result.success, result.message
    assert _independently_verified(scene, planner, result)


def test_same_seed_same_plan():
    scene = crowded_scene(np.random.default_rng(1002), 100).scene
    planner = RRTPlanner(scene, Needle(), RRTOptions())
    a, b = planner.plan(np.random.default_rng(4)), planner.plan(np.random.default_rng(4))
    assert a.success and b.success
    assert a.triplets == b.triplets
    np.testing.assert_array_equal(a.tree.positions, b.tree.positions)


def test_plan_from_a_given_pose():
    planted = crowded_scene(np.random.default_rng(1003), 50)
    scene = planted.scene
    # a pose part-way along the planted insertion (the tip during insertion)
    first = planted.triplets[0]
    start = move(planted.entry, first.theta, 0.5 * first.length, first.curvature)
    planner = RRTPlanner(scene, Needle(), RRTOptions())
    result = planner.plan(np.random.default_rng(0), start=start)
    assert result.success, result.message
    np.testing.assert_allclose(result.entry.position, start.position, atol=0)
    np.testing.assert_allclose(result.entry.tangent, start.tangent, atol=1e-12)
    # verified from that pose: the scene with the start as its (point-like) entry zone
    at_start = dataclasses.replace(scene, entry_zone=Sphere(start.position, 1e-6))
    check = verify_plan(at_start, result.entry, result.triplets, needle=Needle(), margin=1.0)
    assert check.ok, check.reasons
    assert not scene.in_entry_zone(start.position)  # a real replanning start, not an entry


def test_start_pose_is_refused_by_other_variants_and_must_be_a_pose():
    scene = crowded_scene(np.random.default_rng(1003), 10).scene
    pose = Pose(np.array([1.0, 0.0, 0.0]))
    with pytest.raises(OptionsError, match="improved variant only"):
        RRTPlanner(scene, Needle(), RRTOptions(variant="legacy")).plan(np.random.default_rng(0), start=pose)
    with pytest.raises(OptionsError, match="start must be a needle_opt.Pose"):
        RRTPlanner(scene, Needle(), RRTOptions()).plan(np.random.default_rng(0), start=[1.0, 0.0, 0.0])


def test_legacy_variant_still_plans_dbs():
    from needle_opt import dbs_scene

    result = RRTPlanner(dbs_scene(), Needle(), RRTOptions(variant="legacy")).plan(np.random.default_rng(0))
    assert result.success and result.variant == "legacy"


@pytest.mark.parametrize("kwargs, name", [({"passage_bias": 1.5}, "passage_bias"), ({"batch": 0}, "batch"), ({"greedy": -1}, "greedy"), ({"bidirectional": 1}, "bidirectional"), ({"forward_every": 1}, "forward_every")])
def test_bad_search_options_name_the_option(kwargs, name):
    with pytest.raises(OptionsError, match=name):
        RRTOptions(**kwargs)
