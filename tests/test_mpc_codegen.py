"""The MPC's compiled C functions: cached by content, the same solutions as the symbolic solver,
and a symbolic fallback when codegen is off or impossible."""

import logging
import shutil

import casadi as ca
import numpy as np
import pytest

import mpc
from mpc import _codegen
from needle_opt import Needle, dbs_scene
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
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12)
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
def test_closed_loop_same_to_1e9(monkeypatch):
    """A whole MPC trial with the compiled functions against the symbolic ones (the first run on a
    machine compiles the problem: about a minute)."""
    monkeypatch.setenv("NEEDLE_OPT_MPC_CODEGEN", "1")
    runs = []
    for codegen in (False, True):
        controller = mpc.RecedingHorizonController(scene=dbs_scene(), codegen=codegen)
        trial = simulate(dbs_scene(), dbs_path("A"), controller, SimConfig(), rng=np.random.default_rng(7))
        assert controller.compiled is codegen
        runs.append(trial)
    a, b = runs
    assert a.command_status == b.command_status
    np.testing.assert_allclose(b.commands, a.commands, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.true_poses, a.true_poses, rtol=0, atol=1e-9)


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
