"""Label-map obstacles: chosen labels of a NIfTI segmentation (3D Slicer, FreeSurfer, TotalSegmentator).

World coordinates are the image's RAS millimetres through its affine (``nibabel``'s best affine:
sform, else qform). The obstacle is the union of the labelled voxels, each a solid cell of the
voxel size centred on its voxel centre, optionally grown by ``dilate_mm``.

Signed distance and its bound
-----------------------------
scipy's exact Euclidean distance transform gives, at every voxel centre ``c``, the distance ``d``
to the nearest voxel centre of the other class (labelled ↔ unlabelled). The nearest surface lies
between that centre's cell face and its cell corner: ``d - δ <= |distance| <= d - η`` with
``η`` half the smallest voxel size and ``δ`` half the voxel diagonal. The node value uses the
midpoint (the *sub-voxel correction*) ``±(d - (δ + η)/2)``, so it is within ``(δ - η)/2`` of the
truth. Between nodes the trilinear interpolation of a 1-Lipschitz function adds at most the cell's
half diagonal ``δ'`` (of the distance grid, see :mod:`needle_opt.world.shapes.grid`). Hence

    ``|_sdf(p) - true signed distance(p)| <= distance_error = (δ - η)/2 + δ'``

(plus float32 rounding, < 1e-5 relative). The distance transform runs on the label map refined
``refine`` times along every axis (each voxel split into ``refine³`` equal sub-voxels of the same
label: the union of cells is unchanged), which divides the bound by ``refine``: for 1 mm voxels it
is 1.049 mm unrefined and 0.524 mm with the default ``refine = 2``. Verification subtracts it.
Dilation by ``r = dilate_mm`` subtracts ``r`` from the distance outside the grown structure (exact
there); inside it, where growth fills concavities, each node holds the midpoint of an interval
certain to contain the true depth (distance transforms to the nodes certainly and possibly
outside, see :func:`_dilated_values`), and ``distance_error`` grows by that interval's half-width.

The data beyond the image are unlabelled: a structure touching the image border ends there, so a
scene's workspace should stay inside the image.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any, ClassVar

import numpy as np

from needle_opt._validation import as_float
from needle_opt._files import file_state, optional_import
from needle_opt.errors import ScenarioError
from needle_opt.world.shapes.grid import DistanceGrid, cached_grid, file_sha256, grid_surface
from needle_opt.world.shapes.primitives import Shape, check_name

__all__ = ["LabelMap", "load_label_image", "check_affine", "labelmap_grid", "PAD_MM"]

#: Margin (mm) of distance grid kept around each structure; farther points get a bounding-box bound.
PAD_MM = 15.0
#: Largest number of refined distance-grid nodes per structure (larger structures refine less).
MAX_GRID_NODES = 12_000_000
#: Relative tolerance for orthogonal affine columns (scanners write rotations × voxel sizes).
_ORTHO_TOL = 1e-4
_MAX_REFINE = 2


def check_affine(affine: Any, where: str) -> np.ndarray:
    """The 4×4 voxel → world affine, validated: finite, non-singular, orthogonal columns.

    Raises
    ------
    ScenarioError
        Naming ``where`` (the file) and the offending property.
    """
    a = np.asarray(affine, dtype=float)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ScenarioError(f"{where}: the image affine must be a finite 4x4 matrix, got {np.array2string(a, precision=3)}")
    linear = a[:3, :3]
    sizes = np.linalg.norm(linear, axis=0)
    det = float(np.linalg.det(linear))
    if not np.all(sizes > 1e-6) or abs(det) <= 1e-9 * float(np.prod(sizes)):
        raise ScenarioError(f"{where}: the image affine is singular (voxel sizes {np.round(sizes, 6).tolist()} mm, det {det:.3g})")
    gram = (linear / sizes).T @ (linear / sizes)
    skew = float(np.max(np.abs(gram - np.eye(3))))
    if skew > _ORTHO_TOL:
        raise ScenarioError(f"{where}: the image affine shears the voxel grid (column cosine {skew:.3g}); resample the image to an orthogonal grid first")
    return a


_IMAGE_CACHE: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, str]] = {}
_INT64_MAX = np.iinfo(np.int64).max


def load_label_image(file: FilePath) -> tuple[np.ndarray, np.ndarray, str]:
    """``(labels (nx, ny, nz) int, affine (4, 4), sha256)`` of a NIfTI label map (memoised by the
    file's content hash: a file rewritten in place, even with the same size and time stamp, is read again)."""
    file_state(file, "label map")  # one-line error for a missing or unreadable file
    try:
        sha = file_sha256(file)
    except OSError as exc:
        raise ScenarioError(f"cannot read label map {str(file)!r}: {exc.strerror or exc}") from None
    key = (str(file), sha)
    if key in _IMAGE_CACHE:
        return _IMAGE_CACHE[key]
    nibabel = optional_import("nibabel", "label maps")
    try:
        image = nibabel.load(str(file))
        data = np.asanyarray(image.dataobj)
    except Exception as exc:  # nibabel raises many types for a bad file
        raise ScenarioError(f"cannot read label map {str(file)!r} as NIfTI: {' '.join(str(exc).split())[:200]}") from None
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ScenarioError(f"label map {str(file)!r} must be a 3D image, got shape {data.shape}")
    if data.dtype.kind == "f":
        if not np.all(np.isfinite(data)) or not np.all(data == np.round(data)):
            raise ScenarioError(f"label map {str(file)!r} must hold integer labels, got non-integer values")
        if data.size and float(np.abs(data).max()) > 2.0**53:
            raise ScenarioError(f"label map {str(file)!r} holds labels beyond 2^53, which floating-point voxels cannot store exactly")
    elif data.dtype.kind not in "iub":
        raise ScenarioError(f"label map {str(file)!r} must hold integer labels, got dtype {data.dtype}")
    elif data.dtype == np.uint64 and data.size and int(data.max()) > _INT64_MAX:
        raise ScenarioError(f"label map {str(file)!r} holds label {int(data.max())}, above the largest label needle-opt reads (2^63 - 1)")
    affine = check_affine(image.affine, f"label map {str(file)!r}")
    entry = (np.asarray(data).astype(np.int64), affine, sha)
    _IMAGE_CACHE.clear()  # keep one image: label maps are large and scenes reuse one file
    _IMAGE_CACHE[key] = entry
    return entry


def labelmap_grid(mask: np.ndarray, affine: np.ndarray, dilate_mm: float = 0.0, refine: int | None = None, pad_mm: float = PAD_MM) -> DistanceGrid:
    """Signed-distance grid of the union of the ``True`` voxels of ``mask`` (see the module docstring).

    Parameters
    ----------
    mask : ndarray of bool, shape (nx, ny, nz)
        Labelled voxels.
    affine : ndarray, shape (4, 4)
        Voxel index → world mm (validated by :func:`check_affine`).
    dilate_mm : float
        Growth of the structure, mm.
    refine : int, optional
        Sub-voxels per voxel and axis for the distance transform (default: 2 when the grid stays
        under :data:`MAX_GRID_NODES` nodes, else 1).
    pad_mm : float
        Grid margin around the structure, mm.
    """
    from scipy import ndimage

    idx = np.argwhere(mask)
    linear = affine[:3, :3]
    sizes = np.linalg.norm(linear, axis=0)
    pad = np.ceil((pad_mm + dilate_mm) / sizes).astype(int) + 1
    # beyond the image nothing is labelled: one unlabelled layer there is all the transform needs
    lo = np.maximum(idx.min(axis=0) - pad, -1)
    hi = np.minimum(idx.max(axis=0) + pad + 1, np.array(mask.shape) + 1)
    # crop window (may extend beyond the image: beyond the image is unlabelled)
    window = np.zeros(tuple(hi - lo), dtype=bool)
    src_lo = np.maximum(lo, 0)
    src_hi = np.minimum(hi, mask.shape)
    dst_lo = src_lo - lo
    window[tuple(slice(a, b) for a, b in zip(dst_lo, dst_lo + (src_hi - src_lo)))] = mask[tuple(slice(a, b) for a, b in zip(src_lo, src_hi))]
    if refine is None:
        refine = _MAX_REFINE
        while refine > 1 and window.size * refine**3 > MAX_GRID_NODES:
            refine -= 1
    if refine > 1:
        for axis in range(3):
            window = np.repeat(window, refine, axis=axis)
    sub = sizes / refine
    outside = ndimage.distance_transform_edt(~window, sampling=sub)
    inside = ndimage.distance_transform_edt(window, sampling=sub)
    delta = 0.5 * float(np.linalg.norm(sub))
    eta = 0.5 * float(sub.min())
    correction = 0.5 * (delta + eta)
    values = np.where(window, -(inside - correction), outside - correction)
    node_error = 0.5 * (delta - eta)
    if dilate_mm > 0.0:
        values, node_error = _dilated_values(values, node_error, dilate_mm, sub, delta)
    # refined node (a, b, c) of the window sits at voxel index lo - 1/2 + (a + 1/2) / refine
    shift = lo - 0.5 + 0.5 / refine
    grid_affine = np.eye(4)
    grid_affine[:3, :3] = linear / refine
    grid_affine[:3, 3] = affine[:3, :3] @ shift + affine[:3, 3]
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)
    cell_box = idx.min(axis=0) - 0.5 + corners * (idx.max(axis=0) - idx.min(axis=0) + 1.0)
    world = cell_box @ linear.T + affine[:3, 3]
    return DistanceGrid(values.astype(np.float32), grid_affine, node_error, world.min(axis=0) - dilate_mm, world.max(axis=0) + dilate_mm)


def _dilated_values(values: np.ndarray, error: float, r: float, sub: np.ndarray, delta: float) -> tuple[np.ndarray, float]:
    """Node values and their error bound for the structure grown by ``r`` mm (see below).

    ``values`` are the signed distances ``f`` to the structure ``O`` at the nodes, within
    ``error`` of the truth. The grown set is ``D = {p: sd_O(p) <= r}``. Outside ``D`` its signed
    distance is exactly ``sd_O - r``; inside, it is ``-dist(p, complement of D)``, deeper than
    ``sd_O - r`` wherever ``r`` fills a concavity, so ``f - r`` alone is no lower bound there. Each
    node gets an interval that holds the truth:

    * upper ``U = min(f + error - r, δ - EDT'(n))``: ``sd_D <= sd_O - r`` always, and the point of
      the complement nearest ``n`` has a node within ``δ`` (half the node cell's diagonal) where
      ``f > r - δ - error`` (``EDT'``: distance to the nearest such node);
    * lower ``L = f - error - r`` where ``f - error > r`` (certainly outside ``D``), else
      ``-EDT''(n)``, the distance to the nearest node certainly outside ``D`` (``f - error > r``).

    The value is the interval's midpoint and the error its largest half-width.
    """
    from scipy import ndimage

    certain_out = values - error > r
    maybe_out = values > r - delta - error
    edt_certain = ndimage.distance_transform_edt(~certain_out, sampling=sub) if certain_out.any() else np.full(values.shape, np.inf)
    edt_maybe = ndimage.distance_transform_edt(~maybe_out, sampling=sub) if maybe_out.any() else np.full(values.shape, np.inf)
    # the depth bound only applies at nodes inside D; one that may lie outside keeps f + error - r
    upper = np.where(values + error > r, values + error - r, np.minimum(values + error - r, delta - edt_maybe))
    lower = np.where(certain_out, values - error - r, -edt_certain)
    if not np.all(np.isfinite(lower)):
        # nothing certainly outside the grown structure in the window: no finite bound inside it
        raise ScenarioError(f"dilate_mm {r:g} grows the structure over its whole distance grid; use a smaller dilation")
    return 0.5 * (lower + upper), float(np.max(0.5 * (upper - lower)))


def _spot_check(grid: DistanceGrid, mask: np.ndarray, affine: np.ndarray, dilate_mm: float, samples: int = 128) -> str | None:
    """Why a cached grid contradicts the label map (the sign at sampled voxel centres), or None.

    A labelled voxel's centre lies at least half the smallest voxel size (plus the dilation) inside
    the obstacle. An unlabelled voxel whose neighbours within ``m_i = ceil(r / size_i)`` voxels
    along every axis are all unlabelled lies at least ``min_i (m_i + 1/2) size_i`` from the original
    structure (the affine is orthogonal), hence at least that minus ``r`` outside the grown one
    (growth can fill a gap, so an unlabelled voxel nearer the structure may well be inside). The
    grid's value at those centres must agree within its error bound.
    """
    sizes = np.linalg.norm(affine[:3, :3], axis=0)
    eta = 0.5 * float(sizes.min())
    slack = grid.max_error + 1e-6
    inside = np.argwhere(mask)
    pick = inside[np.linspace(0, len(inside) - 1, min(samples, len(inside))).astype(np.intp)]
    centres = pick @ affine[:3, :3].T + affine[:3, 3]
    worst = float(np.max(grid.value(centres) - (-eta - dilate_mm)))
    if worst > slack:
        return f"labelled voxels read {worst:.3g} mm outside where they must be inside"
    reach = np.ceil(dilate_mm / sizes - 1e-9).astype(np.intp)  # m_i
    clear = float(np.min((reach + 0.5) * sizes)) - dilate_mm  # >= eta
    lo, hi = np.maximum(inside.min(axis=0) - 2 - reach, 0), np.minimum(inside.max(axis=0) + 3 + reach, mask.shape)
    rng = np.random.default_rng(len(inside))
    probe = np.stack([rng.integers(a, b, 4 * samples) for a, b in zip(lo, hi)], axis=1)
    probe = probe[~mask[probe[:, 0], probe[:, 1], probe[:, 2]]]
    lo_n, hi_n = np.maximum(probe - reach, 0), probe + reach + 1
    isolated = np.fromiter((not mask[a[0]:b[0], a[1]:b[1], a[2]:b[2]].any() for a, b in zip(lo_n, hi_n)), dtype=bool, count=len(probe))
    probe = probe[isolated][:samples]
    if len(probe):
        centres = probe @ affine[:3, :3].T + affine[:3, 3]
        worst = float(np.max(clear - grid.value(centres)))
        if worst > slack:
            return f"unlabelled voxels read {worst:.3g} mm inside where they must be outside"
    return _exact_spot_check(grid, mask, affine, dilate_mm)


def _exact_spot_check(grid: DistanceGrid, mask: np.ndarray, affine: np.ndarray, dilate_mm: float, samples: int = 64) -> str | None:
    """Why a cached grid's node values contradict the exact signed distance of the labelled cells
    at sampled nodes, or None.

    The exact value at a node is the distance to the nearest cell of the other class (a box of the
    voxel size; beyond the image every cell is unlabelled), found among the cells of a window
    around the node large enough to hold it (cells outside lie farther than the node's value plus
    a margin, so a value the window cannot explain is wrong). Without dilation the node must be
    within ``node_error`` of it; with dilation ``r`` the grown distance is at most the original one
    minus ``r`` (``s`` is 1-Lipschitz) and equal to it where the original distance exceeds ``r``.
    Most nodes are drawn near the surface (|value| < 3 mm), where a shifted or moved grid shows.
    """
    values = grid.values
    linear = affine[:3, :3]
    sizes = np.linalg.norm(linear, axis=0)
    half = 0.5 * sizes
    to_voxel = np.linalg.inv(linear)
    margin = max(1.0, 2.0 * grid.node_error)
    # outside the grown structure the nodes keep the undilated transform's error (of the refined
    # sub-voxels), far tighter than the bound inside a dilated structure
    refine = max(1, int(round(float(sizes[0] / np.linalg.norm(grid.affine[:3, 0])))))
    sub = sizes / refine
    rounding = float(np.abs(values).max(initial=0.0)) * 2.0**-23
    outside_error = 0.5 * (0.5 * float(np.linalg.norm(sub)) - 0.5 * float(sub.min())) + rounding
    rng = np.random.default_rng(values.size)
    near = np.flatnonzero(np.abs(values.ravel()) < 3.0 + dilate_mm)
    picks = [rng.choice(near, min(samples * 3 // 4, near.size), replace=False)] if near.size else []
    picks.append(rng.integers(0, values.size, samples // 4))
    flat = np.unique(np.concatenate(picks))
    nodes = np.column_stack(np.unravel_index(flat, values.shape))
    node_values = values.ravel()[flat].astype(float)
    world = nodes @ grid.affine[:3, :3].T + grid.affine[:3, 3]
    voxel = (world - affine[:3, 3]) @ to_voxel.T  # fractional voxel index of every node
    shape = np.array(mask.shape)
    worst = 0.0
    for u, value in zip(voxel, node_values):
        reach = abs(value) + dilate_mm + margin
        w = np.ceil(reach / sizes + 1.5).astype(np.intp)
        if np.prod(2 * w + 2) > 200_000:
            continue  # a far node of a fine image: the cells near the surface tell more
        base = np.floor(u).astype(np.intp)
        lo, hi = base - w, base + w + 2
        # the window's cells, unlabelled beyond the image
        cells = np.zeros(tuple(hi - lo), dtype=bool)
        src_lo, src_hi = np.maximum(lo, 0), np.minimum(hi, shape)
        if np.all(src_hi > src_lo):
            dst = src_lo - lo
            cells[tuple(slice(a, a + (c - b)) for a, b, c in zip(dst, src_lo, src_hi))] = mask[tuple(slice(b, c) for b, c in zip(src_lo, src_hi))]
        centre = np.rint(u).astype(np.intp)
        inside = bool(np.all(centre >= 0) and np.all(centre < shape) and mask[tuple(centre)])
        other = np.argwhere(~cells if inside else cells) + lo
        if len(other):
            gap = np.maximum(np.abs(u - other) * sizes - half, 0.0)
            exact = float(np.sqrt(np.min(np.einsum("ij,ij->i", gap, gap))))
        else:
            exact = np.inf
        limit = float(np.min((w - 0.5) * sizes))  # any cell outside the window is at least this far
        tol = grid.node_error + 2e-4 * abs(value) + 1e-5 * (1.0 + abs(value))
        if exact > limit:  # the truth is beyond the window: farther than the value allows
            sdf_low = limit
            miss = (sdf_low - abs(value) - dilate_mm) if not dilate_mm or not inside else 0.0
            worst = max(worst, miss - tol)
            continue
        sdf = -exact if inside else exact
        if dilate_mm == 0.0:
            worst = max(worst, abs(value - sdf) - tol)
        else:
            worst = max(worst, value - (sdf - dilate_mm) - tol)  # growth only deepens
            tight = outside_error + 2e-4 * abs(value) + 1e-5 * (1.0 + abs(value))
            if sdf > dilate_mm + 2.0 * tight:
                worst = max(worst, abs(value - (sdf - dilate_mm)) - tight)
    if worst > 0.0:
        return f"grid nodes differ from the exact distance of the labelled cells by {worst:.3g} mm beyond their bound"
    return None


def _labels_tuple(where: str, labels: Any) -> tuple[int, ...]:
    if isinstance(labels, (int, np.integer)) and not isinstance(labels, bool):
        labels = [labels]
    if isinstance(labels, (str, bytes)) or not hasattr(labels, "__iter__"):
        raise ScenarioError(f"{where} labels must be a list of integers, got {labels!r:.80}")
    out = []
    for value in labels:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ScenarioError(f"{where} labels must be integers, got {value!r:.80}")
        if not -_INT64_MAX - 1 <= int(value) <= _INT64_MAX:
            raise ScenarioError(f"{where} label {int(value)} is outside the 64-bit range of label values")
        out.append(int(value))
    if not out:
        raise ScenarioError(f"{where} labels must not be empty")
    return tuple(sorted(set(out)))


@dataclass(frozen=True, eq=False)
class LabelMap(Shape):
    """The voxels of a NIfTI label map carrying any of ``labels``, grown by ``dilate_mm`` (mm).

    Parameters
    ----------
    file : path
        NIfTI file (``.nii`` / ``.nii.gz``); world coordinates through its affine (RAS, mm).
    labels : sequence of int
        Label values that make up the obstacle.
    dilate_mm : float
        Safety growth of the structure, mm (>= 0).
    name : str
        Label for reports.

    Notes
    -----
    ``distance_error`` (mm) bounds ``|_sdf - true|`` (see the module docstring); the grid is cached
    on disk by the file's content hash, the labels and the dilation.
    """

    file: FilePath
    labels: tuple[int, ...]
    dilate_mm: float = 0.0
    name: str = ""
    kind: ClassVar[str] = "labelmap"
    required_keys: ClassVar[frozenset[str]] = frozenset({"file", "labels"})
    optional_keys: ClassVar[frozenset[str]] = frozenset({"dilate_mm"})
    _grid: DistanceGrid = field(init=False, repr=False)

    def __post_init__(self) -> None:
        where, file = self._check_common()
        object.__setattr__(self, "labels", _labels_tuple(where, self.labels))
        data, affine, sha = load_label_image(file)
        mask = np.isin(data, self.labels)
        if not mask.any():
            present = np.unique(data)
            raise ScenarioError(f"label map {str(file)!r} has no voxel with labels {list(self.labels)} (labels present: {present[:20].tolist()})")
        self._set_grid(mask, affine, sha, {"labels": self.labels})

    def _check_common(self) -> tuple[str, FilePath]:
        """Validate ``name``, ``file`` and ``dilate_mm`` (the fields every image kind has); returns
        the kind's label for messages and the resolved file."""
        check_name(self.kind, self.name)
        where = f"{self.kind}{' ' + repr(self.name) if self.name else ''}"
        if not isinstance(self.file, (str, os.PathLike)):
            raise ScenarioError(f"{where} file must be a path, got {self.file!r:.80}")
        file = FilePath(self.file).expanduser().resolve()
        object.__setattr__(self, "file", file)
        object.__setattr__(self, "dilate_mm", as_float(f"{where} dilate_mm", self.dilate_mm, ScenarioError, nonnegative=True))
        return where, file

    def _selection(self) -> dict[str, Any]:
        """The TOML keys that choose the voxels (``labels`` here)."""
        return {"labels": list(self.labels)}

    def _set_grid(self, mask: np.ndarray, affine: np.ndarray, sha: str, selection: dict[str, Any]) -> None:
        """Build (or read from the cache) the distance grid of ``mask`` in the world frame of ``affine``;
        ``selection`` names which voxels of the file ``mask`` holds (part of the cache key)."""
        object.__setattr__(self, "_sha256", sha)
        key = {"kind": self.kind, "sha256": sha, **selection, "dilate_mm": self.dilate_mm, "pad": PAD_MM, "max_nodes": MAX_GRID_NODES}
        grid = cached_grid(key, lambda: labelmap_grid(mask, affine, self.dilate_mm), lambda g: _spot_check(g, mask, affine, self.dilate_mm))
        object.__setattr__(self, "_grid", grid)

    @property
    def grid(self) -> DistanceGrid:
        """The signed-distance grid (mm)."""
        return self._grid

    @property
    def distance_error(self) -> float:  # type: ignore[override]
        """Bound (mm) on ``|_sdf(p) - true signed distance(p)|`` (see the module docstring)."""
        return self._grid.max_error

    @property
    def sha256(self) -> str:
        """Hex sha256 of the image file's bytes."""
        return self._sha256

    def _sdf(self, p: np.ndarray) -> np.ndarray:
        return self._grid.value(p)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._grid.structure_lower.copy(), self._grid.structure_upper.copy()

    def casadi_distance(self, p: Any) -> Any:
        return self._grid.casadi_function()(p)

    def surface_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The zero level set of the distance grid (marching cubes), vertices (V, 3) mm, faces (F, 3)."""
        return grid_surface(self._grid)

    def to_dict(self, base_dir: FilePath | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {"type": self.kind, "file": _relative(self.file, base_dir), **self._selection()}
        if self.dilate_mm:
            d["dilate_mm"] = self.dilate_mm
        return {"name": self.name, **d} if self.name else d

    @classmethod
    def from_dict(cls, table: dict[str, Any], where: str, base_dir: FilePath | None = None) -> "LabelMap":
        kwargs = {k: v for k, v in table.items() if k != "type"}
        kwargs["file"] = _resolve(where, kwargs["file"], base_dir)
        return cls(**kwargs)

    def content(self) -> dict[str, Any]:
        return {"type": self.kind, "sha256": self._sha256, "labels": list(self.labels), "dilate_mm": self.dilate_mm}


def _relative(file: FilePath, base_dir: FilePath | None) -> str:
    if base_dir is None:
        return str(file)
    try:
        return os.path.relpath(file, FilePath(base_dir).resolve())
    except ValueError:  # another drive (Windows)
        return str(file)


def _resolve(where: str, file: Any, base_dir: FilePath | None) -> FilePath:
    if not isinstance(file, str) or not file:
        raise ScenarioError(f"{where} file must be a non-empty path string, got {file!r:.80}")
    path = FilePath(file).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = FilePath(base_dir) / path
    return path
