"""The instrument: one frozen :class:`Needle` holds the needle's parameters for every module.

Planner, smoother, controllers, plant and simulator are all given a ``Needle`` (or a config holding
one); none keeps its own κmax or radius. :func:`check_same_needle` turns two modules given different
needles into an :class:`~needle_opt.errors.OptionsError` naming both values.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from needle_opt._validation import as_float
from needle_opt.errors import OptionsError

__all__ = ["Needle", "check_needle", "check_same_needle", "MAX_NEEDLE_LENGTH", "MAX_CURVATURE", "MIN_SPIN_LENGTH"]

#: Longest insertion (mm) any needle-opt function accepts: a needle is not a kilometre long.
MAX_NEEDLE_LENGTH = 2000.0
#: Smallest shaft radius (mm) accepted: the thinnest steerable needles are about 0.1 mm across, so a
#: smaller radius is a size written in metres.
MIN_RADIUS = 0.01
#: Largest curvature (1/mm) any needle-opt function accepts: a radius of curvature of 1 mm.
MAX_CURVATURE = 1.0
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
    """

    max_curvature: float = 1.0 / 25.0
    radius: float = 0.5
    spin_length: float = 1.0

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
        return f"kappa_max {self.max_curvature:.6g} 1/mm (1/{1.0 / self.max_curvature:.4g}), radius {self.radius:g} mm, spin length {self.spin_length:g} mm"


def check_needle(needle: Any, where: str = "needle") -> Needle:
    """``needle`` if it is a :class:`Needle`, else :class:`OptionsError`."""
    if not isinstance(needle, Needle):
        raise OptionsError(f"{where} must be a needle_opt.Needle, got {type(needle).__name__}")
    return needle


def check_same_needle(a: Needle, a_owner: str, b: Needle, b_owner: str) -> None:
    """Raise :class:`OptionsError` naming both values when two parts of one run got different needles."""
    if a == b:
        return
    diffs = [f"{f.name} {getattr(a, f.name):.6g} ({a_owner}) vs {getattr(b, f.name):.6g} ({b_owner})" for f in fields(Needle) if getattr(a, f.name) != getattr(b, f.name)]
    raise OptionsError(f"{a_owner} and {b_owner} were given different needles: " + "; ".join(diffs))
