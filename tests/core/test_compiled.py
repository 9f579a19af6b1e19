"""The warm-up compiles every per-frame kernel through the real code paths, so a live daemon's first frame does
not compile anything."""

from __future__ import annotations


def test_warm_up_compiles_every_per_frame_kernel():
    from streamer.core import lips, methods, nmf, solve, stabilise
    from streamer.core.compiled import warm_up

    warm_up()
    kernels = {
        "projection": nmf._kl_project, "selective step": methods._selective_frame,
        "head fit": stabilise._clean_head_frame, "capture": stabilise.capture_into, "lip guard": lips._guard_lips,
        "solve targets": solve._hinge_targets, "Gauss-Newton": solve._gauss_newton,
        "gap filling split": methods._split_displacement,
    }
    not_compiled = [name for name, kernel in kernels.items() if not kernel.signatures]
    assert not not_compiled


# A package of two modules, one kernel calling the other, for the cache tests: numba compiles the callee into the
# caller's machine code.
_CALLEE = "from numba import njit\n\n\n@njit(cache=True)\ndef value():\n    return {}\n"
_CALLER = "from numba import njit\n\nfrom pkg.callee import value\n\n\n@njit(cache=True)\ndef call():\n    return value()\n"
_RUN_KEYED = """
import os, sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from streamer.core.compiled import use_source_keyed_cache
os.environ["NUMBA_CACHE_DIR"] = str(use_source_keyed_cache({"XDG_CACHE_HOME": sys.argv[2]}, [Path(sys.argv[1]) / "pkg"]))
from pkg.caller import call
print(call())
"""
_RUN_DEFAULT = """
import sys
sys.path.insert(0, sys.argv[1])
from pkg.caller import call
print(call())
"""


def _two_module_package(root):
    package = root / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "callee.py").write_text(_CALLEE.format(1))
    (package / "caller.py").write_text(_CALLER)
    return package


def _run(script, root, cache, environ):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", script, str(root), str(cache)], capture_output=True, text=True,
                          env=environ, timeout=120)
    assert done.returncode == 0, done.stderr
    return int(done.stdout.split()[-1])


def test_a_kernel_whose_callee_changed_in_another_module_is_compiled_again(tmp_path):
    """After an update that changes only the callee's module, the caller runs the new callee (the source-keyed
    cache), where numba's own cache beside the modules keeps running the old one."""
    import os

    environ = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    keyed, default = tmp_path / "keyed", tmp_path / "default"
    for root in (keyed, default):
        root.mkdir()
        _two_module_package(root)
    assert _run(_RUN_KEYED, keyed, tmp_path / "cache", environ) == 1
    (keyed / "pkg" / "callee.py").write_text(_CALLEE.format(2))
    assert _run(_RUN_KEYED, keyed, tmp_path / "cache", environ) == 2
    assert len(list((tmp_path / "cache" / "streamer" / "numba").iterdir())) == 2   # one directory per version

    # The reason for it: numba's default cache, the same two steps.
    assert _run(_RUN_DEFAULT, default, tmp_path / "unused", environ) == 1
    (default / "pkg" / "callee.py").write_text(_CALLEE.format(2))
    if _run(_RUN_DEFAULT, default, tmp_path / "unused", environ) == 2:
        import pytest

        pytest.skip("numba now compiles a caller again when its callee's module changes; the keyed cache is moot")


def test_only_the_newest_source_keyed_caches_are_kept(tmp_path):
    import time

    from streamer.core.compiled import KEPT_CACHES, use_source_keyed_cache

    package = _two_module_package(tmp_path)
    made = []
    for version in range(KEPT_CACHES + 2):
        (package / "callee.py").write_text(_CALLEE.format(version))
        environ = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
        made.append(use_source_keyed_cache(environ, [package]))
        assert environ["NUMBA_CACHE_DIR"] == str(made[-1])
        time.sleep(0.01)                                     # distinct modification times
    left = sorted((tmp_path / "cache" / "streamer" / "numba").iterdir())
    assert left == sorted(made[-KEPT_CACHES:])
    # A process started by one that chose the directory (a daemon's worker) keeps it, not a directory inside it.
    environ = {"NUMBA_CACHE_DIR": str(made[-1])}
    assert use_source_keyed_cache(environ, [package]) == made[-1]
