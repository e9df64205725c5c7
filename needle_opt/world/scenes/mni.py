"""A deep-brain-stimulation scene segmented from a real brain: the ICBM152 2009a MNI template.

nilearn ships the template's T1 and grey/white-matter probability maps (1 mm, MNI space, already
brain-extracted) inside its wheel, so the scene builds offline. World coordinates are MNI
millimetres (RAS: x to the right, y anterior, z superior). The licence notice of the template is
in ``ICBM152_2009_LICENSE.txt`` beside this module; derived label maps carry it.

Segmentation (all thresholds on the template's probabilities, 1 mm voxels)
-------------------------------------------------------------------------
brain
    T1 > 0.02 (the template is brain-extracted), closed with three 6-connected iterations and
    hole-filled: the intracranial brain volume including ventricles and sulci.
CSF
    brain and ``p(GM) + p(WM) < 0.5`` (the template has no CSF map; inside the brain what is
    neither grey nor white matter is CSF).
lateral ventricles (label 1)
    the 6-connected CSF component containing the least-tissue voxel near MNI (−10, 5, 15) mm.
third ventricle (label 2)
    midline voxels (|x| <= 4 mm, −30 < y < 8, −15 < z < 15 mm) with ``p(GM) + p(WM) < 0.8``
    (the slit is 2–4 voxels wide and partial-volumed, hence the looser threshold), 6-connected to
    the least-tissue voxel near (0, −10, 0) mm, minus the lateral ventricles.
extra-ventricular CSF (label 3)
    the remaining CSF: sulci, fissures and cisterns (the sulcal CSF an approach must not cross,
    and where the cortical vessels run).
outside brain (label 4)
    everything outside the closed brain mask. The workspace is a box around the approach inside
    the image; the brain surface is the real boundary, enforced as this obstacle.

Entry and target
----------------
The target is the subthalamic nucleus at MNI (±12, −13, −5) mm. The entry zone is a 4 mm sphere
7 mm below the frontal brain surface near Kocher's point (2.5–3 cm from the midline, in front of
the coronal suture: nominal column x = ∓27, y = +15 mm), moved within ±6 mm to the candidate
with the largest clearance from sulcal CSF and the brain surface — a gyral crown, as a surgeon
picks the burr hole. The first millimetres through the burr hole, dura and cortex are the straight
guide-tube part of a DBS insertion and are not planned.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from needle_opt._files import optional_import
from needle_opt.errors import ScenarioError
from needle_opt.world.shapes.grid import cache_dir, file_sha256

__all__ = ["MNISegmentation", "mni_segmentation", "mni_dbs_scene", "LABELS", "TARGETS", "template_files", "write_mni_scene"]

#: Label values of the segmentation and the obstacle names used in the scene.
LABELS = {"lateral ventricles": 1, "third ventricle": 2, "extra-ventricular CSF (sulci, cisterns)": 3, "outside brain": 4}
#: Subthalamic nucleus targets, MNI mm.
TARGETS = {"left": (-12.0, -13.0, -5.0), "right": (12.0, -13.0, -5.0)}
#: Nominal Kocher's-point column (x, y) of each side, MNI mm.
KOCHER = {"left": (-27.0, 15.0), "right": (27.0, 15.0)}
#: Workspace of each side, MNI mm: a box around the approach inside the image.
WORKSPACES = {"left": ((-50.0, -32.0, -16.0), (6.0, 36.0, 74.0)), "right": ((-6.0, -32.0, -16.0), (50.0, 36.0, 74.0))}
ENTRY_DEPTH_MM = 7.0
ENTRY_RADIUS_MM = 4.0
#: Margin of label map around the workspace (mm): the distance grids need room outside it.
FILE_MARGIN_MM = 6.0
_SEGMENTATION_VERSION = 1
#: Version of the written scene file (2: with the RAS axis labels); part of the scene cache key.
_SCENE_FILE_VERSION = 2


def template_files() -> dict[str, FilePath]:
    """Paths of the ICBM152 2009a T1 / GM / WM maps inside the installed nilearn."""
    nilearn = optional_import("nilearn", "the MNI scene")
    data = FilePath(nilearn.__file__).parent / "datasets" / "data"
    files = {k: data / f"mni_icbm152_{k}_tal_nlin_sym_09a_converted.nii.gz" for k in ("t1", "gm", "wm")}
    missing = [str(f) for f in files.values() if not f.exists()]
    if missing:
        raise ScenarioError(f"this nilearn ({nilearn.__version__}) does not ship the ICBM152 2009a maps: {missing[0]}")
    return files


@dataclass(frozen=True)
class MNISegmentation:
    """The labelled template.

    Attributes
    ----------
    labels : ndarray of int16, shape (197, 233, 189)
        Label per voxel (see :data:`LABELS`; 0 = brain tissue).
    affine : ndarray, shape (4, 4)
        Voxel → MNI mm.
    t1 : ndarray of float32
        The T1 template scaled to [0, 1] (for figures).
    volumes_ml : dict of str to float
        Volume of each structure, ml (1 voxel = 1 mm³), plus "brain (GM+WM probability)".
    sha256 : str
        Hash of the template files and the segmentation version.
    """

    labels: np.ndarray
    affine: np.ndarray
    t1: np.ndarray
    volumes_ml: dict[str, float]
    sha256: str

    def to_index(self, point: Any) -> tuple[int, int, int]:
        """Nearest voxel index of an MNI point (mm)."""
        ijk = np.linalg.solve(self.affine[:3, :3], np.asarray(point, float) - self.affine[:3, 3])
        return tuple(int(v) for v in np.round(ijk))


_SEGMENTATION: dict[str, MNISegmentation] = {}


def mni_segmentation() -> MNISegmentation:
    """Segment the template (see the module docstring); memoised per process (~3 s the first time)."""
    nibabel = optional_import("nibabel", "the MNI scene")
    from scipy import ndimage

    files = template_files()
    key = hashlib.sha256(("|".join(file_sha256(f) for f in files.values()) + f"|{_SEGMENTATION_VERSION}").encode()).hexdigest()
    if key in _SEGMENTATION:
        return _SEGMENTATION[key]
    images = {k: nibabel.load(str(f)) for k, f in files.items()}
    affine = images["t1"].affine
    t1, gm, wm = (np.asarray(images[k].dataobj, dtype=np.float32) / 255.0 for k in ("t1", "gm", "wm"))
    tissue = gm + wm
    xyz = np.indices(t1.shape, dtype=np.float32).transpose(1, 2, 3, 0) @ affine[:3, :3].T.astype(np.float32) + affine[:3, 3].astype(np.float32)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    six = ndimage.generate_binary_structure(3, 1)
    brain = ndimage.binary_fill_holes(ndimage.binary_closing(t1 > 0.02, six, iterations=3))
    csf = brain & (tissue < 0.5)

    def seeded(mask: np.ndarray, box: np.ndarray) -> np.ndarray:
        seed = np.unravel_index(np.argmin(np.where(box & mask, tissue, np.inf)), mask.shape)
        components, _ = ndimage.label(mask, six)
        return components == components[seed]

    lateral = seeded(csf, (np.abs(x + 10) < 6) & (np.abs(y - 5) < 8) & (np.abs(z - 15) < 6))
    midline = brain & (tissue < 0.8) & (np.abs(x) <= 4) & (y > -30) & (y < 8) & (z > -15) & (z < 15) & ~lateral
    third = seeded(midline, (np.abs(x) <= 2) & (np.abs(y + 10) < 5) & (np.abs(z) < 5))
    labels = np.zeros(t1.shape, dtype=np.int16)
    labels[csf & ~lateral & ~third] = LABELS["extra-ventricular CSF (sulci, cisterns)"]
    labels[lateral] = LABELS["lateral ventricles"]
    labels[third] = LABELS["third ventricle"]
    labels[~brain] = LABELS["outside brain"]
    voxel_ml = abs(float(np.linalg.det(affine[:3, :3]))) / 1000.0
    volumes = {name: float((labels == value).sum()) * voxel_ml for name, value in LABELS.items() if name != "outside brain"}
    volumes["brain (closed mask)"] = float(brain.sum()) * voxel_ml
    volumes["grey matter (probability sum)"] = float(gm.sum()) * voxel_ml
    volumes["white matter (probability sum)"] = float(wm.sum()) * voxel_ml
    seg = MNISegmentation(labels, affine, t1, volumes, key)
    _SEGMENTATION.clear()
    _SEGMENTATION[key] = seg
    return seg


def _entry_center(seg: MNISegmentation, side: str, target: np.ndarray) -> np.ndarray:
    """Entry-zone centre: ``ENTRY_DEPTH_MM`` below the surface near Kocher's point, on a gyral crown."""
    from scipy import ndimage

    free = seg.labels == 0
    # clearance of every voxel from CSF and the outside (mm, voxel centres)
    clearance = ndimage.distance_transform_edt(free, sampling=np.linalg.norm(seg.affine[:3, :3], axis=0))
    best, best_score = None, -np.inf
    kx, ky = KOCHER[side]
    for dx in np.arange(-6.0, 6.1, 2.0):
        for dy in np.arange(-6.0, 6.1, 2.0):
            i, j, _ = seg.to_index((kx + dx, ky + dy, 0.0))
            column = np.flatnonzero(seg.labels[i, j, :] != LABELS["outside brain"])
            if column.size == 0:
                continue
            top = seg.affine[:3, :3] @ np.array([i, j, column.max()]) + seg.affine[:3, 3]
            direction = (target - top) / np.linalg.norm(target - top)
            center = top + ENTRY_DEPTH_MM * direction
            # the zone's worst clearance: sample the sphere
            offsets = ENTRY_RADIUS_MM * np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
            score = min(float(clearance[seg.to_index(center + o)]) for o in offsets)
            if score > best_score:
                best, best_score = center, score
    if best is None:  # pragma: no cover - the template has a frontal surface
        raise ScenarioError("no frontal brain surface found near Kocher's point")
    return np.round(best, 2)


def write_mni_scene(side: str = "left", directory: str | os.PathLike[str] | None = None) -> FilePath:
    """Write the side's label map (cropped to the workspace), its licence notice and ``scene.toml``
    into ``directory`` (default: the cache, under the segmentation's hash); returns the TOML path."""
    nibabel = optional_import("nibabel", "the MNI scene")

    if side not in TARGETS:
        raise ScenarioError(f"side must be 'left' or 'right', got {side!r}")
    files = template_files()
    key = hashlib.sha256(("|".join(file_sha256(f) for f in files.values()) + f"|{_SEGMENTATION_VERSION}|{WORKSPACES[side]}|{_SCENE_FILE_VERSION}").encode()).hexdigest()
    out = FilePath(directory) if directory is not None else cache_dir() / f"mni-{key[:16]}"
    toml_file = out / f"mni_dbs_{side}.toml"
    label_file = out / f"mni_dbs_{side}_labels.nii.gz"
    if toml_file.exists() and label_file.exists() and directory is None:
        return toml_file  # the cache: built before from the same template files
    seg = mni_segmentation()
    out.mkdir(parents=True, exist_ok=True)
    lower, upper = (np.array(v) for v in WORKSPACES[side])
    lo = np.maximum(np.array(seg.to_index(lower - FILE_MARGIN_MM)), 0)
    hi = np.minimum(np.array(seg.to_index(upper + FILE_MARGIN_MM)) + 1, seg.labels.shape)
    crop = seg.labels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    affine = seg.affine.copy()
    affine[:3, 3] = seg.affine[:3, :3] @ lo + seg.affine[:3, 3]
    if not label_file.exists() or directory is not None:
        image = nibabel.Nifti1Image(np.ascontiguousarray(crop), affine)
        image.header.set_xyzt_units("mm")
        tmp = out / f".{label_file.name}.{os.getpid()}.tmp.nii.gz"
        nibabel.save(image, str(tmp))
        os.replace(tmp, label_file)
    notice = resources.files("needle_opt").joinpath("world/scenes/ICBM152_2009_LICENSE.txt").read_text(encoding="utf-8")
    (out / "ICBM152_2009_LICENSE.txt").write_text(notice, encoding="utf-8")
    target = np.array(TARGETS[side])
    center = _entry_center(seg, side, target)
    lines = [
        "# needle-opt scene: DBS to the subthalamic nucleus in the ICBM152 2009a MNI template (MNI mm, RAS).",
        "# Segmented by needle_opt.world.scenes.mni (see its docstring); template licence: ICBM152_2009_LICENSE.txt.",
        f'name = "mni-dbs-{side}"',
        'axes = ["x: left → right", "y: posterior → anterior", "z: inferior → superior"]',
        f"target = {target.tolist()}",
        "",
        "[workspace]",
        f"lower = {lower.tolist()}",
        f"upper = {upper.tolist()}",
        "",
        "[entry_zone]",
        'type = "sphere"',
        f"center = {center.tolist()}",
        f"radius = {ENTRY_RADIUS_MM}",
        "",
        "[target_region]",
        f"lower = {(target - 2.0).tolist()}",
        f"upper = {(target + 2.0).tolist()}",
    ]
    for name, value in LABELS.items():
        lines += ["", "[[obstacles]]", f'name = "{name}"', 'type = "labelmap"', f'file = "{label_file.name}"', f"labels = [{value}]"]
    toml_file.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return toml_file


def mni_dbs_scene(side: str = "left", directory: str | os.PathLike[str] | None = None):
    """The MNI DBS scene of ``side`` ("left" or "right"): built once, then loaded from the cache.

    Needs the ``anatomy`` extra (nibabel, nilearn). See the module docstring for the segmentation.
    """
    from needle_opt.world.shapes import labelmap  # noqa: F401  (registers the kind)
    from needle_opt.world.scene import load_scene

    return load_scene(write_mni_scene(side, directory))
