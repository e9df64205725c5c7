"""The interactive 3D viewer: the figure's content, the self-contained file, and a real browser."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from dataclasses import dataclass

import numpy as np
import pytest

from needle_opt.app.colors import ROLE
from needle_opt.app.view import TUBE_SIDES, TrialTrack, load_trials, view, view_figure
from needle_opt.errors import InvalidInputError
from needle_opt.needle import Needle
from needle_opt.plan import Plan
from needle_opt.reference_paths import dbs_path
from needle_opt.world.scene import Scene, Sphere, dbs_scene
from needle_opt.world.shapes.primitives import SHAPES


@pytest.fixture(scope="module")
def scene() -> Scene:
    return dbs_scene()


@pytest.fixture(scope="module")
def plan(scene) -> Plan:
    return Plan.from_path(dbs_path("A"), Needle(), scene)


@dataclass
class FakeTrial:
    """Duck-typed closed-loop trial: what the viewer reads of a needle_opt.loop.simulate.Trial."""

    true_poses: np.ndarray
    estimated_poses: np.ndarray
    trace: np.ndarray
    controller: str = "fake"


def fake_trials(plan: Plan, n: int, rng: np.random.Generator) -> list[FakeTrial]:
    path = plan.path(1.0)
    out = []
    for _ in range(n):
        true = path.positions + rng.normal(scale=0.3, size=path.positions.shape).cumsum(axis=0) * 0.3
        est = true + rng.normal(scale=0.2, size=true.shape)
        q = np.tile([0.0, 0.0, 0.0, 1.0], (len(true), 1))
        out.append(FakeTrial(np.hstack([true, q]), np.hstack([est, q]), true))
    return out


def expected_traces(scene: Scene, n_trials: int, seed: bool = True, plan: bool = True) -> int:
    scene_items = len(scene.obstacles) + 1 + (scene.target_region is not None) + 1  # + entry zone, region, target
    return scene_items + int(seed) + int(plan) + 2 * n_trials


def test_every_obstacle_is_its_surface_mesh_named_by_label(scene, plan):
    fig = view_figure(plan)
    meshes = {t.name: t for t in fig.data if t.type == "mesh3d"}
    for shape in scene.obstacles:
        v, f = shape.surface_mesh()
        trace = meshes[shape.label]
        np.testing.assert_array_equal(np.column_stack([trace.x, trace.y, trace.z]), v)
        np.testing.assert_array_equal(np.column_stack([trace.i, trace.j, trace.k]), f)
        assert shape.label in trace.hovertemplate and shape.kind in trace.hovertemplate


def test_obstacle_hover_reports_the_plans_clearance(scene, plan):
    fig = view_figure(plan)
    points = plan.path(0.5).positions
    shape = scene.obstacles[0]
    expected = float(np.min(shape.distance(points))) - plan.needle.radius
    hover = next(t.hovertemplate for t in fig.data if t.name == shape.label)
    assert f"plan clearance {expected:.2f} mm" in hover


def test_a_new_obstacle_kind_is_drawn_without_the_viewer_knowing_it(plan):
    # A kind the viewer has never heard of: an octahedral display mesh around a ball.
    @dataclass(frozen=True, eq=False)
    class Ball(Sphere):
        kind = "view_test_ball"

        def surface_mesh(self):
            c, r = self.center, self.radius
            v = c + r * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
            f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
            return v, f

    try:
        ball = Ball([40.0, 20.0, 20.0], 3.0, name="odd one")
        scene = Scene(plan.scene.workspace, plan.scene.obstacles + (ball,), plan.scene.entry_zone, plan.scene.target, name="odd")
        trace = next(t for t in view_figure(scene).data if t.name == "odd one")
        assert len(trace.x) == 6 and len(trace.i) == 8 and "view_test_ball" in trace.hovertemplate
    finally:
        SHAPES.pop("view_test_ball", None)


def test_plan_tube_has_the_needle_radius_around_the_exact_path(plan):
    fig = view_figure(plan)
    tube = next(t for t in fig.data if t.name.startswith("plan ("))
    vertices = np.column_stack([tube.x, tube.y, tube.z]).reshape(-1, TUBE_SIDES, 3)
    path = plan.path(0.5)
    offsets = vertices - path.positions[:, None, :]
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=2), plan.needle.radius, rtol=1e-12)
    # each ring lies in the plane normal to the needle's insertion axis (body x)
    tangents = path.tangents
    np.testing.assert_allclose(np.einsum("nsk,nk->ns", offsets, tangents), 0.0, atol=1e-9)
    # the ring centres are the path, so the tube's length is the plan's
    assert path.length == pytest.approx(plan.length, rel=1e-9)
    assert tube.color == ROLE["plan"]


def test_trials_seed_and_scene_each_a_legend_item(scene, plan, rng):
    trials = fake_trials(plan, 3, rng)
    fig = view_figure(plan, trials=trials, seed_path=dbs_path("B"))
    assert len(fig.data) == expected_traces(scene, 3)
    # mesh3d hides from the legend unless told; scatter3d shows by default
    assert all(t.showlegend is True or (t.type == "scatter3d" and t.showlegend is None) for t in fig.data)
    groups = [t.legendgroup for t in fig.data]
    assert groups.count("true") == 3 and groups.count("estimated") == 3 and groups.count("obstacles") == len(scene.obstacles)
    true = [t for t in fig.data if t.legendgroup == "true"]
    np.testing.assert_array_equal(np.column_stack([true[1].x, true[1].y, true[1].z]), trials[1].trace)
    assert {t.line.color for t in true} == {ROLE["true"]}
    assert fig.layout.legend.groupclick == "toggleitem"


def test_scene_only_view(scene):
    fig = view_figure(scene)
    assert len(fig.data) == expected_traces(scene, 0, seed=False, plan=False)


def test_trials_csv_round_trip(tmp_path, plan, rng):
    trials = fake_trials(plan, 2, rng)
    header = "trial,inserted_mm,true_x_mm,true_y_mm,true_z_mm,est_x_mm,est_y_mm,est_z_mm"
    rows = [
        [k, i, *t.true_poses[i, :3], *t.estimated_poses[i, :3]]
        for k, t in enumerate(trials)
        for i in range(len(t.true_poses))
    ]
    file = tmp_path / "trials.csv"
    file.write_text("# lengths in mm\n" + header + "\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in rows) + "\n")
    tracks = load_trials(tmp_path)  # the directory finds trials.csv
    assert [t.name for t in tracks] == ["trial 0", "trial 1"]
    for track, trial in zip(tracks, trials):
        np.testing.assert_array_equal(track.true, trial.true_poses[:, :3])
        np.testing.assert_array_equal(track.estimated, trial.estimated_poses[:, :3])
    # without a trial column and estimates: one trial, true positions only
    (tmp_path / "single.csv").write_text("true_x_mm,true_y_mm,true_z_mm\n0,0,0\n1,0,0\n")
    (single,) = load_trials(tmp_path / "single.csv")
    assert single.estimated is None and single.true.shape == (2, 3)


@pytest.mark.parametrize(
    "content, message",
    [("", "is empty"), ("x,y,z\n1,2,3\n", "no column 'true_x_mm'"), ("true_x_mm,true_y_mm,true_z_mm\n1,2,oops\n", "non-numeric")],
)
def test_bad_trials_files(tmp_path, content, message):
    file = tmp_path / "t.csv"
    file.write_text(content)
    with pytest.raises(InvalidInputError, match=message):
        load_trials(file)


def test_bad_view_inputs(tmp_path, plan):
    with pytest.raises(InvalidInputError, match="Plan, a Scene"):
        view_figure(42)
    with pytest.raises(InvalidInputError, match="seed_path"):
        view_figure(plan, seed_path=3.0)
    with pytest.raises(InvalidInputError, match="trials\\[0\\]"):
        view_figure(plan, trials=[object()])
    with pytest.raises(InvalidInputError, match="no trials.csv"):
        view_figure(plan, trials=tmp_path)
    with pytest.raises(InvalidInputError, match="cannot read"):
        view_figure(str(tmp_path / "missing.toml"))


def test_file_is_self_contained_and_reads_plan_files(tmp_path, plan):
    plan_file = tmp_path / "p.toml"
    plan.save(plan_file)
    out = view(str(plan_file), seed_path=str(plan_file), out=tmp_path / "sub" / "v.html")
    html = out.read_text()
    assert not re.search(r"<script[^>]*\bsrc=", html), "plotly.js must be inlined, not fetched"
    assert not re.search(r"<link[^>]*\bhref=", html)
    assert len(html) > 3_000_000  # plotly.js itself (~4.8 MB) is in the file
    assert "caudate head" in html and "RRT seed" in html
    scene_file = tmp_path / "s.toml"
    plan.scene.to_toml(scene_file)
    assert "plan (" not in view(scene_file, out=tmp_path / "s.html").read_text()


# ----------------------------------------------------------------------------- real browser

_PROBE = """<script>
window.__probe = {errors: []};
window.addEventListener('error', function (e) { window.__probe.errors.push(String(e.message)); });
(function () { var original = console.error; console.error = function () {
  window.__probe.errors.push(Array.prototype.join.call(arguments, ' ')); original.apply(console, arguments); }; })();
window.addEventListener('load', function () { setTimeout(function () {
  var gd = document.querySelector('.plotly-graph-div'), p = window.__probe;
  p.traces = gd && gd.data ? gd.data.length : -1;
  p.rendered = gd && gd._fullData ? gd._fullData.length : -1;
  p.names = gd && gd.data ? gd.data.map(function (t) { return t.name; }) : [];
  p.legend_items = document.querySelectorAll('.legend .traces').length;
  p.gl_canvases = document.querySelectorAll('.gl-container canvas').length;
  p.webgl_message = document.body.innerText.indexOf('WebGL') >= 0;
  var pre = document.createElement('pre'); pre.id = 'needle-opt-probe'; pre.style.display = 'none';
  pre.textContent = JSON.stringify(p); document.body.appendChild(pre);
}, 1500); });
</script>"""


def _chromium() -> str | None:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    return found or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)


@pytest.mark.slow
def test_view_renders_in_headless_chromium(tmp_path, scene, plan, rng):
    """Open the written file in a real browser, offline: the page renders every trace, draws a
    coloured 3D scene (not a blank page or a "no WebGL" notice) and raises no error."""
    chromium = _chromium()
    if chromium is None:
        pytest.skip("chromium is not installed (Debian package 'chromium'; .ci/run installs it)")
    trials = fake_trials(plan, 2, rng)
    out = view(plan, trials=trials, seed_path=dbs_path("B"), out=tmp_path / "view.html")
    # The probe goes into a copy: the product file stays as a user gets it.
    probed = tmp_path / "probed.html"
    probed.write_text(out.read_text().replace("<head>", "<head>" + _PROBE, 1))
    shot = tmp_path / "shot.png"
    command = [
        chromium, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
        "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}", "--host-resolver-rules=MAP * ~NOTFOUND",  # no network at all
        "--enable-logging=stderr", "--v=0", "--virtual-time-budget=10000",
        f"--screenshot={shot}", "--dump-dom", "--window-size=1200,800", probed.as_uri(),
    ]
    run = subprocess.run(command, capture_output=True, text=True, timeout=180)
    match = re.search(r'<pre id="needle-opt-probe"[^>]*>(.*?)</pre>', run.stdout, re.S)
    assert match, f"the page never finished rendering (chromium exit {run.returncode}): {run.stderr[-2000:]}"
    probe = json.loads(match.group(1).replace("&quot;", '"').replace("&amp;", "&").replace("&lt;", "<").replace("&gt;", ">"))
    assert probe["errors"] == []
    assert not re.search(r"Uncaught|CONSOLE\(\d+\)\] \"Error", run.stderr)
    n = expected_traces(scene, 2)
    groups = 5  # obstacles, scene, plans, true tip, estimated tip: each a title row in the legend
    assert probe["traces"] == n and probe["rendered"] == n and probe["legend_items"] == n + groups
    assert "caudate head" in probe["names"] and "RRT seed" in probe["names"]
    assert probe["gl_canvases"] >= 1 and not probe["webgl_message"]

    from matplotlib.image import imread

    image = imread(shot)[..., :3]  # float RGB in [0, 1]
    assert image.shape[:2] == (800, 1200)
    # The 3D scene (left of the legend) must be drawn in colour, not blank or grey text only.
    region = image[60:760, 0:900]
    saturation = region.max(axis=2) - region.min(axis=2)
    assert region.std() > 0.05
    assert np.mean(saturation > 0.15) > 0.01, "the 3D scene has (almost) no coloured pixels"
    distinct = np.unique((region * 31).round().astype(int).reshape(-1, 3), axis=0)
    assert len(distinct) > 150
    if os.environ.get("NEEDLE_OPT_VIEW_SHOT"):  # keep the screenshot for a human to look at
        shutil.copy(shot, os.environ["NEEDLE_OPT_VIEW_SHOT"])
