"""Units in CSV headers: a column of numbers says what its numbers measure.

Trial metrics and study rows use short field names (``final_error``, ``controller_seconds``);
:func:`with_units` renames them for files (``final_error_mm``, ``controller_time_s``) and
:func:`missing_units` lists the numeric columns of a row that still name no unit (the tests use it
so a new metric cannot slip into a CSV without one).
"""

from __future__ import annotations

from numbers import Number
from typing import Any, Mapping

__all__ = ["axis_labels", "with_units", "missing_units", "COLUMN_NAMES", "UNIT_TOKENS", "DIMENSIONLESS"]

#: File names of fields that carry a unit (field → column).
COLUMN_NAMES: dict[str, str] = {
    "mean_error": "mean_error_mm",
    "mean_error_estimated": "mean_error_estimated_mm",
    "final_error": "final_error_mm",
    "max_error": "max_error_mm",
    "min_clearance": "min_clearance_mm",
    "inserted_length": "inserted_length_mm",
    "length": "length_mm",
    "lookahead": "lookahead_mm",
    "kmax": "kmax_per_mm",
    "max_curvature": "max_curvature_per_mm",
    "seconds": "time_s",
    "controller_seconds": "controller_time_s",
    "controller_seconds_max": "controller_time_max_s",
    "replan_seconds": "replan_time_s",
    "replan_seconds_max": "replan_time_max_s",
}

#: Tokens of a column name (split at ``_``) that state a unit.
UNIT_TOKENS = frozenset({"mm", "s", "ms", "rad", "deg", "per", "pct", "ml"})

#: Numeric fields without a physical unit: counts, indices, flags, probabilities given as fractions.
DIMENSIONLESS = frozenset(
    {
        "trial", "row", "steps", "trials", "samples", "tree_nodes", "avg_tree_nodes", "avg_samples",
        "dropped_frames", "outliers", "rejected_measurements", "fallbacks", "reorientations",
        "collided", "reached", "success", "rrt_success", "smoothing_success", "lambda", "replans", "replan_failures", "jumps_detected",
        "duty_cycle", "horizon", "targets", "iterations", "inexact",
    }
)


def _column(name: str) -> str:
    if name in COLUMN_NAMES:
        return COLUMN_NAMES[name]
    if name.endswith("_seconds"):  # rrt_seconds, seed_straight_seconds, ...
        return name[: -len("_seconds")] + "_time_s"
    return name


def with_units(row: Mapping[str, Any]) -> dict[str, Any]:
    """``row`` with each field renamed to its column name (unit suffixed); values unchanged."""
    return {_column(k): v for k, v in row.items()}


def _states_unit(name: str) -> bool:
    tokens = name.lower().replace("(", "_").replace(")", "_").replace(" ", "_").split("_")
    return any(t in UNIT_TOKENS for t in tokens)


def missing_units(row: Mapping[str, Any]) -> list[str]:
    """Numeric columns of ``row`` (after :func:`with_units`) that state no unit and are not declared dimensionless."""
    out = []
    for name, value in with_units(row).items():
        numeric = isinstance(value, Number) and not isinstance(value, bool)
        base = name.split("_rrt")[0].split("_smoothed")[0]
        if numeric and not _states_unit(name) and base not in DIMENSIONLESS and name not in DIMENSIONLESS:
            out.append(name)
    return out


def axis_labels(scene: Any) -> tuple[str, str, str]:
    """Figure labels of the world axes: the scene's own names of them (``Scene.axes``), in mm."""
    return tuple(f"{name} (mm)" for name in scene.axes)
