"""One closed-loop simulator for every controller: sense → update → control → actuate → predict.

The true needle (:class:`~needle_opt.loop.plant.NeedlePlant`) starts at a seeded deviation from the
planned entry pose and executes each command literally (duty cycling) or ideally, with optional
mismatch. The imager (:class:`~needle_opt.loop.sensor.TipSensor`) reports noisy tip positions, which
:class:`~needle_opt.estimation.NeedleEKF` turns into a pose estimate. The controller sees only that
estimate and the inserted length.

The controller is any object satisfying :class:`~needle_opt.interfaces.Controller` (``name``,
``reset(plan_or_path)``, ``step(estimate, inserted_length) -> Command``); the estimator any object
satisfying :class:`~needle_opt.interfaces.Estimator` (the EKF by default). This module never imports
a controller package. The controller owns the step length ``ds``, as in Alg. 2. The simulator
executes the commanded length, clipped so that the insertion ends at the target depth.

The insertion stops when the estimated tip reaches the end of the path ("reached depth"), the true
needle touches an obstacle ("collision"), leaves the workspace, the controller reports a lost
estimate ("estimate lost"), or the insertion exceeds ``max_insertion_factor`` times the path
length. Collisions and the workspace are judged by :class:`~needle_opt.world.judge.ClearanceJudge` on the
*exact* motion the plant executed (arcs and duty-cycle helices, every point of every stretch, not
samples): a collision stops the trial at the end of that step and is never "reached", and
``min_clearance`` is a certified lower bound of the true closest approach, at most
``clearance_tolerance`` below it. "Reached" and the final error are measured against the plan's
target (``scene.target`` for a bare path), not the path's end.

A mid-insertion shift (``PlantOptions(shift_depth, shift)``) is a jump of the true tip, not a
motion: the tissue moved, the needle cut nothing in between. The step that crosses the shift depth
is cut short to end there; the judge checks the motion before the jump, the displaced tip itself
(a collision if it lies within the needle radius of an obstacle, or outside the workspace), and
every motion after it, but not the straight segment between the two tip positions.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from needle_opt._validation import _fmt, as_array, as_float, as_int, strict_options
from needle_opt.errors import InvalidInputError, OptionsError, PluginError
from needle_opt.estimation import AdaptiveNeedleEKF, AdaptiveOptions, NeedleModelBank
from needle_opt.estimation import CurvatureScaleBank
from needle_opt.estimation import EKFOptions, NeedleEKF
from needle_opt.interfaces import FALLBACK, OK, STOP_STATUSES, Command
from needle_opt.world.judge import ClearanceJudge
from needle_opt.model.kinematics import Pose
from needle_opt.model.motion import Motion
from needle_opt.needle import Needle, check_same_needle
from needle_opt.model.path import Path
from needle_opt.plan import Plan
from needle_opt.loop.plant import NeedlePlant, PlantOptions
from needle_opt.model.rotations import quat_from_rotvec, quat_multiply, quat_normalize
from needle_opt.loop.replanning import ReplanPolicy, ReplanSession
from needle_opt.world.scene import Scene
from needle_opt.loop.sensor import SensorOptions, TipSensor

__all__ = ["SimConfig", "TrialMetrics", "Trial", "simulate"]

REACHED_DEPTH = "reached depth"
COLLISION = "collision"
LEFT_WORKSPACE = "left workspace"
ESTIMATE_LOST = "estimate lost"
INSERTION_LIMIT = "insertion limit"
STEP_LIMIT = "step limit"
_STATUSES = frozenset({OK, FALLBACK, *STOP_STATUSES})


@strict_options
@dataclass(frozen=True)
class SimConfig:
    """Settings of one closed-loop trial.

    Attributes
    ----------
    needle : Needle or None
        The modelled needle (the plant's true κmax is ``needle.max_curvature * plant.curvature_scale``).
        ``None`` (default) takes the plan's needle (``Needle()`` for a bare path); a needle that
        differs from the plan's or the controller's is an :class:`OptionsError` naming both.
    plant : PlantOptions
        How the true needle executes commands (duty cycling, mismatch).
    sensor : SensorOptions
        Imaging noise, dropped frames, outliers.
    ekf : EKFOptions
        The filter's noise model.
    matched_filter : bool
        Give the EKF the true measurement noise and initial-deviation spreads below (the usual,
        calibrated case). False uses ``ekf`` exactly as given.
    initial_position_sigma : float
        Standard deviation of the true entry position around the planned one, per axis, mm.
    initial_heading_sigma : float
        Standard deviation of the true insertion direction (rotations about body y and z), rad.
    initial_roll_sigma : float
        Standard deviation of the true bevel roll, rad.
    entry_offset : tuple of 6 floats
        A deterministic disturbance added to the random one: ``[dx, dy, dz]`` (world, mm) and a
        rotation vector ``[roll, about y, about z]`` (body, rad). The filter is not told about it.
    target_tolerance : float
        A trial is ``reached`` when it ends at depth without collision within this distance of
        the target, mm.
    max_insertion_factor : float
        Safety stop: never insert more than this times the path length.
    adaptive : bool
        Estimate the needle too (the default): the default estimator becomes
        :class:`~needle_opt.estimation.NeedleModelBank` (the nominal EKF and the
        :class:`~needle_opt.estimation.AdaptiveNeedleEKF` of pose, curvature scale and
        torsional lag, weighed by the data; ``needle_filter.model_bank=False``: the learning
        filter alone), whose :class:`~needle_opt.estimation.NeedleEstimate` lets the
        controllers use the estimated κ and roll once the data show the needle is off-nominal
        (``needle_filter.model_selection``; ``"grid"`` runs
        :class:`~needle_opt.estimation.CurvatureScaleBank` instead). False: the plain pose EKF,
        exactly as before the switch existed.
    needle_filter : AdaptiveOptions
        Priors and random walks of the needle parameters (its ``pose`` part is replaced by
        :meth:`filter_options`, as for the plain EKF).
    replan : bool
        Replan from the estimate inside the loop when the target leaves the tip's reach or the rest
        of the plan loses its clearance (:mod:`needle_opt.loop.replanning`); needs
        ``simulate(..., replanner=...)`` (``rrt.TargetTreeReplanner()``: the tree from the target
        back to the tip, then a fixed-start smoothing; or the faster ``rrt.ArcReplanner()``), since
        the core never imports a planner. False: follow the one plan, exactly as before.
    replan_policy : ReplanPolicy
        When to replan (margins, cooldown, largest number of replans).
    clearance_tolerance : float
        Accuracy of the collision judge, mm (> 0, <= 0.005): ``min_clearance`` is never above the
        true minimum and at most this below it; contact closer than this counts as a collision.
    trace_spacing : float
        Spacing of the points of :attr:`Trial.trace` (display only; the judge does not sample), mm.
    max_steps : int
        Safety stop: at most this many controller steps per trial (a controller commanding ever
        smaller lengths would otherwise never reach the insertion limit); the trial then ends
        with ``stop_reason = "step limit"``.
    """

    needle: Needle | None = None
    plant: PlantOptions = field(default_factory=PlantOptions)
    sensor: SensorOptions = field(default_factory=SensorOptions)
    ekf: EKFOptions = field(default_factory=EKFOptions)
    matched_filter: bool = True
    initial_position_sigma: float = 1.0
    initial_heading_sigma: float = 0.05
    initial_roll_sigma: float = 0.05
    entry_offset: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    target_tolerance: float = 2.0
    max_insertion_factor: float = 1.5
    clearance_tolerance: float = 1e-3
    trace_spacing: float = 0.25
    adaptive: bool = True
    needle_filter: AdaptiveOptions = field(default_factory=AdaptiveOptions)
    replan: bool = False
    replan_policy: ReplanPolicy = field(default_factory=ReplanPolicy)
    max_steps: int = 20_000

    def __post_init__(self) -> None:
        for name, kind in (("needle_filter", AdaptiveOptions), ("replan_policy", ReplanPolicy)):
            if not isinstance(getattr(self, name), kind):
                raise OptionsError(f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        for name in ("adaptive", "replan"):
            if not isinstance(getattr(self, name), bool):
                raise OptionsError(f"{name} must be a bool, got {getattr(self, name)!r}")
        for name, kind in (("plant", PlantOptions), ("sensor", SensorOptions), ("ekf", EKFOptions)):
            if not isinstance(getattr(self, name), kind):
                raise OptionsError(f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        if not isinstance(self.matched_filter, bool):
            raise OptionsError(f"matched_filter must be a bool, got {self.matched_filter!r}")
        if self.needle is not None and not isinstance(self.needle, Needle):
            raise OptionsError(f"needle must be a needle_opt.Needle or None, got {type(self.needle).__name__}")
        for name in ("initial_position_sigma", "initial_heading_sigma", "initial_roll_sigma"):
            as_float(name, getattr(self, name), OptionsError, nonnegative=True)
        offset = as_array("entry_offset", self.entry_offset, (6,), OptionsError)
        object.__setattr__(self, "entry_offset", tuple(float(v) for v in offset))
        as_float("target_tolerance", self.target_tolerance, OptionsError, positive=True)
        as_float("max_insertion_factor", self.max_insertion_factor, OptionsError, low=1.0, high=100.0)
        as_float("clearance_tolerance", self.clearance_tolerance, OptionsError, low=1e-6, high=0.005)
        as_int("max_steps", self.max_steps, OptionsError, low=1, high=1_000_000)
        as_float("trace_spacing", self.trace_spacing, OptionsError, low=1e-3, high=100.0)

    def needle_filter_options(self) -> AdaptiveOptions:
        """The needle-learning filter's options (``needle_filter`` with :meth:`filter_options`)."""
        return replace(self.needle_filter, pose=self.filter_options())

    def filter_options(self) -> EKFOptions:
        """The EKF options the simulator uses (matched to the sensor and the initial spread)."""
        if not self.matched_filter:
            return self.ekf
        return replace(
            self.ekf,
            measurement_sigma=max(self.sensor.noise, 1e-3),
            initial_position_sigma=max(self.initial_position_sigma, 1e-3),
            initial_heading_sigma=max(self.initial_heading_sigma, 1e-4),
            initial_roll_sigma=max(self.initial_roll_sigma, 1e-4),
        )


@dataclass(frozen=True)
class TrialMetrics:
    """Scalar outcome of a trial; distances in mm, times in s.

    ``mean_error`` is the paper's "avg. pos. error along path (true)": the true tip's distance
    to the nearest path point, averaged over the steps of the insertion. ``mean_error_estimated``
    is the same for the EKF estimate. ``final_error`` is the distance of the true tip from the
    target at the end, ``max_error`` the largest true distance to the path. ``min_clearance`` is
    the closest approach of the needle surface to an obstacle over the exact executed motion
    (negative = inside): a certified lower bound, at most ``SimConfig.clearance_tolerance`` below
    the truth (``inf`` without obstacles). With replanning
    the path errors are measured against the plan being followed at each instant; ``replans``
    counts adopted new plans, ``replan_failures`` replanner calls without one, and
    ``replan_seconds`` / ``replan_seconds_max`` are the median and largest wall time of a replanner
    call (0 when there was none). ``jumps_detected`` counts the frames at which the estimator
    reported a detected jump of the tip (``last_update.jump``, :mod:`~needle_opt.estimation.jump_detection`).
    """

    mean_error: float
    mean_error_estimated: float
    final_error: float
    max_error: float
    min_clearance: float
    collided: bool
    reached: bool
    stop_reason: str
    steps: int
    inserted_length: float
    controller_seconds: float
    controller_seconds_max: float
    dropped_frames: int
    outliers: int
    rejected_measurements: int
    fallbacks: int
    replans: int = 0
    replan_failures: int = 0
    replan_seconds: float = 0.0
    replan_seconds_max: float = 0.0
    jumps_detected: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True, eq=False)
class Trial:
    """Time series and metrics of one closed-loop insertion.

    Arrays have one row per sensing instant ``k = 0..K`` (``K`` = ``metrics.steps``), except the
    per-step arrays (``commands``, ``controller_times``, ``command_status``) with ``K`` rows.

    Attributes
    ----------
    inserted : ndarray (K+1,)
        Inserted length at each instant, mm.
    true_poses, estimated_poses : ndarray (K+1, 7)
        ``[p, q]`` of the true tip and of the EKF estimate (after the measurement update).
    covariances : ndarray (K+1, 6, 6)
        EKF error covariance at each instant.
    measurements : ndarray (K+1, 3)
        Measured tip positions, NaN for a dropped frame.
    measurement_status : ndarray (K+1,) of str
        ``"accepted"``, ``"rejected"`` (gated) or ``"dropped"``; ``"none"`` for a final row taken
        after a stop without sensing.
    injected_outliers : ndarray (K+1,) of bool
        Frames the sensor replaced by a spurious detection.
    commands : ndarray (K, 3)
        Executed ``[theta, length, curvature]`` (length after clipping at the target depth).
    command_status : tuple of str
    controller_times : ndarray (K,)
        Wall time of each ``controller.step``, s.
    trace : ndarray (M, 3)
        True tip trajectory sampled every ``SimConfig.trace_spacing`` mm (for display), mm.
    replanned : tuple of (float, Plan)
        Inserted length (mm) at which each replanned plan was adopted, and the plan.
    """

    controller: str
    path: Path
    target: np.ndarray
    needle: Needle
    inserted: np.ndarray
    true_poses: np.ndarray
    estimated_poses: np.ndarray
    covariances: np.ndarray
    measurements: np.ndarray
    measurement_status: np.ndarray
    injected_outliers: np.ndarray
    commands: np.ndarray
    command_status: tuple[str, ...]
    controller_times: np.ndarray
    trace: np.ndarray
    metrics: TrialMetrics
    replanned: tuple = ()

    @property
    def errors(self) -> np.ndarray:
        """True distance to the path at each instant (K+1,), mm."""
        return self.path.distances(self.true_poses[:, :3])[1]

    @property
    def estimated_errors(self) -> np.ndarray:
        """Estimated distance to the path at each instant (K+1,), mm."""
        return self.path.distances(self.estimated_poses[:, :3])[1]


def _check_protocol(obj: Any, what: str, methods: tuple[str, ...], signature: str) -> None:
    for attr in methods:
        if not callable(getattr(obj, attr, None)):
            raise InvalidInputError(f"{what} must have {signature}; {type(obj).__name__} has no {attr}()")


def _perturbed_entry(entry: Pose, config: SimConfig, rng: np.random.Generator) -> Pose:
    z = rng.standard_normal(6)
    offset = np.array(config.entry_offset)
    dp = z[:3] * config.initial_position_sigma + offset[:3]
    dphi = np.array([z[3] * config.initial_roll_sigma, z[4] * config.initial_heading_sigma, z[5] * config.initial_heading_sigma]) + offset[3:]
    q = quat_normalize(quat_multiply(entry.quaternion, quat_from_rotvec(dphi)))
    return Pose._trusted(entry.position + dp, q)


def _remaining(path: Path, position: np.ndarray, end_tangent: np.ndarray) -> float:
    """Insertion left to the target depth, judged from a tip position (mm; < 0 past the end)."""
    s, _ = path.distances(position[None])
    if s[0] < path.length - 1e-9:
        return float(path.length - s[0])
    return float(np.dot(path.end.position - position, end_tangent))


def _number(value: Any) -> float:
    """A real number of a command (bools, strings and arrays of more than one value refused)."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or (isinstance(value, np.ndarray) and value.ndim) or value is None:
        raise TypeError
    return float(value)


def _validate_command(command: Any, name: str, kmax: float) -> Command:
    if not isinstance(command, Command):
        raise PluginError(f"controller {name!r} must return a needle_opt.interfaces.Command(theta, length, curvature), got {_fmt(command)}")
    try:
        theta, length, curvature = (_number(command.theta), _number(command.length), _number(command.curvature))
    except (TypeError, ValueError):
        raise PluginError(f"controller {name!r} must return a Command(theta, length, curvature) of real numbers, got {_fmt(tuple(command))}") from None
    status = command.status
    if not isinstance(status, str) or status not in _STATUSES:
        raise PluginError(f"controller {name!r} returned a Command with status {_fmt(status)}; it must be one of {', '.join(sorted(_STATUSES))}")
    if status in STOP_STATUSES:
        return Command(0.0, 0.0, 0.0, status)
    if not (math.isfinite(theta) and math.isfinite(curvature) and math.isfinite(length)):
        raise PluginError(f"controller {name!r} returned a non-finite command (theta {theta}, length {length}, curvature {curvature})")
    if curvature < 0.0 or curvature > kmax * (1.0 + 1e-9):
        raise PluginError(f"controller {name!r} returned curvature {curvature} outside [0, {kmax}]")
    if length <= 0.0:
        raise PluginError(f"controller {name!r} returned a non-positive length {length}")
    return Command(theta, length, min(curvature, kmax), status)


def _checked_estimate(estimate: Any, name: str, call: str) -> Any:
    """The estimator's result, refused when it is not a finite pose (no position (3,) and unit
    quaternion (4,)); the message names the estimator and the call."""
    position, quaternion = getattr(estimate, "position", None), getattr(estimate, "quaternion", None)
    try:
        p = np.asarray(position, dtype=float)
        q = np.asarray(quaternion, dtype=float)
        ok = p.shape == (3,) and q.shape == (4,) and bool(np.all(np.isfinite(p)) and np.all(np.isfinite(q))) and abs(float(q @ q) - 1.0) < 1e-6
    except (TypeError, ValueError):
        ok = False
    if not ok or not callable(getattr(estimate, "as_vector", None)):
        raise PluginError(f"estimator {name!r} {call} must return a pose (finite position (3,), unit quaternion (4,), as needle_opt.Pose), got {_fmt(estimate)}")
    return estimate


def _call(what: str, name: str, method: Any, *args: Any) -> Any:
    """Call a plug-in's method; an exception it raises becomes a PluginError naming it."""
    try:
        return method(*args)
    except InvalidInputError:
        raise
    except Exception as exc:
        raise PluginError(f"{what} {name!r} raised {type(exc).__name__} in {getattr(method, '__name__', 'a call')}(): {' '.join(str(exc).split())[:200]}") from exc


def _resolve(scene: Scene | None, plan: Plan | Path, config: SimConfig) -> tuple[Scene, Path, Needle, np.ndarray, Plan | Path]:
    """Scene, reference path, needle and target of a trial, with every mismatch refused."""
    if isinstance(plan, Plan):
        if scene is None:
            scene = plan.scene
        elif not isinstance(scene, Scene):
            raise InvalidInputError(f"scene must be a needle_opt.Scene or None, got {type(scene).__name__}")
        elif scene.digest != plan.scene.digest:
            raise OptionsError(
                f"the plan was made in scene {plan.scene.name!r} ({plan.scene.digest[:12]}) but simulate got scene "
                f"{scene.name!r} ({scene.digest[:12]}); pass scene=None, or plan.with_scene(scene) on purpose"
            )
        needle = plan.needle
        if config.needle is not None:
            check_same_needle(config.needle, "SimConfig.needle", needle, "the plan")
        return scene, plan.path(), needle, plan.target.copy(), plan
    if isinstance(plan, Path):
        if not isinstance(scene, Scene):
            raise InvalidInputError(f"scene must be a needle_opt.Scene when simulating a bare Path, got {type(scene).__name__}")
        return scene, plan, config.needle or Needle(), scene.target.copy(), plan
    raise InvalidInputError(f"plan must be a plan or path (needle_opt.Plan or Path), got {type(plan).__name__}")


def simulate(
    scene: Scene | None,
    plan: Plan | Path,
    controller: Any,
    config: SimConfig | None = None,
    *,
    rng: np.random.Generator,
    estimator: Any = None,
    replanner: Any = None,
) -> Trial:
    """Run one closed-loop insertion along ``plan`` with ``controller``.

    Parameters
    ----------
    scene : Scene or None
        Obstacles and workspace the true needle is checked against; ``None`` takes the plan's
        scene. A scene whose :attr:`~needle_opt.Scene.digest` differs from the plan's is refused.
    plan : Plan or Path
        The plan (entry, triplets, needle, target) to follow, or a bare forward reference path
        (then ``scene`` is required, the needle is ``config.needle`` or ``Needle()``, and the target
        is ``scene.target``).
    controller : Controller
        Has ``name``, ``reset(plan_or_path)`` and ``step(estimate, inserted_length) -> Command``; a
        ``needle`` attribute, when present, must equal the trial's needle.
    config : SimConfig, optional
    rng : numpy.random.Generator
        Seeds the initial deviation, the sensor noise and the plant noise (three independent
        child streams, so every controller run with the same seed sees the same entry error and
        the same noise sequence).
    estimator : Estimator, optional
        ``reset(entry_pose)``, ``predict(command)``, ``update(measurement or None) -> Pose``;
        default: :class:`~needle_opt.estimation.NeedleEKF` with ``config.filter_options()``.

    replanner : Replanner, optional
        ``replan(estimate, remaining_length, plan, rng) -> ReplanResult`` (``rrt.TargetTreeReplanner``
        or ``rrt.ArcReplanner``), and optionally ``prepare(plan)`` (called once before the insertion,
        outside the replan timing); required when ``config.replan``, unused otherwise.

    Returns
    -------
    Trial
    """
    if config is None:
        config = SimConfig()
    elif not isinstance(config, SimConfig):
        raise OptionsError(f"config must be a SimConfig, got {type(config).__name__}")
    scene, path, needle, target, reference = _resolve(scene, plan, config)
    if not bool(scene.in_entry_zone(path.entry.position, tolerance=1e-6)):
        raise InvalidInputError(
            f"the path starts at {np.round(path.entry.position, 4).tolist()}, outside the entry zone of scene {scene.name!r} "
            f"(distance {float(scene.entry_zone.distance(path.entry.position[None])[0]):.4g} mm); a needle can only enter there"
        )
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    _check_protocol(controller, "controller", ("reset", "step"), "reset(plan_or_path) and step(estimate, inserted_length)")
    name = str(getattr(controller, "name", type(controller).__name__))
    controller_needle = getattr(controller, "needle", None)
    if controller_needle is not None:
        check_same_needle(controller_needle, f"controller {name!r}", needle, "the simulation")
    if config.replan and replanner is None:
        raise OptionsError("SimConfig(replan=True) needs simulate(..., replanner=...): the core never imports a planner; pass rrt.TargetTreeReplanner() or rrt.ArcReplanner()")
    if config.replan:
        _check_protocol(replanner, "replanner", ("replan",), "replan(estimate, remaining_length, plan, rng)")
    if estimator is None and config.adaptive:
        filter_options = config.needle_filter_options()
        if not filter_options.model_bank:
            estimator = AdaptiveNeedleEKF(needle, filter_options)
        elif filter_options.model_selection == "grid":
            estimator = CurvatureScaleBank(needle, filter_options)
        else:
            estimator = NeedleModelBank(needle, filter_options)
    elif estimator is None:
        estimator = NeedleEKF(path.entry, config.filter_options())
    else:
        _check_protocol(estimator, "estimator", ("reset", "predict", "update"), "reset(entry_pose), predict(command) and update(measurement)")

    init_rng, sensor_rng, plant_rng = rng.spawn(3)
    session = None
    if config.replan:  # a fourth stream, spawned after the others: they stay what they were
        start_plan = reference if isinstance(reference, Plan) else Plan.from_path(path, needle, scene)
        session = ReplanSession(replanner, config.replan_policy, start_plan, rng.spawn(1)[0])
    segments = [(0, path)]  # (first row, reference path) of every plan followed
    kmax = needle.max_curvature
    plant = NeedlePlant(_perturbed_entry(path.entry, config, init_rng), needle, config.plant, plant_rng)
    sensor = TipSensor(config.sensor, sensor_rng)
    estimator_name = str(getattr(estimator, "name", type(estimator).__name__))
    estimate = _checked_estimate(_call("estimator", estimator_name, estimator.reset, path.entry), estimator_name, "reset()")
    _call("controller", name, controller.reset, reference)
    end_tangent = path.end.tangent
    limit = config.max_insertion_factor * path.length

    inserted = 0.0
    rows_inserted, true_rows, est_rows, cov_rows = [], [], [], []
    meas_rows, meas_status, outlier_rows = [], [], []
    jumps = 0
    commands, statuses, times = [], [], []
    trace = [plant.pose.position[None]]
    judge = ClearanceJudge(scene.workspace, scene.obstacles, needle.radius, config.clearance_tolerance)
    collided = judge.check(Motion.still(plant.pose.position)).collided  # an entry inside an obstacle
    finishing = False
    stop_reason = COLLISION if collided else ""
    no_covariance = np.full((6, 6), np.nan)

    def record(measured: np.ndarray | None, status: str, outlier: bool) -> None:
        rows_inserted.append(inserted)
        true_rows.append(plant.pose.as_vector())
        est_rows.append(estimate.as_vector())
        covariance = getattr(estimate, "covariance", None)
        cov_rows.append(no_covariance if covariance is None else covariance)
        meas_rows.append(measured if measured is not None else np.full(3, np.nan))
        meas_status.append(status)
        outlier_rows.append(outlier)

    while True:
        measurement = sensor.measure(plant.pose.position)
        estimate = _checked_estimate(_call("estimator", estimator_name, estimator.update, measurement.position), estimator_name, "update()")
        last = getattr(estimator, "last_update", None)
        accepted = True if last is None else bool(last.accepted)
        jumped_estimate = bool(getattr(last, "jump", False))
        jumps += jumped_estimate
        if jumped_estimate and session is not None:
            session.tip_jumped()
        status = "dropped" if measurement.position is None else ("accepted" if accepted else "rejected")
        record(measurement.position, status, measurement.outlier)
        if collided:
            break
        if finishing:
            stop_reason = REACHED_DEPTH
            break
        remaining = _remaining(path, estimate.position, end_tangent)
        if remaining <= 1e-6:
            stop_reason = REACHED_DEPTH
            break
        new_plan = session.step(estimate, inserted, limit - inserted) if session is not None else None
        if new_plan is not None:
            path = new_plan.path(0.5)  # a replanned arc can be long: exact distances need its samples
            end_tangent = path.end.tangent
            segments.append((len(true_rows) - 1, path))
            _call("controller", name, controller.reset, new_plan)
            remaining = _remaining(path, estimate.position, end_tangent)
        if len(commands) >= config.max_steps:
            stop_reason = STEP_LIMIT
            break
        t0 = time.perf_counter()
        raw = _call("controller", name, controller.step, estimate, inserted)
        times.append(time.perf_counter() - t0)
        command = _validate_command(raw, name, kmax)
        if command.status in STOP_STATUSES:
            times.pop()
            stop_reason = ESTIMATE_LOST
            break
        length = min(command.length, remaining)
        finishing = remaining <= command.length
        gap = plant.until_shift()
        if 1e-9 < gap < length:  # end this step at the shift depth, so the tip jumps exactly there
            length, finishing = gap, False
        shifted = plant.shifted
        _, executed = plant.execute(command.theta, length, command.curvature, motion=True)
        trace.append(executed.sample(config.trace_spacing)[1:])
        jumped = plant.shifted and not shifted
        if jumped:
            trace.append(plant.pose.position[None])
        commands.append((command.theta, length, command.curvature))
        statuses.append(command.status)
        inserted += length
        estimate = _checked_estimate(_call("estimator", estimator_name, estimator.predict, command._replace(length=length)), estimator_name, "predict()")
        verdict = judge.check(executed)
        hit, outside = verdict.collided, verdict.left_workspace
        if jumped:
            # the tissue moved the tip, the needle cut nothing: the motion before the jump (just
            # judged) and after it (the next steps) are checked, and the displaced tip itself
            at_jump = judge.check(Motion.still(plant.pose.position))
            hit, outside = hit or at_jump.collided, outside or at_jump.left_workspace
        if hit:
            collided, stop_reason = True, COLLISION
        elif outside:
            stop_reason = LEFT_WORKSPACE
        elif inserted > limit:
            stop_reason = INSERTION_LIMIT
        if stop_reason:
            record(None, "none", False)
            break

    trace_points = np.vstack(trace)
    true_poses = np.array(true_rows)
    estimated = np.array(est_rows)
    if len(segments) == 1:
        _, err_true = path.distances(true_poses[:, :3])
        _, err_est = path.distances(estimated[:, :3])
    else:  # each instant against the plan followed then
        bounds = [start for start, _ in segments[1:]] + [len(true_poses)]
        err_true = np.concatenate([p.distances(true_poses[a:b, :3])[1] for (a, p), b in zip(segments, bounds)])
        err_est = np.concatenate([p.distances(estimated[a:b, :3])[1] for (a, p), b in zip(segments, bounds)])
    final_error = float(np.linalg.norm(true_poses[-1, :3] - target))
    times_arr = np.array(times)
    metrics = TrialMetrics(
        mean_error=float(np.mean(err_true)),
        mean_error_estimated=float(np.mean(err_est)),
        final_error=final_error,
        max_error=float(np.max(err_true)),
        min_clearance=judge.minimum,
        collided=collided,
        reached=(stop_reason == REACHED_DEPTH and not collided and final_error <= config.target_tolerance),
        stop_reason=stop_reason,
        steps=len(commands),
        inserted_length=float(inserted),
        controller_seconds=float(np.median(times_arr)) if times else math.nan,
        controller_seconds_max=float(np.max(times_arr)) if times else math.nan,
        dropped_frames=sum(s == "dropped" for s in meas_status),
        outliers=int(np.sum(outlier_rows)),
        rejected_measurements=sum(s == "rejected" for s in meas_status),
        fallbacks=sum(s == FALLBACK for s in statuses),
        jumps_detected=jumps,
        **(_replan_metrics(session) if session is not None else {}),
    )
    return Trial(
        controller=name,
        path=path,
        target=target,
        needle=needle,
        inserted=np.array(rows_inserted),
        true_poses=true_poses,
        estimated_poses=estimated,
        covariances=np.array(cov_rows),
        measurements=np.array(meas_rows),
        measurement_status=np.array(meas_status),
        injected_outliers=np.array(outlier_rows, dtype=bool),
        commands=np.array(commands).reshape(-1, 3),
        command_status=tuple(statuses),
        controller_times=times_arr,
        trace=trace_points,
        metrics=metrics,
        replanned=tuple(session.history) if session is not None else (),
    )


def _replan_metrics(session: ReplanSession) -> dict[str, Any]:
    seconds = np.array(session.seconds)
    return {
        "replans": len(session.history),
        "replan_failures": session.failures,
        "replan_seconds": float(np.median(seconds)) if seconds.size else 0.0,
        "replan_seconds_max": float(np.max(seconds)) if seconds.size else 0.0,
    }
