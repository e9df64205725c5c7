r"""The needle calibrated in a tissue: :class:`Calibration` (the curvature scale and the torsional
lag with their uncertainty, saved as a needle file) and :class:`CalibratedModelBank`, the estimator
that starts the closed loop from it.

A calibration is made by :func:`needle_opt.calibrate` (:mod:`needle_opt.loop.calibrate`: a maximum
a posteriori fit over whole recorded insertions, replaying the plant) or read from a needle file
(:func:`load_needle`, ``needle-opt calibrate --out``). ``SimConfig(calibration=...)`` makes it the
loop's prior: the simulator runs :class:`CalibratedModelBank`, the default switch bank
(:class:`~needle_opt.estimation.NeedleModelBank`) whose nominal model is the calibrated needle
(:class:`CalibratedNeedleEKF`: the calibrated scale and lag) and whose learning model starts from
the calibration's prior; controllers use the calibrated κ and lag through its estimate.
:meth:`Calibration.loop_prior` says what the loop takes from a calibration (it moves off the nominal
needle only where the data show a difference); :meth:`Calibration.calibrated_needle` is the needle
a planner plans with (κmax times the scale).

Why the calibration is not a field of :class:`~needle_opt.Needle`: the needle is the instrument,
the value plans record and every module compares bit for bit; the calibration is how that needle
behaves in one tissue, an estimate with an uncertainty, made after the plan. It names the needle it
refers to and the scene it was made in, and is refused for another radius, spin length or scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from needle_opt import _toml
from needle_opt._files import parse_toml, read_text_file
from needle_opt._validation import _fmt, as_float
from needle_opt.errors import OptionsError
from needle_opt.estimation.ekf import EKFOptions, NeedleEKF, PoseEstimate
from needle_opt.estimation.learning import AdaptiveOptions, NeedleEstimate, backlash
from needle_opt.estimation.model_bank import NeedleModelBank, _with_needle
from needle_opt.model.kinematics import Pose
from needle_opt.needle import Needle, check_needle

__all__ = ["Calibration", "CalibratedModelBank", "CalibratedNeedleEKF", "load_needle", "LAG_EVIDENCE", "SCALE_EVIDENCE", "NEEDLE_FORMAT", "SCALE_BOUNDS"]

NEEDLE_FORMAT = "needle-opt needle"
NEEDLE_VERSION = 1
#: A fitted calibration moves the loop off the nominal needle (a curvature scale of 1, no lag) only
#: where its data show a difference, by a chi-square test with 1 dof (:meth:`Calibration.loop_prior`):
#: the scale's statistic above the 5 % point, the lag's above the 1 % point (the lag's statistic is
#: heavier-tailed than chi-square when there is no lag: on simulated insertions in nominal tissue
#: 7.5 % of records passed the 5 % point 3.84, 2.5 % the 1 % point).
SCALE_EVIDENCE, LAG_EVIDENCE = 3.841, 6.635
#: The curvature scales a calibration may hold (a needle that bends 5x less or 3x more than modelled is another needle).
SCALE_BOUNDS = (0.2, 3.0)


# ---------------------------------------------------------------------------------------- calibration
@dataclass(frozen=True)
class Calibration:
    """The needle's behaviour in a tissue, with its uncertainty: the closed loop's prior.

    Attributes
    ----------
    needle : Needle
        The nominal needle the scale refers to (true natural curvature = ``curvature_scale *
        needle.max_curvature``).
    curvature_scale, curvature_scale_sigma : float
        Estimated true / nominal natural curvature and its standard deviation.
    torsional_lag, torsional_lag_sigma : float
        Estimated base-to-tip backlash (rad, >= 0) and its standard deviation (rad).
    correlation : float
        Correlation of the two estimates, in (-1, 1).
    scene_digest : str
        Anatomy digest of the scene (the tissue: workspace, entry zone and obstacles, not the
        target) the records were made in ("" when unknown); plans to any target in it may use it.
    scene_name : str
    records, frames : int
        How many insertions and measured frames the calibration rests on.
    residual_rms : float
        RMS of the fitted frames' residual per axis, mm (about the imaging noise when the model
        holds; well above it for a record the plant model cannot replay: a shift, process noise).
    rejected_frames : int
        Frames left out as spurious (beyond the gate).
    lag_evidence : float or None
        The data's evidence for a lag: twice the log likelihood ratio of the fit against the same
        fit without a lag (0 when the fit puts the lag at 0; chi-square with 1 dof when there is no
        lag). None when unknown (a calibration not made by :func:`~needle_opt.calibrate`).
    curvature_scale_no_lag, curvature_scale_no_lag_sigma : float or None
        The scale fitted with the lag held at 0, and its standard deviation (None when unknown).
    converged : bool
        The optimiser met its tolerance (False: the estimates are where it stopped, ``message`` says why).
    message : str
    """

    needle: Needle
    curvature_scale: float = 1.0
    curvature_scale_sigma: float = 0.0
    torsional_lag: float = 0.0
    torsional_lag_sigma: float = 0.0
    correlation: float = 0.0
    scene_digest: str = ""
    scene_name: str = ""
    records: int = 0
    frames: int = 0
    residual_rms: float = math.nan
    rejected_frames: int = 0
    lag_evidence: float | None = None
    curvature_scale_no_lag: float | None = None
    curvature_scale_no_lag_sigma: float | None = None
    converged: bool = True
    message: str = ""

    def __post_init__(self) -> None:
        check_needle(self.needle, "calibration needle")
        object.__setattr__(self, "curvature_scale", as_float("calibration curvature_scale", self.curvature_scale, OptionsError, low=SCALE_BOUNDS[0], high=SCALE_BOUNDS[1]))
        object.__setattr__(self, "torsional_lag", as_float("calibration torsional_lag", self.torsional_lag, OptionsError, low=0.0, high=math.pi))
        for name in ("curvature_scale_sigma", "torsional_lag_sigma"):
            object.__setattr__(self, name, as_float(f"calibration {name}", getattr(self, name), OptionsError, nonnegative=True, high=10.0))
        object.__setattr__(self, "correlation", as_float("calibration correlation", self.correlation, OptionsError, low=-0.999999, high=0.999999))
        for name in ("scene_digest", "scene_name", "message"):
            if not isinstance(getattr(self, name), str):
                raise OptionsError(f"calibration {name} must be a string, got {_fmt(getattr(self, name))}")
        for name in ("records", "frames", "rejected_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise OptionsError(f"calibration {name} must be an integer >= 0, got {_fmt(value)}")
            object.__setattr__(self, name, int(value))
        if not isinstance(self.converged, bool):
            raise OptionsError(f"calibration converged must be a bool, got {_fmt(self.converged)}")
        object.__setattr__(self, "residual_rms", float(self.residual_rms))
        for name in ("lag_evidence", "curvature_scale_no_lag", "curvature_scale_no_lag_sigma"):  # None: unknown
            if getattr(self, name) is not None:
                object.__setattr__(self, name, as_float(f"calibration {name}", getattr(self, name), OptionsError, nonnegative=True, high=1e9))
        if (self.curvature_scale_no_lag is None) != (self.curvature_scale_no_lag_sigma is None):
            raise OptionsError("calibration curvature_scale_no_lag and curvature_scale_no_lag_sigma go together: give both or neither")

    @property
    def covariance(self) -> np.ndarray:
        """Covariance (2, 2) of ``(curvature_scale, torsional_lag)`` (units 1 and rad)."""
        a, b = max(self.curvature_scale_sigma, 1e-9), max(self.torsional_lag_sigma, 1e-9)
        c = self.correlation * a * b
        return np.array([[a * a, c], [c, b * b]])

    def loop_prior(self, needle: Needle | None = None) -> tuple[float, float, float, float]:
        """``(scale, scale_sigma, lag, lag_sigma)`` the closed loop starts from (units 1 and rad),
        the scale referred to ``needle`` (default: the calibration's own; another κmax of the same
        instrument re-bases it, :meth:`for_needle`, after the decisions below, which are taken
        against the calibration's own needle).

        A fitted calibration (one with :attr:`lag_evidence`) moves the loop off the nominal needle
        only where its data show a difference, each by a chi-square test with 1 dof:

        * the lag, when :attr:`lag_evidence` (twice the log likelihood ratio of a lag against
          none) exceeds :data:`LAG_EVIDENCE` (1 %); otherwise the loop starts from the fit
          without a lag (:attr:`curvature_scale_no_lag` with its sd, lag 0). Without a lag, noise
          alone fits a few degrees of one, sometimes 15–20° with a Laplace sd of 5° (the lag sits
          at the bound of the fit, where the backlash's kink makes its likelihood far from
          Gaussian), and a needle steered with a spurious lag is steered worse than with none;
        * the scale, when ``((scale - 1) / scale_sigma)²`` exceeds :data:`SCALE_EVIDENCE` (5 %;
          its likelihood is close to Gaussian); otherwise 1, the lag then conditioned on it
          (Gaussian, with the fit's correlation).

        The standard deviations stay the calibration's (the learning model's prior). A
        calibration without :attr:`lag_evidence` (written by hand) is taken as it is.
        """
        scale, scale_sigma = self.curvature_scale, self.curvature_scale_sigma
        lag, lag_sigma = self.torsional_lag, self.torsional_lag_sigma
        if self.lag_evidence is None:
            return self.for_needle(needle).loop_prior() if needle is not None and needle != self.needle else (scale, scale_sigma, lag, lag_sigma)
        if self.lag_evidence <= LAG_EVIDENCE and self.curvature_scale_no_lag is not None:
            scale, scale_sigma, lag = float(np.clip(self.curvature_scale_no_lag, *SCALE_BOUNDS)), self.curvature_scale_no_lag_sigma, 0.0
        if scale_sigma > 0.0 and ((scale - 1.0) / scale_sigma) ** 2 <= SCALE_EVIDENCE:
            if lag > 0.0:
                lag = float(np.clip(lag + self.correlation * lag_sigma / scale_sigma * (1.0 - scale), 0.0, math.pi))
            scale = 1.0
        factor = 1.0 if needle is None else self.needle.max_curvature / self.for_needle(needle).needle.max_curvature
        return scale * factor, scale_sigma * factor, lag, lag_sigma

    @property
    def effective_max_curvature(self) -> float:
        """The curvature the needle really reaches at full bevel in this tissue, 1/mm."""
        return self.curvature_scale * self.needle.max_curvature

    def calibrated_needle(self) -> Needle:
        """The needle a planner plans with: the nominal one with κmax times the calibrated scale
        (its radius, spin length and control reserve kept)."""
        return replace(self.needle, max_curvature=self.effective_max_curvature)

    def for_needle(self, needle: Needle) -> "Calibration":
        """This calibration referred to ``needle``: the same needle, or one that differs only in its
        κmax (a plan made with :meth:`calibrated_needle`): the scale is re-based so the true
        natural curvature stays the same. Another radius or spin length is an
        :class:`OptionsError` naming the field."""
        check_needle(needle)
        if needle == self.needle:
            return self
        for name in ("radius", "spin_length"):
            if getattr(needle, name) != getattr(self.needle, name):
                raise OptionsError(
                    f"the calibration is for a needle of {name} {getattr(self.needle, name):.6g}, not {getattr(needle, name):.6g}: "
                    "calibrate this needle in the tissue (needle-opt calibrate)")
        factor = self.needle.max_curvature / needle.max_curvature
        rebased = {name: getattr(self, name) * factor for name in ("curvature_scale", "curvature_scale_sigma", "curvature_scale_no_lag", "curvature_scale_no_lag_sigma")
                   if getattr(self, name) is not None}
        return replace(self, needle=needle, **rebased)

    def check_scene(self, scene: Any, where: str = "the plan") -> None:
        """:class:`OptionsError` when ``scene`` is not the tissue this calibration was made in."""
        if self.scene_digest and getattr(scene, "anatomy_digest", None) != self.scene_digest:
            raise OptionsError(
                f"the calibration was made in scene {self.scene_name!r} ({self.scene_digest[:12]}) but {where} is in scene "
                f"{getattr(scene, 'name', '?')!r} ({str(getattr(scene, 'anatomy_digest', ''))[:12]}): field 'scene' differs; calibrate in this tissue")

    def describe(self) -> str:
        """One line: ``curvature scale 0.812 ± 0.031, torsional lag 29.1° ± 2.4° (1 record, 71 frames)``."""
        return (
            f"curvature scale {self.curvature_scale:.3f} ± {self.curvature_scale_sigma:.3f} (kappa_max {self.effective_max_curvature:.5g} 1/mm), "
            f"torsional lag {math.degrees(self.torsional_lag):.1f}° ± {math.degrees(self.torsional_lag_sigma):.1f}°, correlation {self.correlation:+.2f} "
            f"({self.records} record{'s' if self.records != 1 else ''}, {self.frames} frames, residual RMS {self.residual_rms:.2f} mm)"
        )

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        """Plain data: the needle file's tables (``[needle]``, ``[calibration]``)."""
        calibration = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "needle" and getattr(self, f.name) is not None}
        return {"format": NEEDLE_FORMAT, "version": NEEDLE_VERSION, "units": "mm, rad, 1/mm", "needle": self.needle.to_dict(), "calibration": calibration}

    @classmethod
    def from_dict(cls, data: Any, where: str = "needle file") -> "Calibration":
        """Build from :meth:`to_dict`'s data; unknown or missing keys raise :class:`OptionsError` naming them."""
        if not isinstance(data, dict):
            raise OptionsError(f"{where} must be a table")
        if data.get("format") != NEEDLE_FORMAT:
            raise OptionsError(f"{where} is not a needle-opt needle file (format = {data.get('format')!r}, expected {NEEDLE_FORMAT!r})")
        if type(data.get("version")) is not int or data["version"] != NEEDLE_VERSION:
            raise OptionsError(f"{where} has needle format version {data.get('version')!r}; this needle-opt reads version {NEEDLE_VERSION}")
        unknown = sorted(set(data) - {"format", "version", "units", "needle", "calibration"})
        if unknown:
            raise OptionsError(f"unknown key {unknown[0]!r} in {where} (allowed: calibration, format, needle, units, version)")
        for key in ("needle", "calibration"):
            if key not in data:
                raise OptionsError(f"missing table [{key}] in {where}")
        table = data["calibration"]
        if not isinstance(table, dict):
            raise OptionsError(f"{where} [calibration] must be a table")
        allowed = {f.name for f in fields(cls)} - {"needle"}
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise OptionsError(f"unknown key {unknown[0]!r} in {where} [calibration] (allowed: {', '.join(sorted(allowed))})")
        for key in ("curvature_scale", "curvature_scale_sigma", "torsional_lag", "torsional_lag_sigma"):
            if key not in table:
                raise OptionsError(f"missing key {key!r} in {where} [calibration]")
        return cls(needle=Needle.from_dict(data["needle"], f"{where} [needle]"), **table)

    def save(self, file: str | FilePath) -> str:
        """Write the needle file (TOML, floats bit-exact); :func:`load_needle` reads it. Returns its text."""
        text = "# needle-opt needle file: the nominal needle and its calibration in the tissue (needle-opt calibrate)\n" + _toml.dumps(self.to_dict())
        FilePath(file).write_text(text, encoding="utf-8")
        return text

    @classmethod
    def load(cls, file: str | FilePath) -> "Calibration":
        """Read a needle file written by :meth:`save` (``needle-opt calibrate --out``)."""
        where = f"needle file {str(file)!r}"
        return cls.from_dict(parse_toml(read_text_file(file, "needle file", OptionsError), where, OptionsError), where)


def load_needle(file: str | FilePath) -> Calibration:
    """The calibrated needle of a needle file (:meth:`Calibration.load`): ``.needle`` is the nominal
    :class:`~needle_opt.Needle`, the rest its calibration in the tissue."""
    return Calibration.load(file)


# ---------------------------------------------------------------------------------------- the loop's prior
class CalibratedNeedleEKF(NeedleEKF):
    """The plain pose EKF of a calibrated needle: a command of curvature ``κ`` bends ``scale * κ``
    and the bevel turns through the backlash of half-width ``lag`` (the backlash of
    :func:`~needle_opt.estimation.learning.backlash` before the arc, the take-up of a spinning step
    after it, as :class:`~needle_opt.loop.plant.NeedlePlant` executes it). With ``scale = 1`` and
    ``lag = 0`` it is :class:`~needle_opt.estimation.NeedleEKF` bit for bit.

    Parameters
    ----------
    initial : Pose
    options : EKFOptions
    initial_covariance : array_like (6, 6), optional
    needle : Needle
        The nominal needle the commands refer to (its κmax decides which steps spin).
    scale : float
        True / nominal natural curvature.
    lag : float
        Backlash half-width, rad (>= 0).
    """

    def __init__(self, initial: Pose, options: EKFOptions | None, initial_covariance: Any, needle: Needle, scale: float, lag: float) -> None:
        self.needle = check_needle(needle)
        self.scale = as_float("scale", scale, OptionsError, low=SCALE_BOUNDS[0], high=SCALE_BOUNDS[1])
        self.lag = as_float("lag", lag, OptionsError, low=0.0, high=math.pi)
        self.roll_offset = 0.0
        super().__init__(initial, options, initial_covariance)

    def reset(self, pose: Pose, covariance: Any = None) -> PoseEstimate:
        self.roll_offset = 0.0  # the shaft starts unwound, as the plant
        return super().reset(pose, covariance)

    def _predict(self, theta: float, length: float, curvature: float) -> None:
        """Propagate a checked command ``(theta, length, curvature)`` as the calibrated needle
        executes it (:meth:`predict` and the model bank both come here)."""
        tip, offset = backlash(theta, self.roll_offset, self.lag)
        super()._predict(tip, length, self.scale * curvature)
        if self.lag > 0.0 and length > 0.0 and curvature < self.needle.max_curvature * (1.0 - 1e-12):
            super()._predict(-self.lag - offset, 0.0, 0.0)  # the spin winds the shaft: the tip trails by the lag
            offset = -self.lag
        self.roll_offset = offset


class CalibratedModelBank(NeedleModelBank):
    """The default switch bank (:class:`~needle_opt.estimation.NeedleModelBank`) started from a
    calibration, an :class:`~needle_opt.interfaces.Estimator` (``SimConfig(calibration=...)``).

    Its nominal model is the calibrated needle: a :class:`CalibratedNeedleEKF` that bends the
    calibrated scale times the commanded curvature and applies the calibrated lag (controllers get
    that scale, lag and roll bias, and undo them); the learning model is the
    :class:`~needle_opt.estimation.AdaptiveNeedleEKF` whose prior is the calibration (its scale and
    lag, with their standard deviations). Until Page's CUSUM test of the learning model against
    the calibrated one passes ``options.engage_threshold``, controllers steer the calibrated
    needle exactly; after it, the learning model (a tissue unlike the one calibrated in).

    The loop's prior is :meth:`Calibration.loop_prior`: a lag the calibration does not tell apart
    from 0 is taken as 0.

    Parameters
    ----------
    needle : Needle
        The nominal needle of the trial (the calibration is re-based to it, :meth:`Calibration.for_needle`).
    calibration : Calibration
    options : AdaptiveOptions, optional
        The pose filter, the CUSUM threshold and the learning filter's random walks (its scale and
        lag priors are replaced by the calibration's).
    """

    name = "calibrated model bank"
    kind = "calibrated"
    summary = "the switch bank started from a calibration of the needle in the tissue (--needle FILE): the calibrated needle until the data show otherwise"
    selection = "switch"

    @classmethod
    def for_trial(cls, needle: Needle, config: Any, entry: Pose) -> "CalibratedModelBank":
        """The calibrated bank for one trial: ``config.calibration`` and ``config.needle_filter_options()``."""
        calibration = getattr(config, "calibration", None)
        if calibration is None:
            raise OptionsError("the calibrated estimator needs SimConfig(calibration=...) (needle-opt calibrate, then --needle FILE)")
        return cls(needle, calibration, config.needle_filter_options())

    def __init__(self, needle: Needle, calibration: Calibration, options: AdaptiveOptions | None = None) -> None:
        if not isinstance(calibration, Calibration):
            raise OptionsError(f"calibration must be a Calibration, got {type(calibration).__name__}")
        scale, scale_sigma, lag, lag_sigma = calibration.loop_prior(check_needle(needle))  # another radius or spin length: refused
        calibration = calibration.for_needle(needle)
        options = AdaptiveOptions() if options is None else options
        if not isinstance(options, AdaptiveOptions):
            raise OptionsError(f"options must be AdaptiveOptions, got {type(options).__name__}")
        options = replace(options, model_bank=True, model_selection=self.selection, initial_scale=scale, initial_scale_sigma=scale_sigma,
                          initial_lag=lag, initial_lag_sigma=lag_sigma)
        super().__init__(needle, options)
        self.calibration = calibration
        self.scale, self.lag = scale, lag

    def reset(self, entry_pose: Pose, covariance: Any = None) -> NeedleEstimate:
        """Start an insertion at ``entry_pose``; the learning model's prior (8, 8) is ``covariance``,
        or the options' pose prior with the calibration's covariance of the scale and the lag."""
        if covariance is None:
            covariance = self.options.initial_covariance()
            if self.lag > 0.0:  # the lag was kept: so is its correlation with the scale
                covariance[6, 7] = covariance[7, 6] = self.calibration.correlation * self.options.initial_scale_sigma * self.options.initial_lag_sigma
        return super().reset(entry_pose, covariance)

    def _nominal_filter(self, entry_pose: Pose, covariance: np.ndarray) -> CalibratedNeedleEKF:
        return CalibratedNeedleEKF(entry_pose, self.options.pose, covariance, self.needle, self.scale, self.lag)

    @property
    def estimate(self) -> NeedleEstimate:
        """The calibrated needle's estimate (its pose, the calibrated scale and lag, its roll bias
        now) until the learning model is engaged, then the learning model's."""
        self._require_started()
        if self.engaged:
            return self.learning.estimate
        nominal = self.nominal.estimate
        estimate = _with_needle(np.asarray(nominal.position), np.asarray(nominal.quaternion), np.asarray(nominal.covariance), self.learning, 0.0)
        for name, value in (("curvature_scale", self.scale), ("prior_scale", self.scale), ("torsional_lag", self.lag), ("prior_lag", self.lag),
                            ("roll_offset", self.nominal.roll_offset)):
            object.__setattr__(estimate, name, value)  # model weight 0: controllers apply these as they are
        return estimate
