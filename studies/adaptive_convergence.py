"""How fast the needle-learning filter finds the needle: curvature-scale and roll-bias estimates
(of the learning member of the :class:`~needle_opt.estimation.NeedleModelBank` that
``SimConfig(adaptive=True)`` runs) along the insertion, in the closed loop (MPC, paths A and B, σ = 1 mm imaging, literal duty-cycled
plant).

Conditions (the true needle): κmax −20 %, κmax +20 %, 30° torsional lag, and a tissue boundary
(curvature scale 1.0, then 0.8 from half the path length on), the boundary twice: with the default
random walk of the scale (``AdaptiveOptions.scale_noise``) and with a slower one (0.01/√mm), to
show what the walk buys, and the lag twice: with the default prior of the lag
(``AdaptiveOptions.initial_lag_sigma``) and with a wider one (0.35 rad). The
conditions ending in ", grid" run the curvature-scale bank instead
(``AdaptiveOptions(model_selection="grid")``, :class:`~needle_opt.estimation.CurvatureScaleBank`):
its estimate is the posterior mean of the scale over its grid, and it is what the controllers get. Per trial the *convergence depth*
is the insertion after which the scale estimate stays within ±0.1 (and ±0.05) of the truth (for
the boundary: after the boundary, of the new scale), and for the lag after which the roll-bias
estimate stays within 0.1 rad (5.7°) of the true one.

The table also says in how many trials the model bank's switch engaged the learning model for the
controllers, and after how many mm (the filter learns in every trial either way).

Writes ``OUT/adaptive_convergence.md`` (medians and 90th percentiles, mm),
``OUT/adaptive_convergence.png`` (or ``--figure``) and the results page ``docs/results/convergence.md``
(``--pages``).

Run: ``needle-opt study convergence [--trials 10] [--out results]``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from studies._common import add_page_option, run_script, study_command, write_results_page, markdown_table, out_dir, at_least, study_parser

CONDITIONS = ("kmax-20%", "kmax+20%", "lag-30deg", "lag-30deg, prior 0.35", "boundary 1.0->0.8", "boundary, walk 0.01",
              "kmax-20%, grid", "kmax+20%, grid", "boundary 1.0->0.8, grid")
GRID = ", grid"  # the curvature-scale bank (model_selection="grid") instead of the model bank
SLOW_WALK = 0.01  # a random walk of the scale too slow for a tissue boundary, 1/sqrt(mm)
WIDE_LAG_PRIOR = 0.35  # a wider prior sigma of the lag than the default (rad)
STUDY_SEED = 17
SCALE_TOLERANCES = (0.1, 0.05)
ROLL_TOLERANCE = 0.1


class RecordingEstimator:
    """Wraps an estimator and records the needle parameters after every measurement update."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.rows: list[tuple[float, float, float, float, float]] = []

    def reset(self, entry_pose):
        self.rows = []
        return self.inner.reset(entry_pose)

    def predict(self, command):
        return self.inner.predict(command)

    def update(self, measurement):
        estimate = self.inner.update(measurement)
        self.last_update = self.inner.last_update
        engaged = float(getattr(self.inner, "engaged", True))  # the model bank's switch (a lone filter: always)
        self.rows.append((estimate.curvature_scale, estimate.curvature_scale_sigma, estimate.roll_offset, estimate.torsional_lag, estimate.torsional_lag_sigma, engaged))
        return estimate


def plant_options(condition: str, length: float):
    from needle_opt.loop.plant import PlantOptions

    condition = condition.removesuffix(GRID)
    return {
        "kmax-20%": PlantOptions(curvature_scale=0.8),
        "kmax+20%": PlantOptions(curvature_scale=1.2),
        "lag-30deg": PlantOptions(torsional_lag=math.radians(30.0)),
        "lag-30deg, prior 0.35": PlantOptions(torsional_lag=math.radians(30.0)),
        "boundary 1.0->0.8": PlantOptions(boundary_depth=0.5 * length, boundary_scale=0.8),
        "boundary, walk 0.01": PlantOptions(boundary_depth=0.5 * length, boundary_scale=0.8),
    }[condition]


def true_scale(condition: str, inserted: np.ndarray, length: float) -> np.ndarray:
    condition = condition.removesuffix(GRID)
    if condition == "kmax-20%":
        return np.full(inserted.shape, 0.8)
    if condition == "kmax+20%":
        return np.full(inserted.shape, 1.2)
    if condition.startswith("boundary"):
        return np.where(inserted < 0.5 * length, 1.0, 0.8)
    return np.ones(inserted.shape)


def settled_after(inserted: np.ndarray, ok: np.ndarray, start: float = 0.0) -> float:
    """Insertion (mm, from ``start``) after which ``ok`` holds to the end; NaN if it never does."""
    keep = inserted >= start
    inserted, ok = inserted[keep], ok[keep]
    if not ok[-1]:
        return math.nan
    bad = np.flatnonzero(~ok)
    return float(inserted[bad[-1] + 1] - start) if bad.size else 0.0


def run(trials: int):
    from mpc import RecedingHorizonController
    from needle_opt import dbs_scene
    from needle_opt.estimation import NeedleModelBank
    from needle_opt.estimation import CurvatureScaleBank
    from dataclasses import replace

    from needle_opt.reference_paths import dbs_plan
    from needle_opt.loop.simulate import SimConfig, simulate

    controller = RecedingHorizonController(scene=dbs_scene())
    runs = {c: [] for c in CONDITIONS}
    for condition in CONDITIONS:
        for k, name in enumerate(("A", "B")):
            plan = dbs_plan(name)
            config = SimConfig(plant=plant_options(condition, plan.length), adaptive=True)
            if condition == "boundary, walk 0.01":
                config = replace(config, needle_filter=replace(config.needle_filter, scale_noise=SLOW_WALK))
            elif condition == "lag-30deg, prior 0.35":
                config = replace(config, needle_filter=replace(config.needle_filter, initial_lag_sigma=WIDE_LAG_PRIOR))
            elif condition.endswith(GRID):
                config = replace(config, needle_filter=replace(config.needle_filter, model_selection="grid"))
            bank = CurvatureScaleBank if condition.endswith(GRID) else NeedleModelBank  # what adaptive=True runs
            for t in range(trials):
                estimator = RecordingEstimator(bank(plan.needle, config.needle_filter_options()))
                trial = simulate(None, plan, controller, config, rng=np.random.default_rng([STUDY_SEED, k, t]), estimator=estimator)
                rows = np.array(estimator.rows)
                inserted = trial.inserted[: len(rows)]
                runs[condition].append({"inserted": inserted, "rows": rows, "length": plan.length, "final_error": trial.metrics.final_error})
    return runs


def convergence(runs) -> list[dict]:
    table = []
    for condition, members in runs.items():
        criteria = [("roll bias within 0.1 rad", None)] if condition.startswith("lag") else [(f"scale within ±{tol:g}", tol) for tol in SCALE_TOLERANCES]
        for what, tol in criteria:
            depths = []
            for r in members:
                inserted, rows, length = r["inserted"], r["rows"], r["length"]
                if tol is None:
                    # after the first spin the tip trails the base by the whole lag: roll bias = -lag
                    ok = np.abs(rows[:, 2] + math.radians(30.0)) <= ROLL_TOLERANCE
                    depths.append(settled_after(inserted, ok))
                else:
                    ok = np.abs(rows[:, 0] - true_scale(condition, inserted, length)) <= tol
                    depths.append(settled_after(inserted, ok, 0.5 * length if condition.startswith("boundary") else 0.0))
            depths = np.array(depths)
            settled = depths[np.isfinite(depths)]
            engaged = [settled_after(r["inserted"], r["rows"][:, 5] > 0.5) for r in members]  # latched: from then on
            engaged = np.array([e for e in engaged if np.isfinite(e)])
            table.append({
                "condition": condition,
                "criterion": what + (" (after the boundary)" if condition.startswith("boundary") else ""),
                "settled by the end": f"{settled.size}/{len(depths)}",
                "median (mm)": f"{np.median(settled):.1f}" if settled.size else "n/a",
                "90th pct (mm)": f"{np.percentile(settled, 90):.1f}" if settled.size else "n/a",
                "final error (mm)": f"{np.mean([r['final_error'] for r in members]):.2f}",
                "switch engaged (median mm)": f"{engaged.size}/{len(members)}" + (f" ({np.median(engaged):.0f})" if engaged.size else ""),
            })
    return table


def figure(runs, file: Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(19, 5.0))
    grid = np.arange(0.0, 71.0, 1.0)
    colors = {"kmax-20%": "tab:blue", "kmax+20%": "tab:red", "boundary 1.0->0.8": "tab:green", "boundary, walk 0.01": "tab:olive", "lag-30deg": "tab:purple"}
    for ax, conditions, title in (
        (axes[0], ("kmax-20%", "kmax+20%", "boundary 1.0->0.8", "boundary, walk 0.01"), "learning filter (model bank): scale ± filter σ, truth dashed"),
        (axes[1], ("kmax-20%" + GRID, "kmax+20%" + GRID, "boundary 1.0->0.8" + GRID), "curvature-scale bank (grid): posterior mean ± σ, truth dashed"),
    ):
        _scale_panel(ax, runs, grid, colors, conditions, title)
    ax = axes[2]
    for condition, color, style in (("lag-30deg", colors["lag-30deg"], "-"), ("lag-30deg, prior 0.35", "tab:pink", ":")):
        curves = np.array([np.interp(grid, r["inserted"], np.degrees(r["rows"][:, 2]), right=np.nan) for r in runs[condition]])
        lags = np.array([np.interp(grid, r["inserted"], np.degrees(r["rows"][:, 3]), right=np.nan) for r in runs[condition]])
        prior = "default prior" if condition == "lag-30deg" else "prior σ 0.35 rad"
        if style == "-":
            for c in curves:
                ax.plot(grid, c, color=color, lw=0.6, alpha=0.3)
        ax.plot(grid, np.nanmean(curves, axis=0), color=color, lw=2, ls=style, label=f"roll-bias estimate, {prior} (mean of {len(curves)}{'; thin: trials' if style == '-' else ''})")
        ax.plot(grid, np.nanmean(lags, axis=0), color="tab:gray", lw=1.5, ls=style, label=f"lag estimate, {prior} (mean)")
    ax.axhline(-30.0, color="black", ls="--", lw=1, label="truth after the first spin (−30°)")
    ax.set_xlabel("inserted length (mm)")
    ax.set_ylabel("degrees")
    ax.set_title("30° torsional lag: roll bias of the bevel (tip − base angle)", fontsize=10)
    ax.set_ylim(-55.0, 32.0)  # room for the legend below the curves
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.suptitle("Learning the needle in the closed loop (MPC, paths A and B, σ = 1 mm imaging)", fontsize=11)
    fig.tight_layout()
    file.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(file, dpi=130)
    plt.close(fig)


def _scale_panel(ax, runs, grid, colors, conditions, title) -> None:
    for condition in conditions:
        base = condition.removesuffix(GRID)
        curves = np.array([np.interp(grid, r["inserted"], r["rows"][:, 0], right=np.nan) for r in runs[condition]])
        sigmas = np.array([np.interp(grid, r["inserted"], r["rows"][:, 1], right=np.nan) for r in runs[condition]])
        mean = np.nanmean(curves, axis=0)
        style = ":" if base == "boundary, walk 0.01" else "-"
        ax.plot(grid, mean, color=colors[base], lw=2, ls=style, label=f"{base}: estimate (mean of {len(curves)})")
        if style == ":":
            continue  # the same truth as the boundary above; its band would hide the others
        ax.fill_between(grid, mean - np.nanmean(sigmas, axis=0), mean + np.nanmean(sigmas, axis=0), color=colors[base], alpha=0.15)
        truth = true_scale(condition, grid, float(np.mean([r["length"] for r in runs[condition]])))
        ax.plot(grid, truth, color=colors[base], ls="--", lw=1)
    ax.set_xlabel("inserted length (mm)")
    ax.set_ylabel("curvature scale (true / nominal κmax)")
    ax.set_ylim(0.55, 1.45)  # the same axis on both scale panels
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


def build_parser(prog=None) -> argparse.ArgumentParser:
    """The study's options."""
    parser = study_parser(prog, __doc__)
    parser.add_argument("--trials", type=at_least(1), default=10, help="trials per path and condition (default: %(default)s)")
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    parser.add_argument("--figure", default=None, help="figure file (PNG; default: OUT/adaptive_convergence.png)")
    add_page_option(parser)
    return parser


INTRO = (
    "How fast the needle-learning filter (the learning member of the model bank that `SimConfig(adaptive=True)` runs) "
    "and the curvature-scale bank (conditions ending in \", grid\") find the needle: in the closed loop (MPC, paths A and B, "
    "σ = 1 mm imaging, literal duty-cycled plant), {trials} trials per path and condition. The *convergence depth* is the "
    "insertion after which the scale estimate stays within ±0.1 (and ±0.05) of the truth (for the boundary: after the "
    "boundary, of the new scale), and for the lag after which the roll-bias estimate stays within 0.1 rad (5.7°) of the "
    "true one. Medians and 90th percentiles, mm. \"engaged\" says in how many trials the bank's switch handed the "
    "learning model to the controllers, and after how many mm."
)


def main(argv=None, prog=None) -> None:
    import time

    started = time.perf_counter()
    args = build_parser(prog).parse_args(argv)
    out = out_dir(args.out)
    figure_file = Path(args.figure) if args.figure else out / "adaptive_convergence.png"
    runs = run(args.trials)
    rows = convergence(runs)
    table = markdown_table(rows)
    # the headline: the first (the looser) criterion of each condition
    first = [r for i, r in enumerate(rows) if i == 0 or r["condition"] != rows[i - 1]["condition"]]
    (out / "adaptive_convergence.md").write_text(table + "\n")
    figure(runs, figure_file)
    page = write_results_page(
        "convergence", "Learning the needle: how fast the estimates converge",
        [("Summary", markdown_table(first)), ("Every criterion", table)],
        intro=INTRO.format(trials=args.trials), command=study_command("convergence", argv),
        seeds=f"study seed {STUDY_SEED}", wall_seconds=time.perf_counter() - started, figures=[figure_file], pages_dir=args.pages,
    )
    print(table)
    print(f"figure: {figure_file}; results page {page}")


if __name__ == "__main__":
    run_script(main)
