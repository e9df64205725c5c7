"""Closed-loop throughput, side by side with a baseline commit, in one process, as CPU-time ratios.

The baseline's ``needle_opt``, ``rrt`` and ``mpc`` are extracted with ``git archive`` into a
temporary directory and imported under their own names in a separate module table; each timed call
runs with its side's modules swapped into ``sys.modules`` (so lazy imports inside functions resolve
to the same side). Both sides run the same plan and the same seeds, interleaved, and every pair of
trials is compared array by array (``identical`` = bit for bit, else the largest difference).

Times are CPU seconds (``time.process_time``) of this process, so other load on the machine
affects both sides alike; the figures printed are medians and the ratio baseline / current.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/throughput.py [--baseline d031982] [--trials 10]``.
Never fails on time.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.abc
import importlib.machinery
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("needle_opt", "rrt", "mpc")


def _ours(name: str) -> bool:
    return name.split(".")[0] in PACKAGES


class _RootFinder(importlib.abc.MetaPathFinder):
    """Finds the top-level packages in one directory, ahead of any installed (editable) copy."""

    def __init__(self, root: str) -> None:
        self.root = root

    def find_spec(self, fullname, path=None, target=None):
        if "." in fullname or fullname not in PACKAGES:
            return None
        return importlib.machinery.PathFinder.find_spec(fullname, [self.root])


class Side:
    """One version of the code: its own module table, swapped in by :meth:`active`."""

    def __init__(self, label: str, root: str | None, imports: tuple[str, ...]) -> None:
        self.label = label
        saved = {k: sys.modules.pop(k) for k in list(sys.modules) if _ours(k)}
        finder = _RootFinder(root) if root is not None else None
        if finder is not None:
            sys.meta_path.insert(0, finder)
        try:
            for name in imports:
                try:
                    importlib.import_module(name)
                except ImportError:
                    pass  # the other layout's name for the same role
        finally:
            if finder is not None:
                sys.meta_path.remove(finder)
        self.modules = {k: sys.modules.pop(k) for k in list(sys.modules) if _ours(k)}
        sys.modules.update(saved)
        home = Path(root if root is not None else ROOT).resolve()
        for key, module in list(self.modules.items()):  # an editable install's finder may have filled a gap
            file = getattr(module, "__file__", None)
            if file is not None and home not in Path(file).resolve().parents:
                del self.modules[key]
        self.home = Path(self.modules["needle_opt"].__file__).resolve().parent.parent

    @contextlib.contextmanager
    def active(self):
        saved = {k: sys.modules.pop(k) for k in list(sys.modules) if _ours(k)}
        sys.modules.update(self.modules)
        try:
            yield self
        finally:
            for k in [k for k in sys.modules if _ours(k)]:
                self.modules[k] = sys.modules.pop(k)  # keep lazily imported modules with their side
            sys.modules.update(saved)

    def __getitem__(self, name: str):
        for candidate in ROLES.get(name, (name,)):
            if candidate in self.modules:
                return self.modules[candidate]
        raise KeyError(name)


#: Modules each side needs, by role: the first name that imports is used (the package's layout
#: changed: ``needle_opt.sim`` became ``needle_opt.loop.simulate``, ``needle_opt.odds`` moved into
#: ``needle_opt.experiments``).
ROLES = {
    "simulate": ("needle_opt.loop.simulate", "needle_opt.sim"),
    "odds": ("needle_opt.experiments.odds", "needle_opt.odds"),
    "paths": ("needle_opt.reference_paths",),
    "needle_opt": ("needle_opt",),
    "mpc": ("mpc",),
    "rrt": ("rrt",),
}
IMPORTS = tuple(name for names in ROLES.values() for name in names)


def baseline_side(commit: str, scratch: str) -> Side:
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit, *PACKAGES], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", scratch], input=archive, check=True)
    return Side(f"baseline {commit}", scratch, IMPORTS)


def cpu(fn, *args, **kwargs):
    t0 = time.process_time()
    out = fn(*args, **kwargs)
    return time.process_time() - t0, out


def trial_arrays(trial) -> dict[str, np.ndarray]:
    names = ("inserted", "true_poses", "estimated_poses", "covariances", "measurements", "measurement_status",
             "injected_outliers", "commands", "trace")
    out = {n: np.asarray(getattr(trial, n)) for n in names}
    out["command_status"] = np.array(trial.command_status)
    metrics = {k: v for k, v in trial.metrics.as_dict().items() if "seconds" not in k}
    out["metrics"] = np.array([repr(sorted(metrics.items()))])
    return out


def difference(a: dict, b: dict) -> float:
    """0.0 when every array is bit for bit equal, else the largest absolute difference (inf for a
    shape or non-numeric mismatch)."""
    worst = 0.0
    for key in a:
        x, y = a[key], b[key]
        if x.shape != y.shape:
            return float("inf")
        if x.dtype.kind in "fc":
            same = np.array_equal(x, y, equal_nan=True)
            if not same:
                worst = max(worst, float(np.nanmax(np.abs(x - y))))
        elif not np.array_equal(x, y):
            return float("inf")
    return worst


class Timed:
    """A controller whose ``step`` CPU times are recorded (everything else passes through)."""

    def __init__(self, controller) -> None:
        self._controller = controller
        self.cpu: list[float] = []

    def __getattr__(self, name):
        return getattr(self._controller, name)

    def step(self, estimate, inserted):
        t0 = time.process_time()
        command = self._controller.step(estimate, inserted)
        self.cpu.append(time.process_time() - t0)
        return command


def run_trials(side: Side, controller_factory, config_factory, seeds) -> tuple[list[float], list[dict], list[float]]:
    times, arrays, step_medians = [], [], []
    with side.active():
        sim = side["simulate"]
        paths = side["paths"]
        scene, path = side["needle_opt"].dbs_scene(), paths.dbs_path("A")
        controller = Timed(controller_factory(side))
        config = config_factory(side)
        sim.simulate(scene, path, controller, config, rng=np.random.default_rng(10**6))  # warm up
        controller.cpu.clear()
        for seed in seeds:
            seconds, trial = cpu(sim.simulate, scene, path, controller, config, rng=np.random.default_rng(seed))
            times.append(seconds)
            arrays.append(trial_arrays(trial))
            step_medians.extend(controller.cpu)
            controller.cpu.clear()
    return times, arrays, step_medians


def compare_trials(label: str, sides: list[Side], controller_factory, config_factory, seeds) -> None:
    results = {}
    for side in sides:  # interleave in chunks so drifting load hits both alike
        results[side.label] = ([], [], [])
    for chunk in range(0, len(seeds), 2):
        for side in sides:
            t, a, m = run_trials(side, controller_factory, config_factory, seeds[chunk:chunk + 2])
            for store, new in zip(results[side.label], (t, a, m)):
                store.extend(new)
    base, cur = (results[s.label] for s in sides)
    tb, tc = statistics.median(base[0]), statistics.median(cur[0])
    diffs = [difference(a, b) for a, b in zip(base[1], cur[1])]
    identical = sum(d == 0.0 for d in diffs)
    print(f"{label:38s} baseline {tb * 1e3:8.1f} ms  current {tc * 1e3:8.1f} ms  ratio {tb / tc:6.2f}x  "
          f"identical {identical}/{len(diffs)}, largest difference {max(diffs):.3g}")
    return base, cur


def compare_odds(sides: list[Side], n: int) -> None:
    """``estimate_success`` with the look-ahead law on the same plan and study seed: CPU per trial
    and the per-trial records (timings left out) compared."""
    out = {}
    for side in sides:
        with side.active():
            plan = side["paths"].dbs_plan("A")
            controller = side["mpc"].LookAheadController(lookahead=6.0)
            config = side["simulate"].SimConfig()
            seconds, estimate = cpu(side["odds"].estimate_success, plan, side["needle_opt"].dbs_scene(), controller, config, n,
                                    np.random.default_rng(2026))
            records = [{k: v for k, v in r.items() if "seconds" not in k} for r in estimate.records]
            out[side.label] = (seconds / n, records)
    (tb, rb), (tc, rc) = out.values()
    same = sum(repr(sorted(a.items())) == repr(sorted(b.items())) for a, b in zip(rb, rc))
    print(f"{'estimate_success, look-ahead (per trial)':38s} baseline {tb * 1e3:8.1f} ms  current {tc * 1e3:8.1f} ms  ratio {tb / tc:6.2f}x  "
          f"identical records {same}/{len(rb)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="d031982", help="commit to compare with")
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--mpc-trials", type=int, default=4)
    parser.add_argument("--odds-trials", type=int, default=8)
    parser.add_argument("--fresh-compile", action="store_true",
                        help="compile the MPC's C code into an empty cache (measures the one-off compile)")
    args = parser.parse_args()
    if args.fresh_compile:
        os.environ["NEEDLE_OPT_CACHE"] = tempfile.mkdtemp(prefix="needle-opt-cache-")
    with tempfile.TemporaryDirectory() as scratch:
        base = baseline_side(args.baseline, scratch)
        current = Side("current", str(ROOT), IMPORTS)
        sides = [base, current]
        seeds = list(range(args.trials))
        for side in sides:
            print(f"{side.label}: {side.home}")
        print(f"CPU time per trial on dbs path A, seeds 0..{args.trials - 1}, medians (baseline {args.baseline}):")
        compare_trials("look-ahead L=6, default loop", sides, lambda s: s["mpc"].LookAheadController(lookahead=6.0),
                       lambda s: s["simulate"].SimConfig(), seeds)
        compare_trials("look-ahead L=6, plain EKF", sides, lambda s: s["mpc"].LookAheadController(lookahead=6.0),
                       lambda s: s["simulate"].SimConfig(adaptive=False), seeds)
        if args.mpc_trials < 1:
            compare_odds(sides, args.odds_trials)
            return
        b, c = compare_trials("receding-horizon MPC, default loop", sides, lambda s: s["mpc"].RecedingHorizonController(scene=s["needle_opt"].dbs_scene()),
                              lambda s: s["simulate"].SimConfig(), seeds[: args.mpc_trials])
        mb, mc = statistics.median(b[2]), statistics.median(c[2])
        print(f"{'MPC step (median CPU inside trials)':38s} baseline {mb * 1e3:8.2f} ms  current {mc * 1e3:8.2f} ms  ratio {mb / mc:6.2f}x")
        with current.active():
            compiled = current["mpc._codegen"].compile_seconds
            built = current["mpc"].RecedingHorizonController(scene=current["needle_opt"].dbs_scene(), needle=current["needle_opt"].Needle())
        if not built.compiled:
            print("MPC codegen: off (no C compiler or NEEDLE_OPT_MPC_CODEGEN=0); the symbolic solver ran")
        elif compiled:
            print("MPC codegen: compiled once in this run, " + ", ".join(f"{v:.1f} s wall" for v in compiled.values()))
        else:
            print("MPC codegen: loaded from the cache (compiled by an earlier run; --fresh-compile measures it)")
        compare_odds(sides, args.odds_trials)


if __name__ == "__main__":
    main()
