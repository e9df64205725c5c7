"""The estimation room: one module per estimator, each a class with a unique ``kind``, and the
calibration of the needle from recorded insertions (:mod:`~needle_opt.estimation.calibration`).

Every estimator satisfies :class:`needle_opt.interfaces.Estimator`; :func:`estimators` finds them
by scanning this folder (a module dropped here is found by ``SimConfig(estimator=kind)`` and the
CLI's ``--estimator`` with no other edit).

| kind | class | what it estimates |
|---|---|---|
| ``ekf`` | :class:`NeedleEKF` | the tip pose, nominal needle |
| ``learning`` | :class:`AdaptiveNeedleEKF` | pose, curvature scale and torsional lag |
| ``switch`` | :class:`NeedleModelBank` | nominal EKF until the data engage the learning filter |
| ``mixture`` | :class:`MixtureModelBank` | both, mixed by their posterior probability |
| ``grid`` | :class:`CurvatureScaleBank` | one pose EKF per candidate curvature scale, by Bayes |
| ``calibrated`` | :class:`~needle_opt.estimation.calibration.CalibratedModelBank` | the switch bank started from a calibration (``SimConfig(calibration=...)``) |
| ``dead-reckoning`` | :class:`DeadReckoningEstimator` | the commands through the model, no images |
"""

from needle_opt.estimation.dead_reckoning import DeadReckoningEstimator
from needle_opt.estimation.ekf import EKFOptions, NeedleEKF, PoseEstimate, UpdateResult, motion_jacobians, pose_error
from needle_opt.estimation.grid_bank import CurvatureScaleBank
from needle_opt.estimation.jump_detection import JumpDetection, JumpDetector
from needle_opt.estimation.learning import AdaptiveNeedleEKF, AdaptiveOptions, NeedleEstimate, backlash, base_rotation_for, command_triple
from needle_opt.estimation.model_bank import MixtureModelBank, NeedleModelBank

__all__ = [
    "AdaptiveNeedleEKF",
    "AdaptiveOptions",
    "CurvatureScaleBank",
    "DeadReckoningEstimator",
    "EKFOptions",
    "JumpDetection",
    "JumpDetector",
    "MixtureModelBank",
    "NeedleEKF",
    "NeedleEstimate",
    "NeedleModelBank",
    "PoseEstimate",
    "UpdateResult",
    "backlash",
    "base_rotation_for",
    "command_triple",
    "estimators",
    "motion_jacobians",
    "pose_error",
]


def estimators() -> dict:
    """Every estimator class in this folder, by ``kind`` (each has ``for_trial(needle, config, entry)``)."""
    from needle_opt.interfaces import find_family

    return find_family("needle_opt.estimation", ("for_trial", "reset", "predict", "update"))
