"""Needle path-following controllers, one module each, found by their ``kind``: the look-ahead
P-controller (Alg. 2, ``"lookahead"``) and a receding-horizon MPC (``"mpc"``).

:func:`controllers` scans this folder: a module dropped here with a subclass of
:class:`~mpc.base.NeedleSteering` that declares a new ``kind`` is found by
``needle-opt simulate --controller KIND`` and the studies with no other edit.

Every controller satisfies :class:`needle_opt.interfaces.Controller` and runs in :func:`needle_opt.loop.simulate.simulate`.
"""

from .base import Command, Controller
from .lookahead import LookAheadController, LookAheadOptions
from .receding import MPCWeights, RecedingHorizonController, RecedingHorizonOptions

__all__ = ["controllers", "Command", "Controller", "LookAheadController", "LookAheadOptions", "MPCWeights", "RecedingHorizonController", "RecedingHorizonOptions"]


def controllers() -> dict:
    """Every controller class in ``mpc/`` by ``kind`` (each has ``for_plan(plan, **settings)``)."""
    from needle_opt.interfaces import find_family

    return find_family("mpc", ("for_plan", "reset", "step"))
