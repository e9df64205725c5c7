"""Plan, smooth and steer in a real brain: the MNI-template DBS scene.

For each seed: draw an STN target from the scene's target region, plan with the RRT, smooth the
seed with the CasADi smoother (distances from the label maps' B-spline interpolants), verify both
plans independently against the exact voxel distance (minus its stated bound) and the certified
swept check, then run the closed loop with the look-ahead controller and the MPC on the smoothed
plan (the RRT plan when smoothing failed). Ventricle clearance is measured on the *true* needle
trajectory. Writes ``OUT/mni_scene.csv``, ``OUT/mni_scene.md`` and resumes from
``OUT/mni_scene.jsonl``, draws the segmentation with a smoothed plan (``OUT/mni_segmentation.png``) and
writes the results page ``docs/results/mni.md`` (``--pages``). Needs the ``anatomy`` extra.

Run: ``needle-opt study mni [--side left] [--trials 40] [--workers 2] [--out results]``.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from studies._common import add_page_option, markdown_table, out_dir, run_script, study_command, write_csv, write_results_page, at_least, study_parser

from mpc import LookAheadController, RecedingHorizonController
from needle_opt import Needle, SimConfig, simulate, smooth
from needle_opt.app.units import with_units
from needle_opt.experiments.runner import run_experiment
from needle_opt.world.scenes import mni_dbs_scene
from needle_opt.world.verify import verify
from rrt import RRTOptions, RRTPlanner

STUDY_SEED = 15
VENTRICLES = ("lateral ventricles", "third ventricle")


@functools.lru_cache(maxsize=None)
def _scene(side: str):
    return mni_dbs_scene(side)


def ventricle_clearance(scene, points: np.ndarray, needle: Needle) -> float:
    """Smallest needle-surface clearance (mm) to the ventricles, with the label-map bound subtracted."""
    values = [o.distance(points).min() - o.distance_error for o in scene.obstacles if o.name in VENTRICLES]
    return float(min(values)) - needle.radius


def mni_trial(condition: dict, rng: np.random.Generator) -> dict:
    """One seed: target, RRT, smoothing, verification, and both controllers in the closed loop."""
    scene = _scene(condition["side"])
    needle = Needle()
    scene = scene.with_target(scene.sample_target(rng))
    row: dict = {}
    start = time.perf_counter()
    planned = RRTPlanner(scene, needle, RRTOptions(time_limit=60.0)).plan(rng)
    row["rrt_seconds"] = time.perf_counter() - start
    row["rrt_success"] = bool(planned.success)
    row["rrt_verified"] = bool(planned.success and verify(planned.plan, margin=1.0).ok)
    if not planned.success:
        return row
    row["rrt_ventricle_clearance_mm"] = ventricle_clearance(scene, planned.plan.path(0.1).positions, needle)
    start = time.perf_counter()
    smoothed = smooth(planned.plan)
    row["smooth_seconds"] = time.perf_counter() - start
    row["smooth_success"] = bool(smoothed.success)
    check = verify(smoothed.plan, margin=1.0) if smoothed.success else None
    row["smooth_verified"] = bool(check is not None and check.ok)
    row["smooth_min_clearance_mm"] = float(check.min_clearance) if check is not None else float("nan")
    plan = smoothed.plan if smoothed.success else planned.plan
    row["plan_ventricle_clearance_mm"] = ventricle_clearance(scene, plan.path(0.1).positions, needle)
    for name, controller in (("lookahead", LookAheadController(lookahead=6.0)), ("mpc", RecedingHorizonController(scene=scene))):
        trial = simulate(None, plan, controller, SimConfig(), rng=np.random.default_rng(rng.integers(2**63)))
        m = trial.metrics
        row[f"{name}_mean_error_mm"] = m.mean_error
        row[f"{name}_final_error_mm"] = m.final_error
        row[f"{name}_reached"] = bool(m.reached)
        row[f"{name}_collided"] = bool(m.collided)
        row[f"{name}_ventricle_clearance_mm"] = ventricle_clearance(scene, trial.trace, needle)
        row[f"{name}_step_ms"] = 1000.0 * float(np.median(trial.controller_times))
    return row


def summarise(records: list[dict]) -> list[dict]:
    def rate(key):
        return 100.0 * sum(bool(r.get(key)) for r in records) / len(records)

    def med(key):
        values = [r[key] for r in records if key in r]
        return statistics.median(values) if values else float("nan")

    def mean(key):
        values = [r[key] for r in records if key in r]
        return statistics.fmean(values) if values else float("nan")

    planned = [r for r in records if r.get("rrt_success")]
    rows = [
        {"quantity": "trials", "value": len(records)},
        {"quantity": "RRT success %", "value": rate("rrt_success")},
        {"quantity": "RRT plans verified %", "value": 100.0 * sum(r["rrt_verified"] for r in planned) / max(1, len(planned))},
        {"quantity": "RRT time median s", "value": med("rrt_seconds")},
        {"quantity": "smoothing success % (of RRT successes)", "value": 100.0 * sum(r["smooth_success"] for r in planned) / max(1, len(planned))},
        {"quantity": "smoothed plans verified % (of smoothing successes)", "value": 100.0 * sum(r["smooth_verified"] for r in planned if r["smooth_success"]) / max(1, sum(r["smooth_success"] for r in planned))},
        {"quantity": "smoothing time median s", "value": med("smooth_seconds")},
        {"quantity": "plan ventricle clearance min mm", "value": min((r["plan_ventricle_clearance_mm"] for r in planned), default=float("nan"))},
    ]
    for name in ("lookahead", "mpc"):
        rows += [
            {"quantity": f"{name}: mean error mean mm", "value": mean(f"{name}_mean_error_mm")},
            {"quantity": f"{name}: final error mean mm", "value": mean(f"{name}_final_error_mm")},
            {"quantity": f"{name}: final error median mm", "value": med(f"{name}_final_error_mm")},
            {"quantity": f"{name}: reached %", "value": 100.0 * sum(r[f"{name}_reached"] for r in planned) / max(1, len(planned))},
            {"quantity": f"{name}: collisions (simulator judge)", "value": sum(r[f"{name}_collided"] for r in planned)},
            {"quantity": f"{name}: ventricle collisions", "value": sum(r[f"{name}_ventricle_clearance_mm"] < 0 for r in planned)},
            {"quantity": f"{name}: ventricle clearance min mm", "value": min((r[f"{name}_ventricle_clearance_mm"] for r in planned), default=float("nan"))},
            {"quantity": f"{name}: controller step median ms", "value": med(f"{name}_step_ms")},
        ]
    return rows


def headline(rows: list[dict]) -> list[dict]:
    """The closed-loop rows of :func:`summarise` side by side (look-ahead, MPC), after the plans' success."""
    value = {r["quantity"]: r["value"] for r in rows}

    def cell(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    out = [{"quantity": "RRT / smoothing success %", "look-ahead": f"{cell(value['RRT success %'])} / {cell(value['smoothing success % (of RRT successes)'])}", "MPC": ""}]
    for quantity in ("mean error mean mm", "final error median mm", "reached %", "collisions (simulator judge)", "ventricle clearance min mm", "controller step median ms"):
        out.append({"quantity": quantity, "look-ahead": cell(value[f"lookahead: {quantity}"]), "MPC": cell(value[f"mpc: {quantity}"])})
    return out


def write_figure(scene, plan, file: Path) -> None:
    """The segmentation on three slices (T1 background) with the plan's projection, entry zone and target."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch

    from needle_opt.world.scenes.mni import LABELS, mni_segmentation

    seg = mni_segmentation()
    colors = {1: "#d62728", 2: "#ff7f0e", 3: "#17becf", 4: "#000000"}
    cmap = ListedColormap([(0, 0, 0, 0)] + [(*matplotlib_rgb(colors[k]), 0.55 if k < 4 else 0.0) for k in (1, 2, 3, 4)])
    path = plan.path(0.5).positions
    zone, target = scene.entry_zone, scene.target
    lo, hi = scene.workspace.bounds()
    slices = [("axial", 2, 18.0, (0, 1)), ("coronal", 1, 0.0, (0, 2)), ("sagittal", 0, -17.0, (1, 2))]
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.6), constrained_layout=True)
    for ax, (title, axis, level, (a, b)) in zip(axes, slices):
        point = np.zeros(3)
        point[axis] = level
        index = seg.to_index(point)[axis]
        take = [slice(None)] * 3
        take[axis] = index
        t1 = seg.t1[tuple(take)]
        labels = seg.labels[tuple(take)]
        # voxel (i, j) of the slice sits at MNI coordinates affine @ index (axis-aligned template)
        extent_a = [seg.affine[a, 3] - 0.5, seg.affine[a, 3] + (t1.shape[0] - 0.5) * seg.affine[a, a]]
        extent_b = [seg.affine[b, 3] - 0.5, seg.affine[b, 3] + (t1.shape[1] - 0.5) * seg.affine[b, b]]
        extent = (*extent_a, *extent_b)
        ax.imshow(t1.T, origin="lower", cmap="gray", extent=extent, interpolation="nearest")
        ax.imshow(labels.T, origin="lower", cmap=cmap, vmin=0, vmax=4, extent=extent, interpolation="nearest")
        ax.plot(path[:, a], path[:, b], color="#2ca02c", lw=2.0)
        ax.add_patch(Circle((zone.center[a], zone.center[b]), zone.radius, fill=False, color="#2ca02c", lw=1.5, ls="--"))
        ax.plot(target[a], target[b], marker="*", color="yellow", ms=14, mec="black")
        ax.add_patch(plt.Rectangle((lo[a], lo[b]), hi[a] - lo[a], hi[b] - lo[b], fill=False, color="white", lw=0.8, ls=":"))
        names = "xyz"
        ax.set_xlabel(f"MNI {names[a]} (mm)")
        ax.set_ylabel(f"MNI {names[b]} (mm)")
        ax.set_title(f"{title} slice {names[axis]} = {level:g} mm (plan projected)")
        ax.set_aspect("equal")
    names = {v: k for k, v in LABELS.items()}
    handles = [Patch(color=colors[k], alpha=0.55, label=names[k]) for k in (1, 2, 3)]
    handles += [Line2D([], [], color="#2ca02c", lw=2, label="smoothed plan"), Line2D([], [], color="#2ca02c", ls="--", label="entry zone"),
                Line2D([], [], marker="*", color="yellow", mec="black", ls="", ms=12, label="target (STN)"), Line2D([], [], color="white", ls=":", label="workspace")]
    fig.legend(handles=handles, loc="outside lower center", ncol=7, facecolor="#dddddd")
    fig.suptitle(f"{scene.name}: ICBM152 2009a segmentation, black = outside brain (obstacle)")
    file.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(file, dpi=110)
    plt.close(fig)


def matplotlib_rgb(color: str) -> tuple[float, float, float]:
    from matplotlib.colors import to_rgb

    return to_rgb(color)


def figure_plan(side: str):
    """A smoothed plan to the scene's STN target (seed 0) for the figure."""
    scene = _scene(side)
    planned = RRTPlanner(scene, Needle(), RRTOptions(time_limit=60.0)).plan(np.random.default_rng(0))
    smoothed = smooth(planned.plan)
    return scene, (smoothed.plan if smoothed.success else planned.plan)


def build_parser(prog=None) -> argparse.ArgumentParser:
    """The study's options."""
    parser = study_parser(prog, __doc__)
    parser.add_argument("--side", choices=("left", "right"), default="left", help="hemisphere of the STN target (default: %(default)s)")
    parser.add_argument("--trials", type=at_least(1), default=40, help="seeds: random STN targets, each planned, smoothed and steered (default: %(default)s)")
    parser.add_argument("--workers", type=at_least(1), default=2, help="processes (default: %(default)s)")
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    parser.add_argument("--figure", default=None, help="segmentation figure with a smoothed plan (PNG; default: OUT/mni_segmentation.png)")
    parser.add_argument("--no-figure", dest="draw", action="store_false", help="skip the segmentation figure")
    add_page_option(parser)
    return parser


INTRO = (
    "The MNI-template DBS scene (`needle_opt.world.scenes.mni_dbs_scene`): {trials} seeds, random targets in a 4 mm box "
    "around the STN ({side}); κmax = 1/25 mm⁻¹, needle radius 0.5 mm, margin 1 mm. Each seed plans with the RRT, smooths "
    "the seed, verifies both plans against the exact voxel distance minus its 0.52 mm bound, and follows the smoothed plan "
    "with the look-ahead controller and the MPC. Ventricle clearance is the needle surface's along the *true* trajectory, "
    "the label maps' bound subtracted."
)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    started = time.perf_counter()
    args = build_parser(prog).parse_args(argv)
    out = out_dir(args.out)
    figure = Path(args.figure) if args.figure else out / "mni_segmentation.png"
    if args.draw:
        write_figure(*figure_plan(args.side), figure)
    _scene(args.side)  # build (or load) the scene once before the workers start
    records = run_experiment(
        mni_trial, [{"side": args.side}], trials=args.trials, seed=STUDY_SEED, results=out / "mni_scene.jsonl", workers=args.workers, description="MNI trials"
    )
    write_csv(out / "mni_scene.csv", [with_units({k: v for k, v in r.items() if not k.startswith("_")}) for r in records])
    summary = summarise(records)
    table = markdown_table(summary)
    (out / "mni_scene.md").write_text(f"# MNI DBS scene ({args.side}), {len(records)} seeds\n\n" + table)
    page = write_results_page(
        "mni" if args.side == "left" else f"mni_{args.side}", f"The MNI-template brain ({args.side} STN)",
        [("Summary", markdown_table(headline(summary))), ("Every quantity", table)],
        intro=INTRO.format(trials=args.trials, side=args.side), command=study_command("mni", argv),
        seeds=f"study seed {STUDY_SEED}; figure plan seed 0", wall_seconds=time.perf_counter() - started,
        figures=[figure] if args.draw else [], pages_dir=args.pages,
    )
    print(table)
    print(f"wrote {out}/mni_scene.csv, mni_scene.md; results page {page}")
    return 0


if __name__ == "__main__":
    run_script(main)
