#!/usr/bin/env python
"""Benchmark: the calibration NMF against scikit-learn's, and the per-frame projection.

Both NMFs start from the same B and E (NNDSVDa), run the same number of sweeps at the same rank, with no early
stop (scikit-learn: ``NMF(beta_loss='kullback-leibler', solver='mu', init='custom', tol=0)``), in one process.
Prints wall time and the final divergence D(M || BE) (evaluated in float64 by one function for both). Then the
fit as ``calibrate`` runs it (the selective method's rows, tol 1e-6, the divergence every 10 sweeps) beside
scikit-learn running the same number of sweeps from the same start, and the 1-minute load average.

The calibrate sections run both sides on ``--threads`` threads (default: one per CPU, as ``calibrate`` runs
``fit_nmf``; scikit-learn gets as many BLAS threads, its element-wise steps run on one); ``--threads 1`` is the
single-thread comparison.

``--sections calibrate-long`` runs the calibrate section on the matrix ``calibrate`` learns the basis from on the
half-hour take of ``tools/bench_calibrate.py`` (its 16,000 spanning frames); ``--sections overrelax`` prints
the over-relaxed step's sweeps and divergence at the stop beside Lee & Seung's own step on both shared takes.

``--sections sparse`` times one sweep of the blocked dense sweep ``fit_nmf`` runs (compiled passes), the same
blocks through BLAS, and three compiled sweeps measured and not adopted (defined below), on the Jaw selective
matrix and on the half-hour take of ``tools/bench_calibrate.py`` (246 x 216,000).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_nmf.py [--sections fixed,calibrate,sparse,projection]
        [--runs 3] [--ranks 8,16] [--data tests/data/animface]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

from threadpoolctl import threadpool_limits  # noqa: E402

from streamer.core.cores import usable_cores  # noqa: E402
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


# ------------------------------------------------------------------------------------------------------------------
# The sweep on the nonzeros only, measured against the blocked dense sweep ``fit_nmf`` runs (``--sparse``). Zeros of
# M add nothing to either numerator of the KL update (only to the row and column sums, which are constants), so a
# sweep over the nonzeros skips half of the selective matrix. Two compiled forms were tried: a CSC sweep (any
# pattern of zeros; per nonzero a dot product with its basis row, a division and an update of the numerators) and
# one for the sign-split structure (per frame and coordinate one of the two rows is the nonzero one, so each
# frame's 123 coordinates are processed as contiguous vectors with the basis row chosen by the sign). Both run the
# same multiplicative update in float64 accumulators; they are here to be measured, not used.
_FAST = {"reassoc", "contract"}


@njit(fastmath=_FAST, inline="always")
def _row_dot(b, i, e):
    """(B E)_ij for one nonzero: row i of the basis against frame j's weights."""
    a = 0.0
    for k in range(b.shape[1]):
        a += b[i, k] * e[k]
    return a


@njit(fastmath=_FAST)
def _csc_sweep(indptr, rows, vals, b, et, numer_b, update_e, want_d, floor):
    n, r = b.shape
    col = np.zeros(r)
    for i in range(n):
        for k in range(r):
            col[k] += b[i, k]
    numer_b[:, :] = 0.0
    ne = np.empty(r)
    acc = 0.0
    for j in range(et.shape[0]):
        e = et[j]
        if update_e:
            ne[:] = 0.0
            for p in range(indptr[j], indptr[j + 1]):
                i = rows[p]
                q = vals[p] / _row_dot(b, i, e)
                for k in range(r):
                    ne[k] += q * b[i, k]
            for k in range(r):
                v = e[k] * ne[k] / col[k]
                e[k] = v if v > floor else floor
        for p in range(indptr[j], indptr[j + 1]):
            i = rows[p]
            q = vals[p] / _row_dot(b, i, e)
            for k in range(r):
                numer_b[i, k] += q * e[k]
            if want_d:
                acc += vals[p] * np.log(q)
    return acc


@njit(fastmath=_FAST)
def _split_sweep(delta, bp, bn, et, np_tot, nn_tot, update_e, want_d, floor, flush):
    m, h = delta.shape
    r = bp.shape[0]
    dt = bp.dtype
    col = np.zeros(r)
    for k in range(r):
        for c in range(h):
            col[k] += bp[k, c] + bn[k, c]
    np_tot[:, :] = 0.0
    nn_tot[:, :] = 0.0
    npa = np.zeros((r, h), dt)
    nna = np.zeros((r, h), dt)
    sel = np.empty((r, h), dt)
    a = np.empty(h, dt)
    x = np.empty(h, dt)
    q = np.empty(h, dt)
    pf = np.empty(h, dt)
    qf = np.empty(h, dt)
    zf = np.empty(h, dt)
    ne = np.empty(r)
    acc = 0.0
    for j in range(m):
        e = et[j]
        dj = delta[j]
        for c in range(h):
            pos = dj[c] > 0
            pf[c] = 1.0 if pos else 0.0
            qf[c] = 0.0 if pos else 1.0
            x[c] = abs(dj[c])
            zf[c] = 1.0 if dj[c] == 0 else 0.0
        for k in range(r):
            sk, bpk, bnk = sel[k], bp[k], bn[k]
            for c in range(h):
                sk[c] = pf[c] * bpk[c] + qf[c] * bnk[c]       # exact: one of the two terms is zero
        for stage in range(2):
            if stage == 0 and not update_e:
                continue
            a[:] = 0.0
            for k in range(r):
                ek, sk = e[k], sel[k]
                for c in range(h):
                    a[c] += sk[c] * ek
            for c in range(h):
                q[c] = x[c] / a[c]
            if stage == 0:
                for k in range(r):
                    total = 0.0
                    sk = sel[k]
                    for c in range(h):
                        total += q[c] * sk[c]
                    ne[k] = total
                for k in range(r):
                    v = e[k] * ne[k] / col[k]
                    e[k] = v if v > floor else floor
            else:
                for k in range(r):
                    ek, pk, nk = e[k], npa[k], nna[k]
                    for c in range(h):
                        t = q[c] * ek
                        pk[c] += pf[c] * t
                        nk[c] += qf[c] * t
        if want_d:
            total = 0.0
            for c in range(h):
                total += x[c] * np.log(q[c] + zf[c])
            acc += total
        if (j + 1) % flush == 0 or j == m - 1:
            for k in range(r):
                for c in range(h):
                    np_tot[k, c] += npa[k, c]
                    nn_tot[k, c] += nna[k, c]
                    npa[k, c] = 0.0
                    nna[k, c] = 0.0
    return acc


# A fourth form, dense but fused: per frame (a column of M, contiguous), B E, the ratio and the E update's
# numerator in one pass, then B E again with the new E, the ratio and the B update's numerator (a rank-1 update):
# every loop runs over the basis's rows (vectorised, numpy's error model so that the division vectorises, rows padded
# to a multiple of 16), nothing n x m is ever stored. Measured 2026-12-25 against the BLAS blocks: slower (the
# products are at BLAS's floor already; docs/performance.md).
_FUSED = {"nnan", "ninf", "nsz", "reassoc", "contract"}


@njit(nogil=True, fastmath=_FUSED, error_model="numpy")
def _fused_sweep(b_t, col_sums, data_t, e_t, numer_b, update_e, floor):
    r, n = b_t.shape
    approx = np.empty(n, dtype=b_t.dtype)
    ratio = np.empty(n, dtype=b_t.dtype)
    numer_b[:, :] = 0
    for j in range(data_t.shape[0]):
        d, e = data_t[j], e_t[j]
        for again in range(2):
            if again == 0 and not update_e:
                continue
            b0, e0 = b_t[0], e[0]
            for i in range(n):
                approx[i] = b0[i] * e0
            for k in range(1, r):
                ek, bk = e[k], b_t[k]
                for i in range(n):
                    approx[i] += bk[i] * ek
            for i in range(n):
                ratio[i] = d[i] / approx[i]
            if again == 0:
                for k in range(r):
                    bk = b_t[k]
                    acc = bk[0] * ratio[0]
                    for i in range(1, n):
                        acc += bk[i] * ratio[i]
                    e[k] = max(e[k] * (acc / col_sums[k]), floor)
            else:
                for k in range(r):
                    ek, nk = e[k], numer_b[k]
                    for i in range(n):
                        nk[i] += ratio[i] * ek


def sparse_rows(delta: np.ndarray, rank: int, sweeps: int) -> list[tuple[str, float, float]]:
    """ms per sweep (median of ``sweeps``) and D after them for the dense sweeps (compiled passes, as ``fit_nmf``
    runs it, and BLAS), the two nonzero-only sweeps and the fused one, on the sign-split matrix of ``delta``
    (3K, m), all from the same NNDSVDa start."""
    from streamer.core.methods import split_signs
    from streamer.core.nmf import _CompiledSweep, _Sweep

    m = split_signs(delta)
    b0, e0 = nndsvda_init(m, rank)
    out = []
    # Dense, as fit_nmf runs it (float32 blocks, each half one compiled pass), and the same blocks through BLAS.
    # Each made when its turn comes, so that one is in memory at a time.
    for name, make in (("dense blocks, compiled passes (fit_nmf)", lambda: _CompiledSweep(m, None, b0, e0, 1 << 19)),
                       ("dense blocks, float32 BLAS (_Sweep)",
                        lambda: _Sweep(m, None, b0, e0, np.dtype(np.float32), 1 << 19))):
        sweep = make()
        sweep.first_divergence()
        times = []
        for _ in range(sweeps):
            t = time.perf_counter()
            sweep.run(False)
            times.append(time.perf_counter() - t)
        out.append((name, float(np.median(times)) * 1e3,
                    kl_divergence(m, sweep.b.astype(np.float64) @ sweep.weights().astype(np.float64))))
        del sweep
    # CSC over the nonzeros.
    mt = np.ascontiguousarray(m.T)
    nz = mt != 0
    indptr = np.concatenate([[0], np.cumsum(nz.sum(axis=1))]).astype(np.int64)
    rows = np.nonzero(nz)[1].astype(np.int32)
    vals = mt[nz].astype(np.float32)
    del mt, nz
    b, et = b0.copy(), np.ascontiguousarray(e0.T)
    numer = np.zeros_like(b)
    _csc_sweep(indptr, rows, vals, b, et, numer, False, False, 1e-150)
    times = []
    for _ in range(sweeps):
        t = time.perf_counter()
        b *= numer / et.sum(axis=0)
        np.maximum(b, 1e-150, out=b)
        _csc_sweep(indptr, rows, vals, b, et, numer, True, False, 1e-150)
        times.append(time.perf_counter() - t)
    out.append(("nonzeros only, CSC (numba)", float(np.median(times)) * 1e3, kl_divergence(m, b @ et.T)))
    del indptr, rows, vals
    # The sign-split structure, float32 vectors.
    h = delta.shape[0]
    d32 = np.ascontiguousarray(delta.T, dtype=np.float32)
    bp = np.ascontiguousarray(b0[:h].T, dtype=np.float32)
    bn = np.ascontiguousarray(b0[h:].T, dtype=np.float32)
    et = np.ascontiguousarray(e0.T, dtype=np.float32)
    npt, nnt = np.zeros((rank, h)), np.zeros((rank, h))
    _split_sweep(d32, bp, bn, et, npt, nnt, False, False, 1e-30, 64)
    times = []
    for _ in range(sweeps):
        t = time.perf_counter()
        e_sums = et.sum(axis=0, dtype=np.float64)[:, None]
        bp *= (npt / e_sums).astype(np.float32)
        bn *= (nnt / e_sums).astype(np.float32)
        np.maximum(bp, 1e-30, out=bp)
        np.maximum(bn, 1e-30, out=bn)
        _split_sweep(d32, bp, bn, et, npt, nnt, True, False, 1e-30, 64)
        times.append(time.perf_counter() - t)
    basis = np.concatenate([bp.T, bn.T]).astype(np.float64)
    out.append(("nonzeros only, sign-split vectors (numba)", float(np.median(times)) * 1e3,
                kl_divergence(m, basis @ et.T.astype(np.float64))))
    # Dense, fused per frame (numba), float32, in the blocks fit_nmf uses; padded rows: M 0, B 1 (out of the sums).
    n0 = m.shape[0]
    n = -(-n0 // 16) * 16
    padded = np.zeros((n, m.shape[1]), np.float32)
    padded[:n0] = m
    b = np.ones((n, rank), np.float32)
    b[:n0] = np.maximum(b0, 1e-15)
    e = np.maximum(e0, 1e-15).astype(np.float32)
    block = max(64, (1 << 19) // (3 * 4 * n0))
    blocks = [(np.ascontiguousarray(padded[:, j:j + block].T), np.ascontiguousarray(e[:, j:j + block].T),
               np.empty((rank, n), np.float32)) for j in range(0, m.shape[1], block)]
    floor = np.float32(1e-15)
    b_t, col = np.ascontiguousarray(b.T), b[:n0].sum(axis=0)
    for data_t, e_t, numer in blocks:
        _fused_sweep(b_t, col, data_t, e_t, numer, False, floor)
    times = []
    for _ in range(sweeps):
        t = time.perf_counter()
        numer = sum(k[2] for k in blocks)
        b[:n0] *= numer.T[:n0] / sum(k[1].sum(axis=0) for k in blocks)
        np.maximum(b, floor, out=b)
        b_t, col = np.ascontiguousarray(b.T), b[:n0].sum(axis=0)
        for data_t, e_t, numer in blocks:
            _fused_sweep(b_t, col, data_t, e_t, numer, True, floor)
        times.append(time.perf_counter() - t)
    weights = np.concatenate([k[1].T for k in blocks], axis=1).astype(np.float64)
    out.append(("dense, fused per frame (numba)", float(np.median(times)) * 1e3,
                kl_divergence(m, b[:n0].astype(np.float64) @ weights)))
    return out


def selective_delta(data_dir: Path, name: str = "JawMoCap"):
    """A shared take's displacements from neutral (3K, m), as ``calibrate`` (neutral 0:30) makes them."""
    from streamer.core.calibration import calibrate
    from streamer.core.stabilise import stabilise_frames
    from streamer.formats.takes import read_take

    take = read_take(data_dir / f"{name}.c3d")
    cal = calibrate(take, neutral=(0, 30), max_iter=1)
    head, _ = stabilise_frames(take.frames, cal.stabiliser())
    return (head - cal.neutral).reshape(take.n_frames, -1).T


def long_delta(minutes: float, data_dir: Path):
    """The displacements (3K, m) of the half-hour take ``tools/bench_calibrate.py`` builds, at 120 Hz."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_calibrate import build_take

    from streamer.core.calibration import calibrate
    from streamer.core.stabilise import stabilise_frames

    take = build_take(data_dir, minutes, 120.0)
    cal = calibrate(take, neutral=(0, 60), max_iter=1)
    head, _ = stabilise_frames(take.frames, cal.stabiliser())
    return (head - cal.neutral).reshape(take.n_frames, -1).T


def section_fixed(args, NMF):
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
    print(f"Load average: {os.getloadavg()[0]:.2f}")


def section_calibrate(args, NMF, long_take=False):
    """As ``calibrate`` runs it: the selective method's sign-split rows, tol 1e-6 with the divergence every
    NMF_CHECK_EVERY sweeps, at most 400 sweeps; the peer runs as many sweeps from the same start, on the same
    dense matrix and (a second peer, the Jaw take only) on it as a CSR matrix. ``--runs`` runs, each side once per
    run, alternating. With ``long_take`` the matrix is what ``calibrate`` learns the basis from on the half-hour
    take of ``tools/bench_calibrate.py``: its spanning subset of NMF_MAX_FRAMES frames."""
    import scipy.sparse

    from streamer.core.methods import NMF_CHECK_EVERY, NMF_MAX_FRAMES, NMFOptions, split_signs
    from streamer.core.spanning import spanning_frames

    if long_take:
        delta = long_delta(args.long_minutes, args.data)
        delta = delta[:, spanning_frames(delta.T, NMF_MAX_FRAMES)]
        label = f"{args.long_minutes:g}-minute take's basis frames"
    else:
        delta = selective_delta(args.data)
        label = "Jaw selective rows"
    m = split_signs(delta)
    del delta
    m_csr = None if long_take else scipy.sparse.csr_matrix(m)
    options = NMFOptions()
    threads = args.threads or usable_cores()
    print(f"\nAs calibrate runs it: {label} {m.shape[0]} x {m.shape[1]} ({np.mean(m == 0):.0%} zeros), "
          f"tol {options.tol}, D every {NMF_CHECK_EVERY} sweeps, at most {options.max_iter}; the peers run as many "
          f"sweeps from the same start; {threads} thread(s) each (ours its own, scikit-learn's through BLAS)")
    print(f"{'rank':>4s} {'run':>3s} {'sweeps':>6s} {'ours s':>7s} {'sklearn s':>9s} {'sklearn CSR s':>13s} "
          f"{'ratio':>6s} {'vs CSR':>6s} {'D ours':>12s} {'D sklearn':>12s} {'load':>5s}")
    for rank in args.ranks:
        b0, e0 = nndsvda_init(m, rank)
        for run in range(1, args.runs + 1):
            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            res = fit_nmf(m, rank, init=(b0, e0), max_iter=options.max_iter, tol=options.tol,
                          check_every=NMF_CHECK_EVERY, threads=threads)
            t_ours = time.perf_counter() - t0

            def peer(matrix):
                model = NMF(n_components=rank, beta_loss="kullback-leibler", solver="mu", init="custom", tol=0,
                            max_iter=res.n_iter)
                with threadpool_limits(threads, user_api="blas"):
                    t = time.perf_counter()
                    w = model.fit_transform(matrix, W=b0.copy(), H=e0.copy())
                    return time.perf_counter() - t, w @ model.components_

            t_peer, approx = peer(m)
            t_csr = peer(m_csr)[0] if m_csr is not None else float("nan")
            print(f"{rank:4d} {run:3d} {res.n_iter:6d} {t_ours:7.3f} {t_peer:9.3f} {t_csr:13.3f} "
                  f"{t_peer / t_ours:5.2f}x {t_csr / t_ours:5.2f}x {kl_divergence(m, res.basis @ res.weights):12.6g} "
                  f"{kl_divergence(m, approx):12.6g} {load:5.2f}")


def section_overrelax(args):
    """The over-relaxed step (``fit_nmf(..., overrelax=w)``) as ``calibrate`` would run it, on both shared takes'
    selective rows at several ranks: sweeps to the stop and D there, against Lee & Seung's own step (w = 1)."""
    from streamer.core.methods import NMF_CHECK_EVERY, NMFOptions, split_signs

    options = NMFOptions()
    ws = (1.0, 1.5, 1.9)
    print(f"\nOver-relaxed step, as calibrate would run it (tol {options.tol}, at most {options.max_iter} sweeps): "
          "sweeps run, D at the stop, seconds")
    print(f"{'take':8s} {'rank':>4s} " + " ".join(f"{f'w = {w:g}':>28s}" for w in ws) + f" {'load':>5s}")
    for take in ("JawMoCap", "CheeksMoCap"):
        m = split_signs(np.nan_to_num(selective_delta(args.data, take)))   # missing markers as no motion
        for rank in (4, 8, 12, 16):
            b0, e0 = nndsvda_init(m, rank)
            cells = []
            for w in ws:
                t = time.perf_counter()
                res = fit_nmf(m, rank, init=(b0, e0), max_iter=options.max_iter, tol=options.tol,
                              check_every=NMF_CHECK_EVERY, overrelax=w)
                cells.append(f"{res.n_iter:4d} {res.divergence[-1]:12.1f} {time.perf_counter() - t:6.3f} s")
            print(f"{take[:-5]:8s} {rank:4d} " + " ".join(f"{c:>28s}" for c in cells) + f" {os.getloadavg()[0]:5.2f}")


def section_sparse(args):
    print(f"\nOne sweep, ms (median of {args.sweeps}): the dense blocked sweeps against the sweeps over the "
          "nonzeros only, same start; D after those sweeps")
    print(f"{'matrix':28s} {'rank':>4s} {'sweep':42s} {'ms':>9s} {'D':>14s} {'load':>5s}")
    cases = [("Jaw selective 246 x 1590", selective_delta(args.data))]
    if args.long_minutes > 0:
        delta = long_delta(args.long_minutes, args.data)
        cases.append((f"{args.long_minutes:g} min 246 x {delta.shape[1]:,}", delta))
    for label, delta in cases:
        for rank in args.ranks:
            for name, ms, d in sparse_rows(delta, rank, args.sweeps):
                print(f"{label:28s} {rank:4d} {name:42s} {ms:9.2f} {d:14.8g} {os.getloadavg()[0]:5.2f}")


def section_projection(args):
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1] / "tests" / "data" / "animface")
    ap.add_argument("--rank", type=int, default=8, help="rank of the fixed-sweep rows")
    ap.add_argument("--ranks", default="8,16", help="ranks of the calibrate and sparse sections")
    ap.add_argument("--iterations", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3, help="best of, for the fixed-sweep rows")
    ap.add_argument("--runs", type=int, default=3, help="runs of the calibrate section (each side once per run)")
    ap.add_argument("--sweeps", type=int, default=5, help="sweeps timed per row of the sparse section")
    ap.add_argument("--long-minutes", type=float, default=30.0,
                    help="the long take of the sparse and calibrate-long sections, in minutes at 120 Hz (0: the "
                         "sparse section on the Jaw take only)")
    ap.add_argument("--threads", type=int, default=0,
                    help="threads of the calibrate sections, for both sides (ours: fit_nmf's own; scikit-learn: "
                         "its BLAS's); 0: one per CPU, as calibrate runs it")
    ap.add_argument("--sections", default="fixed,calibrate,projection",
                    help="comma-separated: fixed, calibrate, calibrate-long, overrelax, sparse, projection")
    args = ap.parse_args(argv)
    args.ranks = [int(r) for r in args.ranks.split(",") if r.strip()]
    sections = {x.strip() for x in args.sections.split(",") if x.strip()}
    try:
        from sklearn.decomposition import NMF
    except ImportError:
        print("scikit-learn is needed for the peer (pip install scikit-learn)", file=sys.stderr)
        return 2
    print(f"Load average before: {os.getloadavg()[0]:.2f}")
    if "fixed" in sections:
        section_fixed(args, NMF)
    if "calibrate" in sections:
        section_calibrate(args, NMF)
    if "calibrate-long" in sections:
        section_calibrate(args, NMF, long_take=True)
    if "overrelax" in sections:
        section_overrelax(args)
    if "sparse" in sections:
        section_sparse(args)
    if "projection" in sections:
        section_projection(args)
    print(f"\nLoad average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
