#!/usr/bin/env python
"""How sensitive `selective` is to its parameters: the quality figures at Θ = 1.5 on the AnimFace takes, same-take
and cross-take, over a grid of full_at x knee_ratio x catch_up. Prints one row per setting and whether it meets the
targets (peak gain within Θ ± 3% on every mover, pop ratio <= 1.1, subtle-motion gain <= 1.15).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/selective_sweep.py [--data tests/data/animface]

Calibration: neutral = frames 0:30, skull markers ForeHead_M/L/R and NoseTop (the data's README); cross-take
re-captures the neutral from the exaggerated take's frames 0:30. The figures are streamer.core.metrics'.
"""

from __future__ import annotations

import argparse
import itertools
import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from streamer.core import metrics  # noqa: E402
from streamer.core.calibration import calibrate  # noqa: E402
from streamer.core.pipeline import exaggerate_take  # noqa: E402
from streamer.core.stabilise import capture_to_head, neutral_pose, pose_parts, stabilise_frames  # noqa: E402
from streamer.formats.takes import read_take  # noqa: E402

SKULL = "ForeHead_M,ForeHead_L,ForeHead_R,NoseTop"
DEFAULT_DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "animface"


def head_frames(take, cal, window):
    neutral, stabiliser = neutral_pose(take.frames, cal.stable, window)
    head, poses = stabilise_frames(take.frames, stabiliser)
    return head, poses, neutral


def figures(take, cal, params, neutral_window):
    head, poses, neutral = head_frames(take, cal, neutral_window)
    out = exaggerate_take(take, cal, 1.5, neutral=neutral_window, params=params)
    out_head = capture_to_head(out.frames, *pose_parts(poses))
    return metrics.quality_figures(head, out_head, neutral, 1.5, cal.stable)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--full-at", default="0.35,0.4,0.45")
    ap.add_argument("--knee-ratio", default="0.4,0.5,0.6")
    ap.add_argument("--catch-up", default="2,4,8")
    args = ap.parse_args(argv)
    takes = {name: read_take(args.data / f"{name}MoCap.c3d") for name in ("Jaw", "Cheeks")}
    cals = {name: calibrate(t, method="selective", stable=SKULL, neutral=(0, 30)) for name, t in takes.items()}
    runs = [("Jaw", "Jaw"), ("Cheeks", "Cheeks"), ("Jaw", "Cheeks"), ("Cheeks", "Jaw")]  # (take, calibrated on)
    grid = itertools.product(*(map(float, a.split(",")) for a in (args.full_at, args.knee_ratio, args.catch_up)))
    print("| full_at | knee_ratio | catch_up | " + " | ".join(f"{t} ← {c}" for t, c in runs) + " | targets |")
    print("|---|---|---|" + "---|" * (len(runs) + 1))
    for full_at, knee_ratio, catch_up in grid:
        params = {"full_at": full_at, "knee_ratio": knee_ratio, "catch_up": catch_up}
        cells, ok = [], True
        for take, on in runs:
            q = figures(takes[take], cals[on], params, (0, 30))
            ok &= (abs(q.peak_gain_min - 1.5) <= 0.045 and abs(q.peak_gain_max - 1.5) <= 0.045
                   and q.pop_ratio <= 1.1 and q.subtle_gain <= 1.15)
            cells.append(f"{q.peak_gain_min:.3f}–{q.peak_gain_max:.3f} / {q.pop_ratio:.3f} / {q.subtle_gain:.2f}")
        print(f"| {full_at:g} | {knee_ratio:g} | {catch_up:g} | " + " | ".join(cells) + f" | {'met' if ok else 'missed'} |",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
