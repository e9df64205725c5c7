"""CasADi solvers from compiled C, built once per installation and cached by content.

:func:`compiled_nlpsol` takes a solver built from symbolic expressions, generates the C code of its
problem functions (the NLP, its derivatives and any user function the solver calls, such as a
Gauss–Newton ``hess_lag``), compiles it once into a shared library named by the SHA-256 of that code
(plus the compiler command and the CasADi version) under ``cache_dir()/casadi`` (the grid cache's
directory: ``$NEEDLE_OPT_CACHE`` or ``~/.cache/needle-opt``), and loads the solver from it. The
same problem gives the same code, so every later process (and every worker) loads the library in
milliseconds. Without a C compiler, or when the compile fails, it logs one line and returns
``None``: the caller keeps the symbolic solver (the same problem, evaluated by CasADi's virtual
machine).

The compiled functions evaluate the same expressions in the same order as the virtual machine, but
the C compiler may contract ``a * b + c`` into a fused multiply-add: solutions agree to rounding
(a test checks 1e-9 on a closed-loop run), not necessarily bit for bit.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path as FilePath
from typing import Any

import casadi as ca

from needle_opt.world.shapes.grid import cache_dir

__all__ = ["compiled_nlpsol", "COMPILE_FLAGS", "compile_seconds"]

log = logging.getLogger(__name__)

#: Flags of the one compile (``-O1``: most of ``-O2``'s speed on this straight-line code in a
#: third of the time; measured on the DBS scene's problem, 3.9 MB of C: ``-O1`` compiles in about
#: 20 s of CPU and steps in 1.06 ms median, ``-O0`` in 6 s and 1.55 ms, symbolic 2.41 ms).
COMPILE_FLAGS = ("-O1", "-shared", "-fPIC")
#: Set ``NEEDLE_OPT_MPC_CODEGEN=0`` to keep the symbolic solvers.
_SWITCH = "NEEDLE_OPT_MPC_CODEGEN"

_warned = False
#: Compile time of each library this process compiled, s (wall), by file name.
compile_seconds: dict[str, float] = {}


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _fallback(reason: str) -> None:
    global _warned
    if not _warned:
        log.warning("the MPC runs its symbolic CasADi functions (%s)", reason)
        _warned = True


def _source(solver: Any, name: str) -> str:
    generator = ca.CodeGenerator(name, {"with_header": False})
    generator.add(solver.oracle())
    for function in solver.get_function():
        generator.add(solver.get_function(function))
    return generator.dump()


def _exclusive(handle: Any) -> None:
    """Block until this process holds an exclusive lock on ``handle`` (no-op without ``fcntl``)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: concurrent compiles stay correct (atomic rename), only wasteful
        return
    fcntl.flock(handle.fileno(), fcntl.LOCK_EX)


def _compile(compiler: str, source: str, folder: FilePath, library: FilePath) -> None:
    log.warning("compiling the MPC problem's C code once (about a minute, then cached in %s; NEEDLE_OPT_MPC_CODEGEN=0 skips it)", folder)
    with tempfile.TemporaryDirectory(dir=folder) as scratch:
        c_file = FilePath(scratch) / f"{library.stem}.c"
        c_file.write_text(source)
        partial = FilePath(scratch) / library.name
        t0 = time.perf_counter()
        subprocess.run([compiler, *COMPILE_FLAGS, str(c_file), "-o", str(partial), "-lm"], check=True, capture_output=True)
        compile_seconds[library.name] = time.perf_counter() - t0
        os.replace(partial, library)  # atomic: a process never loads half a file
    log.info("compiled %s in %.1f s", library, compile_seconds[library.name])


def compiled_nlpsol(name: str, plugin: str, solver: Any, options: dict[str, Any], externals: tuple[str, ...] = ()) -> Any:
    """``solver`` (an ``nlpsol`` built from expressions) loaded from compiled code, or ``None``.

    Parameters
    ----------
    name : str
        Name of the new solver (a C identifier).
    plugin : str
        The ``nlpsol`` plugin (``"sqpmethod"``, ``"ipopt"``).
    solver : casadi.Function
        The symbolic solver; its problem and derivative functions are what gets compiled.
    options : dict
        The solver's options; each option named in ``externals`` (a function the solver calls,
        such as ``"hess_lag"``) is replaced by its compiled copy.
    externals : tuple of str
        Option names whose function is part of the generated code.

    Returns
    -------
    casadi.Function or None
        ``None`` (with one log line per process) when codegen is switched off, no C compiler is
        found, or compiling or loading fails.
    """
    if os.environ.get(_SWITCH, "1") == "0":
        return None
    compiler = _compiler()
    if compiler is None:
        _fallback("no C compiler found")
        return None
    try:
        source = _source(solver, name)
        key = hashlib.sha256("\0".join([source, compiler, *COMPILE_FLAGS, ca.__version__]).encode()).hexdigest()[:24]
        folder = cache_dir() / "casadi"
        library = folder / f"{name}-{key}.so"
        if not library.exists():
            folder.mkdir(parents=True, exist_ok=True)
            with open(folder / f"{name}-{key}.lock", "w") as lock:
                _exclusive(lock)  # workers starting together: one compiles, the others wait and load
                if not library.exists():
                    _compile(compiler, source, folder, library)
        loaded = dict(options)
        for option in externals:
            loaded[option] = ca.external(options[option].name(), str(library))
        return ca.nlpsol(name, plugin, str(library), loaded)
    except (OSError, RuntimeError, subprocess.CalledProcessError) as error:
        _fallback(f"compiling its C code failed: {str(error).splitlines()[0] if str(error) else type(error).__name__}")
        return None
