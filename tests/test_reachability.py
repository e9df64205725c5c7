"""The infeasibility certificate: never "unreachable" on planted solvable problems, the funnel lemma
against brute-force curvature-bounded curves, the cell rule against exact distances, proofs on
sealed and aimed-into-a-wall problems."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from needle_opt import Pose, dbs_scene
from needle_opt.model.kinematics import move_arrays
from needle_opt.model.rotations import quat_rotate
from needle_opt.world.planted import crowded_scene, walls_scene
from needle_opt.world.scene import Box, Sphere

from .planted_cases import planted_problem
from .sweeps import FULL_SWEEPS, sweep
from rrt.reachability import _Trusted, _funnel_blocked, _funnel_flood, blocked_cells, prove_unreachable

NEED, KMAX = 1.5, 1.0 / 25.0




def _no_false_infeasible(cases):
    for kind, seed in cases:
        planted = planted_problem(kind, seed)
        proof = prove_unreachable(planted.scene, planted.entry, planted.scene.target, NEED, KMAX)
        # the planted insertion keeps at least 2 mm (crowded: 3 mm) of the obstacles: a plan exists
        assert planted.clearance >= NEED
        assert not proof.proved, (kind, seed, proof.reason)


@pytest.mark.parametrize("kind", ["crowded", "uniform", "walls"])
def test_no_false_infeasible_on_15_planted_problems(kind):
    """5 planted problems of each kind (15 in the fast suite; 200 more in the slow one)."""
    _no_false_infeasible([(kind, s) for s in range(5)])


@pytest.mark.slow
def test_no_false_infeasible_on_200_planted_problems():
    """200 planted problems with NEEDLE_OPT_FULL_SWEEPS=1, an even 60 of them otherwise."""
    _no_false_infeasible(sweep([("crowded", s) for s in range(100, 200)] + [("uniform", s) for s in range(100, 150)] + [("walls", s) for s in range(100, 150)], 60))


def test_funnel_lemma_against_random_curves(rng):
    """Every curvature-bounded curve's point at arc length sigma lies in the cap |d| <= sigma,
    d . t0 >= sin(k sigma) / k (brute force over random arc chains, including the extreme
    full-curvature circle, which meets the bound with equality)."""
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    worst = math.inf
    for _ in range(300):
        n = int(rng.integers(1, 8))
        lengths = rng.uniform(0.2, 8.0, n)
        kappas = np.where(rng.random(n) < 0.5, KMAX, rng.uniform(0.0, KMAX, n))
        thetas = rng.uniform(-math.pi, math.pi, n)
        p, q = np.zeros(3), q0
        s = 0.0
        for theta, length, kappa in zip(thetas, lengths, kappas):
            sub = np.linspace(0.0, length, 9)[1:]
            pts, _ = move_arrays(p, q, theta, sub, kappa)
            for si, pt in zip(s + sub, pts):
                if KMAX * si <= math.pi:
                    assert np.linalg.norm(pt) <= si + 1e-9
                    slack = pt[0] - math.sin(KMAX * si) / KMAX
                    assert slack >= -1e-9
                    worst = min(worst, slack)
            p, q = move_arrays(p, q, theta, length, kappa)
            s += length
    # the full-curvature circle (theta fixed, kappa = kmax) attains the bound
    pts, _ = move_arrays(np.zeros(3), q0, 0.3, np.array([10.0]), KMAX)
    assert pts[0, 0] == pytest.approx(math.sin(KMAX * 10.0) / KMAX, abs=1e-9)


def test_blocked_cells_are_wholly_too_close(rng):
    """Every point of a blocked cell (random points per cell) is closer than need - slack to an
    obstacle by the exact distance."""
    scene = dbs_scene()
    a, slack = 1.0, 0.06
    blocked, lower = blocked_cells(scene, NEED, a, slack)
    idx = np.argwhere(blocked)
    assert idx.shape[0] > 1000
    pick = idx[rng.choice(idx.shape[0], 400, replace=False)]
    points = lower + (pick[:, None, :] + rng.random((400, 20, 3))) * a
    assert float(scene.clearance(points.reshape(-1, 3)).max()) < NEED - slack
    # and the obstacle interiors are blocked (not vacuous): the caudate head's centre cell
    c = np.floor((scene.obstacles[0].center - lower) / a).astype(int)
    assert blocked[tuple(c)]


def test_sealed_target_is_proved_and_an_open_hole_is_not():
    planted = walls_scene(np.random.default_rng(3))
    scene = planted.scene
    x = float(scene.obstacles[0].bounds()[0][0])
    seal = Box([x - 0.2, -45.0, -45.0], [x + 0.8, 45.0, 45.0], name="seal")
    sealed = dataclasses.replace(scene, obstacles=scene.obstacles + (seal,))
    proof = prove_unreachable(sealed, planted.entry, scene.target, NEED, KMAX)
    assert proof.proved and "not connected" in proof.reason
    assert not prove_unreachable(scene, planted.entry, scene.target, NEED, KMAX).proved


def test_closed_box_around_the_target():
    scene = dbs_scene()
    t = scene.target
    walls = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            lo, hi = t - 5.0, t + 5.0
            if sign > 0:
                lo = lo.copy()
                lo[axis] = t[axis] + 4.0
            else:
                hi = hi.copy()
                hi[axis] = t[axis] - 4.0
            walls.append(Box(lo, hi, name=f"face {axis}{sign:+.0f}"))
    boxed = dataclasses.replace(scene, obstacles=scene.obstacles + tuple(walls))
    start = Pose.looking_along(scene.entry_center, t - scene.entry_center)
    assert prove_unreachable(boxed, start, t, NEED, KMAX).proved
    # one face missing: the box is open and nothing is proved
    opened = dataclasses.replace(scene, obstacles=scene.obstacles + tuple(walls[:-1]))
    assert not prove_unreachable(opened, start, t, NEED, KMAX).proved


@pytest.mark.parametrize("gap, proved", [(2.2, True), (30.0, False)])
def test_aimed_into_a_plate(gap, proved):
    """A plate 2.2 mm ahead cannot be steered around (the needle turns 0.1 mm sideways in 2 mm);
    30 mm ahead it can (and the plate does not seal the workspace)."""
    scene = dataclasses.replace(dbs_scene(), obstacles=())
    start = Pose.looking_along([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    plate = Box([gap, -15.0, -15.0], [gap + 1.0, 15.0, 15.0], name="plate")
    proof = prove_unreachable(dataclasses.replace(scene, obstacles=(plate,)), start, scene.target, NEED, KMAX)
    assert proof.proved is proved
    if proved:
        assert "steer around" in proof.reason
    # the plate's side is open: straight-line connectivity alone never proves it
    assert not prove_unreachable(dataclasses.replace(scene, obstacles=(plate,)), start, scene.target, NEED, None).proved


def test_max_length():
    scene = dbs_scene()
    start = Pose.looking_along(scene.entry_center, scene.target - scene.entry_center)
    far = float(np.linalg.norm(scene.target - scene.entry_center))
    assert prove_unreachable(scene, start, scene.target, NEED, KMAX, max_length=0.9 * far).proved
    assert not prove_unreachable(scene, start, scene.target, NEED, KMAX, max_length=1.5 * far).proved
    # the heading of the funnel: the tangent is body x
    assert np.allclose(quat_rotate(start.quaternion, np.array([1.0, 0.0, 0.0])), start.tangent)


def _hugged_path(rng, n_obstacles=400):
    """A random curvature-bounded path from the origin along +x (mostly full-curvature arcs, random
    rolls, 20 mm) and spheres grown to touch its need-tube: every one keeps the path NEED mm clear
    (less 0.004 mm for the sampling), so a plan along it exists. Returns (scene, start, end)."""
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    p, q, dense = np.zeros(3), q0, [np.zeros((1, 3))]
    for _ in range(int(rng.integers(1, 5))):
        theta = float(rng.uniform(-math.pi, math.pi))
        length = float(rng.uniform(2.0, 10.0))
        kappa = KMAX if rng.random() < 0.7 else float(rng.uniform(0.0, KMAX))
        pts, _ = move_arrays(p, q, theta, np.arange(0.005, length, 0.005), kappa)
        dense.append(pts)
        p, q = move_arrays(p, q, theta, length, kappa)
    dense = np.vstack(dense)
    centres = rng.uniform(dense.min(axis=0) - 6.0, dense.max(axis=0) + 6.0, size=(n_obstacles, 3))
    from scipy.spatial import cKDTree

    gap, _ = cKDTree(dense).query(centres)
    radius = gap - NEED - 0.004
    spheres = tuple(Sphere(c, float(r)) for c, r in zip(centres, radius) if r >= 0.2)
    scene = dataclasses.replace(dbs_scene(), obstacles=spheres, target=dense[-1], target_region=None)
    return scene, Pose.looking_along([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]), dense[-1]


def test_following_the_funnel_never_cuts_a_free_path():
    """Obstacles hugging a free curvature-bounded path: nothing is proved (the lateral moves and
    the cells' rounding are over-approximated, not under: halving the lateral move and dropping
    the rounding gave false proofs on 14 of 20 such paths, dropping the rounding alone on 4)."""
    rng = np.random.default_rng(0)
    for k in range(6):
        scene, start, end = _hugged_path(rng)
        assert float(scene.clearance(end)) >= NEED - 0.01
        assert _funnel_flood(scene, _Trusted(scene), start.position, start.tangent, end, NEED, KMAX, 0.06) is None
        if k == 0:
            assert not prove_unreachable(scene, start, end, NEED, KMAX).proved


@pytest.mark.slow
def test_following_the_funnel_never_cuts_a_free_path_200():
    """200 hugged paths with NEEDLE_OPT_FULL_SWEEPS=1, the first 60 otherwise."""
    rng = np.random.default_rng(1000)
    for _ in range(200 if FULL_SWEEPS else 60):
        scene, start, end = _hugged_path(rng)
        assert _funnel_flood(scene, _Trusted(scene), start.position, start.tangent, end, NEED, KMAX, 0.06) is None


def test_following_the_funnel_proves_a_cluttered_heading():
    """A start aimed into clutter that no single cap of the funnel shows blocked (the planted
    field of the benchmark's centre starts, seed 8): following the funnel cap by cap proves it."""
    planted = crowded_scene(np.random.default_rng(8), 200)
    scene = planted.scene
    start = Pose.looking_along(scene.entry_center, scene.target - scene.entry_center)
    trusted = _Trusted(scene)
    assert _funnel_blocked(scene, trusted, start.position, start.tangent, scene.target, NEED, KMAX, 0.06) is None
    proof = prove_unreachable(scene, start, scene.target, NEED, KMAX)
    assert proof.proved and "steer around" in proof.reason
