"""The MPC's linearised clearance model (``clearance_model="linearized"``, the default on label-map
and mesh scenes): distances and gradients against the closed-form sphere distance, and the margin
kept in the closed loop as the simulator's judge measures it."""

from __future__ import annotations

import numpy as np
import pytest

from mpc import RecedingHorizonController
from needle_opt import OptionsError, Pose, dbs_scene
from needle_opt.loop.simulate import simulate

from .test_mpc import DISTURBED, _bend_scene


def test_auto_is_exact_on_primitive_scenes_and_linearized_on_grid_scenes(tmp_path):
    pytest.importorskip("nibabel")
    pytest.importorskip("trimesh")
    from .test_anatomy import anatomy_scene

    assert RecedingHorizonController(scene=dbs_scene()).clearance_model == "exact"  # the DBS controller is today's
    assert RecedingHorizonController().clearance_model == "exact"
    assert RecedingHorizonController(scene=anatomy_scene(tmp_path)).clearance_model == "linearized"
    assert RecedingHorizonController(scene=anatomy_scene(tmp_path), clearance_model="exact").clearance_model == "exact"
    assert RecedingHorizonController(scene=dbs_scene(), clearance_model="linearized").clearance_model == "linearized"
    with pytest.raises(OptionsError, match="clearance_model"):
        RecedingHorizonController(clearance_model="linear")


def test_linearization_is_the_sphere_distance_and_its_gradient():
    scene, path = _bend_scene(path_clearance=0.8)
    sphere = scene.obstacles[0]
    mpc = RecedingHorizonController(scene=scene, clearance_model="linearized")
    mpc.reset(path)
    n = mpc.horizon
    start = path.point_at(30.0)
    refs = mpc._reference(start.position)[0]
    values = mpc._linearization(np.zeros(mpc._n_x), refs, start.position, np.eye(3))  # cold: anchored at the path
    d, grad, anchors = values[:n], values[n : 4 * n].reshape(n, 3), values[4 * n :].reshape(n, 3)
    np.testing.assert_allclose(anchors, refs, atol=0)
    offset = anchors - sphere.center
    np.testing.assert_allclose(d, np.linalg.norm(offset, axis=1) - sphere.radius, atol=1e-12)
    # central differences of |p - c| - R with a 0.5 mm step: error ~ h^2 / (6 |p - c|) < 5e-3
    np.testing.assert_allclose(grad, offset / np.linalg.norm(offset, axis=1)[:, None], atol=5e-3)
    # warm: anchored at the tips the warm start predicts (a straight insertion from the pose)
    mpc._warm = True
    values = mpc._linearization(np.zeros(mpc._n_x), refs, start.position, np.eye(3))
    straight = start.position + mpc.step_length * np.arange(1, n + 1)[:, None] * np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(values[4 * n :].reshape(n, 3), straight, atol=1e-9)


@pytest.mark.parametrize("path_clearance, margin", [(0.8, 0.5), (0.3, 0.6)])
def test_linearized_mpc_keeps_its_margin_in_the_closed_loop(path_clearance, margin):
    """The bend around a sphere of ``tests/test_mpc.py`` (0.3 mm: the plan itself is too close), with
    the judge's exact clearance as the authority, as for the exact model."""
    scene, path = _bend_scene(path_clearance=path_clearance)
    runs = {}
    for model in ("exact", "linearized"):
        mpc = RecedingHorizonController(scene=scene, clearance_margin=margin, clearance_model=model)
        runs[model] = simulate(scene, path, mpc, DISTURBED, rng=np.random.default_rng(0)).metrics
    linear = runs["linearized"]
    assert not linear.collided and linear.reached and linear.fallbacks == 0
    assert linear.min_clearance >= margin - 0.03
    assert abs(linear.mean_error - runs["exact"].mean_error) < 0.1  # same controller, other distances
    assert linear.final_error < 1.0


def test_linearized_mpc_steers_a_bare_pose_estimate():
    # no covariance: no uncertainty widening of the margin, the linearised rows still apply
    scene, path = _bend_scene(path_clearance=0.8)
    mpc = RecedingHorizonController(scene=scene, clearance_model="linearized")
    mpc.reset(path)
    command = mpc.step(Pose(path.point_at(0.0).position, path.point_at(0.0).quaternion), 0.0)
    assert command.status == "ok" and command.length == mpc.step_length
