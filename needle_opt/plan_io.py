"""Plan files: the entry pose and the forward triplets with their duty cycles (what a robot executes).

Format (CSV with ``#`` header lines; units in the header)::

    # needle-opt plan v1
    # units: positions mm; quaternion [qx, qy, qz, qw]; theta rad; length mm; curvature 1/mm; duty_cycle in [0, 1] (eq. 3)
    # max_curvature_per_mm: 0.04
    # entry: x_mm,y_mm,z_mm,qx,qy,qz,qw = 0.1,...
    step,theta_rad,length_mm,curvature_per_mm,duty_cycle
    1,0.52,5.0,0.031,0.22
"""

from __future__ import annotations

from pathlib import Path as FilePath
from typing import Sequence

import numpy as np

from .errors import PathError
from .kinematics import Pose, Triplet, duty_cycle_from_curvature

__all__ = ["write_plan_csv", "read_plan_csv"]

_MAGIC = "# needle-opt plan v1"
_COLUMNS = ["step", "theta_rad", "length_mm", "curvature_per_mm", "duty_cycle"]


def write_plan_csv(file: str | FilePath, entry: Pose, triplets: Sequence[Triplet], max_curvature: float, notes: str = "") -> str:
    """Write (and return) a plan file; ``duty_cycle`` is ``1 - curvature / max_curvature`` (eq. 3)."""
    lines = [
        _MAGIC,
        "# units: positions mm; quaternion [qx, qy, qz, qw]; theta rad; length mm; curvature 1/mm; duty_cycle in [0, 1] (eq. 3)",
        f"# max_curvature_per_mm: {max_curvature:.17g}",
        "# entry: x_mm,y_mm,z_mm,qx,qy,qz,qw = " + ",".join(f"{v:.17g}" for v in entry.as_vector()),
    ]
    if notes:
        lines += [f"# {line}" for line in notes.splitlines()]
    lines.append(",".join(_COLUMNS))
    for i, (theta, length, curvature) in enumerate(triplets, start=1):
        dc = duty_cycle_from_curvature(min(curvature, max_curvature), max_curvature)
        lines.append(f"{i},{theta:.17g},{length:.17g},{curvature:.17g},{dc:.17g}")
    text = "\n".join(lines) + "\n"
    FilePath(file).write_text(text)
    return text


def read_plan_csv(file: str | FilePath) -> tuple[Pose, list[Triplet], float]:
    """Read a plan file: ``(entry, triplets, max_curvature)``."""
    try:
        text = FilePath(file).read_text()
    except OSError as exc:
        raise PathError(f"cannot read plan file {str(file)!r}: {exc.strerror}") from None
    lines = text.splitlines()
    if not lines or lines[0].strip() != _MAGIC:
        raise PathError(f"plan file {str(file)!r} must start with {_MAGIC!r}")
    entry = kmax = None
    rows = []
    for line in lines[1:]:
        if line.startswith("# entry:"):
            entry = Pose.from_vector([float(v) for v in line.split("=", 1)[1].split(",")])
        elif line.startswith("# max_curvature_per_mm:"):
            kmax = float(line.split(":", 1)[1])
        elif line.startswith("#") or not line.strip() or line.startswith("step"):
            continue
        else:
            try:
                rows.append([float(v) for v in line.split(",")])
            except ValueError:
                raise PathError(f"plan file {str(file)!r} has a malformed row: {line!r}") from None
    if entry is None or kmax is None:
        raise PathError(f"plan file {str(file)!r} lacks the '# entry:' or '# max_curvature_per_mm:' header")
    data = np.array(rows).reshape(-1, len(_COLUMNS))
    return entry, [Triplet(float(r[1]), float(r[2]), float(r[3])) for r in data], kmax
