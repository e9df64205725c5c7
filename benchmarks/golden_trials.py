"""Record closed-loop trials of a baseline commit for ``tests/test_identical_trials.py``.

The baseline's packages are extracted and imported as in :mod:`throughput` (its own module table),
a few trials run on fixed seeds, and every array of each trial is written to
``tests/golden/trials.npz`` with the platform and the arithmetic fingerprint they were recorded with
(``tests/arithmetic.py``: the test compares bit for bit where both match, to 1e-9 elsewhere — another
CPU makes numpy and OpenBLAS pick other kernels that round differently).

Run: ``OPENBLAS_NUM_THREADS=1 NEEDLE_OPT_MPC_CODEGEN=0 python benchmarks/golden_trials.py [--baseline d031982]``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from throughput import ROOT, baseline_side, trial_arrays  # noqa: E402

sys.path.insert(0, str(ROOT / "tests"))
from arithmetic import arithmetic_fingerprint  # noqa: E402

#: (case, seed): the controller and loop of each recorded trial (names the test shares).
CASES = {
    "lookahead": (lambda s: s["mpc"].LookAheadController(lookahead=6.0), lambda s: s["simulate"].SimConfig(), (0, 1)),
    "plain_ekf": (lambda s: s["mpc"].LookAheadController(lookahead=6.0), lambda s: s["simulate"].SimConfig(adaptive=False), (2,)),
    "mpc": (lambda s: s["mpc"].RecedingHorizonController(scene=s["needle_opt"].dbs_scene()), lambda s: s["simulate"].SimConfig(), (3,)),
}


def platform_key() -> str:
    return f"{platform.machine()} {platform.system()} numpy {np.__version__}"


def record(side) -> dict[str, np.ndarray]:
    out = {"platform": np.array([platform_key()]), "arithmetic": np.array([arithmetic_fingerprint()])}
    with side.active():
        scene, path = side["needle_opt"].dbs_scene(), side["paths"].dbs_path("A")
        for case, (controller, config, seeds) in CASES.items():
            for seed in seeds:
                trial = side["simulate"].simulate(scene, path, controller(side), config(side), rng=np.random.default_rng(seed))
                for name, value in trial_arrays(trial).items():
                    out[f"{case}/{seed}/{name}"] = value
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="d031982")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        arrays = record(baseline_side(args.baseline, scratch))
    target = ROOT / "tests" / "golden" / "trials.npz"
    np.savez_compressed(target, **arrays)
    print(f"wrote {len(arrays)} arrays of baseline {args.baseline} to {target}")


if __name__ == "__main__":
    main()
