"""Non-negative matrix factorisation under the generalised KL divergence, and projection on a frozen basis.

Offline, :func:`fit_nmf` factorises a calibration matrix M (n x m, one column per frame) into a basis B (n x r)
and weights E (r x m) with Lee & Seung's multiplicative updates in the NIPS-2000 form (the normalising
denominators that the seed's Eq. 3 and 4 leave out), which never increase D(M || BE) over a full sweep. Missing
entries are left out through a 0/1 mask: they contribute neither to the fit nor to the divergence.

Live, :class:`KLProjector` finds one frame's weights with B frozen: minimise D(f || B e) over e >= 0. That problem
is convex in e but the multiplicative E update converges far too slowly for the 2σ switch (a small weight error
near the threshold is a visible jump), so a projected Newton method with an Armijo line search is used: for the
r <= 16 unknowns here it reaches the KKT conditions to near machine precision in a few iterations from a warm
start.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable

import numpy as np
from numba import njit
from scipy.linalg.lapack import dposv as _dposv
from threadpoolctl import threadpool_limits

from streamer.core.cores import usable_cores
from streamer.core.dense import REDUCE, cholesky, cholesky_substitute, dot as _dot
from streamer.errors import UsageError

#: Floor that keeps B E away from zero where M > 0 (log and division stay finite).
_TINY = 1e-12


def kl_divergence(m: np.ndarray, approx: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Generalised KL divergence D(M || A) = sum M log(M / A) - M + A, over unmasked entries, in float64.

    Entries with M = 0 contribute A (the limit of M log M).
    """
    m = np.asarray(m, dtype=np.float64)
    a = np.maximum(np.asarray(approx, dtype=np.float64), _TINY)
    with np.errstate(divide="ignore", invalid="ignore"):
        term = np.where(m > 0, m * np.log(m / a), 0.0) - m + a
    if mask is not None:
        term = term[mask]
    return float(term.sum())


def nndsvda_init(m: np.ndarray, rank: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic start (Boutsidis & Gallopoulos' NNDSVD, zeros filled with the mean: 'NNDSVDa').

    Each singular triplet is split into its positive and negative parts and the larger one is kept, which gives a
    sparse, non-negative, reproducible start close to the best rank-r approximation.

    Args:
        m: (n, m) non-negative, no NaN.
    Returns:
        B0 (n, rank), E0 (rank, m), float64.
    """
    u, s, vt = np.linalg.svd(m, full_matrices=False)
    n_rows, n_cols = m.shape
    b = np.zeros((n_rows, rank))
    e = np.zeros((rank, n_cols))
    b[:, 0] = np.sqrt(s[0]) * np.abs(u[:, 0])
    e[0, :] = np.sqrt(s[0]) * np.abs(vt[0, :])
    for j in range(1, min(rank, s.size)):
        x, y = u[:, j], vt[j, :]
        xp, xn = np.maximum(x, 0), np.maximum(-x, 0)
        yp, yn = np.maximum(y, 0), np.maximum(-y, 0)
        xpn, ypn = np.linalg.norm(xp), np.linalg.norm(yp)
        xnn, ynn = np.linalg.norm(xn), np.linalg.norm(yn)
        if xpn * ypn >= xnn * ynn:
            uu, vv, sigma = xp / (xpn or 1), yp / (ypn or 1), xpn * ypn
        else:
            uu, vv, sigma = xn / (xnn or 1), yn / (ynn or 1), xnn * ynn
        b[:, j] = np.sqrt(s[j] * sigma) * uu
        e[j, :] = np.sqrt(s[j] * sigma) * vv
    avg = m.mean()
    b[b < 1e-8 * max(avg, _TINY)] = avg
    e[e < 1e-8 * max(avg, _TINY)] = avg
    return b, e


@dataclass(frozen=True, eq=False)
class NMFResult:
    """Outcome of :func:`fit_nmf`.

    Attributes:
        basis: (n, r) float64, columns scaled to sum 1 (weights scaled to match; B E is unchanged).
        weights: (r, m) float64.
        divergence: D(M || BE) before the first sweep and after each one evaluated (every sweep by default:
            (sweeps + 1,); see ``check_every``).
        n_iter: sweeps run.
        converged: the relative decrease fell below ``tol`` before ``max_iter``.
    """

    basis: np.ndarray
    weights: np.ndarray
    divergence: np.ndarray
    n_iter: int
    converged: bool
    meta: dict = field(default_factory=dict)
    #: The sweep each ``divergence`` entry was evaluated after (0: the start); every sweep unless ``check_every``.
    divergence_sweeps: np.ndarray | None = None


def _check_data(m, rank, mask):
    """Step 1: the data as float64, its mask (None when everything is observed) and the observed matrix (masked
    entries 0), refusing what the factorisation cannot take."""
    m = np.asarray(m, dtype=np.float64)
    if m.ndim != 2:
        raise UsageError(f"NMF needs a matrix, got shape {m.shape}")
    n_rows, n_cols = m.shape
    if not 1 <= rank <= min(n_rows, n_cols):
        raise UsageError(f"rank must be between 1 and {min(n_rows, n_cols)}, got {rank}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != m.shape:
            raise UsageError(f"mask shape {mask.shape} differs from the data's {m.shape}")
        if mask.all():
            mask = None
    observed = m if mask is None else np.where(mask, m, 0.0)
    if not np.isfinite(observed).all():
        raise UsageError("NMF data has NaN or Inf in observed entries")
    if (observed < 0).any():
        raise UsageError("NMF data must be non-negative (offset or split it first)")
    return observed, mask


def _initial_factors(observed, mask, rank, init):
    """Step 2: the start (B0, E0): ``init`` checked, or NNDSVDa of the data (missing entries at their row's mean)."""
    n_rows, n_cols = observed.shape
    if init is None:
        filled = observed
        if mask is not None:
            counts = np.maximum(mask.sum(axis=1, keepdims=True), 1)
            row_mean = observed.sum(axis=1, keepdims=True) / counts
            filled = np.where(mask, observed, row_mean)
        return nndsvda_init(filled, rank)
    b0, e0 = (np.array(x, dtype=np.float64) for x in init)
    if b0.shape != (n_rows, rank) or e0.shape != (rank, n_cols):
        raise UsageError(f"init shapes {b0.shape}, {e0.shape} do not fit ({n_rows}, {rank}), ({rank}, {n_cols})")
    if (b0 < 0).any() or (e0 < 0).any():
        raise UsageError("init must be non-negative")
    return b0, e0


def fit_nmf(
    m: np.ndarray,
    rank: int,
    *,
    mask: np.ndarray | None = None,
    init: tuple[np.ndarray, np.ndarray] | None = None,
    max_iter: int = 500,
    tol: float = 1e-6,
    dtype=np.float32,
    track_divergence: bool = True,
    check_every: int = 1,
    progress: Callable[[int, float], None] | None = None,
    block_bytes: int = 1 << 19,
    overrelax: float = 1.0,
    threads: int | None = None,
) -> NMFResult:
    """Factorise M ~ B E under the KL divergence (Lee & Seung multiplicative updates, NIPS-2000 form).

    One sweep updates B then E::

        B <- B * ((W*M / BE) E^T) / (W E^T)
        E <- E * (B^T (W*M / BE)) / (B^T W)

    where W is the 0/1 mask of observed entries (all ones without a mask; then the denominators are the row sums
    of E and the column sums of B). With ``overrelax`` = w > 1 each entry's factor f above becomes f^w wherever
    that still lowers Lee & Seung's auxiliary function (:func:`_overrelaxed`), so every sweep still never
    increases D, and the same divergence is reached in fewer sweeps. In named steps, as scikit-learn splits its
    own: :func:`_check_data`, :func:`_initial_factors`, the sweep and its divergence, :func:`_finish`. The sweep
    is :class:`_CompiledSweep` (each half one compiled pass over a block) in float32 up to rank 16 without
    overrelaxation, and :class:`_Sweep` (BLAS products) otherwise. The work is done in ``dtype`` (float32 by
    default: half the memory traffic); the divergence is accumulated in float64.

    Args:
        m: (n, m) non-negative data; entries where ``mask`` is False may hold anything (NaN included).
        rank: r.
        mask: (n, m) bool, True where observed.
        init: (B0, E0); NNDSVDa of M (missing entries set to the row mean) when None.
        max_iter: sweep cap.
        tol: stop when the divergence's relative decrease, per sweep, is below this (0 = run all sweeps).
        track_divergence: evaluate D every ``check_every`` sweeps; with False only the first and last are
            evaluated and ``tol`` is ignored.
        check_every: sweeps between evaluations of D (each costs a log per entry, as much as a sweep): the
            convergence test then asks the decrease over those sweeps to be below ``check_every`` x ``tol``
            (scikit-learn checks every 10). The history holds D at sweep 0, every ``check_every``-th and the last
            (``NMFResult.divergence_sweeps``).
        progress: called as progress(sweep, divergence) after each sweep whose divergence is evaluated.
        overrelax: the exponent w of the over-relaxed step, in [1, 2) (1: Lee & Seung's own update).
        threads: threads that share a sweep's column blocks (None: one per CPU this process may run on, at most
            one per block). The result does not depend on it: every block's share of the next B update is kept
            apart and the shares are added in block order, as one thread adds them.
    """
    observed, mask = _check_data(m, rank, mask)
    b0, e0 = _initial_factors(observed, mask, rank, init)
    check_every = max(1, int(check_every))
    if not 1.0 <= overrelax < 2.0:
        raise UsageError(f"overrelax must be in [1, 2), got {overrelax}")
    sweep = _make_sweep(observed, mask, b0, e0, np.dtype(dtype), block_bytes, overrelax)
    n_threads = min(usable_cores() if threads is None else max(1, int(threads)), sweep.n_blocks)
    # BLAS held to one thread whatever ``threads``: the BLAS sweep's products are one BLAS call per block and
    # thread (a BLAS that also threaded them would put two of its threads on each core), and its float32 sums
    # depend on its thread count, which the factorisation must not.
    with threadpool_limits(1, user_api="blas"):
        if n_threads == 1:
            return _run_sweeps(sweep, max_iter, tol, track_divergence, check_every, progress)
        with ThreadPoolExecutor(n_threads - 1) as pool:
            sweep.share(pool, n_threads)
            return _run_sweeps(sweep, max_iter, tol, track_divergence, check_every, progress)


def _make_sweep(observed, mask, b0, e0, dt: np.dtype, block_bytes: int, overrelax: float):
    """The compiled sweep where it applies (float32, rank up to 16, Lee & Seung's own step), else BLAS's."""
    if dt == np.float32 and overrelax == 1.0 and b0.shape[1] <= _WIDTHS[-1]:
        return _CompiledSweep(observed, mask, b0, e0, block_bytes)
    return _Sweep(observed, mask, b0, e0, dt, block_bytes, overrelax)


def _run_sweeps(sweep: "_Sweep | _CompiledSweep", max_iter, tol, track_divergence, check_every, progress) -> NMFResult:
    """Step 3 to 5 repeated: sweeps until the divergence stops falling or ``max_iter``."""
    history = [sweep.first_divergence()]
    sweeps_at = [0]
    converged = False
    sweeps = 0
    for sweeps in range(1, max_iter + 1):
        # D costs a log per entry, as much as the sweep itself: evaluated only when the convergence test reads it.
        want = (track_divergence and sweeps % check_every == 0) or sweeps == max_iter
        d = sweep.run(want)
        if not want:
            continue
        history.append(d)
        sweeps_at.append(sweeps)
        if progress is not None:
            progress(sweeps, d)
        if track_divergence and tol > 0:
            prev = history[-2]
            if prev - d <= tol * (sweeps_at[-1] - sweeps_at[-2]) * max(abs(prev), _TINY):
                converged = True
                break
    return _finish(sweep.b, sweep.weights(), history, sweeps_at, sweeps, converged)


def _block_runs(n_blocks: int, n_threads: int) -> list[tuple[int, int]]:
    """(first, end) of ``n_threads`` contiguous runs of blocks as even as the count allows, none empty."""
    edges = np.linspace(0, n_blocks, max(1, n_threads) + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _finish(b, e, history, sweeps_at, sweeps, converged) -> NMFResult:
    """Step 6: float64 factors with B's columns scaled to sum 1 (E scaled to match: B E unchanged)."""
    b64 = b.astype(np.float64)
    e64 = np.array(e, dtype=np.float64)
    scale = b64.sum(axis=0)
    scale[scale <= 0] = 1.0
    b64 /= scale
    e64 *= scale[:, None]
    return NMFResult(basis=b64, weights=e64, divergence=np.array(history), n_iter=sweeps, converged=converged,
                     divergence_sweeps=np.array(sweeps_at))


class _Sweep:
    """Steps 3 to 5: the state of the multiplicative sweep and its divergence.

    The work is done in ``dtype`` with every n x m temporary allocated once. The sweep runs over column blocks
    small enough that a block of M, B E and the ratio stay in the CPU's L2 cache: the E update is separable by
    column, and the next B update's numerator (ratio E^T) is a sum over columns, so one pass per sweep after the B
    update does both halves. Same arithmetic as the textbook order. Each block is stored C-contiguous on its own:
    BLAS writes into it directly (a strided view of one big array makes matmul go through a copy, twice as slow).

    Blocks are independent within a pass, so threads share them (:meth:`share`: contiguous runs of blocks, one
    per thread; numpy's products and element-wise loops let go of the interpreter lock). Each block keeps its
    own share of the next B update's sums, and they are added in block order afterwards, so the sums, and the
    factorisation, are the same bits whatever the number of threads.
    """

    def __init__(self, observed, mask, b0, e0, dt, block_bytes, overrelax=1.0):
        n_rows, n_cols = observed.shape
        self.overrelax = overrelax
        data = observed.astype(dt)
        self.w = w = None if mask is None else mask.astype(dt)
        self.b = b0.astype(dt)
        e = e0.astype(dt)
        # Floors on B and E (not on B E): an entry of either can underflow to zero under repeated multiplicative
        # shrinking; kept above the floor, every product in B E stays a normal float and M / BE finite. The
        # floors are far below any value that matters (scikit-learn's mu clips the same way).
        self.floor = dt.type(1e-15 if dt == np.float32 else 1e-150)
        np.maximum(self.b, self.floor, out=self.b)
        np.maximum(e, self.floor, out=e)
        self.m_sum = float(observed.sum(dtype=np.float64))
        # log(ratio) is evaluated where M > 0 only: elsewhere 1 is added so the log is 0 (and M * log = 0).
        log_pad = (data == 0).astype(dt) if (data == 0).any() else None
        block = max(64, int(block_bytes // (3 * dt.itemsize * n_rows)))
        spans = [slice(j, min(j + block, n_cols)) for j in range(0, n_cols, block)]
        self.blocks = [_Block(data[:, j], None if w is None else w[:, j],
                              None if log_pad is None else log_pad[:, j], e[:, j]) for j in spans]
        self.numer_b = np.zeros_like(self.b)
        self.denom_b = np.zeros_like(self.b) if w is not None else None
        self.pool = None
        self.runs = [self.blocks]

    @property
    def n_blocks(self) -> int:
        return len(self.blocks)

    def share(self, pool: ThreadPoolExecutor | None, n_threads: int) -> None:
        """Splits the blocks into ``n_threads`` contiguous runs, the first for the calling thread, the rest for
        ``pool``."""
        self.pool = pool
        self.runs = [self.blocks[a:b] for a, b in _block_runs(len(self.blocks), n_threads)]

    def first_divergence(self) -> float:
        """D at the start (and the first B update's numerators)."""
        m_log_ratio = self._over_blocks(lambda run: [self._accumulate_b(k, True) for k in run])
        return m_log_ratio - self.m_sum + self._approx_sum()

    def _over_blocks(self, work) -> float:
        """``work(run)`` (a list of its blocks' shares of sum M log ratio) on every run of blocks, the first in
        this thread; then the blocks' shares of the next B update added in block order, and sum M log ratio."""
        others = [self.pool.submit(work, run) for run in self.runs[1:]]
        shares = work(self.runs[0])
        for future in others:
            shares.extend(future.result())
        self.numer_b[:] = 0
        for k in self.blocks:
            self.numer_b += k.numer_b
        if self.denom_b is not None:
            self.denom_b[:] = 0
            for k in self.blocks:
                self.denom_b += k.denom_b
        return sum(shares)

    def run(self, want_d: bool) -> float:
        """One sweep, B then E; D after it when ``want_d`` (else 0)."""
        b, floor, w = self.b, self.floor, self.w
        # Step 3, B: with a mask, a row (marker) or column (frame) that is never observed has a zero denominator
        # (and a zero numerator): floored, its factor goes to the floor instead of 0 / 0 = NaN spreading.
        e_row_sums = sum(k.e.sum(axis=1) for k in self.blocks)
        factor = self.numer_b / (e_row_sums if w is None else np.maximum(self.denom_b, floor))
        b *= _overrelaxed(factor, self.overrelax)
        np.maximum(b, floor, out=b)
        b_t = np.ascontiguousarray(b.T)
        col_sums = b.sum(axis=0)[:, None]

        # Step 4, E, block by block, and the next B update's numerators from the new E.
        def update_e(run):
            shares = []
            for k in run:
                np.matmul(b, k.e, out=k.approx)
                np.divide(k.data, k.approx, out=k.ratio)
                if k.w is not None:
                    np.multiply(k.ratio, k.w, out=k.ratio)
                np.matmul(b_t, k.ratio, out=k.numer_e)
                k.numer_e /= col_sums if k.w is None else np.maximum(b_t @ k.w, floor)
                k.e *= _overrelaxed(k.numer_e, self.overrelax)
                np.maximum(k.e, floor, out=k.e)
                shares.append(self._accumulate_b(k, want_d))
            return shares

        m_log_ratio = self._over_blocks(update_e)
        # Step 5, D = sum M log(M / BE) - sum M + sum W BE.
        return m_log_ratio - self.m_sum + self._approx_sum() if want_d else 0.0

    def _accumulate_b(self, k: "_Block", want_d: bool) -> float:
        """Block k's share of ratio E^T (and W E^T) for the next B update, kept on the block; returns its part of
        sum M log ratio."""
        np.matmul(self.b, k.e, out=k.approx)
        np.divide(k.data, k.approx, out=k.ratio)
        if k.w is not None:
            np.multiply(k.ratio, k.w, out=k.ratio)
            k.denom_b = k.w @ k.e.T
        k.numer_b = k.ratio @ k.e.T
        if not want_d:
            return 0.0
        sc = k.scratch
        if k.log_pad is None:
            np.log(k.ratio, out=sc)
        else:
            np.add(k.ratio, k.log_pad, out=sc)
            np.log(sc, out=sc)
        np.multiply(sc, k.data, out=sc)
        # Column sums in the working precision (a hundred-odd terms each), their total in float64: accurate to
        # about 1e-7 relative and four times cheaper than a float64 cast of every entry.
        return float(sc.sum(axis=0).sum(dtype=np.float64))

    def _approx_sum(self) -> float:
        if self.w is None:
            e_sums = sum(k.e.sum(axis=1, dtype=np.float64) for k in self.blocks)
            return float(self.b.sum(axis=0, dtype=np.float64) @ e_sums)
        # Column sums in the working precision, their total in float64 (as for sum M log ratio).
        return float(sum((k.w * k.approx).sum(axis=0).sum(dtype=np.float64) for k in self.blocks))

    def weights(self) -> np.ndarray:
        return np.concatenate([k.e for k in self.blocks], axis=1)


def _overrelaxed(factor: np.ndarray, w: float) -> np.ndarray:
    """Lee & Seung's multiplicative factors raised to the power ``w`` wherever that is still a descent step
    (in place; ``factor`` returned).

    For either update, Lee & Seung's auxiliary function G(x | x0), whose value at x0 is D and which bounds D from
    above, is separable by entry: each entry's term is c x - p log x, with its minimum at x0 f (f = p / (c x0), the
    factor of the textbook update). Scaled by f^w instead, the term changes by c x0 g(f), g(f) = f^w - 1 - w f log f,
    which for 1 <= w < 2 is not positive from f = 0 up to a bound f* (:func:`descent_bound`) and positive beyond it.
    Entries with f above f* take the textbook factor, so G, and with it D, never increases: the step overshoots
    each entry's minimum by (w - 1) of the way in log x and still lands lower.
    """
    if w == 1.0:
        return factor
    bound = factor.dtype.type(descent_bound(w))
    with np.errstate(divide="ignore"):
        power = np.log(factor)
    power *= factor.dtype.type(w)
    np.exp(power, out=power)
    np.copyto(factor, power, where=factor <= bound)
    return factor


@lru_cache(maxsize=None)
def descent_bound(w: float) -> float:
    """The f* of :func:`_overrelaxed`: the root above 1 of g(f) = f^w - 1 - w f log f (inf for w = 1, where g
    is never positive). g is negative on (0, 1) and (1, f*) and its root is simple, so bisection on log f finds it;
    the bound is taken a relative 1e-6 below the root (float32 rounding), on the descent side."""
    if w == 1.0:
        return math.inf
    def g(log_f):
        return math.expm1(w * log_f) - w * math.exp(log_f) * log_f
    lo, hi = 1e-6, 1.0
    while g(hi) <= 0:
        lo, hi = hi, 2 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(mid) <= 0 else (lo, mid)
    return math.exp(lo) * (1 - 1e-6)


class _Block:
    """One column block of the NMF sweep: its slices of M, W, the log padding and E, and its work arrays, all
    C-contiguous."""

    __slots__ = ("data", "w", "log_pad", "e", "approx", "ratio", "scratch", "numer_e", "numer_b", "denom_b")

    def __init__(self, data, w, log_pad, e):
        self.data = np.ascontiguousarray(data)
        self.w = None if w is None else np.ascontiguousarray(w)
        self.log_pad = None if log_pad is None else np.ascontiguousarray(log_pad)
        self.e = np.array(e, order="C")
        self.approx = np.empty_like(self.data)
        self.ratio = np.empty_like(self.data)
        self.scratch = np.empty_like(self.data)
        self.numer_e = np.empty_like(self.e)
        self.numer_b = self.denom_b = None


# ------------------------------------------------------------------------------------------------------------------
# The compiled sweep (float32, Lee & Seung's own step, rank up to 16; with or without a mask). Each half of the sweep
# is, row by row of a block, q_j = M_j / sum_k x_k y_kj and s_k = sum_j q_j y_kj: B E, the ratio and one numerator
# in one pass over the block, with nothing the size of the block written but on the sweeps whose divergence is
# evaluated, where the ratio is kept for it (BLAS's products and numpy's division are three passes, two of them
# writing). With a mask the same pass takes the half's denominators, sum_j W_j y_kj. The
# sums over k are written out term by term for a width of 8 or 16 (the rank padded with zero columns): the x_k and
# s_k are then scalars LLVM keeps in registers while it vectorises over j; a loop over k (a run-time trip count) it
# vectorises the wrong way. Row lengths are padded to a multiple of 16 (M and W 0, y 1 there, so q is 0 and adds
# nothing) so that no row ends in a scalar remainder on a machine with 512-bit vectors.

#: The sweep's widths: the rank rounded up to one of these. Above the last, :class:`_Sweep` (BLAS) runs.
_WIDTHS = (8, 16)
#: Row lengths are padded to a multiple of this (the float32 lanes of a 512-bit register).
_LANES = 16


@njit(nogil=True, cache=True, fastmath=REDUCE, inline="always")
def _sums8(v, y, k0, cols, out_row):
    """out_row[k0 + k] = sum_j v[j] y[k0 + k, j] for k < 8, j < ``cols``."""
    y0, y1, y2, y3 = y[k0], y[k0 + 1], y[k0 + 2], y[k0 + 3]
    y4, y5, y6, y7 = y[k0 + 4], y[k0 + 5], y[k0 + 6], y[k0 + 7]
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = np.float32(0.0)
    for j in range(cols):
        vj = v[j]
        s0 += vj * y0[j]
        s1 += vj * y1[j]
        s2 += vj * y2[j]
        s3 += vj * y3[j]
        s4 += vj * y4[j]
        s5 += vj * y5[j]
        s6 += vj * y6[j]
        s7 += vj * y7[j]
    out_row[k0], out_row[k0 + 1], out_row[k0 + 2], out_row[k0 + 3] = s0, s1, s2, s3
    out_row[k0 + 4], out_row[k0 + 5], out_row[k0 + 6], out_row[k0 + 7] = s4, s5, s6, s7


@njit(nogil=True, cache=True, fastmath=REDUCE, error_model="numpy")
def _ratio_dots8(x, y, d, w, rows, cols, out, den, ratio):
    """For i < ``rows``, j < ``cols``, the 8 columns of x and rows of y: out[i, k] = sum_j q_ij y[k, j] with
    q_ij = d[i, j] / (x[i] . y[:, j]); q written to ``ratio`` unless it is None (for the divergence); with a mask
    ``w`` (else None), den[i, k] = sum_j w[i, j] y[k, j]."""
    y0, y1, y2, y3, y4, y5, y6, y7 = y[0], y[1], y[2], y[3], y[4], y[5], y[6], y[7]
    for i in range(rows):
        di = d[i]
        x0, x1, x2, x3, x4, x5, x6, x7 = x[i, 0], x[i, 1], x[i, 2], x[i, 3], x[i, 4], x[i, 5], x[i, 6], x[i, 7]
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = np.float32(0.0)
        for j in range(cols):
            q = di[j] / (x0 * y0[j] + x1 * y1[j] + x2 * y2[j] + x3 * y3[j] + x4 * y4[j] + x5 * y5[j]
                         + x6 * y6[j] + x7 * y7[j])
            if ratio is not None:
                ratio[i, j] = q
            s0 += q * y0[j]
            s1 += q * y1[j]
            s2 += q * y2[j]
            s3 += q * y3[j]
            s4 += q * y4[j]
            s5 += q * y5[j]
            s6 += q * y6[j]
            s7 += q * y7[j]
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = s0, s1, s2, s3
        out[i, 4], out[i, 5], out[i, 6], out[i, 7] = s4, s5, s6, s7
        if w is not None:
            _sums8(w[i], y, 0, cols, den[i])


@njit(nogil=True, cache=True, fastmath=REDUCE, error_model="numpy")
def _ratio_dots16(x, y, d, w, rows, cols, out, den, ratio):
    """:func:`_ratio_dots8` for 16 columns of x and rows of y. The ratio's row is written first and the sums
    taken over it eight at a time: sixteen weights, sixteen sums and sixteen rows of y in one loop are more than
    the 32 vector registers, and their spills cost more than reading the row again from L1."""
    y0, y1, y2, y3, y4, y5, y6, y7 = y[0], y[1], y[2], y[3], y[4], y[5], y[6], y[7]
    y8, y9, y10, y11, y12, y13, y14, y15 = y[8], y[9], y[10], y[11], y[12], y[13], y[14], y[15]
    row = np.empty(cols, dtype=d.dtype)
    for i in range(rows):
        di = d[i]
        q = row if ratio is None else ratio[i]
        x0, x1, x2, x3, x4, x5, x6, x7 = x[i, 0], x[i, 1], x[i, 2], x[i, 3], x[i, 4], x[i, 5], x[i, 6], x[i, 7]
        x8, x9, x10, x11 = x[i, 8], x[i, 9], x[i, 10], x[i, 11]
        x12, x13, x14, x15 = x[i, 12], x[i, 13], x[i, 14], x[i, 15]
        for j in range(cols):
            q[j] = di[j] / (x0 * y0[j] + x1 * y1[j] + x2 * y2[j] + x3 * y3[j] + x4 * y4[j] + x5 * y5[j]
                            + x6 * y6[j] + x7 * y7[j] + x8 * y8[j] + x9 * y9[j] + x10 * y10[j] + x11 * y11[j]
                            + x12 * y12[j] + x13 * y13[j] + x14 * y14[j] + x15 * y15[j])
        _sums8(q, y, 0, cols, out[i])
        _sums8(q, y, 8, cols, out[i])
        if w is not None:
            _sums8(w[i], y, 0, cols, den[i])
            _sums8(w[i], y, 8, cols, den[i])


@njit(nogil=True, cache=True)
def _ratio_dots(x, y, d, w, rows, cols, out, den, ratio):
    if x.shape[1] == 8:
        _ratio_dots8(x, y, d, w, rows, cols, out, den, ratio)
    else:
        _ratio_dots16(x, y, d, w, rows, cols, out, den, ratio)


@njit(nogil=True, cache=True)
def _sweep_blocks(lo, hi, widths, data, data_t, w, w_t, b_pad, b_t, col_sums, e_pad, e_t, numer_e_t, denom_e_t,
                  numer_b, denom_b, floor, rank, ratio):
    """Blocks lo..hi-1 of a sweep after its B update: each block's E numerators by frame (over the transposed
    block), its E update (by B's column sums, or with a mask by B^T W, floored as :class:`_Sweep` floors it), and
    its share of the next B update's numerators from the new E (with a mask, of W E^T too; and the ratio, for the
    divergence, unless ``ratio`` is None)."""
    n_rows = data.shape[1]
    for blk in range(lo, hi):
        width = widths[blk]
        if w is None:
            _ratio_dots(e_t[blk], b_t, data_t[blk], None, width, data_t.shape[2], numer_e_t[blk], None, None)
        else:
            _ratio_dots(e_t[blk], b_t, data_t[blk], w_t[blk], width, data_t.shape[2], numer_e_t[blk],
                        denom_e_t[blk], None)
        for j in range(width):
            for k in range(rank):
                denom = col_sums[k] if w is None else max(denom_e_t[blk, j, k], floor)
                v = max(e_t[blk, j, k] * (numer_e_t[blk, j, k] / denom), floor)
                e_t[blk, j, k] = v
                e_pad[blk, k, j] = v
        _numerators_b(blk, data, w, b_pad, e_pad, numer_b, denom_b, ratio, n_rows, width)


@njit(nogil=True, cache=True)
def _numerators_b(blk, data, w, b_pad, e_pad, numer_b, denom_b, ratio, n_rows, width):
    """Block blk's share of the next B update's numerators (and with a mask its denominators, and the ratio
    unless it is None), over the block's columns padded to the lanes."""
    cols = (width + _LANES - 1) // _LANES * _LANES
    # Each case its own call: an expression that is None or an array would reach the kernel as an optional type,
    # tested for None at every entry of its inner loop.
    if w is None:
        if ratio is None:
            _ratio_dots(b_pad, e_pad[blk], data[blk], None, n_rows, cols, numer_b[blk], None, None)
        else:
            _ratio_dots(b_pad, e_pad[blk], data[blk], None, n_rows, cols, numer_b[blk], None, ratio[blk])
    elif ratio is None:
        _ratio_dots(b_pad, e_pad[blk], data[blk], w[blk], n_rows, cols, numer_b[blk], denom_b[blk], None)
    else:
        _ratio_dots(b_pad, e_pad[blk], data[blk], w[blk], n_rows, cols, numer_b[blk], denom_b[blk], ratio[blk])


@njit(nogil=True, cache=True)
def _first_numerators_b(lo, hi, widths, data, w, b_pad, e_pad, numer_b, denom_b, ratio):
    for blk in range(lo, hi):
        _numerators_b(blk, data, w, b_pad, e_pad, numer_b, denom_b, ratio, data.shape[1], widths[blk])


def _padded(length: int) -> int:
    return -(-length // _LANES) * _LANES


class _CompiledSweep:
    """Steps 3 to 5 as :class:`_Sweep` runs them, each half of each block one compiled pass (above).

    The blocks are stacked (block, rows, padded columns) in both orientations: by marker row for the B half
    and by frame for the E half, whose rows are then contiguous; the mask too. E is kept in both orientations (the
    B half reads it by row of the basis, the E half by frame). Threads share the blocks as they share
    :class:`_Sweep`'s, each block's shares of the next B update are added in block order, and nothing here calls
    BLAS (whose float32 sums depend on its own threads), so the result does not depend on the threads. The same
    arithmetic as :class:`_Sweep` but for the order of each sum: the same divergence to float32 rounding (within
    2e-6 relative over 30 sweeps on the test's matrices; nearer float64 than the BLAS sweep where they differ).
    """

    def __init__(self, observed, mask, b0, e0, block_bytes):
        dt = np.dtype(np.float32)
        n_rows, n_cols = observed.shape
        self.rank = rank = b0.shape[1]
        width = next(w for w in _WIDTHS if rank <= w)
        self.floor = dt.type(1e-15)
        block = min(_padded(max(64, int(block_bytes // (3 * dt.itemsize * n_rows)))), _padded(n_cols))
        spans = [(j, min(j + block, n_cols)) for j in range(0, n_cols, block)]
        self.n_blocks = n_blocks = len(spans)
        self.widths = np.array([b - a for a, b in spans], dtype=np.int64)
        rows_padded = _padded(n_rows)
        self.data = np.zeros((n_blocks, n_rows, block), dt)
        self.data_t = np.zeros((n_blocks, block, rows_padded), dt)
        masked = mask is not None
        self.w = np.zeros((n_blocks, n_rows, block), dt) if masked else None
        self.w_t = np.zeros((n_blocks, block, rows_padded), dt) if masked else None
        e = np.maximum(e0, self.floor).astype(dt)
        # Padding: E's padded columns and B^T's padded columns hold 1 (a positive B E where M is 0); the rank's
        # padding is 0 in both factors.
        self.e_pad = np.ones((n_blocks, width, block), dt)
        self.e_pad[:, rank:] = 0
        self.e_t = np.zeros((n_blocks, block, width), dt)
        for i, (a, b) in enumerate(spans):
            self.data[i, :, :b - a] = observed[:, a:b]
            self.data_t[i, :b - a, :n_rows] = observed[:, a:b].T
            self.e_pad[i, :rank, :b - a] = e[:, a:b]
            self.e_t[i, :b - a, :rank] = e[:, a:b].T
            if masked:
                self.w[i, :, :b - a] = mask[:, a:b]
                self.w_t[i, :b - a, :n_rows] = mask[:, a:b].T
        self.b = np.maximum(b0, self.floor).astype(dt)
        self.b_pad = np.zeros((n_rows, width), dt)
        self.b_t = np.ones((width, rows_padded), dt)
        self.b_t[rank:] = 0
        self.numer_e_t = np.zeros((n_blocks, block, width), dt)
        self.denom_e_t = np.zeros((n_blocks, block, width), dt) if masked else None
        self.numer_b = np.zeros((n_blocks, n_rows, width), dt)
        self.denom_b = np.zeros((n_blocks, n_rows, width), dt) if masked else None
        self.ratio = np.zeros_like(self.data)
        # log(ratio) is taken where M > 0 only: elsewhere (padding included) 1 is added so the log is 0.
        self.log_pad = (self.data == 0).astype(dt)
        self.scratch = np.empty_like(self.data)
        self.m_sum = float(observed.sum(dtype=np.float64))
        self.pool = None
        self.runs = [(0, n_blocks)]

    def share(self, pool: ThreadPoolExecutor | None, n_threads: int) -> None:
        """As :meth:`_Sweep.share`: ``n_threads`` contiguous runs of blocks, the first for the calling thread."""
        self.pool = pool
        self.runs = _block_runs(self.n_blocks, n_threads)

    def _set_b(self) -> None:
        r = self.rank
        self.b_pad[:, :r] = self.b
        self.b_t[:r, :self.b.shape[0]] = self.b.T

    def _in_runs(self, kernel, *args) -> None:
        others = [self.pool.submit(kernel, a, b, *args) for a, b in self.runs[1:]]
        kernel(*self.runs[0], *args)
        for future in others:
            future.result()

    def first_divergence(self) -> float:
        self._set_b()
        self._in_runs(_first_numerators_b, self.widths, self.data, self.w, self.b_pad, self.e_pad, self.numer_b,
                      self.denom_b, self.ratio)
        return self._divergence()

    def run(self, want_d: bool) -> float:
        """One sweep, B then E; D after it when ``want_d`` (else 0)."""
        r, b, floor = self.rank, self.b, self.floor
        # Step 3, B: the blocks' shares added in block order (floored denominators with a mask, as in _Sweep).
        numer = self.numer_b.sum(axis=0)[:, :r]
        if self.w is None:
            denom = self.e_t.sum(axis=(0, 1))[:r]
        else:
            denom = np.maximum(self.denom_b.sum(axis=0)[:, :r], floor)
        b *= numer / denom
        np.maximum(b, floor, out=b)
        self._set_b()
        # Step 4, E, block by block, and the next B update's numerators from the new E.
        self._in_runs(_sweep_blocks, self.widths, self.data, self.data_t, self.w, self.w_t, self.b_pad, self.b_t,
                      b.sum(axis=0), self.e_pad, self.e_t, self.numer_e_t, self.denom_e_t, self.numer_b,
                      self.denom_b, floor, r, self.ratio if want_d else None)
        return self._divergence() if want_d else 0.0

    def _divergence(self) -> float:
        """Step 5, D = sum M log(M / BE) - sum M + sum W BE, from the ratio of the last B pass."""
        sc = self.scratch
        np.add(self.ratio, self.log_pad, out=sc)
        np.log(sc, out=sc)
        np.multiply(sc, self.data, out=sc)
        # Column sums in the working precision, their total in float64 (as in _Sweep).
        m_log_ratio = float(sc.sum(axis=1).sum(dtype=np.float64))
        r = self.rank
        if self.w is None:
            e_sums = self.e_t[:, :, :r].sum(axis=(0, 1), dtype=np.float64)
            approx_sum = float(self.b.sum(axis=0, dtype=np.float64) @ e_sums)
        else:
            # sum W BE = sum_ik B_ik (W E^T)_ik, and the last B pass left W E^T's shares.
            w_et = self.denom_b.sum(axis=0)[:, :r]
            approx_sum = float((self.b.astype(np.float64) * w_et).sum())
        return m_log_ratio - self.m_sum + approx_sum

    def weights(self) -> np.ndarray:
        return np.concatenate([self.e_t[i, :w, :self.rank].T for i, w in enumerate(self.widths)], axis=1)


def _solve(h: np.ndarray, g: np.ndarray, diag: np.ndarray) -> np.ndarray:
    """h^-1 g for a small symmetric positive (semi)definite h; a diagonal step if h is not positive definite.

    LAPACK's Cholesky solve directly: for r <= 16 numpy's generic solve costs five times as much in overhead.
    (The projector itself runs :func:`_kl_project`, compiled, with its own Cholesky; this is for Python callers.)
    """
    _, x, info = _dposv(h, g, lower=0, overwrite_a=0, overwrite_b=0)
    if info != 0:
        return g / diag
    return x


@njit(cache=True)
def _cholesky_solve(h, g, diag, out, factor):
    """out <- h^-1 g by Cholesky (:mod:`streamer.core.dense`), or g / diag if h is not positive definite (the
    diagonal step, as :func:`_solve` falls back to)."""
    if cholesky(h, factor):
        cholesky_substitute(factor, g, out)
    else:
        for i in range(g.shape[0]):
            out[i] = g[i] / diag[i]


@njit(cache=True, fastmath=REDUCE)
def _weighted_dot(a, b, w, n):
    """sum(a[:n] * b[:n] * w[:n]) on SIMD lanes."""
    total = 0.0
    for i in range(n):
        total += a[i] * b[i] * w[i]
    return total


@njit(cache=True)
def _fitted(bpt, npos, e, y_out):
    """y <- B+ e over the positive rows, with B+ stored transposed ((r, n): each basis column contiguous, so
    the loop over the rows is a vector update)."""
    r = e.shape[0]
    for i in range(npos):
        y_out[i] = 0.0
    for j in range(r):
        ej = e[j]
        row = bpt[j]
        for i in range(npos):
            y_out[i] += row[i] * ej


@njit(cache=True)
def _log_term(xp, y, npos):
    """x+ . log(y) over the positive rows."""
    total = 0.0
    for i in range(npos):
        total += xp[i] * np.log(y[i])
    return total


@njit(cache=True)
def _objective(bpt, xp, npos, col_sums, e, y_out):
    """y <- B+ e over the positive rows, and phi = sum(B e) - x+ . log(y) (the KL divergence up to a constant);
    phi is NaN when a fitted value is not positive."""
    r = e.shape[0]
    phi = 0.0
    for j in range(r):
        phi += col_sums[j] * e[j]
    _fitted(bpt, npos, e, y_out)
    return phi - _log_term(xp, y_out, npos)


@njit(cache=True)
def _line_search(bpt, xp, npos, col_sums, e, step, grad, phi, y, trial, y_trial):
    """Armijo search along the projection arc e(a) = max(e - a step, 0); fills trial, y_trial.
    Returns (accepted, alpha, phi_trial)."""
    r = e.shape[0]
    alpha = 1.0
    for _ in range(40):
        for j in range(r):
            trial[j] = max(e[j] - alpha * step[j], 0.0)
        # Refuse steps that collapse a fitted value (more than 1000-fold at once): they land next to the log
        # barrier, where Newton crawls.
        _fitted(bpt, npos, trial, y_trial)
        ok = True
        for i in range(npos):
            if not y_trial[i] >= 1e-3 * y[i]:
                ok = False
        if ok:
            phi_trial = 0.0
            decrease = 0.0
            for j in range(r):
                phi_trial += col_sums[j] * trial[j]
                decrease += grad[j] * (e[j] - trial[j])
            phi_trial -= _log_term(xp, y_trial, npos)
            # Below phi's rounding (|phi| x 1e-16) a decrease cannot be seen: take the step on the model's word,
            # else the last Newton step near the optimum is refused and precision stalls at ~1e-8.
            if phi_trial <= phi - 1e-4 * decrease or 0.0 <= decrease <= 1e-13 * (abs(phi) + 1.0):
                return True, alpha, phi_trial
        alpha *= 0.5
    return False, 0.0, phi


@njit(cache=True)
def _kl_project(basis, f, present, start, has_start, tol, max_iter, newton_stop, e):
    """The projected Newton iteration of :meth:`KLProjector.project`, compiled: e <- argmin D(f || B e), e >= 0,
    over the rows ``present``. Returns (iterations, converged). Same steps and tests as the description there."""
    n, r = basis.shape
    col_sums = np.zeros(r)
    bpt = np.empty((r, n))          # the positive rows of B, transposed (see _fitted)
    xp = np.empty(n)
    npos = 0
    total = 0.0
    for i in range(n):
        if present[i]:
            x = f[i]
            total += x
            for j in range(r):
                col_sums[j] += basis[i, j]
            # Rows with f = 0 add only sum(B e) to the objective: they enter through col_sums, not the log terms.
            if x > 0:
                for j in range(r):
                    bpt[j, npos] = basis[i, j]
                xp[npos] = x
                npos += 1
    col_total = 0.0
    for j in range(r):
        col_total += col_sums[j]
    cold = total / max(col_total, _TINY)
    if has_start:
        # Lift the previous frame's weights a little off zero (a weight that was exactly 0 may be needed now), then
        # scale them to the frame's mass (the KL optimum along their ray: sum(B e) = sum f).
        any_nonzero = False
        mean = 0.0
        for j in range(r):
            e[j] = max(start[j], 0.0)
            mean += e[j]
            any_nonzero = any_nonzero or e[j] != 0.0
        mean /= r
        for j in range(r):
            e[j] += 1e-6 * max(mean, _TINY) if any_nonzero else cold
        mass = 0.0
        for j in range(r):
            mass += col_sums[j] * e[j]
        if mass > 0:
            for j in range(r):
                e[j] *= total / mass
    else:
        for j in range(r):
            e[j] = cold
    y = np.empty(n)
    phi = _objective(bpt, xp, npos, col_sums, e, y)
    y_min = np.inf
    for i in range(npos):
        y_min = min(y_min, y[i])
    if npos and y_min <= 0:
        for j in range(r):
            e[j] = cold
        phi = _objective(bpt, xp, npos, col_sums, e, y)
    grad = np.empty(r)
    hess = np.empty((r, r))
    diag = np.empty(r)
    newton_diag = np.empty(r)
    step = np.empty(r)
    trial = np.empty(r)
    y_trial = np.empty(n)
    w = np.empty(n)
    ratio = np.empty(n)
    free = np.empty(r, dtype=np.int64)
    h = np.empty((r, r))
    factor = np.empty((r, r))
    g_free = np.empty(r)
    d_free = np.empty(r)
    s_free = np.empty(r)
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        for i in range(npos):
            q = xp[i] / y[i]
            ratio[i] = q
            w[i] = q / y[i]
        # The gradient col_sums - B+^T (x / y) and the Hessian B+^T diag(x / y^2) B+, as dot products over the
        # positive rows (contiguous in bpt).
        for j in range(r):
            grad[j] = col_sums[j] - _dot(bpt[j], ratio, npos)
            for k in range(j, r):
                hess[j, k] = _weighted_dot(bpt[j], bpt[k], w, npos)
        for j in range(r):
            for k in range(j):
                hess[j, k] = hess[k, j]
        scale = 1.0
        for j in range(r):
            scale = max(scale, e[j])
        kkt = 0.0
        for j in range(r):
            d = hess[j, j]
            diag[j] = d if d >= _TINY else _TINY
            newton_diag[j] = grad[j] / diag[j]
            kkt = max(kkt, abs(min(e[j], newton_diag[j])))
        # KKT residual |min(e, g / h)| (in weight units): also the projected diagonal step.
        if kkt <= tol * scale:
            converged = True
            break
        # Bound-constrained Newton (Bertsekas 1982): variables within eps of the bound whose gradient pushes them
        # onto it are held by a diagonal step; Newton acts on the rest.
        eps = min(1e-2 * scale, kkt)
        n_free = 0
        for j in range(r):
            if not (e[j] <= eps and grad[j] > 0):
                free[n_free] = j
                n_free += 1
        for j in range(r):
            step[j] = newton_diag[j]
        if n_free:
            trace = 0.0
            for a in range(n_free):
                trace += hess[free[a], free[a]]
            for a in range(n_free):
                for b in range(n_free):
                    h[a, b] = hess[free[a], free[b]]
                h[a, a] += 1e-12 * trace + _TINY
                g_free[a] = grad[free[a]]
                d_free[a] = diag[free[a]]
            _cholesky_solve(h[:n_free, :n_free], g_free[:n_free], d_free[:n_free], s_free[:n_free],
                            factor[:n_free, :n_free])
            for a in range(n_free):
                step[free[a]] = s_free[a]
        # Armijo search; if the Newton direction fails (it need not descend once the projection bends it), fall
        # back to the diagonal (scaled gradient) step.
        accepted, alpha, phi_trial = _line_search(bpt, xp, npos, col_sums, e, step, grad, phi, y, trial, y_trial)
        if not accepted:
            accepted, alpha, phi_trial = _line_search(bpt, xp, npos, col_sums, e, newton_diag, grad, phi, y, trial,
                                                      y_trial)
            alpha = 0.0  # never treat a fallback step as a converged Newton step
        if not accepted:
            converged = True  # no descent left at float precision: at the optimum
            break
        moved = 0.0
        same_face = True
        for j in range(r):
            moved = max(moved, abs(trial[j] - e[j]))
            same_face = same_face and ((trial[j] > 0) == (e[j] > 0))
            e[j] = trial[j]
        for i in range(npos):
            y[i] = y_trial[i]
        phi = phi_trial
        # A full Newton step this small, on an unchanged active set, leaves an error of order its square
        # (quadratic convergence), far below tol.
        if alpha == 1.0 and same_face and moved <= newton_stop * scale:
            converged = True
            break
    return it, converged


@njit(cache=True)
def _project_frames(basis, rows, present, start, has_start, tol, max_iter, newton_stop, out):
    """out[j] <- the weights of frame ``rows[j]`` (over its ``present`` entries), each warm-started from the
    previous frame's (the first from ``start`` if ``has_start``): :meth:`KLProjector.project` frame after frame,
    without a Python call per frame. Returns the number of frames that did not converge."""
    r = basis.shape[1]
    previous = start.copy()
    e = np.empty(r)
    unconverged = 0
    for j in range(rows.shape[0]):
        _, converged = _kl_project(basis, rows[j], present[j], previous, has_start or j > 0, tol, max_iter,
                                   newton_stop, e)
        if not converged:
            unconverged += 1
        for k in range(r):
            out[j, k] = e[k]
            previous[k] = e[k]
    return unconverged


class KLProjector:
    """Weights of frames on a frozen basis: argmin over e >= 0 of D(f || B e), by projected Newton.

    Precision: iteration stops when the KKT residual max_i |min(e_i, g_i / h_i)| (g the gradient, h the Hessian
    diagonal: a step in weight units) is at most ``tol`` times max(1, max e), or after a full Newton step shorter
    than ``newton_stop`` times max(1, max e) (convergence is quadratic, so the error left is of the order of its
    square). With the defaults (1e-9, 1e-6) the weights are within 2e-9 of the optimum relative to max(1, max e)
    (measured against L-BFGS-B at tight tolerance on every 10th frame of the Jaw take): far below what could move a
    weight across a 2σ threshold. A warm start from the previous frame usually converges in 3 to 5 iterations.

    The iteration (:func:`_kl_project`) is compiled with numba: at r <= 16 and a few hundred rows each step is a
    few hundred flops, and as numpy calls it cost ~0.7 ms a frame in call overhead alone.

    Args:
        basis: (n, r) non-negative.
    """

    def __init__(self, basis: np.ndarray, *, tol: float = 1e-9, max_iter: int = 50, newton_stop: float = 1e-6):
        basis = np.asarray(basis, dtype=np.float64)
        if basis.ndim != 2 or (basis < 0).any() or not np.isfinite(basis).all():
            raise UsageError("basis must be a finite non-negative (n, r) matrix")
        self.basis = np.ascontiguousarray(basis)
        self.col_sums = basis.sum(axis=0)
        self.tol = tol
        self.max_iter = max_iter
        self.newton_stop = newton_stop
        self.last_iterations = 0
        self.last_converged = True
        self._all_rows = np.ones(basis.shape[0], dtype=bool)
        self._no_start = np.zeros(basis.shape[1])

    @property
    def rank(self) -> int:
        return self.basis.shape[1]

    def project(self, f: np.ndarray, present: np.ndarray | None = None, start: np.ndarray | None = None,
                out: np.ndarray | None = None) -> np.ndarray:
        """Weights (r,) of one frame.

        Args:
            f: (n,) non-negative data (entries not ``present`` are ignored, they may be NaN).
            present: (n,) bool rows to use; None = all.
            start: warm start (r,), e.g. the previous frame's weights.
            out: (r,) float64 array to write the weights into (and return); a new one when None.
        """
        e = np.empty(self.basis.shape[1]) if out is None else out
        # C-contiguous: the compiled iteration takes that one layout (a column of a matrix is copied).
        f = np.ascontiguousarray(f, dtype=np.float64)
        rows = self._all_rows if present is None else np.ascontiguousarray(present, dtype=bool)
        has_start = start is not None
        start = self._no_start if start is None else np.ascontiguousarray(start, dtype=np.float64)
        self.last_iterations, self.last_converged = _kl_project(
            self.basis, f, rows, start, has_start, float(self.tol), int(self.max_iter), float(self.newton_stop), e)
        return e

    def project_many(self, data: np.ndarray, present: np.ndarray | None = None) -> np.ndarray:
        """Weights (r, m) of columns of ``data`` (n, m), each warm-started from the previous column."""
        frames = np.ascontiguousarray(np.asarray(data, dtype=np.float64).T)
        return self.project_frames(frames, None if present is None else np.asarray(present, dtype=bool).T).T

    def project_frames(self, frames: np.ndarray, present: np.ndarray | None = None,
                       start: np.ndarray | None = None) -> np.ndarray:
        """Weights (m, r) of the rows of ``frames`` (m, n) (entries not ``present`` ignored), each warm-started
        from the previous row's, the first from ``start`` (e.g. the last of an earlier chunk) when given."""
        frames = np.ascontiguousarray(frames, dtype=np.float64)
        if present is None:
            present = np.ones(frames.shape, dtype=bool)
        present = np.ascontiguousarray(present, dtype=bool)
        out = np.empty((frames.shape[0], self.rank))
        has_start = start is not None
        first = self._no_start if start is None else np.ascontiguousarray(start, dtype=np.float64)
        _project_frames(self.basis, frames, present, first, has_start, float(self.tol), int(self.max_iter),
                        float(self.newton_stop), out)
        return out
