"""The seams: the :class:`Command` a controller returns; the :class:`Controller`,
:class:`Estimator` (with the :class:`Estimate` it returns), :class:`Planner` and :class:`Replanner`
protocols the simulator, the experiments and the CLI depend on (never on a class); and
:func:`find_family`, which finds every member of a family by its ``kind`` by scanning its folder.

One argument order everywhere: ``(theta, length, curvature)`` — as :class:`~needle_opt.Triplet`
and :func:`~needle_opt.model.kinematics.move`.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from needle_opt.errors import OptionsError
from needle_opt.model.kinematics import Pose

__all__ = [
    "Command",
    "OK",
    "FALLBACK",
    "LOST",
    "STOP_STATUSES",
    "Controller",
    "Estimate",
    "Estimator",
    "Planner",
    "Replanner",
    "find_family",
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
class Estimate(Protocol):
    """What an estimator returns and controllers read: a tip pose, and optionally what else it knows.

    Required: ``position`` (3,) mm and ``quaternion`` (4,) scalar-last, as a :class:`Pose` has (an
    estimator may return a plain :class:`Pose`). Optional attributes the loop and the controllers
    read when present (``getattr(estimate, name, default)``):

    ``covariance`` (6, 6)
        Pose covariance, ``[δp (world, mm), δφ (body, rad)]``; recorded per frame, and the MPC and
        the look-ahead law's "lost" check use it. Default: unknown (NaN rows in the trial).
    ``applied_curvature_scale`` : float
        The scale the controllers should apply to κ (1.0: nominal). Default 1.
    ``applied_torsional_lag``, ``applied_roll_offset`` : float, rad
        The torsional lag and roll bias controllers compensate. Default 0.
    """

    position: np.ndarray
    quaternion: np.ndarray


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

    # Optional, read by the simulator when present:
    #   last_update.accepted : bool  -- the last frame was fused (False: gated out as an outlier)
    #   last_update.jump : bool      -- the last frame revealed a tissue shift (the tip jumped)
    # and, to be found by name (``SimConfig(estimator=kind)``, ``--estimator``):
    #   kind : str                   -- the unique registry key (class attribute)
    #   for_trial(needle, config, entry) -> estimator  -- classmethod building one for a trial


@runtime_checkable
class Planner(Protocol):
    """What the CLI and the studies need from a planner (``rrt/``: one module per planner).

    Built as ``cls(scene, needle, options)``; ``plan(rng, start=None)`` returns a result with
    ``success``, ``status``, ``message``, ``plan`` (a :class:`~needle_opt.Plan` or ``None``) and
    ``seconds``. ``kind`` (class attribute) is its registry key (``--planner``).
    """

    kind: str

    def plan(self, rng: np.random.Generator, start: Pose | None = None) -> Any: ...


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


_FAMILIES: dict[tuple[str, str], dict[str, type]] = {}


def find_family(package: str, required: tuple[str, ...] = ()) -> dict[str, type]:
    """Every class of a family, by its ``kind``: the members found by scanning a package's folder.

    Imports each public module of ``package`` (a folder: ``"mpc"``, ``"rrt"``,
    ``"needle_opt.estimation"``) once, and returns ``{cls.kind: cls}`` for every class that declares
    ``kind`` in its own body and has every attribute in ``required``. A module dropped into the
    folder is found with no other edit; a subclass of a member with its own ``kind`` is a member.

    Parameters
    ----------
    package : str
        Import name of the family's package.
    required : tuple of str
        Attributes a member must have (e.g. ``("for_trial",)``).

    Returns
    -------
    dict of str to type
        Sorted by kind.

    Raises
    ------
    OptionsError
        Two classes declare the same ``kind``.
    """
    key = (package, ",".join(required))
    if key in _FAMILIES:
        return _FAMILIES[key]
    root = importlib.import_module(package)
    modules = [root] + [importlib.import_module(f"{package}.{info.name}") for info in pkgutil.iter_modules(root.__path__) if not info.name.startswith("_")]
    found: dict[str, type] = {}
    for module in modules:
        for _, cls in inspect.getmembers(module, inspect.isclass):
            kind = cls.__dict__.get("kind")
            if not isinstance(kind, str) or not all(hasattr(cls, name) for name in required):
                continue
            if kind in found and found[kind] is not cls:
                raise OptionsError(f"two {package} classes declare kind {kind!r}: {found[kind].__module__}.{found[kind].__qualname__} and {cls.__module__}.{cls.__qualname__}")
            found[kind] = cls
    _FAMILIES[key] = dict(sorted(found.items()))
    return _FAMILIES[key]
