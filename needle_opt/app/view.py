"""An interactive 3D view of a scene, its plans and closed-loop trials: one self-contained HTML file.

:func:`view` writes a plotly figure with plotly.js inlined (no network access when the file is
opened): a rotatable scene where every obstacle is a mesh named on hover (drawn through
``shape.surface_mesh()``, so every obstacle kind, present or future, shows unchanged), the entry
zone and target, the RRT seed, the plan as a tube of the needle's radius, and the true and
estimated tip trajectories of trials. Every item toggles from the legend; clicking a group title
("true tip", "estimated tip") toggles all trials of that group at once.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Any, Sequence

import numpy as np

from needle_opt.errors import InvalidInputError, PathError
from needle_opt.model.path import Path
from needle_opt.plan import Plan, load_plan
from needle_opt.model.rotations import quat_to_matrix
from needle_opt.world.scene import Scene, load_scene
from needle_opt.app.colors import ROLE, obstacle_color
from needle_opt.app.units import axis_labels

__all__ = ["view", "view_figure", "view_image", "view_html", "check_view_file", "image_suffixes", "load_trials", "track", "TrialTrack", "TrialsOrigin", "trials_origin", "provenance_conflicts"]

#: Spacing (mm) at which plans and seeds are resampled along their exact arcs for display.
DISPLAY_SPACING = 0.5
#: Sides of the plan tube's cross-section.
TUBE_SIDES = 12


@dataclass(frozen=True)
class TrialTrack:
    """What the viewer draws of one closed-loop trial.

    Attributes
    ----------
    name : str
        Legend label (e.g. ``"trial 0"``).
    true : ndarray, shape (N, 3)
        True tip positions along the insertion, mm.
    estimated : ndarray, shape (M, 3) or None
        Estimated tip positions, mm (None when the source has none).
    measured : ndarray, shape (L, 3) or None
        Measured (tracked) tip positions, mm: the only record of the real tip in a live
        insertion, whose true positions are unknown (None when the source has none).
    """

    name: str
    true: np.ndarray
    estimated: np.ndarray | None = None
    measured: np.ndarray | None = None


# ----------------------------------------------------------------------------------- inputs


def _load_plan_or_scene(source: Any) -> tuple[Scene, Plan | None]:
    if isinstance(source, Plan):
        return source.scene, source
    if isinstance(source, Scene):
        return source, None
    if isinstance(source, (str, os.PathLike)):
        text_head = _head(FilePath(source))
        # A plan file says so in its first keys; anything else is read as a scene.
        if 'format = "needle-opt plan"' in text_head:
            plan = load_plan(source)
            return plan.scene, plan
        return load_scene(source), None
    raise InvalidInputError(f"view needs a Plan, a Scene or a plan/scene TOML file, got {type(source).__name__}")


def _head(file: FilePath, size: int = 4096) -> str:
    from needle_opt._files import check_regular_file

    check_regular_file(file, "input file", InvalidInputError)
    try:
        with file.open("rb") as handle:
            return handle.read(size).decode("utf-8", errors="replace")
    except OSError as exc:
        raise InvalidInputError(f"cannot read {str(file)!r}: {exc.strerror or exc}") from None


def _as_path(value: Any, what: str) -> Path:
    if isinstance(value, Plan):
        return value.path(DISPLAY_SPACING)
    if isinstance(value, Path):
        return value.interpolate(DISPLAY_SPACING)
    if isinstance(value, (str, os.PathLike)):
        return load_plan(value).path(DISPLAY_SPACING)
    raise InvalidInputError(f"{what} must be a Plan, a Path or a plan file, got {type(value).__name__}")


def _points(name: str, value: Any) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim != 2 or a.shape[1] < 3 or a.shape[0] < 1:
        raise PathError(f"{name} must have shape (N, 3) or (N, 7), got {a.shape}")
    a = a[:, :3]
    return a[np.all(np.isfinite(a), axis=1)]


def track(trial: Any, name: str, where: str = "trial") -> TrialTrack:
    """What the viewer draws of a closed-loop :class:`~needle_opt.loop.simulate.Trial` (or anything with
    ``true_poses`` (N, 7), optionally ``trace`` (M, 3) and ``estimated_poses`` (N, 7)), labelled ``name``."""
    if isinstance(trial, TrialTrack):
        return trial
    if not hasattr(trial, "true_poses"):
        raise InvalidInputError(f"{where} must be a closed-loop Trial (with true_poses), got {type(trial).__name__}")
    # The dense trace follows the true needle between sensing instants; fall back to the poses.
    trace = getattr(trial, "trace", None)
    true = _points(f"{where} trace", trace if trace is not None and len(trace) else trial.true_poses)
    estimated = getattr(trial, "estimated_poses", None)
    return TrialTrack(name, true, None if estimated is None else _points(f"{where} estimated_poses", estimated))


def _track_of(trial: Any, index: int) -> TrialTrack:
    controller = getattr(trial, "controller", "")
    return track(trial, f"{controller}: trial {index}" if controller else f"trial {index}", f"trials[{index}]")


def load_trials(file: str | os.PathLike) -> list[TrialTrack]:
    """Read trial time series from a ``simulate`` output: a CSV file or its output directory.

    The CSV has columns ``true_x_mm, true_y_mm, true_z_mm`` (and ``est_x_mm, ...`` when estimated
    poses were recorded), optionally a ``trial`` column separating several trials; lines starting
    with ``#`` are comments. A directory is searched for ``trials.csv``, then ``trial.csv``.
    """
    path = FilePath(file)
    if path.is_dir():
        for name in ("trials.csv", "trial.csv"):
            if (path / name).is_file():
                path = path / name
                break
        else:
            raise InvalidInputError(f"trials directory {str(file)!r} has no trials.csv or trial.csv (write one with `needle-opt simulate --out DIR`)")
    from needle_opt._files import read_text_file

    # UTF-8 (a byte-order mark is accepted), bounded size, one-line errors
    text = read_text_file(path, "trials file", InvalidInputError)
    rows = [r for r in csv.reader(line for line in text.splitlines() if line.strip() and not line.startswith("#"))]
    if not rows:
        raise InvalidInputError(f"trials file {str(file)!r} is empty")
    header, body = rows[0], rows[1:]
    need = ["true_x_mm", "true_y_mm", "true_z_mm"]
    missing = [c for c in need if c not in header]
    if missing:
        raise InvalidInputError(f"trials file {str(file)!r} has no column {missing[0]!r} (columns: {', '.join(header[:8])}...)")
    try:
        data = np.array([[float(v) for v in r] for r in body], dtype=float).reshape(len(body), len(header))
    except ValueError:
        raise InvalidInputError(f"trials file {str(file)!r} has a non-numeric or short row") from None
    col = {c: i for i, c in enumerate(header)}
    est_cols = ["est_x_mm", "est_y_mm", "est_z_mm"]
    has_est = all(c in col for c in est_cols)
    meas_cols = ["meas_x_mm", "meas_y_mm", "meas_z_mm"]
    has_meas = all(c in col for c in meas_cols)
    ids = data[:, col["trial"]].astype(int) if "trial" in col else np.zeros(len(data), dtype=int)
    tracks = []
    for k in dict.fromkeys(ids.tolist()):
        rows_k = data[ids == k]
        true = _points(f"trial {k} true positions", rows_k[:, [col[c] for c in need]])
        est = _points(f"trial {k} estimated positions", rows_k[:, [col[c] for c in est_cols]]) if has_est else None
        meas = _points(f"trial {k} measured positions", rows_k[:, [col[c] for c in meas_cols]]) if has_meas else None
        tracks.append(TrialTrack(f"trial {k}", true, est, meas))
    return tracks


@dataclass(frozen=True)
class TrialsOrigin:
    """What a trials source on disk says it followed (:func:`trials_origin`).

    Attributes
    ----------
    source : str
        The file that says so (``record.toml`` of ``simulate --out``, ``serve.jsonl`` of ``serve``).
    scene_digest : str
        :attr:`~needle_opt.world.scene.Scene.digest` of the scene the trials ran in.
    scene_name : str
    target : ndarray, shape (3,)
        The target they aimed at, mm.
    length : float
        Length of the plan they followed, mm.
    plan : Plan or None
        The plan itself (``record.toml`` holds it; a ``serve`` log does not).
    plan_digest : str
        :attr:`~needle_opt.plan.Plan.digest` of the plan a ``serve`` log followed ("" when the log
        does not name it).
    """

    source: str
    scene_digest: str
    scene_name: str
    target: np.ndarray
    length: float
    plan: Plan | None = None
    plan_digest: str = ""

    def describe(self) -> str:
        """``a 61.2 mm plan to [1.0, 2.0, 3.0] mm in scene 'dbs' (3f2a9c1b0d4e)``."""
        return (f"a {self.length:.1f} mm plan to {np.round(self.target, 2).tolist()} mm in scene "
                f"{self.scene_name!r} ({self.scene_digest[:12]})")


def trials_origin(trials: Any) -> TrialsOrigin | None:
    """The plan a trials directory or trials file on disk was recorded with: ``record.toml``
    beside it (``needle-opt simulate --out``) or the session line of ``serve.jsonl``
    (``needle-opt serve --out``); None when neither is there (trials written by other means, or
    not a path)."""
    if not isinstance(trials, (str, os.PathLike)):
        return None
    from needle_opt.loop.calibrate import RECORD_FILE, TRIALS_FILE

    path = FilePath(trials)
    folder, name = (path, None) if path.is_dir() else (path.parent, path.name)
    record = folder / RECORD_FILE
    if record.is_file():
        from needle_opt._files import parse_toml, read_text_file
        from needle_opt.plan import plan_from_dict

        where = f"record file {str(record)!r}"
        data = parse_toml(read_text_file(record, "record file", InvalidInputError), where, InvalidInputError)
        if name is None or name == str(data.get("trials_file", TRIALS_FILE)):
            if not isinstance(data.get("plan"), dict):
                raise InvalidInputError(f"{where} has no [plan] table")
            plan = plan_from_dict(data["plan"], f"{where} [plan]", folder.resolve())
            return TrialsOrigin(str(record), plan.scene.digest, plan.scene.name, plan.target, plan.length, plan)
    log = folder / "serve.jsonl"
    if log.is_file() and (name is None or name == "trials.csv"):
        import json

        try:
            with log.open(encoding="utf-8") as handle:
                first = json.loads(handle.readline() or "{}")
        except (OSError, ValueError):
            return None
        if isinstance(first, dict) and first.get("_key") == "session":
            try:
                return TrialsOrigin(str(log), str(first["scene_digest"]), "", np.asarray(first["target_mm"], dtype=float).reshape(3),
                                    float(first["path_length_mm"]), plan_digest=str(first.get("plan_digest", "")))
            except (KeyError, TypeError, ValueError):
                return None
    return None


def provenance_conflicts(plan_or_scene: Any, trials: Any = None, seed_path: Any = None) -> dict[str, str]:
    """Why ``trials`` or ``seed_path`` do not belong to ``plan_or_scene`` (arguments as
    :func:`view`): ``{"trials": reason, "seed_path": reason}`` for each that does not, empty when
    both do or cannot tell. Trials recorded on disk (:func:`trials_origin`) belong to a plan when
    they followed that very plan (:attr:`~needle_opt.plan.Plan.digest`), to a scene when they ran
    in its anatomy; a seed plan belongs to a plan of its anatomy, target and instrument, to a
    scene of its anatomy."""
    from needle_opt.needle import same_instrument

    scene, plan = _load_plan_or_scene(plan_or_scene)
    conflicts: dict[str, str] = {}
    origin = trials_origin(trials)
    if origin is not None:
        if origin.plan is not None:
            other = origin.plan.digest != plan.digest if plan is not None else origin.plan.scene.anatomy_digest != scene.anatomy_digest
        else:  # a serve log: the scene, the target and the length of the plan it followed
            other = origin.scene_digest != (plan.scene if plan is not None else scene).digest
            if plan is not None and not other:
                other = (origin.plan_digest != plan.digest) if origin.plan_digest else \
                    not (np.allclose(origin.target, plan.target, atol=1e-9) and abs(origin.length - plan.length) <= 1e-6)
        if other:
            shown = f"a {plan.length:.1f} mm plan to {np.round(plan.target, 2).tolist()} mm in scene {plan.scene.name!r} ({plan.scene.digest[:12]})" if plan is not None \
                else f"scene {scene.name!r} ({scene.digest[:12]})"
            conflicts["trials"] = f"followed {origin.describe()} ({origin.source}), not {shown}"
    if seed_path is not None and isinstance(seed_path, (Plan, str, os.PathLike)):
        seed = seed_path if isinstance(seed_path, Plan) else load_plan(seed_path)
        reasons = []
        if seed.scene.anatomy_digest != scene.anatomy_digest:
            reasons.append(f"its scene {seed.scene.name!r} ({seed.scene.anatomy_digest[:12]}) is not {scene.name!r} ({scene.anatomy_digest[:12]})")
        elif plan is not None and not np.allclose(seed.target, plan.target, atol=1e-9):
            reasons.append(f"its target {np.round(seed.target, 2).tolist()} mm is not the plan's {np.round(plan.target, 2).tolist()} mm")
        if plan is not None and not same_instrument(seed.needle, plan.needle):
            reasons.append(f"its needle ({seed.needle.describe()}) is not the plan's ({plan.needle.describe()})")
        if reasons:
            conflicts["seed_path"] = "is a plan of another insertion: " + "; ".join(reasons)
    return conflicts


def _tracks(trials: Any) -> list[TrialTrack]:
    if trials is None:
        return []
    if isinstance(trials, (str, os.PathLike)):
        return load_trials(trials)
    if hasattr(trials, "true_poses") or isinstance(trials, TrialTrack):
        trials = [trials]
    return [_track_of(t, k) for k, t in enumerate(trials)]


# ----------------------------------------------------------------------------------- traces


def _tube(path: Path, radius: float, sides: int = TUBE_SIDES) -> tuple[np.ndarray, np.ndarray]:
    """A closed tube mesh of ``radius`` mm around ``path``, cross-sections in each pose's body y–z plane.

    Returns vertices (N·sides, 3) and faces (2·(N−1)·sides, 3)."""
    rot = quat_to_matrix(path.quaternions)  # (N, 3, 3), columns = body axes in world
    angles = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(angles)[None, :, None] * rot[:, None, :, 1] + np.sin(angles)[None, :, None] * rot[:, None, :, 2]
    vertices = (path.positions[:, None, :] + radius * ring).reshape(-1, 3)
    n = len(path.positions)
    i = np.arange(n - 1)[:, None] * sides
    j = np.arange(sides)[None, :]
    a, b = i + j, i + (j + 1) % sides
    c, d = a + sides, b + sides
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])
    return vertices, faces


def _mesh(go: Any, vertices: np.ndarray, faces: np.ndarray, **kwargs: Any) -> Any:
    return go.Mesh3d(
        x=vertices[:, 0], y=vertices[:, 1], z=vertices[:, 2], i=faces[:, 0], j=faces[:, 1], k=faces[:, 2],
        flatshading=False, lighting={"ambient": 0.55, "diffuse": 0.7, "specular": 0.15}, **kwargs,
    )


def _line(go: Any, points: np.ndarray, name: str, color: str, width: float, dash: str = "solid", **kwargs: Any) -> Any:
    return go.Scatter3d(
        x=points[:, 0], y=points[:, 1], z=points[:, 2], mode="lines", name=name,
        line={"color": color, "width": width, "dash": dash}, hovertemplate=f"{name}<br>(%{{x:.1f}}, %{{y:.1f}}, %{{z:.1f}}) mm<extra></extra>", **kwargs,
    )


def _clearance_note(shape: Any, points: np.ndarray | None, radius: float) -> str:
    if points is None:
        return ""
    gap = float(np.min(shape.distance(points))) - radius
    return f"<br>plan clearance {gap:.2f} mm"


def _check_provenance(plan_or_scene: Any, trials: Any, seed_path: Any, other_plans: bool) -> None:
    if other_plans:
        return
    conflicts = provenance_conflicts(plan_or_scene, trials, seed_path)
    if conflicts:
        what, why = next(iter(conflicts.items()))
        raise InvalidInputError(f"{what} {why}; view them with their own plan, or pass other_plans=True to draw them anyway")


def view_figure(plan_or_scene: Any, trials: Any = None, seed_path: Any = None, *, title: str | None = None, other_plans: bool = False) -> Any:
    """The plotly figure :func:`view` writes (arguments as there). Returns a ``plotly.graph_objects.Figure``."""
    import plotly.graph_objects as go

    _check_provenance(plan_or_scene, trials, seed_path, other_plans)
    scene, plan = _load_plan_or_scene(plan_or_scene)
    tracks = _tracks(trials)
    seed = None if seed_path is None else _as_path(seed_path, "seed_path")
    plan_path = None if plan is None else plan.path(DISPLAY_SPACING)
    radius = plan.needle.radius if plan is not None else None

    fig = go.Figure()
    for index, shape in enumerate(scene.obstacles):
        vertices, faces = shape.surface_mesh()
        note = _clearance_note(shape, plan_path.positions if plan_path is not None else None, radius or 0.0)
        fig.add_trace(_mesh(go, vertices, faces, name=shape.label, color=obstacle_color(index), opacity=0.45, showlegend=True,
                            legendgroup="obstacles", legendgrouptitle_text="obstacles",
                            hovertemplate=f"<b>{shape.label}</b> ({shape.kind}){note}<extra></extra>"))
    vertices, faces = scene.entry_zone.surface_mesh()
    fig.add_trace(_mesh(go, vertices, faces, name="entry zone", color=ROLE["entry_zone"], opacity=0.25, showlegend=True,
                        legendgroup="scene", legendgrouptitle_text="scene",
                        hovertemplate=f"entry zone ({scene.entry_zone.kind})<extra></extra>"))
    if scene.target_region is not None:
        vertices, faces = scene.target_region.surface_mesh()
        fig.add_trace(_mesh(go, vertices, faces, name="target region", color=ROLE["target_region"], opacity=0.12, showlegend=True,
                            legendgroup="scene", hovertemplate="target region<extra></extra>", visible="legendonly"))
    targets = [scene.target] if plan is None or np.allclose(plan.target, scene.target) else [scene.target, plan.target]
    for k, target in enumerate(targets):
        label = "target" if k == 0 else "plan target"
        fig.add_trace(go.Scatter3d(x=[target[0]], y=[target[1]], z=[target[2]], mode="markers", name=label, legendgroup="scene",
                                   marker={"size": 6, "color": ROLE["target"], "symbol": "diamond" if k == 0 else "cross"},
                                   hovertemplate=f"{label}<br>(%{{x:.2f}}, %{{y:.2f}}, %{{z:.2f}}) mm<extra></extra>"))
    if seed is not None:
        fig.add_trace(_line(go, seed.positions, "RRT seed", ROLE["seed"], 5, "dash", legendgroup="plans", legendgrouptitle_text="plans"))
    if plan_path is not None:
        vertices, faces = _tube(plan_path, radius)
        s = np.repeat(plan_path.arc_lengths, TUBE_SIDES)
        fig.add_trace(_mesh(go, vertices, faces, name=f"plan ({plan.length:.1f} mm)", color=ROLE["plan"],
                            opacity=0.5 if tracks else 1.0, showlegend=True,  # trials run inside the tube: let them show through
                            legendgroup="plans", legendgrouptitle_text="plans", customdata=s,
                            hovertemplate="plan, needle radius %s mm<br>arc length %%{customdata:.1f} mm<extra></extra>" % f"{radius:g}"))
    for role, title_text, attr, dash, width in (("true", "true tip", "true", "solid", 4), ("estimated", "estimated tip", "estimated", "dot", 3)):
        first = True
        for track in tracks:
            points = getattr(track, attr)
            if points is None or len(points) == 0:
                continue
            fig.add_trace(_line(go, points, f"{track.name}", ROLE[role], width, dash, legendgroup=role,
                                legendgrouptitle_text=title_text if first else None))
            first = False

    first = True
    for track in tracks:
        points = track.measured
        if points is None or len(points) == 0:
            continue
        # simulated frames are noisy clutter next to the true tip (hidden until asked for); a live
        # insertion has no true tip, and the tracked frames are what happened
        live = len(track.true) == 0
        fig.add_trace(go.Scatter3d(x=points[:, 0], y=points[:, 1], z=points[:, 2], mode="markers", name=track.name, legendgroup="measured",
                                   legendgrouptitle_text="measured tip" if first else None, visible=True if live else "legendonly",
                                   marker={"size": 2.5, "color": ROLE["true"], "symbol": "circle"},
                                   hovertemplate=f"{track.name}, measured<br>(%{{x:.2f}}, %{{y:.2f}}, %{{z:.2f}}) mm<extra></extra>"))
        first = False

    lower, upper = _region(scene, [t.true for t in tracks] + [t.measured for t in tracks if t.measured is not None] + ([plan_path.positions] if plan_path is not None else []))
    axis = {"showbackground": True, "backgroundcolor": "#f7f7f7", "gridcolor": "#dddddd"}
    labels = axis_labels(scene)
    fig.update_layout(
        title={"text": title or _title(scene, plan, tracks), "x": 0.01, "font": {"size": 15}},
        scene={
            "xaxis": {**axis, "title": {"text": labels[0]}, "range": [lower[0], upper[0]]},
            "yaxis": {**axis, "title": {"text": labels[1]}, "range": [lower[1], upper[1]]},
            "zaxis": {**axis, "title": {"text": labels[2]}, "range": [lower[2], upper[2]]},
            "aspectmode": "manual",
            "aspectratio": dict(zip("xyz", (upper - lower) / np.max(upper - lower))),
            "camera": {"eye": {"x": -0.75, "y": -1.25, "z": 0.6}},
        },
        legend={"groupclick": "toggleitem", "itemsizing": "constant", "font": {"size": 11}, "x": 1.0, "xanchor": "left", "y": 1.0},
        margin={"l": 0, "r": 0, "t": 40, "b": 0},
        paper_bgcolor="white",
    )
    return fig


def _region(scene: Scene, extra: Sequence[np.ndarray], pad: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Box (mm) around the entry zone, target, obstacles and drawn paths, padded and kept in the workspace."""
    boxes = [scene.entry_zone.bounds(), (scene.target, scene.target)] + [o.bounds() for o in scene.obstacles]
    boxes += [(p.min(axis=0), p.max(axis=0)) for p in extra if len(p)]
    lower = np.maximum(np.min([b[0] for b in boxes], axis=0) - pad, scene.workspace.lower)
    upper = np.minimum(np.max([b[1] for b in boxes], axis=0) + pad, scene.workspace.upper)
    return lower, upper


def _title(scene: Scene, plan: Plan | None, tracks: Sequence[TrialTrack]) -> str:
    parts = [f"scene {scene.name or 'unnamed'}: {len(scene.obstacles)} obstacles"]
    if plan is not None:
        parts.append(f"plan {plan.length:.1f} mm, {len(plan.triplets)} arcs, {plan.needle.describe()}")
    if tracks:
        parts.append(f"{len(tracks)} trial{'s' if len(tracks) != 1 else ''}")
    return " · ".join(parts)


def view_html(fig: Any, name: str = "view") -> str:
    """The self-contained HTML page of a viewer figure (plotly.js inlined, full window, no margins)."""
    html = fig.to_html(include_plotlyjs=True, include_mathjax=False, full_html=True, default_height="100vh",
                       config={"displaylogo": False, "responsive": True, "toImageButtonOptions": {"filename": name}})
    # The browser's default 8 px body margin would add scroll bars around a full-window plot.
    return html.replace("<head>", "<head><style>html, body { margin: 0; height: 100%; overflow: hidden; }</style>", 1)


#: Suffixes :func:`view` writes as the interactive HTML page (a file without a suffix is one too).
HTML_SUFFIXES = (".html", ".htm")


def image_suffixes() -> tuple[str, ...]:
    """Suffixes :func:`view` writes as a static figure (matplotlib's: ``.png``, ``.pdf``, ``.svg``, ...)."""
    from matplotlib.backend_bases import FigureCanvasBase

    return tuple(sorted("." + name for name in FigureCanvasBase.get_supported_filetypes()))


def check_view_file(out: str | os.PathLike, what: str = "out") -> str:
    """``"html"`` or ``"image"``: how :func:`view` writes ``out``; another suffix is an
    :class:`InvalidInputError` naming the suffixes it can write."""
    suffix = FilePath(out).suffix.lower()
    if suffix in HTML_SUFFIXES or not suffix:
        return "html"
    if suffix in image_suffixes():
        return "image"
    raise InvalidInputError(f"{what} {str(out)}: cannot write a view as {suffix}; write .html (the interactive 3D view) "
                            f"or a static figure: {', '.join(image_suffixes())}")


def view_image(plan_or_scene: Any, trials: Any = None, seed_path: Any = None, *, title: str | None = None, other_plans: bool = False) -> Any:
    """The static counterpart of :func:`view_figure`: a matplotlib figure of the same scene, seed,
    plan and trials (true tips solid, estimates dotted) in perspective, from the top and from the
    side (:func:`~needle_opt.app.plotting.scene_figure`). Returns a ``matplotlib.figure.Figure``."""
    from needle_opt.app.plotting import scene_figure

    _check_provenance(plan_or_scene, trials, seed_path, other_plans)
    scene, plan = _load_plan_or_scene(plan_or_scene)
    tracks = _tracks(trials)
    drawn: list[tuple[Any, str, str]] = []  # (path or points, legend label, role)
    if seed_path is not None:
        drawn.append((_as_path(seed_path, "seed_path"), "RRT seed", "seed"))
    if plan is not None:
        drawn.append((plan.path(DISPLAY_SPACING), f"plan ({plan.length:.1f} mm)", "plan"))
    for role, label in (("true", "true tip"), ("estimated", "estimated tip")):
        drawn += [(getattr(t, role), label, role) for t in tracks if getattr(t, role) is not None and len(getattr(t, role))]
    paths, labels, roles = (list(column) for column in zip(*drawn)) if drawn else ([], [], [])
    return scene_figure(scene, title or _title(scene, plan, tracks), paths, labels, roles)


def view(plan_or_scene: Any, trials: Any = None, seed_path: Any = None, out: str | os.PathLike = "view.html", *, title: str | None = None,
         other_plans: bool = False) -> FilePath:
    """Write a self-contained interactive 3D view (HTML, plotly.js inlined; opens offline), or
    its static counterpart (:func:`view_image`) when ``out`` ends in an image suffix (``.png``, ``.pdf``, ``.svg``, ...).

    Parameters
    ----------
    plan_or_scene : Plan, Scene, or str / path-like
        What to show: a :class:`~needle_opt.plan.Plan` (drawn as a tube of the needle's radius in
        its own scene) or a :class:`~needle_opt.world.scene.Scene`, or a plan / scene TOML file.
    trials : sequence of Trial, Trial, str / path-like, optional
        Closed-loop trials (:class:`~needle_opt.loop.simulate.Trial` or anything with ``true_poses`` (N, 7)
        and ``estimated_poses`` (N, 7)), or a ``simulate`` CSV / output directory
        (:func:`load_trials`): their true and estimated tip trajectories.
    seed_path : Plan, Path, or plan file, optional
        The RRT seed the plan was smoothed from (a dashed line).
    out : str or path-like
        The file to write: ``.html`` (or no suffix) for the interactive view, an image suffix
        (:func:`image_suffixes`) for the static figure; another suffix is an :class:`InvalidInputError`.
    title : str, optional
        Figure title (default: scene, plan and trial facts).
    other_plans : bool
        Draw trials recorded with another plan (or in another scene), or a seed plan of another
        insertion, instead of refusing them (see :func:`provenance_conflicts`).

    Returns
    -------
    pathlib.Path
        The written file.
    """
    out = FilePath(out)
    kind = check_view_file(out)
    try:
        if kind == "image":
            import matplotlib.pyplot as plt

            fig = view_image(plan_or_scene, trials, seed_path, title=title, other_plans=other_plans)
            out.parent.mkdir(parents=True, exist_ok=True)
            try:
                fig.savefig(out, dpi=130)
            finally:
                plt.close(fig)
            return out
        fig = view_figure(plan_or_scene, trials, seed_path, title=title, other_plans=other_plans)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(view_html(fig, out.stem), encoding="utf-8")
    except OSError as exc:
        raise InvalidInputError(f"cannot write view {str(out)!r}: {exc.strerror or exc}") from None
    return out
