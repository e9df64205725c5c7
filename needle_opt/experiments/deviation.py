"""The closed loop's deviation along a plan, fitted from Monte Carlo, and clearance in its units.

:func:`predict_deviation` runs ``n`` seeded closed-loop trials of one plan (controller, EKF and
fault model of a :class:`~needle_opt.loop.config.SimConfig`) and records, at stations every
``spacing`` mm of insertion depth, the distance of the true tip from the plan's path (its nearest
point: the lateral deviation that eats clearance). The :class:`DeviationProfile` holds the root mean
square (RMS) of that distance per station, its confidence interval (central limit theorem on the
squared distances, across the independent trials) and the 95 % quantile.

``sigma`` is the per-axis lateral standard deviation ``RMS / sqrt(2)`` (a lateral offset that is
Gaussian and isotropic in the two directions across the path has ``E[d^2] = 2 sigma^2``); the
clearance an obstacle on one side needs is counted in it: :meth:`DeviationProfile.comfort` gives
the smoother (:func:`~needle_opt.smoothing.smooth`, ``comfort=``) ``k sigma(s)`` of extra comfort
where that exceeds the options' ``comfort_distance``. :func:`smooth_for_the_loop` chains the two:
smooth, predict the deviation along the smoothed plan, smooth again with clearance in its units.

The prediction is empirical (the same simulator the odds use), not a linearisation: it covers the
literal duty cycling and the saturated commands a linear model cannot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from scipy.stats import norm

from needle_opt._validation import as_float, as_int
from needle_opt.errors import InvalidInputError, OptionsError

__all__ = ["DeviationProfile", "predict_deviation", "smooth_for_the_loop"]


@dataclass(frozen=True, eq=False)
class DeviationProfile:
    """Deviation of the true tip from a plan's path along the insertion, from ``n`` trials.

    Attributes
    ----------
    arc_lengths : ndarray (M,)
        Stations (insertion depth along the plan), mm.
    deviations : ndarray (n, M)
        Distance of each trial's true tip from the plan's path at each station, mm.
    """

    arc_lengths: np.ndarray
    deviations: np.ndarray

    @property
    def n(self) -> int:
        """Trials."""
        return int(self.deviations.shape[0])

    @property
    def rms(self) -> np.ndarray:
        """Root mean square deviation per station (M,), mm."""
        return np.sqrt(np.mean(self.deviations**2, axis=0))

    @property
    def sigma(self) -> np.ndarray:
        """Per-axis lateral standard deviation ``rms / sqrt(2)`` per station (M,), mm."""
        return self.rms / math.sqrt(2.0)

    @property
    def q95(self) -> np.ndarray:
        """95 % quantile of the deviation per station (M,), mm."""
        return np.quantile(self.deviations, 0.95, axis=0)

    def rms_interval(self, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
        """Two-sided confidence interval of the RMS per station, ``(low, high)`` each (M,) mm: the
        normal interval of the mean squared deviation across the independent trials, square-rooted."""
        confidence = as_float("confidence", confidence, OptionsError, low=0.5, high=0.999999)
        z = float(norm.ppf(0.5 + confidence / 2.0))
        squared = self.deviations**2
        mean = squared.mean(axis=0)
        half = z * squared.std(axis=0, ddof=1) / math.sqrt(self.n) if self.n > 1 else np.full_like(mean, np.inf)
        return np.sqrt(np.maximum(mean - half, 0.0)), np.sqrt(mean + half)

    def sigma_at(self, arc_lengths: Any) -> np.ndarray:
        """:attr:`sigma` interpolated at ``arc_lengths`` (M,) mm (held constant beyond the ends)."""
        s = np.asarray(arc_lengths, dtype=float)
        return np.interp(s, self.arc_lengths, self.sigma)

    def clearance_in_sigmas(self, plan: Any) -> tuple[float, float]:
        """The plan's smallest needle clearance in units of this deviation: the minimum over the
        stations of ``(obstacle distance - needle radius) / sigma(s)``, and the station (mm) where it
        is reached. ``(inf, nan)`` in a scene without obstacles."""
        path = plan.path()
        points = np.array([path.point_at(float(s)).position for s in self.arc_lengths])
        distances = plan.scene.obstacle_distances(points)
        if distances.shape[1] == 0:
            return math.inf, math.nan
        clearance = distances.min(axis=1) - plan.needle.radius
        ratio = clearance / np.maximum(self.sigma, 1e-9)
        i = int(np.argmin(ratio))
        return float(ratio[i]), float(self.arc_lengths[i])

    def comfort(self, sigmas: float = 3.0, comfort_distance: float = 2.0) -> Callable[[np.ndarray], np.ndarray]:
        """The smoother's extra comfort for clearance in units of the deviation:
        ``s -> max(0, sigmas * sigma(s) - comfort_distance)`` mm, so the clearance hinge asks for
        ``max(comfort_distance, sigmas * sigma(s))`` beyond the margin at arc length ``s``."""
        sigmas = as_float("sigmas", sigmas, OptionsError, nonnegative=True, high=20.0)
        comfort_distance = as_float("comfort_distance", comfort_distance, OptionsError, nonnegative=True)
        return lambda s: np.maximum(0.0, sigmas * self.sigma_at(s) - comfort_distance)


def _deviations(trial: Any, path: Any, stations: np.ndarray) -> np.ndarray:
    """Distance of the true tip from ``path`` at insertion depths ``stations`` (M,), mm."""
    inserted = np.asarray(trial.inserted, dtype=float)
    positions = np.asarray(trial.true_poses, dtype=float)[:, :3]
    reached = stations <= inserted[-1] + 1e-9
    points = np.column_stack([np.interp(stations, inserted, positions[:, i]) for i in range(3)])
    _, distance = path.distances(points)
    return np.where(reached, distance, np.nan)


def predict_deviation(plan: Any, controller: Any, config: Any, n: int, rng: np.random.Generator, *, spacing: float = 2.0) -> DeviationProfile:
    """The closed loop's deviation along ``plan`` from ``n`` seeded trials.

    Parameters
    ----------
    plan : Plan
        The plan followed (its scene, needle and target are used).
    controller : Controller
        E.g. ``LookAheadController(lookahead=6.0, needle=plan.needle)``; reset by each trial.
    config : SimConfig
        The fault model (entry spread, plant, sensor, EKF).
    n : int
        Trials (>= 2).
    rng : numpy.random.Generator
        Draws one seed per trial.
    spacing : float
        Station spacing along the plan, mm (> 0).

    Returns
    -------
    DeviationProfile
        Stations ``0, spacing, ...`` up to the plan's length. A trial that stopped short (a
        collision, a lost estimate) counts its last deviation for the stations it did not reach.
    """
    from needle_opt.loop.simulate import simulate
    from needle_opt.plan import Plan

    if not isinstance(plan, Plan):
        raise InvalidInputError(f"plan must be a needle_opt.Plan, got {type(plan).__name__}")
    n = as_int("n", n, OptionsError, low=2, high=100_000)
    spacing = as_float("spacing", spacing, OptionsError, positive=True)
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    path = plan.path()
    stations = np.arange(0.0, plan.length + 1e-9, spacing)
    seeds = rng.integers(0, 2**63 - 1, size=n)
    rows = []
    for seed in seeds:
        trial = simulate(None, plan, controller, config, rng=np.random.default_rng(int(seed)))
        d = _deviations(trial, path, stations)
        if np.isnan(d).any():
            last = d[~np.isnan(d)][-1] if (~np.isnan(d)).any() else 0.0
            d = np.where(np.isnan(d), last, d)
        rows.append(d)
    return DeviationProfile(stations, np.array(rows))


def smooth_for_the_loop(plan: Any, controller: Any, config: Any, n: int, rng: np.random.Generator, *, sigmas: float = 3.0, options: Any = None) -> tuple[Any, DeviationProfile | None]:
    """Smooth ``plan``, predict the loop's deviation along the result, and smooth again with the
    clearance hinge asking for ``sigmas`` deviations (σ, per axis) where the corridor allows.

    Returns the :class:`~needle_opt.smoothing.SmoothingResult` (the second when it succeeded, else
    the first) and the deviation profile it used (``None`` when the first smoothing failed).
    """
    from needle_opt.smoothing import SmoothingOptions, smooth

    options = SmoothingOptions() if options is None else options
    first = smooth(plan, options=options)
    if not first.success:
        return first, None
    profile = predict_deviation(first.plan, controller, config, n, rng)
    second = smooth(plan, options=options, comfort=profile.comfort(sigmas, options.comfort_distance))
    return (second if second.success else first), profile
