"""The control command every controller returns and the closed-loop simulator executes.

It lives in the core package so that :mod:`needle_opt.sim` never imports a controller package: any
object with ``name``, ``reset(path)`` and ``step(estimate, inserted_length) -> Command`` can be
simulated (see :mod:`mpc.base` for the protocol).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["Command", "OK", "FALLBACK", "LOST", "STOP_STATUSES"]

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
    curvature: float
    length: float
    status: str = OK
