"""3D Slicer in and out: scenes from a segmentation and markups, plans out as markups and models.

In
    :func:`read_markups` reads the control points of a Slicer markups file (``.mrk.json``, schema
    v1.0.x; positions in the file's ``coordinateSystem``, LPS or RAS, ``coordinateUnits`` mm or
    um) as RAS mm by label. :func:`scene_from_slicer` makes a scene of named segments of a
    ``.seg.nrrd`` (:class:`~needle_opt.world.shapes.segmentation.Segmentation` obstacles, one per segment),
    an entry zone around one markup and a target at another; the workspace is the image's extent.
Out
    :func:`export_slicer` writes a plan for Slicer: the needle path as a Markups Curve
    (``plan.mrk.json``, control points at most ``spacing`` mm apart along the exact arcs), entry
    and target as a Markups Fiducial (``entry_target.mrk.json``), one surface model per obstacle
    (``models/NN_name.vtk``) and the needle as a tube model (``needle.vtk``).

Coordinates: needle-opt scenes are RAS millimetres. Every file written here is in **LPS** (x and
y negated), as Slicer itself writes them: markups say ``"coordinateSystem": "LPS"`` and every model
file carries ``SPACE=LPS`` in its header, which Slicer reads (and LPS is what it assumes for a
model file that says nothing).
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from needle_opt._files import read_text_file
from needle_opt.errors import InvalidInputError, ScenarioError
from needle_opt.plan import Plan
from needle_opt.world.scene import Scene
from needle_opt.world.shapes.primitives import Box, Sphere
from needle_opt.world.shapes.segmentation import LPS_TO_RAS, Segmentation, read_segmentation

__all__ = ["read_markups", "scene_from_slicer", "export_slicer", "markups_curve", "markups_fiducials", "write_vtk_polydata", "MARKUPS_SCHEMA"]

#: The markups schema the exported files follow.
MARKUPS_SCHEMA = "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#"
_UNITS = {"mm": 1.0, "um": 1e-3}


def _ras(points: np.ndarray) -> np.ndarray:
    """LPS ↔ RAS (the same map both ways: negate x and y), points (N, 3)."""
    return np.asarray(points, dtype=float) @ LPS_TO_RAS


def read_markups(file: str | os.PathLike) -> dict[str, np.ndarray]:
    """Control points of a Slicer markups file by label, as RAS mm.

    Every markup of the file counts (fiducial lists, curves, ...); points whose ``positionStatus``
    is ``"undefined"`` are skipped.

    Returns
    -------
    dict of str to ndarray (3,)

    Raises
    ------
    ScenarioError
        Not JSON, no ``markups`` list, an unknown ``coordinateSystem`` or ``coordinateUnits``, a
        position that is not 3 finite numbers, or a label used twice (naming the file and field).
    """
    where = f"markups file {str(file)!r}"
    text = read_text_file(file, "markups file")
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ScenarioError(f"{where} is not JSON: {exc}") from None
    markups = data.get("markups") if isinstance(data, dict) else None
    if not isinstance(markups, list):
        raise ScenarioError(f"{where} has no 'markups' list (a Slicer .mrk.json file has one)")
    points: dict[str, np.ndarray] = {}
    for m, markup in enumerate(markups):
        if not isinstance(markup, dict):
            raise ScenarioError(f"{where}: markups[{m}] must be an object")
        system = markup.get("coordinateSystem", "LPS")
        if system not in ("LPS", "RAS"):
            raise ScenarioError(f"{where}: markups[{m}].coordinateSystem must be 'LPS' or 'RAS', got {system!r:.40}")
        units = markup.get("coordinateUnits", "mm")
        if isinstance(units, list) and units:
            units = units[0]
        if units not in _UNITS:
            raise ScenarioError(f"{where}: markups[{m}].coordinateUnits must be 'mm' or 'um', got {units!r:.40}")
        for c, point in enumerate(markup.get("controlPoints") or []):
            field = f"markups[{m}].controlPoints[{c}]"
            if not isinstance(point, dict):
                raise ScenarioError(f"{where}: {field} must be an object")
            if point.get("positionStatus", "defined") == "undefined":
                continue
            position = point.get("position")
            try:
                p = np.asarray(position, dtype=float)
            except (TypeError, ValueError):
                p = np.zeros(0)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise ScenarioError(f"{where}: {field}.position must be 3 finite numbers, got {position!r:.80}")
            label = str(point.get("label", ""))
            if label in points:
                raise ScenarioError(f"{where}: control point label {label!r} is used twice; entry and target must be unique")
            p = p * _UNITS[units]
            points[label] = _ras(p[None])[0] if system == "LPS" else p
    return points


def _point(points: dict[str, np.ndarray], label: str, option: str, where: str) -> np.ndarray:
    if label not in points:
        names = ", ".join(repr(k) for k in points) or "none"
        raise ScenarioError(f"{option} {label!r}: {where} has no control point with that label (labels: {names})")
    return points[label]


def image_box(affine: np.ndarray, shape: tuple[int, ...]) -> Box:
    """The world box (mm) holding every voxel cell of an image of ``shape`` (nx, ny, nz)."""
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)
    cells = -0.5 + corners * np.asarray(shape[:3], dtype=float)
    world = cells @ affine[:3, :3].T + affine[:3, 3]
    return Box(world.min(axis=0), world.max(axis=0), name="image")


def scene_from_slicer(
    segmentation: str | os.PathLike,
    obstacles: list[str],
    markups: str | os.PathLike,
    entry: str,
    target: str,
    entry_radius: float = 5.0,
    dilate_mm: float = 0.0,
    name: str | None = None,
) -> Scene:
    """A scene from a Slicer segmentation and markups (RAS mm).

    Parameters
    ----------
    segmentation : path
        The ``.seg.nrrd`` file.
    obstacles : list of str
        Segment names; each becomes one :class:`~needle_opt.world.shapes.segmentation.Segmentation` obstacle.
    markups : path
        A markups file holding the entry and target control points.
    entry, target : str
        Control-point labels of the entry point (centre of a spherical entry zone) and the target.
    entry_radius : float
        Radius of the entry zone, mm.
    dilate_mm : float
        Safety growth of every obstacle, mm.
    name : str, optional
        Scene name (default: the segmentation file's name without ``.seg.nrrd``).

    Returns
    -------
    Scene
        Workspace = the image's extent (beyond the image nothing is segmented).
    """
    if not obstacles:
        raise ScenarioError("obstacles: name at least one segment of the segmentation")
    seg = read_segmentation(segmentation)
    points = read_markups(markups)
    where = f"markups file {str(markups)!r}"
    entry_point = _point(points, entry, "--entry", where)
    target_point = _point(points, target, "--target", where)
    shapes = [Segmentation(file=segmentation, segments=(segment,), dilate_mm=dilate_mm, name=segment) for segment in obstacles]
    workspace = image_box(seg.affine, seg.layers.shape[1:])
    if name is None:
        name = re.sub(r"(\.seg)?\.nrrd$", "", FilePath(segmentation).name)
    return Scene(
        workspace=Box(workspace.lower, workspace.upper),
        obstacles=tuple(shapes),
        entry_zone=Sphere(entry_point, entry_radius, name="entry zone"),
        target=target_point,
        name=name,
        axes=("x: right (RAS)", "y: anterior (RAS)", "z: superior (RAS)"),
    )


# ------------------------------------------------------------------------------------------ out


def _markup(kind: str, name: str, labels: list[str], positions_ras: np.ndarray, color: list[float]) -> dict[str, Any]:
    lps = _ras(positions_ras)
    return {
        "type": kind,
        "name": name,
        "coordinateSystem": "LPS",
        "coordinateUnits": "mm",
        "locked": True,
        "labelFormat": "%N-%d",
        "controlPoints": [
            {"id": str(k + 1), "label": label, "position": [float(v) for v in p], "positionStatus": "defined", "locked": True, "visibility": True, "selected": True}
            for k, (label, p) in enumerate(zip(labels, lps))
        ],
        "display": {"visibility": True, "opacity": 1.0, "color": color, "selectedColor": color, "pointLabelsVisibility": kind == "Fiducial"},
    }


def markups_curve(plan: Plan, spacing: float = 1.0) -> dict[str, Any]:
    """The plan as a Slicer Markups Curve document (LPS), control points at most ``spacing`` mm
    apart along the exact arcs (every arc end included). The straight chord between neighbours
    leaves the arc by at most ``κmax·spacing²/8`` mm (0.005 mm for κmax = 1/25 1/mm and 1 mm)."""
    path = plan.path(spacing)
    labels = [f"s={s:.2f}mm" for s in path.arc_lengths]
    markup = _markup("Curve", "needle-opt plan", labels, path.positions, [1.0, 0.85, 0.1])
    return {"@schema": MARKUPS_SCHEMA, "markups": [markup]}


def markups_fiducials(plan: Plan) -> dict[str, Any]:
    """Entry and target of a plan as a Slicer Markups Fiducial document (LPS)."""
    positions = np.stack([plan.entry.position, plan.target])
    return {"@schema": MARKUPS_SCHEMA, "markups": [_markup("Fiducial", "needle-opt entry and target", ["entry", "target"], positions, [0.1, 0.8, 0.2])]}


def write_vtk_polydata(file: str | os.PathLike, vertices_ras: np.ndarray, faces: np.ndarray, title: str) -> FilePath:
    """A legacy ASCII VTK polygon model in LPS, ``SPACE=LPS`` in its header (how Slicer reads it)."""
    lps = _ras(vertices_ras)
    faces = np.asarray(faces, dtype=int)
    title = re.sub(r"[\r\n]", " ", title)[:200]
    lines = ["# vtk DataFile Version 3.0", f"{title} SPACE=LPS", "ASCII", "DATASET POLYDATA", f"POINTS {len(lps)} double"]
    lines += [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in lps]
    lines.append(f"POLYGONS {len(faces)} {4 * len(faces)}")
    lines += [f"3 {a} {b} {c}" for a, b, c in faces]
    out = FilePath(file)
    out.write_text("\n".join(lines) + "\n", encoding="ascii")
    return out


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_")[:60] or "obstacle"


def export_slicer(plan: Plan, out: str | os.PathLike, spacing: float = 1.0) -> list[FilePath]:
    """Write ``plan`` for 3D Slicer into folder ``out`` (see the module docstring).

    Parameters
    ----------
    plan : Plan
    out : path
        Output folder (created).
    spacing : float
        Largest arc length between curve control points, mm (0 < spacing <= 1 keeps the curve
        within the chord bound of :func:`markups_curve`).

    Returns
    -------
    list of pathlib.Path
        The files written: the curve, the fiducials, one model per obstacle (in scene order),
        the needle tube.
    """
    if not isinstance(plan, Plan):
        raise InvalidInputError(f"plan must be a needle_opt.Plan, got {type(plan).__name__}")
    if not (isinstance(spacing, (int, float)) and math.isfinite(spacing) and spacing > 0):
        raise InvalidInputError(f"spacing must be a positive number of mm, got {spacing!r}")
    from needle_opt.app.view import _tube

    folder = FilePath(out)
    (folder / "models").mkdir(parents=True, exist_ok=True)
    written = []
    for file, document in (("plan.mrk.json", markups_curve(plan, spacing)), ("entry_target.mrk.json", markups_fiducials(plan))):
        (folder / file).write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
        written.append(folder / file)
    for k, shape in enumerate(plan.scene.obstacles):
        vertices, faces = shape.surface_mesh()
        written.append(write_vtk_polydata(folder / "models" / f"{k:02d}_{_safe(shape.label)}.vtk", vertices, faces, f"needle-opt obstacle {shape.label} ({shape.kind})"))
    vertices, faces = _tube(plan.path(min(spacing, 0.5)), plan.needle.radius)
    written.append(write_vtk_polydata(folder / "needle.vtk", vertices, faces, f"needle-opt plan tube, radius {plan.needle.radius:g} mm"))
    return written
