#!/usr/bin/env python
"""One side of a same-run comparison: run the per-frame pipeline of the streamer checkout at ``--root`` on a take
and print its timings as one JSON line. The benchmarks (bench_daemon.py, bench_exaggerate.py) start it once for
this checkout and once for the peer (today's code checked out beside it, e.g. ``git worktree add ../baseline
7475aeb``), alternately, so both see the same machine state; each side imports only its own code.

    .venv/bin/python tools/process_frames.py --root . --calibration cal.npz --take JawMoCap.c3d [--solve]
        [--stats running] [--interval-ms 16] [--frames N] [--mode push|exaggerate] [--save out.npz]

``push``: ``Pipeline.push`` per frame (with the rig's solver when ``--solve``: the calibration's rig, adapted as
``serve`` adapts it), timed frame by frame; with ``--interval-ms`` the process sleeps between frames as a daemon
at that rate does, so the caches are cold. ``exaggerate``: ``exaggerate_take`` on the whole take (what ``streamer
exaggerate`` runs), frames per second. ``--save`` writes the outputs (exaggerated markers, weights,
contractions, the solve's residual) for a comparison of results.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, required=True, help="checkout whose streamer package to import")
    ap.add_argument("--calibration", type=Path, required=True)
    ap.add_argument("--take", type=Path, required=True)
    ap.add_argument("--solve", action="store_true", help="solve the rig's contractions too")
    ap.add_argument("--stats", default="running", choices=("running", "frozen"))
    ap.add_argument("--interval-ms", type=float, default=0.0, help="sleep between frames (cold caches)")
    ap.add_argument("--frames", type=int, default=0, help="frames to process (0: the whole take)")
    ap.add_argument("--mode", default="push", choices=("push", "exaggerate"))
    ap.add_argument("--save", type=Path, help="write the outputs to this .npz")
    args = ap.parse_args(argv)
    root = args.root.resolve()
    sys.path.insert(0, str(root))
    import numpy as np

    import streamer
    from streamer.core.frames import MarkerFrame
    from streamer.core.pipeline import Pipeline, exaggerate_take
    from streamer.formats.calibration import load_calibration
    from streamer.formats.takes import read_take

    if not Path(streamer.__file__).resolve().is_relative_to(root):
        raise SystemExit(f"imported {streamer.__file__}, not the checkout at {root}")
    take = read_take(args.take)
    cal = load_calibration(args.calibration)
    if args.mode == "exaggerate":
        exaggerate_take(take, cal, 1.5)  # first run: compiles and warms what the process caches
        started = time.perf_counter()
        out = exaggerate_take(take, cal, 1.5)
        elapsed = time.perf_counter() - started
        if args.save:
            np.savez(args.save, exaggerated=out.frames)
        print(json.dumps({"frames": take.n_frames, "seconds": elapsed, "fps": take.n_frames / elapsed}))
        return 0

    solver = None
    if args.solve:
        from streamer.core.adaptation import performer_rig
        from streamer.core.solve import ContractionSolver
        from streamer.rigs import load_rig

        rig, _ = performer_rig(load_rig("streamer-face"), cal.rig_adaptation)
        solver = ContractionSolver(rig, cal.markers, cal.neutral)
    frames = take.reorder(cal.markers).frames
    if args.frames:
        frames = frames[: args.frames]
    pipeline = Pipeline(cal, rate=1.5, stats=args.stats, solver=solver)
    clock = time.perf_counter_ns
    times = np.empty(len(frames))
    results = []
    pause = args.interval_ms / 1e3
    for i, positions in enumerate(frames):
        if pause:
            time.sleep(pause)
        start = clock()
        result = pipeline.push(MarkerFrame(i, i / take.rate, positions))
        times[i] = clock() - start
        results.append(result)
    ms = times[10:] / 1e6  # the first frames compile and warm caches up
    p50, p99 = np.percentile(ms, [50, 99])
    report = {"frames": len(frames), "p50_ms": float(p50), "p99_ms": float(p99), "max_ms": float(ms.max())}
    residual = np.zeros(len(results))
    if solver is not None:
        # The solve's residual per frame: squared distance of the rig's markers (under the solved contractions,
        # mapped back to the performer) to the exaggerated markers, over the markers the solve uses.
        residual = np.array([np.nansum((solver.forward(r.contractions) - r.exaggerated_head) ** 2) for r in results])
        report["residual_sum"] = float(residual.sum())
    if args.save:
        np.savez_compressed(args.save, exaggerated=np.array([r.exaggerated for r in results]),
                            weights=np.array([r.weights for r in results]),
                            contractions=np.array([r.contractions if r.contractions is not None else []
                                                   for r in results]),
                            residual=residual)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
