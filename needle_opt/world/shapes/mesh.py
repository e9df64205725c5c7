"""Triangle-mesh obstacles (STL / OBJ / PLY, loaded with trimesh): a closed surface segmented from
imaging (3D Slicer, FreeSurfer surfaces, TotalSegmentator meshes).

Exact signed distance
---------------------
:func:`mesh_signed_distance` finds, for every query point, the closest point on the closest
triangle (Ericson's region test, vectorised over point–triangle pairs). A KD-tree on the triangle
centroids keeps it fast: the exact distance to the triangles of the ``k`` nearest centroids gives an
upper bound ``U``; only triangles whose centroid lies within ``U + r_max`` (``r_max`` the largest
centroid–vertex distance) can be closer, and only those are tested. The sign comes from the
angle-weighted pseudonormal of the closest feature (face, edge or vertex; Bærentzen & Aanæs 2005),
which is exact for closed, consistently oriented (watertight) meshes — a non-convex torus included —
with no ray casting.

Fast distance for the planner
-----------------------------
:meth:`Mesh._sdf` first interpolates a signed-distance grid (exact values at the nodes, see
:mod:`needle_opt.world.shapes.grid`) together with its per-point interpolation bound ``b(p)``; points whose
interval ``value ± b`` comes within :data:`EXACT_BAND` mm of the surface get the exact triangle
distance, the others get the lower bound ``value - b`` (never above the truth, within ``2 b`` of
it). So ``distance_error`` is 0: the reported distance never exceeds the true one, and it is exact
wherever a clearance threshold can be decided.

Swept collision uses python-fcl's ``BVHModel`` of the triangles (fcl is already a dependency; coal,
its maintained successor, has the same BVH and would add a second collision library for no gain
here). fcl's BVH test sees contacts with the *surface*; its signed distance on BVH models is 0
inside, so clearance never comes from fcl — every check samples the exact distance, which catches a
needle wholly inside the mesh.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Any, ClassVar

import fcl
import numpy as np
from scipy.spatial import cKDTree

from needle_opt._files import check_regular_file, optional_import
from needle_opt._validation import MAX_COORDINATE
from needle_opt.errors import ScenarioError
from needle_opt.world.shapes.labelmap import _relative, _resolve
from needle_opt.world.shapes.grid import DistanceGrid, cached_grid
from needle_opt.world.shapes.primitives import Shape, check_name

__all__ = ["Mesh", "TriangleSurface", "mesh_signed_distance", "load_triangle_mesh", "winding_numbers", "EXACT_BAND"]

_log = logging.getLogger(__name__)

#: Points whose grid interval comes within this distance (mm) of the surface get exact distances.
EXACT_BAND = 6.0
#: Node budget of a mesh's distance grid, and its margin around the mesh (mm).
MESH_GRID_NODES = 40_000
MESH_PAD_MM = 10.0


class TriangleSurface:
    """A closed triangle surface with the data for exact signed distances (see the module docstring).

    Parameters
    ----------
    vertices : ndarray, shape (V, 3)
        Vertex positions, mm.
    faces : ndarray, shape (F, 3)
        Vertex indices of each triangle, counter-clockwise seen from outside.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.vertices = np.asarray(vertices, dtype=float)
        self.faces = np.asarray(faces, dtype=np.intp)
        tri = self.vertices[self.faces]
        self.a, self.b, self.c = tri[:, 0], tri[:, 1], tri[:, 2]
        normal = np.cross(self.b - self.a, self.c - self.a)
        self.face_normals = normal / np.linalg.norm(normal, axis=1, keepdims=True)
        # edge pseudonormals: sum of the two adjacent face normals
        edges = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1).astype(np.int64)
        _, edge_id = np.unique(edges[:, 0] * np.int64(len(self.vertices)) + edges[:, 1], return_inverse=True)
        self.edge_id = edge_id.reshape(-1, 3)  # AB, BC, CA
        self.edge_normals = np.zeros((int(edge_id.max()) + 1, 3))
        np.add.at(self.edge_normals, self.edge_id.ravel(), np.repeat(self.face_normals, 3, axis=0))
        # vertex pseudonormals: face normals weighted by the incident angle
        self.vertex_normals = np.zeros_like(self.vertices)
        for k in range(3):
            p0, p1, p2 = tri[:, k], tri[:, (k + 1) % 3], tri[:, (k + 2) % 3]
            e1, e2 = p1 - p0, p2 - p0
            cos = np.einsum("ij,ij->i", e1, e2) / (np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1))
            angle = np.arccos(np.clip(cos, -1.0, 1.0))
            np.add.at(self.vertex_normals, self.faces[:, k], angle[:, None] * self.face_normals)
        self.centroids = (self.a + self.b + self.c) / 3.0
        self.r_max = float(np.max(np.linalg.norm(tri - self.centroids[:, None], axis=2)))
        self.tree = cKDTree(self.centroids)

    def signed_distance(self, points: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """Exact signed distance (mm, negative inside) of points (..., 3)."""
        flat = np.asarray(points, dtype=float).reshape(-1, 3)
        out = np.empty(flat.shape[0])
        for start in range(0, flat.shape[0], chunk):
            out[start : start + chunk] = self._signed_distance(flat[start : start + chunk])
        return out.reshape(np.shape(points)[:-1])

    def _signed_distance(self, p: np.ndarray) -> np.ndarray:
        n = p.shape[0]
        if n == 0:
            return np.zeros(0)
        k = min(16, len(self.faces))
        centroid_dist, near = self.tree.query(p, k)
        near = near.reshape(n, k)
        centroid_dist = centroid_dist.reshape(n, k)
        pair_point = np.repeat(np.arange(n), k)
        pair_face = near.ravel()
        d2, closest, region = self._pair_closest(p[pair_point], pair_face)
        upper = np.sqrt(d2.reshape(n, k).min(axis=1))
        # a triangle outside the k nearest centroids is at least (k-th centroid distance - r_max)
        # away: points whose best candidate beats that are settled; the rest search a ball
        open_ = np.flatnonzero(upper > centroid_dist[:, -1] - self.r_max) if k < len(self.faces) else np.zeros(0, np.intp)
        if open_.size and len(self.faces) > 2000:
            # far from a fine surface the ball holds most triangles (the centre of a sphere is equally
            # far from all of them): those points ask fcl's BVH for their exact nearest triangle
            far = upper[open_] > 6.0 * self.r_max
            if far.any():
                far_points = open_[far]
                f_face = self._nearest_faces_fcl(p[far_points])
                f2, f_closest, f_region = self._pair_closest(p[far_points], f_face)
                pair_point = np.concatenate([pair_point, far_points])
                pair_face = np.concatenate([pair_face, f_face])
                d2 = np.concatenate([d2, f2])
                closest = np.concatenate([closest, f_closest])
                region = np.concatenate([region, f_region])
                open_ = open_[~far]
        if open_.size:
            balls = self.tree.query_ball_point(p[open_], upper[open_] + self.r_max + 1e-9, return_sorted=False)
            counts = np.fromiter((len(b) for b in balls), dtype=np.intp, count=open_.size)
            extra_point = np.repeat(open_, counts)
            extra_face = np.fromiter((f for b in balls for f in b), dtype=np.intp, count=int(counts.sum()))
            e2, e_closest, e_region = self._pair_closest(p[extra_point], extra_face)
            pair_point = np.concatenate([pair_point, extra_point])
            pair_face = np.concatenate([pair_face, extra_face])
            d2 = np.concatenate([d2, e2])
            closest = np.concatenate([closest, e_closest])
            region = np.concatenate([region, e_region])
        best = np.full(n, np.inf)
        np.minimum.at(best, pair_point, d2)
        hit = np.flatnonzero(d2 == best[pair_point])
        _, first = np.unique(pair_point[hit], return_index=True)
        chosen = hit[first]
        normal = self._feature_normals(pair_face[chosen], region[chosen])
        side = np.einsum("ij,ij->i", p - closest[chosen], normal)
        dist = np.sqrt(best)
        return np.where(side < 0.0, -dist, dist)

    def _nearest_faces_fcl(self, points: np.ndarray) -> np.ndarray:
        """Index of the nearest triangle of each point (M, 3), by fcl's exact BVH distance."""
        if getattr(self, "_fcl_object", None) is None:
            self._fcl_object = fcl.CollisionObject(self.fcl_model(), fcl.Transform())
        probe = fcl.CollisionObject(fcl.Sphere(1e-12), fcl.Transform())
        request = fcl.DistanceRequest(enable_nearest_points=False)
        out = np.empty(len(points), dtype=np.intp)
        for i, point in enumerate(points):
            probe.setTranslation(point)
            result = fcl.DistanceResult()
            fcl.distance(probe, self._fcl_object, request, result)
            out[i] = result.b2
        return out

    def _feature_normals(self, face: np.ndarray, region: np.ndarray) -> np.ndarray:
        f = self.faces[face]
        e = self.edge_id[face]
        options = [
            self.face_normals[face],
            self.vertex_normals[f[:, 0]],
            self.vertex_normals[f[:, 1]],
            self.vertex_normals[f[:, 2]],
            self.edge_normals[e[:, 0]],
            self.edge_normals[e[:, 1]],
            self.edge_normals[e[:, 2]],
        ]
        return np.choose(region[:, None], options)

    def _pair_closest(self, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Squared distance, closest point and feature (0 face, 1–3 vertex A/B/C, 4–6 edge AB/BC/CA)."""
        a, b, c = self.a[face], self.b[face], self.c[face]
        ab, ac = b - a, c - a
        ap, bp, cp = p - a, p - b, p - c
        dot = lambda u, v: np.einsum("ij,ij->i", u, v)  # noqa: E731
        d1, d2 = dot(ab, ap), dot(ac, ap)
        d3, d4 = dot(ab, bp), dot(ac, bp)
        d5, d6 = dot(ab, cp), dot(ac, cp)
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ab = d1 / (d1 - d3)
            t_ac = d2 / (d2 - d6)
            t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            denom = 1.0 / (va + vb + vc)
        in_a = (d1 <= 0) & (d2 <= 0)
        in_b = (d3 >= 0) & (d4 <= d3)
        in_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        in_c = (d6 >= 0) & (d5 <= d6)
        in_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        in_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        conditions = [in_a, in_b, in_ab, in_c, in_ac, in_bc]
        region = np.select(conditions, [1, 2, 4, 3, 6, 5], default=0)
        face_point = a + ab * (vb * denom)[:, None] + ac * (vc * denom)[:, None]
        closest = np.select(
            [m[:, None] for m in conditions],
            [a, b, a + ab * t_ab[:, None], c, a + ac * t_ac[:, None], b + (c - b) * t_bc[:, None]],
            default=face_point,
        )
        diff = p - closest
        return np.einsum("ij,ij->i", diff, diff), closest, region

    def fcl_model(self) -> fcl.BVHModel:
        """A python-fcl BVH model of the triangles."""
        model = fcl.BVHModel()
        model.beginModel(len(self.vertices), len(self.faces))
        model.addSubModel(self.vertices, self.faces.astype(np.int32))
        model.endModel()
        return model


#: Largest mesh accepted (triangles): a finer surface adds nothing at needle scale; decimate it.
MAX_MESH_TRIANGLES = 2_000_000
#: Largest mesh file read (bytes).
MAX_MESH_FILE_BYTES = 1_000_000_000


def _triangle_pairs_near(tri: np.ndarray) -> np.ndarray:
    """Candidate pairs (P, 2) of triangles whose bounding balls about their centroids overlap."""
    centroids = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centroids[:, None], axis=2).max(axis=1)
    tree = cKDTree(centroids)
    # most triangles are small: pairs among them come from one fixed-radius query; the few large
    # ones (above the 99th percentile) search their own, larger balls
    typical = float(np.quantile(radius, 0.99)) if len(radius) > 100 else float(radius.max())
    pairs = [tree.query_pairs(2.0 * typical + 1e-12, output_type="ndarray")]
    large = np.flatnonzero(radius > typical)
    if large.size:
        balls = tree.query_ball_point(centroids[large], radius[large] + radius.max() + 1e-12, return_sorted=False)
        counts = np.fromiter((len(b) for b in balls), dtype=np.intp, count=large.size)
        others = np.fromiter((j for b in balls for j in b), dtype=np.intp, count=int(counts.sum()))
        pairs.append(np.column_stack([np.repeat(large, counts), others]))
    pairs = np.concatenate(pairs).astype(np.int64)
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    if not pairs.size:
        return pairs.reshape(0, 2)
    n = np.int64(len(tri))
    code = np.unique(pairs[:, 0] * n + pairs[:, 1])  # 1-D unique: far faster than unique rows
    return np.column_stack([code // n, code % n])


def _triangles_overlap(t1: np.ndarray, t2: np.ndarray, tol: float) -> np.ndarray:
    """Whether triangle pairs (N, 3, 3) intersect, by the separating-axis test (17 axes: both
    normals, the 9 edge-edge cross products and the 6 in-plane edge normals, which cover coplanar
    pairs). Pairs closer than ``tol`` (mm) count as touching, i.e. intersecting."""
    e1 = np.roll(t1, -1, axis=1) - t1
    e2 = np.roll(t2, -1, axis=1) - t2
    n1 = np.cross(e1[:, 0], e1[:, 1])
    n2 = np.cross(e2[:, 0], e2[:, 1])
    axes = [n1, n2]
    axes += [np.cross(e1[:, i], e2[:, j]) for i in range(3) for j in range(3)]
    axes += [np.cross(n1, e1[:, i]) for i in range(3)] + [np.cross(n2, e2[:, i]) for i in range(3)]
    separated = np.zeros(len(t1), dtype=bool)
    for axis in axes:
        norm = np.linalg.norm(axis, axis=1)
        ok = norm > 1e-300
        unit = np.where(ok[:, None], axis / np.where(ok, norm, 1.0)[:, None], 0.0)
        p1 = np.einsum("nkj,nj->nk", t1, unit)
        p2 = np.einsum("nkj,nj->nk", t2, unit)
        gap = np.maximum(p2.min(axis=1) - p1.max(axis=1), p1.min(axis=1) - p2.max(axis=1))
        separated |= ok & (gap > tol)
    return ~separated


def _self_intersections(vertices: np.ndarray, faces: np.ndarray, limit: int = 1, chunk: int = 200_000) -> int:
    """Number (up to ``limit``) of triangle pairs without a shared vertex that intersect or touch.

    A broad phase of centroid balls (KD-tree) and bounding boxes, then the exact separating-axis
    test on the survivors: O(F log F) time and O(F) memory (a 1.3 M-triangle mesh takes seconds)."""
    tri = vertices[faces]
    pairs = _triangle_pairs_near(tri)
    if not pairs.size:
        return 0
    scale = float(np.ptp(vertices, axis=0).max()) or 1.0
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    found = 0
    for start in range(0, len(pairs), chunk):
        i, j = pairs[start : start + chunk].T
        boxes = np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)
        i, j = i[boxes], j[boxes]
        fi, fj = faces[i], faces[j]
        keep = ~(fi[:, :, None] == fj[:, None, :]).any(axis=(1, 2))
        if keep.any():
            found += int(np.count_nonzero(_triangles_overlap(tri[i[keep]], tri[j[keep]], -1e-12 * scale)))
        if found >= limit:
            return limit
    return found


def winding_numbers(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number of closed triangle surfaces at points (M, 3) (Jacobson et al.
    2013; the solid angle of every triangle by Van Oosterom & Strackee): +1 inside an outward
    surface, -1 inside an inward one, 0 outside, the sum over nested surfaces."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    out = np.zeros(len(points))
    tri = vertices[faces]
    for start in range(0, len(tri), 20_000):
        t = tri[start : start + 20_000]
        a = t[None, :, 0] - points[:, None]
        b = t[None, :, 1] - points[:, None]
        c = t[None, :, 2] - points[:, None]
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("mfi,mfi->mf", a, np.cross(b, c))
        dot = lambda u, v: np.einsum("mfi,mfi->mf", u, v)  # noqa: E731
        denominator = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
        out += np.arctan2(det, denominator).sum(axis=1) / (2.0 * np.pi)
    return out


def _outermost_outward(vertices: np.ndarray, faces: np.ndarray, where: str) -> tuple[np.ndarray, int]:
    """The faces of the components no other component encloses, each oriented outwards, and the
    number of enclosed components left out.

    The obstacle of a mesh is the union of the solids its closed components bound, whatever the
    orientation each was saved with (an inverted shell, a shell inside another): the sign of the
    distance never depends on the normals of one body alone. Components cannot cross (checked
    before), so each is either outside every other or wholly inside one; an enclosed component
    adds nothing to the union and its surface is not part of the union's boundary.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    edges = faces[:, [0, 1, 1, 2]].reshape(-1, 2)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, vertex_labels = connected_components(graph, directed=False)
    _, labels = np.unique(vertex_labels[faces[:, 0]], return_inverse=True)
    count = int(labels.max()) + 1
    tri = vertices[faces]
    signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
    volume = np.bincount(labels, weights=signed, minlength=count)
    if np.any(np.abs(volume) <= 1e-12 * float(np.ptp(vertices, axis=0).max()) ** 3):
        raise ScenarioError(f"{where} has a closed component of zero volume (a flat or degenerate shell)")
    flip = volume[labels] < 0.0
    faces = np.where(flip[:, None], faces[:, ::-1], faces)
    if count == 1:
        return faces, 0
    lo = np.full((count, 3), np.inf)
    hi = np.full((count, 3), -np.inf)
    np.minimum.at(lo, labels, tri.min(axis=1))
    np.maximum.at(hi, labels, tri.max(axis=1))
    probe = faces[np.unique(labels, return_index=True)[1], 0]  # one vertex of each component
    enclosed = np.zeros(count, dtype=bool)
    for inner in range(count):
        for outer in np.flatnonzero(np.all((lo <= lo[inner]) & (hi >= hi[inner]), axis=1)):
            if outer == inner:
                continue
            if abs(winding_numbers(vertices, faces[labels == outer], vertices[probe[inner]][None])[0]) > 0.5:
                enclosed[inner] = True
                break
    return faces[~enclosed[labels]], int(enclosed.sum())


_MESH_CACHE: dict[tuple[str, str], tuple[TriangleSurface, str]] = {}
#: Bumped whenever the mesh checks or the kept components change (invalidates cached verdicts).
MESH_CHECK_VERSION = 2


def _verdict_file(sha: str) -> FilePath:
    from needle_opt.world.shapes.grid import cache_dir

    return cache_dir() / f"mesh-{sha[:32]}-v{MESH_CHECK_VERSION}.npz"


def _faces_digest(sha: str, vertices: np.ndarray, faces: np.ndarray) -> str:
    digest = hashlib.sha256(f"{sha}|{MESH_CHECK_VERSION}|".encode())
    digest.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    return digest.hexdigest()


def _known_free_of_crossings(sha: str, vertices: np.ndarray, faces: np.ndarray) -> bool:
    """Whether a previous load of this file content found no self-intersection (the slow part of a
    load). The entry holds the sha256 of the file content, the check version, the vertices and the
    faces; anything else (damaged, truncated, another mesh) is ignored with a warning and the mesh
    is checked again. Only this verdict is kept: the orientation and nesting of the components are
    worked out on every load (they are cheap), so no entry can drop or flip a component."""
    import stat

    file = _verdict_file(sha)
    if not file.exists():
        return False
    try:
        if not stat.S_ISREG(os.stat(file).st_mode):  # a named pipe would block np.load forever
            raise ValueError("it is not a regular file")
        with np.load(file, allow_pickle=False) as data:
            recorded = str(data["digest"])
        if recorded != _faces_digest(sha, vertices, faces):
            raise ValueError("its digest does not match this mesh")
        return True
    except Exception as exc:  # damaged, truncated or foreign: check the mesh again
        _log.warning("mesh check cache entry %s is damaged (%s); checking the mesh again", file, " ".join(str(exc).split())[:120])
        return False


def _store_free_of_crossings(sha: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    import tempfile

    file = _verdict_file(sha)
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=file.parent, suffix=".tmp.npz")
        os.close(fd)
        try:
            np.savez(tmp, digest=np.array(_faces_digest(sha, vertices, faces)))
            os.replace(tmp, file)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    except OSError as exc:
        _log.warning("cannot write mesh check cache %s: %s", file, exc)


def load_triangle_mesh(file: FilePath) -> tuple[TriangleSurface, str]:
    """Load and validate a closed triangle mesh; ``(surface, sha256 of the file)``.

    The file is read once and memoised by its content hash (a file rewritten in place, even with
    the same size and time stamp, is read again). Each closed component is oriented outwards and
    components enclosed by another are left out (see :func:`_outermost_outward`).

    Raises
    ------
    ScenarioError
        The file cannot be read, is too large, or the mesh is empty, has non-finite or huge
        coordinates, is open (not watertight), inconsistently oriented, degenerate or
        self-intersecting; the message names the file.
    """
    import io

    where = f"mesh {str(file)!r}"
    size = check_regular_file(file, "mesh").st_size
    try:
        if size > MAX_MESH_FILE_BYTES:
            raise ScenarioError(f"{where} is {size} bytes; at most {MAX_MESH_FILE_BYTES} bytes are read (decimate the mesh)")
        with open(file, "rb") as handle:
            raw = handle.read(MAX_MESH_FILE_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(f"cannot read {where}: {exc.strerror or exc}") from None
    sha = hashlib.sha256(raw).hexdigest()
    key = (str(file), sha)
    if key in _MESH_CACHE:
        return _MESH_CACHE[key]
    trimesh = optional_import("trimesh", "mesh obstacles")
    try:
        mesh = trimesh.load(io.BytesIO(raw), file_type=FilePath(file).suffix.lstrip(".").lower() or None, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for a bad file
        raise ScenarioError(f"cannot read {where}: {' '.join(str(exc).split())[:200]}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ScenarioError(f"{where} holds no triangles")
    if len(mesh.faces) > MAX_MESH_TRIANGLES:
        raise ScenarioError(f"{where} has {len(mesh.faces)} triangles; at most {MAX_MESH_TRIANGLES} are accepted (decimate it, e.g. in 3D Slicer's Surface Toolbox)")
    raw_vertices = np.asarray(mesh.vertices, dtype=float)
    if not np.all(np.isfinite(raw_vertices)):
        raise ScenarioError(f"{where} has non-finite (NaN or infinite) vertex coordinates")
    largest = float(np.abs(raw_vertices).max(initial=0.0))
    if largest > MAX_COORDINATE:
        raise ScenarioError(f"{where} has a vertex coordinate of {largest:.3g} mm, beyond the {MAX_COORDINATE:g} mm needle-opt accepts (wrong units or a damaged file)")
    mesh.merge_vertices()
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if np.any(mesh.area_faces <= 1e-12 * max(1.0, float(mesh.area))):
        raise ScenarioError(f"{where} has degenerate (zero-area) triangles")
    if not mesh.is_watertight:
        raise ScenarioError(f"{where} is not closed (watertight): an obstacle needs an inside; close the holes in your mesh tool")
    if not mesh.is_winding_consistent:
        raise ScenarioError(f"{where} has inconsistently oriented triangles")
    vertices, faces = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, dtype=np.intp)
    if not _known_free_of_crossings(sha, vertices, faces):
        if _self_intersections(vertices, faces):
            raise ScenarioError(f"{where} intersects itself (two triangles cross or touch); repair it (e.g. remesh) before use")
        _store_free_of_crossings(sha, vertices, faces)
    faces, enclosed = _outermost_outward(vertices, faces, where)
    if enclosed:
        _log.info("%s: %d closed component(s) lie inside another and add nothing to the obstacle", where, enclosed)
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.intp)
    remap[used] = np.arange(used.size)
    surface = TriangleSurface(vertices[used], remap[faces])
    entry = (surface, sha)
    _MESH_CACHE.clear()
    _MESH_CACHE[key] = entry
    return entry


def mesh_signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Exact signed distance (mm) of points (..., 3) to a closed, outward-oriented triangle mesh."""
    return TriangleSurface(vertices, faces).signed_distance(points)


def mesh_grid_axes(surface: TriangleSurface, nodes: int = MESH_GRID_NODES, pad_mm: float = MESH_PAD_MM) -> tuple[tuple[int, int, int], np.ndarray]:
    """Shape and affine (4, 4) of the distance grid of ``surface`` (about ``nodes`` nodes)."""
    lo = surface.vertices.min(axis=0) - pad_mm
    hi = surface.vertices.max(axis=0) + pad_mm
    spacing = float(np.prod(hi - lo) / nodes) ** (1.0 / 3.0)
    shape = np.maximum(np.ceil((hi - lo) / spacing).astype(int) + 1, 4)
    affine = np.eye(4)
    affine[:3, :3] *= spacing
    affine[:3, 3] = lo
    return tuple(int(n) for n in shape), affine


def mesh_grid(surface: TriangleSurface, nodes: int = MESH_GRID_NODES, pad_mm: float = MESH_PAD_MM) -> DistanceGrid:
    """Exact signed distances of ``surface`` on an axis-aligned grid of about ``nodes`` nodes."""
    shape, affine = mesh_grid_axes(surface, nodes, pad_mm)
    spacing, lo = affine[0, 0], affine[:3, 3]
    axes = [lo[i] + spacing * np.arange(shape[i]) for i in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    values = surface.signed_distance(points).reshape(shape)
    return DistanceGrid(values, affine, 0.0, surface.vertices.min(axis=0), surface.vertices.max(axis=0))


def _spot_check(surface: TriangleSurface, grid: DistanceGrid, samples: int = 96) -> str | None:
    """Why a cached grid contradicts ``surface`` (exact distances at sampled nodes), or None."""
    expected = mesh_grid_axes(surface)
    if expected is None or grid.values.shape != expected[0] or not np.allclose(grid.affine, expected[1], rtol=0, atol=1e-9):
        return "its grid does not have this mesh's nodes"
    rng = np.random.default_rng(int(grid.values.size))
    idx = np.stack([rng.integers(0, n, samples) for n in grid.values.shape], axis=1)
    points = idx @ grid.affine[:3, :3].T + grid.affine[:3, 3]
    exact = surface.signed_distance(points)
    off = np.abs(grid.values[idx[:, 0], idx[:, 1], idx[:, 2]] - exact)
    if float(off.max()) > grid.node_error + 1e-6:
        return f"node values are up to {float(off.max()):.3g} mm from the mesh's exact distances"
    return None


@dataclass(frozen=True, eq=False)
class Mesh(Shape):
    """A closed triangle mesh read from ``file`` (STL, OBJ or PLY; mm, world coordinates).

    ``distance`` is exact within :data:`EXACT_BAND` mm of the surface and a lower bound beyond
    (``distance_error = 0``: never above the truth); see the module docstring.
    """

    file: FilePath
    name: str = ""
    kind: ClassVar[str] = "mesh"
    required_keys: ClassVar[frozenset[str]] = frozenset({"file"})

    def __post_init__(self) -> None:
        check_name(self.kind, self.name)
        if not isinstance(self.file, (str, os.PathLike)):
            raise ScenarioError(f"mesh{' ' + repr(self.name) if self.name else ''} file must be a path, got {self.file!r:.80}")
        file = FilePath(self.file).expanduser().resolve()
        object.__setattr__(self, "file", file)
        surface, sha = load_triangle_mesh(file)
        object.__setattr__(self, "_surface", surface)
        object.__setattr__(self, "_sha256", sha)
        key = {"kind": "mesh", "sha256": sha, "nodes": MESH_GRID_NODES, "pad": MESH_PAD_MM, "checks": MESH_CHECK_VERSION}
        object.__setattr__(self, "_grid", cached_grid(key, lambda: mesh_grid(surface), lambda grid: _spot_check(surface, grid)))

    @property
    def surface(self) -> TriangleSurface:
        """The validated triangle surface."""
        return self._surface

    @property
    def grid(self) -> DistanceGrid:
        """The signed-distance grid (exact node values; float32 on disk)."""
        return self._grid

    @property
    def sha256(self) -> str:
        """Hex sha256 of the mesh file's bytes."""
        return self._sha256

    def _sdf(self, p: np.ndarray) -> np.ndarray:
        value, bound = self._grid.value_and_bound(p)
        bound = bound + self._grid.node_error
        lower = value - bound
        near = np.abs(value) <= bound + EXACT_BAND
        if np.any(near):
            lower = lower.copy()
            lower[near] = self._surface.signed_distance(p[near])
        return lower

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._surface.vertices.min(axis=0), self._surface.vertices.max(axis=0)

    def casadi_distance(self, p: Any) -> Any:
        return self._grid.casadi_function()(p)

    def fcl_object(self) -> fcl.CollisionObject:
        return fcl.CollisionObject(self._surface.fcl_model(), fcl.Transform())

    def surface_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        return self._surface.vertices.copy(), self._surface.faces.copy()

    def to_dict(self, base_dir: FilePath | None = None) -> dict[str, Any]:
        d = {"type": self.kind, "file": _relative(self.file, base_dir)}
        return {"name": self.name, **d} if self.name else d

    @classmethod
    def from_dict(cls, table: dict[str, Any], where: str, base_dir: FilePath | None = None) -> "Mesh":
        kwargs = {k: v for k, v in table.items() if k != "type"}
        kwargs["file"] = _resolve(where, kwargs["file"], base_dir)
        return cls(**kwargs)

    def content(self) -> dict[str, Any]:
        return {"type": self.kind, "sha256": self._sha256}
