"""The MNI-template DBS scene (issue 15): segmentation, scene file, CLI, and one verified plan.

Building the segmentation takes ~25 s on a fresh cache, so these are marked slow."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("nibabel")
pytest.importorskip("nilearn")

from needle_opt import Needle  # noqa: E402
from needle_opt.world.scene import load_scene  # noqa: E402

from .conftest import private_cache  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    yield from private_cache(tmp_path_factory, "mni-cache")


@pytest.fixture(scope="module")
def scene(cache):
    from needle_opt.world.scenes import mni_dbs_scene

    return mni_dbs_scene("left")


def test_segmentation_volumes_and_scene_facts(scene):
    from needle_opt.world.scenes import mni_segmentation

    volumes = mni_segmentation().volumes_ml
    # healthy adults: lateral ventricles ~15-30 ml in total, third ventricle ~1-3 ml
    assert 12.0 < volumes["lateral ventricles"] < 35.0
    assert 0.5 < volumes["third ventricle"] < 5.0
    assert [o.name for o in scene.obstacles] == ["lateral ventricles", "third ventricle", "extra-ventricular CSF (sulci, cisterns)", "outside brain"]
    assert np.allclose(scene.target, [-12.0, -13.0, -5.0])
    assert all(o.distance_error < 0.6 for o in scene.obstacles)
    # the entry zone lies inside the brain and clear of CSF; the target is clear of every structure
    zone = scene.entry_zone
    assert float(scene.clearance(zone.center[None])[0]) > zone.radius
    assert float(scene.clearance(scene.target[None])[0]) > 3.0
    # the straight line from the entry-zone centre to the target grazes the lateral ventricle
    assert scene.summary()["straight_line_blocked_by"] == "lateral ventricles"


def test_right_side_mirrors_left(cache, scene):
    from needle_opt.world.scenes import mni_dbs_scene

    right = mni_dbs_scene("right")
    assert np.allclose(right.target, [12.0, -13.0, -5.0])
    assert right.entry_zone.center[0] > 0 > scene.entry_zone.center[0]


def test_cli_scene_build_writes_a_loadable_scene(cache, tmp_path, capsys):
    from needle_opt.app.cli import main

    assert main(["scene", "build", "mni", "--out", str(tmp_path / "mni")]) == 0
    out = capsys.readouterr().out
    assert "mni_dbs_left.toml" in out and "labelmap" in out
    files = sorted(p.name for p in (tmp_path / "mni").iterdir())
    assert files == ["ICBM152_2009_LICENSE.txt", "mni_dbs_left.toml", "mni_dbs_left_labels.nii.gz"]
    loaded = load_scene(tmp_path / "mni" / "mni_dbs_left.toml")
    assert "Louis Collins" in (tmp_path / "mni" / "ICBM152_2009_LICENSE.txt").read_text()
    p = np.random.default_rng(0).uniform(*loaded.workspace.bounds(), size=(100, 3))
    from needle_opt.world.scenes import mni_dbs_scene

    np.testing.assert_allclose(loaded.clearance(p), mni_dbs_scene("left").clearance(p), atol=1e-6)


def test_rrt_plan_is_verified_against_the_voxel_distance(scene):
    from needle_opt.world.verify import verify
    from rrt import RRTOptions, RRTPlanner

    result = RRTPlanner(scene, Needle(), RRTOptions(time_limit=60.0)).plan(np.random.default_rng(3))
    assert result.success, result.message
    check = verify(result.plan, margin=1.0)
    assert check.ok, check.reasons
    # independent of the verifier: the voxel distance minus its bound along the dense path
    dense = result.plan.path(0.05).positions
    assert float(np.min(scene.clearance(dense))) - scene.distance_error >= Needle().radius + 1.0 - 1e-6
