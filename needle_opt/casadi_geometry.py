"""Signed distances of the scene primitives written in CasADi, for the smoothing NLP.

They are the same exact formulas as :mod:`needle_opt.scene` (tested against them), built from
``fmin``/``fmax``/``sqrt``: piecewise smooth, with a tiny ``eps`` inside square roots so their
derivatives exist at the axis and on edges. Where a clearance constraint is active the distance is
about the needle radius plus margin (> 0), far from those points, so IPOPT sees smooth functions.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["signed_distance"]

_EPS = 1e-12


def _norm(v):
    return ca.sqrt(ca.sumsqr(v) + _EPS)


def _segment_distance_2d(px, py, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    t = ca.fmin(ca.fmax(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
    ex, ey = px - ax - t * dx, py - ay - t * dy
    return ca.sqrt(ex * ex + ey * ey + _EPS)


def _frustum(p, start, axis, height, r0, r1):
    rel = p - ca.DM(start)
    t = ca.dot(rel, ca.DM(axis))
    rho = _norm(rel - t * ca.DM(axis))
    d_bottom = _segment_distance_2d(rho, t, 0.0, 0.0, r0, 0.0)
    d_side = _segment_distance_2d(rho, t, r0, 0.0, r1, height)
    d_top = _segment_distance_2d(rho, t, r1, height, 0.0, height)
    unsigned = ca.fmin(ca.fmin(d_bottom, d_side), d_top)
    # inside <=> below the slanted side and between the caps; the sign flips where unsigned = 0,
    # so the signed distance stays continuous
    side = rho - (r0 + (r1 - r0) * t / height)
    inside = ca.logic_and(ca.logic_and(t >= 0, t <= height), side <= 0)
    return ca.if_else(inside, -unsigned, unsigned)


def signed_distance(obstacle, p):
    """CasADi expression of ``obstacle``'s exact signed distance (mm) at the 3-vector ``p``."""
    kind = obstacle.kind
    if kind == "sphere":
        return _norm(p - ca.DM(obstacle.center)) - obstacle.radius
    if kind == "box":
        q = ca.fabs(p - ca.DM(obstacle.center)) - ca.DM(0.5 * obstacle.size)
        outside = _norm(ca.fmax(q, 0.0))
        return outside + ca.fmin(ca.mmax(q), 0.0)
    if kind in ("cylinder", "truncated_cone"):
        return _frustum(p, obstacle.start, obstacle.axis, obstacle.height, obstacle.start_radius, obstacle.end_radius)
    raise TypeError(f"unsupported obstacle kind {kind!r}")  # unreachable: Scene validates kinds


def distance_function(obstacles) -> ca.Function:
    """A CasADi Function ``p (3,) -> distances (n_obstacles,)``."""
    p = ca.SX.sym("p", 3)
    return ca.Function("obstacle_distances", [p], [ca.vertcat(*[signed_distance(o, p) for o in obstacles])])


def _self_check(scene, points: np.ndarray) -> float:
    """Largest difference between the CasADi and the numpy distances on ``points`` (for tests)."""
    f = distance_function(scene.obstacles)
    values = np.array([np.array(f(pt)).ravel() for pt in points])
    return float(np.max(np.abs(values - scene.obstacle_distances(points))))
