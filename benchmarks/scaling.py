"""Scaling benchmark: planner success and time against obstacle count and hole width.

Planner part (:func:`planner_scaling`): on scenes solvable by construction
(:mod:`needle_opt.world.planted`: a feasible bent insertion is planted first, obstacles only outside its
tube), the previous improved search (``variant="legacy"``, "before") and today's
(``variant="improved"``, "after": certified batched checks in batched rounds, bidirectional trees
joined by biarcs, extension up to the first contact, retraction sampling into narrow passages)
see the same scenes and seeds in one run, 10 s limit each. Every reported success is re-verified
here with :func:`needle_opt.world.verify.verify_plan`. Also the DBS scene and the paper's Table 1 rows
(random STN targets) for both.

Run: ``OPENBLAS_NUM_THREADS=1 nice python benchmarks/scaling.py [--seeds 6] [--workers 2] [--cases crowded-200,walls-4mm]
[--case-seeds crowded-500=16,walls-4mm=16]``.
Prints tables; never fails on time.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from needle_opt import Needle, dbs_scene  # noqa: E402
from needle_opt.world.planted import crowded_scene, uniform_scene, walls_scene  # noqa: E402
from needle_opt.world.verify import verify_plan  # noqa: E402
from rrt import RRTOptions, RRTPlanner  # noqa: E402

#: name -> scene generator (rng -> Scene).
CASES = {
    "crowded-10": lambda rng: crowded_scene(rng, 10).scene,
    "crowded-50": lambda rng: crowded_scene(rng, 50).scene,
    "crowded-200": lambda rng: crowded_scene(rng, 200).scene,
    "crowded-500": lambda rng: crowded_scene(rng, 500).scene,
    "uniform-500": lambda rng: uniform_scene(rng, 500).scene,
    "walls-6mm": lambda rng: walls_scene(rng, 6.0).scene,
    "walls-5mm": lambda rng: walls_scene(rng, 5.0).scene,
    "walls-4mm": lambda rng: walls_scene(rng, 4.0).scene,
    "walls-3.4mm": lambda rng: walls_scene(rng, 3.4).scene,
    "walls-3.2mm": lambda rng: walls_scene(rng, 3.2).scene,
    "dbs": lambda rng: dbs_scene(),
}
#: label -> (planner variant, option overrides).
PLANNERS = {"before": ("legacy", {}), "after": ("improved", {})}
#: Ablations of the improved search, run on the narrow-passage cases only.
ABLATIONS = {"no-passage": ("improved", {"passage_bias": 0.0}), "one-tree": ("improved", {"bidirectional": False})}
ABLATION_CASES = ("crowded-500", "walls-4mm", "walls-3.4mm")
#: The paper's Table 1 rows as (kmax, lambda).
TABLE1_ROWS = [(1 / 20, 0.1), (1 / 20, 0.0), (1 / 25, 0.1), (1 / 30, 0.0), (1 / 30, 0.0)]
SCENE_SEED = 1000


def _planner(label: str, scene, max_curvature: float = 1.0 / 25.0, **options) -> RRTPlanner:
    variant, overrides = {**PLANNERS, **ABLATIONS}[label]
    return RRTPlanner(scene, Needle(max_curvature=max_curvature), RRTOptions(variant=variant, **overrides, **options))


def _verified(scene, result, planner) -> bool:
    """Re-verify a reported success here, independently of the planner's own check."""
    if not result.success:
        return False
    o = planner.options
    check = verify_plan(scene, result.entry, result.triplets, needle=planner.needle, margin=o.clearance_margin, entry_direction=planner._entry_dir, entry_cone=o.entry_cone)
    return check.ok


def _trial(job: tuple) -> dict:
    """One (case, seed, planner) plan; the scene is rebuilt from its seed in the worker."""
    case, seed, name, time_limit, extra = job
    if case == "table1":
        kmax, lam, row = extra
        base = dbs_scene()
        rng = np.random.default_rng(seed)
        scene = base.with_target(base.sample_target(rng))
        planner = _planner(name, scene, max_curvature=kmax, goal_bias=lam)
        cpu = time.process_time()
        result = planner.plan(rng)
        case = f"table1 row {row}"
    else:
        scene = CASES[case](np.random.default_rng(SCENE_SEED + seed))
        planner = _planner(name, scene, time_limit=time_limit)
        rng = np.random.default_rng(seed)
        cpu = time.process_time()
        result = planner.plan(rng)
    cpu = time.process_time() - cpu  # this process's CPU time: less sensitive to the machine's load
    return {"case": case, "seed": seed, "planner": name, "success": _verified(scene, result, planner), "seconds": result.seconds, "cpu_s": cpu, "iterations": result.iterations}


def _p90(values: list[float]) -> float:
    """90th percentile (linear interpolation), s."""
    return float(np.quantile(values, 0.9))


def _summary(rows: list[dict]) -> list[dict]:
    out = []
    keys = []
    for r in rows:
        if (r["case"], r["planner"]) not in keys:
            keys.append((r["case"], r["planner"]))
    for case, name in keys:
        sel = [r for r in rows if r["case"] == case and r["planner"] == name]
        times = [r["seconds"] for r in sel]
        ok = [r for r in sel if r["success"]]
        out.append(
            {
                "case": case,
                "planner": name,
                "success": f"{len(ok)}/{len(sel)}",
                "rate": len(ok) / len(sel),
                "median_s": statistics.median(times),
                "p90_s": _p90(times),
                "median_cpu_s": statistics.median([r["cpu_s"] for r in sel]),
                "median_success_s": statistics.median([r["seconds"] for r in ok]) if ok else math.nan,
                "max_s": max(times),
            }
        )
    return out


def planner_scaling(
    seeds: int = 6,
    cases: list[str] | None = None,
    time_limit: float = 10.0,
    workers: int = 1,
    dbs_seeds: int = 30,
    table1_trials: int = 20,
    ablations: bool = True,
    case_seeds: dict[str, int] | None = None,
) -> list[dict]:
    """Run every case for both planners (and the ablations on the narrow-passage cases) on the same
    scenes and seeds; return one summary row per (case, planner) with the verified success count,
    median and 90th percentile time of all trials, median CPU time, median time of the successes
    and max time, s. ``case_seeds`` overrides ``seeds`` for named cases (more scenes where the
    success rate matters)."""
    names = list(CASES) if cases is None else cases
    case_seeds = case_seeds or {}
    jobs = []
    for case in names:
        n = dbs_seeds if case == "dbs" else case_seeds.get(case, seeds)
        labels = [*PLANNERS, *ABLATIONS] if (ablations and case in ABLATION_CASES) else list(PLANNERS)
        jobs += [(case, seed, name, time_limit, None) for seed in range(n) for name in labels]
    if cases is None or "table1" in names:
        for row, (kmax, lam) in enumerate(TABLE1_ROWS, start=1):
            jobs += [("table1", 1000 * row + t, name, None, (kmax, lam, row)) for t in range(table1_trials) for name in PLANNERS]
    jobs = [j for j in jobs if j[0] in CASES or j[0] == "table1"]
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            rows = list(pool.map(_trial, jobs, chunksize=1))
    else:
        rows = [_trial(j) for j in jobs]
    return _summary(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=6)
    parser.add_argument("--dbs-seeds", type=int, default=30)
    parser.add_argument("--table1-trials", type=int, default=20)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--time-limit", type=float, default=10.0)
    parser.add_argument("--no-ablations", action="store_true", help="skip the ablations of the improved search")
    parser.add_argument("--cases", default=None, help="comma-separated subset of: " + ", ".join([*CASES, "table1"]))
    parser.add_argument("--case-seeds", default="", help="per-case scene counts, e.g. crowded-500=16,walls-4mm=16")
    args = parser.parse_args()
    cases = None if args.cases is None else args.cases.split(",")
    case_seeds = {k: int(v) for k, v in (item.split("=") for item in args.case_seeds.split(",") if item)}
    load = os.getloadavg()
    rows = planner_scaling(args.seeds, cases, args.time_limit, args.workers, args.dbs_seeds, args.table1_trials, not args.no_ablations, case_seeds)
    print(f"planner scaling ({args.time_limit:g} s limit; success = verified by needle_opt.world.verify.verify_plan)")
    print(f"load average at start {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, at end " + " ".join(f"{v:.2f}" for v in os.getloadavg()))
    print(f"{'case':<16} {'planner':<10} {'success':>8} {'median':>9} {'p90':>8} {'med. cpu':>9} {'med. ok':>9} {'max':>8} {'after/before':>13}")
    before = {r["case"]: r["median_s"] for r in rows if r["planner"] == "before"}
    for r in rows:
        ratio = f"{r['median_s'] / before[r['case']]:.3f}" if r["planner"] != "before" and before.get(r["case"]) else ""
        print(
            f"{r['case']:<16} {r['planner']:<10} {r['success']:>8} {r['median_s']:>8.3f}s {r['p90_s']:>7.2f}s {r['median_cpu_s']:>8.3f}s "
            f"{r['median_success_s']:>8.3f}s {r['max_s']:>7.2f}s {ratio:>13}"
        )


if __name__ == "__main__":
    main()
