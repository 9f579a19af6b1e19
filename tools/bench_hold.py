#!/usr/bin/env python3
"""What keeping the faces intact costs and changes: every frame of both shared takes, both drives, Θ 1 and 2.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_hold.py [--every 1]

Each AnimFace take is calibrated here with defaults (as ``streamer calibrate`` does), exaggerated and solved on
the project's rig (``streamer.faces.solve_faces``). Per frame, the face before the hold (the marker warp or the
muscles' deformation, then the lid guard: what the pictures drew before ``MeshChecker.hold_intact``) is checked
for torn geometry (streamer.core.meshcheck), then held; the table gives the frames that were torn before, the
frames the hold changed at all, the largest distance it moved a vertex, the frames still torn after it (the
claim: none), and its wall time per frame beside the peer run on the same frames in the same process, the
checker's own ``check``.
"""

from __future__ import annotations

import argparse
import time


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--every", type=int, default=1, help="use every Nth frame (default: all)")
    args = parser.parse_args(argv)

    import numpy as np

    from shared_takes import calibrated_takes

    from streamer import faces

    print("| take | drive | Θ | frames | torn before | held | largest move mm | torn after "
          "| hold p50 / p99 ms | check p50 / p99 ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, take, calibration, rig in calibrated_takes():
        checker, guard = faces.skin_checker(rig), faces.lid_guard(rig)
        frames = range(0, take.n_frames, args.every)
        for drive in faces.DRIVES:
            solved = faces.solve_faces(take, calibration, [rig], [1.0, 2.0], drive=drive)
            for rate in (1.0, 2.0):
                face = solved.faces[rate][0]
                torn_before = held = torn_after = 0
                largest, hold_s, check_s = 0.0, [], []
                for f in frames:
                    if drive == "markers":
                        raw = solved.warps[0].unguarded(face.exaggerated[f])
                    else:
                        raw = faces.deform(rig, face.solved.contractions[f])
                    before = guard.apply(raw)
                    t0 = time.perf_counter()
                    torn_before += checker.check(before).torn
                    t1 = time.perf_counter()
                    after = checker.hold_intact(before)
                    t2 = time.perf_counter()
                    check_s.append(t1 - t0)
                    hold_s.append(t2 - t1)
                    moved = float(np.linalg.norm(after - before, axis=1).max())
                    held += moved > 0
                    largest = max(largest, moved)
                    torn_after += checker.check(after).torn
                ms = lambda xs: f"{1e3 * np.median(xs):.2f} / {1e3 * np.percentile(xs, 99):.2f}"  # noqa: E731
                print(f"| {name} | {drive} | {rate:g} | {len(frames)} | {torn_before} | {held} | {largest:.1f} "
                      f"| {torn_after} | {ms(hold_s)} | {ms(check_s)} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
