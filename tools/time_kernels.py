#!/usr/bin/env python
"""Each compiled stage of a live frame, timed warm (wall time per call, p50 over a whole take, best of
``--rounds`` passes): the head fit, the selective step (projection, statistics, expander, slew limit), the lip
guard, the way back to capture space, the muscle solve; for the streamer checkout at ``--root`` (a peer checkout,
e.g. ``git worktree add ../base 54b7875``, run once with each root).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/time_kernels.py --calibration CAL.npz [--root ../base]

The stages are called as ``Pipeline.push`` calls them, on the JawMoCap take by default, statistics running, Θ 1.5,
the calibration's adapted rig solved. A tight loop: this is each kernel's floor, not what a daemon that sleeps
between frames sees (tools/bench_daemon.py's cold rows).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=REPO, help="the checkout whose kernels are timed")
    ap.add_argument("--calibration", type=Path, required=True)
    ap.add_argument("--take", type=Path, default=REPO / "tests" / "data" / "animface" / "JawMoCap.c3d")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(args.root.resolve()))
    import numpy as np

    from streamer.core.adaptation import performer_rig
    from streamer.core.pipeline import Pipeline
    from streamer.core.solve import ContractionSolver
    from streamer.core.stabilise import capture_into
    from streamer.formats.calibration import load_calibration
    from streamer.formats.takes import read_take
    from streamer.rigs import load_rig

    cal = load_calibration(args.calibration)
    take = read_take(args.take)
    rig, _ = performer_rig(load_rig("streamer-face"), cal.rig_adaptation)
    frames = np.ascontiguousarray(take.reorder(cal.markers).frames, dtype=np.float64)
    clock = time.perf_counter_ns
    stages = ("head fit", "selective step", "lip guard", "back to capture space", "muscle solve")
    best = {stage: float("inf") for stage in stages}
    for _ in range(args.rounds + 1):                          # the first pass compiles or loads the kernels
        pipeline = Pipeline(cal, rate=1.5, stats="running", solver=ContractionSolver(rig, cal.markers, cal.neutral))
        times = {stage: [] for stage in stages}
        for i, positions in enumerate(frames):
            t0 = clock()
            clean, head = np.empty_like(positions), np.empty_like(positions)
            r, t = np.empty((3, 3)), np.empty(3)
            pipeline._stabiliser.clean_pose_into(positions, pipeline._pose, clean, r, t, head)
            pipeline._pose = (r, t)
            t1 = clock()
            out_head = pipeline._exaggerator.step(head, pipeline._marker_rates, i / take.rate)
            t2 = clock()
            if pipeline._lip_guard is not None:
                pipeline._lip_guard.apply(head, out_head)
            t3 = clock()
            capture_into(out_head, r, t, np.empty_like(out_head), np.empty((4, 4)))
            t4 = clock()
            pipeline.solver.solve(out_head)
            t5 = clock()
            for stage, ns in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                times[stage].append(ns)
        for stage in stages:
            best[stage] = min(best[stage], float(np.median(times[stage])) / 1e3)
    print(f"# {args.root.resolve().name}: {len(frames)} frames of {args.take.name}, p50 µs a call, best of "
          f"{args.rounds}; load {os.getloadavg()[0]:.2f}\n")
    print("| stage | p50 µs |\n|---|---|")
    for stage in stages:
        print(f"| {stage} | {best[stage]:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
