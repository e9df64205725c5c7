"""Matplotlib figures of scenes, plans and closed-loop trials (a leaf: nothing in the core imports it).

Conventions every figure follows, so one can be read after another:

- colours come from :mod:`needle_opt.app.colors` (one colour per role: seed, plan, planned, true,
  estimated, measured, obstacles, entry zone, target);
- 2D views are orthographic projections — top (x–y, looking down z) and side (x–z) — with equal
  aspect and at least :data:`MIN_EXTENT` mm on each axis, so a thin trace never squeezes an axis
  until its tick labels overprint;
- legends sit outside the data (a column right of the panels); obstacles drawn as faded context get
  one legend entry of their own;
- figures are sized for a 16:9 slide (:data:`SLIDE`, inches).

Obstacles and entry zones are drawn through ``shape.surface_mesh()`` only, so every obstacle kind
(meshes and label maps included) appears without the plots knowing its kind.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from matplotlib.collections import PolyCollection
from matplotlib.colors import to_rgb
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from needle_opt.world.scene import Box, Scene
from needle_opt.app.colors import ROLE, obstacle_color
from needle_opt.app.units import axis_labels

__all__ = [
    "SLIDE",
    "MIN_EXTENT",
    "plot_scene",
    "plot_projection",
    "plot_path",
    "plot_trial",
    "plot_tracking_error",
    "scene_figure",
    "trial_figure",
    "set_equal_3d",
    "set_extent",
    "region_of_interest",
    "legend_outside",
    "faded",
]

#: A 16:9 slide, inches (PowerPoint/Keynote widescreen); figures are this wide.
SLIDE = (13.33, 7.5)
#: Smallest span (mm) of any axis of a 2D projection.
MIN_EXTENT = 20.0
#: The planes of the orthographic views: axis indices (horizontal, vertical), the viewing axis, a title.
PLANES = {
    "xy": (0, 1, 2, "top view (x–y, along z)"),
    "xz": (0, 2, 1, "side view (x–z, along y)"),
    "yz": (1, 2, 0, "front view (y–z, along x)"),
}


def faded(color: Any, amount: float = 0.6) -> tuple[float, float, float]:
    """``color`` mixed with white (``amount`` = 0: unchanged, 1: white): context, not content."""
    rgb = np.asarray(to_rgb(color))
    return tuple(rgb + (1.0 - rgb) * amount)


# --------------------------------------------------------------------------------------- 3D


def set_equal_3d(ax: Any, lower: np.ndarray, upper: np.ndarray, min_extent: float = MIN_EXTENT) -> None:
    """3D axis limits ``lower..upper`` (mm, each axis widened to ``min_extent``) with equal scaling."""
    lower, upper = _widen(np.asarray(lower, float), np.asarray(upper, float), min_extent)
    ax.set_xlim(lower[0], upper[0])
    ax.set_ylim(lower[1], upper[1])
    ax.set_zlim(lower[2], upper[2])
    ax.set_box_aspect(tuple(upper - lower))


def _widen(lower: np.ndarray, upper: np.ndarray, min_extent: float) -> tuple[np.ndarray, np.ndarray]:
    centre, half = (lower + upper) / 2, np.maximum((upper - lower) / 2, min_extent / 2)
    return centre - half, centre + half


def _mesh_3d(ax: Any, shape: Any, color: Any, alpha: float) -> None:
    v, f = shape.surface_mesh()
    ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=f, color=color, alpha=alpha, linewidth=0, shade=True)


def plot_scene(ax: Any, scene: Scene, *, legend: bool = False, alpha: float = 0.35, fade: bool = False, show_workspace: bool = False, limits: bool = True) -> list[Any]:
    """Draw obstacles, entry zone, target (and target region) of ``scene`` on a 3D axis.

    Parameters
    ----------
    ax : mpl_toolkits.mplot3d.Axes3D
    scene : Scene
    legend : bool
        Put the legend on the axis (figures usually call :func:`legend_outside` instead).
    alpha : float
        Obstacle surface opacity.
    fade : bool
        Obstacles as faded context in one colour, with one legend entry ("obstacles"), instead of
        one named entry per obstacle.
    show_workspace : bool
        Also draw the workspace box edges.
    limits : bool
        Set the axis limits to the scene's region of interest.

    Returns
    -------
    list
        Legend handles.
    """
    handles: list[Any] = []
    for i, obstacle in enumerate(scene.obstacles):
        color = faded(ROLE["obstacle"], 0.35) if fade else obstacle_color(i)
        _mesh_3d(ax, obstacle, color, alpha)
        if not fade:
            handles.append(Patch(color=color, alpha=0.8, label=obstacle.label))
    if fade and scene.obstacles:
        handles.append(Patch(color=faded(ROLE["obstacle"], 0.35), alpha=0.6, label=f"obstacles ({len(scene.obstacles)})"))
    _mesh_3d(ax, scene.entry_zone, ROLE["entry_zone"], 0.2)
    handles.append(Patch(color=ROLE["entry_zone"], alpha=0.4, label="entry zone"))
    ax.scatter(*scene.target, color=ROLE["target"], marker="*", s=140, depthshade=False, zorder=10)
    handles.append(Line2D([], [], color=ROLE["target"], marker="*", ls="", markersize=11, label="target"))
    if scene.target_region is not None:
        for edge in scene.target_region.edges():
            ax.plot(*edge.T, color=ROLE["target_region"], lw=0.8, ls="--")
        handles.append(Line2D([], [], color=ROLE["target_region"], ls="--", lw=0.8, label="target region"))
    if show_workspace:
        for edge in scene.workspace.edges():
            ax.plot(*edge.T, color=ROLE["workspace"], lw=0.6)
    if limits:
        set_equal_3d(ax, *region_of_interest(scene))
    labels = axis_labels(scene)
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_zlabel(labels[2])
    if legend:
        ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.8)
    return handles


def region_of_interest(scene: Scene, pad: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (mm) of entry zone, target and obstacles, padded and clipped to the workspace."""
    boxes = [scene.entry_zone.bounds(), (scene.target, scene.target)] + [o.bounds() for o in scene.obstacles]
    lower = np.maximum(np.min([b[0] for b in boxes], axis=0) - pad, scene.workspace.lower)
    upper = np.minimum(np.max([b[1] for b in boxes], axis=0) + pad, scene.workspace.upper)
    return lower, upper


# --------------------------------------------------------------------------------------- 2D projections


def set_extent(ax: Any, lower: Sequence[float], upper: Sequence[float], min_extent: float = MIN_EXTENT) -> None:
    """2D limits around ``lower..upper`` (2,) mm, each axis at least ``min_extent`` mm, equal aspect.

    The axes box keeps its size and the data limits grow to fill it (``adjustable="datalim"``), so a
    long thin trace gets a readable cross axis instead of a sliver with overprinted tick labels."""
    lo, hi = _widen(np.asarray(lower, float), np.asarray(upper, float), min_extent)
    # Data limits, not fixed limits: fixed ones would fight the equal aspect (matplotlib then ignores them).
    ax.dataLim.set_points(np.array([lo, hi]))
    ax.ignore_existing_data_limits = False
    ax.set_xmargin(0.0)
    ax.set_ymargin(0.0)
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()


def _project(shape: Any, plane: str) -> tuple[np.ndarray, float]:
    """The shape's triangles projected on ``plane`` (F, 3, 2) and its depth along the viewing axis."""
    h, v, depth_axis, _ = PLANES[plane]
    vertices, faces = shape.surface_mesh()
    return vertices[faces][:, :, [h, v]], float(vertices[:, depth_axis].mean())


def plot_projection(ax: Any, scene: Scene, plane: str = "xy", *, fade: bool = False, limits: bool = True) -> list[Any]:
    """Draw the orthographic projection of ``scene`` on a 2D axis (obstacles as silhouettes).

    ``plane`` is ``"xy"`` (top), ``"xz"`` (side) or ``"yz"`` (front). Each obstacle's projected
    triangles are filled in one opaque, lightened colour, so a silhouette reads as one shape; the
    obstacles nearest the viewer are drawn last. Returns legend handles (as :func:`plot_scene`).
    """
    h, v, depth_axis, title = PLANES[plane]
    # The viewer looks along -depth for "xy" (down z) and along +y for "xz": nearer = larger z / smaller y.
    sign = 1.0 if plane == "xy" else -1.0
    handles: list[Any] = []
    shapes = [(i, o, *_project(o, plane)) for i, o in enumerate(scene.obstacles)]
    for i, obstacle, triangles, depth in sorted(shapes, key=lambda item: sign * item[3]):
        color = faded(ROLE["obstacle"], 0.55) if fade else faded(obstacle_color(i), 0.35)
        ax.add_collection(PolyCollection(triangles, facecolors=[color], edgecolors="none", zorder=1, antialiased=False), autolim=False)
    if fade and scene.obstacles:
        handles.append(Patch(color=faded(ROLE["obstacle"], 0.55), label=f"obstacles ({len(scene.obstacles)})"))
    elif not fade:
        handles += [Patch(color=faded(obstacle_color(i), 0.35), label=o.label) for i, o in enumerate(scene.obstacles)]
    triangles, _ = _project(scene.entry_zone, plane)
    ax.add_collection(PolyCollection(triangles, facecolors=[faded(ROLE["entry_zone"], 0.6)], edgecolors="none", zorder=1.5, antialiased=False), autolim=False)
    handles.append(Patch(color=faded(ROLE["entry_zone"], 0.6), label="entry zone"))
    ax.plot(scene.target[h], scene.target[v], marker="*", color=ROLE["target"], ms=13, ls="", zorder=6)
    handles.append(Line2D([], [], color=ROLE["target"], marker="*", ls="", markersize=11, label="target"))
    if scene.target_region is not None:
        lo, hi = scene.target_region.lower, scene.target_region.upper
        ax.plot([lo[h], hi[h], hi[h], lo[h], lo[h]], [lo[v], lo[v], hi[v], hi[v], lo[v]], color=ROLE["target_region"], lw=0.8, ls="--", zorder=2)
        handles.append(Line2D([], [], color=ROLE["target_region"], ls="--", lw=0.8, label="target region"))
    if limits:
        lower, upper = region_of_interest(scene)
        set_extent(ax, lower[[h, v]], upper[[h, v]])
    ax.set_xlabel(axis_labels(scene)[h])
    ax.set_ylabel(axis_labels(scene)[v])
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.25, zorder=0)
    return handles


def plot_path(ax: Any, path: Any, *, plane: str | None = None, frames: int = 0, frame_length: float = 4.0, **line_kwargs: Any) -> Any:
    """Draw a :class:`~needle_opt.model.path.Path` (or an (N, 3) array, mm) as a line.

    On a 3D axis ``plane`` is None; on a 2D axis it names the projection (``"xy"``, ``"xz"``, ``"yz"``).
    ``frames > 0`` draws that many body frames (x red, y green, z blue) evenly along a path (3D only).
    """
    positions = np.asarray(getattr(path, "positions", path), dtype=float)
    kwargs = {"lw": 2.0} | line_kwargs
    if plane is not None:
        h, v, _, _ = PLANES[plane]
        (line,) = ax.plot(positions[:, h], positions[:, v], zorder=kwargs.pop("zorder", 4), **kwargs)
        return line
    (line,) = ax.plot(*positions.T, **kwargs)
    if frames and hasattr(path, "quaternions"):
        from needle_opt.model.rotations import quat_to_matrix

        idx = np.unique(np.linspace(0, len(positions) - 1, frames).round().astype(int))
        rot = quat_to_matrix(path.quaternions[idx])
        for k, color in enumerate(("red", "green", "blue")):
            ax.quiver(*positions[idx].T, *(rot[:, :, k] * frame_length).T, color=color, lw=0.8, arrow_length_ratio=0.2)
    return line


def legend_outside(fig: Any, handles: Sequence[Any], *, right: float = 0.82, fontsize: float = 9, **kwargs: Any) -> Any:
    """One legend in a column right of every panel (the data is never covered); deduplicated by label."""
    seen: dict[str, Any] = {}
    for handle in handles:
        label = handle.get_label()
        if label and not label.startswith("_") and label not in seen:
            seen[label] = handle
    fig.subplots_adjust(right=right)
    return fig.legend(list(seen.values()), list(seen), loc="center left", bbox_to_anchor=(right + 0.005, 0.5), fontsize=fontsize, frameon=False, **kwargs)


# --------------------------------------------------------------------------------------- figures

#: Style of each path role in figures: (colour role, line style, width).
_PATH_STYLE = {"seed": ("seed", "--", 1.8), "plan": ("plan", "-", 2.4), "planned": ("planned", "--", 1.4),
               "true": ("true", "-", 1.0), "estimated": ("estimated", ":", 1.0)}


def scene_figure(scene: Scene, title: str | None = None, paths: Sequence[Any] = (), labels: Sequence[str] = (), roles: Sequence[str] = (), colors: Sequence[Any] = ()) -> Any:
    """The scene (and optional paths) in perspective, from the top and from the side, on one slide.

    ``roles`` gives each path's role (``"seed"``, ``"plan"``, ``"planned"``, and a trial's
    ``"true"`` and ``"estimated"`` tip; default: the last path is the plan, earlier ones seeds),
    which fixes its colour and style; ``colors`` overrides
    the colours when several paths share one role (say, eight alternative plans).
    """
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=SLIDE)
    grid = fig.add_gridspec(2, 2, width_ratios=(1.2, 1.0), hspace=0.3, wspace=0.38)
    ax3 = fig.add_subplot(grid[:, 0], projection="3d")
    handles = plot_scene(ax3, scene)
    ax3.view_init(elev=22, azim=-60)
    ax3.set_title("perspective", fontsize=10)
    projections = [fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1])]
    for ax, plane in zip(projections, ("xy", "xz")):
        plot_projection(ax, scene, plane)
    for i, path in enumerate(paths):
        role = roles[i] if i < len(roles) else ("plan" if i == len(paths) - 1 else "seed")
        color_role, ls, lw = _PATH_STYLE[role]
        color = colors[i] if i < len(colors) else ROLE[color_role]
        label = labels[i] if i < len(labels) else role
        handles.append(plot_path(ax3, path, color=color, ls=ls, lw=lw, label=label))
        for ax, plane in zip(projections, ("xy", "xz")):
            plot_path(ax, path, plane=plane, color=color, ls=ls, lw=lw, label=label)
    fig.suptitle(title or f"scene {scene.name!r}: {len(scene.obstacles)} obstacles", fontsize=13)
    fig.subplots_adjust(left=0.02)
    legend_outside(fig, handles, right=0.76, fontsize=8)
    return fig


def plot_trial(ax: Any, trial: Any, *, plane: str | None = None, measurements: bool = True, planned: bool = True) -> list[Any]:
    """Draw a closed-loop :class:`~needle_opt.loop.simulate.Trial` on a 3D axis or a 2D projection (``plane``).

    Planned path black dashed, true tip vermilion, estimate green dotted, measured tip positions
    grey dots, target a red star. Returns the legend handles.
    """
    handles = []
    if planned:
        handles.append(plot_path(ax, trial.path, plane=plane, color=ROLE["planned"], lw=1.3, ls="--", label="planned"))
    handles.append(plot_path(ax, trial.trace, plane=plane, color=ROLE["true"], lw=2.0, label="true tip"))
    handles.append(plot_path(ax, trial.estimated_poses[:, :3], plane=plane, color=ROLE["estimated"], lw=1.3, ls=":", label="estimated tip (EKF)"))
    seen = trial.measurements[np.all(np.isfinite(trial.measurements), axis=1)]
    if measurements and len(seen):
        if plane is None:
            handles.append(ax.scatter(*seen.T, s=4, color=ROLE["measured"], alpha=0.6, label="measured tip"))
        else:
            h, v, _, _ = PLANES[plane]
            (dots,) = ax.plot(seen[:, h], seen[:, v], ".", ms=2.5, color=ROLE["measured"], alpha=0.6, label="measured tip", zorder=3)
            handles.append(dots)
    if plane is None:
        ax.scatter(*trial.target, s=90, marker="*", color=ROLE["target"], depthshade=False)
    else:
        h, v, _, _ = PLANES[plane]
        ax.plot(trial.target[h], trial.target[v], marker="*", color=ROLE["target"], ms=13, ls="", zorder=6)
    handles.append(Line2D([], [], color=ROLE["target"], marker="*", ls="", markersize=11, label="target"))
    return handles


def plot_tracking_error(ax: Any, trial: Any, *, label: str = "", color: Any = None, estimated: bool = True) -> list[Any]:
    """True (solid) and estimated (dotted) distance to the planned path against inserted length (mm).

    Without ``color`` the roles' colours are used (true vermilion, estimate green); a comparison of
    controllers passes each controller's colour and a ``label``."""
    prefix = f"{label}: " if label else ""
    (a,) = ax.plot(trial.inserted, trial.errors, color=ROLE["true"] if color is None else color, lw=1.8, label=f"{prefix}true error")
    lines = [a]
    if estimated:
        (b,) = ax.plot(trial.inserted, trial.estimated_errors, color=ROLE["estimated"] if color is None else color, lw=1.2, ls=":", label=f"{prefix}estimated error")
        lines.append(b)
    ax.set_xlabel("insertion depth (mm)")
    ax.set_ylabel("distance to plan (mm)")
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    return lines


def _trial_region(trial: Any, pad: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    points = np.vstack([trial.trace, trial.path.positions])
    return points.min(axis=0) - pad, points.max(axis=0) + pad


def trial_figure(scene: Scene | None, trials: Sequence[tuple[str, Any]], title: str | None = None) -> Any:
    """Closed-loop trials on one slide: per trial a row with the top and side projections (around
    the trajectory, obstacles faded) and the distance to the plan along the insertion.

    Parameters
    ----------
    scene : Scene or None
        Drawn faded behind the trajectories (None: the trial's plan scene, if it has one).
    trials : sequence of (str, Trial)
        Row title and trial, at most four.
    title : str, optional
        Figure title.
    """
    import matplotlib.pyplot as plt

    rows = len(trials)
    height = min(SLIDE[1], 1.2 + 3.2 * rows)
    fig, axes = plt.subplots(rows, 3, figsize=(SLIDE[0], height), squeeze=False, gridspec_kw={"width_ratios": (1.0, 1.0, 1.1), "wspace": 0.28, "hspace": 0.45})
    handles: list[Any] = []
    for row, (name, trial) in enumerate(trials):
        lower, upper = _trial_region(trial)
        for ax, plane in zip(axes[row, :2], ("xy", "xz")):
            if scene is not None:
                handles += plot_projection(ax, scene, plane, fade=True, limits=False)
            handles += plot_trial(ax, trial, plane=plane)
            h, v, _, _ = PLANES[plane]
            set_extent(ax, lower[[h, v]], upper[[h, v]])
            ax.set_title(PLANES[plane][3], fontsize=10)
        m = trial.metrics
        handles += plot_tracking_error(axes[row, 2], trial)
        outcome = f"mean {m.mean_error:.2f} mm, final {m.final_error:.2f} mm" + ("" if m.reached else f" ({m.stop_reason})")
        axes[row, 2].set_title(outcome, fontsize=10)
        # the row's name, left of its first panel (long names would collide in the panel titles)
        axes[row, 0].annotate(name, xy=(-0.3, 0.5), xycoords="axes fraction", rotation=90, ha="center", va="center", fontsize=11, fontweight="bold")
    if title:
        fig.suptitle(title, fontsize=12)
    fig.subplots_adjust(top=1.0 - 0.75 / height, bottom=0.55 / height, left=0.08)
    legend_outside(fig, handles, right=0.83, fontsize=9)
    return fig
