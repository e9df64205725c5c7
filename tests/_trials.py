"""Module-level trial functions for the experiment-runner tests (worker processes import them)."""

import time


def noisy(condition, rng):
    time.sleep(condition.get("sleep", 0.0))
    return {"value": float(rng.normal() + condition["offset"]), "draw": int(rng.integers(1 << 40))}


def closed_loop(condition, rng):
    from mpc import LookAheadController
    from needle_opt import dbs_scene
    from needle_opt.reference_paths import dbs_path
    from needle_opt.loop.simulate import simulate

    trial = simulate(dbs_scene(), dbs_path(condition["path"]), LookAheadController(lookahead=condition["lookahead"]), rng=rng)
    return trial.metrics.as_dict()


def not_a_mapping(condition, rng):
    return 3.0




