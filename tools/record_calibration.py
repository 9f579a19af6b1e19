#!/usr/bin/env python3
"""Record what a checkout's ``calibrate`` learns from the AnimFace Jaw take, for the regression test that keeps
later calibration code to the same result (tests/core/test_calibration.py).

Run it with the checkout to record on the path first, e.g. the commit before the calibration speed work:

    git archive d2d453d | tar -x -C ../calib-base
    .venv/bin/python tools/record_calibration.py --root ../calib-base -o tests/core/data/jaw-d2d453d-calibration.npz

Records the selective calibration (skull markers named as tests/data/README.md names them, neutral 0:30, the
built-in rig adapted): the basis, the divergence history, the weights' statistics, the method's arrays and the rig
adaptation's corrections.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=REPO, help="checkout whose streamer package records")
    ap.add_argument("-o", "--output", type=Path, required=True)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(args.root.resolve()))
    import numpy as np

    import streamer
    from streamer.core.calibration import calibrate
    from streamer.formats.takes import read_take
    from streamer.rigs import load_rig

    if not Path(streamer.__file__).resolve().is_relative_to(args.root.resolve()):
        raise SystemExit(f"streamer imported from {streamer.__file__}, not from {args.root}")
    take = read_take(REPO / "tests" / "data" / "animface" / "JawMoCap.c3d")
    cal = calibrate(take, stable="ForeHead_M,ForeHead_L,ForeHead_R,NoseTop", neutral=(0, 30),
                    rig=load_rig("streamer-face"))
    m = cal.model
    np.savez_compressed(args.output, basis=m.basis, divergence=m.divergence, weight_mean=m.weight_mean,
                        weight_std=m.weight_std, marker_scale=m.extra["marker_scale"],
                        stats_scale_ratio=m.extra["stats_scale_ratio"], noise=m.extra["noise"],
                        corrections=cal.rig_adaptation.corrections)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
