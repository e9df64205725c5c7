"""What smoothing does: raw RRT plans vs CasADi-smoothed plans, and the seed ablation.

Writes to ``--out`` (default results/):

* ``smoothing_effect.csv/.md``: per random STN target, length, max curvature, min clearance,
  curvature variation and bevel re-orientations before and after smoothing, and time;
* ``smoothing_effect.png``: raw vs smoothed paths in the scene, curvature and clearance along depth;
* ``smoothing_ablation.csv/.md``: smoothing success from a straight-line seed, a single-arc seed and
  the RRT seed over the same random targets (the TrajOpt-style ablation).

Targets run on :func:`needle_opt.experiments.runner.run_experiment` (parallel, resumable: ``OUT/smoothing.jsonl``).

Also writes the results page ``docs/results/smoothing.md`` (``--pages``).

Run: ``needle-opt study smoothing [--targets 20] [--workers N] [--out results]``.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import numpy as np

from studies._common import add_page_option, markdown_table, out_dir, run_script, study_command, write_csv, write_results_page, at_least, study_parser

from needle_opt import Needle, dbs_scene
from needle_opt.world.plan_metrics import plan_metrics
from needle_opt.smoothing import SmoothingOptions, arc_seed, smooth, straight_seed
from rrt import RRTOptions, RRTPlanner

KEYS = ("length_mm", "max_curvature_per_mm", "min_clearance_mm", "curvature_variation_per_mm", "reorientations")


def plan_and_smooth(rng: np.random.Generator):
    """A random STN target, its RRT plan and the smoothed plan (all from ``rng``)."""
    base = dbs_scene()
    scene = base.with_target(base.sample_target(rng))
    plan = RRTPlanner(scene, Needle(), RRTOptions()).plan(rng)
    smoothed = smooth(plan.plan, options=SmoothingOptions()) if plan.success else None
    return scene, plan, smoothed


def target_trial(condition: dict, rng: np.random.Generator) -> dict:
    """Effect of smoothing on one random target, and the seed ablation on the same target."""
    options = SmoothingOptions()
    scene, plan, smoothed = plan_and_smooth(rng)
    if not plan.success:
        return {"rrt_success": False}
    row = {"rrt_success": True, "smoothing_success": smoothed.success, "rrt_seconds": plan.seconds, "smoothing_seconds": smoothed.seconds}
    before = plan_metrics(plan.plan)
    after = plan_metrics(smoothed.plan)
    for key in KEYS:
        row[f"{key}_rrt"] = before[key]
        row[f"{key}_smoothed"] = after[key]
    seeds = (("straight", straight_seed(scene)), ("single_arc", arc_seed(scene)), ("rrt", plan.path)) if condition["ablation"] else ()
    for name, seed_path in seeds:
        result = smooth(seed_path, scene, options)
        row[f"seed_{name}_success"] = result.success
        row[f"seed_{name}_seconds"] = result.seconds
    return row


def run(n_targets: int, seed: int, out: Path, workers=None, scheduler=None, ablation: bool = True):
    from needle_opt.experiments.runner import run_experiment, trial_specs

    grid = [{"study": "smoothing", "ablation": ablation}]
    records = run_experiment(target_trial, grid, trials=n_targets, seed=seed, results=out / "smoothing.jsonl", workers=workers, scheduler=scheduler, description="targets")
    effect = [{"target": r["trial"], **{k: v for k, v in r.items() if not k.startswith("_") and k not in ("study", "trial", "ablation")}} for r in records]
    ablation = [{"target": r["target"], **{k[len("seed_"):]: v for k, v in r.items() if k.startswith("seed_")}} for r in effect if r.get("rrt_success")]
    examples = []
    for spec in trial_specs(grid, n_targets, seed):  # re-run the first smoothed target for the figure
        record = effect[spec.trial]
        if record.get("smoothing_success"):
            examples.append(plan_and_smooth(spec.generator()))
            break
    return effect, ablation, examples


def figure(examples, out: Path) -> None:
    import matplotlib.pyplot as plt

    from needle_opt.app.colors import ROLE
    from needle_opt.app.plotting import SLIDE, legend_outside, plot_path, plot_projection

    scene, plan, smoothed = examples[0]
    fig, (ax, axk, axc) = plt.subplots(1, 3, figsize=(SLIDE[0], SLIDE[1] * 0.6), gridspec_kw={"wspace": 0.3})
    handles = plot_projection(ax, scene, "xz", fade=True)
    handles.append(plot_path(ax, plan.path, plane="xz", color=ROLE["seed"], ls="--", lw=1.8, label="RRT seed"))
    handles.append(plot_path(ax, smoothed.path, plane="xz", color=ROLE["plan"], lw=2.2, label="smoothed plan"))
    ax.set_title("paths in the DBS scene (side view, x–z)", fontsize=10)
    for label, path, color in (("RRT seed", plan.path, ROLE["seed"]), ("smoothed plan", smoothed.path, ROLE["plan"])):
        s = path.arc_lengths
        axk.step(s[:-1], path.curvatures, where="post", color=color, label=label)
        dense = path.interpolate(0.1)
        axc.plot(dense.arc_lengths, scene.clearance(dense.positions) - Needle().radius, color=color, label=label)
    handles.append(axk.axhline(Needle().max_curvature, color="k", ls="--", lw=0.8, label="κmax"))
    axk.set(xlabel="inserted length (mm)", ylabel="curvature (1/mm)")
    axk.set_title("curvature along the insertion", fontsize=10)
    handles.append(axc.axhline(SmoothingOptions().clearance_margin, color="k", ls=":", lw=0.8, label="clearance margin"))
    axc.set(xlabel="inserted length (mm)", ylabel="needle clearance (mm)", ylim=(0, None))
    axc.set_title("clearance along the insertion", fontsize=10)
    for a in (axk, axc):
        a.grid(alpha=0.3)
    legend_outside(fig, handles, right=0.85)
    fig.savefig(out / "smoothing_effect.png", dpi=130)
    plt.close(fig)


def build_parser(prog=None) -> argparse.ArgumentParser:
    """The study's options."""
    parser = study_parser(prog, __doc__)
    parser.add_argument("--trials", "--targets", dest="targets", type=at_least(1), default=20, help="random STN targets (default 20)")
    parser.add_argument("--seed", type=at_least(0), default=2026, help="study seed (default: %(default)s)")
    parser.add_argument("--workers", type=at_least(1), default=None, help="processes (default: all cores)")
    parser.add_argument("--scheduler", default=None, help="'local' or a Dask scheduler address")
    parser.add_argument("--no-ablation", action="store_true", help="skip the seed ablation (straight and single-arc seeds are slow)")
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    add_page_option(parser)
    return parser


INTRO = (
    "Random STN targets of the DBS scene; for each, the default RRT plan (the seed) and the CasADi smoothing of it under "
    "curvature and clearance constraints, both verified independently. The seed ablation smooths the same targets from a "
    "straight-line seed, a single-arc seed and the RRT seed."
)


def main(argv=None, prog=None) -> int:
    import time

    started = time.perf_counter()
    args = build_parser(prog).parse_args(argv)
    out = out_dir(args.out)
    effect, ablation, examples = run(args.targets, args.seed, out, args.workers, args.scheduler, ablation=not args.no_ablation)
    rows = [r for r in effect if r.get("rrt_success")]
    write_csv(out / "smoothing_effect.csv", rows)
    summary = []
    for key in KEYS:
        summary.append(
            {
                "metric (median)": key,
                "RRT seed": statistics.median(r[f"{key}_rrt"] for r in rows),
                "smoothed": statistics.median(r[f"{key}_smoothed"] for r in rows),
            }
        )
    summary.append({"metric (median)": "seconds", "RRT seed": statistics.median(r["rrt_seconds"] for r in rows), "smoothed": statistics.median(r["smoothing_seconds"] for r in rows)})
    text = f"Smoothing effect over {len(rows)} random STN targets (smoothing success {sum(r['smoothing_success'] for r in rows)}/{len(rows)}):\n\n" + markdown_table(summary)
    if not args.no_ablation and ablation:
        write_csv(out / "smoothing_ablation.csv", ablation)
        ab = [
            {
                "seed": name,
                "smoothing_success_pct": 100.0 * sum(r[f"{name}_success"] for r in ablation) / len(ablation),
                "median_seconds": statistics.median(r[f"{name}_seconds"] for r in ablation),
            }
            for name in ("straight", "single_arc", "rrt")
        ]
        text += "\nSeed ablation (same targets):\n\n" + markdown_table(ab)
    (out / "smoothing_effect.md").write_text(text)
    print(text)
    if examples:
        figure(examples, out)
    page = write_results_page(
        "smoothing", "Smoothing: what the CasADi smoother changes in RRT plans", [("", text)], intro=INTRO,
        command=study_command("smoothing", argv), seeds=f"study seed {args.seed}", wall_seconds=time.perf_counter() - started,
        figures=[out / "smoothing_effect.png"] if examples else [], pages_dir=args.pages,
    )
    print(f"results page {page}")
    print(f"wrote {out}/smoothing_effect.csv, smoothing_effect.md{'' if args.no_ablation else ', smoothing_ablation.csv'}, smoothing_effect.png")
    return 0


if __name__ == "__main__":
    run_script(main)
