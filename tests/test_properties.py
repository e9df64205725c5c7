"""Property-based checks (hypothesis): analytic distances against python-fcl, and plan verification
that never accepts a colliding path. (Kinematics round trips, slerp and Path.interpolate have their
properties in test_kinematics.py and test_path.py.)"""

import math

import fcl
import numpy as np

from needle_opt.needle import Needle
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from needle_opt import Box, Cylinder, Path, Pose, ScenarioError, Sphere, TruncatedCone, dbs_scene

from needle_opt.world.verify import verify_plan

coord = st.floats(-20.0, 20.0, allow_nan=False)
point = st.tuples(coord, coord, coord)
radius = st.floats(0.5, 8.0)


@st.composite
def primitives(draw):
    kind = draw(st.sampled_from(["sphere", "box", "cylinder", "truncated_cone"]))
    a = np.array(draw(point))
    if kind == "sphere":
        return Sphere(a, draw(radius))
    if kind == "box":
        size = np.array(draw(st.tuples(radius, radius, radius)))
        return Box(a - size, a + size)
    direction = np.array(draw(st.tuples(coord, coord, coord)))
    assume(np.linalg.norm(direction) > 1.0)
    b = a + direction
    if kind == "cylinder":
        return Cylinder(a, b, draw(radius))
    return TruncatedCone(a, b, draw(radius), draw(radius))


def _fcl_distance(obstacle, p: np.ndarray) -> float:
    probe = fcl.CollisionObject(fcl.Sphere(1e-9), fcl.Transform(p))
    return float(fcl.distance(obstacle.fcl_object(), probe, fcl.DistanceRequest(), fcl.DistanceResult()))


def _fcl_collides(obstacle, p: np.ndarray, radius: float) -> bool:
    probe = fcl.CollisionObject(fcl.Sphere(radius), fcl.Transform(p))
    result = fcl.CollisionResult()
    fcl.collide(obstacle.fcl_object(), probe, fcl.CollisionRequest(), result)
    return bool(result.is_collision)


@settings(max_examples=300, deadline=None)
@given(obstacle=primitives(), p=point)
def test_analytic_distance_brackets_fcl_collision_for_every_primitive(obstacle, p):
    # the contract the collision checker relies on: a ball of the exact distance (less a hair)
    # around the point misses the fcl shape, a slightly larger one hits it
    p = np.array(p)
    exact = float(obstacle.distance(p[None])[0])
    assume(exact > 0.05)
    hair = 1e-3 * max(1.0, exact)
    slack = 0.005 * max(obstacle.start_radius, obstacle.end_radius) if obstacle.kind == "truncated_cone" else 0.0
    assert not _fcl_collides(obstacle, p, exact - slack - hair)  # cones: a circumscribed 32-sided prism
    assert _fcl_collides(obstacle, p, exact + hair)


@settings(max_examples=300, deadline=None)
@given(obstacle=primitives().filter(lambda o: o.kind != "truncated_cone"), p=point)
def test_analytic_distance_equals_fcl_distance_for_fcl_primitives(obstacle, p):
    # (fcl's distance query on Convex meshes is not exact, e.g. 1.418 instead of 1.0 mm in front of
    # a cone's cap, so cones are checked through collision queries above, which is what we use)
    p = np.array(p)
    exact = float(obstacle.distance(p[None])[0])
    assume(exact > 0.05)
    assert _fcl_distance(obstacle, p) == pytest.approx(exact, abs=2e-4 * max(1.0, exact))


@settings(max_examples=200, deadline=None)
@given(obstacle=primitives(), p=point)
def test_signed_distance_sign_is_containment(obstacle, p):
    # contains() works from coordinates (box bounds, axial/radial position), not from the distance
    p = np.array(p)
    d = float(obstacle.distance(p[None])[0])
    assume(abs(d) > 1e-9)
    assert bool(obstacle.contains(p[None])[0]) == (d < 0.0)


SCENE = dbs_scene()
ENTRY = Pose.looking_along(SCENE.entry_center, SCENE.target - SCENE.entry_center)


def _true_min_clearance(path: Path) -> float:
    dense = path.interpolate(0.01)
    return float(np.min(SCENE.clearance(dense.positions))) - 0.5


@settings(max_examples=120, deadline=None)
@given(
    controls=st.lists(
        st.tuples(st.floats(-math.pi, math.pi), st.floats(5.0, 30.0), st.floats(0.0, 1 / 25)), min_size=1, max_size=4
    ),
    margin=st.floats(0.0, 2.0),
)
@pytest.mark.slow
def test_verification_never_accepts_a_colliding_path(controls, margin):
    path = Path.from_triplets(ENTRY, controls)
    try:
        scene = SCENE.with_target(path.end.position)
    except ScenarioError:
        assume(False)  # the end lies outside the workspace or inside a structure: no such plan
    check = verify_plan(scene, ENTRY, path.triplets(), needle=Needle(), margin=margin)
    clearance = _true_min_clearance(path)
    inside = bool(np.all(scene.in_workspace(path.interpolate(0.1).positions)))
    if check.ok:
        # verified => really free: the exact margin up to the 0.1 mm slack of the swept fcl check
        assert clearance >= margin - 0.1
        assert clearance > 0.0 and inside
    if clearance < 0.0 or not inside:
        assert not check.ok
