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

Run: ``python studies/table2_lookahead.py [--trials 20] [--out results]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import markdown_table, out_dir, progress, write_csv  # noqa: E402

from mpc import LookAheadController  # noqa: E402
from needle_opt import dbs_scene  # noqa: E402
from needle_opt.reference_paths import dbs_path  # noqa: E402
from needle_opt.sim import SimConfig, simulate  # noqa: E402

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


def trial_seed(path: str, index: int) -> np.random.Generator:
    """Seed of trial ``index`` on ``path``: the same for every L and controller (paired comparison)."""
    return np.random.default_rng([STUDY_SEED, ord(path), index])


def run(trials: int) -> tuple[list[dict], dict]:
    scene, config = dbs_scene(), SimConfig()
    rows, examples = [], {}
    cells = [(c, p, L) for c in CONTROLLERS for p in ("A", "B") for L in LOOKAHEADS]
    for controller_name, path_name, lookahead in progress(cells, len(cells), "table 2"):
        path = dbs_path(path_name)
        controller = LookAheadController(lookahead=lookahead, **CONTROLLERS[controller_name])
        for index in range(trials):
            trial = simulate(scene, path, controller, config, rng=trial_seed(path_name, index))
            rows.append({"controller": controller_name, "path": path_name, "lookahead_mm": lookahead, "trial": index, **trial.metrics.as_dict()})
            if index == 0 and path_name == "A" and controller_name == "needle-opt":
                examples[lookahead] = trial
    return rows, examples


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

    from needle_opt.plotting import plot_scene, plot_trial, plot_tracking_error, set_equal_3d

    for lookahead, file, title in ((0.0, "fig6_lookdown.png", "L = 0 (look-down)"), (6.0, "fig7_lookahead.png", "L = 6 mm (look-ahead)")):
        trial = examples[lookahead]
        m = trial.metrics
        fig = plt.figure(figsize=(13, 5.8))
        ax = fig.add_subplot(1, 2, 1, projection="3d")
        plot_scene(ax, scene, legend=False, alpha=0.12)
        handles = plot_trial(ax, trial)
        lo = trial.trace.min(axis=0) - 6.0
        hi = trial.trace.max(axis=0) + 6.0
        set_equal_3d(ax, lo, hi)
        ax.view_init(elev=18, azim=-70)
        ax.legend(handles=handles, loc="upper left", fontsize=8)
        ax.set_title("path A: planned, true and estimated tip", fontsize=10)
        ax2 = fig.add_subplot(1, 2, 2)
        plot_tracking_error(ax2, trial)
        ax2.legend(fontsize=8)
        ax2.set_title(
            f"mean true error {m.mean_error:.2f} mm, estimated {m.mean_error_estimated:.2f} mm, final {m.final_error:.2f} mm",
            fontsize=10,
        )
        fig.suptitle(f"Path following with the look-ahead controller, {title}; σ = 1 mm imaging, EKF", fontsize=12)
        fig.tight_layout()
        fig.savefig(out / file, dpi=130)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for lookahead in LOOKAHEADS:
        plot_tracking_error(ax, examples[lookahead], label=f"L = {lookahead:g}")
    ax.set_title("Path A, trial 0 (same noise for every L): distance to the plan along the insertion", fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "table2_error_along_depth.png", dpi=130)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), sharey=True)
    width = 0.27
    x = np.arange(len(LOOKAHEADS))
    for ax, path_name in zip(axes, ("A", "B")):
        series = [("paper", [PAPER[(path_name, L)][0] for L in LOOKAHEADS], "0.6")]
        for name, color in zip(CONTROLLERS, ("tab:blue", "tab:orange")):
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
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "table2_summary.png", dpi=130)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--out", default="results")
    args = parser.parse_args()
    out = out_dir(args.out)
    start = time.perf_counter()
    rows, examples = run(args.trials)
    write_csv(out / "table2.csv", rows)
    table = summary_rows(rows)
    text = "# Table 2: path following at various look-ahead distances\n\n" + markdown_table(table)
    text += f"\n{args.trials} trials per cell, σ = 1 mm, κmax = 1/25, literal duty-cycled plant; paired seeds across L.\n"
    (out / "table2.md").write_text(text)
    figures(dbs_scene(), rows, examples, out)
    print(text)
    print(f"wrote {out}/table2.csv, table2.md, fig6_lookdown.png, fig7_lookahead.png, table2_error_along_depth.png, table2_summary.png")
    print(f"study time {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
