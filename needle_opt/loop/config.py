"""Settings of one closed-loop trial (:class:`SimConfig`) and the reasons a trial ends."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from needle_opt._validation import _fmt, as_array, as_float, as_int, strict_options
from needle_opt.errors import OptionsError
from needle_opt.estimation import AdaptiveOptions, EKFOptions, estimators
from needle_opt.estimation.calibration import Calibration
from needle_opt.loop.plant import PlantOptions
from needle_opt.loop.replanning import ReplanPolicy
from needle_opt.loop.sensor import SensorOptions
from needle_opt.needle import Needle

__all__ = ["SimConfig", "REACHED_DEPTH", "COLLISION", "LEFT_WORKSPACE", "ESTIMATE_LOST", "INSERTION_LIMIT", "STEP_LIMIT"]

REACHED_DEPTH = "reached depth"
COLLISION = "collision"
LEFT_WORKSPACE = "left workspace"
ESTIMATE_LOST = "estimate lost"
INSERTION_LIMIT = "insertion limit"
STEP_LIMIT = "step limit"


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
    estimator : str or None
        The estimator by its ``kind`` (:func:`needle_opt.estimation.estimators`: ``"ekf"``,
        ``"learning"``, ``"switch"``, ``"mixture"``, ``"grid"``, ``"calibrated"`` (needs
        ``calibration``), ``"dead-reckoning"``, or any class
        dropped into ``needle_opt/estimation/``). ``None`` (default): chosen by ``adaptive`` and
        ``needle_filter`` as below (:meth:`estimator_kind`).
    adaptive : bool
        Estimate the needle too (the default): the default estimator becomes
        :class:`~needle_opt.estimation.NeedleModelBank` (the nominal EKF and the
        :class:`~needle_opt.estimation.AdaptiveNeedleEKF` of pose, curvature scale and
        torsional lag, weighed by the data; ``needle_filter.model_bank=False``: the learning
        filter alone), whose :class:`~needle_opt.estimation.NeedleEstimate` lets the
        controllers use the estimated κ and roll once the data show the needle is off-nominal
        (``needle_filter.model_selection``; ``"grid"`` runs
        :class:`~needle_opt.estimation.CurvatureScaleBank` instead). False: the plain pose EKF
        (the paper's loop).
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
    calibration : Calibration or None
        The needle calibrated in this tissue (:func:`~needle_opt.loop.calibrate.calibrate`,
        a needle file from ``needle-opt calibrate``): the loop's prior. With ``estimator=None`` it
        selects :class:`~needle_opt.estimation.calibration.CalibratedModelBank` (kind
        ``"calibrated"``: the switch bank whose nominal model is the calibrated needle, its
        learning model started from the calibration; :meth:`Calibration.loop_prior
        <needle_opt.estimation.calibration.Calibration.loop_prior>`), whatever ``adaptive`` says,
        and controllers use the calibrated κ and lag through its estimate. It belongs to the loop, not to :class:`~needle_opt.Needle`:
        the needle is the instrument (what plans record and compare bit for bit), the calibration
        how it behaves in one tissue, with an uncertainty. A calibration of another needle radius
        or spin length, or made in another scene, is an :class:`OptionsError` naming the field.
    clearance_tolerance : float
        Accuracy of the collision judge, mm (1e-6 to 0.005): ``min_clearance`` is never above the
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
    estimator: str | None = None
    needle_filter: AdaptiveOptions = field(default_factory=AdaptiveOptions)
    replan: bool = False
    replan_policy: ReplanPolicy = field(default_factory=ReplanPolicy)
    calibration: Calibration | None = None
    max_steps: int = 20_000

    def __post_init__(self) -> None:
        if self.calibration is not None and not isinstance(self.calibration, Calibration):
            raise OptionsError(f"calibration must be a needle_opt.Calibration or None, got {type(self.calibration).__name__}")
        if isinstance(self.estimator, str) and self.estimator == "calibrated" and self.calibration is None:
            raise OptionsError("estimator 'calibrated' needs SimConfig(calibration=...) (needle_opt.calibrate, or a needle file from needle-opt calibrate)")
        for name, kind in (("needle_filter", AdaptiveOptions), ("replan_policy", ReplanPolicy)):
            if not isinstance(getattr(self, name), kind):
                raise OptionsError(f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        for name in ("adaptive", "replan"):
            if not isinstance(getattr(self, name), bool):
                raise OptionsError(f"{name} must be a bool, got {_fmt(getattr(self, name))}")
        for name, kind in (("plant", PlantOptions), ("sensor", SensorOptions), ("ekf", EKFOptions)):
            if not isinstance(getattr(self, name), kind):
                raise OptionsError(f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        if self.estimator is not None and (not isinstance(self.estimator, str) or not self.estimator):
            raise OptionsError(f"estimator must be an estimator kind (a non-empty string) or None, got {_fmt(self.estimator)}")
        if self.estimator is not None and self.estimator not in estimators():
            raise OptionsError(f"estimator {self.estimator!r:.60} is not an estimator kind; known: {', '.join(estimators())}")
        if not isinstance(self.matched_filter, bool):
            raise OptionsError(f"matched_filter must be a bool, got {_fmt(self.matched_filter)}")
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

    def estimator_kind(self) -> str:
        """The ``kind`` of the trial's estimator: ``estimator``, or what ``adaptive`` and
        ``needle_filter`` choose (``"calibrated"`` with a ``calibration``; ``"ekf"``; ``"learning"``
        without a model bank; else the ``model_selection``: ``"switch"``, ``"mixture"`` or ``"grid"``)."""
        if self.estimator is not None:
            return self.estimator
        if self.calibration is not None:
            return "calibrated"
        if not self.adaptive:
            return "ekf"
        return self.needle_filter.model_selection if self.needle_filter.model_bank else "learning"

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
