"""The trials CSV (``simulate --out``, ``serve --out``; read by ``view --trials``): one row per
sensing instant of every trial, units in the header."""

from __future__ import annotations

import os
from pathlib import Path as FilePath
from typing import Any, Sequence

import numpy as np

__all__ = ["HEADER", "COLUMNS", "trial_rows", "write_trials_csv", "TrialsCSV"]

COLUMNS = (
    "trial,inserted_mm,true_x_mm,true_y_mm,true_z_mm,true_qx,true_qy,true_qz,true_qw,"
    "est_x_mm,est_y_mm,est_z_mm,est_qx,est_qy,est_qz,est_qw,meas_x_mm,meas_y_mm,meas_z_mm,true_error_mm,est_error_mm,"
    "cmd_theta_rad,cmd_length_mm,cmd_curvature_per_mm"
)
HEADER = (
    "# needle-opt closed-loop trials; lengths in mm, quaternions [qx, qy, qz, qw] body-to-world; meas = measured tip (NaN = dropped frame); "
    "true = NaN where the truth is unknown (a live insertion); cmd = the command executed after the instant [theta rad, length mm, curvature 1/mm] "
    "(NaN: none)\n" + COLUMNS
)
_FORMAT = "%.10g"


def trial_rows(index: int, inserted: np.ndarray, true_poses: np.ndarray, estimated_poses: np.ndarray, measurements: np.ndarray,
               true_errors: np.ndarray, estimated_errors: np.ndarray, commands: np.ndarray | None = None) -> np.ndarray:
    """The rows of one trial, shape (K, 24): arrays (K,), (K, 7), (K, 7), (K, 3), (K,), (K,) and the
    commands executed after each instant, (J, 3) with J <= K (the rows after the J-th get NaN)."""
    executed = np.full((len(inserted), 3), np.nan)
    if commands is not None and len(commands):
        executed[: len(commands)] = np.asarray(commands, dtype=float).reshape(-1, 3)
    return np.column_stack([np.full(len(inserted), index), inserted, true_poses, estimated_poses, measurements, true_errors, estimated_errors, executed])


def write_trials_csv(file: str | os.PathLike, trials: Sequence[Any]) -> None:
    """Every simulated trial's time series (:class:`~needle_opt.loop.trial.Trial`), one row per sensing instant."""
    blocks = [trial_rows(k, t.inserted, t.true_poses, t.estimated_poses, t.measurements, t.errors, t.estimated_errors, t.commands) for k, t in enumerate(trials)]
    np.savetxt(file, np.vstack(blocks), delimiter=",", header=HEADER, comments="", fmt=_FORMAT)


class TrialsCSV:
    """The same file written row by row (a live insertion: each row is on disk once written)."""

    def __init__(self, file: str | os.PathLike) -> None:
        self.file = FilePath(file)
        self._handle = self.file.open("w", encoding="utf-8")
        self._handle.write(HEADER + "\n")
        self._handle.flush()

    def append(self, row: np.ndarray) -> None:
        self._handle.write(",".join(_FORMAT % v for v in np.asarray(row, dtype=float).reshape(-1)) + "\n")
        self._handle.flush()

    def close(self) -> None:
        self._handle.close()
