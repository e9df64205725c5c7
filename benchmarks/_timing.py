"""Small timing helpers shared by the benchmarks (medians over repeats; never assertions)."""

from __future__ import annotations

import statistics
import time
from typing import Callable


def per_call(fn: Callable[[], object], number: int = 1000, repeat: int = 7) -> float:
    """Median seconds per call of ``fn`` over ``repeat`` batches of ``number`` calls."""
    fn()  # warm up (lazy builds, caches)
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(number):
            fn()
        samples.append((time.perf_counter() - start) / number)
    return statistics.median(samples)


def fmt(seconds: float) -> str:
    """Human units for a duration."""
    if seconds < 1e-3:
        return f"{seconds * 1e6:8.2f} µs"
    if seconds < 1.0:
        return f"{seconds * 1e3:8.2f} ms"
    return f"{seconds:8.2f} s"
