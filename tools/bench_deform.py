#!/usr/bin/env python3
"""What a whole face's deformation and torn-skin check cost per call, beside their dense forms in the same process.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_deform.py [--rounds 3]

The contractions are real: the Jaw take calibrated with defaults (as ``streamer calibrate`` does), exaggerated at
Θ 1 and 2 and solved on the rig adapted to it (``tools/shared_takes.py``), every frame, then deformed

* on the rig as built (its muscles' fields nine tenths zeros) and on the adapted rig (with the performer's
  corrections, which cover most of the face);
* by :meth:`~streamer.core.muscles.MuscleField.deform` (the sums over the fields' nonzeros, what the pictures and
  ``--intact`` run) and by :meth:`~streamer.core.muscles.MuscleField.deform_dense` (every term dense: the peer),
  the two alternating ``--rounds`` times; the table says whether both gave the same bits on every frame, and on how
  many frames the collapse guard acted (its own path on both sides).

Then the torn-skin check of those faces (the lid guard applied): ``MeshChecker.faulty_vertices`` (compiled) beside
the same decisions by numpy's whole-array tests (``MeshChecker._faulty``); the adapted rig's dense channel sums
(``muscles._channel_sum``, compiled) beside ``numpy.einsum``; and the lid guard (``EyeGuard.apply``, compiled)
beside its numpy steps (``apply_reference``).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy: one thread, as the daemon runs

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def per_call_us(fn, inputs) -> np.ndarray:
    out = np.empty(len(inputs))
    for i, x in enumerate(inputs):
        t0 = time.perf_counter()
        fn(x)
        out[i] = time.perf_counter() - t0
    return out * 1e6


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per side (default 3)")
    args = parser.parse_args(argv)

    from shared_takes import calibrated_takes

    from streamer import faces
    from streamer.core import muscles
    from streamer.core.solve import ContractionSolver
    from streamer.core.solved import solve_take
    from streamer.rigs import load_rig

    _, take, calibration, adapted = next(calibrated_takes(("JawMoCap",)))
    solver = ContractionSolver(adapted, calibration.markers, calibration.neutral)
    frames = np.concatenate([solve_take(take, calibration, solver, rate).contractions for rate in (1.0, 2.0)])
    print(f"{len(frames)} frames: the Jaw take's contractions at Θ 1 and 2, solved on the adapted rig\n")
    print("| rig | frames the guard acts on | `deform` µs p50 / mean | dense µs p50 / mean | ratio (mean) "
          "| same bits |")
    print("|---|---|---|---|---|---|")
    shares = []
    for label, rig in (("as built", load_rig()), ("adapted to the take", adapted)):
        field = rig.mesh_field
        shares.append(f"{label}: {np.count_nonzero(field.directions) / field.directions.size:.1%} of the fields' "
                      f"entries nonzero")
        q = [np.clip(f, rig.ranges[:, 0], rig.ranges[:, 1]) for f in frames]   # as faces.deform clips them
        m = len(field.muscles)
        acting = sum(not field._guard_inert(x[:m]) for x in q)
        same = all(np.array_equal(field.deform(x), field.deform_dense(x)) for x in q)
        ours, dense = [], []
        for _ in range(args.rounds):
            ours.append(per_call_us(field.deform, q))
            dense.append(per_call_us(field.deform_dense, q))
        ours, dense = np.concatenate(ours), np.concatenate(dense)
        print(f"| {label} | {acting} of {len(q)} | {np.median(ours):.0f} / {ours.mean():.0f} "
              f"| {np.median(dense):.0f} / {dense.mean():.0f} | {dense.mean() / ours.mean():.1f}x "
              f"| {'yes' if same else 'NO'} |", flush=True)

    field = adapted.mesh_field
    print(f"\n{'; '.join(shares)}; the jaw moves {np.count_nonzero(field.jaw_weights) / len(field.jaw_weights):.1%}"
          f" of the vertices")

    checker, guard = faces.skin_checker(adapted), faces.lid_guard(adapted)
    meshes = [guard.apply(faces.deform(adapted, f)) for f in frames]

    def numpy_check(v):
        bad = np.zeros(len(v), dtype=bool)
        for elements, _, _ in checker._faulty(v, checker.hold_cos_limit):
            bad[elements.ravel()] = True
        return bad

    same = all(np.array_equal(checker.faulty_vertices(v), numpy_check(v)) for v in meshes)
    torn = sum(bool(checker.faulty_vertices(v).any()) for v in meshes)
    ours, peer = [], []
    for _ in range(args.rounds):
        ours.append(per_call_us(checker.faulty_vertices, meshes))
        peer.append(per_call_us(numpy_check, meshes))
    ours, peer = np.concatenate(ours), np.concatenate(peer)
    print(f"\n| check of the adapted rig's faces ({torn} of {len(meshes)} faulty) | µs p50 / mean | same decisions |")
    print("|---|---|---|")
    print(f"| `faulty_vertices` (compiled) | {np.median(ours):.0f} / {ours.mean():.0f} | {'yes' if same else 'NO'} |")
    print(f"| numpy's whole-array tests | {np.median(peer):.0f} / {peer.mean():.0f} | |")

    # The adapted rig's dense sums over its channels (fields with corrections), and the lid guard.
    m = len(field.muscles)
    flat = field.directions.reshape(m, -1)
    ks = [np.clip(f, adapted.ranges[:, 0], adapted.ranges[:, 1])[:m] for f in frames]
    sums_same = all(np.array_equal(muscles._channel_sum(k, flat), np.einsum("m,mk->k", k, flat)) for k in ks)
    lids_same = sum(np.array_equal(guard.apply(v), guard.apply_reference(v)) for v in meshes)
    rows = []
    for _ in range(args.rounds):
        rows.append([per_call_us(lambda k: muscles._channel_sum(k, flat), ks),
                     per_call_us(lambda k: np.einsum("m,mk->k", k, flat), ks),
                     per_call_us(guard.apply, meshes), per_call_us(guard.apply_reference, meshes)])
    ours, peer, lid, lid_peer = (np.concatenate([r[i] for r in rows]) for i in range(4))
    print(f"\n| step, on the adapted rig ({flat.shape[0]} x {flat.shape[1]} dense fields) | µs p50 / mean | peer µs "
          f"p50 / mean | same bits |")
    print("|---|---|---|---|")
    print(f"| channel sums, `_channel_sum` (peer: `einsum`) | {np.median(ours):.0f} / {ours.mean():.0f} | "
          f"{np.median(peer):.0f} / {peer.mean():.0f} | {'yes' if sums_same else 'NO'} |")
    print(f"| lid guard, `EyeGuard.apply` (peer: `apply_reference`) | {np.median(lid):.0f} / {lid.mean():.0f} | "
          f"{np.median(lid_peer):.0f} / {lid_peer.mean():.0f} | {lids_same} of {len(meshes)} faces |")
    return 0 if same and sums_same else 1


if __name__ == "__main__":
    raise SystemExit(main())
