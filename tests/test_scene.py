"""Scenes: exact signed distances against brute-force surface sampling, validation, TOML, DBS scene."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial import ConvexHull, cKDTree

from needle_opt import Box, Cylinder, ScenarioError, Scene, Sphere, TruncatedCone, dbs_scene, load_scene
from needle_opt.world.scene import scene_from_dict


def _frame(axis):
    z = axis / np.linalg.norm(axis)
    x = np.cross([0.3, 0.5, 0.7], z)
    x /= np.linalg.norm(x)
    return x, np.cross(z, x), z


def _surface_samples(shape, h=0.05):
    """Dense points on the surface of a primitive, independent of its distance code."""
    if isinstance(shape, Sphere):
        n = int(4 * math.pi * shape.radius**2 / h**2)
        i = np.arange(n) + 0.5
        phi = np.arccos(1 - 2 * i / n)
        golden = math.pi * (1 + 5**0.5) * i
        unit = np.column_stack([np.cos(golden) * np.sin(phi), np.sin(golden) * np.sin(phi), np.cos(phi)])
        return shape.center + shape.radius * unit
    if isinstance(shape, Box):
        pts = []
        for axis in range(3):
            others = [a for a in range(3) if a != axis]
            u = np.arange(shape.lower[others[0]], shape.upper[others[0]] + h, h)
            v = np.arange(shape.lower[others[1]], shape.upper[others[1]] + h, h)
            uu, vv = np.meshgrid(np.clip(u, None, shape.upper[others[0]]), np.clip(v, None, shape.upper[others[1]]))
            for value in (shape.lower[axis], shape.upper[axis]):
                face = np.zeros((uu.size, 3))
                face[:, others[0]], face[:, others[1]], face[:, axis] = uu.ravel(), vv.ravel(), value
                pts.append(face)
        return np.vstack(pts)
    # cylinder / truncated cone: lateral surface + two discs
    start, end = shape.start, shape.end
    x, y, _ = _frame(end - start)
    r0, r1 = shape.start_radius, shape.end_radius
    height = np.linalg.norm(end - start)
    pts = []
    n_t = int(np.hypot(height, abs(r1 - r0)) / h) + 2
    for t in np.linspace(0, 1, n_t):
        r = r0 + (r1 - r0) * t
        n_a = max(8, int(2 * math.pi * r / h))
        a = np.linspace(0, 2 * math.pi, n_a, endpoint=False)
        pts.append(start + t * (end - start) + r * (np.outer(np.cos(a), x) + np.outer(np.sin(a), y)))
    for center, r in ((start, r0), (end, r1)):
        for rr in np.arange(0, r, h):
            n_a = max(1, int(2 * math.pi * rr / h))
            a = np.linspace(0, 2 * math.pi, n_a, endpoint=False)
            pts.append(center + rr * (np.outer(np.cos(a), x) + np.outer(np.sin(a), y)))
    return np.vstack(pts)


PRIMITIVES = [
    Sphere([1.0, -2.0, 3.0], 4.0),
    Box([-3.0, -1.0, 0.0], [2.0, 4.0, 3.0]),
    Cylinder([0.0, 0.0, 0.0], [6.0, 2.0, -3.0], 2.5),
    TruncatedCone([1.0, 1.0, 1.0], [-4.0, 3.0, 6.0], 3.5, 1.2),
    TruncatedCone([0.0, 0.0, 0.0], [0.0, 0.0, 5.0], 1.0, 4.0),
]


@pytest.mark.parametrize("shape", PRIMITIVES, ids=lambda s: s.kind)
@pytest.mark.slow
def test_distance_matches_brute_force(shape):
    rng = np.random.default_rng(0)
    surface = _surface_samples(shape)
    tree = cKDTree(surface)
    lo, hi = shape.bounds()
    points = rng.uniform(lo - 2, hi + 2, size=(3000, 3))
    d = shape.distance(points)
    brute, _ = tree.query(points)
    # sampling at 0.05 mm: the sampled surface is at most ~0.04 mm farther than the true one
    assert np.all(np.abs(d) <= brute + 1e-9)
    assert np.all(brute - np.abs(d) < 0.05)
    # the sign against an independent containment test: the convex hull of coarser surface samples
    hull = ConvexHull(_surface_samples(shape, h=0.2))
    inside = np.all(points @ hull.equations[:, :3].T + hull.equations[:, 3] <= 0, axis=1)
    clear = np.abs(d) > 0.05
    assert np.array_equal(d[clear] < 0, inside[clear])
    assert inside.sum() > 50 and (~inside).sum() > 100


def test_bounds_contain_surface():
    for shape in PRIMITIVES:
        lo, hi = shape.bounds()
        pts = _surface_samples(shape, h=0.2)
        assert np.all(pts >= lo - 1e-9) and np.all(pts <= hi + 1e-9)
        assert np.all(np.abs(pts.min(axis=0) - lo) < 0.2) and np.all(np.abs(pts.max(axis=0) - hi) < 0.2)


def test_cylinder_closed_form():
    cyl = Cylinder([0, 0, 0], [10, 0, 0], 2.0)
    np.testing.assert_allclose(cyl.distance([[5, 5, 0], [5, 0, 0], [13, 0, 0], [13, 6, 0], [9.5, 0, 0]]), [3, -2, 3, 5, -0.5])


def _scene(**overrides):
    data = dict(
        workspace=Box([-10, -20, -20], [60, 20, 20]),
        obstacles=(Sphere([25, 0, 0], 5.0, name="ball"),),
        entry_zone=Sphere([0, 0, 0], 3.0),
        target=[50, 0, 0],
    )
    data.update(overrides)
    return Scene(**data)


def test_scene_toml_with_a_needle_radius_is_refused_with_the_new_home():
    data = dbs_scene().to_dict()
    data["needle_radius"] = 0.5
    with pytest.raises(ScenarioError, match="no longer part of a scene.*Needle"):
        scene_from_dict(data)


def test_scene_clearance_is_min_over_obstacles():
    scene = _scene(obstacles=(Sphere([25, 0, 0], 5.0), Cylinder([25, 10, -5], [25, 10, 5], 1.0)))
    pts = np.array([[25, 0, 0], [25, 7, 0], [0, 0, 0]])
    np.testing.assert_allclose(scene.clearance(pts), [-5.0, 2.0, 20.0])
    assert scene.obstacle_distances(pts).shape == (3, 2)
    assert np.isinf(_scene(obstacles=()).clearance([[0, 0, 0]]))[0]


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(target=[25, 0, 0]), "inside obstacle 'ball'"),
        (dict(target=[70, 0, 0]), "outside the workspace"),
        (dict(target=[50, np.nan, 0]), "target must be finite"),
        (dict(entry_zone=Sphere([-9, 0, 0], 3.0)), "entry_zone must lie inside"),
        (dict(workspace=Sphere([0, 0, 0], 100)), "workspace must be a Box"),
        (dict(obstacles=("ball",)), r"obstacles\[0\]"),
        (dict(target_region=Box([50, -5, -5], [80, 5, 5])), "target_region must lie inside"),
    ],
)
def test_scene_validation(overrides, match):
    with pytest.raises(ScenarioError, match=match):
        _scene(**overrides)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: Sphere([0, 0, 0], 0.0), "radius must be > 0"),
        (lambda: Sphere([0, 0, 0], -2), "radius"),
        (lambda: Sphere([0, 0], 1.0), "center must have shape"),
        (lambda: Sphere([0, 0, np.inf], 1.0), "finite"),
        (lambda: Cylinder([1, 1, 1], [1, 1, 1], 1.0), "zero-length"),
        (lambda: Cylinder([0, 0, 0], [1, 0, 0], 0.0), "radius"),
        (lambda: TruncatedCone([0, 0, 0], [1, 0, 0], 1.0, 0.0), "end_radius"),
        (lambda: TruncatedCone([0, 0, 0], [0, 0, 0], 1.0, 1.0), "zero-length"),
        (lambda: Box([0, 0, 0], [1, 0, 1]), "lower must be < upper"),
        (lambda: Box([0, 0, 0], [1, 1, "a"]), "numeric"),
    ],
)
def test_primitive_validation(make, match):
    with pytest.raises(ScenarioError, match=match):
        make()


def test_toml_round_trip(tmp_path):
    scene = dbs_scene()
    text = scene.to_toml(tmp_path / "s.toml")
    back = load_scene(tmp_path / "s.toml")
    assert back.to_toml() == text
    pts = np.random.default_rng(1).uniform(scene.workspace.lower, scene.workspace.upper, size=(500, 3))
    np.testing.assert_array_equal(back.clearance(pts), scene.clearance(pts))


def test_axis_names_round_trip_and_stay_out_of_the_digest(tmp_path):
    scene = dbs_scene()
    assert scene.axes == ("x: depth", "y: lateral", "z")  # from dbs.toml
    back = load_scene(_write(tmp_path, scene.to_toml()))
    assert back.axes == scene.axes
    plain = dataclasses.replace(scene, axes=("x", "y", "z"))
    assert "axes" not in plain.to_toml() and load_scene(_write(tmp_path, plain.to_toml())).axes == ("x", "y", "z")
    assert plain.digest == scene.digest and plain.anatomy_digest == scene.anatomy_digest
    ras = dataclasses.replace(scene, axes=["x: left → right", "y: posterior → anterior", "z: inferior → superior"])
    assert ras.axes == ("x: left → right", "y: posterior → anterior", "z: inferior → superior")  # a tuple
    assert load_scene(_write(tmp_path, ras.to_toml())).axes == ras.axes


def _write(folder, text):
    file = folder / "axes.toml"
    file.write_text(text, encoding="utf-8")
    return file


@pytest.mark.parametrize(
    "text, match",
    [
        ("name = 'x'\n[workspace\n", "malformed TOML"),
        ("bogus = 1\n", "unknown key 'bogus'"),
        ("target=[1,1,1]\n[workspace]\nlower=[0,0,0]\nupper=[5,5,5]\n", "missing key 'entry_zone'"),
        (
            "target=[4,4,4]\n[workspace]\nlower=[0,0,0]\nupper=[5,5,5]\n[entry_zone]\ntype='sphere'\ncenter=[1,1,1]\nradius=0.5\ncolour='red'\n",
            "unknown key 'colour' in entry_zone",
        ),
        (
            "target=[4,4,4]\n[workspace]\nlower=[0,0,0]\nupper=[5,5,5]\n[entry_zone]\ntype='cylinder'\nstart=[1,1,1]\nend=[1,1,2]\nradius=0.5\n",
            "entry_zone type must be one of sphere, box",
        ),
        (
            "target=[4,4,4]\n[workspace]\nlower=[0,0,0]\nupper=[5,5,5]\n[entry_zone]\ntype='sphere'\ncenter=[1,1,1]\nradius=0.5\n[[obstacles]]\ntype='sphere'\ncenter=[3,3,3]\n",
            r"missing key 'radius' in obstacles\[0\]",
        ),
        (
            "target=[4,4,4]\n[workspace]\nlower=[0,0,0]\nupper=[5,5,5]\n[entry_zone]\ntype='sphere'\ncenter=[1,1,1]\nradius=0.5\n[[obstacles]]\ntype='torus'\n",
            "type must be one of",
        ),
    ],
)
def test_toml_errors_name_the_key(tmp_path, text, match):
    file = tmp_path / "bad.toml"
    file.write_text(text)
    with pytest.raises(ScenarioError, match=match):
        load_scene(file)


def test_dbs_scene_matches_the_paper_setup():
    scene = dbs_scene()
    assert scene.name == "dbs"
    assert len(scene.obstacles) >= 8
    assert {o.kind for o in scene.obstacles} >= {"sphere", "cylinder", "truncated_cone"}
    names = " ".join(o.name for o in scene.obstacles)
    for structure in ("caudate", "putamen", "pallidus", "thalamus", "corticospinal", "ventricle"):
        assert structure in names
    assert isinstance(scene.entry_zone, Sphere) and scene.entry_zone.radius == pytest.approx(5.0)
    np.testing.assert_allclose(scene.entry_center, [0, 0, 0])
    np.testing.assert_allclose(scene.target, [72.76, 2.97, -5.22])
    depth = np.linalg.norm(scene.target - scene.entry_center)
    assert 70 <= depth <= 80
    # the straight line from the entry-zone centre to the target collides
    line = np.linspace(scene.entry_center, scene.target, 3000)
    assert scene.clearance(line).min() < 0.5
    # but the entry zone itself is clear, and the target region has room for random targets
    assert scene.clearance(scene.entry_zone.sample(np.random.default_rng(0), 5000)).min() > 5.0
    rng = np.random.default_rng(1)
    targets = np.array([scene.sample_target(rng) for _ in range(50)])
    assert np.all(scene.target_region.contains(targets))
    assert np.all(scene.clearance(targets) >= 0.5 + 1.0)


def test_summary_and_with_target():
    scene = dbs_scene()
    s = scene.summary()
    assert s["straight_line_clearance_mm"] < 0 and s["straight_line_blocked_by"] == "caudate head"
    moved = scene.with_target([70.0, 3.0, -4.0])
    np.testing.assert_allclose(moved.target, [70, 3, -4])
    with pytest.raises(ScenarioError, match="inside obstacle"):
        scene.with_target([62.0, -9.0, -13.0])


def test_scene_from_dict_rejects_non_table():
    with pytest.raises(ScenarioError, match="scene must be a table"):
        scene_from_dict([1, 2, 3])
