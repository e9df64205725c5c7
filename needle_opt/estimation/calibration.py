r"""The needle calibrated in a tissue: :class:`Calibration` (the curvature scale and the torsional
lag with their uncertainty, saved as a needle file) and :class:`CalibratedScaleBank`, the estimator
that starts the closed loop from it.

A calibration is made by :func:`needle_opt.calibrate` (:mod:`needle_opt.loop.calibrate`: a maximum
a posteriori fit over whole recorded insertions, replaying the plant) or read from a needle file
(:func:`load_needle`, ``needle-opt calibrate --out``). ``SimConfig(calibration=...)`` makes it the
loop's prior: the simulator runs :class:`CalibratedScaleBank` (a
:class:`~needle_opt.estimation.CurvatureScaleBank` whose grid and prior are centred on the
calibrated scale with its width, and whose members apply the calibrated lag), and controllers use
the calibrated κ and lag through its estimate; :meth:`Calibration.calibrated_needle` is the needle a
planner plans with (κmax times the scale).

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
from needle_opt.estimation.grid_bank import CurvatureScaleBank
from needle_opt.estimation.learning import AdaptiveOptions, NeedleEstimate, backlash, command_triple
from needle_opt.model.kinematics import Pose
from needle_opt.needle import Needle, check_needle

__all__ = ["Calibration", "CalibratedScaleBank", "load_needle", "NEEDLE_FORMAT", "SCALE_BOUNDS"]

NEEDLE_FORMAT = "needle-opt needle"
NEEDLE_VERSION = 1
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

    @property
    def covariance(self) -> np.ndarray:
        """Covariance (2, 2) of ``(curvature_scale, torsional_lag)`` (units 1 and rad)."""
        a, b = max(self.curvature_scale_sigma, 1e-9), max(self.torsional_lag_sigma, 1e-9)
        c = self.correlation * a * b
        return np.array([[a * a, c], [c, b * b]])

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
        return replace(self, needle=needle, curvature_scale=self.curvature_scale * factor, curvature_scale_sigma=self.curvature_scale_sigma * factor)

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
        calibration = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "needle"}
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
class CalibratedScaleBank(CurvatureScaleBank):
    """The curvature-scale bank started from a calibration, an :class:`~needle_opt.interfaces.Estimator`
    (``SimConfig(calibration=...)``).

    The grid is ``grid_points`` scales spanning the calibrated scale ± ``grid_width`` of its
    standard deviations (at least ± ``min_half_width``), the prior over it the calibration's
    Gaussian; every member applies the calibrated lag to the commands (the backlash of
    :func:`~needle_opt.estimation.learning.backlash` before the arc and the take-up of a spinning
    step after it), and the estimate carries that lag and the roll bias it causes, so controllers
    undo both (:func:`~needle_opt.estimation.learning.base_rotation_for`). The lag is not learnt
    further; the members' roll absorbs a residual error, as for the plain EKF.

    Parameters
    ----------
    needle : Needle
        The nominal needle of the trial (the calibration is re-based to it, :meth:`Calibration.for_needle`).
    calibration : Calibration
    options : AdaptiveOptions, optional
        The pose filter and the switch probability (its scale prior and grid are replaced).
    """

    name = "calibrated scale bank"
    kind = "calibrated"
    summary = "the curvature-scale bank started from a calibration of the needle in the tissue (--needle FILE), the calibrated lag applied"
    grid_points = 9
    grid_width = 3.0  # standard deviations each side
    min_half_width = 0.03  # a calibration tighter than this still leaves the bank room to correct

    @classmethod
    def for_trial(cls, needle: Needle, config: Any, entry: Pose) -> "CalibratedScaleBank":
        """The calibrated bank for one trial: ``config.calibration`` and ``config.needle_filter_options()``."""
        calibration = getattr(config, "calibration", None)
        if calibration is None:
            raise OptionsError("the calibrated estimator needs SimConfig(calibration=...) (needle-opt calibrate, then --needle FILE)")
        return cls(needle, calibration, config.needle_filter_options())

    def __init__(self, needle: Needle, calibration: Calibration, options: AdaptiveOptions | None = None) -> None:
        if not isinstance(calibration, Calibration):
            raise OptionsError(f"calibration must be a Calibration, got {type(calibration).__name__}")
        calibration = calibration.for_needle(check_needle(needle))
        options = AdaptiveOptions(model_selection="grid") if options is None else options
        if not isinstance(options, AdaptiveOptions):
            raise OptionsError(f"options must be AdaptiveOptions, got {type(options).__name__}")
        half = max(self.grid_width * calibration.curvature_scale_sigma, self.min_half_width)
        low = max(calibration.curvature_scale - half, options.min_scale)
        grid = tuple(float(v) for v in np.linspace(low, calibration.curvature_scale + half, self.grid_points))
        options = replace(options, model_bank=True, model_selection="grid", scale_grid=grid, initial_scale=calibration.curvature_scale,
                          initial_scale_sigma=max(calibration.curvature_scale_sigma, 1e-6), initial_lag=calibration.torsional_lag)
        super().__init__(needle, options)
        self.calibration = calibration
        self.lag = float(calibration.torsional_lag)
        self._offset = 0.0

    def reset(self, entry_pose: Pose, covariance: Any = None) -> NeedleEstimate:
        self._offset = 0.0  # the shaft starts unwound, as the plant
        return super().reset(entry_pose, covariance)

    def predict(self, command: Any) -> NeedleEstimate:
        """Every member through the command as the calibrated needle executes it: the bevel turns
        by the backlash's tip rotation, member ``k`` bends ``scales[k] * curvature``, and a spinning
        step ends with the shaft's take-up (a roll of the tip about body x)."""
        theta, length, curvature = command_triple(command)
        tip, offset = backlash(theta, self._offset, self.lag)
        super().predict((tip, length, curvature))
        if self.lag > 0.0 and length > 0.0 and curvature < self.needle.max_curvature * (1.0 - 1e-12):
            take_up = -self.lag - offset
            for member in self.members:
                member.predict(take_up, 0.0, 0.0)
            offset = -self.lag
            self._cached = None
        self._offset = offset
        return self.estimate

    @property
    def estimate(self) -> NeedleEstimate:
        """The bank's posterior moments with the calibrated lag and the roll bias it causes now
        (no certainty weighting: controllers apply both as they are)."""
        estimate = super().estimate
        object.__setattr__(estimate, "torsional_lag", self.lag)
        object.__setattr__(estimate, "roll_offset", self._offset)
        return estimate
