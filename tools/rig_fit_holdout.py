#!/usr/bin/env python3
"""Does the performer's rig adaptation learn the performer, or only the frames it saw? Held-out figures.

For each AnimFace take (calibrated on itself: the skull markers the data README names, neutral frames 0:30; the
take exaggerated at Θ by the live pipeline, as ``streamer solve`` does), the solve's fit ratio
(fit_rms / displacement_rms over the exaggerated frames, head frame, take units) with:

- ``as built``: the rig without adaptation;
- ``same frames``: adapted from the whole take (what ``streamer calibrate`` then ``streamer solve`` do);
- ``other half``: adapted from one half of the take, measured on the other half (both ways, pooled);
- ``other take``: adapted from the other AnimFace take (the same performer, another performance).

The adaptation always learns from the un-exaggerated frames; the figures are on the Θ-exaggerated ones. One row
per ``--strength`` (the ridge weight, :data:`streamer.core.adaptation.DEFAULT_STRENGTH` by default), with how far
the muscles' fields moved (root mean square of the corrections at the markers over that of the fields, per unit of
each channel's range).

``--max-frames N`` caps the frames each adaptation learns from (a subset spanning the take or half above it,
as ``calibrate`` does with a long take): how much the subset changes these figures.

Run:  .venv/bin/python tools/rig_fit_holdout.py [--rig NAME] [--rate 1.5] [--strength 0.1,0.3,1] [--data DIR]
          [--max-frames N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from streamer.core.adaptation import (  # noqa: E402
    DEFAULT_MAX_FRAMES,
    DEFAULT_STRENGTH,
    adapt_rig,
    fit_adaptation,
    muscle_fields_at,
)
from streamer.core.calibration import calibrate  # noqa: E402
from streamer.core.pipeline import exaggerate_take  # noqa: E402
from streamer.core.solve import ContractionSolver  # noqa: E402
from streamer.core.stabilise import stabilise_frames  # noqa: E402
from streamer.formats.takes import read_take  # noqa: E402
from streamer.rigs import DEFAULT_RIG, load_rig  # noqa: E402

SKULL = "ForeHead_M,ForeHead_L,ForeHead_R,NoseTop"
TAKES = ("JawMoCap", "CheeksMoCap")


def prepared(path, rate):
    """(calibration, head-frame frames, exaggerated head-frame frames) of one take."""
    take = read_take(path)
    cal = calibrate(take, stable=SKULL, neutral=(0, 30))
    head, _ = stabilise_frames(take.reorder(cal.markers).frames, cal.stabiliser())
    results = []
    exaggerate_take(take, cal, rate, results=results)
    return cal, head, np.array([r.exaggerated_head for r in results])


def fit_sums(rig, cal, targets):
    """(squared fit, squared displacement) summed over the observed markers of ``targets``, solved on ``rig``."""
    solver = ContractionSolver(rig, cal.markers, cal.neutral)
    q = solver.solve_take(targets)
    model = np.array([solver.forward(x) for x in q])
    seen = np.isfinite(targets[..., 0]) & solver.used[None]
    return (float(np.sum(np.sum((model - targets) ** 2, axis=-1)[seen])),
            float(np.sum(np.sum((targets - cal.neutral) ** 2, axis=-1)[seen])))


def ratio(*sums) -> float:
    return float(np.sqrt(sum(s[0] for s in sums) / sum(s[1] for s in sums)))


def field_change(rig, adaptation) -> float:
    """RMS of the corrections over RMS of the muscles' own fields at the markers, per unit of each range."""
    own = muscle_fields_at(rig, rig.marker_set(adaptation.marker_set).subset(adaptation.markers))
    span = (rig.ranges[:, 1] - rig.ranges[:, 0])[: len(rig.muscles), None, None]
    return float(np.linalg.norm(adaptation.corrections * span) / np.linalg.norm(own * span))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rig", default=DEFAULT_RIG)
    p.add_argument("--rate", type=float, default=1.5)
    p.add_argument("--strength", default=str(DEFAULT_STRENGTH), help="comma-separated ridge weights")
    p.add_argument("--data", default=str(REPO / "tests" / "data" / "animface"))
    p.add_argument("--max-frames", type=int, default=DEFAULT_MAX_FRAMES,
                   help="frames each adaptation learns from at most (a longer take or half gives it a subset that "
                        f"spans its motion; default {DEFAULT_MAX_FRAMES}, above both AnimFace takes)")
    args = p.parse_args(argv)
    rig = load_rig(args.rig)
    strengths = [float(s) for s in args.strength.split(",")]
    data = {name: prepared(Path(args.data) / f"{name}.c3d", args.rate) for name in TAKES}
    print(f"rig {rig.name} ({len(rig.channels)} channels), Θ = {args.rate}: fit_rms / displacement_rms of the "
          f"solve on the exaggerated take; each adaptation from at most {args.max_frames} frames")
    print("| take | strength | as built | same frames | other half | other take | fields moved | fit time |")
    print("|---|---|---|---|---|---|---|---|")
    for strength in strengths:
        adapted = {}
        for name, (cal, head, _) in data.items():
            started = time.perf_counter()
            adaptation = fit_adaptation(rig, cal.markers, cal.neutral, head, strength=strength,
                                        max_frames=args.max_frames)
            adapted[name] = (adapt_rig(rig, adaptation), field_change(rig, adaptation),
                             time.perf_counter() - started)
        for name, (cal, head, target) in data.items():
            half = len(head) // 2
            halves = []
            for learn, measure in ((slice(0, half), slice(half, None)), (slice(half, None), slice(0, half))):
                fit = fit_adaptation(rig, cal.markers, cal.neutral, head[learn], strength=strength,
                                     max_frames=args.max_frames)
                halves.append(fit_sums(adapt_rig(rig, fit), cal, target[measure]))
            other = next(n for n in TAKES if n != name)
            own_rig, moved, seconds = adapted[name]
            print(f"| {name} | {strength:g} | {ratio(fit_sums(rig, cal, target)):.3f} "
                  f"| {ratio(fit_sums(own_rig, cal, target)):.3f} | {ratio(*halves):.3f} "
                  f"| {ratio(fit_sums(adapted[other][0], cal, target)):.3f} | {moved:.1%} | {seconds:.1f} s |")


if __name__ == "__main__":
    main()
