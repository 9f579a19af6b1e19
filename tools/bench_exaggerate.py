#!/usr/bin/env python
"""Benchmark: offline exaggeration speed (frames per second of exaggerate_take on a whole take, what
`streamer exaggerate` runs) and the per-frame cost of the live pipeline (p50, p99 of Pipeline.push), for every
causal method, in one process. `uniform` (one multiply-add per marker) is the floor the others compare with.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_exaggerate.py [--take tests/data/animface/JawMoCap.c3d]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from streamer.core.calibration import calibrate  # noqa: E402
from streamer.core.frames import MarkerFrame  # noqa: E402
from streamer.core.methods import METHODS  # noqa: E402
from streamer.core.pipeline import Pipeline, exaggerate_take  # noqa: E402
from streamer.formats.takes import read_take  # noqa: E402

DEFAULT_TAKE = Path(__file__).resolve().parents[1] / "tests" / "data" / "animface" / "JawMoCap.c3d"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--take", type=Path, default=DEFAULT_TAKE)
    ap.add_argument("--components", type=int, nargs="+", default=[8, 16])
    ap.add_argument("--methods", default=",".join(m for m, cls in METHODS.items() if cls.causal))
    args = ap.parse_args(argv)
    if not args.take.exists():
        print(f"no take at {args.take}; pass --take")
        return 2
    take = read_take(args.take)
    print(f"take {args.take.name}: {take.n_frames} frames x {take.n_markers} markers; Θ = 1.5")
    print(f"{'method':16s} {'rank':>4s} {'exaggerate fps':>15s} {'push p50 us':>12s} {'push p99 us':>12s} {'max us':>9s}")
    for name in args.methods.split(","):
        ranks = args.components if METHODS[name].uses_nmf else [0]
        for rank in ranks:
            cal = calibrate(take, method=name, components=max(rank, 1), neutral=(0, 30), max_iter=200)
            t = time.perf_counter()
            exaggerate_take(take, cal, 1.5)
            fps = take.n_frames / (time.perf_counter() - t)
            pipe = Pipeline(cal, rate=1.5)
            times = np.empty(take.n_frames)
            for i, positions in enumerate(take.frames):
                frame = MarkerFrame(i, i / take.rate, positions)
                t = time.perf_counter()
                pipe.push(frame)
                times[i] = time.perf_counter() - t
            p50, p99 = np.percentile(times, [50, 99]) * 1e6
            print(f"{name:16s} {rank or '-':>4} {fps:15.0f} {p50:12.0f} {p99:12.0f} {times.max() * 1e6:9.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
