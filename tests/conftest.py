import os
import tempfile

import numpy as np
import pytest
from hypothesis import settings

# Same examples on every run (CI and local): a failure is reproducible, never a coin flip.
settings.register_profile("needle-opt", derandomize=True, deadline=None)
settings.load_profile("needle-opt")

os.environ.setdefault("MPLBACKEND", "Agg")
# Studies run by the tests write their results pages here, never over docs/results/ (nor the README).
os.environ["NEEDLE_OPT_PAGES"] = tempfile.mkdtemp(prefix="needle-opt-pages-")
# The suite builds dozens of distinct MPC problems: compiling each would cost seconds on a fresh
# machine. The compiled path has its own tests (tests/test_mpc_codegen.py), which switch it back on.
os.environ.setdefault("NEEDLE_OPT_MPC_CODEGEN", "0")


def random_pose(rng: np.random.Generator):
    from needle_opt import Pose

    q = rng.normal(size=4)
    return Pose(rng.uniform(-50, 50, size=3), q / np.linalg.norm(q))


def private_cache(tmp_path_factory, name: str):
    """Generator for a module-scoped fixture: point ``NEEDLE_OPT_CACHE`` at a fresh temporary folder
    (never the user's ~/.cache) while the module runs, then restore it."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("NEEDLE_OPT_CACHE", str(tmp_path_factory.mktemp(name)))
        yield


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
