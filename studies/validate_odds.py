"""Validate the odds: per plan, ``estimate_success`` predicts the reached rate from N
insertions, then N *fresh* insertions (another study seed) observe it; the table says whether each
observed rate lies inside the predicted Wilson interval, with the two-proportion test's p-value.

With both rates sampled at the same N, an observed rate falls inside the predicted 95 % interval
with probability ~0.83 even when the prediction is right (the difference of two estimates has
sqrt(2) times the spread of one), so a miss now and then is expected; the p-value says how
surprising each difference is.

Plans: the controller study's (``needle-opt study controllers``, written to ``OUT/paths``).
Fault models give rates away from 0 and 100 %: ``nominal`` faults with a tight target tolerance,
and ``kmax-20%`` (the needle bends 20 % less than modelled) with a looser one.

Writes the results page ``docs/results/odds.md`` (``odds_kmax-20%.md`` for that fault; ``--pages``).

Run: ``needle-opt study odds [--n 200] [--plans A,B,T00] [--fault nominal] [--tolerance 0.5] [--out results]``.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from studies._common import add_page_option, markdown_table, out_dir, run_script, study_command, write_results_page, at_least, study_parser


def validate(plan, config, n: int, seed: list) -> dict:
    """Predicted (seed ``seed + [1]``) vs observed (``seed + [2]``) reached rate of ``plan``, look-ahead L=6."""
    from scipy.stats import norm

    from mpc import LookAheadController
    from needle_opt.experiments.odds import estimate_success

    predicted = estimate_success(plan, plan.scene, LookAheadController, config, n, np.random.default_rng(seed + [1]))
    observed = estimate_success(plan, plan.scene, LookAheadController, config, n, np.random.default_rng(seed + [2]))
    low, high = predicted.interval
    pooled = (predicted.reached + observed.reached) / (2 * n)
    z = (predicted.probability - observed.probability) / math.sqrt(max(2.0 * pooled * (1.0 - pooled) / n, 1e-12))
    q = predicted.final_error_quantiles
    return {
        "predicted": f"{predicted.reached}/{n} = {100 * predicted.probability:.1f} %",
        "95 % interval": f"{100 * low:.1f}–{100 * high:.1f} %",
        "observed (fresh)": f"{observed.reached}/{n} = {100 * observed.probability:.1f} %",
        "inside": "yes" if low <= observed.probability <= high else "no",
        "two-proportion p": f"{2.0 * float(norm.sf(abs(z))):.2f}",
        "final error q05 / q50 / q95 (mm)": f"{q['q05']:.2f} / {q['q50']:.2f} / {q['q95']:.2f}",
        "collisions": predicted.collisions + observed.collisions,
    }


def build_parser(prog=None) -> argparse.ArgumentParser:
    """The study's options."""
    parser = study_parser(prog, __doc__)
    parser.add_argument("--n", type=at_least(1), default=200, help="insertions predicted and observed, each (default: %(default)s)")
    parser.add_argument("--plans", default="A,B,T00", help="comma-separated plan names of the controller study (default: %(default)s)")
    parser.add_argument("--fault", default="nominal", choices=("nominal", "kmax-20%"), help="fault model of the insertions: nominal, or the needle bending 20 %% less than modelled (default: %(default)s)")
    parser.add_argument("--tolerance", type=float, default=0.5, help="target tolerance of 'reached', mm (default: %(default)s)")
    parser.add_argument("--seed", type=at_least(0), default=17, help="study seed (default: %(default)s)")
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    add_page_option(parser)
    return parser


INTRO = (
    "Per plan, `needle_opt.experiments.odds.estimate_success` predicts the reached rate from {n} simulated insertions "
    "(look-ahead L=6), then {n} fresh insertions (another seed) observe it. With both rates sampled at the same N, an "
    "observed rate falls inside the predicted 95 % Wilson interval with probability ~0.83 even when the prediction is "
    "right (the difference of two estimates has √2 times the spread of one), so a miss now and then is expected; the "
    "two-proportion p-value says how surprising each difference is. Fault model: {fault}; target tolerance {tolerance} mm."
)


def main(argv=None, prog=None) -> None:
    import time

    started = time.perf_counter()
    args = build_parser(prog).parse_args(argv)
    from needle_opt import load_plan
    from needle_opt.loop.plant import PlantOptions
    from needle_opt.loop.simulate import SimConfig
    from studies.compare_controllers import prepare_paths

    names = [p.strip() for p in args.plans.split(",") if p.strip()]
    paths = out_dir(args.out) / "paths"
    prepare_paths(paths, max([int(p[1:]) + 1 for p in names if p.startswith("T")] + [0]))
    plant = PlantOptions(curvature_scale=0.8) if args.fault == "kmax-20%" else PlantOptions()
    config = SimConfig(target_tolerance=args.tolerance, plant=plant)
    rows = []
    for index, name in enumerate(names):
        row = {"plan": name, "fault": args.fault, "tolerance (mm)": args.tolerance}
        seed = [args.seed, index + (10 if args.fault != "nominal" else 0)]
        row.update(validate(load_plan(paths / f"{name}.toml"), config, args.n, seed))
        rows.append(row)
        print(markdown_table(rows[-1:]) if index == 0 else markdown_table(rows[-1:]).splitlines()[-1], flush=True)
    print("\n" + markdown_table(rows))
    page = write_results_page(
        "odds" if args.fault == "nominal" else f"odds_{args.fault}", f"The odds, validated ({args.fault})", [("", markdown_table(rows))],
        intro=INTRO.format(n=args.n, fault=args.fault, tolerance=args.tolerance), command=study_command("odds", argv),
        seeds=f"study seed {args.seed}: predicted [seed, plan, 1], observed [seed, plan, 2]", wall_seconds=time.perf_counter() - started, pages_dir=args.pages,
    )
    print(f"results page {page}")


if __name__ == "__main__":
    run_script(main)
