"""Tight needles on random obstacle fields: does every plan leave the controller something to steer with?

Fields: :func:`studies._fields.dbs_field` (8 spheres, boxes and cylinders placed uniformly between
the DBS entry zone and a target drawn in the DBS target region, the straight line blocked). For
each needle (``--kappas``, κmax = 1/30 and 1/40 mm⁻¹) and control reserve (``--reserves``, the
share of κmax the planner and the smoother leave to the controller: ``Needle.control_reserve``),
one RRT plan per field (the improved RRT, seed per field) and its CasADi smoothing are followed by
the look-ahead controller (L = 6) and the receding-horizon MPC, ``--trials`` closed-loop trials each
(σ = 1 mm imaging, default ``SimConfig``: literal duty cycling, 1 mm / 0.05 rad entry spread). The
trials of one field share their seeds across needles, reserves, plans and controllers (paired).

``--odds-check N``: for the first ``--odds-plans`` smoothed plans of the tightest needle at the
first reserve, the predicted odds (``estimate_success``, N trials, look-ahead) against N fresh
trials: is the observed reached rate inside the predicted 95 % Wilson interval?

``--deviation-trials N``: at the first reserve, also the "loop-smoothed" plans: the smoothing with
clearance in units of the loop's deviation predicted from N look-ahead trials
(:func:`needle_opt.experiments.deviation.smooth_for_the_loop`, 3 σ).

Writes the results page ``tight_needle.md`` (``--pages``, default docs/results: provenance, the
table, the targets met per reserve, the odds check) and ``OUT/tight_needle.csv`` (per trial); the
trials go to a resumable ``--scratch``/tight_needle_SEED.jsonl.

Run: ``needle-opt study controllers --tight [--targets 12] [--trials 4]`` (fields and trials;
about 25 min on one core at the other options' defaults), with any of this study's own options
(``--kappas``, ``--reserves``, ``--plans``, ``--controllers``, ``--deviation-trials``,
``--odds-check``, ``--odds-plans``, ``--seed``, ``--scratch``), or ``python studies/tight_needle.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from studies._common import add_page_option, markdown_table, out_dir, run_script, write_csv, write_results_page, at_least, study_parser
from studies._fields import dbs_field

CONTROLLERS = ("look-ahead L=6", "MPC")
PLANS = ("RRT", "smoothed", "loop-smoothed")
_PLANS: dict[str, object] = {}
_CONTROLLERS: dict[tuple, object] = {}


def _plan_file(directory: str, kappa: int, reserve: float, field: int, kind: str) -> Path:
    return Path(directory) / f"k{kappa}_r{reserve:g}_f{field:03d}_{kind}.toml"


def make_plans(directory: Path, kappa: int, reserve: float, fields: int, seed: int, deviation_trials: int = 0) -> list[dict]:
    """Plan and smooth every field for one needle; write the plan files; return per-field facts.
    With ``deviation_trials``, also the smoothing with clearance in units of the loop's predicted
    deviation (look-ahead L=6, that many trials, 3 sigma: ``smooth_for_the_loop``)."""
    from mpc import LookAheadController

    from needle_opt import Needle
    from needle_opt.experiments.deviation import smooth_for_the_loop
    from needle_opt.loop.simulate import SimConfig
    from needle_opt.smoothing import smooth
    from rrt import RRTOptions, RRTPlanner

    needle = Needle(max_curvature=1.0 / kappa, control_reserve=reserve)
    facts = []
    for field in range(fields):
        scene = dbs_field(np.random.default_rng([seed, field]))
        t0 = time.perf_counter()
        result = RRTPlanner(scene, needle, RRTOptions(time_limit=30.0)).plan(np.random.default_rng([seed, field, 1]))
        plan_seconds = time.perf_counter() - t0
        row = {"kappa": kappa, "reserve": reserve, "field": field, "planned": result.success, "plan_seconds": plan_seconds}
        if result.success:
            t0 = time.perf_counter()
            smoothed = smooth(result.plan)
            row.update(smooth_seconds=time.perf_counter() - t0, smoothed=smoothed.success, rrt_curvature=result.verification.max_curvature * kappa)
            result.plan.save(_plan_file(directory, kappa, reserve, field, "RRT"))
            if smoothed.success:
                smoothed.plan.save(_plan_file(directory, kappa, reserve, field, "smoothed"))
                row["smoothed_curvature"] = smoothed.max_curvature * kappa
            if smoothed.success and deviation_trials:
                t0 = time.perf_counter()
                loop, profile = smooth_for_the_loop(result.plan, LookAheadController(lookahead=6.0, needle=needle), SimConfig(), deviation_trials, np.random.default_rng([seed, field, 303]))
                row.update(loop_seconds=time.perf_counter() - t0, loop_smoothed=loop.success and profile is not None)
                if row["loop_smoothed"]:
                    loop.plan.save(_plan_file(directory, kappa, reserve, field, "loop-smoothed"))
                    row["loop-smoothed_curvature"] = loop.max_curvature * kappa
        facts.append(row)
    return facts


def _controller(name: str, plan):
    from mpc import LookAheadController, RecedingHorizonController

    key = (name, plan.needle, plan.scene.digest)
    if key not in _CONTROLLERS:
        if len(_CONTROLLERS) > 8:
            _CONTROLLERS.clear()
        if name == "MPC":
            _CONTROLLERS[key] = RecedingHorizonController(needle=plan.needle, scene=plan.scene)
        else:
            _CONTROLLERS[key] = LookAheadController(lookahead=6.0, needle=plan.needle)
    return _CONTROLLERS[key]


def run_trial(condition: dict, rng: np.random.Generator) -> dict:
    from needle_opt.loop.simulate import SimConfig, simulate
    from needle_opt.plan import load_plan

    file = str(_plan_file(condition["_plans"], condition["kappa"], condition["reserve"], condition["field"], condition["plan"]))
    if file not in _PLANS:
        if len(_PLANS) > 64:
            _PLANS.clear()
        _PLANS[file] = load_plan(file)
    plan = _PLANS[file]
    trial = simulate(None, plan, _controller(condition["controller"], plan), SimConfig(), rng=rng)
    m = trial.metrics
    return {"reached": bool(m.reached), "collided": bool(m.collided), "final_error": float(m.final_error), "mean_error": float(m.mean_error), "min_clearance": float(m.min_clearance)}


def summary(records: list[dict], facts: list[dict]) -> list[dict]:
    rows = []
    keys = sorted({(r["reserve"], r["kappa"], r["plan"], r["controller"]) for r in records}, key=lambda k: (k[0], k[1], PLANS.index(k[2]), CONTROLLERS.index(k[3])))
    for reserve, kappa, plan, controller in keys:
        cell = [r for r in records if (r["reserve"], r["kappa"], r["plan"], r["controller"]) == (reserve, kappa, plan, controller)]
        final = np.array([r["final_error"] for r in cell])
        name = f"{'rrt' if plan == 'RRT' else plan}_curvature"
        curv = [f[name] for f in facts if f["reserve"] == reserve and f["kappa"] == kappa and name in f]
        rows.append({
            "reserve": reserve, "kappa_max": f"1/{kappa}", "plan": plan, "controller": controller, "plans": len({r["field"] for r in cell}), "trials": len(cell),
            "reached": f"{100 * np.mean([r['reached'] for r in cell]):.1f} %", "collisions": sum(r["collided"] for r in cell),
            "final mean (max) mm": f"{final.mean():.2f} ({final.max():.2f})", "plan max kappa / kappa_max": f"{np.median(curv):.2f} (max {np.max(curv):.2f})" if curv else "",
            "min clearance mm": f"{min(r['min_clearance'] for r in cell):.2f}",
        })
    return rows


def odds_check(directory: Path, kappa: int, reserve: float, plans: int, n: int, seed: int) -> list[dict]:
    from mpc import LookAheadController

    from needle_opt.experiments.odds import estimate_success
    from needle_opt.loop.simulate import SimConfig
    from needle_opt.plan import load_plan

    rows = []
    for field in range(1000):
        if len(rows) >= plans:
            break
        file = _plan_file(str(directory), kappa, reserve, field, "smoothed")
        if not file.exists():
            continue
        plan = load_plan(file)
        controller = LookAheadController(lookahead=6.0, needle=plan.needle)
        predicted = estimate_success(plan, plan.scene, controller, SimConfig(), n, np.random.default_rng([seed, field, 101]))
        observed = estimate_success(plan, plan.scene, controller, SimConfig(), n, np.random.default_rng([seed, field, 202]))
        low, high = predicted.interval
        rows.append({
            "field": field, "predicted reached": f"{100 * predicted.probability:.1f} % ({100 * low:.1f}-{100 * high:.1f})",
            "observed reached (fresh seeds)": f"{100 * observed.probability:.1f} %", "inside CI": low <= observed.probability <= high,
            "predicted final q50 / q95 mm": f"{predicted.final_error_quantiles['q50']:.2f} / {predicted.final_error_quantiles['q95']:.2f}",
            "observed final q50 / q95 mm": f"{observed.final_error_quantiles['q50']:.2f} / {observed.final_error_quantiles['q95']:.2f}",
        })
    return rows


def must_show(rows: list[dict]) -> list[dict]:
    """Per reserve: do the smoothed plans reach 100 % at 1/30 and >= 97 % at 1/40 with 0 collisions,
    final mean <= 0.7 mm and max <= 2 mm for both controllers; do the RRT plans never collide and
    reach >= 90 %?"""
    out = []
    for reserve in sorted({r["reserve"] for r in rows}):
        for plan in PLANS:
            cells = [r for r in rows if r["reserve"] == reserve and r["plan"] == plan]
            if not cells:
                continue
            ok = []
            for r in cells:
                reached = float(r["reached"].rstrip(" %"))
                mean, peak = (float(v) for v in r["final mean (max) mm"].replace("(", "").replace(")", "").split())
                if plan == "RRT":
                    ok.append(r["collisions"] == 0 and reached >= 90.0)
                else:
                    ok.append(r["collisions"] == 0 and reached >= (100.0 if r["kappa_max"] == "1/30" else 97.0) and mean <= 0.7 and peak <= 2.0)
            out.append({"reserve": reserve, "plan": plan, "cells meeting the target": f"{sum(ok)} of {len(ok)}", "all": all(ok)})
    return out


def _list(text: str, parse, what: str) -> list:
    """Comma-separated values, each parsed by ``parse``; an argparse error naming the bad one."""
    values = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        try:
            values.append(parse(item))
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be comma-separated {what}, got {item!r} in {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"must name at least one of {what}, got {text!r}")
    return values


def _kappas(text: str) -> str:
    def kappa(item: str) -> int:
        value = int(item)
        if value < 1:
            raise ValueError(item)
        return value

    return ",".join(map(str, _list(text, kappa, "positive integers (1/kappa_max in mm)")))


def _reserves(text: str) -> str:
    from needle_opt.needle import MAX_CONTROL_RESERVE

    def reserve(item: str) -> float:
        value = float(item)
        if not 0.0 <= value < MAX_CONTROL_RESERVE:
            raise ValueError(item)
        return value

    return ",".join(f"{r:g}" for r in _list(text, reserve, f"control reserves in [0, {MAX_CONTROL_RESERVE:g})"))


def _one_of(names: tuple[str, ...]):
    def parse(text: str) -> str:
        def name(item: str) -> str:
            if item not in names:
                raise ValueError(item)
            return item

        return ",".join(_list(text, name, "of " + ", ".join(names)))

    return parse


def build_parser(prog=None) -> argparse.ArgumentParser:
    """The study's options (every value checked here, before any planning)."""
    parser = study_parser(prog, __doc__)
    parser.add_argument("--fields", type=at_least(1), default=12, help="random fields per needle (default: %(default)s)")
    parser.add_argument("--trials", type=at_least(1), default=4, help="trials per plan and controller (default: %(default)s)")
    parser.add_argument("--kappas", type=_kappas, default="30,40", help="needles as 1/kappa_max in mm, comma-separated (default: %(default)s)")
    parser.add_argument("--reserves", type=_reserves, default="0.15,0,0.25", help="control reserves to compare, comma-separated; the loop-smoothed plans and the odds check use the first (default: %(default)s)")
    parser.add_argument("--plans", type=_one_of(PLANS), default=",".join(PLANS), help="comma-separated subset of %(default)s")
    parser.add_argument("--controllers", type=_one_of(CONTROLLERS), default=",".join(CONTROLLERS), help="comma-separated subset of %(default)s")
    parser.add_argument("--deviation-trials", type=at_least(0), default=12, metavar="N", help="also the loop-smoothed plans at the first reserve: clearance in units of the deviation predicted from N look-ahead trials (0: skip; default: %(default)s)")
    parser.add_argument("--odds-check", type=at_least(0), default=20, metavar="N", help="trials of the predicted-vs-observed odds check (0: skip; default: %(default)s)")
    parser.add_argument("--odds-plans", type=at_least(1), default=4, help="plans in the odds check (default: %(default)s)")
    parser.add_argument("--seed", type=at_least(0), default=2424, help="study seed (default: %(default)s)")
    parser.add_argument("--workers", type=at_least(1), default=1, help="processes (default: %(default)s)")
    parser.add_argument("--out", default="results", help="folder of tight_needle.csv (per trial) (default: %(default)s)")
    parser.add_argument("--scratch", default=None, help="folder of the plan files and the resumable trials (default: OUT/tight_needle_runs)")
    add_page_option(parser)
    return parser


#: The options of this study that ``needle-opt study controllers --tight`` hands on (it has
#: ``--trials``, ``--workers``, ``--out`` and ``--pages`` itself, and ``--targets`` for ``--fields``).
OWN_OPTIONS = ("--kappas", "--reserves", "--plans", "--controllers", "--deviation-trials", "--odds-check", "--odds-plans", "--seed", "--scratch")


def main(argv=None, prog=None, command: str | None = None) -> int:
    """Run the study; ``command`` is the command that started it, for the page (default: this script's)."""
    args = build_parser(prog).parse_args(argv)
    argv = sys.argv[1:] if argv is None else list(argv)
    start = time.perf_counter()
    kappas = [int(k) for k in args.kappas.split(",")]
    reserves = [float(r) for r in args.reserves.split(",")]
    plans_wanted = args.plans.split(",")
    controllers = args.controllers.split(",")
    out = out_dir(args.out)
    scratch = out_dir(args.scratch if args.scratch is not None else out / "tight_needle_runs")
    plans_dir = out_dir(scratch / f"plans_{args.seed}")
    facts = []
    for reserve in reserves:
        for kappa in kappas:
            facts += make_plans(plans_dir, kappa, reserve, args.fields, args.seed, args.deviation_trials if reserve == reserves[0] else 0)
            print(f"planned kappa_max 1/{kappa}, reserve {reserve:g}", flush=True)
    from needle_opt.experiments.runner import run_experiment

    conditions = [
        {"kappa": f["kappa"], "reserve": f["reserve"], "field": f["field"], "plan": kind, "controller": c, "_plans": str(plans_dir)}
        for f in facts for kind in plans_wanted if f.get("planned") and (kind == "RRT" or f.get(kind.replace("-", "_"))) for c in controllers
    ]
    records = run_experiment(run_trial, conditions, trials=args.trials, seed=args.seed, results=scratch / f"tight_needle_{args.seed}.jsonl", pair_by=("field",), workers=args.workers, description="tight needle")
    rows = summary(records, facts)
    write_csv(out / "tight_needle.csv", [{k: v for k, v in r.items() if not k.startswith("_")} for r in records])
    planned = {k: sum(bool(f.get("planned")) for f in facts if f["kappa"] == k and f["reserve"] == reserves[0]) for k in kappas}
    times = [f["plan_seconds"] + f.get("smooth_seconds", 0.0) for f in facts if f.get("planned")]
    sections = [
        ("", f"{args.fields} random fields ({'; '.join(f'1/{k}: {planned[k]} planned' for k in kappas)}), "
             f"{args.trials} trials per plan and controller, σ = 1 mm imaging, default SimConfig; plan + smoothing time median {np.median(times):.2f} s."),
        ("Reached, collisions, final error", markdown_table(rows)),
        ("Against the targets", "Smoothed plans (and loop-smoothed): 100 % reached at 1/30, >= 97 % at 1/40, 0 collisions, final mean <= 0.7 mm "
         "and max <= 2 mm for both controllers; RRT plans followed directly: 0 collisions and >= 90 % reached.\n\n" + markdown_table(must_show(rows))),
    ]
    if args.odds_check:
        check = odds_check(plans_dir, max(kappas), reserves[0], args.odds_plans, args.odds_check, args.seed)
        sections.append((f"Predicted odds against fresh trials (look-ahead L=6, κmax 1/{max(kappas)}, reserve {reserves[0]:g}, {args.odds_check} + {args.odds_check} trials)", markdown_table(check)))
    seeds = (f"study seed {args.seed}; field i is dbs_field(default_rng([{args.seed}, i])), its RRT seed [{args.seed}, i, 1], the deviation trials "
             f"[{args.seed}, i, 303], the odds check [{args.seed}, i, 101] / [{args.seed}, i, 202]; trial seeds from the runner's study seed {args.seed}, paired by field")
    page = write_results_page(
        "tight_needle", "Tight needles on random obstacle fields", sections, command=command or " ".join(["python studies/tight_needle.py", *argv]), seeds=seeds,
        wall_seconds=time.perf_counter() - start, pages_dir=args.pages, headline=1,
        intro="Does every plan leave the controller something to steer with? Random 8-obstacle fields in the DBS workspace, needles of "
              "κmax 1/30 and 1/40, plans made with control reserves 0 (none), 0.15 and 0.25, followed by look-ahead L=6 and the MPC.",
    )
    print(f"wrote {page}")
    return 0


if __name__ == "__main__":
    run_script(main)
