"""Reproduce the paper's Table 2: look-ahead path following on paths A and B in the DBS scene.

Paths A and B are the shipped reference paths (``needle_opt.reference_paths``: planned and smoothed
with fixed seeds). For each look-ahead L ∈ {0, 3, 6, 9} mm, ``--trials`` closed-loop insertions with
σ = 1 mm tip imaging, an EKF, κmax = 1/25, the literal duty-cycled plant and a seeded entry
deviation (1 mm per axis, 0.05 rad heading and roll). Every L sees the same seeds. Two
controllers:

* ``needle-opt``: :class:`mpc.LookAheadController` with its defaults (curvature feed-forward);
* ``Alg. 2 literal``: the same gains without feed-forward (``feedforward=False``).

Writes to ``--out`` (default results/): ``table2.csv`` (one row per trial), ``table2.md`` (mean ± sd
beside the paper's numbers), ``fig6_lookdown.png`` / ``fig7_lookahead.png`` (true, estimated and
planned trajectories, like the paper's Figs. 6–7), ``table2_error_along_depth.png`` and
``table2_summary.png``.

Runs on :func:`needle_opt.experiments.runner.run_experiment` (parallel, resumable: ``OUT/table2.jsonl``).

Also writes the results page ``docs/results/table2.md`` (``--pages``).

Run: ``needle-opt study table2 [--trials 20] [--workers N] [--out results]``.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

import numpy as np

from studies._common import add_page_option, markdown_table, out_dir, run_script, study_command, write_csv, write_results_page, at_least, study_parser

LOOKAHEADS = (0.0, 3.0, 6.0, 9.0)
#: The paper's Table 2: (path, L) -> ((true mean, sd), (estimated mean, sd), (final mean, sd)), mm.
PAPER = {
    ("A", 0.0): ((2.9, 0.9), (2.6, 0.5), (2.0, 0.7)),
    ("A", 3.0): ((1.8, 0.7), (1.4, 0.4), (1.1, 0.9)),
    ("A", 6.0): ((1.7, 0.6), (1.5, 0.3), (1.0, 0.8)),
    ("A", 9.0): ((2.5, 0.5), (2.1, 0.4), (1.7, 0.9)),
    ("B", 0.0): ((3.2, 0.6), (2.8, 0.5), (2.5, 0.8)),
    ("B", 3.0): ((1.9, 0.8), (1.2, 0.3), (2.2, 1.1)),
    ("B", 6.0): ((1.6, 0.8), (1.0, 0.3), (1.8, 1.0)),
    ("B", 9.0): ((2.0, 0.8), (1.4, 0.4), (2.1, 0.9)),
}
CONTROLLERS = {"needle-opt": {}, "Alg. 2 literal": {"feedforward": False}}
STUDY_SEED = 2


@functools.lru_cache(maxsize=None)
def _setup(path_name: str):
    from needle_opt.reference_paths import dbs_plan

    plan = dbs_plan(path_name)
    return plan.scene, plan


def make_trial(condition: dict, rng: np.random.Generator):
    """The closed-loop trial of one Table 2 cell (controller variant, path, look-ahead)."""
    from mpc import LookAheadController
    from needle_opt.loop.simulate import SimConfig, simulate

    _, plan = _setup(condition["path"])
    controller = LookAheadController(lookahead=condition["lookahead_mm"], **CONTROLLERS[condition["controller"]])
    return simulate(None, plan, controller, SimConfig(adaptive=False), rng=rng)  # the paper's loop: the plain EKF


def run_trial(condition: dict, rng: np.random.Generator) -> dict:
    return make_trial(condition, rng).metrics.as_dict()


def conditions() -> list[dict]:
    return [{"controller": c, "path": p, "lookahead_mm": L} for c in CONTROLLERS for p in ("A", "B") for L in LOOKAHEADS]


def run(trials: int, out: Path, workers=None, scheduler=None) -> tuple[list[dict], dict]:
    """All Table 2 trials (paired seeds per path: every L and controller sees the same noise)."""
    from needle_opt.experiments.runner import run_experiment, trial_specs

    grid = conditions()
    rows = run_experiment(
        run_trial, grid, trials=trials, seed=STUDY_SEED, results=out / "table2.jsonl", pair_by=["path"],
        workers=workers, scheduler=scheduler, description="table 2",
    )
    examples = {}
    for spec in trial_specs(grid, trials, STUDY_SEED, pair_by=["path"]):
        c = spec.condition
        if spec.trial == 0 and c["path"] == "A" and c["controller"] == "needle-opt":
            examples[c["lookahead_mm"]] = make_trial(c, spec.generator())  # re-run exactly trial 0
    return [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows], examples


def _stat(values) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values, ddof=1):.2f}" if len(values) > 1 else f"{np.mean(values):.2f}"


def summary_rows(rows: list[dict]) -> list[dict]:
    table = []
    for path_name in ("A", "B"):
        for lookahead in LOOKAHEADS:
            paper = PAPER[(path_name, lookahead)]
            line = {"path": path_name, "L (mm)": f"{lookahead:g}"}
            line["paper: true / est. / final (mm)"] = " / ".join(f"{m:.1f} ± {s:.1f}" for m, s in paper)
            for name in CONTROLLERS:
                cell = [r for r in rows if r["controller"] == name and r["path"] == path_name and r["lookahead_mm"] == lookahead]
                line[f"{name}: true"] = _stat([r["mean_error"] for r in cell])
                line[f"{name}: est."] = _stat([r["mean_error_estimated"] for r in cell])
                line[f"{name}: final"] = _stat([r["final_error"] for r in cell])
                line[f"{name}: reached"] = f"{sum(r['reached'] for r in cell)}/{len(cell)}"
            line["collisions"] = sum(r["collided"] for r in rows if r["path"] == path_name and r["lookahead_mm"] == lookahead)
            table.append(line)
    return table


def figures(scene, rows, examples, out: Path) -> None:
    import matplotlib.pyplot as plt

    from needle_opt.app.colors import controller_color
    from needle_opt.app.plotting import SLIDE, legend_outside, plot_tracking_error, trial_figure

    for lookahead, file, title in ((0.0, "fig6_lookdown.png", "L = 0 (look-down)"), (6.0, "fig7_lookahead.png", "L = 6 mm (look-ahead)")):
        fig = trial_figure(scene, [(f"path A, {title}", examples[lookahead])], f"Path following with the look-ahead controller, {title}; σ = 1 mm imaging, EKF")
        fig.savefig(out / file, dpi=130)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(SLIDE[0], SLIDE[1] * 0.6))
    handles = []
    shades = plt.get_cmap("viridis")(np.linspace(0.0, 0.85, len(LOOKAHEADS)))
    for lookahead, color in zip(LOOKAHEADS, shades):
        handles += plot_tracking_error(ax, examples[lookahead], label=f"L = {lookahead:g} mm", color=color)
    ax.set_title("Path A, trial 0 (same noise for every L): distance to the plan along the insertion (solid true, dotted estimated)", fontsize=11)
    legend_outside(fig, handles, right=0.8)
    fig.savefig(out / "table2_error_along_depth.png", dpi=130)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(SLIDE[0], SLIDE[1] * 0.65), sharey=True)
    width = 0.27
    x = np.arange(len(LOOKAHEADS))
    for ax, path_name in zip(axes, ("A", "B")):
        series = [("paper", [PAPER[(path_name, L)][0] for L in LOOKAHEADS], controller_color("paper"))]
        for name in CONTROLLERS:
            color = controller_color(name)
            values = []
            for L in LOOKAHEADS:
                cell = [r["mean_error"] for r in rows if r["controller"] == name and r["path"] == path_name and r["lookahead_mm"] == L]
                values.append((float(np.mean(cell)), float(np.std(cell, ddof=1)) if len(cell) > 1 else 0.0))
            series.append((name, values, color))
        for k, (name, values, color) in enumerate(series):
            ax.bar(x + (k - 1) * width, [v[0] for v in values], width, yerr=[v[1] for v in values], color=color, label=name, capsize=3)
        ax.set_xticks(x, [f"L = {L:g}" for L in LOOKAHEADS])
        ax.set_title(f"path {path_name}: mean true tracking error (mean ± sd)", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("mm")
    legend_outside(fig, axes[0].get_legend_handles_labels()[0], right=0.86)
    fig.savefig(out / "table2_summary.png", dpi=130)
    plt.close(fig)


def build_parser(prog=None) -> argparse.ArgumentParser:
    """The study's options."""
    parser = study_parser(prog, __doc__)
    parser.add_argument("--trials", type=at_least(1), default=20, help="trials per cell (default 20, as the paper)")
    parser.add_argument("--workers", type=at_least(1), default=None, help="processes (default: all cores)")
    parser.add_argument("--scheduler", default=None, help="'local' or a Dask scheduler address")
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    add_page_option(parser)
    return parser


FIGURES = ("fig6_lookdown.png", "fig7_lookahead.png", "table2_error_along_depth.png", "table2_summary.png")
INTRO = (
    "Paths A and B are the shipped reference paths (below and above the caudate head). {trials} trials per row, "
    "σ = 1 mm imaging, κmax = 1/25 mm⁻¹, the literal duty-cycled needle, an entry deviation of 1 mm per axis and "
    "0.05 rad, and the same seeds for every L. Columns are mean ± sd in mm: the true and EKF-estimated distance to the "
    "path averaged along the insertion, and the final distance to the target. `needle-opt` is "
    "`mpc.LookAheadController` with its defaults (curvature feed-forward); `Alg. 2 literal` the same gains without "
    "feed-forward. The loop is the paper's: the plain EKF (`SimConfig(adaptive=False)`)."
)


def main(argv=None, prog=None) -> None:
    args = build_parser(prog).parse_args(argv)
    out = out_dir(args.out)
    start = time.perf_counter()
    rows, examples = run(args.trials, out, args.workers, args.scheduler)
    write_csv(out / "table2.csv", rows)
    table = summary_rows(rows)
    text = "# Table 2: path following at various look-ahead distances\n\n" + markdown_table(table)
    text += f"\n{args.trials} trials per cell, σ = 1 mm, κmax = 1/25, literal duty-cycled plant; paired seeds across L.\n"
    (out / "table2.md").write_text(text)
    from needle_opt import dbs_scene

    figures(dbs_scene(), rows, examples, out)
    page = write_results_page(
        "table2", "Table 2: look-ahead path following", [("Table 2", markdown_table(table))],
        intro=INTRO.format(trials=args.trials), command=study_command("table2", argv),
        seeds=f"study seed {STUDY_SEED}; trial seeds paired by path across L and controller",
        wall_seconds=time.perf_counter() - start, figures=[out / f for f in FIGURES], pages_dir=args.pages,
    )
    print(text)
    print(f"wrote {out}/table2.csv, table2.md, " + ", ".join(FIGURES) + f"; results page {page}")
    print(f"study time {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    run_script(main)
