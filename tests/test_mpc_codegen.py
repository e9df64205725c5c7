"""The MPC's compiled C functions: cached by content, the same numbers as the symbolic solver (bit
for bit, checked at load), compiled in a background process that outlives its parent, and a
symbolic fallback when codegen is off or impossible."""

import logging
import shutil

import casadi as ca
import numpy as np
import pytest

import mpc
from mpc import _codegen
from needle_opt import Needle, Pose, dbs_scene
from needle_opt.errors import OptionsError
from needle_opt.loop.simulate import SimConfig, simulate
from needle_opt.reference_paths import dbs_path

needs_cc = pytest.mark.skipif(_codegen._compiler() is None, reason="no C compiler")


def _tiny_solver():
    x = ca.SX.sym("x", 2)
    p = ca.SX.sym("p")
    problem = {"x": x, "p": p, "f": (x[0] - p) ** 2 + 10 * (x[1] - x[0] ** 2) ** 2, "g": x[0] + x[1]}
    options = {"print_time": False, "print_header": False, "print_iteration": False, "print_status": False, "qpsol": "qrqp",
               "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False}}
    return ca.nlpsol("tiny", "sqpmethod", problem, options), options


@needs_cc
def test_compiled_once_and_same_solution(tmp_path, monkeypatch):
    monkeypatch.setenv("NEEDLE_OPT_CACHE", str(tmp_path))
    monkeypatch.setenv("NEEDLE_OPT_MPC_CODEGEN", "1")
    symbolic, options = _tiny_solver()
    compiled = _codegen.compiled_nlpsol("tiny", "sqpmethod", symbolic, options)
    assert compiled is not None
    libraries = list((tmp_path / "casadi").glob("tiny-*.so"))
    assert len(libraries) == 1
    stamp = libraries[0].stat().st_mtime_ns
    again = _codegen.compiled_nlpsol("tiny", "sqpmethod", _tiny_solver()[0], options)  # same content: loaded
    assert libraries[0].stat().st_mtime_ns == stamp and len(list((tmp_path / "casadi").glob("*.so"))) == 1
    for p in (0.3, 1.0, 1.7):
        args = {"x0": [0.5, 0.5], "p": p, "lbg": -10.0, "ubg": 1.5}
        a, b, c = (np.array(s(**args)["x"]).ravel() for s in (symbolic, compiled, again))
        np.testing.assert_array_equal(b, a)  # no fused multiply-adds: the virtual machine's rounding
        np.testing.assert_array_equal(b, c)


def test_switch_off_keeps_the_symbolic_solver(monkeypatch):
    monkeypatch.setenv("NEEDLE_OPT_MPC_CODEGEN", "0")
    symbolic, options = _tiny_solver()
    assert _codegen.compiled_nlpsol("tiny", "sqpmethod", symbolic, options) is None
    controller = mpc.RecedingHorizonController(scene=dbs_scene(), needle=Needle())
    assert controller.compiled is False


def test_no_compiler_falls_back_with_one_log_line(monkeypatch, caplog):
    monkeypatch.setenv("NEEDLE_OPT_MPC_CODEGEN", "1")
    monkeypatch.setattr(_codegen, "_compiler", lambda: None)
    monkeypatch.setattr(_codegen, "_warned", False)
    symbolic, options = _tiny_solver()
    with caplog.at_level(logging.WARNING, logger="mpc._codegen"):
        assert _codegen.compiled_nlpsol("tiny", "sqpmethod", symbolic, options) is None
        assert _codegen.compiled_nlpsol("tiny", "sqpmethod", symbolic, options) is None
    assert len([r for r in caplog.records if "symbolic" in r.getMessage()]) == 1


def test_codegen_option_must_be_a_bool():
    with pytest.raises(OptionsError, match="codegen"):
        mpc.RecedingHorizonOptions(codegen="yes")


@pytest.mark.slow
@needs_cc
def test_closed_loop_same_bit_for_bit(monkeypatch):
    """A whole MPC trial on the DBS scene with the compiled functions against the symbolic ones (the
    first run on a machine compiles the problem: about 12 s of CPU)."""
    monkeypatch.setenv("NEEDLE_OPT_MPC_CODEGEN", "1")
    runs = []
    for codegen in (False, True):
        controller = mpc.RecedingHorizonController(scene=dbs_scene(), needle=Needle(), codegen=codegen)
        assert controller.wait_for_compiled() is codegen
        trial = simulate(dbs_scene(), dbs_path("A"), controller, SimConfig(), rng=np.random.default_rng(7))
        runs.append(trial)
    a, b = runs
    assert a.command_status == b.command_status
    np.testing.assert_array_equal(b.commands, a.commands)
    np.testing.assert_array_equal(b.true_poses, a.true_poses)


def test_the_arithmetic_check_sees_a_different_function():
    """The load-time check compares every problem function bit for bit: a solver of another problem
    fails it, the same problem passes."""
    symbolic, options = _tiny_solver()
    x = ca.SX.sym("x", 2)
    p = ca.SX.sym("p")
    other = ca.nlpsol("tiny", "sqpmethod", {"x": x, "p": p, "f": (x[0] - p) ** 2 + 10 * (x[1] - x[0] ** 2) ** 2 + 1e-15 * x[0], "g": x[0] + x[1]}, options)
    assert _codegen.same_arithmetic(symbolic, _tiny_solver()[0])
    assert not _codegen.same_arithmetic(symbolic, other)


@needs_cc
def test_background_compile_switches_between_steps_without_changing_a_number(tmp_path, monkeypatch):
    """On an empty cache the controller starts symbolic while a child process compiles; after the
    switch (between two steps) every command is the one the symbolic solver gives, and a second
    controller of the same problem loads the library at once."""
    monkeypatch.setenv("NEEDLE_OPT_CACHE", str(tmp_path))
    monkeypatch.setenv("NEEDLE_OPT_MPC_CODEGEN", "1")
    scene, path = dbs_scene(), dbs_path("A")
    settings = {"horizon": 3, "needle": Needle()}
    background = mpc.RecedingHorizonController(**settings)  # no obstacles: a small problem, a quick compile
    symbolic = mpc.RecedingHorizonController(codegen=False, **settings)
    assert background.compiled is False and background._compiling is not None
    trial = simulate(scene, path, symbolic, SimConfig(), rng=np.random.default_rng(1))
    estimates = [Pose(p, q) for p, q in zip(trial.estimated_poses[:, :3], trial.estimated_poses[:, 3:])][:-1]
    for controller in (background, symbolic):
        controller.reset(path)
    commands = {id(background): [], id(symbolic): []}
    for k, estimate in enumerate(estimates):
        if k == len(estimates) // 2:
            assert background.wait_for_compiled(timeout=300) is True
        for controller in (background, symbolic):
            commands[id(controller)].append(tuple(controller.step(estimate, 0.0)))
    assert background.compiled
    assert commands[id(background)] == commands[id(symbolic)]
    assert mpc.RecedingHorizonController(**settings).compiled is True
    assert not [p for p in (tmp_path / "casadi").iterdir() if p.is_dir()]  # the scratch folder is gone


def _tiny_script(weight: float) -> str:
    """Python source that builds a tiny symbolic solver ``s`` with options ``o`` (for a child process)."""
    return (
        "import casadi as ca\n"
        "from mpc import _codegen\n"
        "x = ca.SX.sym('x', 2); p = ca.SX.sym('p')\n"
        "o = {'print_time': False, 'print_header': False, 'print_iteration': False, 'print_status': False, 'qpsol': 'qrqp',"
        " 'qpsol_options': {'print_iter': False, 'print_header': False, 'error_on_fail': False}}\n"
        f"s = ca.nlpsol('tiny', 'sqpmethod', {{'x': x, 'p': p, 'f': (x[0] - p) ** 2 + {weight!r} * x[1] ** 2, 'g': x[0] + x[1]}}, o)\n"
    )


@needs_cc
def test_background_compile_outlives_its_process(tmp_path):
    """A process that starts the compile and exits at once still leaves the library in the cache."""
    import os
    import subprocess
    import sys
    import time

    script = _tiny_script(1.0) + "assert _codegen.compile_in_background('tiny', 'sqpmethod', s, o) is not None\n"
    env = dict(os.environ, NEEDLE_OPT_CACHE=str(tmp_path), NEEDLE_OPT_MPC_CODEGEN="1")
    subprocess.run([sys.executable, "-c", script], env=env, check=True, timeout=120)
    deadline = time.monotonic() + 120
    while not list((tmp_path / "casadi").glob("tiny-*.so")) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(list((tmp_path / "casadi").glob("tiny-*.so"))) == 1


@needs_cc
def test_concurrent_builders_compile_once(tmp_path, monkeypatch):
    """Workers that start together on a fresh cache: one compiles, the others load its library."""
    import threading

    monkeypatch.setenv("NEEDLE_OPT_CACHE", str(tmp_path))
    monkeypatch.setenv("NEEDLE_OPT_MPC_CODEGEN", "1")
    calls = []
    real = _codegen._compile
    monkeypatch.setattr(_codegen, "_compile", lambda *a: (calls.append(1), real(*a)))
    results = []

    def build():
        symbolic, options = _tiny_solver()
        results.append(_codegen.compiled_nlpsol("tiny", "sqpmethod", symbolic, options))

    threads = [threading.Thread(target=build) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and all(r is not None for r in results)


@needs_cc
def test_a_pickled_copy_picks_up_the_compiled_code(tmp_path, monkeypatch):
    """A controller pickled while its compile runs (as for a worker) asks for the library again when
    unpickled and switches to it; a compiled controller pickles small (without the symbolic options)."""
    import pickle

    monkeypatch.setenv("NEEDLE_OPT_CACHE", str(tmp_path))
    monkeypatch.setenv("NEEDLE_OPT_MPC_CODEGEN", "1")
    controller = mpc.RecedingHorizonController(horizon=2, needle=Needle())
    assert controller.compiled is False
    copy = pickle.loads(pickle.dumps(controller))
    assert copy.wait_for_compiled(timeout=300) is True
    assert controller.wait_for_compiled(timeout=300) is True
    compiled_copy = pickle.loads(pickle.dumps(controller))
    assert compiled_copy.compiled and compiled_copy._solver_options is None


@needs_cc
def test_background_compiles_of_concurrent_workers_install_one_library(tmp_path):
    """Workers starting together on an empty cache each start a background compile of the same
    problem: the children take turns on the lock, one compiles, every worker loads that library."""
    import os
    import subprocess
    import sys

    script = _tiny_script(3.0) + (
        "job = _codegen.compile_in_background('tiny', 'sqpmethod', s, o)\n"
        "again = _codegen.compile_in_background('tiny', 'sqpmethod', s, o)\n"
        "assert len(_codegen._running) <= 1  # one child per problem in a process\n"
        "assert job.wait(timeout=120) is not None and again.wait(timeout=120) is not None\n"
    )
    env = dict(os.environ, NEEDLE_OPT_CACHE=str(tmp_path), NEEDLE_OPT_MPC_CODEGEN="1")
    workers = [subprocess.Popen([sys.executable, "-c", script], env=env) for _ in range(3)]
    assert [w.wait(timeout=300) for w in workers] == [0, 0, 0]
    folder = tmp_path / "casadi"
    assert len(list(folder.glob("tiny-*.so"))) == 1
    assert not [p for p in folder.iterdir() if p.is_dir()]  # every scratch folder removed
