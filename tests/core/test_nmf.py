"""KL NMF (fit_nmf) and the projection on a frozen basis (KLProjector), against answers known by construction,
an independent transcription of the masked multiplicative updates, scikit-learn's NMF and scipy's L-BFGS-B."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from conftest import kl_objective, lbfgsb_projection
from streamer.core.nmf import KLProjector, _overrelaxed, descent_bound, fit_nmf, kl_divergence
from streamer.errors import UsageError


def parts_factors(n=30, r=4, m=120, seed=3):
    """B_true with partly disjoint supports (parts, so the factorisation is essentially unique) and E_true."""
    rng = np.random.default_rng(seed)
    b = rng.uniform(0.0, 1.0, (n, r)) * (rng.uniform(size=(n, r)) < 0.5) + 0.01
    e = rng.uniform(0.0, 2.0, (r, m)) * (rng.uniform(size=(r, m)) < 0.7)
    return b, e


def noisy_matrix(n=40, m=150, seed=5):
    """Positive data that no low rank reproduces exactly."""
    rng = np.random.default_rng(seed)
    return rng.gamma(2.0, 1.0, (n, m)) + np.outer(rng.uniform(0, 3, n), rng.uniform(0, 3, m))


def random_mask(shape, missing=0.15, seed=7):
    return np.random.default_rng(seed).uniform(size=shape) >= missing


def reference_masked_mu(m, mask, b, e, sweeps):
    """Lee & Seung's KL multiplicative updates with a 0/1 weight matrix W, written out independently, float64:
    B <- B (((W M) / BE) E^T) / (W E^T), then E <- E (B^T ((W M) / BE)) / (B^T W)."""
    w = mask.astype(np.float64)
    wm = np.where(mask, m, 0.0)
    b, e = b.copy(), e.copy()
    for _ in range(sweeps):
        b = b * ((wm / (b @ e)) @ e.T) / (w @ e.T)
        e = e * (b.T @ (wm / (b @ e))) / (b.T @ w)
    return b, e


def masked_kl(m, approx, mask):
    return kl_objective(m[mask], approx[mask])


# ------------------------------------------------------------------------------------------------ fit: answers
def test_exact_low_rank_matrix_is_reproduced():
    b_true, e_true = parts_factors()
    m = b_true @ e_true
    result = fit_nmf(m, 4, max_iter=1500, tol=0)
    approx = result.basis @ result.weights
    assert kl_objective(m, approx) / m.sum() < 1e-7
    assert np.linalg.norm(approx - m) / np.linalg.norm(m) < 1e-3
    # The basis found is B_true's columns (up to order and scale): match each true column to its nearest one.
    true_cols = b_true / b_true.sum(axis=0)
    for j in range(4):
        errors = np.abs(result.basis - true_cols[:, [j]]).max(axis=0)
        assert errors.min() < 0.02 * true_cols[:, j].max()


def test_reported_divergence_is_the_true_divergence_of_the_result():
    m = noisy_matrix()
    result = fit_nmf(m, 5, max_iter=60, tol=0)
    assert result.divergence.shape == (61,)
    assert result.n_iter == 60
    assert result.divergence[-1] == pytest.approx(kl_objective(m, result.basis @ result.weights), rel=1e-5)


def test_basis_columns_sum_to_one_and_weights_carry_the_scale():
    m = noisy_matrix()
    result = fit_nmf(m, 5, max_iter=30, tol=0)
    np.testing.assert_allclose(result.basis.sum(axis=0), 1.0, rtol=1e-12)
    assert result.basis.dtype == np.float64 and result.weights.dtype == np.float64
    assert (result.basis >= 0).all() and (result.weights >= 0).all()


def test_float64_iterates_match_an_independent_transcription_of_the_updates():
    m = noisy_matrix()
    rng = np.random.default_rng(11)
    b0, e0 = rng.uniform(0.2, 1.0, (40, 5)), rng.uniform(0.2, 1.0, (5, 150))
    full = np.ones(m.shape, dtype=bool)
    b_ref, e_ref = reference_masked_mu(m, full, b0, e0, 25)
    result = fit_nmf(m, 5, init=(b0, e0), max_iter=25, tol=0, dtype=np.float64)
    np.testing.assert_allclose(result.basis @ result.weights, b_ref @ e_ref, rtol=1e-9)


def test_masked_float64_iterates_match_an_independent_transcription():
    m = noisy_matrix()
    mask = random_mask(m.shape)
    rng = np.random.default_rng(12)
    b0, e0 = rng.uniform(0.2, 1.0, (40, 5)), rng.uniform(0.2, 1.0, (5, 150))
    b_ref, e_ref = reference_masked_mu(m, mask, b0, e0, 25)
    result = fit_nmf(m, 5, mask=mask, init=(b0, e0), max_iter=25, tol=0, dtype=np.float64)
    np.testing.assert_allclose(result.basis @ result.weights, b_ref @ e_ref, rtol=1e-9)
    assert result.divergence[-1] == pytest.approx(masked_kl(m, b_ref @ e_ref, mask), rel=1e-9)


def test_float32_default_stays_close_to_float64():
    m = noisy_matrix()
    d32 = fit_nmf(m, 5, max_iter=100, tol=0).divergence[-1]
    d64 = fit_nmf(m, 5, max_iter=100, tol=0, dtype=np.float64).divergence[-1]
    assert d32 == pytest.approx(d64, rel=1e-4)


def test_masked_fit_recovers_a_low_rank_matrix_and_predicts_the_hidden_entries():
    b_true, e_true = parts_factors(seed=4)
    m = b_true @ e_true
    mask = random_mask(m.shape, missing=0.1, seed=1)
    result = fit_nmf(m, 4, mask=mask, max_iter=2000, tol=0)
    approx = result.basis @ result.weights
    assert masked_kl(m, approx, mask) / m[mask].sum() < 1e-6
    # Entries the fit never saw are predicted by the low-rank structure.
    hidden = ~mask
    assert np.linalg.norm(approx[hidden] - m[hidden]) / np.linalg.norm(m[hidden]) < 0.02


def test_a_frame_seen_nowhere_and_a_marker_never_seen_leave_the_fit_finite_and_exact():
    # A calibration take may hold a frame with every marker hidden (a column never observed) and a marker that is
    # never seen (a row never observed): no frame is dropped or invented, and the rest is fitted as if they were
    # not there.
    b_true, e_true = parts_factors(seed=6)
    m = b_true @ e_true
    mask = np.ones(m.shape, dtype=bool)
    mask[:, 17] = False
    mask[:, 90:93] = False
    mask[5, :] = False
    result = fit_nmf(np.where(mask, m, np.nan), 4, mask=mask, max_iter=1500, tol=0)
    assert np.isfinite(result.basis).all() and np.isfinite(result.weights).all()
    assert result.weights.shape == (4, 120)
    assert np.all(np.diff(result.divergence) <= 1e-6 * result.divergence[0])
    approx = result.basis @ result.weights
    assert masked_kl(m, approx, mask) / m[mask].sum() < 1e-6


# -------------------------------------------------------------------------------------- fit: never increasing
@pytest.mark.parametrize("masked", [False, True], ids=["full", "masked"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_divergence_never_increases_sweep_to_sweep(masked, dtype):
    m = noisy_matrix(seed=8)
    mask = random_mask(m.shape, 0.2) if masked else None
    result = fit_nmf(m, 6, mask=mask, max_iter=150, tol=0, dtype=dtype)
    d = result.divergence
    slack = (1e-6 if dtype == np.float32 else 1e-12) * d[0]  # the sum's own rounding, nothing more
    assert np.all(np.diff(d) <= slack)
    assert d[-1] < 0.5 * d[0]


def divergence_after_each_sweep(masked: bool, overrelax: float = 1.0) -> list:
    """D of the results of 0, 1, 2, ... 15 sweeps from one start, each computed here (not by fit_nmf)."""
    m = noisy_matrix(n=20, m=60, seed=9)
    mask = random_mask(m.shape, 0.2) if masked else np.ones(m.shape, dtype=bool)
    rng = np.random.default_rng(2)
    init = (rng.uniform(0.1, 1.0, (20, 4)), rng.uniform(0.1, 1.0, (4, 60)))
    values = [masked_kl(m, init[0] @ init[1], mask)]
    for sweeps in range(1, 16):
        r = fit_nmf(m, 4, mask=mask if masked else None, init=init, max_iter=sweeps, tol=0, dtype=np.float64,
                    overrelax=overrelax)
        values.append(masked_kl(m, r.basis @ r.weights, mask))
    return values


@pytest.mark.parametrize("masked", [False, True], ids=["full", "masked"])
def test_divergence_of_each_sweeps_result_computed_independently_never_increases(masked):
    values = divergence_after_each_sweep(masked)
    assert np.all(np.diff(values) <= 1e-12 * values[0])
    assert values[-1] < values[0]


def test_progress_reports_every_sweep_with_its_divergence():
    m = noisy_matrix()
    seen = []
    result = fit_nmf(m, 4, max_iter=12, tol=0, progress=lambda sweep, d: seen.append((sweep, d)))
    assert [s for s, _ in seen] == list(range(1, 13))
    np.testing.assert_array_equal([d for _, d in seen], result.divergence[1:])


def test_tolerance_stops_when_the_relative_decrease_is_small():
    m = noisy_matrix()
    result = fit_nmf(m, 4, max_iter=5000, tol=1e-4)
    assert result.converged and result.n_iter < 5000
    d = result.divergence
    assert (d[-2] - d[-1]) <= 1e-4 * d[-2]
    assert np.all((d[:-2] - d[1:-1]) > 1e-4 * d[:-2])  # it did not stop earlier than it had to
    capped = fit_nmf(m, 4, max_iter=5, tol=1e-12)
    assert not capped.converged and capped.n_iter == 5


def test_untracked_divergence_still_reports_first_and_last():
    m = noisy_matrix()
    result = fit_nmf(m, 4, max_iter=20, tol=0, track_divergence=False)
    assert result.divergence.shape == (2,)
    assert result.divergence[-1] == pytest.approx(kl_objective(m, result.basis @ result.weights), rel=1e-5)
    tracked = fit_nmf(m, 4, max_iter=20, tol=0)
    np.testing.assert_allclose(result.basis @ result.weights, tracked.basis @ tracked.weights, rtol=1e-6)


# ---------------------------------------------------------------------------------------- fit: masked entries
@pytest.mark.parametrize("with_init", [False, True], ids=["nndsvda", "custom-init"])
def test_masked_entries_do_not_influence_the_fit(with_init):
    m = noisy_matrix(seed=13)
    mask = random_mask(m.shape, 0.25, seed=3)
    rng = np.random.default_rng(5)
    init = (rng.uniform(0.1, 1, (40, 5)), rng.uniform(0.1, 1, (5, 150))) if with_init else None
    fits = []
    for garbage in (np.nan, 1e6, -50.0, np.inf):
        data = np.where(mask, m, garbage)
        fits.append(fit_nmf(data, 5, mask=mask, init=init, max_iter=40, tol=0))
    for other in fits[1:]:
        np.testing.assert_array_equal(other.basis, fits[0].basis)
        np.testing.assert_array_equal(other.weights, fits[0].weights)
        np.testing.assert_array_equal(other.divergence, fits[0].divergence)
    # Without the mask the garbage would matter: the test can tell.
    unmasked = fit_nmf(np.where(mask, m, 1e6), 5, init=init, max_iter=40, tol=0)
    assert not np.allclose(unmasked.basis @ unmasked.weights, fits[0].basis @ fits[0].weights)


def test_all_true_mask_is_the_unmasked_fit():
    m = noisy_matrix()
    a = fit_nmf(m, 4, max_iter=30, tol=0)
    b = fit_nmf(m, 4, mask=np.ones(m.shape, dtype=bool), max_iter=30, tol=0)
    np.testing.assert_allclose(a.basis @ a.weights, b.basis @ b.weights, rtol=1e-6)


def test_fit_is_deterministic():
    m = noisy_matrix()
    mask = random_mask(m.shape)
    a = fit_nmf(np.where(mask, m, np.nan), 5, mask=mask, max_iter=50)
    b = fit_nmf(np.where(mask, m, np.nan), 5, mask=mask, max_iter=50)
    np.testing.assert_array_equal(a.basis, b.basis)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.divergence, b.divergence)



@pytest.mark.parametrize("masked", [False, True])
def test_threads_share_the_blocks_and_give_the_same_bits(masked):
    """Threads take contiguous runs of the column blocks; each block keeps its share of the next B update and
    the shares are added in block order, so any number of threads gives the single thread's factorisation bit
    for bit (a sum in the order the threads finish, or per thread, would differ in the last float32 bits)."""
    from streamer.core import nmf

    m = noisy_matrix(n=40, m=900)
    mask = random_mask(m.shape) if masked else None
    data = np.where(mask, m, np.nan) if masked else m
    # 64-column blocks (the smallest): 15 of them, so 2 and 4 threads split them unevenly.
    fits = [fit_nmf(data, 5, mask=mask, max_iter=40, tol=0, block_bytes=1, threads=t) for t in (1, 2, 4)]
    for other in fits[1:]:
        np.testing.assert_array_equal(other.basis, fits[0].basis)
        np.testing.assert_array_equal(other.weights, fits[0].weights)
        np.testing.assert_array_equal(other.divergence, fits[0].divergence)
    sweep = nmf._Sweep(m, None, *nmf.nndsvda_init(m, 5), np.dtype(np.float32), 1)
    assert len(sweep.blocks) == 15
    sweep.share(None, 4)
    assert [len(run) for run in sweep.runs] == [4, 4, 3, 4]
    assert [k for run in sweep.runs for k in run] == sweep.blocks
    compiled = nmf._CompiledSweep(m, None, *nmf.nndsvda_init(m, 5), 1)
    assert compiled.n_blocks == 15
    compiled.share(None, 4)
    assert compiled.runs == [(0, 4), (4, 8), (8, 11), (11, 15)]


def test_threads_give_the_same_bits_at_the_sizes_calibrate_runs(animface):
    """The same at the real sizes: the Jaw take's selective rows (246 x 1,590, with and without a mask), on the
    compiled sweep calibrate runs (ranks 8 and 16) and on the BLAS sweep (17), with the BLAS allowed two threads:
    a product the BLAS runs on its own threads, whose float32 sums depend on their number, would differ."""
    from threadpoolctl import threadpool_limits

    from streamer.core.methods import split_signs
    from streamer.formats.takes import read_take

    take = read_take(animface / "JawMoCap.c3d")
    frames = take.frames - np.nanmean(take.frames[:30], axis=0)
    m = split_signs(np.nan_to_num(frames.reshape(len(frames), -1)).T)
    assert m.shape == (246, 1590)
    mask = random_mask(m.shape, 0.1)
    for rank in (8, 16, 17):                              # 17: the BLAS sweep
        for with_mask in (None, mask):
            with threadpool_limits(2, user_api="blas"):  # the BLAS may thread the single thread's products
                fits = [fit_nmf(m, rank, mask=with_mask, max_iter=20, tol=0, threads=t) for t in (1, 2)]
            np.testing.assert_array_equal(fits[1].basis, fits[0].basis)
            np.testing.assert_array_equal(fits[1].weights, fits[0].weights)



def sweeps_of(sweep_class, m, mask, rank, sweeps, **kwargs):
    """D after sweep 0 and after each of ``sweeps`` sweeps, and B E at the end, of one sweep implementation."""
    from streamer.core import nmf

    observed = m if mask is None else np.where(mask, m, 0.0)
    rng = np.random.default_rng(rank)
    b0, e0 = rng.uniform(0.1, 1.0, (m.shape[0], rank)), rng.uniform(0.1, 1.0, (rank, m.shape[1]))
    sweep = sweep_class(observed, mask, b0, e0, **kwargs)
    divergence = [sweep.first_divergence()] + [sweep.run(True) for _ in range(sweeps)]
    return np.array(divergence), sweep.b.astype(np.float64) @ sweep.weights().astype(np.float64)


@pytest.mark.parametrize("rank", [1, 3, 8, 9, 16])
@pytest.mark.parametrize("masked", [False, True], ids=["full", "masked"])
def test_compiled_sweep_is_the_blas_sweep_to_float32_rounding(rank, masked):
    """The compiled sweep (each half one pass per block, the rank padded to 8 or 16, rows padded to 16 lanes) runs
    the same updates as the BLAS sweep: the same divergence after every sweep to float32 rounding, the same
    factorisation, and the divergence it reports is the true one of its factors. Odd sizes (columns and rows no
    multiple of 16, a last block narrower than the others) exercise the padding."""
    from streamer.core import nmf

    m = noisy_matrix(n=37, m=301, seed=rank)
    mask = random_mask(m.shape, 0.1, seed=rank) if masked else None
    d_compiled, approx_compiled = sweeps_of(nmf._CompiledSweep, m, mask, rank, 30, block_bytes=1 << 15)
    d_blas, approx_blas = sweeps_of(nmf._Sweep, m, mask, rank, 30, dt=np.dtype(np.float32), block_bytes=1 << 15)
    np.testing.assert_allclose(d_compiled, d_blas, rtol=2e-6)
    np.testing.assert_allclose(approx_compiled, approx_blas, rtol=2e-4, atol=1e-4 * np.abs(approx_blas).max())
    full = np.ones(m.shape, dtype=bool) if mask is None else mask
    assert d_compiled[-1] == pytest.approx(masked_kl(m, approx_compiled, full), rel=1e-5)
    assert d_compiled[-1] < 0.9 * d_compiled[0]


def test_fit_runs_the_compiled_sweep_where_it_applies():
    """float32 up to rank 16 with Lee & Seung's own step takes the compiled sweep; float64, overrelaxation and
    ranks above 16 the BLAS sweep."""
    from streamer.core import nmf

    m = noisy_matrix(n=40, m=150)

    def kind(rank, dt=np.float32, overrelax=1.0):
        b0, e0 = nmf.nndsvda_init(m, rank)
        return type(nmf._make_sweep(m, None, b0, e0, np.dtype(dt), 1 << 19, overrelax)).__name__

    assert [kind(5), kind(16), kind(17), kind(5, np.float64), kind(5, overrelax=1.5)] == [
        "_CompiledSweep", "_CompiledSweep", "_Sweep", "_Sweep", "_Sweep"]

# ------------------------------------------------------------------------------------------- fit: bad input
@pytest.mark.parametrize("problem", ["negative", "nan", "inf", "rank0", "rank_high", "vector", "mask_shape",
                                     "init_shape", "init_negative"])
def test_bad_input_is_a_usage_error(problem):
    m = noisy_matrix(n=10, m=20)
    kwargs = {}
    rank = 3
    if problem == "negative":
        m[2, 3] = -0.5
    elif problem == "nan":
        m[4, 4] = np.nan
    elif problem == "inf":
        m[1, 9] = np.inf
    elif problem == "rank0":
        rank = 0
    elif problem == "rank_high":
        rank = 11
    elif problem == "vector":
        m = m[0]
    elif problem == "mask_shape":
        kwargs["mask"] = np.ones((10, 19), dtype=bool)
    elif problem == "init_shape":
        kwargs["init"] = (np.ones((10, 2)), np.ones((2, 20)))
    elif problem == "init_negative":
        kwargs["init"] = (-np.ones((10, 3)), np.ones((3, 20)))
    with pytest.raises(UsageError):
        fit_nmf(m, rank, max_iter=3, **kwargs)


def test_rank_at_the_limit_and_bad_values_behind_the_mask_are_accepted():
    m = noisy_matrix(n=10, m=20)
    assert fit_nmf(m, 10, max_iter=3).basis.shape == (10, 10)
    mask = np.ones(m.shape, dtype=bool)
    mask[2, 3] = mask[4, 4] = False
    m[2, 3], m[4, 4] = -7.0, np.nan
    assert np.isfinite(fit_nmf(m, 3, mask=mask, max_iter=3).divergence).all()


# ------------------------------------------------------------------------------------- fit: scikit-learn peer
@pytest.mark.parametrize("sweeps", [1, 20, 300])
def test_divergence_no_worse_than_scikit_learn_from_the_same_start(sweeps):
    from sklearn.decomposition import NMF  # a test dependency: the peer NMF

    m = noisy_matrix(n=60, m=400, seed=21)
    rng = np.random.default_rng(4)
    w0, h0 = rng.uniform(0.1, 1.0, (60, 6)), rng.uniform(0.1, 1.0, (6, 400))
    start = kl_objective(m, w0 @ h0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ConvergenceWarning at tol=0 is expected
        peer = NMF(n_components=6, beta_loss="kullback-leibler", solver="mu", init="custom", tol=0, max_iter=sweeps)
        w = peer.fit_transform(m, W=w0.copy(), H=h0.copy())
    d_peer = kl_objective(m, w @ peer.components_)
    ours = fit_nmf(m, 6, init=(w0, h0), max_iter=sweeps, tol=0)
    d_ours = kl_objective(m, ours.basis @ ours.weights)
    assert d_peer < start and d_ours < start
    assert d_ours <= d_peer * (1 + 1e-5)


def test_kl_divergence_helper_matches_the_definition():
    rng = np.random.default_rng(0)
    m = rng.uniform(0, 2, (5, 6))
    m[0, 0] = 0.0
    a = rng.uniform(0.1, 2, (5, 6))
    assert kl_divergence(m, a) == pytest.approx(kl_objective(m, a), rel=1e-12)
    mask = random_mask(m.shape, 0.3)
    assert kl_divergence(m, a, mask) == pytest.approx(kl_objective(m[mask], a[mask]), rel=1e-12)


# ------------------------------------------------------------------------------------------------ projection
def kkt_residual(basis, f, e):
    """max_i |min(e_i, g_i / h_i)|: g = B^T (1 - f / Be) the gradient of D, h the Hessian diagonal
    sum_j f_j B_ji^2 / (Be)_j^2 (the projector's stated stopping measure), computed here."""
    y = basis @ e
    pos = f > 0
    g = basis.sum(axis=0) - (f[pos] / y[pos]) @ basis[pos]
    h = ((f[pos] / y[pos] ** 2)[:, None] * basis[pos] ** 2).sum(axis=0)
    return float(np.max(np.abs(np.minimum(e, g / np.maximum(h, 1e-300))))), g


def random_basis(n=40, r=6, seed=2, sparse=True):
    rng = np.random.default_rng(seed)
    b = rng.uniform(0.0, 1.0, (n, r))
    if sparse:
        b = b * (rng.uniform(size=(n, r)) < 0.6) + 0.02
    return b


def optimum_with_active_bounds(basis, e_true, size=0.2):
    """A frame f whose exact KL projection is ``e_true`` (zeros in it strictly active), by construction.

    With f = y (1 + z), y = B e_true, the gradient is g = -B^T z. Choose z orthogonal to the columns in the
    support of e_true (g = 0 there) and with b_j . z = -c < 0 on the zero columns (g_j > 0: the bound holds).
    """
    support = e_true > 0
    q, _ = np.linalg.qr(basis[:, support])
    project_out = np.eye(basis.shape[0]) - q @ q.T
    a = project_out @ basis[:, ~support]
    w = a @ np.linalg.solve(a.T @ a, -np.ones(a.shape[1]))  # a^T w = -1, w orthogonal to the support
    z = size * w / np.abs(w).max()
    y = basis @ e_true
    return y * (1.0 + z)


def test_projection_of_an_exact_combination_returns_its_weights():
    basis = random_basis()
    e_true = np.array([3.0, 0.5, 1.5, 2.5, 2.0, 0.7])
    e = KLProjector(basis).project(basis @ e_true)
    np.testing.assert_allclose(e, e_true, rtol=1e-9, atol=1e-9)


def test_projection_with_strictly_active_bounds_returns_the_constructed_optimum():
    basis = random_basis(seed=6)
    e_true = np.array([3.0, 0.0, 1.5, 0.0, 2.0, 0.7])
    f = optimum_with_active_bounds(basis, e_true)
    _, g = kkt_residual(basis, f, e_true)  # the construction itself: stationary on the support, g > 0 off it
    assert np.abs(g[e_true > 0]).max() < 1e-12 and (g[e_true == 0] > 1e-3).all()
    e = KLProjector(basis).project(f)
    np.testing.assert_allclose(e, e_true, rtol=1e-9, atol=1e-9 * e_true.max())


@pytest.mark.parametrize("seed", range(8))
def test_projection_reaches_the_stated_precision_against_lbfgsb(seed):
    rng = np.random.default_rng(100 + seed)
    basis = random_basis(n=45, r=8, seed=seed, sparse=seed % 2 == 0)
    # Frames like the paper method's: coordinates plus an offset (large, positive), noisy, some exact zeros.
    e_gen = rng.uniform(0.0, 400.0, 8) * (rng.uniform(size=8) < 0.7)
    f = (basis @ e_gen) * rng.uniform(0.8, 1.2, 45)
    f[rng.uniform(size=45) < 0.05] = 0.0
    projector = KLProjector(basis)
    e = projector.project(f)
    assert projector.last_converged
    scale = max(1.0, float(e.max()))
    residual, _ = kkt_residual(basis, f, e)
    assert residual <= 1e-9 * scale  # the docstring's stated precision
    reference = lbfgsb_projection(basis, f)
    assert kl_objective(f, basis @ e) <= kl_objective(f, basis @ reference) + 1e-12 * f.sum()
    np.testing.assert_allclose(e, reference, atol=1e-6 * scale)
    assert (e >= 0).all()


def test_projection_precision_holds_over_many_random_frames():
    # The last Newton step's decrease can sit below the objective's rounding; the stated precision must hold anyway.
    misses, not_converged = [], 0
    for seed in range(200):
        rng = np.random.default_rng(seed)
        n, r = int(rng.integers(20, 60)), int(rng.integers(3, 10))
        basis = random_basis(n, r, seed=seed, sparse=seed % 2 == 0)
        e_gen = rng.uniform(0, rng.choice([1.0, 10.0, 1000.0]), r) * (rng.uniform(size=r) < 0.7)
        f = basis @ e_gen * rng.uniform(0.8, 1.2, n)
        projector = KLProjector(basis)
        e = projector.project(f)
        not_converged += not projector.last_converged
        residual, _ = kkt_residual(basis, f, e)
        if residual > 1e-9 * max(1.0, e.max()):
            misses.append((seed, residual / max(1.0, e.max())))
    assert not misses
    assert not_converged == 0


def test_projection_leaves_missing_rows_out():
    basis = random_basis(seed=9)
    e_true = np.array([1.0, 2.0, 0.0, 4.0, 0.5, 3.0])
    f = basis @ e_true * np.random.default_rng(3).uniform(0.9, 1.1, 40)
    present = np.ones(40, dtype=bool)
    present[[1, 5, 6, 20, 33]] = False
    projector = KLProjector(basis)
    answers = []
    for garbage in (np.nan, 1e9, -3.0):
        g = f.copy()
        g[~present] = garbage
        answers.append(projector.project(g, present))
    for other in answers[1:]:
        np.testing.assert_array_equal(other, answers[0])
    reduced = lbfgsb_projection(basis[present], f[present])
    scale = max(1.0, reduced.max())
    np.testing.assert_allclose(answers[0], reduced, atol=1e-6 * scale)
    residual, _ = kkt_residual(basis[present], f[present], answers[0])
    assert residual <= 1e-9 * scale
    # Exact on the present rows (whatever the hidden rows would have said): the weights come back exactly.
    g = basis @ e_true
    g[~present] = 0.0
    np.testing.assert_allclose(projector.project(g, present), e_true, atol=1e-9 * e_true.max())


@pytest.mark.parametrize("start", ["zeros", "ones", "huge", "previous", "sparse"])
def test_warm_start_gives_the_cold_start_answer(start):
    basis = random_basis(seed=4)
    rng = np.random.default_rng(8)
    f = basis @ np.array([3.0, 0.0, 1.5, 0.2, 2.0, 0.0]) * rng.uniform(0.85, 1.15, 40)
    projector = KLProjector(basis)
    cold = projector.project(f)
    starts = {
        "zeros": np.zeros(6), "ones": np.ones(6), "huge": np.full(6, 1e4),
        "previous": projector.project(basis @ rng.uniform(0, 5, 6)), "sparse": np.array([0, 0, 0, 0, 0, 7.0]),
    }
    warm = projector.project(f, start=starts[start])
    np.testing.assert_allclose(warm, cold, atol=1e-9 * max(1.0, cold.max()))


@pytest.mark.parametrize("tiny", [1e-13, 1e-9, 1e-6])
def test_warm_start_from_a_frame_at_rest_reaches_the_optimum(tiny):
    # The weights of a frame at rest (a displacement of ~0) are ~0; the next frame starts from them.
    basis = random_basis(seed=12)
    f = basis @ np.array([0.0, 20.0, 0.0, 5.0, 1.0, 0.0]) * np.random.default_rng(2).uniform(0.9, 1.1, 40)
    projector = KLProjector(basis)
    cold = projector.project(f)
    warm = projector.project(f, start=np.full(6, tiny))
    np.testing.assert_allclose(warm, cold, atol=1e-9 * cold.max())
    assert kkt_residual(basis, f, warm)[0] <= 1e-9 * max(1.0, warm.max())


def test_project_many_after_columns_at_rest():
    basis = random_basis(seed=13)
    rng = np.random.default_rng(3)
    data = basis @ rng.uniform(0, 5, (6, 8))
    data[:, :3] = 1e-13 * rng.uniform(size=(40, 3))  # a take opening at rest: displacements of ~0
    weights = KLProjector(basis).project_many(data)
    for j in range(3, 8):
        reference = lbfgsb_projection(basis, data[:, j])
        np.testing.assert_allclose(weights[:, j], reference, atol=1e-6 * reference.max())


def test_project_many_is_each_column_projected():
    basis = random_basis(seed=10)
    rng = np.random.default_rng(1)
    data = basis @ rng.uniform(0, 3, (6, 12)) * rng.uniform(0.9, 1.1, (40, 12))
    present = rng.uniform(size=data.shape) > 0.1
    present[:, 3] = True
    weights = KLProjector(basis).project_many(np.where(present, data, np.nan), present)
    assert weights.shape == (6, 12)
    for j in range(12):
        reference = lbfgsb_projection(basis[present[:, j]], data[present[:, j], j])
        np.testing.assert_allclose(weights[:, j], reference, atol=1e-6 * max(1.0, reference.max()))


def test_projection_of_an_empty_frame_is_zero():
    basis = random_basis()
    np.testing.assert_array_equal(KLProjector(basis).project(np.zeros(40)), np.zeros(6))


@pytest.mark.parametrize("basis", [np.full((4, 2), -1.0), np.array([[np.nan, 1.0], [1.0, 1.0]]), np.ones(4)],
                         ids=["negative", "nan", "vector"])
def test_bad_basis_is_a_usage_error(basis):
    with pytest.raises(UsageError):
        KLProjector(basis)


# ------------------------------------------------------------------------------- fit: divergence every k sweeps
def test_divergence_every_k_sweeps_records_those_sweeps_and_the_last():
    m = noisy_matrix()
    result = fit_nmf(m, 4, max_iter=35, tol=0, check_every=10)
    np.testing.assert_array_equal(result.divergence_sweeps, [0, 10, 20, 30, 35])
    every = fit_nmf(m, 4, max_iter=35, tol=0)
    # The same sweeps (the divergence is only read, never fed back): the same factors and the same D at those sweeps.
    np.testing.assert_allclose(result.basis @ result.weights, every.basis @ every.weights, rtol=1e-6)
    np.testing.assert_allclose(result.divergence, every.divergence[[0, 10, 20, 30, 35]], rtol=1e-9)


def test_divergence_every_k_sweeps_stops_on_the_decrease_per_sweep():
    m = noisy_matrix()
    result = fit_nmf(m, 4, max_iter=5000, tol=1e-4, check_every=10)
    assert result.converged and result.n_iter % 10 == 0 and result.n_iter < 5000
    d = result.divergence
    assert (d[-2] - d[-1]) <= 10 * 1e-4 * d[-2]
    assert np.all((d[:-2] - d[1:-1]) > 10 * 1e-4 * d[:-2])  # not earlier than it had to
    assert np.all(np.diff(d) <= 0)


def test_project_frames_in_chunks_is_one_pass_over_the_frames():
    # A long take's weights are found a chunk of frames at a time, the warm start carried from one to the next:
    # the same weights as one pass, and each frame's the projection L-BFGS-B finds.
    basis = random_basis(seed=12)
    rng = np.random.default_rng(4)
    frames = (basis @ rng.uniform(0, 3, (6, 30)) * rng.uniform(0.9, 1.1, (40, 30))).T
    present = rng.uniform(size=frames.shape) > 0.1
    projector = KLProjector(basis)
    whole = projector.project_frames(np.where(present, frames, np.nan), present)
    first = projector.project_frames(frames[:11], present[:11])
    rest = projector.project_frames(frames[11:], present[11:], start=first[-1])
    np.testing.assert_array_equal(np.vstack([first, rest]), whole)
    for j in range(0, 30, 7):
        reference = lbfgsb_projection(basis[present[j]], frames[j, present[j]])
        np.testing.assert_allclose(whole[j], reference, atol=1e-6 * max(1.0, reference.max()))


# ---------------------------------------------------------------------------------------- fit: over-relaxed step
@pytest.mark.parametrize("w", [1.3, 1.5, 1.9, 1.99])
def test_descent_bound_is_where_the_over_relaxed_term_stops_decreasing(w):
    # g(f) = f^w - 1 - w f log f: each entry's change of Lee & Seung's auxiliary function, over c x0.
    bound = descent_bound(w)
    f = np.exp(np.linspace(-30.0, 30.0, 400_001))
    g = f ** w - 1 - w * f * np.log(f)
    assert np.all(g[f <= bound] <= 1e-12 * np.maximum(1.0, f[f <= bound] ** w))
    assert np.all(g[f >= bound * (1 + 1e-4)] > 0)
    assert descent_bound(1.0) == np.inf


@pytest.mark.parametrize("masked", [False, True], ids=["full", "masked"])
@pytest.mark.parametrize("w", [1.5, 1.9])
def test_over_relaxed_sweeps_never_increase_the_divergence(masked, w):
    values = divergence_after_each_sweep(masked, overrelax=w)
    assert np.all(np.diff(values) <= 1e-12 * values[0])
    # And it is a different step from Lee & Seung's own (else this test would pass for the textbook update).
    assert divergence_after_each_sweep(masked)[-1] > values[-1]


def test_over_relaxed_step_takes_the_textbook_factor_beyond_the_bound():
    factor = np.array([0.5, 1.0, descent_bound(1.9) * 0.99, descent_bound(1.9) * 1.01, 10.0])
    out = _overrelaxed(factor.copy(), 1.9)
    np.testing.assert_allclose(out[:3], factor[:3] ** 1.9, rtol=1e-12)
    np.testing.assert_array_equal(out[3:], factor[3:])


@pytest.mark.parametrize("w", [0.9, 2.0])
def test_over_relaxation_outside_one_to_two_is_a_usage_error(w):
    with pytest.raises(UsageError):
        fit_nmf(noisy_matrix(), 3, max_iter=2, overrelax=w)
