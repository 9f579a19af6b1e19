"""The compiled kernels: where numba caches them, and their warm-up.

The per-frame kernels (projection, selective step, head fit, lip guard, muscle solve, torn-skin test, a whole
face's guarded muscle sums and jaw turn, the eyelids' guard) are compiled by numba on first use and cached on disk.
Compiling them all takes about a minute of CPU; loading them from the cache about a second. A live daemon must not
pay either on its first frame: :func:`warm_up` runs every kernel once, through the real code paths (a tiny
synthetic performance on the built-in rig, with gaps, through ``calibrate``, ``Pipeline.push`` with the muscle
solve, frozen and running statistics, gap filling), so that every specialisation the live and offline paths use is
compiled or loaded before it returns. Nothing is read from or written to the caller's files; the rig is the
built-in one.

**Where the cache lives.** numba checks a cached function against its own source file only, while a kernel's
machine code holds the kernels it calls, compiled in: after an update that changes ``nmf.py`` but not
``methods.py`` (a ``git pull`` does exactly that), numba's default cache beside the modules would go on running
the old projection inside the selective step, with no error. So the package keys the cache by its sources
(:func:`use_source_keyed_cache`, called when ``streamer`` is imported): a directory named after a hash of every
``.py`` file of the folders that hold kernels (:data:`COMPILED_SOURCES`), under ``NUMBA_CACHE_DIR`` if that is
set, else under the user's cache directory (``$XDG_CACHE_HOME`` or ``~/.cache``, then ``streamer/numba``; the temp
folder if there is none). Any change to those sources gives a new directory; the few most recently used are kept,
and older ones are removed once unused for a week. A program that imports streamer and has numba kernels of its
own shares the setting (``NUMBA_CACHE_DIR`` is process-wide): its kernels are cached in the same directory.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import sys
from pathlib import Path

#: How many source-keyed cache directories are kept under the cache's base (the newest; one each for the last few
#: versions a machine ran, e.g. two checkouts side by side).
KEPT_CACHES = 4
_PACKAGE = Path(__file__).resolve().parents[1]
#: The folders whose sources key the cache: every compiled kernel is in them and uses only code and constants from
#: them (``core`` is pure and imports nothing above it; ``formats`` holds the outputs' kernels). An edit elsewhere
#: (the command line, the daemon) keeps the compiled kernels, which a minute of compilation at the next start
#: would otherwise pay for.
COMPILED_SOURCES = (_PACKAGE / "core", _PACKAGE / "formats")


def source_key(folders=COMPILED_SOURCES) -> str:
    """A hash of every ``.py`` file under ``folders`` (paths and contents), in a fixed order."""
    digest = hashlib.sha256()
    for folder in folders:
        folder = Path(folder)
        for path in sorted(folder.rglob("*.py")):
            relative = path.relative_to(folder.parent).as_posix()
            if "__pycache__" in relative:
                continue
            try:
                content = path.read_bytes()
            except OSError:     # an editor's lock link (.#nmf.py), a file removed while a checkout runs
                continue
            digest.update(relative.encode() + b"\0" + content + b"\0")
    return digest.hexdigest()[:16]


def use_source_keyed_cache(environ=os.environ, folders=COMPILED_SOURCES) -> Path | None:
    """Point numba's cache at a directory keyed by the kernels' sources (see the module's docstring), through
    ``NUMBA_CACHE_DIR`` (so the daemon's worker processes share it) and, if numba is already imported, its
    config. Returns the directory, or None if none could be made anywhere (a warning says so: numba's own cache
    beside the modules is then used, with its stale-callee hazard)."""
    name = f"streamer-{source_key(folders)}"
    given = environ.get("NUMBA_CACHE_DIR", "")
    # A directory set by the process that started this one is that process's keyed directory (another version's,
    # if the sources changed since): its base is the folder it is in.
    base = None
    if given:
        given_path = Path(given)
        base = given_path.parent if _KEYED.fullmatch(given_path.name) else given_path
    directory = None
    for candidate, shared in ([(base, False)] if base is not None else _default_bases(environ)):
        try:
            if shared and not _private_folder(candidate):
                continue
            (candidate / name).mkdir(parents=True, exist_ok=True)
            os.utime(candidate / name)      # its modification time says when it was last used (see pruning)
        except OSError:
            continue
        directory = candidate / name
        break
    if directory is None:
        import logging

        logging.getLogger(__name__).warning("no folder for the compiled kernels' cache could be made (%s): numba's "
                                            "cache beside the modules is used", base or "user cache, temp")
        return None
    _remove_old_caches(directory)
    environ["NUMBA_CACHE_DIR"] = str(directory)
    config = sys.modules.get("numba.core.config")
    if config is not None:
        config.CACHE_DIR = str(directory)
    return directory


#: A source-keyed directory's name (and nothing else under the base is ever removed).
_KEYED = re.compile(r"streamer-[0-9a-f]{16}")
#: A keyed directory is removed only once it has not been used for this long, whatever its rank (another
#: checkout's daemon may still be running from it).
IDLE_BEFORE_REMOVAL_S = 7 * 24 * 3600


def _default_bases(environ) -> list[tuple[Path, bool]]:
    """Where the cache goes when NUMBA_CACHE_DIR is not set, each with whether the folder it is in is shared
    with other users: the user's cache folder, else the temp folder."""
    bases = []
    try:
        home_cache = Path(environ.get("XDG_CACHE_HOME") or "")
        if not home_cache.is_absolute():    # unset, or relative: the XDG specification says to ignore it then
            home_cache = Path.home() / ".cache"
        bases.append((home_cache / "streamer" / "numba", False))
    except (RuntimeError, KeyError):     # no home folder (a container's user without a passwd entry)
        pass
    import tempfile

    user = os.getuid() if hasattr(os, "getuid") else "user"
    bases.append((Path(tempfile.gettempdir()) / f"streamer-numba-{user}", True))
    return bases


def _private_folder(folder: Path) -> bool:
    """Makes ``folder`` (mode 0700) if it is not there; whether it is a folder of this user's that no one else
    may write to. A cache folder in the shared temp folder is refused otherwise: numba unpickles its index files,
    so whoever made the folder first (its name is predictable) could have planted code there."""
    import stat

    try:
        folder.mkdir(mode=0o700)
    except FileExistsError:
        pass
    info = os.lstat(folder)
    mine = not hasattr(os, "getuid") or info.st_uid == os.getuid()
    if stat.S_ISDIR(info.st_mode) and mine and not info.st_mode & 0o022:
        return True
    import logging

    logging.getLogger(__name__).warning("%s is not a private folder of this user's: not used for the compiled "
                                        "kernels' cache", folder)
    return False


def _remove_old_caches(current: Path) -> None:
    """Remove the source-keyed directories beside ``current`` beyond the :data:`KEPT_CACHES` most recently used,
    if they have not been used for :data:`IDLE_BEFORE_REMOVAL_S`."""
    import time

    try:
        others = [p for p in current.parent.iterdir() if _KEYED.fullmatch(p.name) and p != current]
        used = sorted(((p.stat().st_mtime, p) for p in others), reverse=True)
    except OSError:
        return
    now = time.time()
    for last_used, old in used[KEPT_CACHES - 1:]:
        if now - last_used >= IDLE_BEFORE_REMOVAL_S:
            shutil.rmtree(old, ignore_errors=True)


def warm_up() -> float:
    """Compile (or load from the cache) every per-frame kernel; returns the seconds it took."""
    import time

    import numpy as np

    from streamer.core.calibration import calibrate
    from streamer.core.nmf import fit_nmf
    from streamer.core.frames import MarkerFrame
    from streamer.core.meshcheck import MeshChecker, _mark_inside
    from streamer.core.muscles import _channel_sum, _guarded_row_sums, _turn_about_hinge
    from streamer.core.pipeline import Pipeline
    from streamer.core.solve import ContractionSolver
    from streamer.core.synth import SynthConfig, synthesize
    from streamer.core.take import Take
    from streamer.core.warp import _guard_lids
    from streamer.rigs import load_rig

    started = time.perf_counter()
    rig = load_rig("streamer-face")
    synth = synthesize(rig, SynthConfig(seconds=2.0, fps=30.0, gaps_per_marker_minute=300.0, neutral_seconds=0.5))
    take = Take(markers=tuple(synth.markers), frames=synth.frames, rate=synth.rate)
    cal = calibrate(take, components=2, neutral=(0, 10), max_iter=3)
    # The take has gaps, so its NMF ran masked: the sweep's unmasked specialisations too, each with the sweeps whose
    # divergence is evaluated and those whose is not.
    fit_nmf(np.linspace(0.1, 1.0, 12 * 40).reshape(12, 40), 2, max_iter=3, check_every=2)
    solver = ContractionSolver(rig, cal.markers, cal.neutral)
    frames = np.ascontiguousarray(take.frames, dtype=np.float64)
    for stats, fill_gaps in (("frozen", False), ("running", True)):
        pipeline = Pipeline(cal, rate=1.5, stats=stats, solver=solver, fill_gaps=fill_gaps)
        for i, positions in enumerate(frames):
            pipeline.push(MarkerFrame(i, i / take.rate, positions))
    # The torn-skin test of the contraction limiter (``serve --intact``), on one triangle: the kernel's types are
    # the rig's, and building the rig's checker here would cost every daemon start, --intact or not.
    triangle = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    MeshChecker(triangle, np.array([[0, 1, 2]]), np.ones(3, bool)).faulty_vertices(triangle)
    _mark_inside(triangle, np.array([[0, 1]]), np.zeros(3), np.ones(1), np.zeros(3, dtype=np.bool_))
    # ... and what it deforms the rig's whole face with (the guarded muscle sums, the jaw's turn), on one point.
    index, value = np.zeros(2, dtype=np.intp), np.ones(1)
    _guarded_row_sums(index, value, index[:1], index[:1], value, value, np.empty(1))
    _channel_sum(value, np.ones((1, 2)))
    _turn_about_hinge(triangle, index[:1], np.ones(3), 0.1, np.zeros(3), np.array([1.0, 0.0, 0.0]),
                      np.empty_like(triangle))
    # ... and the lid guard it applies to each face it checks (the pictures' too), with nothing to move.
    none, no_index = np.zeros(0), np.zeros(0, dtype=np.int64)
    _guard_lids(np.zeros((1, 3)), no_index, no_index, none, 1.0, no_index, no_index, np.zeros((1, 3)), none, none,
                none)
    return time.perf_counter() - started
