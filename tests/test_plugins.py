"""A controller and an estimator added as one file each in their family's folder are found by name:
by the registries, by ``SimConfig(estimator=...)`` and by the CLI, with no other edit."""

import subprocess
import sys
import uuid
from pathlib import Path as FilePath

import numpy as np
import pytest

import mpc
import needle_opt.estimation
import rrt
from needle_opt.errors import OptionsError
from needle_opt.interfaces import find_family

CONTROLLER = '''
from mpc.lookahead import LookAheadController


class PluginController(LookAheadController):
    """The look-ahead law under another name (a drop-in test)."""

    kind = "{kind}"
    summary = "a drop-in copy of the look-ahead law"
'''

ESTIMATOR = '''
from needle_opt.estimation.ekf import NeedleEKF


class PluginEstimator(NeedleEKF):
    """The plain EKF under another name (a drop-in test)."""

    kind = "{kind}"
    summary = "a drop-in copy of the plain EKF"
'''


@pytest.fixture
def dropped_modules():
    """One module written into mpc/ and one into needle_opt/estimation/, removed afterwards."""
    tag = uuid.uuid4().hex[:8]
    kinds = {"controller": f"plugin-controller-{tag}", "estimator": f"plugin-estimator-{tag}"}
    files = [FilePath(mpc.__file__).parent / f"plugin_{tag}.py", FilePath(needle_opt.estimation.__file__).parent / f"plugin_{tag}.py"]
    files[0].write_text(CONTROLLER.format(kind=kinds["controller"]))
    files[1].write_text(ESTIMATOR.format(kind=kinds["estimator"]))
    try:
        yield kinds
    finally:
        for file in files:
            file.unlink(missing_ok=True)
            for cached in (file.parent / "__pycache__").glob(f"{file.stem}.*"):
                cached.unlink(missing_ok=True)


def _simulate(kinds_or_builtin: tuple[str, str], out: FilePath) -> subprocess.CompletedProcess:
    controller, estimator = kinds_or_builtin
    return subprocess.run(
        [sys.executable, "-m", "needle_opt", "simulate", "--reference", "A", "--controller", controller, "--estimator", estimator, "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )


@pytest.mark.slow
def test_dropped_controller_and_estimator_run_from_the_cli_by_name(dropped_modules, tmp_path):
    run = _simulate((dropped_modules["controller"], dropped_modules["estimator"]), tmp_path / "plugin")
    assert run.returncode == 0, run.stderr
    assert f"with estimator {dropped_modules['estimator']} (a drop-in copy of the plain EKF)" in run.stdout
    help_text = subprocess.run([sys.executable, "-m", "needle_opt", "simulate", "--help"], capture_output=True, text=True, timeout=120).stdout
    assert dropped_modules["controller"] in help_text and dropped_modules["estimator"] in help_text
    # the copies behave as their parents: the same trial as the look-ahead law with the plain EKF
    builtin = _simulate(("lookahead", "ekf"), tmp_path / "builtin")
    assert builtin.returncode == 0, builtin.stderr
    ours = np.loadtxt(tmp_path / "plugin" / "trials.csv", delimiter=",", skiprows=2)
    theirs = np.loadtxt(tmp_path / "builtin" / "trials.csv", delimiter=",", skiprows=2)
    np.testing.assert_array_equal(ours, theirs)


def test_registries_find_every_shipped_member():
    assert {"lookahead", "mpc"} <= set(mpc.controllers())
    assert {"ekf", "learning", "switch", "mixture", "grid", "dead-reckoning"} <= set(needle_opt.estimation.estimators())
    assert "rrt" in rrt.planners()
    assert {"arc", "target-tree"} <= set(rrt.replanners())


def test_an_unknown_estimator_kind_is_refused_naming_the_field():
    from needle_opt import SimConfig

    with pytest.raises(OptionsError, match=r"estimator 'kalman' is not an estimator kind; known: .*ekf"):
        SimConfig(estimator="kalman")


def test_two_classes_with_one_kind_are_refused(tmp_path, monkeypatch):
    package = tmp_path / "fam_pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("class A:\n    kind = 'same'\n")
    (package / "b.py").write_text("class B:\n    kind = 'same'\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(OptionsError, match="two fam_pkg classes declare kind 'same'"):
        find_family("fam_pkg")
