r"""The nearest point of a tip's one-arc reachable set to a target, in closed form.

A tip can reach, with one forward arc of curvature at most :math:`\kappa` (turning at most
:math:`\pi`), exactly the points of eq. (1) (:func:`needle_opt.model.kinematics.is_reachable`): body
:math:`x \ge 0` and :math:`2\rho \le \kappa |p|^2`, with :math:`\rho = \sqrt{p_y^2 + p_z^2}`.
Near the tip its boundary is the horn torus swept by the tangent circle of radius
:math:`r = 1/\kappa` about the heading. A target inside that torus (it would need a curvature above
:math:`\kappa`) is nearest, among the reachable points, to the point of the tangent circle in
the *meridian plane* (the plane through the heading axis and the target):

.. math::

    P = C + r \frac{T - C}{|T - C|}, \qquad \text{miss} = r - |T - C|,

with :math:`C` the circle's centre (at :math:`r` from the tip along the target's side direction).
Why: the reachable set is a solid of revolution about the heading, so its nearest point to
:math:`T` lies in :math:`T`'s meridian half-plane; there the set is the quarter plane
:math:`x \ge 0` less the open disc of radius :math:`r` about :math:`C`; :math:`T` lies inside
that disc, and the radial projection onto its circle is the nearest point outside the disc — and
it is reachable (:math:`x_P > 0` because :math:`x_T > 0`, so the arc turns less than
:math:`\pi`). The same :math:`P` is also the nearest point of *any* curvature-bounded path shorter
than :math:`\pi / \kappa` (the ball lemma: such a path cannot enter the balls of radius :math:`r`
tangent at the tip), so a multi-arc plan of that length cannot do better either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from needle_opt._validation import as_array, as_float
from needle_opt.errors import InvalidInputError
from needle_opt.model.kinematics import Pose, Triplet, triplets_arrays

__all__ = ["NearestReach", "nearest_reachable", "REACHABLE", "OUT_OF_REACH", "BEHIND", "AT_TIP"]

REACHABLE = "reachable"
OUT_OF_REACH = "out of reach"
BEHIND = "behind"
AT_TIP = "at tip"


@dataclass(frozen=True, eq=False)
class NearestReach:
    """Outcome of :func:`nearest_reachable`.

    Attributes
    ----------
    status : str
        :data:`REACHABLE` (one arc within the curvature limit ends at the target), :data:`OUT_OF_REACH`
        (the target is ahead but inside the max-curvature torus), :data:`BEHIND` (body ``x <= 0`` and
        not reachable: only an arc turning by about π or more could come nearer) or :data:`AT_TIP`.
    point : ndarray, shape (3,)
        The reachable point nearest the target (world, mm): the target itself when reachable, the
        tangent-circle point above when out of reach, the tip when behind or at the tip.
    arc : Triplet or None
        ``(theta rad, length mm, curvature 1/mm)`` of the one arc from the pose ending at ``point``;
        None when behind or at the tip (no forward arc is proposed).
    miss : float
        Distance from ``point`` to the target, mm (0 when reachable).
    """

    status: str
    point: np.ndarray
    arc: Triplet | None
    miss: float

    @property
    def reachable(self) -> bool:
        """The target itself is reached (by one arc, or it is the tip)."""
        return self.status in (REACHABLE, AT_TIP)


def nearest_reachable(pose: Pose, target: Any, max_curvature: float) -> NearestReach:
    """The point of ``pose``'s one-arc reachable set nearest ``target``, the arc to it and the miss.

    Parameters
    ----------
    pose : Pose
        Tip pose (position mm, body-to-world quaternion).
    target : array_like, shape (3,)
        Target point, world mm.
    max_curvature : float
        Curvature limit κ of the arc, 1/mm (> 0, finite).

    Returns
    -------
    NearestReach
        Status, nearest point (3,), arc and miss distance (mm). Degenerate cases: a target at the
        tip is :data:`AT_TIP` (no arc); a target on the heading axis ahead is reached straight
        (curvature 0); a target behind the tip's normal plane (body ``x <= 0``) that eq. (1) does not
        reach is :data:`BEHIND`: no arc, the tip as the point and its distance as the miss (what
        stopping gives; a U-turn that might come nearer is never proposed).

    Raises
    ------
    InvalidInputError
        ``pose`` not a :class:`Pose`, ``target`` not a finite (3,) array, or ``max_curvature`` not a
        positive finite number (the message names the field and the value).
    """
    if not isinstance(pose, Pose):
        raise InvalidInputError(f"pose must be a needle_opt.Pose, got {type(pose).__name__}")
    target = as_array("target", target, (3,))
    kappa = as_float("max_curvature", max_curvature, positive=True)
    body = pose.to_body(target[None])[0]
    x, rho = float(body[0]), math.hypot(float(body[1]), float(body[2]))
    distance2 = x * x + rho * rho
    if distance2 == 0.0:
        return NearestReach(AT_TIP, pose.position.copy(), None, 0.0)
    if x >= 0.0 and 2.0 * rho <= kappa * distance2:  # eq. (1), the same test as reachable_arrays
        theta, length, curvature = (float(v) for v in triplets_arrays(pose.position, pose.quaternion, target))
        return NearestReach(REACHABLE, target.copy(), Triplet(theta, length, curvature), 0.0)
    if x <= 0.0:
        return NearestReach(BEHIND, pose.position.copy(), None, math.sqrt(distance2))
    # ahead and inside the torus, so rho > kappa |p|^2 / 2 > 0 and the meridian plane is defined;
    # in it (coordinates x, rho) the circle's centre is (0, r) and |T - C| >= x > 0
    radius = 1.0 / kappa
    dx, drho = x, rho - radius
    norm = math.hypot(dx, drho)
    # r - |T - C| without the cancellation of two near-equal lengths when r >> |T|
    miss = (2.0 * rho * radius - distance2) / (radius + norm)
    px, prho = radius * dx / norm, radius + radius * drho / norm
    # the circle from the tip (tangent +x) is r (sin phi, 1 - cos phi): P - C = r (sin phi, -cos phi)
    phi = math.atan2(dx, -drho)  # in (0, pi) since dx > 0
    theta = math.atan2(float(body[2]), float(body[1]))
    side = np.array([0.0, math.cos(theta), math.sin(theta)])
    point = pose.position + pose.rotation_matrix @ (np.array([px, 0.0, 0.0]) + prho * side)
    return NearestReach(OUT_OF_REACH, point, Triplet(theta, phi * radius, kappa), miss)
