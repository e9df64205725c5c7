"""Scaling benchmark, smoothing part (the planner part is benchmarks/scaling.py): smoothing on unseen
random scenes that are solvable by construction.

Run (prints tables, never fails on time)::

    OPENBLAS_NUM_THREADS=1 python benchmarks/scaling_smoothing.py smoothing [--scenes 8] [--seeds 5] [--before REF]

``smoothing``: ``--scenes`` random 8-obstacle scenes, each built around a *planted* feasible curved
path (three arcs at 30–70 % of κmax) with the obstacles placed outside its tube (needle radius +
margin + 1 mm), so every scene has a solution. ``--seeds`` RRT seeds per scene are smoothed. Reported:
NLP build time, solve time median / p90 / max and iterations; the first call on a new scene (build +
solve); and the re-smooth of each smoothed plan in an equal-content scene reloaded from its TOML with
the target moved 0.25–2 mm (NLP builds counted, time median). Every success is verified
independently (the smoother's own verification, and the benchmark re-checks the end against the
target it asked for).

``--before REF`` (repeatable) also runs the same scenes and the same seed paths through the smoother
of git revision ``REF`` (extracted with ``git archive`` into a temporary directory and run in a
subprocess that speaks that revision's API), so before and after come from one run on one machine.
The seeds are planned once, by this revision's RRT (``--plan-with before``: the first REF's).

Every measurement runs in a worker subprocess with ``OPENBLAS_NUM_THREADS=1``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path as FilePath

import numpy as np

REPO = FilePath(__file__).resolve().parents[1]
NEEDLE_RADIUS = 0.5  # mm, the default needle
MARGIN = 1.0  # mm, the planner's and the smoother's default clearance margin
KMAX = 1.0 / 25.0  # 1/mm, the default needle


# ------------------------------------------------------------------------------- scene generation


def planted_scene(rng: np.random.Generator, n_obstacles: int = 8, tube: float = NEEDLE_RADIUS + MARGIN + 1.0) -> dict:
    """A random scene solvable by construction, as plain data (any needle-opt revision builds it).

    A curved path is planted first (entry in the 5 mm entry sphere at the origin, heading within
    20° of +x, three arcs of 22–30 mm at 30–70 % of κmax with random bevel rolls); its end is the
    target. Spheres, cylinders and truncated cones (radii 2–7 mm) are then placed beside it, each
    1–6 mm outside the tube of radius ``tube`` mm around the path (checked with the exact distance on
    0.25 mm samples), and at least 3 mm from the entry zone and the target.

    Returns
    -------
    dict
        ``workspace`` (lower, upper), ``entry_zone`` (center, radius), ``target`` (3,),
        ``obstacles``: list of ``{"type": kind, ...}`` tables, and ``planted``: the path's points (M, 3).
    """
    from needle_opt.model.kinematics import Pose, move_arrays
    from needle_opt.world.shapes.primitives import Cylinder, Sphere, TruncatedCone

    while True:
        start = rng.uniform(-3.0, 3.0, 3)
        heading = np.array([1.0, 0.0, 0.0]) + math.tan(math.radians(20.0)) * rng.uniform(-1, 1, 3) * [0, 1, 1] / math.sqrt(2)
        pose = Pose.looking_along(start, heading)
        p, q = pose.position, pose.quaternion
        points = [p[None]]
        for _ in range(3):
            theta, length, kappa = rng.uniform(-math.pi, math.pi), rng.uniform(22.0, 30.0), rng.uniform(0.3, 0.7) * KMAX
            s = np.linspace(0.0, length, int(length / 0.25) + 1)[1:]
            pts, _ = move_arrays(p, q, theta, s, kappa)
            points.append(pts)
            p, q = move_arrays(p, q, theta, length, kappa)
        planted = np.vstack(points)
        target = planted[-1]
        if 60.0 <= target[0] <= 85.0 and np.all(np.abs(planted[:, 1:]) < 30.0):
            break
    obstacles: list = []
    tables: list[dict] = []
    while len(obstacles) < n_obstacles:
        i = rng.integers(int(0.12 * len(planted)), int(0.92 * len(planted)))
        normal = rng.normal(size=3)
        normal -= normal @ (planted[i + 1] - planted[i - 1]) / np.sum((planted[i + 1] - planted[i - 1]) ** 2) * (planted[i + 1] - planted[i - 1])
        normal /= np.linalg.norm(normal)
        radius = float(rng.uniform(2.0, 7.0))
        gap = float(rng.uniform(1.0, 6.0))
        center = planted[i] + (tube + radius + gap) * normal
        kind = int(rng.integers(3))
        if kind == 0:
            shape = Sphere(center, radius)
            table = {"type": "sphere", "center": center.tolist(), "radius": radius}
        else:
            axis = rng.normal(size=3)
            axis *= rng.uniform(4.0, 15.0) / np.linalg.norm(axis)
            a, b = center - axis, center + axis
            if kind == 1:
                shape = Cylinder(a, b, radius)
                table = {"type": "cylinder", "start": a.tolist(), "end": b.tolist(), "radius": radius}
            else:
                r1 = float(rng.uniform(1.0, 6.0))
                shape = TruncatedCone(a, b, radius, r1)
                table = {"type": "truncated_cone", "start": a.tolist(), "end": b.tolist(), "start_radius": radius, "end_radius": r1}
        if shape._sdf(planted).min() < tube or shape._sdf(target[None])[0] < 3.0 or shape._sdf(np.zeros((1, 3)))[0] < 5.0 + 3.0:
            continue
        obstacles.append(shape)
        tables.append({**table, "name": f"{table['type']} {len(tables)}"})
    return {
        "workspace": [[-10.0, -45.0, -45.0], [100.0, 45.0, 45.0]],
        "entry_zone": [[0.0, 0.0, 0.0], 5.0],
        "target": target.tolist(),
        "obstacles": tables,
        "planted": planted.tolist(),
    }


def build_scene(description: dict):
    """A ``needle_opt.Scene`` of the running revision from :func:`planted_scene`'s plain data."""
    from needle_opt.world import scene as scene_module

    shapes = {"sphere": "Sphere", "cylinder": "Cylinder", "truncated_cone": "TruncatedCone"}
    obstacles = []
    for table in description["obstacles"]:
        cls = getattr(scene_module, shapes[table["type"]])
        obstacles.append(cls(**{k: v for k, v in table.items() if k != "type"}))
    lower, upper = description["workspace"]
    center, radius = description["entry_zone"]
    return scene_module.Scene(
        workspace=scene_module.Box(lower, upper, name="workspace"),
        obstacles=tuple(obstacles),
        entry_zone=scene_module.Sphere(center, radius, name="entry zone"),
        target=description["target"],
        name="planted",
    )


def moved_target(rng: np.random.Generator, target: list, description: dict) -> list:
    """The target moved 0.25–2 mm in a random direction (clear of every obstacle by 2 mm)."""
    scene = build_scene(description)
    while True:
        d = rng.normal(size=3)
        new = np.asarray(target) + rng.uniform(0.25, 2.0) * d / np.linalg.norm(d)
        if scene.clearance(new[None])[0] > 2.0:
            return new.tolist()


# ------------------------------------------------------------------------------- workers


def _path_data(path) -> list:
    return [np.asarray(path.positions).tolist(), np.asarray(path.quaternions).tolist()]


def _plan_worker(job: dict) -> dict:
    """RRT seeds (current revision) for every scene: ``seeds[scene][seed] = [positions, quaternions]`` or None."""
    import rrt

    out = []
    for description in job["scenes"]:
        scene = build_scene(description)
        planner = _planner(rrt, scene)
        row = []
        for seed in range(job["seeds"]):
            result = planner.plan(np.random.default_rng(seed))
            row.append(_path_data(result.path) if result.success else None)
        out.append(row)
    return {"seeds": out}


def _planner(rrt, scene):
    try:
        from needle_opt import Needle

        return rrt.RRTPlanner(scene, Needle(), rrt.RRTOptions(time_limit=10.0))
    except (ImportError, TypeError):  # a revision before the Needle type
        return rrt.RRTPlanner(scene, rrt.RRTOptions(time_limit=10.0))


def _smooth_worker(job: dict, legacy: bool = False) -> dict:
    """Smooth every seed, then re-smooth each success in its scene reloaded from TOML with the target moved.

    ``legacy``: the API before the redesign (``smooth(path, scene)``, results without a Plan);
    otherwise Plan in and out (``smooth(path, scene, needle=)``, then the smoothed plan re-targeted).
    """
    from needle_opt import Path
    from needle_opt.world.scene import load_scene
    from needle_opt.smoothing import Smoother, smooth

    if legacy:
        first_call = lambda path, scene: smooth(path, scene)  # noqa: E731
        again_call = lambda result, scene: smooth(result.path, scene)  # noqa: E731
        end_of = lambda result: result.path.positions[-1]  # noqa: E731
    else:
        from needle_opt import Needle, Plan

        needle = Needle()
        first_call = lambda path, scene: smooth(path, scene, needle=needle)  # noqa: E731
        # the smoothed plan, re-targeted into the reloaded scene
        again_call = lambda result, scene: smooth(Plan(result.plan.entry, result.plan.triplets, needle, scene.target, scene))  # noqa: E731
        end_of = lambda result: result.plan.end.position  # noqa: E731
    records = []
    for description, seeds, moved in zip(job["scenes"], job["seeds"], job["moved"]):
        scene = build_scene(description)
        first = True
        for index, seed in enumerate(seeds):
            if seed is None:
                continue
            builds = Smoother.builds
            t0 = time.perf_counter()
            result = first_call(Path(*seed), scene)
            wall = time.perf_counter() - t0
            rebuilt = Smoother.builds - builds
            record = {
                "scene": description["name"], "seed": index, "first": first, "wall": wall, "solve": result.seconds,
                "build": getattr(result, "build_seconds", wall - result.seconds if rebuilt else 0.0), "iterations": result.iterations,
                "success": bool(result.success), "rebuilt": rebuilt, "message": result.message,
                "objective": float(result.objective.get("smoothed", math.nan)) if result.success else math.nan,
                "end_error": float(np.linalg.norm(end_of(result) - scene.target)) if result.success else math.nan,
            }
            first = False
            if result.success:
                with tempfile.TemporaryDirectory() as tmp:
                    file = FilePath(tmp) / "scene.toml"
                    scene.to_toml(file)
                    reloaded = load_scene(file).with_target(moved[index])
                builds = Smoother.builds
                t0 = time.perf_counter()
                again = again_call(result, reloaded)
                record.update(
                    resmooth_wall=time.perf_counter() - t0, resmooth_rebuilt=Smoother.builds - builds, resmooth_success=bool(again.success),
                    resmooth_iterations=again.iterations, resmooth_message=again.message,
                    resmooth_end_error=float(np.linalg.norm(end_of(again) - np.asarray(moved[index]))) if again.success else math.nan,
                )
            records.append(record)
    return {"records": records}


_WORKERS = {"plan": _plan_worker, "smooth": _smooth_worker, "legacy-smooth": lambda job: _smooth_worker(job, legacy=True)}


def _run_worker(kind: str, job: dict, tree: FilePath) -> dict:
    """Run a worker of this file in a subprocess importing needle-opt from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        job_file, out_file = FilePath(tmp) / "job.json", FilePath(tmp) / "out.json"
        job_file.write_text(json.dumps(job))
        subprocess.run([sys.executable, __file__, "_worker", kind, str(job_file), str(out_file)], env=env, cwd=tmp, check=True)
        return json.loads(out_file.read_text())


def _extract(ref: str, into: FilePath) -> FilePath:
    """The tree of git revision ``ref`` of this repository, extracted into ``into``."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", ref], check=True, capture_output=True).stdout
    into.mkdir(parents=True, exist_ok=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


# ------------------------------------------------------------------------------- report


def _summary(records: list[dict]) -> dict:
    solves = np.array([r["solve"] for r in records])
    ok = [r for r in records if r["success"]]
    verified = [r for r in ok if r["end_error"] <= 0.1 + 1e-9]
    first = [r["wall"] for r in records if r["first"]]
    builds = [r["build"] for r in records if r["rebuilt"]]
    again = [r for r in ok if "resmooth_wall" in r]
    again_ok = [r for r in again if r["resmooth_success"] and r["resmooth_end_error"] <= 0.1 + 1e-9]
    return {
        "n": len(records),
        "verified": f"{len(verified)}/{len(records)}",
        "build": (min(builds), float(np.median(builds)), max(builds)) if builds else (math.nan,) * 3,
        "solve": (float(np.median(solves)), float(np.percentile(solves, 90)), float(solves.max())),
        "iterations": (float(np.median([r["iterations"] for r in records])), max(r["iterations"] for r in records)),
        "first": float(np.median(first)),
        "resmooth": float(np.median([r["resmooth_wall"] for r in again])) if again else math.nan,
        "resmooth_verified": f"{len(again_ok)}/{len(again)}",
        "resmooth_builds": sum(r["resmooth_rebuilt"] for r in again),
        "resmooth_iterations": (float(np.median([r["resmooth_iterations"] for r in again])), max(r["resmooth_iterations"] for r in again)) if again else (math.nan, math.nan),
    }


def _same_optima(records: list[dict], reference: dict, rtol: float = 1e-6) -> tuple[int, int, int, int]:
    """Compare smoothed objectives with a reference run on the same (scene, seed):
    (equal within ``rtol`` relative, lower, higher, compared); seeds without both values are skipped."""
    equal = better = worse = compared = 0
    for r in records:
        a, b = r.get("objective", math.nan), reference.get((r["scene"], r["seed"]), math.nan)
        if not (math.isfinite(a) and math.isfinite(b)):
            continue
        compared += 1
        if abs(a - b) <= rtol * max(abs(b), 1.0):
            equal += 1
        elif a < b:
            better += 1
        else:
            worse += 1
    return equal, better, worse, compared


def _table(rows: dict[str, dict]) -> str:
    head = ("", "verified", "build min/med/max s", "solve median s", "p90 s", "max s", "iter med/max", "first call med s",
            "re-smooth verified", "NLP builds", "re-smooth med s", "re-smooth iter med/max")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in rows.items():
        cells = (
            name, s["verified"], "{:.2f} / {:.2f} / {:.2f}".format(*s["build"]), f"{s['solve'][0]:.3f}", f"{s['solve'][1]:.3f}", f"{s['solve'][2]:.3f}",
            "{:.0f} / {:d}".format(*s["iterations"]), f"{s['first']:.2f}", s["resmooth_verified"], str(s["resmooth_builds"]), f"{s['resmooth']:.3f}",
            "{:.0f} / {:.0f}".format(*s["resmooth_iterations"]),
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def smoothing_scaling(n_scenes: int = 8, n_seeds: int = 5, before: tuple[str, ...] = (), plan_with: str = "after", seed: int = 2026) -> str:
    """Run the smoothing part of the benchmark (see the module docstring); return the report (Markdown)."""
    rng = np.random.default_rng(seed)
    scenes = []
    for i in range(n_scenes):
        description = planted_scene(rng)
        description["name"] = f"planted {i}"
        scenes.append(description)
    moved = [[moved_target(rng, d["target"], d) for _ in range(n_seeds)] for d in scenes]
    with tempfile.TemporaryDirectory() as tmp:
        trees = {ref: _extract(ref, FilePath(tmp) / f"rev{i}") for i, ref in enumerate(before)}
        plan_tree = trees[before[0]] if plan_with == "before" and before else REPO
        job = {"scenes": [{k: v for k, v in d.items() if k != "planted"} for d in scenes], "seeds": n_seeds}
        seeds = _run_worker("plan", job, plan_tree)["seeds"]
        job = {"scenes": job["scenes"], "seeds": seeds, "moved": moved}
        rows = {}
        for ref, tree in trees.items():
            # revisions before the Needle type speak the old smoothing API
            kind = "smooth" if (tree / "needle_opt" / "needle.py").exists() else "legacy-smooth"
            before_records = _run_worker(kind, job, tree)["records"]
            if ref == before[0]:
                first_records = before_records
            rows[f"before ({ref})"] = _summary(before_records)
        records = _run_worker("smooth", job, REPO)["records"]
        rows["after"] = _summary(records)
        if before:
            reference = {(r["scene"], r["seed"]): r.get("objective", math.nan) for r in first_records}
            rows["after"]["optima"] = _same_optima(records, reference)
        failures = [f"{r['scene']} seed {r['seed']}: {r['message']}" for r in records if not r["success"]]
        failures += [f"{r['scene']} seed {r['seed']} re-smooth: {r['resmooth_message']}" for r in records if r.get("resmooth_success") is False]
    planned = sum(s is not None for row in seeds for s in row)
    report = [
        f"Smoothing on {n_scenes} unseen planted 8-obstacle scenes x {n_seeds} RRT seeds ({planned} seeds planned), "
        f"kmax 1/25, needle radius {NEEDLE_RADIUS} mm, margin {MARGIN} mm, OPENBLAS_NUM_THREADS=1",
        "",
        _table(rows),
    ]
    if "optima" in rows["after"]:
        equal, better, worse, compared = rows["after"]["optima"]
        report += ["", f"Optima against before ({before[0]}), same seeds: {equal}/{compared} equal within 1e-6 relative, "
                   f"{better} lower, {worse} higher (NLP objective of the smoothed plan)"]
    if failures:
        report += ["", "after, failures:"] + ["  " + f for f in failures[:10]]
    return "\n".join(report)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "_worker":
        kind, job_file, out_file = sys.argv[2:5]
        result = _WORKERS[kind](json.loads(FilePath(job_file).read_text()))
        FilePath(out_file).write_text(json.dumps(result))
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="part", required=True)
    p = sub.add_parser("smoothing", help="smoothing on unseen planted scenes")
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--before", action="append", default=[], help="git revision to compare with, in the same invocation (repeatable)")
    p.add_argument("--plan-with", choices=("after", "before"), default="after", help="which revision's RRT plans the seeds")
    args = parser.parse_args()
    if args.part == "smoothing":
        print(smoothing_scaling(args.scenes, args.seeds, tuple(args.before), args.plan_with))


if __name__ == "__main__":
    main()
