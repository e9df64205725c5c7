"""Reproduce the paper's Table 1 (planner performance) for the paper's Alg. 1 and needle-opt's RRT.

For each of the paper's five (kmax, lambda) rows, 20 trials with random targets drawn from the DBS
target region; both variants see the same targets and seeds. Writes to ``--out`` (default results/):
``table1.csv``, ``table1.md``, ``fig3_paths.png`` (eight feasible paths, like the paper's Fig. 3),
``fig4_tree.png`` (searched tree and the interpolated path with orientation frames, like Fig. 4),
``sweep_bias_length.csv/.png`` (success and time against lambda and L: the greedy-bias effect).

``--scene mni`` runs the same rows in the MNI-template brain (left STN region, label-map obstacles;
needs the ``anatomy`` extra) and writes the same files with an ``_mni`` suffix
(``table1_mni.csv``, ``table1_mni.md``, ``table1_mni.jsonl``, ...). ``--sweep-trials 0`` skips the sweep.

Trials run on :func:`needle_opt.experiments.runner.run_experiment` (parallel, resumable: ``OUT/table1.jsonl``,
``OUT/sweep.jsonl``); planning times are measured inside each worker.

Also writes the results page ``docs/results/table1.md`` (``table1_mni.md``; ``--pages``).

Run: ``needle-opt study table1 [--scene dbs|mni] [--trials 20] [--workers N] [--out results]``.
"""

from __future__ import annotations

import argparse
import functools
import statistics
from pathlib import Path

import numpy as np

from studies._common import SCENES, add_page_option, check_scene, markdown_table, out_dir, run_script, study_command, write_csv, write_results_page, at_least, study_parser

from needle_opt import Needle
from rrt import RRTOptions, RRTPlanner

#: The paper's Table 1: (trials, kmax, lambda, avg iterations, avg CPU time s, success %).
PAPER_ROWS = [
    (20, 1 / 20, 0.1, 309, 76, 80),
    (20, 1 / 20, 0.0, 348, 59, 50),
    (20, 1 / 25, 0.1, 237, 100, 70),
    (20, 1 / 30, 0.0, 273, 97, 55),
    (20, 1 / 30, 0.0, 267, 211, 40),
]
#: The paper variant needs a "relatively large segment length" (Sec. 4); K bounds its failures.
VARIANTS = {
    "paper Alg. 1 (ours)": dict(variant="paper", segment_length=20.0, max_iterations=5000),
    "needle-opt": dict(variant="improved"),
}
STUDY_SEED = 1
#: Scene titles for tables and figures.
SCENE_TITLES = {"dbs": "the DBS scene", "mni": "the MNI-template brain (left STN)"}


@functools.lru_cache(maxsize=None)
def _scene(name: str = "dbs"):
    """The study's scene ``name`` (one of ``studies._common.SCENES``), built once per process."""
    if check_scene(name) == "dbs":
        from needle_opt import dbs_scene

        return dbs_scene()
    from needle_opt.world.scenes import mni_dbs_scene

    return mni_dbs_scene("left")


def _suffix(scene_name: str) -> str:
    """File-name suffix of a scene's outputs (none for the DBS scene: today's file names)."""
    return "" if scene_name == "dbs" else f"_{scene_name}"


def _with_scene(conditions: list[dict], scene_name: str) -> list[dict]:
    """Conditions tagged with a non-default scene (DBS conditions stay as they were, so old
    results files still resume)."""
    return conditions if scene_name == "dbs" else [{**c, "scene": scene_name} for c in conditions]


def plan_trial(condition: dict, rng: np.random.Generator) -> dict:
    """Draw a random STN target with ``rng``, then plan to it with the same ``rng``.

    Conditions paired by ``row`` (or all sweep cells) therefore share targets and seeds. The scene
    is ``condition["scene"]`` (default "dbs").
    """
    scene = _scene(condition.get("scene", "dbs"))
    target = scene.sample_target(rng)
    settings = dict(condition["settings"])
    options = RRTOptions(goal_bias=condition["lambda"], **settings)
    result = RRTPlanner(scene.with_target(target), Needle(max_curvature=condition["kmax"]), options).plan(rng)
    return {"success": result.success, "seconds": result.seconds, "samples": result.iterations, "tree_nodes": result.tree_size, "message": result.message}


def summarise(results) -> dict:
    ok = [r for r in results if r["success"]]
    times = [r["seconds"] for r in results]
    return {
        "success_rate_pct": 100.0 * len(ok) / len(results),
        "avg_tree_nodes": statistics.mean(r["tree_nodes"] for r in ok) if ok else float("nan"),
        "avg_samples": statistics.mean(r["samples"] for r in ok) if ok else float("nan"),
        "avg_cpu_time_s": statistics.mean(r["seconds"] for r in ok) if ok else float("nan"),
        "median_time_s": statistics.median(times),
        "p95_time_s": float(np.percentile(times, 95)),
    }


def headline_rows(rows: list[dict]) -> list[dict]:
    """One line per row of the paper's Table 1: the paper's, needle-opt's and Alg. 1's success and times."""
    def pct(value):
        return "–" if value != value else f"{value:.0f} %"

    def sec(value):
        return "–" if value != value else f"{value:.3g} s"

    out = []
    for number in sorted({r["row"] for r in rows}):
        cell = {r["planner"]: r for r in rows if r["row"] == number}
        paper, ours, alg1 = cell["paper (Matlab, Core 2)"], cell["needle-opt"], cell["paper Alg. 1 (ours)"]
        out.append({
            "row": number, "κmax (1/mm)": ours["kmax_per_mm"], "λ": ours["lambda"],
            "paper: success / mean time": f"{pct(paper['success_rate_pct'])} / {sec(paper['avg_cpu_time_s'])}",
            "needle-opt: success / mean / median time": f"{pct(ours['success_rate_pct'])} / {sec(ours['avg_cpu_time_s'])} / {sec(ours['median_time_s'])}",
            "paper's Alg. 1 (ours): success": pct(alg1["success_rate_pct"]),
        })
    return out


def table1(scene, trials: int, out: Path, workers=None, scheduler=None, scene_name: str = "dbs") -> list[dict]:
    from needle_opt.experiments.runner import run_experiment

    suffix = _suffix(scene_name)
    grid = [
        {"row": index + 1, "planner": name, "kmax": kmax, "lambda": bias, "settings": settings}
        for index, (_, kmax, bias, *_rest) in enumerate(PAPER_ROWS)
        for name, settings in VARIANTS.items()
    ]
    grid = _with_scene(grid, scene_name)
    records = run_experiment(plan_trial, grid, trials=trials, seed=STUDY_SEED, results=out / f"table1{suffix}.jsonl", pair_by=["row"], workers=workers, scheduler=scheduler, description="table 1")
    rows = []
    for index, (paper_trials, kmax, bias, p_iter, p_time, p_success) in enumerate(PAPER_ROWS):
        for name in VARIANTS:
            cell = [r for r in records if r["row"] == index + 1 and r["planner"] == name]
            rows.append({"row": index + 1, "planner": name, "trials": trials, "kmax_per_mm": f"1/{round(1 / kmax)}", "lambda": bias, **summarise(cell)})
        rows.append(
            {
                "row": index + 1,
                "planner": "paper (Matlab, Core 2)",
                "trials": paper_trials,
                "kmax_per_mm": f"1/{round(1 / kmax)}",
                "lambda": bias,
                "success_rate_pct": float(p_success),
                "avg_tree_nodes": float(p_iter),
                "avg_samples": float("nan"),
                "avg_cpu_time_s": float(p_time),
                "median_time_s": float("nan"),
                "p95_time_s": float("nan"),
            }
        )
    write_csv(out / f"table1{suffix}.csv", rows)
    (out / f"table1{suffix}.md").write_text(
        f"Table 1 — planner performance on {SCENE_TITLES[scene_name]} (random targets in the STN region). "
        "Averages over successful runs, as in the paper; 'avg_tree_nodes' is the paper's 'iterations'.\n\n" + markdown_table(rows)
    )
    return rows


def sweep(scene, trials: int, out: Path, workers=None, scheduler=None, scene_name: str = "dbs") -> list[dict]:
    """Success and time against the goal bias lambda and the segment length L (improved variant)."""
    import matplotlib.pyplot as plt

    from needle_opt.experiments.runner import run_experiment

    suffix = _suffix(scene_name)
    biases = (0.0, 0.1, 0.3, 0.6, 0.9, 1.0)
    lengths = (3.0, 5.0, 10.0)
    grid = [
        {"lambda": b, "segment_length_mm": length, "kmax": 1 / 25, "settings": dict(variant="improved", segment_length=length, max_iterations=3000)}
        for length in lengths for b in biases
    ]
    records = run_experiment(plan_trial, _with_scene(grid, scene_name), trials=trials, seed=STUDY_SEED + 1, results=out / f"sweep{suffix}.jsonl", pair_by=[], workers=workers, scheduler=scheduler, description="bias/length sweep")
    rows = []
    for cell in grid:
        members = [r for r in records if r["lambda"] == cell["lambda"] and r["segment_length_mm"] == cell["segment_length_mm"]]
        rows.append({"lambda": cell["lambda"], "segment_length_mm": cell["segment_length_mm"], **summarise(members)})
    write_csv(out / f"sweep_bias_length{suffix}.csv", rows)
    from needle_opt.app.plotting import SLIDE, legend_outside

    fig, axes = plt.subplots(1, 2, figsize=(SLIDE[0], SLIDE[1] * 0.6), gridspec_kw={"wspace": 0.25})
    for length in lengths:
        sel = [r for r in rows if r["segment_length_mm"] == length]
        axes[0].plot(biases, [r["success_rate_pct"] for r in sel], "o-", label=f"L = {length:g} mm")
        axes[1].plot(biases, [1e3 * r["median_time_s"] for r in sel], "o-", label=f"L = {length:g} mm")
    axes[0].set(xlabel="goal bias λ", ylabel="success rate (%)", title="success (K = 3000 samples)")
    axes[1].set(xlabel="goal bias λ", ylabel="median wall time (ms)", title="planning time", yscale="log")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"needle-opt RRT on {SCENE_TITLES[scene_name]}, κmax = 1/25 mm⁻¹: greedy bias and segment length")
    fig.subplots_adjust(top=0.84)
    legend_outside(fig, axes[0].get_lines(), right=0.87)
    fig.savefig(out / f"sweep_bias_length{suffix}.png", dpi=130)
    plt.close(fig)
    return rows


def figures(scene, out: Path, scene_name: str = "dbs") -> None:
    import matplotlib.pyplot as plt

    from needle_opt.app.colors import ROLE
    from needle_opt.app.plotting import SLIDE, plot_path, plot_scene, scene_figure

    planner = RRTPlanner(scene, Needle(), RRTOptions())
    rng = np.random.default_rng(3)
    paths, results = [], []
    while len(paths) < 8:
        result = planner.plan(rng)
        if result.success:
            paths.append(result.path)
            results.append(result)
    shades = plt.get_cmap("tab10")(np.arange(len(paths)))
    fig = scene_figure(scene, "Eight feasible paths (cf. the paper's Fig. 3), κmax = 1/25 mm⁻¹", paths, [f"path {i + 1}" for i in range(len(paths))], ["plan"] * len(paths), shades)
    fig.savefig(out / f"fig3_paths{_suffix(scene_name)}.png", dpi=130)
    plt.close(fig)

    slowest = max(results, key=lambda r: r.tree_size)
    fig = plt.figure(figsize=(SLIDE[0], SLIDE[1] * 0.8))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    plot_scene(ax, scene, alpha=0.12, fade=True)
    tree = slowest.tree
    for child, parent in enumerate(tree.parents):
        if parent >= 0:
            ax.plot(*np.stack([tree.positions[parent], tree.positions[child]]).T, color="0.35", lw=0.7)
    ax.scatter(*tree.positions.T, s=6, color="k")
    plot_path(ax, slowest.waypoints, color=ROLE["plan"], lw=2.0)
    ax.set_title(f"A: searched tree ({slowest.tree_size} nodes), grown from the target")
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    plot_scene(ax2, scene, alpha=0.12, fade=True)
    plot_path(ax2, slowest.path, color=ROLE["plan"], lw=1.5, frames=25, frame_length=3.0)
    ax2.set_title(f"B: interpolated path ({len(slowest.path)} poses, 1 mm) with body frames")
    for a in (ax, ax2):
        a.view_init(elev=18, azim=-70)
    fig.tight_layout()
    fig.savefig(out / f"fig4_tree{_suffix(scene_name)}.png", dpi=130)
    plt.close(fig)


def main(argv=None, prog=None) -> int:
    import time

    started = time.perf_counter()
    args = parse_args(argv, prog)
    out = out_dir(args.out)
    scene = _scene(args.scene)  # built (or loaded from the cache) once before the workers start
    rows = table1(scene, args.trials, out, args.workers, args.scheduler, args.scene)
    columns = ["row", "planner", "trials", "kmax_per_mm", "lambda", "avg_tree_nodes", "avg_cpu_time_s", "success_rate_pct", "median_time_s", "p95_time_s"]
    print(markdown_table(rows, columns))
    x = _suffix(args.scene)
    written = [f"table1{x}.csv", f"table1{x}.md"]
    sections = [("Summary", markdown_table(headline_rows(rows))), ("Table 1", TABLE1_TEXT + "\n\n" + markdown_table(rows, columns))]
    shown = []
    if args.sweep_trials:
        sweep_rows = sweep(scene, args.sweep_trials, out, args.workers, args.scheduler, args.scene)
        sweep_columns = ["lambda", "segment_length_mm", "success_rate_pct", "median_time_s", "p95_time_s"]
        print(markdown_table(sweep_rows, sweep_columns))
        written.append(f"sweep_bias_length{x}.csv/.png")
        sections.append(("Goal bias and segment length", SWEEP_TEXT.format(trials=args.sweep_trials) + "\n\n" + markdown_table(sweep_rows, sweep_columns)))
        shown.append(out / f"sweep_bias_length{x}.png")
    if args.figures:
        figures(scene, out, args.scene)
        written += [f"fig3_paths{x}.png", f"fig4_tree{x}.png"]
        shown += [out / f"fig3_paths{x}.png", out / f"fig4_tree{x}.png"]
    page = write_results_page(
        f"table1{x}", f"Table 1: planning on {SCENE_TITLES[args.scene]}", sections,
        intro=INTRO.format(trials=args.trials, scene=SCENE_TITLES[args.scene]),
        command=study_command("table1", argv), seeds=f"study seed {STUDY_SEED} (sweep {STUDY_SEED + 1}); figures seed 3",
        wall_seconds=time.perf_counter() - started, figures=shown, pages_dir=args.pages,
    )
    print(f"wrote {out}/" + ", ".join(written) + f"; results page {page}")
    return 0


INTRO = (
    "The paper's Table 1 rows (κmax, goal bias λ), {trials} random targets per row drawn from the target region of "
    "{scene}; the paper's Alg. 1 as printed (our implementation: L = 20 mm, 5000 samples) and needle-opt's default RRT "
    "see the same targets and seeds. Times are wall seconds per plan on one core, measured inside each worker "
    "(the paper: Matlab on a Core 2). Every needle-opt success is verified independently."
)
TABLE1_TEXT = (
    "Averages over successful runs, as in the paper; `avg_tree_nodes` is the paper's \"iterations\"; medians and 95th "
    "percentiles over all trials. The paper's rows 4 and 5 have the same parameters. From a fixed heading, a straight "
    "step towards a random sample satisfies eq. (1) only inside a cone of half-angle asin(κmax·L/2), so Alg. 1 as printed "
    "rejects almost every sample; needle-opt's RRT leaves the heading at the target free and connects every new node to "
    "the entry zone with one feasible arc."
)
SWEEP_TEXT = (
    "needle-opt's RRT at κmax = 1/25 mm⁻¹, {trials} trials per cell, at most 3000 samples: success and time against the "
    "goal bias λ and the segment length L. λ = 1 (pure greedy) shows the local minimum the paper describes."
)


def build_parser(prog=None) -> argparse.ArgumentParser:
    """The study's options; ``--trials`` also sizes the sweep unless ``--sweep-trials`` is given."""
    parser = study_parser(prog, __doc__)
    parser.add_argument("--scene", default="dbs", help=f"one of {', '.join(SCENES)}: dbs (the embedded scene, default) or mni (the MNI-template brain, left STN)")
    parser.add_argument("--trials", type=at_least(1), default=20, help="trials per row (default 20, as the paper)")
    parser.add_argument("--sweep-trials", type=at_least(0), default=None, help="trials per cell of the bias/length sweep (default: --trials; 0 skips it)")
    parser.add_argument("--no-figures", dest="figures", action="store_false", help="skip fig3_paths / fig4_tree")
    parser.add_argument("--workers", type=at_least(1), default=None, help="processes (default: all cores)")
    parser.add_argument("--scheduler", default=None, help="'local' or a Dask scheduler address")
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    add_page_option(parser)
    return parser


def parse_args(argv=None, prog=None) -> argparse.Namespace:
    """The study's options, checked."""
    args = build_parser(prog).parse_args(argv)
    check_scene(args.scene)  # here, not as argparse choices: a bad name is one line (exit 2)
    if args.sweep_trials is None:
        args.sweep_trials = args.trials
    return args


if __name__ == "__main__":
    run_script(main)
