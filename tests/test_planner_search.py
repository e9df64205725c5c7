"""The improved planner's search: certified arc checks against dense exact sampling, biarcs against
the closed-form arc motion, planted scenes, narrow passages, determinism and planning from a pose."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from needle_opt import Needle, OptionsError, Pose, Sphere, move
from needle_opt.model.kinematics import move_arrays, triplets_arrays
from needle_opt.world.planted import crowded_scene, uniform_scene, walls_scene
from needle_opt.model.rotations import quat_rotate
from needle_opt.world.scene import random_scene
from needle_opt.world.verify import verify_plan
from rrt import RRTOptions, RRTPlanner
from rrt.arcs import INDEXED, ArcChecker, biarc_lengths, biarcs, bounding_spheres, frames_along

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


@pytest.mark.parametrize("seed, crowded", [(0, False), (1, False), (2, False), pytest.param(3, True, marks=pytest.mark.slow)])  # the crowded case takes ~6 s
def test_certified_prefix_is_sound_and_not_pessimistic(seed, crowded):
    rng = np.random.default_rng(seed)
    # 20 obstacles: one dense table; a crowded 300-obstacle scene: the k-d tree index (INDEXED)
    scene = crowded_scene(rng, 300).scene if crowded else random_scene(rng, 20)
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


@pytest.mark.parametrize("exact_below", [0.5, 3.0])
def test_clearance_floor_with_large_obstacles_is_exact_below_its_threshold(exact_below):
    # walls are large boxes: their bounding spheres bound nothing, so the floor must evaluate them
    scene = walls_scene(np.random.default_rng(2), 4.0).scene
    checker = ArcChecker(scene.workspace, scene.obstacles, NEED)
    pts = np.random.default_rng(5).uniform(scene.workspace.lower, scene.workspace.upper, size=(3000, 3))
    exact = np.minimum(scene.clearance(pts) - NEED, -scene.workspace.distance(pts))
    floor = checker.clearance_floor(pts, exact_below=exact_below)
    assert np.all(floor <= exact + 1e-12)
    assert np.all(floor >= np.minimum(exact, exact_below) - 1e-12)
    near = exact < exact_below
    assert near.sum() > 100 and (~near).sum() > 100
    np.testing.assert_allclose(floor[near], exact[near], atol=1e-12)


def test_indexed_clearance_floor_equals_the_dense_one_below_pad():
    scene = crowded_scene(np.random.default_rng(8), 400).scene
    indexed = ArcChecker(scene.workspace, scene.obstacles, NEED)
    assert indexed._index is not None and len(scene.obstacles) > INDEXED
    pts = np.random.default_rng(2).uniform([-5, -15, -15], [85, 15, 15], size=(4000, 3))
    exact = np.minimum(scene.clearance(pts) - NEED, -scene.workspace.distance(pts))
    floor = indexed.clearance_floor(pts, exact_below=3.0)
    assert np.all(floor <= exact + 1e-12)
    assert np.all(floor >= np.minimum(exact, 3.0) - 1e-12)


def test_bounding_spheres_contain_their_shapes():
    scene = crowded_scene(np.random.default_rng(4), 200).scene
    shapes = scene.obstacles + walls_scene(np.random.default_rng(4), 4.0).scene.obstacles
    centers, radii = bounding_spheres(shapes)
    rng = np.random.default_rng(0)
    for shape, c, r in zip(shapes, centers, radii):
        lo, hi = shape.bounds()
        pts = rng.uniform(lo, hi, size=(400, 3))
        inside = pts[shape._sdf(pts) <= 0.0]
        vertices = shape.surface_mesh()[0]
        assert np.all(np.linalg.norm(np.vstack([inside, vertices]) - c, axis=1) <= r + 1e-9)
        # tight for the kinds with their own sphere: no looser than the box's
        assert r <= 0.5 * np.linalg.norm(hi - lo) + 1e-12


def _random_pose_pairs(rng, n):
    """Random start/end positions (mm, spread 20) and unit tangents, each (n, 3)."""
    pa, pb = rng.normal(size=(n, 3)) * 20, rng.normal(size=(n, 3)) * 20
    ta, tb = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    return pa, ta / np.linalg.norm(ta, axis=1, keepdims=True), pb, tb / np.linalg.norm(tb, axis=1, keepdims=True)


def test_biarc_lengths_screen_matches_the_exact_biarcs():
    pa, ta, pb, tb = _random_pose_pairs(np.random.default_rng(11), 3000)
    n = pa.shape[0]
    kmax, max_angle = 0.04, math.pi / 2
    feasible = 0
    for ratio in (1.0, 0.5, 2.0):
        total = biarc_lengths(pa, ta, pb, tb, ratio, kmax, max_angle)
        joint, tm, d1 = biarcs(pa, ta, pb, tb, ratio)
        for i in range(n):
            if not np.isfinite(d1[i]):
                assert total[i] == math.inf
                continue
            # reference: the two arcs by the exact inverse kinematics and their turning angles
            _, l1, k1 = (float(v) for v in triplets_arrays(pa[i], frames_along(ta[i][None])[0], joint[i]))
            _, l2, k2 = (float(v) for v in triplets_arrays(joint[i], frames_along(tm[i][None])[0], pb[i]))
            a1, a2 = math.acos(np.clip(ta[i] @ tm[i], -1, 1)), math.acos(np.clip(tm[i] @ tb[i], -1, 1))
            ok = k1 <= kmax and k2 <= kmax and a1 <= max_angle and a2 <= max_angle
            margin = min(abs(k1 - kmax), abs(k2 - kmax), abs(a1 - max_angle), abs(a2 - max_angle))
            if margin < 1e-7:
                continue  # on the boundary: either verdict is right
            assert np.isfinite(total[i]) == ok
            if ok:
                assert total[i] == pytest.approx(l1 + l2, rel=1e-7, abs=1e-7)
                feasible += 1
    assert feasible > 50


def test_biarcs_join_the_poses_tangentially():
    pa, ta, pb, tb = _random_pose_pairs(np.random.default_rng(7), 200)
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


@pytest.mark.parametrize("make", [lambda r: crowded_scene(r, 100), lambda r: walls_scene(r, 4.0)])
def test_same_seed_same_plan(make):
    # the walls exercise the passage pool and the straight insertions threaded through a hole
    scene = make(np.random.default_rng(1002)).scene
    planner = RRTPlanner(scene, Needle(), RRTOptions())
    a, b = planner.plan(np.random.default_rng(4)), planner.plan(np.random.default_rng(4))
    assert a.success and b.success
    assert a.triplets == b.triplets
    np.testing.assert_array_equal(a.tree.positions, b.tree.positions)
    assert _independently_verified(scene, planner, a)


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


def _walls_search(hole, seed=1004):
    from rrt.search import Search, SearchSettings

    planted = walls_scene(np.random.default_rng(seed), hole)
    scene = planted.scene
    planner = RRTPlanner(scene, Needle(), RRTOptions())
    checker = ArcChecker(scene.workspace, scene.obstacles, NEED + scene.distance_error)
    settings = SearchSettings(
        max_curvature=1 / 25, segment_length=5.0, goal_bias=0.1, max_iterations=100, time_limit=None, max_arc_angle=math.pi / 2,
        connect_candidates=16, entry_dir=planner._entry_dir, entry_cos=math.cos(math.radians(60.0)),
    )
    xs = sorted({0.5 * (o.lower[0] + o.upper[0]) for o in scene.obstacles})
    dense = planted.dense(0.05)
    holes = np.array([dense[np.argmin(np.abs(dense[:, 0] - x))] for x in xs])  # where the planted path crosses
    return Search(scene, checker, settings, planner._sampling), scene, holes


def test_passage_points_lie_in_the_holes_and_are_free():
    search, scene, holes = _walls_search(4.0)
    pts = search._passage_points(np.random.default_rng(0), 40000)
    assert pts.shape[0] >= 5  # about one in 4000 uniform draws lands in a hole rim
    assert np.all(scene.clearance(pts) >= NEED - 1e-9)
    # the bridge test keeps hole points, not points on the walls' open faces (large obstacles are
    # evaluated exactly for it): most lie within 3 mm of a hole's centre line crossing
    near = np.min(np.linalg.norm(pts[:, None, :] - holes[None], axis=-1), axis=1) < 3.0
    assert near.mean() > 0.8


def test_threaded_insertions_are_straight_free_and_pass_the_hole():
    from rrt.search import _THROUGH, _Tree

    search, scene, holes = _walls_search(4.0)
    fwd = _Tree(16)
    rng = np.random.default_rng(3)
    tips = []
    for _ in range(20):
        tips += search._thread_zone(fwd, holes[:1], rng)
    assert len(tips) >= 3  # a 4 mm hole in line with part of the entry zone
    cos_cone = math.cos(math.radians(60.0))
    for tip in tips:
        chain = fwd.chain(tip)[::-1]  # root ... tip
        root = fwd.p[chain[0]]
        assert fwd.free[chain[0]] and not np.any(fwd.free[chain[1:]])
        assert scene.in_entry_zone(root)
        direction = (fwd.p[tip] - root) / np.linalg.norm(fwd.p[tip] - root)
        assert direction @ search.s.entry_dir >= cos_cone - 1e-12
        # all nodes on one straight line, headings along it
        for node in chain[1:]:
            off = fwd.p[node] - root
            np.testing.assert_allclose(off - (off @ direction) * direction, 0.0, atol=1e-9)
            np.testing.assert_allclose(quat_rotate(fwd.q[node], EX), direction, atol=1e-9)
        # beyond the hole, by at most _THROUGH, and free (dense exact clearance)
        past = (fwd.p[tip] - holes[0]) @ direction
        assert 0.0 < past <= _THROUGH + 1e-9
        s = np.linspace(0.0, np.linalg.norm(fwd.p[tip] - root), 2000)
        pts = root + s[:, None] * direction
        assert scene.clearance(pts).min() >= NEED - 1e-9


def test_free_entry_roots_never_grow_outside_the_entry_cone():
    # a forward tree of free-heading entry-zone roots only: samples behind the zone (outside the
    # 60 deg cone around entry -> target) must not start an insertion from a root turned towards them
    from rrt.search import _ID, _Tree

    search, scene, _ = _walls_search(4.0)
    fwd = _Tree(16)
    for c in np.vstack([scene.entry_zone.center[None], scene.entry_zone.sample(np.random.default_rng(1), 7)]):
        fwd.add(c, _ID, -1, free=True)
    behind = scene.entry_zone.center - 15.0 * search.s.entry_dir + np.random.default_rng(2).normal(size=(16, 3))
    assert search._round(fwd, behind, is_forward=True) == []
    assert fwd.n == 8
    # samples inside the cone do grow, each from a root heading inside the cone
    ahead = scene.entry_zone.center + 8.0 * search.s.entry_dir + 0.5 * np.random.default_rng(3).normal(size=(16, 3))
    tips = search._round(fwd, ahead, is_forward=True)
    assert tips
    for tip in tips:
        chain = fwd.chain(tip)[::-1]
        heading = fwd.p[chain[1]] - fwd.p[chain[0]]
        assert heading @ search.s.entry_dir / np.linalg.norm(heading) >= math.cos(math.radians(60.0)) - 1e-12
