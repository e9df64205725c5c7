"""The instrument: one frozen :class:`Needle` holds the needle's parameters for every module.

Planner, smoother, controllers, plant and simulator are all given a ``Needle`` (or a config holding
one); none keeps its own κmax or radius. :func:`check_same_needle` turns two modules given different
needles into an :class:`~needle_opt.errors.OptionsError` naming both values.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

from needle_opt._validation import as_float
from needle_opt.errors import OptionsError

__all__ = ["Needle", "check_needle", "check_same_needle", "MAX_NEEDLE_LENGTH", "MAX_CURVATURE", "MIN_SPIN_LENGTH", "DEFAULT_CONTROL_RESERVE"]

#: Longest insertion (mm) any needle-opt function accepts: a needle is not a kilometre long.
MAX_NEEDLE_LENGTH = 2000.0
#: Smallest shaft radius (mm) accepted: the thinnest steerable needles are about 0.1 mm across, so a
#: smaller radius is a size written in metres.
MIN_RADIUS = 0.01
#: Largest curvature (1/mm) any needle-opt function accepts: a radius of curvature of 1 mm.
MAX_CURVATURE = 1.0
#: Share of κmax plans leave to the controller by default (:attr:`Needle.control_reserve`).
DEFAULT_CONTROL_RESERVE = 0.25
#: Largest control reserve (exclusive): a plan must keep some curvature to plan with.
MAX_CONTROL_RESERVE = 0.9
#: Shortest duty-cycle spin (mm): below it a 2 m insertion would take more than 10^5 spins.
MIN_SPIN_LENGTH = 0.01


@dataclass(frozen=True)
class Needle:
    """A bevel-tip steerable needle steered by duty-cycled rotation.

    Attributes
    ----------
    max_curvature : float
        Natural curvature κmax of the bevel tip with no rotation, 1/mm (> 0, < 1: a radius of
        curvature above 1 mm). Duty cycling reaches any effective curvature in ``[0, κmax]`` (eq. 3).
    radius : float
        Shaft radius, mm (0.01 to 5: smaller is a size written in metres). Clearances are measured from the shaft's surface.
    spin_length : float
        Insertion length over which the literal duty cycle spins the shaft one full turn, mm
        (``MIN_SPIN_LENGTH`` = 0.01 to 100).
    control_reserve : float
        Share of κmax that plans leave to the controller, in [0, 0.9): the planner and the smoother
        plan within ``(1 - control_reserve) · κmax`` where the anatomy allows and use the whole
        needle only where it forces them to (:attr:`planning_curvature`). Controllers and the
        plant always have the whole κmax. The default, 0.25, comes from a study on random
        obstacle fields at κmax 1/30 and 1/40 (``studies/tight_needle.py``,
        ``docs/results/tight_needle.md``): of 0, 0.15 and 0.25 it is the one whose plans, smoothed
        or not, met the targets there for both controllers.
    """

    max_curvature: float = 1.0 / 25.0
    radius: float = 0.5
    spin_length: float = 1.0
    control_reserve: float = DEFAULT_CONTROL_RESERVE

    def __post_init__(self) -> None:
        curvature = as_float("needle max_curvature", self.max_curvature, OptionsError, positive=True)
        if curvature > MAX_CURVATURE:
            raise OptionsError(
                f"needle max_curvature must be <= {MAX_CURVATURE:g} 1/mm (a radius of curvature of at least 1 mm), got {curvature}; "
                f"needle-opt works in 1/mm (40 1/m is 0.04 1/mm)"
            )
        object.__setattr__(self, "max_curvature", curvature)
        object.__setattr__(self, "radius", as_float("needle radius", self.radius, OptionsError, positive=True, high=5.0))
        if self.radius < MIN_RADIUS:
            raise OptionsError(
                f"needle radius must be >= {MIN_RADIUS:g} mm, got {self.radius:g} mm; needle-opt works in millimetres "
                f"(a 0.5 mm shaft written in metres reads 0.0005)"
            )
        object.__setattr__(self, "spin_length", as_float("needle spin_length", self.spin_length, OptionsError, low=MIN_SPIN_LENGTH, high=100.0))
        reserve = as_float("needle control_reserve", self.control_reserve, OptionsError, low=0.0, high=MAX_CONTROL_RESERVE)
        if reserve == MAX_CONTROL_RESERVE:
            raise OptionsError(f"needle control_reserve must be < {MAX_CONTROL_RESERVE:g}, got {reserve!r}")
        object.__setattr__(self, "control_reserve", reserve)

    @property
    def planning_curvature(self) -> float:
        """The curvature plans keep to where they can, ``(1 - control_reserve) · κmax``, 1/mm."""
        return self.max_curvature * (1.0 - self.control_reserve)

    @property
    def min_radius_of_curvature(self) -> float:
        """1 / κmax, mm."""
        return 1.0 / self.max_curvature

    def to_dict(self) -> dict[str, float]:
        """Plain data (the ``[needle]`` table of a plan file)."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Any, where: str = "needle") -> "Needle":
        """Build from a ``[needle]`` table; unknown keys raise :class:`OptionsError`."""
        if not isinstance(data, dict):
            raise OptionsError(f"{where} must be a table, got {data!r:.80}")
        allowed = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise OptionsError(f"unknown key {unknown[0]!r} in {where} (allowed: {', '.join(sorted(allowed))})")
        return cls(**data)

    def describe(self) -> str:
        """One line for reports: ``κmax 1/25 mm⁻¹, radius 0.5 mm, spin 1 mm``."""
        return f"kappa_max {self.max_curvature:.6g} 1/mm (1/{1.0 / self.max_curvature:.4g}), radius {self.radius:g} mm, spin length {self.spin_length:g} mm, control reserve {100 * self.control_reserve:g} %"


def check_needle(needle: Any, where: str = "needle") -> Needle:
    """``needle`` if it is a :class:`Needle`, else :class:`OptionsError`."""
    if not isinstance(needle, Needle):
        raise OptionsError(f"{where} must be a needle_opt.Needle, got {type(needle).__name__}")
    return needle


#: The fields that describe the instrument itself; ``control_reserve`` is a planning setting.
INSTRUMENT_FIELDS = tuple(f.name for f in fields(Needle) if f.name != "control_reserve")


def same_instrument(a: Needle, b: Needle) -> bool:
    """Whether ``a`` and ``b`` are the same physical needle (every field but the control reserve)."""
    return all(getattr(a, name) == getattr(b, name) for name in INSTRUMENT_FIELDS)


def check_same_instrument(a: Needle, a_owner: str, b: Needle, b_owner: str) -> None:
    """Like :func:`check_same_needle`, for parts that steer or execute the needle and do not plan
    with it (controllers, the plant, calibration records): their control reserves may differ."""
    if not same_instrument(a, b):
        check_same_needle(replace(a, control_reserve=b.control_reserve), a_owner, b, b_owner)


def check_same_needle(a: Needle, a_owner: str, b: Needle, b_owner: str) -> None:
    """Raise :class:`OptionsError` naming both values when two parts of one run got different needles."""
    if a == b:
        return
    diffs = [f"{f.name} {getattr(a, f.name):.6g} ({a_owner}) vs {getattr(b, f.name):.6g} ({b_owner})" for f in fields(Needle) if getattr(a, f.name) != getattr(b, f.name)]
    raise OptionsError(f"{a_owner} and {b_owner} were given different needles: " + "; ".join(diffs))
