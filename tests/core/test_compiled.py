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


def test_caches_of_other_versions_are_removed_once_unused_for_a_week(tmp_path):
    import os
    import time

    from streamer.core.compiled import IDLE_BEFORE_REMOVAL_S, KEPT_CACHES, use_source_keyed_cache

    package = _two_module_package(tmp_path)
    environ = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    base = tmp_path / "cache" / "streamer" / "numba"

    def version(number):
        (package / "callee.py").write_text(_CALLEE.format(number))
        directory = use_source_keyed_cache(dict(environ), [package])
        assert directory.parent == base
        return directory

    made = [version(v) for v in range(KEPT_CACHES + 2)]
    assert sorted(base.iterdir()) == sorted(made)           # all used within the week: none removed
    now = time.time()
    for age, directory in enumerate(reversed(made), start=1):  # the first made, the longest unused
        os.utime(directory, (now, now - IDLE_BEFORE_REMOVAL_S - age * 3600))
    newest = version(99)
    # the newest and the KEPT_CACHES - 1 used most recently stay, whatever their age
    assert sorted(base.iterdir()) == sorted([newest, *made[-(KEPT_CACHES - 1):]])
    # using an old version again marks it used: it is not removed
    (package / "callee.py").write_text(_CALLEE.format(KEPT_CACHES + 1))
    assert use_source_keyed_cache(dict(environ), [package]) == made[-1]
    (base / "streamer-not-a-key").mkdir()                   # nothing but keyed directories is ever removed
    version(100)
    assert (base / "streamer-not-a-key").is_dir()


def test_the_directory_a_parent_process_chose_is_kept_or_its_base_used(tmp_path):
    """A daemon's worker inherits NUMBA_CACHE_DIR: the same sources keep it; other sources (an update between the
    two starts) get a directory beside it, not inside it."""
    from streamer.core.compiled import use_source_keyed_cache

    package = _two_module_package(tmp_path)
    chosen = use_source_keyed_cache({"XDG_CACHE_HOME": str(tmp_path / "cache")}, [package])
    assert use_source_keyed_cache({"NUMBA_CACHE_DIR": str(chosen)}, [package]) == chosen
    (package / "callee.py").write_text(_CALLEE.format(7))
    other = use_source_keyed_cache({"NUMBA_CACHE_DIR": str(chosen)}, [package])
    assert other.parent == chosen.parent and other != chosen
    # a NUMBA_CACHE_DIR of the user's own is the base
    assert use_source_keyed_cache({"NUMBA_CACHE_DIR": str(tmp_path / "mine")}, [package]).parent == tmp_path / "mine"


def test_without_a_user_cache_folder_the_temp_folder_is_used(tmp_path, monkeypatch):
    import tempfile

    from streamer.core.compiled import use_source_keyed_cache

    package = _two_module_package(tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    (tmp_path / "file").write_text("")                      # a cache "folder" below a file cannot be made
    directory = use_source_keyed_cache({"XDG_CACHE_HOME": str(tmp_path / "file")}, [package])
    assert directory is not None and directory.parent.parent == tmp_path / "tmp"


def test_a_file_that_cannot_be_read_leaves_the_key_as_it_was(tmp_path):
    """An editor's lock link (``.#nmf.py``, a link to nowhere) or a file removed while the sources are read no
    longer makes ``import streamer`` fail: what cannot be read is left out of the key."""
    from streamer.core.compiled import source_key

    package = _two_module_package(tmp_path)
    before = source_key([package])
    (package / ".#callee.py").symlink_to(tmp_path / "user@host.4242")
    assert source_key([package]) == before


def test_a_temp_folder_that_is_not_the_users_own_is_not_used(tmp_path, monkeypatch, caplog):
    """With no home cache, the cache goes to the temp folder under a predictable name: a folder there that others
    may write to (made first by someone else, who could have planted index files numba unpickles) is refused, and
    one this process makes is private (0700)."""
    import os
    import stat
    import tempfile

    from streamer.core import compiled

    package = _two_module_package(tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(compiled.Path, "home", classmethod(lambda cls: (_ for _ in ()).throw(RuntimeError)))
    shared = tmp_path / "tmp" / f"streamer-numba-{os.getuid()}"
    shared.mkdir(mode=0o777)
    shared.chmod(0o777)
    assert compiled.use_source_keyed_cache({}, [package]) is None
    assert "not a private folder" in caplog.text and not list(shared.iterdir())
    shared.rmdir()
    shared.symlink_to(tmp_path)                              # a link in its place: refused too
    assert compiled.use_source_keyed_cache({}, [package]) is None
    shared.unlink()
    directory = compiled.use_source_keyed_cache({}, [package])
    assert directory.parent == shared and stat.S_IMODE(shared.stat().st_mode) == 0o700
