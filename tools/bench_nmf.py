#!/usr/bin/env python
"""Benchmark: the calibration NMF against scikit-learn's, and the per-frame projection.

Both NMFs start from the same B and E (NNDSVDa), run the same number of sweeps at the same rank, with no early
stop (scikit-learn: ``NMF(beta_loss='kullback-leibler', solver='mu', init='custom', tol=0)``), in one process.
Prints wall time and the final divergence D(M || BE) (evaluated in float64 by one function for both). Then the
fit as ``calibrate`` runs it (the selective method's rows, tol 1e-6, the divergence every 10 sweeps) beside
scikit-learn running the same number of sweeps from the same start, and the 1-minute load average.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_nmf.py [--data tests/data/animface]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from streamer.core.nmf import KLProjector, fit_nmf, kl_divergence, nndsvda_init  # noqa: E402


def matrices(data_dir: Path):
    out = []
    jaw = data_dir / "JawMoCap.c3d"
    if jaw.exists():
        from streamer.core.calibration import calibrate
        from streamer.core.stabilise import stabilise_frames
        from streamer.formats.takes import read_take

        take = read_take(jaw)
        cal = calibrate(take, method="paper", components=8, neutral=(0, 30), max_iter=1)
        head, _ = stabilise_frames(take.frames, cal.stabiliser())
        x = head.reshape(take.n_frames, -1).T + cal.model.extra["offset"][:, None]
        out.append(("Jaw take, 123 x 1590 (paper rows)", x))
    else:
        print(f"(no {jaw}: real-take row skipped)", file=sys.stderr)
    rng = np.random.default_rng(0)
    synth = rng.random((105, 10)) @ rng.random((10, 10_000)) + 0.01 * rng.random((105, 10_000))
    out.append(("random rank-10, 105 x 10,000", synth))
    return out


def time_it(fn, repeats):
    best = np.inf
    result = None
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t)
    return best, result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1] / "tests" / "data" / "animface")
    ap.add_argument("--rank", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    try:
        from sklearn.decomposition import NMF
    except ImportError:
        print("scikit-learn is needed for the peer (pip install scikit-learn)", file=sys.stderr)
        return 2

    print(f"NMF, KL, rank {args.rank}, {args.iterations} sweeps, same NNDSVDa start, best of {args.repeats}")
    print(f"{'matrix':36s} {'implementation':34s} {'time s':>8s} {'final D':>14s} {'speed-up':>8s}")
    for label, m in matrices(args.data):
        b0, e0 = nndsvda_init(m, args.rank)

        def ours(track):
            return fit_nmf(m, args.rank, init=(b0, e0), max_iter=args.iterations, tol=0, track_divergence=track)

        def peer():
            model = NMF(n_components=args.rank, beta_loss="kullback-leibler", solver="mu", init="custom", tol=0,
                        max_iter=args.iterations)
            w = model.fit_transform(m, W=b0.copy(), H=e0.copy())
            return w, model.components_

        t_peer, (w, h) = time_it(peer, args.repeats)
        d_peer = kl_divergence(m, w @ h)
        rows = [("scikit-learn mu (float64)", t_peer, d_peer)]
        for track in (True, False):
            t_ours, res = time_it(lambda: ours(track), args.repeats)
            name = "streamer fit_nmf" + (" (D every sweep)" if track else " (D at the end)")
            rows.append((name, t_ours, kl_divergence(m, res.basis @ res.weights)))
        for name, t, d in rows:
            print(f"{label:36s} {name:34s} {t:8.3f} {d:14.6g} {t_peer / t:7.2f}x")

    # As `calibrate` runs it: the selective method's sign-split displacement rows, tol 1e-6 with the divergence
    # every NMF_CHECK_EVERY sweeps, at most 400 sweeps; the peer runs the same number of sweeps from the same start.
    from streamer.core.methods import NMF_CHECK_EVERY, NMFOptions, split_signs

    jaw = args.data / "JawMoCap.c3d"
    if jaw.exists():
        from streamer.core.calibration import calibrate
        from streamer.core.stabilise import stabilise_frames
        from streamer.formats.takes import read_take

        take = read_take(jaw)
        cal = calibrate(take, components=args.rank, neutral=(0, 30), max_iter=1)
        head, _ = stabilise_frames(take.frames, cal.stabiliser())
        delta = (head - cal.neutral).reshape(take.n_frames, -1).T
        if np.isfinite(delta).all():
            m = split_signs(delta)
            b0, e0 = nndsvda_init(m, args.rank)
            options = NMFOptions(rank=args.rank)
            t_ours, res = time_it(lambda: fit_nmf(m, args.rank, init=(b0, e0), max_iter=options.max_iter,
                                                  tol=options.tol, check_every=NMF_CHECK_EVERY), args.repeats)

            def peer_same():
                model = NMF(n_components=args.rank, beta_loss="kullback-leibler", solver="mu", init="custom", tol=0,
                            max_iter=res.n_iter)
                w = model.fit_transform(m, W=b0.copy(), H=e0.copy())
                return w, model.components_

            t_peer, (w, h) = time_it(peer_same, args.repeats)
            label = f"Jaw selective rows {m.shape[0]} x {m.shape[1]}"
            print(f"\nAs calibrate runs it (tol {options.tol}, D every {NMF_CHECK_EVERY} sweeps): {res.n_iter} sweeps,"
                  f" converged={res.converged}; the peer runs as many")
            print(f"{label:36s} {'scikit-learn mu (float64)':34s} {t_peer:8.3f} {kl_divergence(m, w @ h):14.6g} {1:7.2f}x")
            print(f"{label:36s} {'streamer fit_nmf (as calibrate)':34s} {t_ours:8.3f}"
                  f" {kl_divergence(m, res.basis @ res.weights):14.6g} {t_peer / t_ours:7.2f}x")

    print(f"\nLoad average: {os.getloadavg()[0]:.2f}")
    # Per-frame projection: the live path's cost, warm-started frame to frame as in the daemon.
    print()
    print("Projection of one frame on a frozen basis (projected Newton, KKT tolerance 1e-9), warm-started")
    print(f"{'matrix':36s} {'rank':>4s} {'p50 us':>8s} {'p99 us':>8s} {'iters p50':>9s} {'scipy L-BFGS-B p50/p99 us':>26s}")
    from scipy.optimize import minimize

    for label, m in matrices(args.data)[:1]:
        for rank in (8, 16):
            res = fit_nmf(m, rank, max_iter=200)
            proj = KLProjector(res.basis)
            frames = m[:, :600]
            times, iters = [], []
            e = None
            for j in range(frames.shape[1]):
                t = time.perf_counter()
                e = proj.project(frames[:, j], None, e)
                times.append(time.perf_counter() - t)
                iters.append(proj.last_iterations)
            b = res.basis
            peer_times = []
            x = None
            for j in range(0, frames.shape[1], 3):
                f = frames[:, j]
                t = time.perf_counter()
                fun = lambda v: float((b @ v).sum() - f @ np.log(np.maximum(b @ v, 1e-300)))  # noqa: E731
                jac = lambda v: b.sum(axis=0) - b.T @ (f / np.maximum(b @ v, 1e-300))  # noqa: E731
                x = minimize(fun, x if x is not None else np.ones(rank), jac=jac, method="L-BFGS-B",
                             bounds=[(0, None)] * rank, options={"ftol": 1e-12, "gtol": 1e-9}).x
                peer_times.append(time.perf_counter() - t)
            p = np.percentile
            print(f"{label:36s} {rank:4d} {p(times, 50) * 1e6:8.0f} {p(times, 99) * 1e6:8.0f} {np.median(iters):9.0f}"
                  f" {p(peer_times, 50) * 1e6:12.0f} / {p(peer_times, 99) * 1e6:.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
