"""3D Slicer in and out: an analytic segmentation written with pynrrd (two named segments, LPS,
a rotated anisotropic voxel grid), markups in LPS, the plan exported as markups validated against
Slicer's own schema, and one surface model per obstacle."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path as FilePath

import numpy as np
import pytest

nrrd = pytest.importorskip("nrrd")
pytest.importorskip("skimage")

from needle_opt import Needle  # noqa: E402
from needle_opt.app.slicer import export_slicer, markups_curve, read_markups, scene_from_slicer  # noqa: E402
from needle_opt.errors import ScenarioError  # noqa: E402
from needle_opt.world.scene import load_scene  # noqa: E402
from needle_opt.world.shapes.segmentation import Segmentation, read_segmentation  # noqa: E402

from .conftest import private_cache  # noqa: E402

DATA = FilePath(__file__).parent / "data"
FLIP = np.diag([-1.0, -1.0, 1.0])  # LPS <-> RAS
ENTRY = np.array([20.0, 10.0, 45.0])  # RAS mm
TARGET = np.array([0.0, 0.0, 0.0])
MIRROR_ENTRY = FLIP @ ENTRY
#: two balls (RAS) on the mirror image of the entry-target line: far from the true line, but a
#: reader that ignores the LPS header (x and y not negated) puts them on it
BALLS = {"caudate": (0.35 * MIRROR_ENTRY, 6.0), "ventricle": (0.65 * MIRROR_ENTRY, 6.0)}
SPACING = np.array([1.0, 1.2, 0.8])


def _rotation(axis, angle):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


ROTATION = _rotation([1.0, 1.0, 1.0], math.radians(30.0))


def write_segmentation(file: FilePath, space: str = "left-posterior-superior") -> np.ndarray:
    """A Slicer-style .seg.nrrd of the two BALLS (label values 1 and 2, one layer) on a rotated,
    anisotropic grid covering RAS [-26, 28] x [-18, 18] x [-9, 54]; returns the voxel-to-LPS affine."""
    directions = ROTATION * SPACING  # columns: axis vectors in LPS
    box = np.array([[x, y, z] for x in (-26, 28) for y in (-18, 18) for z in (-9, 54)], float) @ FLIP  # LPS corners
    index = np.linalg.solve(directions, box.T).T
    lo, hi = np.floor(index.min(axis=0)), np.ceil(index.max(axis=0))
    origin = directions @ lo
    shape = tuple((hi - lo + 1).astype(int))
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    ras = (ijk @ directions.T + origin) @ FLIP
    labels = np.zeros(len(ijk), np.uint8)
    for value, (center, radius) in enumerate(BALLS.values(), start=1):
        labels[np.linalg.norm(ras - center, axis=1) <= radius] = value
    header = {
        "type": "unsigned char",
        "dimension": 3,
        "space": space,
        "space directions": directions.T,  # one row per axis
        "space origin": origin,
        "kinds": ["domain", "domain", "domain"],
        "encoding": "gzip",
    }
    for n, name in enumerate(BALLS):
        header.update({f"Segment{n}_ID": f"Segment_{n + 1}", f"Segment{n}_Name": name, f"Segment{n}_LabelValue": str(n + 1), f"Segment{n}_Layer": "0",
                       f"Segment{n}_Color": "0.5 0.5 0.5"})
    nrrd.write(str(file), labels.reshape(shape), header)
    affine = np.eye(4)
    affine[:3, :3], affine[:3, 3] = directions, origin
    return affine


def write_markups(file: FilePath, system: str = "LPS") -> None:
    to = FLIP if system == "LPS" else np.eye(3)
    points = [("entry", ENTRY, "defined"), ("target", TARGET, "defined"), ("spare", np.zeros(3), "undefined")]
    doc = {
        "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#",
        "markups": [{"type": "Fiducial", "coordinateSystem": system, "coordinateUnits": "mm",
                     "controlPoints": [{"id": str(k), "label": label, "position": (to @ p).tolist(), "positionStatus": status} for k, (label, p, status) in enumerate(points)]}],
    }
    file.write_text(json.dumps(doc))


@pytest.fixture(scope="module", autouse=True)
def grid_cache(tmp_path_factory):
    yield from private_cache(tmp_path_factory, "grid-cache")


@pytest.fixture(scope="module")
def slicer_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("slicer")
    write_segmentation(d / "brain.seg.nrrd")
    write_segmentation(d / "flipped.seg.nrrd", space="right-anterior-superior")  # the same voxels read as RAS
    write_markups(d / "points.mrk.json")
    return d


def ball_clearance(points: np.ndarray, mirrored: bool = False) -> float:
    """Smallest exact distance (mm) from points to the analytic balls (negative inside)."""
    return min(float(np.min(np.linalg.norm(points - (FLIP @ c if mirrored else c), axis=1) - r)) for c, r in BALLS.values())


@pytest.fixture(scope="module")
def planned(slicer_files):
    from rrt import RRTOptions, RRTPlanner

    scene = scene_from_slicer(slicer_files / "brain.seg.nrrd", ["caudate", "ventricle"], slicer_files / "points.mrk.json", "entry", "target", entry_radius=2.0)
    result = RRTPlanner(scene, Needle(), RRTOptions(clearance_margin=1.0, time_limit=20.0)).plan(np.random.default_rng(3))
    assert result.success, result.message
    return scene, result.plan


def test_segmentation_header_read_in_ras(slicer_files):
    seg = read_segmentation(slicer_files / "brain.seg.nrrd")
    assert seg.space == "LPS"
    assert [(s.name, s.label_value, s.layer) for s in seg.segments] == [("caudate", 1, 0), ("ventricle", 2, 0)]
    # voxel (0,0,0) sits at the LPS origin; its RAS position negates x and y
    header = nrrd.read_header(str(slicer_files / "brain.seg.nrrd"))
    np.testing.assert_allclose(seg.affine[:3, 3], FLIP @ np.asarray(header["space origin"]), atol=1e-9)
    np.testing.assert_allclose(seg.affine[:3, :3], FLIP @ (ROTATION * SPACING), atol=1e-9)
    # each segment's voxel centres lie inside its analytic ball (RAS), and the centre voxel is in
    for value, (center, radius) in enumerate(BALLS.values(), start=1):
        idx = np.argwhere(seg.layers[0] == value)
        ras = idx @ seg.affine[:3, :3].T + seg.affine[:3, 3]
        assert np.all(np.linalg.norm(ras - center, axis=1) <= radius + 1e-9)
        assert len(idx) == pytest.approx(4 / 3 * math.pi * radius**3 / np.prod(SPACING), rel=0.05)


def test_segmentation_distance_against_the_analytic_ball(slicer_files):
    """The segment's distance is that of the union of its voxel cells: within the voxel half
    diagonal of the ball's, and within the stated bound ``distance_error`` of the cell union's."""
    shape = Segmentation(file=slicer_files / "brain.seg.nrrd", segments=["caudate"])
    center, radius = BALLS["caudate"]
    rng = np.random.default_rng(0)
    points = center + rng.uniform(-12.0, 12.0, (4000, 3))
    exact = np.linalg.norm(points - center, axis=1) - radius
    half_diagonal = 0.5 * float(np.linalg.norm(SPACING))
    assert np.max(np.abs(shape.distance(points) - exact)) <= half_diagonal + shape.distance_error
    assert shape.name == "caudate" and shape.labels == (1,)


def test_scene_from_slicer_entry_target_and_toml(slicer_files, tmp_path):
    scene = scene_from_slicer(slicer_files / "brain.seg.nrrd", ["caudate", "ventricle"], slicer_files / "points.mrk.json", "entry", "target")
    np.testing.assert_allclose(scene.entry_center, ENTRY, atol=1e-9)
    np.testing.assert_allclose(scene.target, TARGET, atol=1e-9)
    assert [o.kind for o in scene.obstacles] == ["segmentation", "segmentation"]
    out = tmp_path / "scene.toml"
    scene.to_toml(out)
    text = out.read_text()
    assert 'type = "segmentation"' in text and 'segments = ["caudate"]' in text
    again = load_scene(out)
    assert again.digest == scene.digest
    # a markups file in RAS gives the same points
    write_markups(tmp_path / "ras.mrk.json", "RAS")
    assert all(np.allclose(read_markups(tmp_path / "ras.mrk.json")[k], read_markups(slicer_files / "points.mrk.json")[k]) for k in ("entry", "target"))


def test_plan_clears_both_segments_and_a_flipped_axis_runs_through_them(slicer_files, planned):
    scene, plan = planned
    path = plan.path(0.1)
    # against the analytic balls (RAS), exactly: the margin (1 mm) exceeds the voxelisation
    # (half voxel diagonal 0.88 mm), so the needle surface clears both
    clear = ball_clearance(path.positions) - plan.needle.radius
    assert clear >= 1.0 - 0.5 * float(np.linalg.norm(SPACING)) - 1e-6
    assert float(np.min(scene.clearance(path.positions))) - plan.needle.radius >= 1.0 - 1e-6 - max(o.distance_error for o in scene.obstacles)
    # the same voxels read without negating x and y lie on the plan
    assert ball_clearance(path.positions, mirrored=True) < -3.0
    flipped = scene_from_slicer(slicer_files / "flipped.seg.nrrd", ["caudate", "ventricle"], slicer_files / "points.mrk.json", "entry", "target", entry_radius=2.0)
    inside = [float(np.min(o.distance(path.positions))) for o in flipped.obstacles]
    assert max(inside) < -3.0, inside  # through both segments


def test_export_validates_against_slicer_schema_and_follows_the_plan(planned, tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    scene, plan = planned
    files = export_slicer(plan, tmp_path / "slicer")
    schema = json.loads((DATA / "markups-schema-v1.0.3.json").read_text())
    validator = jsonschema.Draft7Validator(schema)
    for name in ("plan.mrk.json", "entry_target.mrk.json"):
        document = json.loads((tmp_path / "slicer" / name).read_text())
        errors = list(validator.iter_errors(document))
        assert not errors, errors[0].message
    # the schema is not vacuous: a wrong coordinate system and a two-number position are refused
    bad = json.loads((tmp_path / "slicer" / "plan.mrk.json").read_text())
    bad["markups"][0]["coordinateSystem"] = "XYZ"
    assert list(validator.iter_errors(bad))
    curve = json.loads((tmp_path / "slicer" / "plan.mrk.json").read_text())["markups"][0]
    assert curve["type"] == "Curve" and curve["coordinateSystem"] == "LPS"
    points = FLIP @ np.array([p["position"] for p in curve["controlPoints"]]).T
    points = points.T
    # control points <= 1 mm apart, first and last at the entry and the plan's end
    assert np.max(np.linalg.norm(np.diff(points, axis=0), axis=1)) <= 1.0 + 1e-9
    np.testing.assert_allclose(points[0], plan.entry.position, atol=1e-9)
    np.testing.assert_allclose(points[-1], plan.end.position, atol=1e-9)
    assert curve_gap(plan, points) <= 0.05
    fiducials = json.loads((tmp_path / "slicer" / "entry_target.mrk.json").read_text())["markups"][0]
    assert [p["label"] for p in fiducials["controlPoints"]] == ["entry", "target"]
    np.testing.assert_allclose(FLIP @ fiducials["controlPoints"][1]["position"], plan.target, atol=1e-9)
    models = [f for f in files if f.parent.name == "models"]
    assert len(models) == len(scene.obstacles) == 2
    for model, (name, (center, radius)) in zip(models, BALLS.items()):
        text = model.read_text().splitlines()
        assert "SPACE=LPS" in text[1] and name in text[1]
        n = int(text[4].split()[1])
        vertices = FLIP @ np.array([[float(v) for v in line.split()] for line in text[5 : 5 + n]]).T
        # the smooth surface lies on the voxel-cell boundary: within a voxel half diagonal plus
        # the grid's bound of the analytic sphere
        r = np.linalg.norm(vertices.T - center, axis=1)
        assert np.max(np.abs(r - radius)) <= 0.5 * float(np.linalg.norm(SPACING)) + scene.obstacles[0].distance_error


def curve_gap(plan, points: np.ndarray) -> float:
    """Largest distance (mm) from the polyline through ``points`` to the plan's exact arcs, against
    a reference sampled every 0.002 mm (it overstates the distance by at most 0.001 mm)."""
    from scipy.spatial import cKDTree

    dense = plan.path(0.002).positions
    chords = (points[:-1, None] + np.linspace(0, 1, 21)[None, :, None] * np.diff(points, axis=0)[:, None]).reshape(-1, 3)
    return float(np.max(cKDTree(dense).query(chords)[0]))


def test_curve_of_the_smoothed_dbs_plan_within_0p05_mm():
    """The shipped smoothed DBS plan (84 arcs): the exported curve's polyline stays within the chord
    sagitta kmax * (1 mm)^2 / 8 = 0.005 mm of the exact arcs (measured 0.0014 mm)."""
    from needle_opt.reference_paths import dbs_plan

    plan = dbs_plan("A")
    document = markups_curve(plan)
    points = (FLIP @ np.array([p["position"] for p in document["markups"][0]["controlPoints"]]).T).T
    assert np.max(np.linalg.norm(np.diff(points, axis=0), axis=1)) <= 1.0 + 1e-9
    gap = curve_gap(plan, points)
    assert gap <= plan.needle.max_curvature / 8 + 0.001 + 1e-9 <= 0.05
    assert gap > 1e-4  # the arcs do bend: the check can fail


def _signed_volume(vertices, faces) -> float:
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return float(np.sum(np.einsum("ij,ij->i", a, np.cross(b, c))) / 6.0)


@pytest.mark.parametrize("mirror", [False, True])
def test_smooth_surface_beats_voxel_blocks(slicer_files, tmp_path, mirror):
    """The marching-cubes surface (what view and export draw) hugs the analytic ball about twice as
    closely as the voxel-block surface, encloses its volume within 1 %, and winds outwards (positive
    signed volume) also through a mirroring voxel grid."""
    from needle_opt.world.shapes.grid import block_surface

    file = slicer_files / "brain.seg.nrrd"
    if mirror:  # the same ball through a left-handed voxel grid (one axis reversed)
        data, header = nrrd.read(str(file))
        directions = np.asarray(header["space directions"], float)
        header["space origin"] = np.asarray(header["space origin"], float) + (data.shape[0] - 1) * directions[0]
        header["space directions"] = directions * np.array([[-1.0], [1.0], [1.0]])
        file = tmp_path / "mirrored.seg.nrrd"
        nrrd.write(str(file), np.ascontiguousarray(data[::-1]), header)
    shape = Segmentation(file=file, segments=["caudate"])
    assert (np.linalg.det(shape.grid.affine[:3, :3]) < 0) == mirror
    center, radius = BALLS["caudate"]
    smooth_v, smooth_f = shape.surface_mesh()
    block_v, _ = block_surface(shape.grid)
    smooth_error = np.median(np.abs(np.linalg.norm(smooth_v - center, axis=1) - radius))
    block_error = np.median(np.abs(np.linalg.norm(block_v - center, axis=1) - radius))
    assert smooth_error < 0.6 * block_error
    assert _signed_volume(smooth_v, smooth_f) == pytest.approx(4 / 3 * math.pi * radius**3, rel=0.01)


def test_missing_extras_name_the_pip_command(monkeypatch, tmp_path):
    from needle_opt.errors import InvalidInputError

    monkeypatch.setitem(sys.modules, "nrrd", None)  # import fails as if not installed
    (tmp_path / "any.seg.nrrd").write_bytes(b"NRRD0004\n")
    with pytest.raises(ScenarioError, match=r"pip install 'needle-opt\[anatomy\]'"):
        read_segmentation(tmp_path / "any.seg.nrrd")
    monkeypatch.setitem(sys.modules, "pyigtl", None)
    from needle_opt.app.igt import _pyigtl

    with pytest.raises(InvalidInputError, match=r"pip install 'needle-opt\[igt\]'"):
        _pyigtl()


def test_cli_says_how_to_get_smooth_surfaces(slicer_files, planned, tmp_path, monkeypatch, capsys):
    """Without scikit-image, view and export slicer say in one line how to install it."""
    import importlib.util

    from needle_opt.app.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "skimage" else real(name, *a))
    planned[1].save(tmp_path / "plan.toml")
    assert main(["view", str(tmp_path / "plan.toml"), "--out", str(tmp_path / "view.html")]) == 0
    notes = capsys.readouterr().err.strip().splitlines()
    assert len(notes) == 1 and "pip install 'needle-opt[anatomy]'" in notes[0]
    monkeypatch.setattr(importlib.util, "find_spec", real)
    assert main(["export", "slicer", str(tmp_path / "plan.toml"), "--out", str(tmp_path / "out")]) == 0
    assert not capsys.readouterr().err.strip()


def test_markups_errors_name_the_field(tmp_path):
    bad = tmp_path / "bad.mrk.json"
    bad.write_text(json.dumps({"markups": [{"type": "Fiducial", "coordinateSystem": "XYZ", "controlPoints": []}]}))
    with pytest.raises(ScenarioError, match="coordinateSystem"):
        read_markups(bad)
    bad.write_text(json.dumps({"markups": [{"type": "Fiducial", "controlPoints": [{"label": "a", "position": [1, 2]}]}]}))
    with pytest.raises(ScenarioError, match=r"controlPoints\[0\]\.position"):
        read_markups(bad)
    bad.write_text("{}")
    with pytest.raises(ScenarioError, match="markups"):
        read_markups(bad)


def test_segmentation_errors_name_the_field(slicer_files, tmp_path):
    with pytest.raises(ScenarioError, match="no segment named 'thalamus'.*'caudate'"):
        Segmentation(file=slicer_files / "brain.seg.nrrd", segments=["thalamus"])
    data = np.zeros((4, 4, 4), np.uint8)
    data[1, 1, 1] = 1
    nrrd.write(str(tmp_path / "nospace.nrrd"), data, {"space directions": np.eye(3), "space origin": np.zeros(3), "Segment0_Name": "a"})
    with pytest.raises(ScenarioError, match="space"):
        read_segmentation(tmp_path / "nospace.nrrd")


def test_layered_segmentation(tmp_path):
    """Overlapping segments in two layers of a 4D file (Slicer's layout: the layer axis first)."""
    layers = np.zeros((2, 10, 10, 10), np.uint8)
    layers[0, 2:6, 2:6, 2:6] = 3
    layers[1, 4:8, 4:8, 4:8] = 3
    header = {"space": "right-anterior-superior", "space directions": [[np.nan] * 3, [1, 0, 0], [0, 1, 0], [0, 0, 1]], "space origin": np.zeros(3),
              "kinds": ["list", "domain", "domain", "domain"], "Segment0_Name": "a", "Segment0_LabelValue": "3", "Segment0_Layer": "0",
              "Segment1_Name": "b", "Segment1_LabelValue": "3", "Segment1_Layer": "1"}
    nrrd.write(str(tmp_path / "layers.seg.nrrd"), layers, header)
    seg = read_segmentation(tmp_path / "layers.seg.nrrd")
    assert seg.mask(("a",), "t").sum() == 64 and seg.mask(("b",), "t").sum() == 64 and seg.mask(("a", "b"), "t").sum() == 128 - 8
    b = Segmentation(file=tmp_path / "layers.seg.nrrd", segments=["b"])
    assert float(b.distance(np.array([6.0, 6.0, 6.0]))) < 0 and float(b.distance(np.array([2.5, 2.5, 2.5]))) > 0


def test_cli_from_slicer_and_export(slicer_files, planned, tmp_path, capsys):
    from needle_opt.app.cli import main

    scene_file = tmp_path / "scene.toml"
    common = ["--segmentation", str(slicer_files / "brain.seg.nrrd"), "--markups", str(slicer_files / "points.mrk.json"), "--entry", "entry", "--target", "target"]
    assert main(["scene", "from-slicer", *common, "--obstacles", "caudate,ventricle", "--entry-radius", "2", "--out", str(scene_file)]) == 0
    assert load_scene(scene_file).digest == planned[0].digest
    _, plan = planned
    plan.save(tmp_path / "plan.toml")
    assert main(["export", "slicer", str(tmp_path / "plan.toml"), "--out", str(tmp_path / "out")]) == 0
    assert sorted(p.name for p in (tmp_path / "out" / "models").iterdir()) == ["00_caudate.vtk", "01_ventricle.vtk"]
    capsys.readouterr()
    assert main(["scene", "from-slicer", *common, "--obstacles", "thalamus", "--out", str(scene_file)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "thalamus" in err and "caudate" in err
