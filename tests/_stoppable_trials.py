"""Module-level trial functions for the runner's stop/lock tests (worker processes import them)."""

import os
import time


def sleepy(condition, rng):
    """A trial that takes ``_sleep`` seconds (context: not part of its identity) and reports which
    process ran it."""
    time.sleep(condition["_sleep"])
    return {"pid": os.getpid(), "draw": int(rng.integers(1 << 40))}
