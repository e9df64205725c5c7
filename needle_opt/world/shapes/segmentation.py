"""3D Slicer segmentations (``.seg.nrrd``) as obstacles: the named segments of a Slicer file.

A Slicer segmentation is an NRRD image whose header lists its segments: ``SegmentN_Name``,
``SegmentN_LabelValue`` (the voxel value of segment N) and ``SegmentN_Layer`` (which 3D layer
of a 4D file holds it: segments that overlap are stored in different layers). World coordinates
follow the header's ``space`` (``left-posterior-superior``/``LPS`` as Slicer writes, or
``right-anterior-superior``/``RAS``), ``space directions`` (one column of the voxel-to-space
matrix per spatial axis, any orthogonal direction matrix) and ``space origin``. needle-opt scenes
are in RAS millimetres, so an LPS file is turned into RAS by negating x and y.

:class:`Segmentation` is a :class:`~needle_opt.world.shapes.labelmap.LabelMap` (same distance grid, same
error bound ``distance_error``) whose voxels are chosen by segment name instead of label value::

    [[obstacles]]
    type = "segmentation"
    file = "brain.seg.nrrd"
    segments = ["caudate", "ventricle"]

Files written by Slicer before segments had label values (one binary layer per segment) are read
as value 1 in layer N.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any, ClassVar

import numpy as np

from needle_opt._files import file_state, optional_import
from needle_opt.errors import ScenarioError
from needle_opt.world.shapes.grid import file_sha256
from needle_opt.world.shapes.labelmap import LabelMap, check_affine
from needle_opt.world.shapes.primitives import check_name

__all__ = ["Segmentation", "SlicerSegment", "SlicerSegmentation", "read_segmentation", "LPS_TO_RAS"]

#: LPS → RAS (and back): negate x and y.
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0])

_SPACES = {
    "left-posterior-superior": "LPS",
    "lps": "LPS",
    "right-anterior-superior": "RAS",
    "ras": "RAS",
}


@dataclass(frozen=True)
class SlicerSegment:
    """One segment of a Slicer segmentation: its ``name``, ``label_value`` and ``layer``."""

    name: str
    label_value: int
    layer: int
    segment_id: str = ""


@dataclass(frozen=True, eq=False)
class SlicerSegmentation:
    """What a ``.seg.nrrd`` holds.

    Attributes
    ----------
    layers : ndarray of int, shape (L, nx, ny, nz)
        Voxel values of each layer (L = 1 for a 3D file).
    affine : ndarray, shape (4, 4)
        Voxel index ``(i, j, k, 1)`` → RAS mm (converted from the file's ``space``).
    space : {"LPS", "RAS"}
        The file's own space.
    segments : tuple of SlicerSegment
    sha256 : str
        Hex sha256 of the file's bytes.
    """

    layers: np.ndarray
    affine: np.ndarray
    space: str
    segments: tuple[SlicerSegment, ...]
    sha256: str

    def segment(self, name: str, where: str) -> SlicerSegment:
        """The segment called ``name`` (exact match), or :class:`ScenarioError` listing the names."""
        for s in self.segments:
            if s.name == name:
                return s
        names = ", ".join(repr(s.name) for s in self.segments) or "none"
        raise ScenarioError(f"{where}: no segment named {name!r} (segments: {names})")

    def mask(self, names: tuple[str, ...], where: str) -> np.ndarray:
        """Union of the voxels of the named segments, bool (nx, ny, nz)."""
        mask = np.zeros(self.layers.shape[1:], dtype=bool)
        for name in names:
            s = self.segment(name, where)
            if not 0 <= s.layer < len(self.layers):
                raise ScenarioError(f"{where}: segment {name!r} is in layer {s.layer}, but the file has {len(self.layers)} layer(s)")
            mask |= self.layers[s.layer] == s.label_value
        return mask


def _header_int(header: dict, key: str, default: int, where: str) -> int:
    if key not in header:
        return default
    try:
        return int(str(header[key]).strip())
    except ValueError:
        raise ScenarioError(f"{where}: header field {key} must be an integer, got {header[key]!r:.80}") from None


_CACHE: dict[tuple, SlicerSegmentation] = {}


def read_segmentation(file: str | os.PathLike) -> SlicerSegmentation:
    """Read a Slicer segmentation (``.seg.nrrd``; needs ``pynrrd``); memoised per file state.

    Raises
    ------
    ScenarioError
        For an unreadable file, a missing or unknown ``space``, missing ``space directions`` /
        ``space origin``, a sheared voxel grid, or non-integer voxel values; the message names the
        file and the field.
    """
    path = FilePath(file).expanduser().resolve()
    key = file_state(path, "segmentation")
    if key in _CACHE:
        return _CACHE[key]
    nrrd = optional_import("nrrd", "Slicer segmentations")
    where = f"segmentation {str(path)!r}"
    try:
        data, header = nrrd.read(str(path))
    except Exception as exc:  # pynrrd raises several types for a bad file
        raise ScenarioError(f"cannot read {where} as NRRD: {exc}") from None
    space_name = str(header.get("space", "")).strip().lower()
    if space_name not in _SPACES:
        raise ScenarioError(f"{where}: header field space must be one of {', '.join(sorted(set(_SPACES)))}, got {header.get('space')!r}")
    space = _SPACES[space_name]
    if "space directions" not in header or "space origin" not in header:
        missing = "space directions" if "space directions" not in header else "space origin"
        raise ScenarioError(f"{where}: header field {missing!r} is missing")
    directions = np.asarray(header["space directions"], dtype=float)
    spatial = np.all(np.isfinite(directions), axis=1)  # 'none' rows (the layer axis) read as NaN
    if data.ndim not in (3, 4) or int(spatial.sum()) != 3:
        raise ScenarioError(f"{where}: expected a 3D image or a 4D image of layers with 3 spatial axes, got shape {data.shape} and space directions {directions.tolist()}")
    if data.ndim == 4:
        layer_axis = int(np.flatnonzero(~spatial)[0])
        data = np.moveaxis(data, layer_axis, 0)
    else:
        data = data[None]
    if data.dtype.kind == "f":
        if not np.all(np.isfinite(data)) or not np.all(data == np.round(data)):
            raise ScenarioError(f"{where}: voxels must hold integer label values")
    elif data.dtype.kind not in "iub":
        raise ScenarioError(f"{where}: voxels must hold integer label values, got dtype {data.dtype}")
    origin = np.asarray(header["space origin"], dtype=float).reshape(-1)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise ScenarioError(f"{where}: header field 'space origin' must be 3 finite numbers, got {header['space origin']!r}")
    affine = np.eye(4)
    affine[:3, :3] = directions[spatial].T  # NRRD lists one vector per axis: the matrix's columns
    affine[:3, 3] = origin
    if space == "LPS":
        affine[:3] = LPS_TO_RAS @ affine[:3]
    affine = check_affine(affine, where)
    numbers = sorted({int(m.group(1)) for k in header for m in [re.fullmatch(r"Segment(\d+)_Name", str(k))] if m})
    segments = []
    for n in numbers:
        name = check_name(f"{where} Segment{n}_Name", str(header[f"Segment{n}_Name"]))
        layer_default = n if len(data) > 1 else 0  # one binary layer per segment in old files
        segments.append(SlicerSegment(name, _header_int(header, f"Segment{n}_LabelValue", 1, where), _header_int(header, f"Segment{n}_Layer", layer_default, where),
                                      str(header.get(f"Segment{n}_ID", ""))))
    result = SlicerSegmentation(np.asarray(data).astype(np.int64), affine, space, tuple(segments), file_sha256(path))
    _CACHE.clear()  # keep one file: segmentations are large and a scene reuses one
    _CACHE[key] = result
    return result


def _segments_tuple(where: str, segments: Any) -> tuple[str, ...]:
    if isinstance(segments, str):
        segments = [segments]
    if not isinstance(segments, (list, tuple)) or not segments:
        raise ScenarioError(f"{where} segments must be a non-empty list of segment names, got {segments!r:.80}")
    for s in segments:
        if not isinstance(s, str) or not s:
            raise ScenarioError(f"{where} segments must be segment names (non-empty strings), got {s!r:.80}")
    return tuple(dict.fromkeys(segments))


@dataclass(frozen=True, eq=False)
class Segmentation(LabelMap):
    """The named segments of a 3D Slicer segmentation (``.seg.nrrd``), grown by ``dilate_mm`` (mm).

    Parameters
    ----------
    file : path
        The ``.seg.nrrd`` file (LPS or RAS space, any orthogonal direction matrix; world = RAS mm).
    segments : sequence of str
        Segment names (``SegmentN_Name``) that make up the obstacle.
    dilate_mm : float
        Safety growth of the structure, mm (>= 0).
    name : str
        Label for reports (default: the segment names joined by " + ").

    Notes
    -----
    Distances, their bound ``distance_error`` and the surface are those of
    :class:`~needle_opt.world.shapes.labelmap.LabelMap`; ``labels`` holds the segments' label values.
    """

    labels: tuple[int, ...] = field(default=(), init=False)
    segments: tuple[str, ...] = ()
    kind: ClassVar[str] = "segmentation"
    required_keys: ClassVar[frozenset[str]] = frozenset({"file", "segments"})
    optional_keys: ClassVar[frozenset[str]] = frozenset({"dilate_mm"})

    def __post_init__(self) -> None:
        where, file = self._check_common()
        object.__setattr__(self, "segments", _segments_tuple(where, self.segments))
        seg = read_segmentation(file)
        chosen = [seg.segment(s, f"segmentation {str(file)!r}") for s in self.segments]
        object.__setattr__(self, "labels", tuple(sorted({s.label_value for s in chosen})))
        if not self.name:
            object.__setattr__(self, "name", " + ".join(self.segments))
        mask = seg.mask(self.segments, f"segmentation {str(file)!r}")
        if not mask.any():
            raise ScenarioError(f"segmentation {str(file)!r}: segments {list(self.segments)} hold no voxel")
        voxels = tuple(sorted({(s.layer, s.label_value) for s in chosen}))
        object.__setattr__(self, "_voxels", voxels)
        self._set_grid(mask, seg.affine, seg.sha256, {"segments": voxels})

    def _selection(self) -> dict[str, Any]:
        return {"segments": list(self.segments)}

    def content(self) -> dict[str, Any]:
        # what the voxels are, not what they are called: renaming a segment keeps the digest
        return {"type": self.kind, "sha256": self.sha256, "segments": [list(v) for v in self._voxels], "dilate_mm": self.dilate_mm}
