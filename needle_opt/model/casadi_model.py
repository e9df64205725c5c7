r"""The needle model in CasADi, shared by the smoother and the receding-horizon controller.

Arc dynamics
    A constant-curvature segment of length ``s`` with curvature *vector* ``u = (u_y, u_z)`` (body
    y–z plane of a roll-free frame: curvature ``|u|`` towards body direction ``(0, u_y, u_z)``) has
    body angular velocity ``omega = (0, -u_z, u_y)``. With ``phi = s omega`` and ``a = |phi|`` the
    exact relative motion is

    .. math::

        R_{rel} = I + s_1 [\phi] + c_1 [\phi]^2, \qquad
        p_{rel} = s \left(e_x + c_1 \phi \times e_x + c_2 \phi \times (\phi \times e_x)\right),

    :math:`s_1 = \sin a / a`, :math:`c_1 = (1 - \cos a)/a^2`, :math:`c_2 = (a - \sin a)/a^3`, each
    evaluated as a power series in :math:`a^2` (7 terms: truncation below 1e-10 relative for
    ``a <= 1``), so the expressions are smooth at ``u = 0`` and exact arcs for the arc angles the
    callers allow (``s |u| <= 1``). The curvature vector has no bevel-angle wrap-around.
Distances
    :func:`distances` stacks every obstacle's own ``shape.casadi_distance(p)``
    (:mod:`needle_opt.world.shapes.primitives`); :func:`soft_min` is a smooth lower bound of their minimum.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import casadi as ca

__all__ = ["skew", "arc", "quat_to_matrix", "distances", "distance_function", "soft_min", "ARC_ANGLE_LIMIT"]

#: Largest arc angle ``s |u|`` (rad) for which :func:`arc`'s series are exact to ~1e-10.
ARC_ANGLE_LIMIT = 1.0

_TERMS = 7
_S1 = [(-1) ** n / math.factorial(2 * n + 1) for n in range(_TERMS)]
_C1 = [(-1) ** n / math.factorial(2 * n + 2) for n in range(_TERMS)]
_C2 = [(-1) ** n / math.factorial(2 * n + 3) for n in range(_TERMS)]


def _series(a2: Any, coefficients: Sequence[float]) -> Any:
    """Horner evaluation of ``sum c_n a2^n``."""
    out = coefficients[-1]
    for c in coefficients[-2::-1]:
        out = c + a2 * out
    return out


def skew(v: Any) -> Any:
    """The 3x3 cross-product matrix ``[v]`` of a 3-vector (``[v] w = v × w``)."""
    return ca.vertcat(
        ca.horzcat(0, -v[2], v[1]),
        ca.horzcat(v[2], 0, -v[0]),
        ca.horzcat(-v[1], v[0], 0),
    )


def arc(u: Any, s: Any) -> tuple[Any, Any]:
    """Relative rotation (3x3) and displacement (3,) of an arc of length ``s`` mm with curvature vector ``u`` (2,) 1/mm.

    Both are in the frame at the arc's start: the end pose is ``(p + R @ displacement, R @ rotation)``.
    The frame is roll-free (it does not rotate about its own x axis), so the end frame's x axis is
    the tangent and its y axis is *not* the bevel direction of a rolled needle.
    """
    phi = s * ca.vertcat(0, -u[1], u[0])
    a2 = ca.sumsqr(phi)
    k = skew(phi)
    rotation = ca.DM.eye(3) + _series(a2, _S1) * k + _series(a2, _C1) * (k @ k)
    ex = ca.DM([1.0, 0.0, 0.0])
    c1 = ca.cross(phi, ex)
    displacement = s * (ex + _series(a2, _C1) * c1 + _series(a2, _C2) * ca.cross(phi, c1))
    return rotation, displacement


def quat_to_matrix(q: Any) -> Any:
    """Rotation matrix (3x3) of a unit quaternion ``[x, y, z, w]`` (scalar last), as a CasADi expression."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        ca.horzcat(2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        ca.horzcat(2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def distances(obstacles: Sequence[Any], p: Any) -> list[Any]:
    """Signed distances (mm) of the symbolic point ``p`` (3,) to each obstacle, one expression per obstacle.

    Each obstacle supplies its own expression (``shape.casadi_distance``), so any registered kind works.
    """
    return [obstacle.casadi_distance(p) for obstacle in obstacles]


def distance_function(obstacles: Sequence[Any]) -> ca.Function:
    """A CasADi Function ``p (3,) -> signed distances (n_obstacles,)`` in mm."""
    p = ca.SX.sym("p", 3)
    return ca.Function("obstacle_distances", [p], [ca.vertcat(*distances(obstacles, p))])


def soft_min(values: Sequence[Any], sharpness: float) -> Any:
    """Smooth lower bound of ``min(values)``: ``m - ln(sum exp(-b (v - m))) / b`` with ``m = min``.

    It is at most ``ln(len(values)) / sharpness`` below the minimum. Shifting by the hard minimum
    keeps the exponentials in range; the expression is still smooth (the identity holds for any
    shift).
    """
    hard = values[0]
    for v in values[1:]:
        hard = ca.fmin(hard, v)
    total = 0
    for v in values:
        total += ca.exp(-sharpness * (v - hard))
    return hard - ca.log(total) / sharpness
