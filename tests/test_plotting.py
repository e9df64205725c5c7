"""Figures: orthographic projections drawn from the shapes' meshes, readable extents, legends
outside the data, one colour per role."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import PolyCollection

from needle_opt.app.colors import CONTROLLER, OBSTACLE_SHADES, ROLE, controller_color
from needle_opt.app.plotting import MIN_EXTENT, PLANES, plot_path, plot_projection, scene_figure, set_extent
from needle_opt.reference_paths import dbs_path
from needle_opt.world.scene import dbs_scene


@pytest.fixture(scope="module")
def scene():
    return dbs_scene()


def test_projection_silhouettes_are_the_projected_surface_meshes(scene):
    fig, ax = plt.subplots()
    plot_projection(ax, scene, "xz")
    polys = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert len(polys) == len(scene.obstacles) + 1  # + the entry zone
    projected = sorted(len(s.surface_mesh()[1]) for s in scene.obstacles) + [len(scene.entry_zone.surface_mesh()[1])]
    assert sorted(len(p.get_paths()) for p in polys) == sorted(projected)
    # every vertex of the sphere 'caudate head' lands in the x–z plane at its (x, z)
    sphere = next(s for s in scene.obstacles if s.label == "caudate head")
    v, f = sphere.surface_mesh()
    verts = np.concatenate([p.vertices[:3] for p in next(c for c in polys if len(c.get_paths()) == len(f) and np.allclose(c.get_paths()[0].vertices[:3], v[f[0]][:, [0, 2]])).get_paths()])
    np.testing.assert_allclose(verts, v[f].reshape(-1, 3)[:, [0, 2]])
    plt.close(fig)


def test_a_thin_trace_gets_at_least_the_minimum_extent_and_equal_aspect():
    fig, ax = plt.subplots(figsize=(4, 3))
    points = np.column_stack([np.linspace(0, 70, 50), 0.2 * np.sin(np.linspace(0, 6, 50)), np.zeros(50)])
    plot_path(ax, points, plane="xy")
    set_extent(ax, points.min(axis=0)[:2], points.max(axis=0)[:2])
    fig.canvas.draw()
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert y1 - y0 >= MIN_EXTENT - 1e-9 and x1 - x0 >= 70.0
    # equal aspect: one mm is as long on screen in x as in y
    box = ax.get_window_extent()
    assert box.width / (x1 - x0) == pytest.approx(box.height / (y1 - y0), rel=1e-3)
    # the y tick labels do not overprint: each is below the next
    labels = [t for t in ax.get_yticklabels() if t.get_text()]
    extents = sorted((t.get_window_extent() for t in labels), key=lambda b: b.y0)
    assert len(extents) >= 3 and all(a.y1 <= b.y0 for a, b in zip(extents, extents[1:]))
    plt.close(fig)


def test_scene_figure_legend_is_outside_every_panel_and_paths_wear_their_role_colours(scene):
    fig = scene_figure(scene, paths=[dbs_path("B"), dbs_path("A")], labels=["RRT seed", "smoothed plan"], roles=["seed", "plan"])
    fig.canvas.draw()
    legend = fig.legends[0].get_window_extent()
    for ax in fig.axes:
        assert not legend.overlaps(ax.get_window_extent()), ax.get_title()
    for ax in fig.axes:
        colors = {line.get_label(): matplotlib.colors.to_hex(line.get_color()) for line in ax.get_lines()}
        assert colors["RRT seed"] == ROLE["seed"] and colors["smoothed plan"] == ROLE["plan"]
    width, height = fig.get_size_inches()
    assert width == pytest.approx(13.33) and width / height == pytest.approx(16 / 9, rel=0.01)  # a slide
    plt.close(fig)


def test_role_colours_are_distinct_and_no_controller_or_obstacle_takes_one():
    roles = [c for name, c in ROLE.items()]
    assert len(set(roles)) == len(roles)
    assert not set(CONTROLLER.values()) & set(roles)
    assert not set(OBSTACLE_SHADES) & set(roles)
    assert controller_color("MPC N=10") == controller_color("MPC") != controller_color("look-ahead L=6")
    assert controller_color("look-ahead L=0") != controller_color("look-ahead L=6")


def test_controller_figure_has_no_empty_slots_for_conditions_not_run():
    from studies.compare_controllers import CONTROLLERS, final_error_figure

    rng = np.random.default_rng(0)
    records = [{"fault": f, "controller": c, "final_error": float(v)} for f in ("nominal", "lag-30deg") for c in CONTROLLERS for v in rng.uniform(0, 2, 5)]
    fig = final_error_figure(records)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["nominal", "lag-30deg"]
    assert len([p for p in ax.patches]) == 2 * len(CONTROLLERS)  # one box per run cell, nothing else
    plt.close(fig)


def test_planes_are_orthographic_axis_pairs():
    for h, v, depth, _ in PLANES.values():
        assert {h, v, depth} == {0, 1, 2}


def test_projection_axes_are_labelled_with_the_scenes_own_axis_names(scene):
    import dataclasses

    fig, ax = plt.subplots()
    plot_projection(ax, scene, "xz")
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x: depth (mm)", "z (mm)")
    ras = dataclasses.replace(scene, axes=("x: left → right", "y: posterior → anterior", "z: inferior → superior"))
    ax.clear()
    plot_projection(ax, ras, "yz")
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("y: posterior → anterior (mm)", "z: inferior → superior (mm)")
    plt.close(fig)
