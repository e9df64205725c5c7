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

import os
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Any, ClassVar

import fcl
import numpy as np
from scipy.spatial import cKDTree

from needle_opt._files import file_state, optional_import
from needle_opt.errors import ScenarioError
from needle_opt.world.shapes.labelmap import _relative, _resolve
from needle_opt.world.shapes.grid import DistanceGrid, cached_grid, file_sha256
from needle_opt.world.shapes.primitives import Shape, check_name

__all__ = ["Mesh", "TriangleSurface", "mesh_signed_distance", "load_triangle_mesh", "EXACT_BAND"]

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
        edges = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, edge_id = np.unique(edges, axis=0, return_inverse=True)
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


def _self_intersections(surface: TriangleSurface, limit: int = 1) -> int:
    """Number (up to ``limit``) of triangle pairs that intersect without sharing a vertex (python-fcl)."""
    model = surface.fcl_model()
    obj_a, obj_b = fcl.CollisionObject(model), fcl.CollisionObject(surface.fcl_model())
    request = fcl.CollisionRequest(num_max_contacts=40 * len(surface.faces) + 100, enable_contact=True)
    result = fcl.CollisionResult()
    fcl.collide(obj_a, obj_b, request, result)
    found = 0
    faces = surface.faces
    for contact in result.contacts:
        i, j = contact.b1, contact.b2
        if i == j or np.intersect1d(faces[i], faces[j]).size:
            continue
        found += 1
        if found >= limit:
            break
    return found


_MESH_CACHE: dict[tuple[str, float, int], tuple[TriangleSurface, str]] = {}


def load_triangle_mesh(file: FilePath) -> tuple[TriangleSurface, str]:
    """Load and validate a closed triangle mesh; ``(surface, sha256 of the file)``.

    Raises
    ------
    ScenarioError
        The file cannot be read, or the mesh is empty, open (not watertight), inconsistently
        oriented, degenerate or self-intersecting; the message names the file.
    """
    key = file_state(file, "mesh")
    if key in _MESH_CACHE:
        return _MESH_CACHE[key]
    trimesh = optional_import("trimesh", "mesh obstacles")
    try:
        mesh = trimesh.load(str(file), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for a bad file
        raise ScenarioError(f"cannot read mesh {str(file)!r}: {exc}") from None
    where = f"mesh {str(file)!r}"
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ScenarioError(f"{where} holds no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ScenarioError(f"{where} has non-finite vertex coordinates")
    if np.any(mesh.area_faces <= 1e-12 * max(1.0, float(mesh.area))):
        raise ScenarioError(f"{where} has degenerate (zero-area) triangles")
    if not mesh.is_watertight:
        raise ScenarioError(f"{where} is not closed (watertight): an obstacle needs an inside; close the holes in your mesh tool")
    if not mesh.is_winding_consistent:
        raise ScenarioError(f"{where} has inconsistently oriented triangles")
    vertices, faces = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
    if mesh.volume < 0:  # inward normals: flip so the pseudonormals point outwards
        faces = faces[:, ::-1]
    surface = TriangleSurface(vertices, faces)
    if _self_intersections(surface):
        raise ScenarioError(f"{where} intersects itself (two triangles cross); repair it (e.g. remesh) before use")
    entry = (surface, file_sha256(file))
    _MESH_CACHE.clear()
    _MESH_CACHE[key] = entry
    return entry


def mesh_signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Exact signed distance (mm) of points (..., 3) to a closed, outward-oriented triangle mesh."""
    return TriangleSurface(vertices, faces).signed_distance(points)


def mesh_grid(surface: TriangleSurface, nodes: int = MESH_GRID_NODES, pad_mm: float = MESH_PAD_MM) -> DistanceGrid:
    """Exact signed distances of ``surface`` on an axis-aligned grid of about ``nodes`` nodes."""
    lo = surface.vertices.min(axis=0) - pad_mm
    hi = surface.vertices.max(axis=0) + pad_mm
    spacing = float(np.prod(hi - lo) / nodes) ** (1.0 / 3.0)
    shape = np.maximum(np.ceil((hi - lo) / spacing).astype(int) + 1, 4)
    axes = [lo[i] + spacing * np.arange(shape[i]) for i in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    values = surface.signed_distance(points).reshape(tuple(shape))
    affine = np.eye(4)
    affine[:3, :3] *= spacing
    affine[:3, 3] = lo
    return DistanceGrid(values, affine, 0.0, surface.vertices.min(axis=0), surface.vertices.max(axis=0))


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
        key = {"kind": "mesh", "sha256": sha, "nodes": MESH_GRID_NODES, "pad": MESH_PAD_MM}
        object.__setattr__(self, "_grid", cached_grid(key, lambda: mesh_grid(surface)))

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
