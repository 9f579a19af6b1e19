"""The compiled per-frame kernels' warm-up.

The per-frame kernels (projection, selective step, head fit, lip guard, muscle solve, torn-skin test, a whole
face's guarded muscle sums and jaw turn, the eyelids' guard) are compiled by numba on first use and cached beside
their modules (``__pycache__``; ``NUMBA_CACHE_DIR`` moves the cache, e.g. for a read-only install). Compiling them
all takes about a minute of CPU; loading them from the cache about a second. A live daemon must not pay either on its
first frame: :func:`warm_up` runs every kernel once, through the real code paths (a tiny synthetic performance on
the built-in rig, with gaps, through ``calibrate``, ``Pipeline.push`` with the muscle solve, frozen and running
statistics, gap filling), so that every specialisation the live and offline paths use is compiled or loaded
before it returns. Nothing is read from or written to the caller's files; the rig is the built-in one.
"""

from __future__ import annotations

import numpy as np


def warm_up() -> float:
    """Compile (or load from the cache) every per-frame kernel; returns the seconds it took."""
    import time

    from streamer.core.calibration import calibrate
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
