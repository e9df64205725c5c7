"""The controller protocol shared by every path-following controller, and helpers they share.

The simulator (:func:`needle_opt.sim.simulate`) duck-types against :class:`Controller`; it never
imports this package.
"""

from __future__ import annotations

import math
from typing import Any, Protocol, runtime_checkable

import numpy as np

from needle_opt._validation import as_float
from needle_opt.command import FALLBACK, LOST, OK, Command
from needle_opt.errors import InvalidInputError, OptionsError
from needle_opt.kinematics import Pose
from needle_opt.path import Path

__all__ = ["Controller", "Command", "OK", "FALLBACK", "LOST", "estimate_is_lost", "reference_path", "check_gain", "bevel_rotation", "position_sigma"]


@runtime_checkable
class Controller(Protocol):
    """What the closed-loop simulator needs from a controller.

    ``reset(path)`` is called once per insertion with the forward reference path.
    ``step(estimate, inserted_length)`` gets the current tip estimate (a :class:`Pose`, normally
    a :class:`~needle_opt.estimation.PoseEstimate` carrying its covariance) and the inserted
    length in mm. It returns the next :class:`Command`.
    """

    name: str

    def reset(self, path: Path) -> None: ...

    def step(self, estimate: Pose, inserted_length: float) -> Command: ...


def position_sigma(estimate: Pose) -> float | None:
    """Largest 1-sigma position uncertainty (mm) of an estimate carrying a covariance, ``inf`` for
    a non-finite covariance, ``None`` for a plain :class:`Pose`."""
    covariance = getattr(estimate, "covariance", None)
    if covariance is None:
        return None
    block = np.asarray(covariance)[:3, :3]
    if not np.all(np.isfinite(block)):
        return math.inf
    return math.sqrt(max(float(np.linalg.eigvalsh(block)[-1]), 0.0))


def estimate_is_lost(estimate: Pose, max_position_sigma: float) -> bool:
    """True when the estimate's covariance says the tip position is not known to within
    ``max_position_sigma`` mm (1 sigma, worst direction), or the covariance is not finite."""
    sigma = position_sigma(estimate)
    return sigma is not None and sigma > max_position_sigma


def reference_path(path: Any, spacing: float) -> Path:
    """Validate a reference path and make its poses at most ``spacing`` mm apart (exact arcs).

    Nearest-point queries work on the chords between poses, so a dense path keeps them exact to
    the sagitta ``kappa spacing^2 / 8``.
    """
    if not isinstance(path, Path):
        raise InvalidInputError(f"path must be a needle_opt.Path, got {type(path).__name__}")
    if np.max(path.segment_lengths) > spacing * (1.0 + 1e-9):
        return path.interpolate(spacing)
    return path


def bevel_rotation(theta: float, one_way: bool) -> float:
    """The commanded bevel rotation: the shortest one in (-pi, pi], or the same rotation turned
    the way duty cycling spins the shaft, in [0, 2 pi). One-way commands never reverse the shaft,
    so torsional backlash between base and tip (a dead band on every reversal) never acts."""
    return theta % (2.0 * math.pi) if one_way else theta


def check_gain(name: str, value: Any, *, positive: bool = False) -> float:
    return as_float(name, value, OptionsError, positive=positive, nonnegative=not positive)


def check_estimate(estimate: Any) -> Pose:
    if not isinstance(estimate, Pose):
        raise InvalidInputError(f"estimate must be a needle_opt.Pose, got {type(estimate).__name__}")
    return estimate
