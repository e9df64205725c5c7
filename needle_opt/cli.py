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


def _write_scene_figure(scene, out: FilePath, title: str | None = None) -> FilePath:
    _figure_backend()
    import matplotlib.pyplot as plt

    from .plotting import scene_figure

    out.parent.mkdir(parents=True, exist_ok=True)
    fig = scene_figure(scene, title=title)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def cmd_demo(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    out = FilePath(args.out)
    scene = _load(None)
    print("needle-opt demo on the embedded DBS scene (Kocher's point -> subthalamic nucleus)")
    _print_summary(scene)
    figure = _write_scene_figure(scene, out / "scene.png", "DBS scene: Kocher's point -> subthalamic nucleus")
    print(f"wrote {figure}")
    print(f"done in {time.perf_counter() - start:.1f} s")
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needle-opt",
        description="Plan, smooth and follow curved paths for bevel-tip steerable needles (units: mm, rad, 1/mm).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    demo = sub.add_parser("demo", help="run the main job on the embedded DBS scene", description="Run the main job on the embedded DBS scene and write its figures.")
    demo.add_argument("--out", default="needle-opt-demo", help="output directory (default: %(default)s)")
    demo.set_defaults(func=cmd_demo)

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
