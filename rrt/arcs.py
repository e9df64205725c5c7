"""Batched, certified swept-needle checks and biarc connections for the planner's inner loop.

:class:`ArcChecker` answers, for many arcs in one call, how long a prefix of each arc is *certainly*
free: the needle centre line keeps ``need`` mm from every obstacle surface and stays inside the
workspace. It needs no python-fcl: the clearance ``f(s)`` along an arc is 1-Lipschitz in arc length
(signed distances are 1-Lipschitz and ``|p(s) - p(s')| <= |s - s'|``), so on an interval of length
``h`` with end values ``f_a, f_b`` the minimum is at least ``(f_a + f_b - h) / 2``. Intervals that
this bound cannot clear are subdivided (twice, 8× each) and refused if still uncertain, so a
verdict of "free" is a proof, and "not free" is at worst 0.008 mm pessimistic. Obstacles far from an
arc (bounding-sphere gap above the need plus a pad) are dropped with their gap as a certified lower
bound; the rest are evaluated with one vectorised call per obstacle kind, for all points of all
arcs at once — or, for spheres, boxes, cylinders and truncated cones when numba is installed, in one
compiled loop that does the same floating-point operations per point and obstacle and skips the
obstacles whose bounding-sphere gap shows they cannot lower a point's value (checked bit for bit
against the numpy path before use, see :mod:`needle_opt.model._jit`; the verdicts are the same).

:func:`biarcs` joins two poses (position + forward tangent) by two tangent-continuous circular arcs,
the connection step between the planner's backward tree (from the target) and its forward tree
(from the entry zone or a given start pose).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from needle_opt.model import _jit
from needle_opt.model._jit import minimum
from needle_opt.model.kinematics import move_arrays
from needle_opt.model.rotations import quat_to_matrix
from needle_opt.world.shapes.primitives import box_distance, frustum_distance, frustum_sdf, group_by_kind, sphere_distance

__all__ = ["ArcChecker", "biarc_lengths", "biarcs", "frames_along"]

#: Sample spacing along an arc before refinement, mm.
STEP = 0.5
#: Subdivisions per refinement round and number of rounds (0.5 / 8 / 8 ≈ 0.008 mm at the end).
SPLIT, ROUNDS = 8, 2
#: Obstacles whose bounding sphere is farther than need + PAD from an arc are not evaluated, mm.
PAD = 0.5
#: Long arcs are checked in windows of this arc length (mm), doubling, stopping at the first contact:
#: each window gets its own nearby obstacles, and a connection that collides early costs little.
WINDOW = 5.0
#: Scenes with more obstacles than this find the obstacles near a point with a k-d tree on the
#: obstacles' bounding-sphere centres (fewer: one dense points x obstacles table is cheaper).
INDEXED = 32
#: :meth:`ArcChecker.clearance_floor` is exact below PAD and at least min(true value, FLOOR_REACH), mm.
FLOOR_REACH = 3.0


def _arc_points(frames: np.ndarray, position: np.ndarray, theta: np.ndarray, s: np.ndarray, curvature: np.ndarray) -> np.ndarray:
    """Positions at arc lengths ``s`` along arcs given by start rotation matrices (k, 3, 3), mm.

    The closed form of :func:`needle_opt.model.kinematics.move_arrays` without the orientation update
    (the checker needs positions only)."""
    phi = curvature * s
    forward = s * np.sinc(phi / np.pi)
    sideways = s * np.sin(0.5 * phi) * np.sinc(0.5 * phi / np.pi)
    bend = np.cos(theta)[:, None] * frames[:, :, 1] + np.sin(theta)[:, None] * frames[:, :, 2]
    return position + forward[:, None] * frames[:, :, 0] + sideways[:, None] * bend


def _points_numpy(frames, position, theta, curvature, arc, s):
    return _arc_points(frames[arc], position[arc], theta[arc], s, curvature[arc])


@_jit.njit
def _sinc(x):  # pragma: no cover - compiled
    """numpy.sinc of one float."""
    y = math.pi * (1.0e-20 if x == 0.0 else x)
    return math.sin(y) / y


@_jit.njit
def _points_loop(frames, position, theta, curvature, arc, s):  # pragma: no cover - compiled
    """:func:`_arc_points` of arcs ``arc`` (N,) at arc lengths ``s`` (N,), the same operations per point."""
    out = np.empty((s.shape[0], 3))
    for n in range(s.shape[0]):
        a, sn = arc[n], s[n]
        phi = curvature[a] * sn
        forward = sn * _sinc(phi / math.pi)
        sideways = sn * math.sin(0.5 * phi) * _sinc(0.5 * phi / math.pi)
        c, si = math.cos(theta[a]), math.sin(theta[a])
        for i in range(3):
            bend = c * frames[a, i, 1] + si * frames[a, i, 2]
            out[n, i] = position[a, i] + forward * frames[a, i, 0] + sideways * bend
    return out


def _points_cases(rng):
    """Rotations, rolls, curvatures (0 and straight arcs too) and arc lengths (0 included)."""
    cases = []
    for arcs, points in ((1, 1), (3, 12), (20, 300)):
        q = rng.normal(size=(arcs, 4))
        frames = quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
        curvature = np.where(rng.uniform(size=arcs) < 0.2, 0.0, rng.uniform(0.0, 0.05, arcs))
        s = rng.uniform(0.0, 40.0, points)
        s[0] = 0.0
        cases.append((frames, rng.normal(size=(arcs, 3)) * 30.0, rng.uniform(-4.0, 4.0, arcs), curvature, rng.integers(0, arcs, points), s))
    return cases


def _points(frames, position, theta, curvature, arc, s):
    """:func:`_arc_points` at ``s`` (N,) along arcs ``arc`` (N,) of the per-arc arrays (compiled when it agrees)."""
    return _jit.choose("arc points", _points_loop, _points_numpy, _points_cases)(frames, position, theta, curvature, arc, s)


# Packed distance functions take points p (..., 3) and obstacle indices i broadcastable to p's
# leading shape: ``sdf(p[:, None, :], idx[None, :])`` is the (N, k) table, ``sdf(p, idx)`` pairs.


def _pack_spheres(shapes):
    centers, radii = np.array([o.center for o in shapes]), np.array([o.radius for o in shapes])
    return lambda p, i: np.linalg.norm(p - centers[i], axis=-1) - radii[i]


def _pack_boxes(shapes):
    centers, halves = np.array([o.center for o in shapes]), np.array([0.5 * o.size for o in shapes])

    def sdf(p, i):
        q = np.abs(p - centers[i]) - halves[i]
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(np.max(q, axis=-1), 0.0)

    return sdf


def _pack_revolved(shapes):
    starts, axes = np.array([o.start for o in shapes]), np.array([o.axis for o in shapes])
    heights = np.array([o.height for o in shapes])
    r0, r1 = np.array([o.start_radius for o in shapes]), np.array([o.end_radius for o in shapes])
    return lambda p, i: frustum_sdf(p, starts[i], axes[i], heights[i], r0[i], r1[i])


def _pack_other(cls, members):
    """Any other kind through its own ``_sdf`` / ``batch_sdf`` (no packing)."""

    def sdf(p, i):
        if p.ndim == 3:  # table (N, 1, 3) x (1, k)
            return cls.batch_sdf([members[k] for k in i[0]], p[:, 0, :])
        out = np.empty(p.shape[0])
        for k in np.unique(i):
            sel = i == k
            out[sel] = members[k]._sdf(p[sel])
        return out

    return sdf


#: Kinds whose parameters are packed into arrays once per scene (the planner evaluates small subsets
#: of obstacles millions of times; ``Shape.batch_sdf`` rebuilds its arrays from the shape list on
#: every call). Other kinds go through ``batch_sdf`` on the subset.
_PACKERS = {"sphere": _pack_spheres, "box": _pack_boxes, "cylinder": _pack_revolved, "truncated_cone": _pack_revolved}


# The compiled exact distances of point-obstacle pairs (numba, when installed): per pair the same
# floating-point operations as the packed numpy distances above, and per point the same reduction
# (the first pair's distance, then numpy's minimum left to right, then the minimum with the
# workspace depth), checked against the numpy path bit for bit before use (needle_opt.model._jit).
# Obstacle codes: 0 sphere, 1 box, 2 cylinder or truncated cone.
_CODES = {"sphere": 0, "box": 1, "cylinder": 2, "truncated_cone": 2}


@_jit.njit
def _pair_distance(x, y, z, o, code, centers, radii, halves, starts, axes, heights, r0s, r1s):  # pragma: no cover - compiled
    kind = code[o]
    if kind == 0:
        return sphere_distance(x - centers[o, 0], y - centers[o, 1], z - centers[o, 2], radii[o])
    if kind == 1:
        return box_distance(x, y, z, centers[o, 0], centers[o, 1], centers[o, 2], halves[o, 0], halves[o, 1], halves[o, 2])
    return frustum_distance(x - starts[o, 0], y - starts[o, 1], z - starts[o, 2], axes[o, 0], axes[o, 1], axes[o, 2], heights[o], r0s[o], r1s[o])


@_jit.njit
def _pairs_kernel(points, pi, oi, code, centers, radii, halves, starts, axes, heights, r0s, r1s):  # pragma: no cover - compiled
    out = np.empty(pi.shape[0])
    for k in range(pi.shape[0]):
        n = pi[k]
        out[k] = _pair_distance(points[n, 0], points[n, 1], points[n, 2], oi[k], code, centers, radii, halves, starts, axes, heights, r0s, r1s)
    return out


@_jit.njit
def _values_kernel(points, arc, count, first, members, depth, floor, need, reach, spheres, sphere_radii,
                   code, centers, radii, halves, starts, axes, heights, r0s, r1s):  # pragma: no cover - compiled
    """``minimum(_values(...), floor[arc])``: per point, the minimum of the workspace depth, the
    arc's floor and the exact distances − need of the arc's near obstacles. An obstacle whose
    bounding-sphere gap − need exceeds the running minimum by more than ``reach`` (mm, far above
    rounding) cannot lower it (the gap is a lower bound of the distance) and is not evaluated; the
    nearest one by its gap is evaluated first."""
    out = np.empty(points.shape[0])
    for n in range(points.shape[0]):
        a = arc[n]
        low = minimum(depth[n], floor[a])
        b, c = first[a], count[a]
        x, y, z = points[n, 0], points[n, 1], points[n, 2]
        if c > 0:
            gaps = np.empty(c)
            best = 0
            for k in range(c):
                o = members[b + k]
                dx, dy, dz = x - spheres[o, 0], y - spheres[o, 1], z - spheres[o, 2]
                gaps[k] = math.sqrt(dx * dx + dy * dy + dz * dz) - sphere_radii[o] - need
                if gaps[k] < gaps[best]:
                    best = k
            if gaps[best] <= low + reach:
                low = minimum(low, _pair_distance(x, y, z, members[b + best], code, centers, radii, halves, starts, axes, heights, r0s, r1s) - need)
            for k in range(c):
                if k != best and gaps[k] <= low + reach:
                    low = minimum(low, _pair_distance(x, y, z, members[b + k], code, centers, radii, halves, starts, axes, heights, r0s, r1s) - need)
        out[n] = low
    return out


def _packed(obstacles) -> tuple | None:
    """The compiled distances' obstacle arrays (codes, then the parameters of every kind, indexed
    by obstacle), or None when a kind has no compiled distance."""
    codes = [_CODES.get(o.kind, -1) for o in obstacles]
    if -1 in codes:
        return None
    n = len(obstacles)
    centers, radii, halves = np.zeros((n, 3)), np.zeros(n), np.zeros((n, 3))
    starts, axes, heights, r0s, r1s = np.zeros((n, 3)), np.zeros((n, 3)), np.ones(n), np.zeros(n), np.zeros(n)
    for i, (o, c) in enumerate(zip(obstacles, codes)):
        if c == 0:
            centers[i], radii[i] = o.center, o.radius
        elif c == 1:
            centers[i], halves[i] = o.center, 0.5 * o.size
        else:
            starts[i], axes[i], heights[i], r0s[i], r1s[i] = o.start, o.axis, o.height, o.start_radius, o.end_radius
    return (np.array(codes, dtype=np.int64), centers, radii, halves, starts, axes, heights, r0s, r1s)


def _checker_cases(rng):
    """Checkers on random spheres, boxes, cylinders and cones with points near and inside them, and
    random arcs' near-obstacle lists (some arcs with none)."""
    from needle_opt.world.shapes.primitives import Box, Cylinder, Sphere, TruncatedCone

    cases = []
    for count, points in ((1, 1), (3, 5), (6, 40), (12, 200)):
        shapes = []
        for _ in range(count):
            c, r = rng.normal(size=3) * 10.0, rng.uniform(0.3, 4.0)
            kind = rng.integers(4)
            if kind == 0:
                shapes.append(Sphere(c, r))
            elif kind == 1:
                shapes.append(Box(c - rng.uniform(0.2, 3.0, 3), c + rng.uniform(0.2, 3.0, 3)))
            else:
                axis = rng.normal(size=3)
                end = c + rng.uniform(1.0, 8.0) * axis / np.linalg.norm(axis)
                shapes.append(Cylinder(c, end, r) if kind == 2 else TruncatedCone(c, end, r, rng.uniform(0.1, 4.0)))
        checker = ArcChecker(Box(np.full(3, -30.0), np.full(3, 30.0)), shapes, rng.uniform(0.0, 1.5))
        centres = bounding_spheres(shapes)[0]
        p = centres[rng.integers(0, count, points)] + rng.normal(size=(points, 3)) * rng.choice([0.0, 1.0, 6.0], (points, 1))
        arcs = max(1, points // 4)
        arc = rng.integers(0, arcs, points)
        per = rng.integers(0, count + 1, arcs)
        per[0] = 0
        members = np.concatenate([np.sort(rng.choice(count, k, replace=False)) for k in per]).astype(int)
        pi, oi = rng.integers(0, points, 3 * points), rng.integers(0, count, 3 * points)
        floor = rng.choice([PAD, 0.1, 2.0, np.inf], arcs)
        cases.append((checker, p, arc, (per, members), floor, pi, oi))
    return cases


def _compiled_values(checker, points, arc, near, floor, pi, oi):
    return checker._floored(points, arc, near, floor, compiled=True), checker._pair_sdf(points, pi, oi, compiled=True)


def _numpy_values(checker, points, arc, near, floor, pi, oi):
    return checker._floored(points, arc, near, floor, compiled=False), checker._pair_sdf(points, pi, oi, compiled=False)


def bounding_spheres(obstacles) -> tuple[np.ndarray, np.ndarray]:
    """Centres (n, 3) and radii (n,) of spheres that contain each obstacle, mm.

    Spheres and revolved shapes (cylinders, truncated cones: the sphere about the axis midpoint
    through the rim circles) get their own tight sphere; other kinds the sphere around their
    axis-aligned bounding box. Whichever of the two is smaller is used."""
    centers = np.empty((len(obstacles), 3))
    radii = np.empty(len(obstacles))
    for i, o in enumerate(obstacles):
        lo, hi = o.bounds()
        centers[i], radii[i] = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))
        if o.kind == "sphere":
            own = (np.asarray(o.center, float), float(o.radius))
        elif hasattr(o, "start_radius") and hasattr(o, "end_radius") and hasattr(o, "height"):
            own = (0.5 * (o.start + o.end), float(np.hypot(0.5 * o.height, max(o.start_radius, o.end_radius))))
        else:
            continue
        if own[1] < radii[i]:
            centers[i], radii[i] = own
    return centers, radii


class ArcChecker:
    """Certified free prefixes of needle arcs in one scene.

    Parameters
    ----------
    workspace : Box
        The centre line must stay inside it.
    obstacles : tuple of Shape
    need : float
        Required distance from the centre line to every obstacle surface, mm (needle radius +
        clearance margin + the scene's distance error bound).
    """

    def __init__(self, workspace, obstacles, need: float) -> None:
        self.workspace = workspace
        self.obstacles = tuple(obstacles)
        self.need = float(need)
        self._centers, self._radii = bounding_spheres(self.obstacles)
        # the k-d tree holds the obstacles of ordinary size; the few large ones (a wall, an organ)
        # would widen every query, so they are always compared with every point directly
        self._big = np.arange(len(self.obstacles))
        self._small = np.zeros(0, dtype=int)
        self._index = None
        if len(self.obstacles) > INDEXED:
            big = self._radii > 3.0 * float(np.median(self._radii))
            self._big, self._small = np.flatnonzero(big), np.flatnonzero(~big)
            self._index = cKDTree(self._centers[self._small])
            self._small_reach = float(self._radii[self._small].max())
        self._kind = np.empty(len(self.obstacles), dtype=int)  # kind group of each obstacle
        self._local = np.empty(len(self.obstacles), dtype=int)  # index inside its group
        self._sdfs = []
        for g, (cls, idx) in enumerate(group_by_kind(self.obstacles).items()):
            members = [self.obstacles[i] for i in idx]
            packer = _PACKERS.get(cls.kind)
            self._sdfs.append(_pack_other(cls, members) if packer is None else packer(members))
            self._kind[idx], self._local[idx] = g, np.arange(idx.size)
        self._packed = _packed(self.obstacles)  # the compiled distances' arrays (None: numpy only)
        self.evaluations = 0  # points evaluated (diagnostics)

    def _compiled(self) -> bool:
        """Whether the compiled pair distances are used (every kind has one, and they agree)."""
        return self._packed is not None and _jit.agrees("ArcChecker distances", _compiled_values, _numpy_values, _checker_cases)

    # ------------------------------------------------------------------------------------------
    def _near(self, points: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pairs (point index, obstacle index, bounding-sphere gap) with gap ``|p - c| - r`` below
        ``reach`` (N,) of the point, mm; every pair not returned has a gap of at least its reach."""
        parts = []
        if self._big.size:
            gap = np.linalg.norm(points[:, None, :] - self._centers[self._big][None], axis=-1) - self._radii[self._big][None]
            pi, bj = np.nonzero(gap < reach[:, None])
            parts.append((pi, self._big[bj], gap[pi, bj]))
        if self._index is not None and points.shape[0]:
            found = cKDTree(points).sparse_distance_matrix(self._index, float(reach.max()) + self._small_reach, output_type="ndarray")
            pi, sj = found["i"].astype(int), found["j"].astype(int)
            gap = found["v"] - self._radii[self._small][sj]
            keep = gap < reach[pi]
            parts.append((pi[keep], self._small[sj[keep]], gap[keep]))
        if not parts:
            return np.zeros(0, dtype=int), np.zeros(0, dtype=int), np.zeros(0)
        return tuple(np.concatenate(p) for p in zip(*parts))

    def _pair_sdf(self, points: np.ndarray, pi: np.ndarray, oi: np.ndarray, compiled: bool | None = None) -> np.ndarray:
        """Exact signed distance of point ``pi[k]`` to obstacle ``oi[k]``, mm (one call per kind, or
        one compiled loop; ``compiled`` None: whenever the compiled distances are used)."""
        if self._compiled() if compiled is None else compiled:
            return _pairs_kernel(points, pi, oi, *self._packed)
        d = np.empty(pi.size)
        kinds = self._kind[oi]
        for g in np.unique(kinds):
            sel = kinds == g
            d[sel] = self._sdfs[g](points[pi[sel]], self._local[oi[sel]])
        return d

    def _values(self, points: np.ndarray, arc: np.ndarray, near: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """Lower bound of clearance − need (and of the workspace depth) at points (N, 3) of arcs
        ``arc`` (N,), mm, from the obstacles near each point's arc (``near`` from :meth:`_arc_near`);
        the obstacles not evaluated are bounded by the caller's floor."""
        self.evaluations += points.shape[0]
        f = -self.workspace._sdf(points)
        count, members = near
        if members.size:
            first = np.cumsum(count) - count
            reps = count[arc]
            pk = np.repeat(np.arange(points.shape[0]), reps)
            if pk.size:
                offset = np.arange(pk.size) - np.repeat(np.cumsum(reps) - reps, reps)
                oj = members[first[arc[pk]] + offset]
                d = self._pair_sdf(points, pk, oj, compiled=False) - self.need
                has = np.flatnonzero(reps)
                # pairs are grouped by point: one reduction per group
                f[has] = np.minimum(f[has], np.minimum.reduceat(d, np.cumsum(reps)[has] - reps[has]))
        return f

    def _floored(self, points: np.ndarray, arc: np.ndarray, near: tuple[np.ndarray, np.ndarray], floor: np.ndarray,
                 compiled: bool | None = None) -> np.ndarray:
        """:meth:`_values` bounded above by ``floor[arc]`` (the caller's bound of the obstacles not
        evaluated, per arc), mm; ``compiled``: as in :meth:`_pair_sdf` (the compiled loop skips
        the near obstacles whose bounding-sphere gap shows they cannot lower the result)."""
        count, members = near
        if members.size and (self._compiled() if compiled is None else compiled):
            self.evaluations += points.shape[0]
            depth = -self.workspace._sdf(points)
            return _values_kernel(points, arc, count, np.cumsum(count) - count, members, depth, floor, self.need, 1e-6,
                                  self._centers, self._radii, *self._packed)
        return np.minimum(self._values(points, arc, near), floor[arc])

    def _arc_near(self, mid: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Obstacles whose bounding sphere comes within need + PAD of an arc's points (every point of
        arc ``a`` lies within ``half[a]`` of ``mid[a]``): counts per arc (m,) and the obstacle
        indices, grouped by arc. The others are at least PAD clear of every point of the arc."""
        m = mid.shape[0]
        if not self._radii.size:
            return np.zeros(m, dtype=int), np.zeros(0, dtype=int)
        ai, oi, _ = self._near(mid, half + self.need + PAD)
        order = np.lexsort((oi, ai))
        return np.bincount(ai, minlength=m), oi[order]

    def clearance_floor(self, points: np.ndarray, exact_below: float = PAD) -> np.ndarray:
        """Lower bound of clearance − need (and of the workspace depth) at scattered points (N, 3), mm.

        Exact where it is below ``exact_below`` (mm, at most :data:`FLOOR_REACH`), and at least
        ``min(exact, exact_below)`` elsewhere: each point is evaluated exactly only against the
        obstacles whose bounding sphere comes within need + ``exact_below`` of it, bounded by the
        bounding-sphere gap for those within need + :data:`FLOOR_REACH`, and by ``FLOOR_REACH``
        for all farther ones."""
        self.evaluations += points.shape[0]
        f = -self.workspace._sdf(points)
        if not self._radii.size:
            return f
        f = np.minimum(f, FLOOR_REACH)
        pi, oi, gap = self._near(points, np.full(points.shape[0], self.need + FLOOR_REACH))
        gap -= self.need
        close = gap < exact_below
        far = ~close
        np.minimum.at(f, pi[far], gap[far])
        if np.any(close):
            np.minimum.at(f, pi[close], self._pair_sdf(points, pi[close], oi[close]) - self.need)
        return f

    def free_lengths(self, position, quaternion, theta, length, curvature) -> np.ndarray:
        """Certified free prefix length of each arc, mm (equal to ``length`` when the whole arc is free).

        Arcs longer than :data:`WINDOW` are checked window by window (5, 10, 20, ... mm), each
        against its own nearby obstacles, and dropped at their first uncertified interval.

        Parameters
        ----------
        position : ndarray (m, 3)
            Arc start positions, mm.
        quaternion : ndarray (m, 4)
            Start orientations (body x = direction of travel).
        theta, length, curvature : ndarray (m,)
            The arcs (rad, mm, 1/mm), as in :func:`needle_opt.model.kinematics.move_arrays`.
        """
        position = np.array(position, float).reshape(-1, 3)  # copies: windows advance them in place
        quaternion = np.array(quaternion, float).reshape(-1, 4)
        m = position.shape[0]
        theta = np.broadcast_to(np.asarray(theta, float), (m,)).copy()
        length = np.broadcast_to(np.asarray(length, float), (m,))
        curvature = np.broadcast_to(np.asarray(curvature, float), (m,))
        if length.max(initial=0.0) <= WINDOW:
            return self._prefix(position, quaternion, theta, length, curvature)
        out = np.zeros(m)
        active = np.arange(m)
        done, window = 0.0, WINDOW
        while active.size:
            piece = np.minimum(window, length[active] - done)
            free = self._prefix(position[active], quaternion[active], theta[active], piece, curvature[active])
            out[active] = done + free
            go = (free >= piece - 1e-12) & (length[active] - done - piece > 1e-12)
            active = active[go]
            if not active.size:
                break
            # continue each surviving arc from its pose at the window's end (the roll is already applied)
            position[active], quaternion[active] = move_arrays(position[active], quaternion[active], theta[active], piece[go], curvature[active])
            theta[active] = 0.0
            done += window
            window *= 2.0
        return np.minimum(out, length)

    def _prefix(self, position, quaternion, theta, length, curvature) -> np.ndarray:
        """:meth:`free_lengths` of arcs checked in one batch."""
        m = position.shape[0]
        n = np.maximum(1, np.ceil(length / STEP - 1e-12).astype(int))
        h = length / n
        arc = np.repeat(np.arange(m), n + 1)
        first = np.concatenate([[0], np.cumsum(n + 1)[:-1]])
        k = np.arange(arc.size) - first[arc]
        s = k * h[arc]
        frames = quat_to_matrix(quaternion)
        points = _points(frames, position, theta, curvature, arc, s)
        # every point of arc j lies within length_j / 2 of its middle point (1-Lipschitz in s)
        mid = _points(frames, position, theta, curvature, np.arange(m), 0.5 * length)
        near = self._arc_near(mid, 0.5 * length)
        # the obstacles not evaluated are at least PAD clear of the arc: a certified lower bound that
        # never decides an interval (PAD + PAD >= any interval width STEP)
        floor = np.full(m, PAD if self._radii.size else np.inf)
        f = self._floored(points, arc, near, floor)
        # intervals [k, k + 1] of each arc
        last = np.zeros(arc.size, dtype=bool)
        last[first + n] = True
        left = np.flatnonzero(~last)
        fa, fb, ha = f[left], f[left + 1], h[arc[left]]
        bad = (fa < 0.0) | (fb < 0.0)
        unsure = ~bad & (fa + fb - ha < 0.0)
        if np.any(unsure):
            bad |= self._refine(left, unsure, arc, s, h, frames, position, theta, curvature, near, floor)
        out = length.copy()
        if np.any(bad):
            starts = s[left[bad]]
            np.minimum.at(out, arc[left[bad]], starts)
        return out

    def _refine(self, left, unsure, arc, s, h, frames, position, theta, curvature, near, floor) -> np.ndarray:
        """Subdivide uncertain intervals; return which of ``left``'s intervals are not certified."""
        ids = np.flatnonzero(unsure)  # indices into left
        j = arc[left[ids]]
        a, width = s[left[ids]], h[j]
        not_ok = np.zeros(left.size, dtype=bool)
        for _ in range(ROUNDS):
            t = np.linspace(0.0, 1.0, SPLIT + 1)
            sj = a[:, None] + width[:, None] * t[None]  # (u, SPLIT + 1)
            jj = np.repeat(j, SPLIT + 1)
            pts = _points(frames, position, theta, curvature, jj, sj.ravel())
            f = self._floored(pts, jj, near, floor).reshape(-1, SPLIT + 1)
            fa, fb = f[:, :-1], f[:, 1:]
            sub = (width / SPLIT)[:, None]
            bad = (fa < 0.0) | (fb < 0.0)
            unsure = ~bad & (fa + fb - sub < 0.0)
            not_ok[ids[bad.any(axis=1)]] = True
            keep = unsure & ~bad.any(axis=1)[:, None]
            rows, cols = np.nonzero(keep)
            if rows.size == 0:
                return not_ok
            ids, j = ids[rows], j[rows]
            a = sj[rows, cols]
            width = width[rows] / SPLIT
        not_ok[ids] = True  # still uncertain after the last round: refuse (conservative)
        return not_ok


def biarcs(pa: np.ndarray, ta: np.ndarray, pb: np.ndarray, tb: np.ndarray, ratio: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joints of biarcs from (``pa``, tangent ``ta``) to (``pb``, tangent ``tb``), vectorised.

    The biarc has control points ``q0 = pa + d1 ta`` and ``q1 = pb - d2 tb`` with ``d2 = ratio d1``
    and ``|q1 - q0| = d1 + d2``; the first arc runs from ``pa`` to the joint ``q0 + d1 u``
    (``u = (q1 - q0) / |q1 - q0|``) and leaves it along ``u``, the second ends at ``pb`` along ``tb``
    (equal tangent lengths make each piece a circular arc).

    Parameters
    ----------
    pa, ta, pb, tb : ndarray (k, 3)
        Start and end positions (mm) and unit forward tangents.
    ratio : float
        ``d2 / d1`` (> 0); 1 is the symmetric biarc.

    Returns
    -------
    joint : ndarray (k, 3)
        Joint positions, mm (nan where no biarc with positive tangent lengths exists).
    tangent : ndarray (k, 3)
        Unit tangents at the joints.
    d1 : ndarray (k,)
        First tangent length, mm.
    """
    v = pb - pa
    w = ta + ratio * tb
    a = 2.0 * ratio * (np.einsum("ij,ij->i", ta, tb) - 1.0)
    b = -2.0 * np.einsum("ij,ij->i", v, w)
    c = np.einsum("ij,ij->i", v, v)
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = np.sqrt(np.maximum(b * b - 4.0 * a * c, 0.0))
        # a <= 0 < c: exactly one positive root; for a -> 0 the stable form is 2c / (-b + disc)
        d1 = 2.0 * c / (disc - b)
        d1 = np.where(np.isfinite(d1) & (d1 > 0.0), d1, np.nan)
        q0 = pa + d1[:, None] * ta
        q1 = pb - (ratio * d1)[:, None] * tb
        u = q1 - q0
        u /= np.linalg.norm(u, axis=1, keepdims=True)
    return q0 + d1[:, None] * u, u, d1


def biarc_lengths(pa: np.ndarray, ta: np.ndarray, pb: np.ndarray, tb: np.ndarray, ratio: float, max_curvature: float, max_angle: float) -> np.ndarray:
    """Total arc length (mm) of the :func:`biarcs` joining each pair, ``inf`` where no biarc exists or
    either arc is sharper than ``max_curvature`` (1/mm) or turns by more than ``max_angle`` (rad).

    Closed form, for screening many pairs at once: an arc with equal tangent lengths ``d`` that
    turns by ``phi`` has curvature ``tan(phi / 2) / d`` and length ``phi d / tan(phi / 2)``.

    Parameters
    ----------
    pa, ta, pb, tb : ndarray (..., 3)
        Start and end positions (mm) and unit forward tangents (broadcast against each other).
    ratio : float
        ``d2 / d1`` (> 0), as in :func:`biarcs`.
    """
    pa, ta, pb, tb = np.broadcast_arrays(pa, ta, pb, tb)
    shape = pa.shape[:-1]
    joint, u, d1 = biarcs(pa.reshape(-1, 3), ta.reshape(-1, 3), pb.reshape(-1, 3), tb.reshape(-1, 3), ratio)
    ta, tb = ta.reshape(-1, 3), tb.reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        phi1 = np.arccos(np.clip(np.einsum("ij,ij->i", ta, u), -1.0, 1.0))
        phi2 = np.arccos(np.clip(np.einsum("ij,ij->i", u, tb), -1.0, 1.0))
        t1, t2 = np.tan(0.5 * phi1), np.tan(0.5 * phi2)
        d2 = ratio * d1
        ok = np.isfinite(d1) & (phi1 <= max_angle) & (phi2 <= max_angle) & (t1 <= max_curvature * d1) & (t2 <= max_curvature * d2)
        # phi / tan(phi / 2) -> 2 for a straight piece
        total = d1 * np.where(t1 > 1e-12, phi1 / np.maximum(t1, 1e-300), 2.0) + d2 * np.where(t2 > 1e-12, phi2 / np.maximum(t2, 1e-300), 2.0)
    return np.where(ok, total, np.inf).reshape(shape)


def frames_along(directions: np.ndarray) -> np.ndarray:
    """Unit quaternions (k, 4) whose body x is along each row of ``directions`` (k, 3) (roll
    arbitrary): the shortest rotation from +x, or a half turn about z for -x."""
    d = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    q = np.stack([np.zeros(d.shape[0]), -d[:, 2], d[:, 1], 1.0 + d[:, 0]], axis=-1)
    norm = np.linalg.norm(q, axis=-1)
    back = norm < 1e-9
    q[back] = (0.0, 0.0, 1.0, 0.0)
    norm[back] = 1.0
    return q / norm[:, None]


def turning_angle(ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
    """Angle between unit tangents (k, 3), rad."""
    return np.arccos(np.clip(np.einsum("ij,ij->i", ta, tb), -1.0, 1.0))

