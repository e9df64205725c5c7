"""The ``needle-opt`` command line. Owns all printing; bad input exits with code 2 and one line."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path as FilePath
from typing import Sequence

from .errors import InvalidInputError


def _figure_backend() -> None:
    import matplotlib

    matplotlib.use("Agg")  # files only: the CLI never opens windows


def _load(scene_file: str | None):
    from .scene import dbs_scene, load_scene

    return dbs_scene() if scene_file is None else load_scene(scene_file)


def _print_summary(scene) -> None:
    s = scene.summary()
    print(f"scene {s['name']!r}: {s['obstacles']} obstacles ({', '.join(s['obstacle_kinds'])})")
    for o in scene.obstacles:
        print(f"  - {o.name or o.kind} [{o.kind}]")
    print(f"entry zone: {scene.entry_zone.kind} at {scene.entry_center.round(2).tolist()} mm")
    print(f"target: {scene.target.round(2).tolist()} mm, clearance {s['target_clearance_mm']:.2f} mm")
    print(f"entry-to-target depth: {s['entry_to_target_mm']:.2f} mm")
    verdict = "blocked" if s["straight_line_clearance_mm"] < 0 else "free"
    print(
        f"straight line entry centre -> target: needle clearance {s['straight_line_clearance_mm']:.2f} mm "
        f"({verdict}; closest structure: {s['straight_line_blocked_by']})"
    )


def _write_scene_figure(scene, out: FilePath, title: str | None = None, paths=(), labels=()) -> FilePath:
    """Save :func:`~needle_opt.plotting.scene_figure` (scene plus optional paths) as a PNG."""
    _figure_backend()
    import matplotlib.pyplot as plt

    from .plotting import scene_figure

    out.parent.mkdir(parents=True, exist_ok=True)
    fig = scene_figure(scene, title=title, paths=paths, labels=labels)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def _plan(scene, args: argparse.Namespace):
    import numpy as np

    from rrt import RRTOptions, RRTPlanner

    options = RRTOptions(
        max_curvature=args.max_curvature,
        goal_bias=args.goal_bias,
        segment_length=args.segment_length,
        clearance_margin=args.margin,
        variant=args.variant,
        time_limit=args.time_limit,
    )
    return RRTPlanner(scene, options).plan(np.random.default_rng(args.seed)), options


def _print_plan(result, options) -> None:
    if not result.success:
        print(f"no plan: {result.message} ({result.seconds:.3f} s)")
        return
    v = result.verification
    print(
        f"plan: {len(result.triplets)} arcs, {v.length:.1f} mm, max curvature {v.max_curvature:.4f} 1/mm "
        f"(limit {options.max_curvature:.4f}), min needle clearance {v.min_clearance:.2f} mm, "
        f"found in {1e3 * result.seconds:.0f} ms after {result.iterations} samples; verified"
    )


def _write_plan_figure(scene, result, out: FilePath, title: str) -> FilePath:
    return _write_scene_figure(scene, out, title, paths=[result.path], labels=["RRT plan"])


def cmd_demo(args: argparse.Namespace) -> int:
    from .plan_io import write_plan_csv

    start = time.perf_counter()
    out = FilePath(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = _load(None)
    print("needle-opt demo on the embedded DBS scene (Kocher's point -> subthalamic nucleus)")
    _print_summary(scene)
    figure = _write_scene_figure(scene, out / "scene.png", "DBS scene: Kocher's point -> subthalamic nucleus")
    print(f"wrote {figure}")
    result, options = _plan(scene, _PLAN_DEFAULTS)
    _print_plan(result, options)
    if not result.success:
        print(f"done in {time.perf_counter() - start:.1f} s")
        return 1
    from .smoothing import SmoothingOptions, smooth

    smoothing_start = time.perf_counter()
    smoothed = smooth(result.path, scene, SmoothingOptions(max_curvature=options.max_curvature, clearance_margin=options.clearance_margin))
    total = time.perf_counter() - smoothing_start
    if smoothed.success:
        print(
            f"smoothed (CasADi/IPOPT: {total:.1f} s incl. the one-off NLP build, solve {1e3 * smoothed.seconds:.0f} ms): {result.verification.length:.1f} -> "
            f"{smoothed.length:.1f} mm, max curvature {result.verification.max_curvature:.4f} -> {smoothed.max_curvature:.4f} 1/mm, "
            f"min clearance {result.verification.min_clearance:.2f} -> {smoothed.min_clearance:.2f} mm; verified"
        )
    else:
        print(f"smoothing failed ({smoothed.message}); keeping the RRT plan")
    final = smoothed  # the seed itself when smoothing failed
    write_plan_csv(out / "plan.csv", final.entry, final.triplets, options.max_curvature, notes=f"scene: {scene.name}; seed 0; {'smoothed' if smoothed.success else 'RRT'}")
    print(f"wrote {out / 'plan.csv'} (entry pose + triplets with duty cycles)")
    figure = _write_scene_figure(
        scene, out / "plan.png", "DBS scene: RRT seed and smoothed plan (both verified)", paths=[result.path, final.path], labels=["RRT seed", "smoothed"]
    )
    print(f"wrote {figure}")
    print(f"done in {time.perf_counter() - start:.1f} s")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from .plan_io import write_plan_csv

    scene = _load(args.scene)
    result, options = _plan(scene, args)
    _print_plan(result, options)
    if not result.success:
        return 1
    write_plan_csv(args.out, result.entry, result.triplets, options.max_curvature, notes=f"scene: {scene.name}; seed {args.seed}; variant {args.variant}")
    print(f"wrote {args.out}")
    if args.plot:
        print(f"wrote {_write_plan_figure(scene, result, FilePath(args.plot), f'{scene.name}: verified RRT plan (seed {args.seed})')}")
    return 0


def cmd_scene_show(args: argparse.Namespace) -> int:
    scene = _load(args.file)
    figure = _write_scene_figure(scene, FilePath(args.out))
    print(f"wrote {figure}")
    return 0


def cmd_scene_check(args: argparse.Namespace) -> int:
    scene = _load(args.file)
    print(f"{args.file or 'embedded DBS scene'}: valid")
    _print_summary(scene)
    return 0


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _add_plan_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    parser.add_argument("--max-curvature", type=_positive, default=1 / 25, help="kmax in 1/mm (default: 1/25)")
    parser.add_argument("--goal-bias", type=float, default=0.1, help="entry-zone sampling probability lambda (default: %(default)s)")
    parser.add_argument("--segment-length", type=_positive, default=5.0, help="RRT step L in mm (default: %(default)s)")
    parser.add_argument("--margin", type=float, default=1.0, help="needle clearance margin in mm (default: %(default)s)")
    parser.add_argument("--variant", choices=["improved", "paper"], default="improved", help="RRT variant (default: %(default)s)")
    parser.add_argument("--time-limit", type=_positive, default=30.0, help="planning time budget in s (default: %(default)s)")


_PLAN_DEFAULTS = argparse.Namespace(seed=0, max_curvature=1 / 25, goal_bias=0.1, segment_length=5.0, margin=1.0, variant="improved", time_limit=30.0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needle-opt",
        description="Plan, smooth and follow curved paths for bevel-tip steerable needles (units: mm, rad, 1/mm).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    demo = sub.add_parser("demo", help="run the main job on the embedded DBS scene", description="Run the main job on the embedded DBS scene and write its figures.")
    demo.add_argument("--out", default="needle-opt-demo", help="output directory (default: %(default)s)")
    demo.set_defaults(func=cmd_demo)

    plan = sub.add_parser("plan", help="plan a verified insertion with the RRT", description="Plan an insertion with the arc-based RRT and write the entry pose and forward triplets (with duty cycles) as CSV.")
    plan.add_argument("--scene", default=None, help="scene TOML file (default: the embedded DBS scene)")
    _add_plan_options(plan)
    plan.add_argument("--out", default="plan.csv", help="output plan CSV (default: %(default)s)")
    plan.add_argument("--plot", default=None, help="also write a PNG figure of the plan")
    plan.set_defaults(func=cmd_plan)

    scene = sub.add_parser("scene", help="inspect scene files", description="Inspect and validate scene TOML files.")
    scene_sub = scene.add_subparsers(dest="scene_command", metavar="ACTION", required=True)
    show = scene_sub.add_parser("show", help="write a 3D figure of a scene", description="Write a PNG figure of a scene.")
    show.add_argument("file", nargs="?", default=None, help="scene TOML file (default: the embedded DBS scene)")
    show.add_argument("--out", default="scene.png", help="output PNG (default: %(default)s)")
    show.set_defaults(func=cmd_scene_show)
    check = scene_sub.add_parser("check", help="validate a scene and print a summary", description="Validate a scene file and print its summary.")
    check.add_argument("file", nargs="?", default=None, help="scene TOML file (default: the embedded DBS scene)")
    check.set_defaults(func=cmd_scene_check)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except InvalidInputError as exc:
        print(f"needle-opt: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("needle-opt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
