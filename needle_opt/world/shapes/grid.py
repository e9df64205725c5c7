"""Signed-distance grids: the shared engine of the image-based obstacle kinds (meshes, label maps).

A :class:`DistanceGrid` holds signed distances (mm, negative inside) sampled at the nodes of a
regular grid whose index coordinates map to world millimetres through a 4×4 affine. It answers
three kinds of question:

``value_and_bound(points)``
    Trilinear interpolation of the node values and, per point, the interpolation bound
    ``b(p) = Σ_i w_i |p - x_i|`` (``w_i`` the trilinear weights of the eight corners ``x_i``).
    Because a signed distance ``f`` is 1-Lipschitz, ``|Σ w_i f(x_i) - f(p)| <= b(p)``, and
    ``b(p) <= half_diagonal`` (the half diagonal of one cell, reached at the cell centre). With
    node values within ``node_error`` of the truth the interpolated value is within
    ``node_error + b(p)`` of it. Outside the grid the value is
    ``max(distance to the structure's bounding box, f(q) - |p - q|)`` with ``q`` the nearest grid
    point: both terms never exceed the truth by more than the grid's bound, so the value does not.
``casadi_function()``
    A C² tricubic B-spline through the node values (coefficients = values with a one-step
    ``1 - Δ/6`` prefilter per axis, which cancels the B-spline's own ``h²/6`` smoothing), wrapped
    in a ``never_inline`` CasADi Function so that it can be called on SX *and* MX expressions
    (CasADi's B-spline node has no SX evaluation of its own). Outside the spline's domain the
    distance grows by the distance to the domain (the optimisers only need it to be large there).
``save`` / :func:`cached_grid`
    Grids are built once per content and cached on disk (``$NEEDLE_OPT_CACHE``, default
    ``~/.cache/needle-opt``) under a content hash, so a reload costs a file read. A cache file is
    never trusted: it records the sha256 of its inputs (the key) and of its own arrays, and a load
    checks both, that every number is finite and that neighbouring nodes differ by no more than a
    signed distance can (1-Lipschitz: node spacing plus twice the node error); the obstacle kind
    adds a spot check against its own inputs (exact distances at sampled nodes for a mesh, the sign
    at sampled voxels for a label map). An entry that fails any of these (truncated, zero bytes,
    flipped bits, NaN or shifted values, another input's grid) is rebuilt, with one warning line.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any, Callable

import numpy as np

__all__ = ["DistanceGrid", "CacheEntryError", "cache_dir", "cached_grid", "file_sha256", "CACHE_VERSION"]

_log = logging.getLogger(__name__)

#: Bumped whenever the way grids are computed or stored changes (invalidates old cache entries).
CACHE_VERSION = 2
#: Largest grid a cache file may declare (nodes): a larger one is damage, not a grid.
MAX_CACHE_NODES = 200_000_000


class CacheEntryError(ValueError):
    """A grid cache file that fails its checks (the cache rebuilds it; never raised to users)."""
#: Largest number of spline coefficients per obstacle; finer grids are subsampled for CasADi.
MAX_SPLINE_NODES = 1_500_000
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)


def _spline_function(ca, knots: list, coefficients: np.ndarray):
    """The tricubic B-spline (index coordinates (3,) -> value) as a CasADi Function whose first and
    second derivatives are B-splines of lower degree, given through custom Jacobians.

    With unit knot spacing the derivative along an axis is the B-spline of one degree less on the
    inner knots whose coefficients are the differences of the coefficients along that axis (no
    factor), so the 3 gradient and 6 Hessian splines cost a few numpy differences. CasADi's own
    differentiation of a B-spline node recomputes its derivative tensors and took seconds per MNI
    grid (most of the smoother's NLP build there); the values are the same (a test compares them).
    """
    lookup = {"lookup_mode": ["exact"] * 3}  # uniform knots: O(1) lookup
    u, v = ca.MX.sym("u", 3), ca.MX.sym("v")

    def bspline(orders: tuple[int, int, int]):
        coef = coefficients
        for axis, order in enumerate(orders):
            for _ in range(order):
                coef = np.diff(coef, axis=axis)
        inner = [list(k[d : len(k) - d]) for k, d in zip(knots, orders)]
        # B-spline nodes in the MX graphs (no Function call per spline); a list converts to the
        # coefficient matrix ~3x faster than an array
        return ca.bspline(u, ca.DM(coef.ravel(order="F").tolist()), inner, [3 - d for d in orders], 1, lookup)

    value = bspline((0, 0, 0))
    if min(coefficients.shape) < 3:
        # too thin for second differences: CasADi differentiates the node itself
        return ca.Function("grid_spline", [u], [value], ["u"], ["v"], {"never_inline": True})
    first = [bspline(tuple(int(b == a) for b in range(3))) for a in range(3)]
    second = {(a, b): bspline(tuple(int(c == a) + int(c == b) for c in range(3))) for a in range(3) for b in range(a, 3)}
    jac = ca.MX.sym("jac_v_u", 1, 3)
    hessian = ca.vertcat(*[ca.horzcat(*[second[min(a, b), max(a, b)] for b in range(3)]) for a in range(3)])
    d2 = ca.Function("jac_jac_grid_spline", [u, v, jac], [hessian, ca.MX(3, 1)], ["u", "v", "jac_v_u"], ["jac_jac_v_u_u", "jac_jac_v_u_v"])
    d1 = ca.Function("jac_grid_spline", [u, v], [ca.horzcat(*first)], ["u", "v"], ["jac_v_u"], {"custom_jacobian": d2, "jac_penalty": 0})
    return ca.Function("grid_spline", [u], [value], ["u"], ["v"], {"custom_jacobian": d1, "jac_penalty": 0, "never_inline": True})


def cache_dir() -> FilePath:
    """The on-disk grid cache: ``$NEEDLE_OPT_CACHE`` or ``~/.cache/needle-opt`` (created on use)."""
    env = os.environ.get("NEEDLE_OPT_CACHE")
    return FilePath(env).expanduser() if env else FilePath.home() / ".cache" / "needle-opt"


def file_sha256(file: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes (the identity of an imaging file, independent of its path)."""
    digest = hashlib.sha256()
    with open(file, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass(frozen=True, eq=False)
class DistanceGrid:
    """Signed distances on a regular grid (see the module docstring).

    Attributes
    ----------
    values : ndarray, shape (nx, ny, nz)
        Signed distance at the nodes, mm (negative inside).
    affine : ndarray, shape (4, 4)
        Node index ``(i, j, k, 1)`` → world position (mm).
    node_error : float
        Bound on ``values - true distance`` at the nodes, mm.
    structure_lower, structure_upper : ndarray, shape (3,)
        World bounding box (mm) containing the whole structure (used outside the grid).
    """

    values: np.ndarray
    affine: np.ndarray
    node_error: float
    structure_lower: np.ndarray
    structure_upper: np.ndarray
    _cache: dict[str, Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", np.ascontiguousarray(self.values))
        object.__setattr__(self, "affine", np.asarray(self.affine, dtype=float))
        linear = self.affine[:3, :3]
        object.__setattr__(self, "_linear", linear)
        object.__setattr__(self, "_inverse", np.linalg.inv(linear))
        object.__setattr__(self, "_offset", self.affine[:3, 3].copy())
        object.__setattr__(self, "_upper_index", np.array(self.values.shape, dtype=float) - 1.0)
        object.__setattr__(self, "_max_base", np.maximum(np.array(self.values.shape) - 2, 0).astype(np.intp))
        object.__setattr__(self, "_flat_values", self.values.ravel())
        object.__setattr__(self, "_strides", np.array(self.values.strides, dtype=np.intp) // self.values.itemsize)

    @property
    def spacing(self) -> np.ndarray:
        """Node spacing along the three index axes, mm (3,)."""
        return np.linalg.norm(self._linear, axis=0)

    @property
    def half_diagonal(self) -> float:
        """Half the diagonal of one cell, mm: the largest trilinear interpolation bound."""
        return 0.5 * float(np.linalg.norm(self._linear.sum(axis=1)))

    @property
    def max_error(self) -> float:
        """Bound (mm) on ``value - true`` anywhere: ``node_error + half_diagonal``."""
        return self.node_error + self.half_diagonal

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box of the grid's nodes, mm."""
        corners = (_CORNERS * self._upper_index) @ self._linear.T + self._offset
        return corners.min(axis=0), corners.max(axis=0)

    def to_index(self, p: np.ndarray) -> np.ndarray:
        """Continuous index coordinates of world points (..., 3)."""
        return (p - self._offset) @ self._inverse.T

    # ------------------------------------------------------------------ numpy queries
    def value_and_bound(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated signed distance and its interpolation bound ``b(p)`` at points (..., 3), mm."""
        shape = p.shape[:-1]
        flat = p.reshape(-1, 3)
        u = self.to_index(flat)
        uc = np.clip(u, 0.0, self._upper_index)
        base = np.minimum(np.floor(uc), np.maximum(self._upper_index - 1.0, 0.0)).astype(np.intp)
        frac = uc - base
        v = self.values
        value = np.zeros(flat.shape[0])
        bound = np.zeros(flat.shape[0])
        for corner in _CORNERS:
            c = corner.astype(np.intp)
            w = np.prod(np.where(corner, frac, 1.0 - frac), axis=1)
            idx = np.minimum(base + c, np.array(v.shape) - 1)
            value += w * v[idx[:, 0], idx[:, 1], idx[:, 2]]
            bound += w * np.linalg.norm((corner - frac) @ self._linear.T, axis=1)
        outside = np.any(u != uc, axis=1)
        if np.any(outside):
            gap = np.linalg.norm((u[outside] - uc[outside]) @ self._linear.T, axis=1)
            q = flat[outside]
            box = np.linalg.norm(np.maximum(np.maximum(self.structure_lower - q, q - self.structure_upper), 0.0), axis=1)
            value[outside] = np.maximum(box, value[outside] - gap)
        return value.reshape(shape), bound.reshape(shape)

    def value(self, p: np.ndarray) -> np.ndarray:
        """Interpolated signed distance (mm) at points (..., 3) (within :attr:`max_error` of the
        truth inside the grid; a lower bound outside it). The planner's inner loop: no bound."""
        shape = p.shape[:-1]
        flat = p.reshape(-1, 3)
        u = (flat - self._offset) @ self._inverse.T
        uc = np.clip(u, 0.0, self._upper_index)
        base = np.minimum(uc.astype(np.intp), self._max_base)
        f = uc - base
        g = 1.0 - f
        v = self._flat_values
        sx, sy, sz = self._strides
        i = base @ self._strides
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        gx, gy, gz = g[:, 0], g[:, 1], g[:, 2]
        c00 = v[i] * gx + v[i + sx] * fx
        c10 = v[i + sy] * gx + v[i + sx + sy] * fx
        c01 = v[i + sz] * gx + v[i + sx + sz] * fx
        c11 = v[i + sy + sz] * gx + v[i + sx + sy + sz] * fx
        value = (c00 * gy + c10 * fy) * gz + (c01 * gy + c11 * fy) * fz
        outside = np.any(u != uc, axis=1)
        if outside.any():
            gap = np.linalg.norm((u[outside] - uc[outside]) @ self._linear.T, axis=1)
            q = flat[outside]
            box = np.linalg.norm(np.maximum(np.maximum(self.structure_lower - q, q - self.structure_upper), 0.0), axis=1)
            value[outside] = np.maximum(box, value[outside] - gap)
        return value.reshape(shape)

    # ------------------------------------------------------------------ CasADi
    def casadi_function(self):
        """CasADi Function ``p (3,) -> signed distance`` (C² B-spline; built once, then reused)."""
        if "casadi" not in self._cache:
            self._cache["casadi"] = self._build_casadi()
        return self._cache["casadi"]

    def _build_casadi(self):
        import casadi as ca

        values = self.values.astype(float)
        stride = 1
        while np.prod([(n - 1) // stride + 1 for n in values.shape]) > MAX_SPLINE_NODES:
            stride += 1
        values = values[::stride, ::stride, ::stride]
        coefficients = values.copy()
        for axis in range(3):
            # one step of the inverse of the B-spline's [1, 4, 1]/6 smoothing: c = f - Δf/6
            if values.shape[axis] >= 3:
                lap = np.zeros_like(coefficients)
                inner = [slice(None)] * 3
                inner[axis] = slice(1, -1)
                lo = [slice(None)] * 3
                lo[axis] = slice(0, -2)
                hi = [slice(None)] * 3
                hi[axis] = slice(2, None)
                lap[tuple(inner)] = coefficients[tuple(lo)] - 2.0 * coefficients[tuple(inner)] + coefficients[tuple(hi)]
                coefficients = coefficients - lap / 6.0
        # uniform cubic B-spline whose i-th basis function is centred on node i (knots at i - 2 + j)
        knots = [list(np.arange(n + 4, dtype=float) - 2.0) for n in values.shape]
        spline = _spline_function(ca, knots, coefficients)
        # the spline is exact-ish on nodes 1..n-2 (its domain); clamp there and add the gap
        upper = np.array(values.shape, dtype=float) - 2.0
        linear = self._linear * stride
        inverse = np.linalg.inv(linear)
        p = ca.MX.sym("p", 3)
        idx = ca.mtimes(ca.DM(inverse), p - ca.DM(self._offset))
        clamped = ca.fmin(ca.fmax(idx, 1.0), ca.DM(upper))
        gap = ca.mtimes(ca.DM(linear), idx - clamped)
        eps = 1e-6
        dist = spline(clamped) + ca.sqrt(ca.sumsqr(gap) + eps) - np.sqrt(eps)
        return ca.Function("sdf_grid", [p], [dist], {"never_inline": True})

    # ------------------------------------------------------------------ files
    def save(self, file: str | os.PathLike[str], key: str = "") -> None:
        """Write the grid to an ``.npz`` file atomically (float32 values), with the sha256 of its
        arrays and the ``key`` of its inputs (both checked by :meth:`load`)."""
        file = FilePath(file)
        file.parent.mkdir(parents=True, exist_ok=True)
        arrays = _stored_arrays(self)
        fd, tmp = tempfile.mkstemp(dir=file.parent, suffix=".tmp.npz")
        os.close(fd)
        try:
            np.savez(tmp, **arrays, key=np.array(key), content_sha256=np.array(_arrays_sha256(arrays)))
            os.replace(tmp, file)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)

    @classmethod
    def load(cls, file: str | os.PathLike[str], key: str | None = None) -> "DistanceGrid":
        """Read and check a grid written by :meth:`save` (float32 rounding, < 1e-5 relative, is
        added to the bound).

        Raises
        ------
        CacheEntryError
            The file is unreadable (truncated, not a zip, damaged), lacks an array, its arrays do
            not match their recorded sha256, ``key`` (when given) differs from the recorded one,
            a number is not finite, or the values are not the samples of a signed distance.
        """
        import stat

        try:
            if not stat.S_ISREG(os.stat(file).st_mode):  # a named pipe would block np.load forever
                raise CacheEntryError("it is not a regular file")
            with np.load(file, allow_pickle=False) as data:
                missing = [k for k in (*_ARRAY_NAMES, "key", "content_sha256") if k not in data.files]
                if missing:
                    raise CacheEntryError(f"no {missing[0]!r} array")
                arrays = {k: data[k] for k in _ARRAY_NAMES}
                recorded_key, recorded_sha = str(data["key"]), str(data["content_sha256"])
        except CacheEntryError:
            raise
        except Exception as exc:  # BadZipFile, EOFError, zlib.error, ValueError, OSError ...: damage
            raise CacheEntryError(f"unreadable ({type(exc).__name__}: {' '.join(str(exc).split())[:120]})") from None
        if key is not None and recorded_key != key:
            raise CacheEntryError("it holds the grid of other inputs (key mismatch)")
        _check_arrays(arrays)
        if _arrays_sha256(arrays) != recorded_sha:
            raise CacheEntryError("its arrays do not match their recorded sha256 (damaged or edited)")
        values = arrays["values"]
        rounding = float(np.abs(values).max(initial=0.0)) * 2.0**-23
        grid = cls(values, arrays["affine"], float(arrays["node_error"]) + rounding, arrays["structure_lower"], arrays["structure_upper"])
        _check_lipschitz(grid, rounding)
        return grid


_ARRAY_NAMES = ("values", "affine", "node_error", "structure_lower", "structure_upper")


def _stored_arrays(grid: DistanceGrid) -> dict[str, np.ndarray]:
    return {
        "values": np.ascontiguousarray(grid.values, dtype=np.float32),
        "affine": np.ascontiguousarray(grid.affine, dtype=np.float64),
        "node_error": np.array(float(grid.node_error), dtype=np.float64),
        "structure_lower": np.ascontiguousarray(grid.structure_lower, dtype=np.float64),
        "structure_upper": np.ascontiguousarray(grid.structure_upper, dtype=np.float64),
    }


def _arrays_sha256(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over every stored array's name, dtype, shape and bytes."""
    digest = hashlib.sha256()
    for name in _ARRAY_NAMES:
        a = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def _check_arrays(arrays: dict[str, np.ndarray]) -> None:
    """Shapes, dtypes and finiteness of a cache file's arrays (CacheEntryError naming the first fault)."""
    expected = {"values": (3, np.float32), "affine": (2, np.float64), "node_error": (0, np.float64), "structure_lower": (1, np.float64), "structure_upper": (1, np.float64)}
    for name, (ndim, dtype) in expected.items():
        a = arrays[name]
        if a.dtype != dtype or a.ndim != ndim:
            raise CacheEntryError(f"array {name!r} is {a.dtype} with {a.ndim} dimensions, expected {np.dtype(dtype)} with {ndim}")
    values = arrays["values"]
    if min(values.shape) < 2 or values.size > MAX_CACHE_NODES:
        raise CacheEntryError(f"values have shape {values.shape}")
    if arrays["affine"].shape != (4, 4) or arrays["structure_lower"].shape != (3,) or arrays["structure_upper"].shape != (3,):
        raise CacheEntryError("affine or structure box has the wrong shape")
    for name in _ARRAY_NAMES:
        if not np.all(np.isfinite(arrays[name])):
            raise CacheEntryError(f"array {name!r} holds non-finite numbers")
    linear = arrays["affine"][:3, :3]
    if float(arrays["node_error"]) < 0.0 or abs(float(np.linalg.det(linear))) <= 1e-12 * float(np.prod(np.linalg.norm(linear, axis=0))) + 1e-300:
        raise CacheEntryError("negative node error or singular affine")
    if np.any(arrays["structure_lower"] > arrays["structure_upper"]):
        raise CacheEntryError("structure box is empty")


def _check_lipschitz(grid: DistanceGrid, rounding: float) -> None:
    """Neighbouring nodes of a signed distance differ by at most their spacing plus twice the node
    error (the function is 1-Lipschitz): a single flipped or edited node breaks this."""
    values = grid.values
    spacing = grid.spacing
    slack = 2.0 * grid.node_error + 4.0 * rounding + 1e-9
    for axis in range(3):
        step = float(np.abs(np.diff(values, axis=axis)).max(initial=0.0))
        if step > spacing[axis] + slack:
            raise CacheEntryError(f"neighbouring nodes differ by {step:.4g} mm along axis {axis}, more than a signed distance can ({spacing[axis] + slack:.4g} mm)")


def cached_grid(key_parts: dict[str, Any], build: Callable[[], DistanceGrid], check: Callable[[DistanceGrid], str | None] | None = None) -> DistanceGrid:
    """The grid for ``key_parts`` from the disk cache, or ``build()`` it and store it.

    ``key_parts`` must identify the content completely (file hashes, labels, options); the cache
    file name is a sha256 of them together with :data:`CACHE_VERSION`, and the file records the
    full sha256 as well. A cached grid is checked on load (see the module docstring) and, when
    given, by ``check(grid)`` (a reason string when the grid contradicts its inputs, else None);
    an entry failing a check is rebuilt and rewritten, with one warning. An unwritable cache only logs.
    """
    text = repr(sorted(key_parts.items())) + f"|v{CACHE_VERSION}"
    key = hashlib.sha256(text.encode()).hexdigest()
    file = cache_dir() / f"grid-{key[:32]}.npz"
    if file.exists():
        try:
            grid = DistanceGrid.load(file, key)
            reason = check(grid) if check is not None else None
            if reason is None:
                return grid
            raise CacheEntryError(reason)
        except CacheEntryError as exc:
            _log.warning("grid cache entry %s is damaged (%s); rebuilding it", file, exc)
    grid = build()
    try:
        grid.save(file, key)
        # the saved grid is float32: hand back what a reload would give, so first and cached runs agree
        return DistanceGrid.load(file, key)
    except (OSError, CacheEntryError) as exc:
        _log.warning("cannot write grid cache %s: %s", file, exc)
        # what a cached run would hand back: float32 values, their rounding added to the bound
        values = grid.values.astype(np.float32)
        rounding = float(np.abs(values).max(initial=0.0)) * 2.0**-23
        return DistanceGrid(values, grid.affine, grid.node_error + rounding, grid.structure_lower, grid.structure_upper)


def grid_surface(grid: DistanceGrid, max_cells: int = 2_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Smooth triangulation of the zero level set of a grid: vertices (V, 3) mm, faces (F, 3) int.

    Marching cubes (scikit-image) on the node values, every ``stride``-th node along each axis so
    that at most ``max_cells`` nodes are used. Each vertex is where the values interpolated
    linearly along a grid edge vanish, so its true signed distance is within ``node_error`` plus
    half the (strided) edge length of zero: within :attr:`DistanceGrid.max_error` at stride 1.
    Faces are ordered counter-clockwise seen from outside (normals point out). Without
    scikit-image the surface is the faces between inside and outside cells (blocky, watertight;
    :func:`block_surface`).
    """
    try:
        from skimage.measure import marching_cubes
    except ImportError:
        _log.info("scikit-image is not installed: drawing label maps as voxel blocks (pip install 'needle-opt[anatomy]')")
        return block_surface(grid, max_cells)
    values = grid.values
    stride = 1
    while np.prod([(n - 1) // stride + 1 for n in values.shape]) > max_cells:
        stride += 1
    # one outside layer around the grid closes structures that touch its border
    padded = np.pad(values, 1, mode="constant", constant_values=max(float(values.max()), 1.0))
    if not (padded.min() < 0.0 < padded.max()):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=int)
    verts, faces, _, _ = marching_cubes(padded, level=0.0, step_size=stride, allow_degenerate=False)
    world = (verts - 1.0) @ grid.affine[:3, :3].T + grid.affine[:3, 3]
    # in index space scikit-image's faces already wind outwards for values negative inside; a
    # mirroring affine (det < 0) reverses the winding in the world
    if np.linalg.det(grid.affine[:3, :3]) < 0:
        faces = faces[:, ::-1]
    return world, np.ascontiguousarray(faces, dtype=int)


def block_surface(grid: DistanceGrid, max_cells: int = 300_000) -> tuple[np.ndarray, np.ndarray]:
    """Display triangulation of the inside cells of a grid (``value < 0``): the faces between inside
    and outside cells of the grid subsampled to at most ``max_cells`` nodes (a "cuberille" surface:
    blocky at the display resolution, but watertight and fast). Vertices (V, 3) mm, faces (F, 3)."""
    values = grid.values
    stride = 1
    while np.prod([(n - 1) // stride + 1 for n in values.shape]) > max_cells:
        stride += 1
    inside = np.pad(values[::stride, ::stride, ::stride] < 0.0, 1)
    quads = []
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis] = slice(0, -1)
        hi[axis] = slice(1, None)
        a, b = inside[tuple(lo)], inside[tuple(hi)]
        for cells, outward in ((np.argwhere(a & ~b), 1), (np.argwhere(~a & b), -1)):
            if cells.size == 0:
                continue
            # face between cell c and c + e_axis, at index offset c + 1/2 along the axis
            u, v = [(axis + 1) % 3, (axis + 2) % 3]
            base = cells.astype(float)
            base[:, axis] += 0.5
            du = np.zeros(3)
            dv = np.zeros(3)
            du[u] = 0.5
            dv[v] = 0.5
            corners = [base - du - dv, base + du - dv, base + du + dv, base - du + dv]
            if outward < 0:
                corners = corners[::-1]
            quads.append(np.stack(corners, axis=1))
    if not quads:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=int)
    quad = np.concatenate(quads)  # (Q, 4, 3) in padded, subsampled index units
    index = (quad - 1.0) * stride
    world = index.reshape(-1, 3) @ grid.affine[:3, :3].T + grid.affine[:3, 3]
    vertices, inverse = np.unique(np.round(world, 6), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1, 4)
    faces = np.concatenate([inverse[:, [0, 1, 2]], inverse[:, [0, 2, 3]]])
    return vertices, faces.astype(int)
