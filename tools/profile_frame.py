#!/usr/bin/env python
"""Where a live frame's time goes: cProfile over ``Pipeline.push`` (rig's solver on, statistics running) on the
JawMoCap take, for the streamer checkout at ``--root``, grouped into the pipeline's stages (each stage's cumulative
time, per frame). cProfile adds its own cost per Python call, so the shares, not the absolute times, are the
result: code with many small numpy calls is overstated, compiled kernels (one call) are not.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/profile_frame.py --root ../perf-baseline --calibration cal.npz
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]

#: Stage -> the functions whose cumulative time it is (file suffix, function name). Rows starting "of which" are
#: parts of the exaggerator's step (the compiled step has none: it is one call).
STAGES = (
    ("stabilisation (head fit, to head frame)", (("stabilise.py", "pose"), ("stabilise.py", "to_head"),
                                                  ("stabilise.py", "pose_into"), ("stabilise.py", "clean_pose_into"))),
    ("exaggerator step (selective), all of it", (("methods.py", "step"),)),
    ("of which projection (KL, projected Newton)", (("methods.py", "_project"),)),
    ("of which running statistics, marker scale", (("stats.py", "update"), ("methods.py", "marker_scale"))),
    ("of which expander and slew limit", (("methods.py", "_curve"), ("methods.py", "apply_expander"),
                                          ("methods.py", "_slew_limit"))),
    ("lip guard", (("lips.py", "apply"),)),
    ("back to capture space", (("stabilise.py", "to_capture"), ("stabilise.py", "capture_into"))),
    ("muscle solve", (("solve.py", "solve"),)),
)

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=REPO)
    ap.add_argument("--calibration", type=Path, required=True)
    ap.add_argument("--take", type=Path, default=REPO / "tests" / "data" / "animface" / "JawMoCap.c3d")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(args.root.resolve()))
    from streamer.core.adaptation import performer_rig
    from streamer.core.frames import MarkerFrame
    from streamer.core.pipeline import Pipeline
    from streamer.core.solve import ContractionSolver
    from streamer.formats.calibration import load_calibration
    from streamer.formats.takes import read_take
    from streamer.rigs import load_rig

    take = read_take(args.take)
    cal = load_calibration(args.calibration)
    rig, _ = performer_rig(load_rig("streamer-face"), cal.rig_adaptation)
    frames = take.reorder(cal.markers).frames

    def run():
        pipeline = Pipeline(cal, rate=1.5, stats="running", solver=ContractionSolver(rig, cal.markers, cal.neutral))
        for i, positions in enumerate(frames):
            pipeline.push(MarkerFrame(i, i / take.rate, positions))

    run()  # compile and warm up
    profile = cProfile.Profile()
    profile.runcall(run)
    stats = pstats.Stats(profile).stats
    total = next(v[3] for (f, _, name), v in stats.items() if name == "push" and f.endswith("pipeline.py"))
    print(f"# {args.root.resolve().name}: Pipeline.push under cProfile, {len(frames)} frames,"
          f" {total / len(frames) * 1e3:.3f} ms a frame (profiled)\n")
    print("| stage | ms a frame (profiled) | share |")
    print("|---|---|---|")
    accounted = 0.0
    for stage, functions in STAGES:
        seconds = sum(v[3] for (f, _, name), v in stats.items()
                      if any(f.endswith(suffix) and name == fn for suffix, fn in functions))
        if not stage.startswith("of which"):
            accounted += seconds
        print(f"| {stage} | {seconds / len(frames) * 1e3:.3f} | {seconds / total:.0%} |")
    rest = total - accounted
    print(f"| push itself: checks, small numpy calls, the result | {rest / len(frames) * 1e3:.3f} | {rest / total:.0%} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
