"""The odds of a plan: Monte Carlo success probability and final-error quantiles under a fault model.

:func:`choose_by_odds` makes several candidate plans and keeps the one with the best odds.

:func:`estimate_success` runs ``n`` seeded closed-loop trials of one plan (the fault model is the
:class:`~needle_opt.loop.simulate.SimConfig`: entry spread, plant mismatch, sensor faults) on the experiment
runner (:func:`~needle_opt.experiments.runner.run_experiment`: process pool or Dask for large ``n``,
resumable when given a results file) and reports the reached rate with its Wilson score interval.

The Wilson interval, for ``k`` successes of ``n`` at normal quantile ``z``:

.. math::

    \\frac{\\hat p + z^2/2n \\pm z \\sqrt{\\hat p (1 - \\hat p)/n + z^2/4n^2}}{1 + z^2/n},

keeps its coverage near 0 and 1 (where the Wald interval collapses to a point) — the region a
good plan lives in.
"""

from __future__ import annotations

import math
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any, Callable

import numpy as np
from scipy.stats import norm

from needle_opt._validation import as_float, as_int
from needle_opt.errors import InvalidInputError, OptionsError

__all__ = ["Choice", "SuccessEstimate", "choose_by_odds", "estimate_success", "wilson_interval"]

#: controllers built by factories, per worker process (an MPC is built once, not once per trial)
_BUILT: dict[str, Any] = {}


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``successes / n`` (both ends in [0, 1])."""
    n = as_int("n", n, InvalidInputError, low=1)
    successes = as_int("successes", successes, InvalidInputError, low=0)
    if successes > n:
        raise InvalidInputError(f"successes must be <= n = {n}, got {successes}")
    confidence = as_float("confidence", confidence, InvalidInputError, positive=True, high=0.999999)
    z = float(norm.ppf(0.5 + 0.5 * confidence))
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact ends, not rounding
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


@dataclass(frozen=True)
class SuccessEstimate:
    """What :func:`estimate_success` measured.

    Attributes
    ----------
    probability : float
        Reached rate ``reached / n``.
    interval : (float, float)
        Wilson score interval of the probability at ``confidence``.
    confidence : float
    n, reached, collisions : int
        Trials, reached trials and trials that touched an obstacle.
    final_error_quantiles : dict
        Final distance of the true tip from the target at the quantiles 0.05, 0.5, 0.95 (and the
        maximum), mm.
    mean_error : float
        Mean over trials of the mean true distance to the path, mm.
    replans : int
        Replans over all trials.
    records : tuple of dict
        Per-trial metrics (as the experiment runner stores them).
    """

    probability: float
    interval: tuple[float, float]
    confidence: float
    n: int
    reached: int
    collisions: int
    final_error_quantiles: dict[str, float]
    mean_error: float
    replans: int
    records: tuple[dict, ...] = field(repr=False)


def _is_factory(controller: Any) -> bool:
    """A class or a function returning a controller, not a controller instance."""
    return isinstance(controller, type) or (callable(controller) and not callable(getattr(controller, "step", None)))


def settings(obj: Any, depth: int = 0) -> Any:
    """Plain, JSON-able description of an object's settings (what defines a trial it takes part
    in): dataclass fields and public attributes, recursively; scenes and plans by their digests,
    arrays as lists. An object with nothing to describe is its ``repr`` (which for a plain object
    includes its address: its records are then never reused by another run, only resumed within one)."""
    import dataclasses
    from enum import Enum

    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else repr(obj)
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return settings(obj.item(), depth)
    if isinstance(obj, np.ndarray):
        return settings(obj.tolist(), depth) if obj.size <= 10_000 else {"sha256": __import__("hashlib").sha256(np.ascontiguousarray(obj).tobytes()).hexdigest()}
    if isinstance(obj, Enum):
        return f"{type(obj).__name__}.{obj.name}"
    digest = getattr(type(obj), "digest", None)
    if isinstance(digest, (property, __import__("functools").cached_property)):
        return {"type": type(obj).__name__, "digest": obj.digest}
    if depth > 6:
        return type(obj).__name__
    if isinstance(obj, (list, tuple)):
        return [settings(v, depth + 1) for v in obj]
    if isinstance(obj, dict):
        return {str(k): settings(v, depth + 1) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"type": type(obj).__qualname__, **{f.name: settings(getattr(obj, f.name), depth + 1) for f in dataclasses.fields(obj) if not f.name.startswith("_")}}
    options = getattr(obj, "options", None)
    if dataclasses.is_dataclass(options) and not isinstance(options, type):
        # a plug-in with an options object (the controllers, the replanners): its settings are
        # the options and what it steers, not its counters or warm starts
        extra = {k: settings(getattr(obj, k), depth + 1) for k in ("needle", "scene") if getattr(obj, k, None) is not None}
        return {"type": type(obj).__qualname__, "options": settings(options, depth + 1), **extra}
    if callable(obj) and not hasattr(obj, "__dict__"):
        return getattr(obj, "__qualname__", repr(obj))
    public = {k: v for k, v in vars(obj).items() if not k.startswith("_")} if hasattr(obj, "__dict__") else {}
    if isinstance(obj, type) or callable(obj) and not public:
        return f"{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', type(obj).__qualname__)}"
    if public:
        return {"type": type(obj).__qualname__, **{k: settings(v, depth + 1) for k, v in sorted(public.items())}}
    return repr(obj)


def _fingerprint(obj: Any) -> str:
    import hashlib
    import json

    return hashlib.sha256(json.dumps(settings(obj), sort_keys=True, separators=(",", ":"), default=repr).encode()).hexdigest()[:32]


def _trial(condition: dict, rng: np.random.Generator) -> dict:
    from needle_opt.loop.simulate import simulate

    controller = condition["_controller"]
    if _is_factory(controller):  # build once per process
        token = condition["_token"]
        if token not in _BUILT:
            _BUILT[token] = controller()
        controller = _BUILT[token]
    replanner = condition["_replanner"]
    trial = simulate(condition["_scene"], condition["_plan"], controller, condition["_config"], rng=rng, replanner=replanner)
    return trial.metrics.as_dict()


def estimate_success(
    plan: Any,
    scene: Any,
    controller: Any,
    config: Any,
    n: int,
    rng: np.random.Generator,
    *,
    replanner: Any = None,
    confidence: float = 0.95,
    workers: int = 1,
    scheduler: str | None = None,
    results: str | FilePath | None = None,
) -> SuccessEstimate:
    """Monte Carlo odds that ``controller`` brings ``plan`` to its target under ``config``'s faults.

    Parameters
    ----------
    plan : Plan
        The plan to execute.
    scene : Scene
        The anatomy the true needle is judged against.
    controller : Controller or callable
        A controller, or a zero-argument factory returning one (needed for ``workers > 1`` or Dask
        when the controller cannot be pickled; it is built once per worker).
    config : SimConfig
        The fault model (entry spread, plant mismatch, sensor faults) and the loop's switches.
    n : int
        Trials (>= 1).
    rng : numpy.random.Generator
        Draws the study seed: the same generator state gives the same trials.
    replanner : Replanner, optional
        Passed to :func:`~needle_opt.loop.simulate.simulate` (needed when ``config.replan``).
    confidence : float
        Level of the Wilson interval.
    workers, scheduler
        As for :func:`~needle_opt.experiments.runner.run_experiment` (``scheduler="local"``: Dask).
    results : path, optional
        JSON-lines file of the trials (resumable); a temporary file by default. Records are keyed
        by everything that defines a trial: the plan's digest, the scene's, the study seed, the
        fault model (``config``) and the controller's and replanner's settings; records of any other
        trial in the file are left alone and never counted.

    Returns
    -------
    SuccessEstimate
    """
    from needle_opt.experiments.runner import ExperimentInterrupted, run_experiment
    from needle_opt.loop.simulate import SimConfig

    n = as_int("n", n, OptionsError, low=1)
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if not isinstance(config, SimConfig):
        raise OptionsError(f"config must be a SimConfig, got {type(config).__name__}")
    if not _is_factory(controller) and not callable(getattr(controller, "step", None)):
        raise InvalidInputError(f"controller must be a Controller or a factory returning one, got {type(controller).__name__}")
    from needle_opt.plan import Plan

    if not isinstance(plan, Plan):
        raise InvalidInputError(f"plan must be a needle_opt.Plan, got {type(plan).__name__}")
    seed = int(rng.integers(0, 2**62))
    condition = {
        "odds": "plan",
        "plan_digest": plan.digest,
        "scene_digest": getattr(scene, "digest", None) if scene is not None else plan.scene.digest,
        "seed": seed,
        "config": _fingerprint(config),
        "controller": _fingerprint(controller),
        "replanner": _fingerprint(replanner),
        "_plan": plan,
        "_scene": scene,
        "_controller": controller,
        "_config": config,
        "_replanner": replanner,
        "_token": uuid.uuid4().hex,
    }
    with tempfile.TemporaryDirectory() as scratch:
        file = FilePath(results) if results is not None else FilePath(scratch) / "odds.jsonl"
        try:
            records = run_experiment(_trial, [condition], trials=n, seed=seed, results=file, workers=workers, scheduler=scheduler, description="odds")
        except ExperimentInterrupted as stop:
            if results is not None:
                raise
            # the scratch file goes with its directory: say so, never "saved ... run again to resume"
            raise ExperimentInterrupted(stop.signal_number, stop.done, stop.total, None) from None
    reached = sum(bool(r["reached"]) for r in records)
    finals = np.array([float(r["final_error"]) for r in records])
    quantiles = {f"q{int(q * 100):02d}": float(np.quantile(finals, q)) for q in (0.05, 0.5, 0.95)}
    quantiles["max"] = float(finals.max())
    return SuccessEstimate(
        probability=reached / n,
        interval=wilson_interval(reached, n, confidence),
        confidence=confidence,
        n=n,
        reached=reached,
        collisions=sum(bool(r["collided"]) for r in records),
        final_error_quantiles=quantiles,
        mean_error=float(np.mean([float(r["mean_error"]) for r in records])),
        replans=int(sum(int(r.get("replans", 0)) for r in records)),
        records=tuple(records),
    )


@dataclass(frozen=True, eq=False)
class Choice:
    """What :func:`choose_by_odds` kept.

    Attributes
    ----------
    success : bool
        At least one candidate was made (and its odds estimated) within the budget.
    message : str
        How many candidates were made and tried, and why it stopped.
    plan : Plan or None
        The kept candidate: the best predicted reached probability, then the best lower Wilson
        bound, then the smallest median final error.
    estimate : SuccessEstimate or None
        Its odds.
    index : int
        Its candidate index (-1 when none).
    estimates : tuple of (int, SuccessEstimate)
        Every estimated candidate's index and odds, in the order they were made.
    seconds : float
        Wall time, s.
    """

    success: bool
    message: str
    plan: Any
    estimate: SuccessEstimate | None
    index: int
    estimates: tuple
    seconds: float


def _rank(estimate: SuccessEstimate) -> tuple[float, float, float]:
    return (estimate.probability, estimate.interval[0], -estimate.final_error_quantiles["q50"])


def choose_by_odds(
    make: Callable[[int], Any],
    candidates: int,
    controller: Any,
    config: Any,
    n: int,
    rng: np.random.Generator,
    *,
    time_budget: float | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> Choice:
    """Make up to ``candidates`` plans and keep the one with the best predicted odds.

    Parameters
    ----------
    make : callable
        ``make(i) -> Plan or None``: the ``i``-th candidate (e.g. the RRT with seed ``i``, then
        smoothed), ``None`` when that attempt found no plan.
    candidates : int
        Candidates to try (>= 1).
    controller, config, n
        As for :func:`estimate_success` (the same ``n`` trials, on the same trial seeds, for every
        candidate: the comparison is paired).
    rng : numpy.random.Generator
        Draws the one study seed all candidates share.
    time_budget : float, optional
        Wall-time budget, s (> 0): no new candidate is started once it is spent (the first one
        always runs, so a slow first candidate is still returned).
    clock : callable
        Returns seconds (tests pass a fake clock).

    Returns
    -------
    Choice
        ``success=False`` with the reason when no candidate gave a plan.
    """
    candidates = as_int("candidates", candidates, OptionsError, low=1, high=10_000)
    n = as_int("n", n, OptionsError, low=1)
    if time_budget is not None:
        time_budget = as_float("time_budget", time_budget, OptionsError, positive=True)
    if not callable(make):
        raise InvalidInputError(f"make must be callable, got {type(make).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    seed = int(rng.integers(0, 2**62))
    start = clock()
    estimates: list[tuple[int, SuccessEstimate, Any]] = []
    made = 0
    why = f"all {candidates} candidates tried"
    for i in range(candidates):
        if i > 0 and time_budget is not None and clock() - start >= time_budget:
            why = f"time budget {time_budget:g} s spent after {i} of {candidates} candidates"
            break
        plan = make(i)
        if plan is None:
            continue
        made += 1
        estimate = estimate_success(plan, plan.scene, controller, config, n, np.random.default_rng(seed))
        estimates.append((i, estimate, plan))
    seconds = clock() - start
    if not estimates:
        return Choice(False, f"no candidate gave a plan ({why})", None, None, -1, (), seconds)
    index, estimate, plan = max(estimates, key=lambda e: _rank(e[1]))
    message = (
        f"kept candidate {index} of {made} made ({why}): reached {estimate.reached}/{estimate.n}, "
        f"final error median {estimate.final_error_quantiles['q50']:.2f} mm"
    )
    return Choice(True, message, plan, estimate, index, tuple((i, e) for i, e, _ in estimates), seconds)
