#!/usr/bin/env python3
"""Per-frame cost of the contraction solve, beside scipy's bounded least squares on the same frames.

Frames: the built-in synthetic take (head frame, 0.1 mm noise, occlusion gaps) on the rig as built and, when
tests/data is there, the two AnimFace takes exaggerated at Θ = 1.5 by the live pipeline, in the head frame, on
the rig adapted to the performer by the calibration (as ``streamer solve`` runs them). For each frame set:

* ``ContractionSolver``: the solve the pipeline runs (Gauss-Newton over the jaw's rotation, active-set box QP,
  warm start from the previous frame);
* ``ContractionSolver linearised``: the same solver on the linearised problem (one box QP, normal matrix
  precomputed);
* ``scipy lsq_linear`` (``bvls`` and ``trf``) on exactly that linearised problem (``ContractionSolver
  .linear_problem``; building it is not timed), and how far its answer is from ours.

Run:  OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_solve.py [--frames N]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy: one thread, as the daemon's solve runs

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import lsq_linear  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DATA = REPO / "tests" / "data" / "animface"

from streamer.core.solve import ContractionSolver  # noqa: E402
from streamer.core.stabilise import capture_to_head, pose_parts  # noqa: E402
from streamer.core.synth import SynthConfig, synthesize  # noqa: E402
from streamer.rigs import load_rig  # noqa: E402


def synth_frames(rig, n):
    take = synthesize(rig, SynthConfig(seconds=max(2.0, n / 60.0), seed=0))
    head = capture_to_head(take.frames, *pose_parts(take.head_pose))
    return take.markers, take.clean[0], head[:n]


def animface_frames(rig, name, n):
    """(the rig adapted to the performer, markers, neutral, head-frame frames at Θ = 1.5), as ``streamer solve``
    after a plain ``streamer calibrate``."""
    from streamer.core.adaptation import performer_rig
    from streamer.core.calibration import calibrate
    from streamer.core.pipeline import exaggerate_take
    from streamer.core.stabilise import stabilise_frames
    from streamer.formats.takes import read_take

    take = read_take(DATA / f"{name}MoCap.c3d")
    cal = calibrate(take, max_iter=100, rig=rig)
    out = exaggerate_take(take, cal, 1.5).reorder(cal.markers)
    head, _ = stabilise_frames(out.frames, cal.stabiliser())
    return performer_rig(rig, cal.rig_adaptation)[0], cal.markers, cal.neutral, head[:n]


def timed(fn, frames, warmup=30):
    """(cpu us (T,), wall us (T,), outputs): the thread's CPU time per call, which a busy machine's scheduler
    does not inflate, and the wall-clock time."""
    for frame in frames[:warmup]:
        fn(frame)
    cpu, wall = np.empty(len(frames)), np.empty(len(frames))
    out = []
    for i, frame in enumerate(frames):
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        out.append(fn(frame))
        wall[i] = time.perf_counter_ns() - w0
        cpu[i] = time.thread_time_ns() - c0
    return cpu / 1000.0, wall / 1000.0, np.array(out)


def objective(problem, q):
    a, b, _, _ = problem
    return float(np.sum((a @ q - b) ** 2))


def bench(label, rig, markers, neutral, frames):
    solver = ContractionSolver(rig, markers, neutral)
    linear = ContractionSolver(rig, markers, neutral, linearised=True, ridge=0.0)
    problems = [linear.linear_problem(f) for f in frames]
    span = rig.ranges[:, 1] - rig.ranges[:, 0]
    rows = []
    c_full, w_full, q_full = timed(solver.solve, frames)
    c_lin, w_lin, q_lin = timed(linear.solve, frames)
    rows.append(("ContractionSolver", c_full, w_full, None, None))
    rows.append(("ContractionSolver linearised", c_lin, w_lin, None, None))
    ours = np.array([objective(p, q) for p, q in zip(problems, q_lin)])
    for method in ("bvls", "trf"):
        queue = iter(problems[:30] + problems)      # the warm-up frames first, then every frame in order

        def run(_frame, queue=queue, method=method):
            a, b, lo, hi = next(queue)
            return lsq_linear(a, b, bounds=(lo, hi), method=method, tol=1e-10).x

        c, w, q = timed(run, frames)
        theirs = np.array([objective(p, v) for p, v in zip(problems, q)])
        rows.append((f"scipy lsq_linear {method}", c, w, np.abs(q - q_lin) / span,
                     (ours - theirs) / np.maximum(theirs, 1e-12)))
    print(f"\n{label}: {len(frames)} frames, {int(solver.used.sum())} markers x {len(rig.channels)} channels, "
          f"{np.isnan(frames[..., 0]).mean() * 100:.1f}% of marker samples missing")
    print(f"  {'solver':30s} {'CPU p50':>8s} {'CPU p99':>8s} {'wall p50':>9s} {'wall p99':>9s}   "
          f"vs ours linearised: contractions (fraction of range) | objective (ours - theirs) / theirs")
    for name, cpu, wall, diff, rel in rows:
        agree = "" if diff is None else (f"median {np.median(diff):.0e} max {diff.max():.0e} | "
                                         f"max {rel.max():+.0e} min {rel.min():+.0e}")
        print(f"  {name:30s} {np.percentile(cpu, 50):6.0f}us {np.percentile(cpu, 99):6.0f}us "
              f"{np.percentile(wall, 50):7.0f}us {np.percentile(wall, 99):7.0f}us   {agree}")
    full_vs_lin = np.abs(q_full - q_lin) / span
    print(f"  (full vs linearised solve: median {np.median(full_vs_lin):.1e}, p99 {np.percentile(full_vs_lin, 99):.1e}"
          f" of range: the jaw's rotation against its tangent)")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=1500, help="frames per set (default 1500)")
    args = parser.parse_args(argv)
    rig = load_rig()
    print(f"solve benchmark: rig {rig.name}, OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, "
          f"numpy {np.__version__}")
    bench("synthetic take (streamer synth, seed 0)", rig, *synth_frames(rig, args.frames))
    for name in ("Jaw", "Cheeks"):
        if (DATA / f"{name}MoCap.c3d").exists():
            bench(f"AnimFace {name}MoCap at rate 1.5 (head frame, rig adapted)", *animface_frames(rig, name, args.frames))
        else:
            print(f"\nAnimFace {name}MoCap: not found in {DATA}, skipped")


if __name__ == "__main__":
    main()
