"""Regenerate the reference paths A and B shipped in ``needle_opt/world/scenes`` (plan + smooth, fixed seeds).

A maintenance tool for the shipped data, not a study (``needle-opt study all`` does not run it).

    python studies/make_reference_paths.py            # check the shipped files reproduce
    python studies/make_reference_paths.py --write    # overwrite them
"""

from __future__ import annotations

import argparse

import numpy as np

from needle_opt import Path, dbs_scene
from needle_opt.reference_paths import SEEDS, reference_file
from needle_opt import Needle
from needle_opt.smoothing import smooth
from rrt import RRTOptions, RRTPlanner


def build(name: str) -> Path:
    scene = dbs_scene()
    plan = RRTPlanner(scene, Needle(), RRTOptions()).plan(np.random.default_rng(SEEDS[name]))
    if not plan.success:
        raise SystemExit(f"path {name}: planning failed: {plan.message}")
    result = smooth(plan.plan)
    if not result.success:
        raise SystemExit(f"path {name}: smoothing failed: {result.message}")
    return result.path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="overwrite the shipped files")
    args = parser.parse_args()
    for name in SEEDS:
        path = build(name)
        file = reference_file(name)
        if args.write:
            header = (
                f"# needle-opt reference path {name} in the DBS scene: RRTPlanner(default options) with "
                f"numpy.random.default_rng({SEEDS[name]}), then smooth(default options)\n"
            )
            with open(str(file), "w") as handle:
                handle.write(header + path.to_csv())
            print(f"wrote {file} ({len(path)} poses, {path.length:.2f} mm)")
        else:
            shipped = Path.from_csv(str(file))
            deviation = float(np.max(np.abs(shipped.positions - path.positions))) if len(shipped) == len(path) else np.inf
            print(f"path {name}: {len(path)} poses, {path.length:.2f} mm; max deviation from the shipped file {deviation:.2e} mm")


if __name__ == "__main__":
    main()
