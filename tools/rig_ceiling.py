#!/usr/bin/env python3
"""How much of a real take's motion a rig can reproduce, and how much any Waters-muscle rig could.

For each AnimFace take (calibrated on itself: the skull markers the data README names, neutral frames 0:30, and
exaggerated at Θ by the live pipeline), in the rig's frame through the solve's registration:

- ``bounded``: the solve's fit ratio, fit_rms / displacement_rms (what ``streamer solve`` prints as fit_ratio);
- ``no bounds``: the same with the rig's linearised channels and no bounds at all (the channels' span);
- ``dictionary``: non-negative least squares over the rig's channels plus N Waters linear muscles with random
  heads on the face's front, random directions, lengths 20-55 mm, zones 25-55 degrees (mirrored pairs): a bound
  on what placing more muscles could reach (with 3 K = 123 rows, keep the columns well under that: a dictionary
  larger than the data fits anything). Every 10th frame (NNLS per frame is slow).

This is a diagnostic, not a benchmark: it says whether a missing figure is the rig's muscles or the model's.

Run:  .venv/bin/python tools/rig_ceiling.py [--rig NAME] [--rate 1.5] [--dictionary 20] [--data DIR]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import nnls

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from streamer.core.calibration import calibrate  # noqa: E402
from streamer.core.muscles import LinearMuscle  # noqa: E402
from streamer.core.solve import ContractionSolver  # noqa: E402
from streamer.core.solved import solve_take  # noqa: E402
from streamer.formats.takes import read_take  # noqa: E402
from streamer.rigs import DEFAULT_RIG, load_rig  # noqa: E402

SKULL = "ForeHead_M,ForeHead_L,ForeHead_R,NoseTop"


def ratio_of(residual, displacement) -> float:
    return float(np.sqrt((residual**2).sum() / (displacement**2).sum()))


def dictionary_columns(rig, points, n, seed=0):
    """(3 K, 2 n) displacement columns of n mirrored pairs of random Waters muscles at ``points`` (K, 3)."""
    rng = np.random.default_rng(seed)
    skin = rig.vertices[rig.deformable]
    front = skin[(skin[:, 2] > -45) & (skin[:, 1] < 60) & (skin[:, 1] > -115) & (skin[:, 0] >= 0)]
    mirror = np.array([-1.0, 1.0, 1.0])
    cols = []
    while len(cols) < 2 * n:
        head = front[rng.integers(len(front))]
        angle, length = rng.uniform(0, 2 * np.pi), rng.uniform(20, 55)
        tail = head + length * np.array([np.cos(angle), np.sin(angle), 0.0]) - [0, 0, rng.uniform(3, 12)]
        shape = dict(fall_start=0.15 * length, fall_end=rng.uniform(1.1, 1.6) * length, zone_deg=rng.uniform(25, 55))
        left, _ = LinearMuscle("left", head, tail, **shape).field(points)
        right, _ = LinearMuscle("right", head * mirror, tail * mirror, **shape).field(points)
        peak = np.abs(left).max()
        if peak > 1e-6:
            cols += [left.ravel() / peak, right.ravel() / peak]
    return np.array(cols).T


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rig", default=DEFAULT_RIG)
    p.add_argument("--rate", type=float, default=1.5)
    p.add_argument("--dictionary", type=int, default=20, help="random muscle pairs to add (0: skip; keep 2 x pairs + channels well under 3 x markers, or any motion fits)")
    p.add_argument("--data", default=str(REPO / "tests" / "data" / "animface"))
    args = p.parse_args(argv)
    rig = load_rig(args.rig)
    print(f"rig {rig.name} ({len(rig.channels)} channels), Θ = {args.rate}, fit_rms / displacement_rms:")
    print("| take | bounded (solve) | no bounds | + %d random muscle pairs, >= 0 |" % args.dictionary)
    print("|---|---|---|---|")
    for name in ("JawMoCap", "CheeksMoCap"):
        take = read_take(Path(args.data) / f"{name}.c3d")
        cal = calibrate(take, stable=SKULL, neutral=(0, 30))
        solver = ContractionSolver(rig, cal.markers, cal.neutral)
        solved = solve_take(take, cal, solver, args.rate)
        head = solved.exaggerated_head
        model = np.array([solver.forward(q) for q in solved.contractions])
        seen = solver.used
        bounded = ratio_of((model - head)[:, seen], (head - cal.neutral)[:, seen])
        # The channels' span, in the rig's frame (the solve's targets minus the rig's rest marker points).
        targets = np.array([solver.targets(f) for f in head])
        disp = (targets - solver.rest_points[None]).reshape(len(head), -1)
        jac = solver.linear_problem(head[0])[0]          # (3 K, C) in contraction units, the solve's own frame
        frame_targets = np.array([solver.linear_problem(f)[1] for f in head])
        coef = np.linalg.lstsq(jac, frame_targets.T, rcond=None)[0]
        rest = jac @ np.clip(0.0, solver.ranges[:, 0], solver.ranges[:, 1])
        free = ratio_of(frame_targets - (jac @ coef).T, frame_targets - rest[None])
        cell = "-"
        if args.dictionary:
            # NNLS over the rig's columns (those whose range reaches below rest both ways) and the dictionary, in
            # the rig's frame.
            rig_cols = np.einsum("ji,kjc->kic", solver.working_frame, jac.reshape(-1, 3, jac.shape[1])).reshape(jac.shape)
            signed = list(np.flatnonzero(rig.ranges[:, 0] < 0))       # channels that go both ways
            cols = np.hstack([rig_cols, -rig_cols[:, signed],
                              dictionary_columns(rig, solver.rest_points, args.dictionary)])
            sub = disp[::10]
            residual = np.array([nnls(cols, d, maxiter=3000)[1] for d in sub])
            cell = f"{ratio_of(residual, sub):.3f}"
        print(f"| {name} | {bounded:.3f} | {free:.3f} | {cell} |", flush=True)


if __name__ == "__main__":
    main()
