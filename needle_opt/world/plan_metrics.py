"""Descriptive metrics of an insertion plan (entry pose + forward triplets), for studies and benchmarks."""

from __future__ import annotations

import math
import numpy as np

from needle_opt.world.verify import replay

__all__ = ["plan_metrics"]


def plan_metrics(plan, rotation_threshold: float = math.radians(5.0)) -> dict[str, float]:
    """Length, curvature and clearance figures of a :class:`~needle_opt.plan.Plan`.

    Returns
    -------
    dict
        ``length_mm``; ``max_curvature_per_mm``; ``min_clearance_mm`` (needle surface to obstacle,
        exact, sampled every 0.1 mm); ``curvature_variation_per_mm``: the sum over consecutive arcs
        of ``|u_{k+1} - u_k|``, the change of the curvature vector (magnitude and bevel direction,
        1/mm); ``reorientations``: the number of bevel rotations larger than ``rotation_threshold``
        rad before arcs that actually bend (curvature > 5 % of ``max_curvature``).
    """
    scene, max_curvature = plan.scene, plan.needle.max_curvature
    controls = np.asarray([tuple(t) for t in plan.triplets], dtype=float).reshape(-1, 3)
    theta, length, kappa = controls.T
    dense = replay(plan.entry, controls, spacing=0.1)
    clearance = float(scene.clearance(dense).min() - plan.needle.radius) if scene.obstacles else math.inf
    # arc k bends along its rolled y axis: u_k = (kappa_k, 0); arc k+1 is rolled by theta_{k+1} from it
    variation = float(np.sum(np.abs(kappa[1:] * np.exp(1j * theta[1:]) - kappa[:-1]))) if len(kappa) > 1 else 0.0
    wrapped = np.abs(np.angle(np.exp(1j * theta)))
    reorientations = int(np.sum((wrapped > rotation_threshold) & (kappa > 0.05 * max_curvature)))
    return {
        "length_mm": float(length.sum()),
        "max_curvature_per_mm": float(kappa.max()),
        "min_clearance_mm": clearance,
        "curvature_variation_per_mm": variation,
        "reorientations": reorientations,
    }
