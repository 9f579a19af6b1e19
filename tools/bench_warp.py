#!/usr/bin/env python3
"""Time the marker view's warp (streamer.core.warp) beside the muscle view's deformation, in the same process.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_warp.py [--frames 600]

Both drive the project's rig through the same frames of the AnimFace Jaw take carried onto the rig (calibrated
here with defaults, as ``streamer calibrate`` does): the warp once per performer (``marker_warp``: the sparse
biharmonic solve), then per frame ``MarkerWarp.vertices`` (the jaw's fitted turn, one (V x K) product, the lid
guard) against the peer, ``streamer.faces.deform`` of the solved contractions (the rig's summed muscle model and
its jaw, what the muscle view draws). Wall time per frame, p50 and p99, and the bulk data the page receives.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=600)
    args = parser.parse_args(argv)

    import numpy as np

    from streamer import faces
    from streamer.core.adaptation import performer_rig
    from streamer.core.calibration import calibrate
    from streamer.core.warp import marker_warp
    from streamer.formats import wire
    from streamer.formats.takes import read_take
    from streamer.rigs import load_rig

    take = read_take(REPO / "tests" / "data" / "animface" / "JawMoCap.c3d")
    calibration = calibrate(take, rig=load_rig())
    rig, _ = performer_rig(load_rig(), calibration.rig_adaptation)
    span = min(args.frames, take.n_frames)
    solved = faces.solve_faces(take.slice(0, span), calibration, [rig], [1.5], drive="markers")
    face = solved.faces[1.5][0]
    started = time.perf_counter()
    warp = marker_warp(rig, solved.warps[0].markers)
    build = time.perf_counter() - started

    def per_frame(step):
        times = []
        for frame in range(span):
            t0 = time.perf_counter()
            step(frame)
            times.append(time.perf_counter() - t0)
        return np.percentile(np.array(times) * 1e3, [50, 99])

    warp_ms = per_frame(lambda f: warp.vertices(face.exaggerated[f]))
    muscle_ms = per_frame(lambda f: faces.deform(rig, face.solved.contractions[f]))
    bulk = sum(len(wire.encode_warp(k, warp.weights[:, k])) for k in range(warp.weights.shape[1]))
    basis = sum(len(wire.encode_basis(c, b)) for c, b in enumerate(rig.mesh_field.directions))
    print(f"rig {rig.name}: {len(rig.vertices)} vertices, {len(warp.markers)} markers; {span} frames of JawMoCap "
          f"at Θ 1.5")
    print(f"marker_warp (once per performer): {build * 1e3:.0f} ms")
    print(f"{'per frame':<34} {'p50 ms':>8} {'p99 ms':>8}")
    print(f"{'MarkerWarp.vertices (marker view)':<34} {warp_ms[0]:>8.3f} {warp_ms[1]:>8.3f}")
    print(f"{'faces.deform (muscle view, peer)':<34} {muscle_ms[0]:>8.3f} {muscle_ms[1]:>8.3f}")
    print(f"bulk to the page: warp {bulk / 1e6:.2f} MB in {warp.weights.shape[1]} messages "
          f"(the basis: {basis / 1e6:.2f} MB in {len(rig.muscles)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
