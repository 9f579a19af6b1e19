#!/usr/bin/env python
"""Benchmark: offline exaggeration speed (frames per second of exaggerate_take on a whole take, what
`streamer exaggerate` runs) and the per-frame cost of the live pipeline (p50, p99 of Pipeline.push), for every
causal method, in one process. `uniform` (one multiply-add per marker) is the floor the others compare with.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_exaggerate.py [--take tests/data/animface/JawMoCap.c3d]
        [--baseline ../perf-baseline] [--jobs-takes 4]

With ``--baseline`` (a peer checkout, e.g. today's code: ``git worktree add ../perf-baseline 7475aeb``) it first
prints the whole-take frames per second of ``exaggerate_take`` with the default method for this checkout and the
peer, each in its own process (tools/process_frames.py), alternating three times, and whether the outputs are
equal; then the wall time of ``streamer exaggerate`` on ``--jobs-takes`` copies of the take with ``--jobs`` 1 and
2 (process start and file I/O included), and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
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
    ap.add_argument("--baseline", type=Path, help="peer checkout to compare the default method's speed with")
    ap.add_argument("--jobs-takes", type=int, default=4, help="copies of the take for the --jobs scaling")
    args = ap.parse_args(argv)
    if not args.take.exists():
        print(f"no take at {args.take}; pass --take")
        return 2
    take = read_take(args.take)
    if args.baseline:
        compare_with_peer(args.take, take, args.baseline, args.jobs_takes)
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


def compare_with_peer(take_path: Path, take, baseline: Path, n_takes: int) -> None:
    from streamer.formats.calibration import save_calibration

    repo = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        cal_path = folder / "cal.npz"
        save_calibration(calibrate(take, neutral=(0, 30)), cal_path)   # the default method, as `calibrate` runs it
        sides = {"this checkout": repo, f"peer {baseline.name}": baseline}
        fps = {name: [] for name in sides}
        for round_ in range(3):
            for name, root in sides.items():
                out = subprocess.run([sys.executable, str(repo / "tools" / "process_frames.py"), "--root", str(root),
                                      "--calibration", str(cal_path), "--take", str(take_path), "--mode",
                                      "exaggerate", "--save", str(folder / f"{round_}-{root.name}.npz")],
                                     capture_output=True, text=True, check=True)
                fps[name].append(json.loads(out.stdout.strip().splitlines()[-1])["fps"])
        ours, peer = (np.load(folder / f"0-{root.name}.npz")["exaggerated"] for root in sides.values())
        print(f"## Offline, {take_path.name} ({take.n_frames} frames), default method, exaggerate_take\n")
        print("| side | frames/s (median of 3) | runs |")
        print("|---|---|---|")
        for name, values in fps.items():
            print(f"| {name} | {np.median(values):.0f} | {', '.join(f'{v:.0f}' for v in values)} |")
        print(f"\nRatio {np.median(fps['this checkout']) / np.median(fps[f'peer {baseline.name}']):.1f}x; largest"
              f" output difference {np.nanmax(np.abs(ours - peer)):.2e} mm,"
              f" same missing markers: {bool(np.array_equal(np.isnan(ours), np.isnan(peer)))}")
        # Takes long enough that the work, not each worker's start (imports, the compiled kernels from the cache),
        # is what is measured: the real take looped 10 times (15,900 frames, 2.2 minutes at 120 Hz).
        from streamer.formats.takes import write_take

        long_take = take.replace(frames=np.concatenate([take.frames] * 10))
        takes = []
        for i in range(n_takes):
            takes.append(folder / f"take{i}.npz")
            write_take(long_take, takes[-1])
        print(f"\n## streamer exaggerate on {n_takes} takes of {long_take.n_frames} frames at once (wall time, process"
              " start and I/O included)\n")
        print("| --jobs | seconds | frames/s |")
        print("|---|---|---|")
        for jobs in (1, 2):
            started = time.perf_counter()
            subprocess.run([sys.executable, "-m", "streamer", "-q", "exaggerate", *map(str, takes), "-c", str(cal_path),
                            "-o", str(folder / f"out{jobs}"), "--jobs", str(jobs)], check=True, capture_output=True,
                           cwd=repo)
            seconds = time.perf_counter() - started
            print(f"| {jobs} | {seconds:.2f} | {n_takes * long_take.n_frames / seconds:.0f} |")
        print(f"\nLoad average: {os.getloadavg()[0]:.2f}\n")


if __name__ == "__main__":
    raise SystemExit(main())
