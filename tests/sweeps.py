"""The size of the long seeded sweeps."""

import os

#: ``NEEDLE_OPT_FULL_SWEEPS=1`` runs the long seeded sweeps at the size their claims were measured at
#: (200 planted problems, 200 hugged paths); the suite CI runs takes a fixed part of each.
FULL_SWEEPS = os.environ.get("NEEDLE_OPT_FULL_SWEEPS", "") not in ("", "0")


def sweep(cases: list, default: int) -> list:
    """``default`` of ``cases``, evenly spaced over them (every kind keeps its share), or all
    of them with ``NEEDLE_OPT_FULL_SWEEPS=1``."""
    if FULL_SWEEPS or default >= len(cases):
        return list(cases)
    step = len(cases) / default
    return [cases[int(i * step)] for i in range(default)]
