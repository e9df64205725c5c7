"""Matplotlib figures of scenes and paths (a leaf module: nothing in the core imports it)."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from ..scene import Box, Scene

__all__ = ["plot_scene", "plot_path", "scene_figure", "set_equal_3d"]

_PALETTE = ["#c0504d", "#4f81bd", "#9bbb59", "#8064a2", "#f79646", "#4bacc6", "#7f6000", "#d16bb5", "#5b9b8a", "#b8860b", "#6a5acd", "#708090"]


def _sphere_surface(center: np.ndarray, radius: float, n: int = 24) -> tuple[np.ndarray, ...]:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n // 2 + 1))
    return (
        center[0] + radius * np.cos(u) * np.sin(v),
        center[1] + radius * np.sin(u) * np.sin(v),
        center[2] + radius * np.cos(v),
    )


def _revolved_surface(start: np.ndarray, end: np.ndarray, r0: float, r1: float, n: int = 28) -> tuple[np.ndarray, ...]:
    axis = end - start
    height = np.linalg.norm(axis)
    z = axis / height
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    angle, t = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.array([0.0, 0.0, 1.0, 1.0]))
    radius = np.array([0.0, r0, r1, 0.0])[:, None] * np.ones_like(angle)  # closed with the flat caps
    pts = start[:, None, None] + t[None] * axis[:, None, None] + radius[None] * (
        np.cos(angle)[None] * x[:, None, None] + np.sin(angle)[None] * y[:, None, None]
    )
    return pts[0], pts[1], pts[2]


def _box_edges(box: Box) -> list[np.ndarray]:
    lo, hi = box.lower, box.upper
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = []
    for i in range(8):
        for j in range(i + 1, 8):
            if np.sum(corners[i] != corners[j]) == 1:
                edges.append(corners[[i, j]])
    return edges


def set_equal_3d(ax: Any, lower: np.ndarray, upper: np.ndarray) -> None:
    """Set 3D axis limits to the box ``lower..upper`` with equal scaling on all axes (mm)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    ax.set_xlim(lower[0], upper[0])
    ax.set_ylim(lower[1], upper[1])
    ax.set_zlim(lower[2], upper[2])
    ax.set_box_aspect(tuple(upper - lower))


def plot_scene(ax: Any, scene: Scene, *, show_workspace: bool = False, legend: bool = True, alpha: float = 0.35) -> list[Any]:
    """Draw obstacles, entry zone, target (and target region) of ``scene`` on a 3D axis.

    Parameters
    ----------
    ax : mpl_toolkits.mplot3d.Axes3D
    scene : Scene
    show_workspace : bool
        Also draw the workspace box edges (it is usually much larger than the region of interest).
    legend : bool
        Add a legend naming each obstacle.
    alpha : float
        Obstacle surface opacity.

    Returns
    -------
    list
        Legend handles.
    """
    handles: list[Any] = []
    for i, obstacle in enumerate(scene.obstacles):
        color = _PALETTE[i % len(_PALETTE)]
        if obstacle.kind == "sphere":
            surface = _sphere_surface(obstacle.center, obstacle.radius)
        elif obstacle.kind in ("cylinder", "truncated_cone"):
            surface = _revolved_surface(obstacle.start, obstacle.end, obstacle.start_radius, obstacle.end_radius)
        else:
            for edge in _box_edges(obstacle):
                ax.plot(*edge.T, color=color, lw=1.0)
            surface = None
        if surface is not None:
            ax.plot_surface(*surface, color=color, alpha=alpha, linewidth=0, shade=True)
        handles.append(Patch(color=color, alpha=0.7, label=obstacle.name or f"{obstacle.kind} {i}"))
    zone = scene.entry_zone
    if isinstance(zone, Box):
        for edge in _box_edges(zone):
            ax.plot(*edge.T, color="green", lw=1.2)
    else:
        ax.plot_wireframe(*_sphere_surface(zone.center, zone.radius, 16), color="green", lw=0.5, alpha=0.6)
    handles.append(Line2D([], [], color="green", lw=1.5, label="entry zone"))
    ax.scatter(*scene.target, color="black", marker="*", s=120, depthshade=False, zorder=10)
    handles.append(Line2D([], [], color="black", marker="*", ls="", markersize=10, label="target"))
    if scene.target_region is not None:
        for edge in _box_edges(scene.target_region):
            ax.plot(*edge.T, color="black", lw=0.8, ls="--")
        handles.append(Line2D([], [], color="black", ls="--", lw=0.8, label="target region"))
    if show_workspace:
        for edge in _box_edges(scene.workspace):
            ax.plot(*edge.T, color="gray", lw=0.6)
    lower, upper = region_of_interest(scene)
    set_equal_3d(ax, lower, upper)
    ax.set_xlabel("x: depth (mm)")
    ax.set_ylabel("y: lateral (mm)")
    ax.set_zlabel("z (mm)")
    if legend:
        ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.8)
    return handles


def region_of_interest(scene: Scene, pad: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (mm) of entry zone, target and obstacles, padded and clipped to the workspace."""
    lows = [scene.entry_zone.bounds()[0], scene.target]
    highs = [scene.entry_zone.bounds()[1], scene.target]
    for obstacle in scene.obstacles:
        lo, hi = obstacle.bounds()
        lows.append(lo)
        highs.append(hi)
    lower = np.maximum(np.min(lows, axis=0) - pad, scene.workspace.lower)
    upper = np.minimum(np.max(highs, axis=0) + pad, scene.workspace.upper)
    return lower, upper


def plot_path(ax: Any, path: Any, *, frames: int = 0, frame_length: float = 4.0, **line_kwargs: Any) -> Any:
    """Draw a :class:`~needle_opt.path.Path` (or an (N, 3) array) as a 3D line.

    ``frames > 0`` draws that many body frames (x red, y green, z blue) evenly along the path.
    """
    positions = np.asarray(getattr(path, "positions", path), dtype=float)
    (line,) = ax.plot(*positions.T, **({"lw": 2.0} | line_kwargs))
    if frames and hasattr(path, "quaternions"):
        from ..rotations import quat_to_matrix

        idx = np.unique(np.linspace(0, len(positions) - 1, frames).round().astype(int))
        rot = quat_to_matrix(path.quaternions[idx])
        for k, color in enumerate(("red", "green", "blue")):
            ax.quiver(*positions[idx].T, *(rot[:, :, k] * frame_length).T, color=color, lw=0.8, arrow_length_ratio=0.2)
    return line


def scene_figure(scene: Scene, title: str | None = None, paths: Sequence[Any] = (), labels: Sequence[str] = ()) -> Any:
    """A ready figure of the scene (and optional paths) from two viewpoints."""
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(13, 6.2))
    for k, (elev, azim) in enumerate(((22, -60), (85, -90))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        handles = plot_scene(ax, scene, legend=False)
        for i, path in enumerate(paths):
            label = labels[i] if i < len(labels) else f"path {i + 1}"
            handles.append(plot_path(ax, path, label=label))
        if k == 0:
            ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.8)
        ax.view_init(elev=elev, azim=azim)
        if k == 1:  # seen along z, the z axis is only clutter
            ax.set_zticks([])
            ax.set_zlabel("")
        ax.set_title(("perspective" if k == 0 else "top view (along z)"), fontsize=10)
    fig.suptitle(title or f"scene {scene.name!r}: {len(scene.obstacles)} obstacles", fontsize=12)
    fig.tight_layout()
    return fig


def plot_trial(ax: Any, trial: Any, *, measurements: bool = True, planned: bool = True) -> list[Any]:
    """Draw a closed-loop :class:`~needle_opt.sim.Trial` in 3D (like the paper's Figs. 6–7).

    The planned path is black, the true trajectory orange, the EKF estimate blue and the measured
    tip positions grey dots. Returns the legend handles.
    """
    handles = []
    if planned:
        handles.append(plot_path(ax, trial.path, color="black", lw=1.5, ls="--", label="planned path"))
    (true_line,) = ax.plot(*trial.trace.T, color="tab:orange", lw=2.0, label="true needle")
    (est_line,) = ax.plot(*trial.estimated_poses[:, :3].T, color="tab:blue", lw=1.2, label="EKF estimate")
    handles += [true_line, est_line]
    if measurements:
        seen = trial.measurements[np.all(np.isfinite(trial.measurements), axis=1)]
        handles.append(ax.scatter(*seen.T, s=4, color="0.45", alpha=0.6, label="measured tip (σ noise)"))
    target = ax.scatter(*trial.target, s=60, marker="*", color="red", label="target")
    handles.append(target)
    return handles


def plot_tracking_error(ax: Any, trial: Any, *, label: str = "", color: Any = None) -> list[Any]:
    """True (solid) and EKF-estimated (dashed) distance to the path against inserted length (mm)."""
    prefix = f"{label}: " if label else ""
    (a,) = ax.plot(trial.inserted, trial.errors, color=color, lw=1.8, label=f"{prefix}true error")
    (b,) = ax.plot(trial.inserted, trial.estimated_errors, color=a.get_color(), lw=1.0, ls="--", label=f"{prefix}estimated error")
    ax.set_xlabel("insertion depth (mm)")
    ax.set_ylabel("distance to planned path (mm)")
    ax.grid(alpha=0.3)
    return [a, b]
