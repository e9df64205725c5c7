"""Needle path-following controllers: the look-ahead P-controller (Alg. 2) and a receding-horizon MPC.

Every controller satisfies :class:`needle_opt.interfaces.Controller` and runs in :func:`needle_opt.loop.simulate.simulate`.
"""

from .base import Command, Controller
from .lookahead import LookAheadController, LookAheadOptions
from .receding import MPCWeights, RecedingHorizonController, RecedingHorizonOptions

__all__ = ["Command", "Controller", "LookAheadController", "LookAheadOptions", "MPCWeights", "RecedingHorizonController", "RecedingHorizonOptions"]
