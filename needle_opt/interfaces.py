"""What the closed loop is made of: the :class:`Command` a controller returns, and the
:class:`Controller`, :class:`Estimator` and :class:`Replanner` protocols the simulator depends on
(never on a class).

One argument order everywhere: ``(theta, length, curvature)`` — as :class:`~needle_opt.Triplet`
and :func:`~needle_opt.kinematics.move`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from .errors import InvalidInputError
from .kinematics import Pose, move

__all__ = [
    "Command",
    "OK",
    "FALLBACK",
    "LOST",
    "STOP_STATUSES",
    "Controller",
    "Estimator",
    "DeadReckoningEstimator",
    "Replanner",
    "ReplanResult",
]

OK = "ok"
FALLBACK = "fallback"  #: the controller could not solve and re-used its previous plan
LOST = "lost"  #: the estimate is too uncertain to steer with; the insertion must stop

#: Statuses on which the simulator stops the insertion (a safety stop, never "reached").
STOP_STATUSES = frozenset({LOST})


class Command(NamedTuple):
    """One duty-cycle step: rotate the bevel by ``theta`` (rad), then insert ``length`` (mm) at
    effective ``curvature`` (1/mm, in ``[0, max_curvature]``; eq. 3 turns it into a duty cycle).

    ``status`` is ``"ok"``, or a reason the controller could not steer normally: ``"fallback"``
    (counted by the simulator) or ``"lost"`` (the simulator stops the insertion).
    """

    theta: float
    length: float
    curvature: float
    status: str = OK


@runtime_checkable
class Controller(Protocol):
    """What the closed-loop simulator needs from a controller.

    ``needle`` is the :class:`~needle_opt.Needle` it steers (the simulator refuses a different one).
    ``reset(plan_or_path)`` is called once per insertion with the :class:`~needle_opt.Plan` (or a
    bare forward :class:`~needle_opt.Path`). ``step(estimate, inserted_length)`` gets the current tip
    estimate (a :class:`~needle_opt.Pose`; a :class:`~needle_opt.estimation.PoseEstimate` also
    carries its covariance) and the inserted length in mm, and returns the next :class:`Command`.
    """

    name: str

    def reset(self, plan_or_path: Any) -> None: ...

    def step(self, estimate: Pose, inserted_length: float) -> Command: ...


@runtime_checkable
class Estimator(Protocol):
    """What the closed-loop simulator needs from a state estimator.

    ``reset(entry_pose)`` starts an insertion at the planned entry; ``predict(command)`` propagates
    through the command the needle executed; ``update(measurement)`` takes a measured tip position
    (3,) in mm, or ``None`` for a missing frame, and returns the current estimate (a :class:`Pose`).
    """

    def reset(self, entry_pose: Pose) -> Pose: ...

    def predict(self, command: Command) -> Pose: ...

    def update(self, measurement: np.ndarray | None) -> Pose: ...


class DeadReckoningEstimator:
    """The trivial :class:`Estimator`: replays commands through the model and ignores the images.

    A reference for tests and a baseline: with a perfect plant and entry it is exact; otherwise its
    error grows without bound.
    """

    name = "dead reckoning"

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


@dataclass(frozen=True)
class ReplanResult:
    """Outcome of one :meth:`Replanner.replan`.

    Attributes
    ----------
    success : bool
    message : str
        How the plan was found, or why not.
    plan : Plan or None
        The new plan (entry = the estimated tip pose) when ``success``.
    seconds : float
        Wall time of the replan, s.
    """

    success: bool
    message: str
    plan: Any
    seconds: float


@runtime_checkable
class Replanner(Protocol):
    """What the simulator needs to replan: ``replan(estimate, remaining_length, plan, rng)``.

    ``estimate`` is the current tip estimate (a :class:`Pose`, possibly carrying a covariance and a
    curvature scale), ``remaining_length`` the insertion still allowed (mm), ``plan`` the plan being
    followed (its scene, needle and target are the ones to plan for), ``rng`` the source of any
    randomness. Returns a :class:`ReplanResult`.
    """

    def replan(self, estimate: Pose, remaining_length: float, plan: Any, rng: np.random.Generator) -> ReplanResult: ...
