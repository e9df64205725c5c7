"""Certified "no plan exists": a conservative reachable-set computation.

:func:`prove_unreachable` over-approximates the set of positions the needle's centre line can reach
from a start pose while keeping ``need`` mm (needle radius + clearance margin) from every obstacle
and staying inside the workspace. When the over-approximation misses the target, no plan exists —
for any planner, at any resolution. The computation never says "unreachable" for a reachable
target; it may fail to prove an unreachable one (then ``proved`` is False).

How it over-approximates
------------------------
The workspace is cut into cubic cells of side ``a``. A cell is *blocked* only when every point of
it is certainly too close to one obstacle: the obstacle's signed distance at the cell centre, plus
its error bound and the cell's half diagonal ``a √3 / 2`` (distances are 1-Lipschitz), is below
``need - slack``. Everything else counts as free, so the free cells cover every position a valid
centre line can occupy. A continuous centre line passes between cells that share at least a
corner, so every plan runs inside one 26-connected component of free cells: when the start's cell
and the target's cell lie in different components, no plan exists. Obstacles are rasterised lazily,
each only over its own bounding box grown by ``need``; kinds whose distance has no two-sided error
bound (e.g. meshes, whose grid distance may lie below the truth) are left out, which only enlarges
the over-approximation.

``slack`` (default 0.06 mm) keeps the proof valid for every plan the judge accepts: the verifier
allows a plan whose certified clearance is up to half its sampling spacing (0.05 mm) below the
margin.

The heading's funnel
--------------------
Before any grid is built, the start heading gives a second, local certificate. A curve with
curvature at most κ turns its tangent by at most κu over arc length u, so at arc length σ
(κσ <= π) its displacement ``d`` from the start satisfies ``|d| <= σ`` and
``d · t0 >= sin(κσ) / κ`` (the integral of cos κu): every plan longer than σ passes through this
spherical cap. When, for some σ shorter than the straight distance to the target, cubes covering
the whole cap are all blocked (as above, or wholly outside the workspace), no plan exists: the
needle is aimed into an obstacle too close to steer around.

Following the funnel
--------------------
When no single cap is wholly blocked, the funnel is followed cap by cap (every ``FLOOD_STEP`` =
1 mm of arc length up to ``FLOOD_REACH`` = 15 mm): a set of lateral cells (``FLOOD_CELL`` =
0.02 mm squares across the start heading) holds every lateral position a valid path can have at
that arc length. Between arc lengths σ and σ' the tangent stays within κu of ``t0``, so the
lateral position moves by at most ∫ sin κu du = (cos κσ − cos κσ') / κ (κσ' ≤ π/2); the next set
is the previous one grown by that much plus √2 × the cell side (a cell centre lies within half a
diagonal of the point it stands for, at both ends), cut to the cap, less the cells whose whole
part of the cap (split into axial pieces of at most 0.25 mm) is blocked as above. When the set
empties, no plan exists. Stopping early (a cap with more than ``FLOOD_MAX_CELLS`` candidate cells:
the heading is wide open) proves nothing and claims nothing.

With ``max_length`` the reachable set is also cut to the ball of that radius around the start (a
path is never shorter than the straight line).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = ["ReachabilityProof", "prove_unreachable", "TRUSTED_KINDS"]

#: Obstacle kinds whose signed distance is exact (error 0) or within ``distance_error`` on both sides.
TRUSTED_KINDS = frozenset({"sphere", "box", "cylinder", "truncated_cone", "labelmap"})
#: Arc lengths of the funnel's caps (mm): every FUNNEL_STEP up to FUNNEL_REACH.
FUNNEL_STEP, FUNNEL_REACH = 0.5, 15.0
#: Following the funnel: lateral cell side, arc-length step, farthest arc length, longest axial piece of a cell's box (mm).
FLOOD_CELL, FLOOD_STEP, FLOOD_REACH, FLOOD_PIECE = 0.02, 1.0, 15.0, 0.25
#: Following the funnel stops (unproved) when a cap holds more candidate cells than this.
FLOOD_MAX_CELLS = 20_000
#: Default largest number of cells of the grid (sets the cell size on large workspaces).
MAX_CELLS = 1_000_000


@dataclass(frozen=True)
class ReachabilityProof:
    """Outcome of :func:`prove_unreachable`.

    Attributes
    ----------
    proved : bool
        True: no centre line from the start reaches the target (certain). False: not proved.
    reason : str
        Why (one line).
    cell : float
        Cell side of the grid, mm (0 when no grid was needed).
    free_cells : int
        Cells of the start's free component (its volume over-approximates the reachable region).
    seconds : float
        Wall time, s.
    """

    proved: bool
    reason: str
    cell: float
    free_cells: int
    seconds: float


def _grid_cell(lower: np.ndarray, upper: np.ndarray, cell: float | None, max_cells: int) -> float:
    if cell is not None:
        return float(cell)
    volume = float(np.prod(upper - lower))
    return max(0.25, (volume / max_cells) ** (1.0 / 3.0))


def blocked_cells(scene, need: float, a: float, slack: float = 0.06, trusted: "_Trusted | None" = None) -> tuple[np.ndarray, np.ndarray]:
    """Cells (bool array over the workspace grid) of which every point is certainly closer than
    ``need - slack`` mm to one obstacle (see the module docstring), and the grid's lower corner."""
    lower, upper = scene.workspace.lower, scene.workspace.upper
    shape = np.maximum(1, np.ceil((upper - lower) / a - 1e-9).astype(int))
    blocked = np.zeros(tuple(shape), dtype=bool)
    half = 0.5 * math.sqrt(3.0) * a
    trusted = _Trusted(scene) if trusted is None else trusted
    # obstacles of other kinds are left out: that only enlarges the reachable set
    for o, lo, hi in zip(trusted.shapes, trusted.lo, trusted.hi):
        i0 = np.clip(np.floor((np.asarray(lo) - need - lower) / a).astype(int), 0, shape)
        i1 = np.clip(np.ceil((np.asarray(hi) + need - lower) / a).astype(int), 0, shape)
        if np.any(i1 <= i0):
            continue
        axes = [lower[k] + (np.arange(i0[k], i1[k]) + 0.5) * a for k in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        d = o._sdf(centres.reshape(-1, 3)).reshape(centres.shape[:3])
        # an upper bound of the true distance anywhere in the cell
        upper_bound = d + float(o.distance_error) + half
        blocked[i0[0] : i1[0], i0[1] : i1[1], i0[2] : i1[2]] |= upper_bound < need - slack
    return blocked, lower


class _Trusted:
    """The scene's obstacles of trusted kinds with their bounding boxes (computed once)."""

    def __init__(self, scene) -> None:
        self.shapes = [o for o in scene.obstacles if o.kind in TRUSTED_KINDS]
        boxes = [o.bounds() for o in self.shapes]
        self.lo = np.array([b[0] for b in boxes]).reshape(-1, 3)
        self.hi = np.array([b[1] for b in boxes]).reshape(-1, 3)

    def upper_clearance(self, points: np.ndarray, reach: float) -> np.ndarray:
        """Upper bound of the true clearance (mm) at points (N, 3) from the obstacles whose bounding
        box comes within ``reach`` of the points' box; ``inf`` where none does."""
        out = np.full(points.shape[0], np.inf)
        lo_p, hi_p = points.min(axis=0) - reach, points.max(axis=0) + reach
        near = np.flatnonzero(np.all(self.lo <= hi_p, axis=1) & np.all(self.hi >= lo_p, axis=1))
        for i in near:
            o = self.shapes[i]
            out = np.minimum(out, o._sdf(points) + float(o.distance_error))
        return out


def _funnel_blocked(scene, trusted: _Trusted, p0: np.ndarray, t0: np.ndarray, goal: np.ndarray, need: float, max_curvature: float | None, slack: float) -> str | None:
    """The reason line when some cap of the heading's funnel (module docstring) is wholly blocked."""
    if max_curvature is None or max_curvature <= 0.0:
        return None
    kappa = float(max_curvature)
    distance = float(np.linalg.norm(goal - p0))
    # an orthonormal frame with x along the start heading
    helper = np.eye(3)[int(np.argmin(np.abs(t0)))]
    y = helper - (helper @ t0) * t0
    y /= np.linalg.norm(y)
    z = np.cross(t0, y)
    top = min(FUNNEL_REACH, 0.999 * distance, math.pi / kappa)
    for sigma in np.arange(FUNNEL_STEP, top + 1e-9, FUNNEL_STEP):
        depth = math.sin(kappa * sigma) / kappa
        rho = math.sqrt(max(sigma * sigma - depth * depth, 0.0))
        a = float(np.clip(rho / 4.0, 0.05, 0.5))
        h = 0.5 * math.sqrt(3.0) * a
        xs = np.arange(depth - h, sigma + h + 1e-12, a)
        ls = np.arange(-rho - h, rho + h + 1e-12, a)
        X, Y, Z = np.meshgrid(xs, ls, ls, indexing="ij")
        local = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
        # cubes that may touch the cap
        keep = (np.linalg.norm(local, axis=1) <= sigma + h) & (local[:, 0] >= depth - h)
        centres = p0 + local[keep] @ np.stack([t0, y, z])
        outside = scene.workspace._sdf(centres) > h
        blocked = outside | (trusted.upper_clearance(centres, need + h) + h < need - slack)
        if np.all(blocked):
            return (
                f"the start heading runs into an obstacle too close to steer around: every curvature-bounded path "
                f"(κmax {kappa:.4g} 1/mm) is within {need:.2f} mm of an obstacle or outside the workspace at arc length {sigma:.2f} mm"
            )
    return None


def _funnel_flood(scene, trusted: _Trusted, p0: np.ndarray, t0: np.ndarray, goal: np.ndarray, need: float, max_curvature: float | None, slack: float) -> str | None:
    """The reason line when the heading's funnel, followed cap by cap, runs out of free room
    (module docstring, "Following the funnel"); ``None`` when it does not."""
    if max_curvature is None or max_curvature <= 0.0:
        return None
    kappa = float(max_curvature)
    distance = float(np.linalg.norm(goal - p0))
    top = min(FLOOD_REACH, 0.999 * distance, 0.5 * math.pi / kappa)
    sigmas = np.arange(FLOOD_STEP, top + 1e-9, FLOOD_STEP)
    if sigmas.size == 0:
        return None
    a = FLOOD_CELL
    helper = np.eye(3)[int(np.argmin(np.abs(t0)))]
    y = helper - (helper @ t0) * t0
    y /= np.linalg.norm(y)
    z = np.cross(t0, y)
    fudge = math.sqrt(2.0) * a  # two cell centres are at most this farther apart than the points they hold
    # lateral grid (y, z), cell (0, 0) centred on the start; wide enough for every cap and the dilations
    rho_top = math.sqrt(max(top * top - (math.sin(kappa * top) / kappa) ** 2, 0.0))
    half = int(math.ceil((rho_top + sigmas.size * fudge) / a)) + 2
    coords = (np.arange(2 * half + 1) - half) * a
    reach = np.zeros((2 * half + 1,) * 2, dtype=bool)
    reach[half, half] = True
    previous = 0.0
    for sigma in sigmas:
        depth = math.sin(kappa * sigma) / kappa
        rho = math.sqrt(max(sigma * sigma - depth * depth, 0.0))
        # lateral move over (previous, sigma]: at most the integral of sin(kappa u) (the tangent is within kappa u of t0)
        move = (math.cos(kappa * previous) - math.cos(kappa * sigma)) / kappa + fudge
        rows, cols = np.nonzero(reach)
        pad = int(math.ceil(move / a)) + 1
        r0, r1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, reach.shape[0])
        c0, c1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, reach.shape[1])
        crop = reach[r0:r1, c0:c1]
        near = ndimage.distance_transform_edt(~crop, sampling=a) <= move + 1e-12
        yy, zz = np.meshgrid(coords[r0:r1], coords[c0:c1], indexing="ij")
        radial = np.hypot(yy, zz)
        candidate = near & (radial <= rho + a / math.sqrt(2.0))
        ci, cj = np.nonzero(candidate)
        if ci.size > FLOOD_MAX_CELLS:
            return None  # wide open: stopping is always sound (nothing is claimed), and it bounds the work
        if ci.size:
            lat_lo = np.maximum(radial[ci, cj] - a / math.sqrt(2.0), 0.0)
            x_hi = np.sqrt(np.maximum(sigma * sigma - lat_lo * lat_lo, depth * depth))
            x_lo = np.full_like(x_hi, depth)
            pieces = np.maximum(1, np.ceil((x_hi - x_lo) / FLOOD_PIECE - 1e-9).astype(int))
            owner = np.repeat(np.arange(ci.size), pieces)
            k = np.arange(owner.size) - np.repeat(np.cumsum(pieces) - pieces, pieces)
            length = (x_hi - x_lo)[owner] / pieces[owner]
            x_mid = x_lo[owner] + (k + 0.5) * length
            h = 0.5 * np.sqrt(2.0 * a * a + length * length)
            centres = p0 + x_mid[:, None] * t0 + yy[ci, cj][owner, None] * y + zz[ci, cj][owner, None] * z
            outside = scene.workspace._sdf(centres) > h
            piece_blocked = outside | (trusted.upper_clearance(centres, need + float(h.max())) + h < need - slack)
            free_cell = np.zeros(ci.size, dtype=bool)
            np.logical_or.at(free_cell, owner, ~piece_blocked)
            candidate[ci[~free_cell], cj[~free_cell]] = False
        reach[:] = False
        reach[r0:r1, c0:c1] = candidate
        if not reach.any():
            return (
                f"the start heading leads into obstacles too close to steer around: every curvature-bounded path "
                f"(κmax {kappa:.4g} 1/mm) is within {need:.2f} mm of an obstacle or outside the workspace by arc length {sigma:.1f} mm"
            )
        previous = sigma
    return None


def prove_unreachable(
    scene,
    start,
    target,
    need: float,
    max_curvature: float | None = None,
    *,
    max_length: float | None = None,
    cell: float | None = None,
    max_cells: int = MAX_CELLS,
    slack: float = 0.06,
) -> ReachabilityProof:
    """Try to prove that no centre line from ``start`` reaches ``target`` (see the module docstring).

    Parameters
    ----------
    scene : Scene
    start : Pose
        Forward start pose (position and heading).
    target : array_like (3,)
        Target point, mm.
    need : float
        Required distance from the centre line to every obstacle surface, mm (needle radius +
        clearance margin).
    max_curvature : float, optional
        κmax, 1/mm (the heading's funnel needs it; the connectivity test holds for any curvature).
    max_length : float, optional
        Largest inserted length, mm.
    cell : float, optional
        Cell side, mm (default: the smallest that keeps the grid under ``max_cells`` cells, at least 0.25).
    slack : float
        Clearance tolerance of the judge the proof must cover, mm (>= 0).

    Returns
    -------
    ReachabilityProof
    """
    t0 = time.perf_counter()
    p0 = np.asarray(start.position, float)
    goal = np.asarray(target, float)
    if max_length is not None and float(np.linalg.norm(goal - p0)) > max_length:
        return ReachabilityProof(True, f"the target is {np.linalg.norm(goal - p0):.1f} mm from the start, farther than the largest insertion {max_length:g} mm", 0.0, 0, time.perf_counter() - t0)
    trusted = _Trusted(scene)
    funnel = _funnel_blocked(scene, trusted, p0, np.asarray(start.tangent, float), goal, need, max_curvature, slack)
    if funnel is None:
        funnel = _funnel_flood(scene, trusted, p0, np.asarray(start.tangent, float), goal, need, max_curvature, slack)
    if funnel is not None:
        return ReachabilityProof(True, funnel, 0.0, 0, time.perf_counter() - t0)
    lower, upper = scene.workspace.lower, scene.workspace.upper
    a = _grid_cell(lower, upper, cell, max_cells)
    blocked, _ = blocked_cells(scene, need, a, slack, trusted)
    shape = np.array(blocked.shape)

    def index(point):
        return tuple(np.clip(np.floor((point - lower) / a).astype(int), 0, shape - 1))

    s, t = index(p0), index(goal)
    if blocked[s]:
        return ReachabilityProof(True, f"the start's {a:.2f} mm cell lies wholly within {need:.2f} mm of an obstacle", a, 0, time.perf_counter() - t0)
    if blocked[t]:
        return ReachabilityProof(True, f"the target's {a:.2f} mm cell lies wholly within {need:.2f} mm of an obstacle", a, 0, time.perf_counter() - t0)
    free = ~blocked
    if max_length is not None:  # the ball of radius max_length (+ the cell's half diagonal) around the start
        axes = [lower[k] + (np.arange(shape[k]) + 0.5) * a - p0[k] for k in range(3)]
        r2 = axes[0][:, None, None] ** 2 + axes[1][None, :, None] ** 2 + axes[2][None, None, :] ** 2
        free &= r2 <= (max_length + 0.5 * math.sqrt(3.0) * a) ** 2
    labels, _ = ndimage.label(free, structure=np.ones((3, 3, 3), dtype=bool))
    component = labels[s]
    size = int(np.count_nonzero(labels == component))
    if labels[t] != component:
        return ReachabilityProof(
            True,
            f"the target is not connected to the start through free space: obstacles grown by the needle radius + margin ({need:.2f} mm) seal it off "
            f"(certified on {a:.2f} mm cells; the start's free region is {size * a ** 3 / 1000.0:.1f} cm³)",
            a,
            size,
            time.perf_counter() - t0,
        )
    return ReachabilityProof(False, f"the target lies in the start's free region ({a:.2f} mm cells)", a, size, time.perf_counter() - t0)
