r"""Calibrating the needle in the tissue from whole recorded insertions.

Online, a needle's curvature scale is learnt late: over the first ~35 mm at 1 mm imaging a nominal
and a 20 % softer needle are indistinguishable. A recorded insertion holds the whole path's
evidence at once. :func:`calibrate` fits, by maximum a posteriori over every frame of one or more
recorded insertions (:class:`InsertionRecord`; :func:`read_records` reads the directories
``needle-opt simulate --out`` and ``needle-opt serve --out`` write: ``record.toml`` and ``trials.csv``
with the executed commands),

* the curvature scale ``s`` (true / nominal natural curvature) and the torsional lag ``λ`` (rad;
  the backlash of :class:`~needle_opt.loop.plant.NeedlePlant`), shared by all records, flat priors
  (``s`` in ``[0.2, 3]``, ``λ`` in ``[0, π]``), or the information of an earlier calibration;
* per record, the entry pose: a world shift ``δp`` and a body rotation vector ``δφ`` (roll, about
  y, about z) with the Gaussian priors the record states (nuisance parameters),

by replaying the recorded commands through the plant (the code the simulator's true needle runs)
and minimising

.. math::

    \sum_k \lVert z_k - p_k(s, λ, δp, δφ) \rVert^2 / σ^2
    + \lVert δp \rVert^2 / σ_p^2 + δφ_{roll}^2 / σ_r^2 + (δφ_y^2 + δφ_z^2) / σ_h^2

with :func:`scipy.optimize.least_squares` from two starting lags (the lag and the entry roll trade
against each other). The entry pose enters exactly as a rigid motion of the replayed path (the
plant moves in its body frame), so one replay per ``(s, λ)`` serves all its Jacobian columns. The
standard deviations are the Laplace (Gauss–Newton) ones: the inverse of ``JᵀJ`` at the optimum,
marginalised over the entry; with the lag at its bound 0 the scale's is the one conditional on
``λ = 0``. :func:`fisher_information` gives the same matrix at the truth, whose inverse is the
Cramér–Rao bound the tests and ``studies/calibration.py`` check the fit against. Frames more than
``gate`` (chi-square, 3 dof) off after a first fit are left out and the fit is repeated (spurious
detections).

Not modelled: curvature or roll process noise in the plant, tissue boundaries and shifts (the
replay is deterministic); such records show up as a residual RMS above the imaging noise
(:attr:`~needle_opt.estimation.calibration.Calibration.residual_rms`).
"""

from __future__ import annotations

import tomllib

import logging
import math
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Any, Sequence

import numpy as np

from needle_opt import _toml
from needle_opt._files import file_name, parse_toml, read_text_file
from needle_opt._validation import _fmt, as_array, as_float
from needle_opt.errors import InvalidInputError
from needle_opt.estimation.calibration import SCALE_BOUNDS, Calibration
from needle_opt.estimation.learning import command_triple
from needle_opt.loop.plant import NeedlePlant, PlantOptions
from needle_opt.model.kinematics import Pose
from needle_opt.model.rotations import quat_conjugate, quat_from_rotvec, quat_multiply, quat_normalize, quat_to_matrix, quat_to_rotvec
from needle_opt.needle import INSTRUMENT_FIELDS
from needle_opt.plan import Plan, plan_from_dict

logger = logging.getLogger(__name__)

__all__ = ["InsertionRecord", "calibrate", "fisher_information", "read_records", "write_record_file", "RECORD_FORMAT", "COMMAND_COLUMNS"]

RECORD_FORMAT = "needle-opt record"
RECORD_VERSION = 1
RECORD_FILE = "record.toml"
TRIALS_FILE = "trials.csv"
#: The command columns of a record's trials file: the command executed after each sensing instant
#: (empty / NaN on the last row).
COMMAND_COLUMNS = ("cmd_theta_rad", "cmd_length_mm", "cmd_curvature_per_mm")
MEASUREMENT_COLUMNS = ("meas_x_mm", "meas_y_mm", "meas_z_mm")
_LAG_BOUNDS = (0.0, math.pi)
_PLANT_MODELS = ("duty_cycled", "ideal")


# ---------------------------------------------------------------------------------------- records
@dataclass(frozen=True, eq=False)
class InsertionRecord:
    """One recorded insertion: the plan followed, the executed commands and the imaged tip.

    Attributes
    ----------
    plan : Plan
        The plan that was followed (its needle is the nominal one the commands refer to, its scene
        the tissue).
    commands : ndarray (K, 3)
        Executed ``[theta rad, length mm, curvature 1/mm]`` in order (the one argument order).
    measurements : ndarray (K+1, 3)
        Imaged tip position before the first command and after each one, mm; NaN rows are frames
        without a measurement.
    measurement_sigma : float
        Imaging noise per axis, mm (> 0).
    entry_position_sigma, entry_heading_sigma, entry_roll_sigma : float
        Prior spread of the true entry around ``plan.entry``: per axis (mm), of the insertion
        direction (rad, about body y and z) and of the bevel roll (rad); > 0.
    plant_model : str
        How the needle executes a command: ``"duty_cycled"`` (literal duty cycling, the real
        needle) or ``"ideal"`` (the effective-curvature arc).
    source : str
        Where the record came from (a directory and trial number), for messages.
    """

    plan: Plan
    commands: np.ndarray
    measurements: np.ndarray
    measurement_sigma: float = 1.0
    entry_position_sigma: float = 1.0
    entry_heading_sigma: float = 0.05
    entry_roll_sigma: float = 0.05
    plant_model: str = "duty_cycled"
    source: str = "record"

    def __post_init__(self) -> None:
        if not isinstance(self.plan, Plan):
            raise InvalidInputError(f"record plan must be a needle_opt.Plan, got {type(self.plan).__name__}")
        commands = as_array(f"{self.source} commands", self.commands, (None, 3))
        if commands.shape[0] == 0:
            raise InvalidInputError(f"{self.source} has no executed command")
        for k, row in enumerate(commands):
            command_triple(row)  # finite roll, length in [0, 2 m], curvature in [0, 1/mm]
        measurements = np.array(self.measurements, dtype=float)
        if measurements.shape != (commands.shape[0] + 1, 3):
            raise InvalidInputError(
                f"{self.source} measurements must have shape ({commands.shape[0] + 1}, 3) (one frame before the first command and after each), got {measurements.shape}")
        if np.isinf(measurements).any():
            raise InvalidInputError(f"{self.source} measurements must be finite or NaN (a missing frame)")
        if np.count_nonzero(np.isfinite(measurements).all(axis=1)) < 3:
            raise InvalidInputError(f"{self.source} has fewer than 3 measured frames: nothing to calibrate from")
        for name in ("measurement_sigma", "entry_position_sigma", "entry_heading_sigma", "entry_roll_sigma"):
            object.__setattr__(self, name, as_float(f"{self.source} {name}", getattr(self, name), positive=True))
        if self.plant_model not in _PLANT_MODELS:
            raise InvalidInputError(f"{self.source} plant_model must be one of {_PLANT_MODELS}, got {_fmt(self.plant_model)}")
        commands.setflags(write=False)
        measurements.setflags(write=False)
        object.__setattr__(self, "commands", commands)
        object.__setattr__(self, "measurements", measurements)

    @classmethod
    def from_trial(cls, trial: Any, plan: Plan, config: Any, source: str = "trial") -> "InsertionRecord":
        """The record of a simulated :class:`~needle_opt.loop.simulate.Trial` of ``plan`` run with
        ``config`` (a :class:`~needle_opt.loop.simulate.SimConfig`: its sensor noise, entry spreads
        and plant model)."""
        measured = np.array(trial.measurements, dtype=float)
        return cls(
            plan=plan,
            commands=np.asarray(trial.commands, dtype=float),
            measurements=measured[: len(trial.commands) + 1],
            measurement_sigma=max(float(config.sensor.noise), 1e-3),
            entry_position_sigma=max(float(config.initial_position_sigma), 1e-3),
            entry_heading_sigma=max(float(config.initial_heading_sigma), 1e-4),
            entry_roll_sigma=max(float(config.initial_roll_sigma), 1e-4),
            plant_model=config.plant.model,
            source=source,
        )

    @property
    def frames(self) -> int:
        """Number of measured frames."""
        return int(np.count_nonzero(np.isfinite(self.measurements).all(axis=1)))


def write_record_file(directory: str | FilePath, plan: Plan, *, measurement_sigma: float, entry_position_sigma: float,
                      entry_heading_sigma: float, entry_roll_sigma: float, plant_model: str = "duty_cycled") -> FilePath:
    """Write ``record.toml`` beside a trials file: the plan followed (inline) and what the
    calibration needs to know about the imaging and the entry. The trials file itself
    (``trials.csv``: columns ``trial``, ``meas_x_mm``, ``meas_y_mm``, ``meas_z_mm`` and the
    :data:`COMMAND_COLUMNS`, one row per sensing instant) is written by whoever ran the insertion
    (``needle-opt simulate``, ``needle-opt serve``). Returns the file written."""
    directory = FilePath(directory)
    record = {
        "format": RECORD_FORMAT,
        "version": RECORD_VERSION,
        "trials_file": TRIALS_FILE,
        "measurement_sigma_mm": float(measurement_sigma),
        "entry_position_sigma_mm": float(entry_position_sigma),
        "entry_heading_sigma_rad": float(entry_heading_sigma),
        "entry_roll_sigma_rad": float(entry_roll_sigma),
        "plant_model": str(plant_model),
        "plan": tomllib.loads(plan.to_toml(directory.resolve())),  # signed (plan_digest), as a plan file is
    }
    file = directory / RECORD_FILE
    file.write_text(_toml.dumps(record), encoding="utf-8")
    return file


def read_records(directory: str | FilePath) -> list[InsertionRecord]:
    """Every insertion recorded in ``directory`` (``record.toml`` + its trials file, one record per
    trial), or :class:`InvalidInputError` naming the file and the field."""
    directory = file_name(directory, "record directory", InvalidInputError)
    record_file = directory / RECORD_FILE
    if not record_file.is_file():
        raise InvalidInputError(f"record directory {str(directory)!r} has no {RECORD_FILE} (`needle-opt simulate --out DIR` and `needle-opt serve --out DIR` write one)")
    where = f"record file {str(record_file)!r}"
    data = parse_toml(read_text_file(record_file, "record file", InvalidInputError), where, InvalidInputError)
    if data.get("format") != RECORD_FORMAT:
        raise InvalidInputError(f"{where} is not a needle-opt record (format = {data.get('format')!r}, expected {RECORD_FORMAT!r})")
    if type(data.get("version")) is not int or data["version"] != RECORD_VERSION:
        raise InvalidInputError(f"{where} has record format version {data.get('version')!r}; this needle-opt reads version {RECORD_VERSION}")
    for key in ("plan", "measurement_sigma_mm", "entry_position_sigma_mm", "entry_heading_sigma_rad", "entry_roll_sigma_rad"):
        if key not in data:
            raise InvalidInputError(f"missing key {key!r} in {where}")
    plan = plan_from_dict(data["plan"], f"{where} [plan]", directory.resolve())
    trials_file = directory / str(data.get("trials_file", TRIALS_FILE))
    text = read_text_file(trials_file, "trials file", InvalidInputError)
    lines = [line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise InvalidInputError(f"trials file {str(trials_file)!r} is empty")
    header = [h.strip() for h in lines[0].split(",")]
    missing = [c for c in ("trial", *MEASUREMENT_COLUMNS, *COMMAND_COLUMNS) if c not in header]
    if missing:
        raise InvalidInputError(
            f"trials file {str(trials_file)!r} has no column {missing[0]!r}: it records no commands (write it with `needle-opt simulate --out DIR`)")
    try:
        table = np.array([[float(v) if v.strip() else math.nan for v in line.split(",")] for line in lines[1:]], dtype=float)
    except ValueError:
        raise InvalidInputError(f"trials file {str(trials_file)!r} has a non-numeric value") from None
    if table.ndim != 2 or table.shape[0] == 0 or table.shape[1] != len(header):
        raise InvalidInputError(f"trials file {str(trials_file)!r} has a short or empty row")
    col = {name: header.index(name) for name in header}
    settings = dict(
        measurement_sigma=data["measurement_sigma_mm"],
        entry_position_sigma=data["entry_position_sigma_mm"],
        entry_heading_sigma=data["entry_heading_sigma_rad"],
        entry_roll_sigma=data["entry_roll_sigma_rad"],
        plant_model=data.get("plant_model", "duty_cycled"),
    )
    records = []
    trial_ids = table[:, col["trial"]]
    for trial in dict.fromkeys(trial_ids.tolist()):
        rows = table[trial_ids == trial]
        commands = rows[:, [col[c] for c in COMMAND_COLUMNS]]
        executed = np.isfinite(commands).all(axis=1)
        # commands are the rows' leading block; the last row (and a row after a stop) has none
        k = int(np.argmin(executed)) if not executed.all() else len(rows)
        if executed[k:].any():
            raise InvalidInputError(f"trials file {str(trials_file)!r} trial {trial:g}: a row without a command is followed by one with a command")
        measurements = rows[: k + 1, [col[c] for c in MEASUREMENT_COLUMNS]]
        if measurements.shape[0] < k + 1:
            raise InvalidInputError(f"trials file {str(trials_file)!r} trial {trial:g}: no row after the last command")
        records.append(InsertionRecord(plan, commands[:k], measurements, source=f"{directory} trial {trial:g}", **settings))
    return records


# ---------------------------------------------------------------------------------------- the model
def _replay(record: InsertionRecord, scale: float, lag: float) -> np.ndarray:
    """Tip positions (K+1, 3) of the record's commands executed by the plant from the planned entry."""
    options = PlantOptions(model=record.plant_model, curvature_scale=scale, torsional_lag=lag)
    plant = NeedlePlant(record.plan.entry, record.plan.needle, options, np.random.default_rng(0))  # no process noise: the stream is unused
    positions = np.empty((len(record.commands) + 1, 3))
    positions[0] = record.plan.entry.position
    for k, (theta, length, curvature) in enumerate(record.commands):
        positions[k + 1] = plant.execute(theta, length, curvature).position
    return positions


def _entry_rotation(record: InsertionRecord, dphi: np.ndarray) -> np.ndarray:
    """World rotation (3, 3) that turns the path replayed from the planned entry into the one from
    ``entry ⊗ Exp(dphi)`` (the plant moves in its body frame: the path turns rigidly about the entry)."""
    R0 = quat_to_matrix(record.plan.entry.quaternion)
    return R0 @ quat_to_matrix(quat_from_rotvec(dphi)) @ R0.T


class _Problem:
    """The stacked, whitened residuals of several records; parameters
    ``[s, λ, (δp, δφ) per record]``; the replays are cached by ``(s, λ)``."""

    def __init__(self, records: Sequence[InsertionRecord], prior: "Calibration | None") -> None:
        self.records = list(records)
        # the scale refers to the first record's needle; a record planned with another kappa_max of
        # the same instrument (a plan made with a calibrated needle) bends scale * its factor
        reference = self.records[0].plan.needle.max_curvature
        self.factors = [reference / r.plan.needle.max_curvature for r in self.records]
        self.masks = [np.isfinite(r.measurements).all(axis=1) for r in self.records]
        self._cache: dict = {}
        self.prior_root = None
        if prior is not None:
            information = np.linalg.inv(prior.covariance)
            self.prior_root = np.linalg.cholesky(information).T  # r = U (θ - θ0), rᵀr = (θ-θ0)ᵀ I (θ-θ0)
            self.prior_mean = np.array([prior.curvature_scale, prior.torsional_lag])

    @property
    def size(self) -> int:
        return 2 + 6 * len(self.records)

    def positions(self, k: int, x: np.ndarray) -> np.ndarray:
        record = self.records[k]
        key = (k, float(x[0]), float(x[1]))
        if key not in self._cache:
            if len(self._cache) > 64 * len(self.records):
                self._cache.clear()
            self._cache[key] = _replay(record, float(x[0]) * self.factors[k], float(x[1]))
        base = self._cache[key]
        offset = x[2 + 6 * k: 8 + 6 * k]
        p0 = record.plan.entry.position
        return p0 + offset[:3] + (base - p0) @ _entry_rotation(record, offset[3:]).T

    def residuals(self, x: np.ndarray, masks: Sequence[np.ndarray] | None = None) -> np.ndarray:
        masks = self.masks if masks is None else masks
        parts = []
        for k, record in enumerate(self.records):
            predicted = self.positions(k, x)
            mask = masks[k]
            parts.append(((record.measurements[mask] - predicted[mask]) / record.measurement_sigma).ravel())
            offset = x[2 + 6 * k: 8 + 6 * k]
            spreads = np.array([record.entry_position_sigma] * 3 + [record.entry_roll_sigma] + [record.entry_heading_sigma] * 2)
            parts.append(offset / spreads)
        if self.prior_root is not None:
            parts.append(self.prior_root @ (x[:2] - self.prior_mean))
        return np.concatenate(parts)


def _jacobian(problem: _Problem, x: np.ndarray, masks=None, columns: Sequence[int] | None = None) -> np.ndarray:
    """Forward differences of the whitened residuals in the parameters ``columns`` (default all):
    steps of 1e-5 (scale, rad, mm), far above the replay's round-off (1e-12) and far below the
    estimates' spread (1e-2); the lag steps up from its bound."""
    base = problem.residuals(x, masks)
    derivatives = []
    for i in (range(problem.size) if columns is None else columns):
        step = x.copy()
        step[i] += 1e-5
        derivatives.append((problem.residuals(step, masks) - base) / 1e-5)
    return np.column_stack(derivatives)


def fisher_information(record: InsertionRecord, scale: float, lag: float, entry: Pose | None = None) -> np.ndarray:
    """Fisher information (8, 8) of one record about ``[s, λ, δp (3), δφ (3)]`` at the given truth,
    with the record's entry priors (a Bayesian information for the nuisance entry pose).

    Parameters
    ----------
    record : InsertionRecord
        Its commands and which frames were measured (the measured values are not used).
    scale, lag : float
        True curvature scale and torsional lag (rad).
    entry : Pose, optional
        True entry pose (default: the planned one).

    Returns
    -------
    ndarray (8, 8)
        ``JᵀJ`` of the whitened residuals; ``inv(...)[:2, :2]`` is the Cramér–Rao bound on
        ``(s, λ)`` (units 1 and rad).
    """
    problem = _Problem([record], None)
    x = np.zeros(8)
    x[0], x[1] = scale, lag
    if entry is not None:
        x[2:5] = entry.position - record.plan.entry.position
        x[5:8] = quat_to_rotvec(quat_normalize(quat_multiply(quat_conjugate(record.plan.entry.quaternion), entry.quaternion)))
    J = _jacobian(problem, x)
    return J.T @ J


def _check_same(records: Sequence[InsertionRecord]) -> None:
    """Records that combine: one needle and one tissue (scene); else an error naming the field.
    The plans' kappa_max may differ (a plan made with a calibrated needle): the scale is re-based."""
    first = records[0]
    for record in records[1:]:
        # the control reserve is the planner's, not the instrument's; so is the kappa_max planned with
        for name in (f for f in INSTRUMENT_FIELDS if f != "max_curvature"):
            a, b = getattr(first.plan.needle, name), getattr(record.plan.needle, name)
            if a != b:
                raise InvalidInputError(f"{record.source} was made with another needle: needle {name} {b:.6g}, not {a:.6g} as in {first.source}")
        if record.plan.scene.anatomy_digest != first.plan.scene.anatomy_digest:  # the tissue, whatever the target
            raise InvalidInputError(
                f"{record.source} was made in another scene: field 'scene' is {record.plan.scene.name!r} ({record.plan.scene.anatomy_digest[:12]}), "
                f"not {first.plan.scene.name!r} ({first.plan.scene.anatomy_digest[:12]}) as in {first.source}; a calibration holds for one tissue")
        if record.plant_model != first.plant_model:
            raise InvalidInputError(f"{record.source} has plant_model {record.plant_model!r}, not {first.plant_model!r} as in {first.source}")


def calibrate(records: Any, *, prior: Calibration | None = None, gate: float = 25.0, starts: Sequence[tuple[float, float]] = ((1.0, 0.0), (1.0, 0.5))) -> Calibration:
    """Estimate the curvature scale and the torsional lag from whole recorded insertions.

    Parameters
    ----------
    records : InsertionRecord, directory, or a sequence of them
        Recorded insertions (directories are read with :func:`read_records`: every trial in them).
        All must share one needle and one scene; otherwise :class:`InvalidInputError` names the field.
    prior : Calibration, optional
        An earlier calibration of the same needle in the same tissue: its estimates and covariance
        enter as a Gaussian prior (information-weighted fusion with the new records).
    gate : float
        Chi-square (3 dof) of a frame's residual beyond which it is left out as spurious, after a
        first fit (25: p ≈ 1.6e-5 for a good frame).
    starts : sequence of (scale, lag rad)
        Starting points of the optimiser; the lowest cost wins (the lag and the entry roll trade
        against each other, so one start can stop in the wrong valley).

    Returns
    -------
    Calibration
        Estimates with Laplace standard deviations (the inverse Gauss–Newton Hessian, entry pose
        marginalised).
    """
    from scipy.optimize import least_squares

    if isinstance(records, (InsertionRecord, str, FilePath)):
        records = [records]
    if not isinstance(records, (list, tuple)) or not records:
        raise InvalidInputError(f"records must be an InsertionRecord, a record directory or a non-empty sequence of them, got {_fmt(records)}")
    expanded: list[InsertionRecord] = []
    for item in records:
        if isinstance(item, InsertionRecord):
            expanded.append(item)
        elif isinstance(item, (str, FilePath)):
            expanded.extend(read_records(item))
        else:
            raise InvalidInputError(f"records must hold InsertionRecords or record directories, got {type(item).__name__}")
    _check_same(expanded)
    if prior is not None:
        if not isinstance(prior, Calibration):
            raise InvalidInputError(f"prior must be a Calibration, got {type(prior).__name__}")
        if prior.needle != expanded[0].plan.needle:
            prior = prior.for_needle(expanded[0].plan.needle)
        prior.check_scene(expanded[0].plan.scene, "the records")
    problem = _Problem(expanded, prior)
    lower = np.full(problem.size, -np.inf)
    upper = np.full(problem.size, np.inf)
    lower[:2], upper[:2] = (SCALE_BOUNDS[0], _LAG_BOUNDS[0]), (SCALE_BOUNDS[1], _LAG_BOUNDS[1])

    free, no_lag = np.arange(problem.size), np.delete(np.arange(problem.size), 1)

    def fit(masks, x_starts, columns):
        """The lowest-cost fit over ``x_starts`` of the parameters ``columns`` (the others fixed at their start)."""
        best = None
        for x0 in x_starts:
            def full(y, x0=x0):
                x = x0.copy()
                x[columns] = y
                return x
            result = least_squares(
                lambda y: problem.residuals(full(y), masks), x0[columns], jac=lambda y: _jacobian(problem, full(y), masks, columns),
                bounds=(lower[columns], upper[columns]), method="trf", x_scale="jac", xtol=1e-8, ftol=1e-8, gtol=1e-8, max_nfev=40)
            result.x = full(result.x)
            logger.debug("start %s: cost %.6g after %d evaluations (%s)", x0[:2], result.cost, result.nfev, result.message)
            if best is None or result.cost < best.cost:
                best = result
        return best

    x_starts = []
    for scale, lag in starts:
        x0 = np.zeros(problem.size)
        x0[0], x0[1] = scale, lag
        x_starts.append(x0)
    if prior is not None:
        x0 = np.zeros(problem.size)
        x0[:2] = prior.curvature_scale, prior.torsional_lag
        x_starts.append(x0)
    no_lag_starts = []
    for x0 in x_starts:
        if not any(x0[0] == y[0] for y in no_lag_starts):
            no_lag_starts.append(np.where(np.arange(problem.size) == 1, 0.0, x0))

    def fits(masks, x_starts, no_lag_starts):
        """The free fit and the fit without a lag (its profile at 0). A free fit can stop in a lag's
        valley above the no-lag optimum, which lies in its domain: then the no-lag fit is the MAP."""
        result, profile = fit(masks, x_starts, free), fit(masks, no_lag_starts, no_lag)
        return (profile if profile.cost <= result.cost else result), profile

    result, profile = fits(problem.masks, x_starts, no_lag_starts)
    masks, rejected = [], 0
    for k, record in enumerate(expanded):
        d2 = np.sum(((record.measurements - problem.positions(k, result.x)) / record.measurement_sigma) ** 2, axis=1)
        keep = problem.masks[k] & ~(np.nan_to_num(d2, nan=0.0) > gate)
        rejected += int(np.count_nonzero(problem.masks[k] & ~keep))
        masks.append(keep)
    if rejected:
        result, profile = fits(masks, [result.x], [profile.x])
    # 2 log likelihood ratio of a lag against none (chi-square, 1 dof, when there is none)
    evidence = max(2.0 * (profile.cost - result.cost), 0.0)
    x = result.x
    information = (lambda J: J.T @ J)(_jacobian(problem, x, masks))
    covariance = np.linalg.pinv(information)[:2, :2]
    sd = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    if x[1] <= 1e-3:
        # the lag sits at its bound (the data would take a negative backlash): the scale is then
        # estimated as if the lag were known to be 0, so its spread is the conditional one; the
        # lag's own sd stays the marginal (one-sided) one
        sd[0] = _conditional_sd(information, no_lag)
        covariance[0, 1] = covariance[1, 0] = 0.0
    profile_information = (lambda J: J.T @ J)(_jacobian(problem, profile.x, masks, no_lag))
    scale_no_lag_sd = math.sqrt(max(np.linalg.pinv(profile_information)[0, 0], 0.0))
    correlation = float(covariance[0, 1] / (sd[0] * sd[1])) if sd[0] > 0 and sd[1] > 0 else 0.0
    squares, count = 0.0, 0
    for k, record in enumerate(expanded):
        residual = record.measurements[masks[k]] - problem.positions(k, x)[masks[k]]
        squares += float(np.sum(residual**2))
        count += residual.size
    first = expanded[0]
    return Calibration(
        needle=first.plan.needle,
        curvature_scale=float(x[0]),
        curvature_scale_sigma=float(sd[0]),
        torsional_lag=float(x[1]),
        torsional_lag_sigma=float(sd[1]),
        correlation=float(np.clip(correlation, -0.999999, 0.999999)),
        scene_digest=first.plan.scene.anatomy_digest,
        scene_name=first.plan.scene.name,
        records=len(expanded) + (prior.records if prior is not None else 0),
        frames=int(sum(int(np.count_nonzero(m)) for m in masks)) + (prior.frames if prior is not None else 0),
        residual_rms=math.sqrt(squares / max(count, 1)),
        rejected_frames=rejected,
        lag_evidence=float(evidence),
        curvature_scale_no_lag=float(profile.x[0]),
        curvature_scale_no_lag_sigma=float(scale_no_lag_sd),
        converged=bool(result.success),
        message=str(result.message),
    )


def _conditional_sd(information: np.ndarray, columns: np.ndarray) -> float:
    """Standard deviation of the first parameter given the parameters not in ``columns`` (the inverse
    of the information restricted to ``columns``)."""
    return math.sqrt(max(np.linalg.pinv(information[np.ix_(columns, columns)])[0, 0], 0.0))


