"""Needle path-following controllers: the look-ahead P-controller (Alg. 2) and a receding-horizon MPC.

Every controller satisfies :class:`mpc.base.Controller` and runs in :func:`needle_opt.sim.simulate`.
"""

from .base import Command, Controller
from .lookahead import LookAheadController
from .receding import MPCWeights, RecedingHorizonController

__all__ = ["Command", "Controller", "LookAheadController", "MPCWeights", "RecedingHorizonController"]
