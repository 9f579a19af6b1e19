#!/usr/bin/env python
"""How well the muscle solve recovers the contractions of synthetic takes, against their truth, for a few seeds.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/synth_recovery.py [--seeds 0,3,11] [--seconds 24]

Per seed, the commands a user would run (in this process, their own output silenced):

    streamer synth --seconds 24 --seed N -o take.c3d --truth truth.npz
    streamer calibrate take.c3d -o cal.npz --stable ForeHead_M,ForeHead_L,ForeHead_R,NoseTop   (adapts the rig)
    streamer solve take.c3d -c cal.npz --rate 1 -o q.csv

The metric is the one tests/commands/test_solve_command.py holds to 5%: per channel, the median absolute error
over the frames where the true contraction is engaged (above its range's low end by 5% of the span), as a
fraction of the channel's declared range; the table prints the worst channel, the median channel and the fewest
engaged frames of any channel.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from in_process import streamer  # noqa: E402

SKULL = "ForeHead_M,ForeHead_L,ForeHead_R,NoseTop"


def read_contractions_csv(path: Path) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().strip().splitlines()
    header = lines[0].split(",")
    values = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    return header[2:], values[:, 2:]


def recovery(seed: int, seconds: float, folder: Path) -> dict:
    take, truth_path, cal, out = (folder / f"s{seed}.c3d", folder / f"s{seed}-truth.npz", folder / f"s{seed}.npz",
                                  folder / f"s{seed}.csv")
    streamer(["-q", "synth", "--seconds", seconds, "--seed", seed, "-o", take, "--truth", truth_path])
    streamer(["-q", "calibrate", take, "-o", cal, "--stable", SKULL])
    printed = streamer(["solve", take, "-c", cal, "--rate", "1.0", "-o", out])
    summary = json.loads(printed.strip().splitlines()[-1])
    channels, solved = read_contractions_csv(out)
    truth = np.load(truth_path)
    if list(truth["channels"]) != channels:
        raise SystemExit(f"seed {seed}: the solve's channels differ from the truth's")
    lo, hi = truth["ranges"].T
    span = hi - lo
    engaged = truth["contractions"] > lo + 0.05 * span
    error = np.abs(solved - truth["contractions"]) / span
    medians = np.array([np.median(error[engaged[:, c], c]) if engaged[:, c].any() else np.nan
                        for c in range(len(channels))])
    worst = int(np.nanargmax(medians))
    return {
        "seed": seed, "channels": len(channels), "worst": medians[worst], "worst_channel": channels[worst],
        "median": float(np.nanmedian(medians)), "fewest_engaged": int(engaged.sum(axis=0).min()),
        "fit_rms_mm": summary["fit_rms_mm"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0,3,11", help="comma-separated synth seeds")
    ap.add_argument("--seconds", type=float, default=24.0)
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    print("| seed | channels | worst channel, % of range | which | median channel, % | fewest engaged frames "
          "| fit_rms_mm |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="synth-recovery-") as tmp:
        for seed in seeds:
            r = recovery(seed, args.seconds, Path(tmp))
            print(f"| {r['seed']} | {r['channels']} | {100 * r['worst']:.1f} | `{r['worst_channel']}` "
                  f"| {100 * r['median']:.2f} | {r['fewest_engaged']} | {r['fit_rms_mm']:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
