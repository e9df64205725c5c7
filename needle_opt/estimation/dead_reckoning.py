"""The trivial estimator: the commands replayed through the model, the images ignored."""

from __future__ import annotations

from typing import Any

import numpy as np

from needle_opt.errors import InvalidInputError
from needle_opt.model.kinematics import Pose, move

__all__ = ["DeadReckoningEstimator"]


class DeadReckoningEstimator:
    """The trivial :class:`Estimator`: replays commands through the model and ignores the images.

    A reference for tests and a baseline: with a perfect plant and entry it is exact; otherwise its
    error grows without bound.
    """

    name = "dead reckoning"
    kind = "dead-reckoning"
    summary = "the commands replayed through the model, images ignored (a baseline)"

    @classmethod
    def for_trial(cls, needle: Any, config: Any, entry: Pose) -> "DeadReckoningEstimator":
        """The estimator for one trial of :func:`~needle_opt.simulate` (no settings)."""
        return cls()

    def __init__(self) -> None:
        self._pose: Pose | None = None

    def reset(self, entry_pose: Pose) -> Pose:
        if not isinstance(entry_pose, Pose):
            raise InvalidInputError(f"entry_pose must be a needle_opt.Pose, got {type(entry_pose).__name__}")
        self._pose = entry_pose
        return entry_pose

    def predict(self, command: Command) -> Pose:
        if self._pose is None:
            raise InvalidInputError("call reset(entry_pose) before predict()")
        if not all(hasattr(command, f) for f in ("theta", "length", "curvature")):
            raise InvalidInputError(f"command must be a Command (theta, length, curvature), got {type(command).__name__}")
        self._pose = move(self._pose, command.theta, command.length, command.curvature)
        return self._pose

    def update(self, measurement: np.ndarray | None) -> Pose:
        return self._pose


