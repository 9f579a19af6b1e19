"""calibrate(): skull markers, neutral range and pose, the method's model, several takes, gaps and bad options,
checked against the synthetic takes' known answers and an independent projection and rigid fit."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import kabsch_reference, lbfgsb_projection, make_synthetic_take
from streamer.core.calibration import Calibration, calibrate, resolve_stable
from streamer.core.methods import split_signs
from streamer.errors import MarkerMismatchError, UsageError


def own_stabilisation(frames, stable, neutral):
    """Each frame brought into the neutral's head frame by an independent rigid fit of its skull markers."""
    out = np.empty_like(frames)
    for i, frame in enumerate(frames):
        seen = np.isfinite(frame[stable, 0])
        r, t = kabsch_reference(neutral[stable][seen], frame[stable][seen])
        out[i] = (frame - t) @ r
    return out


@pytest.fixture(scope="module")
def take_and_paper():
    s = make_synthetic_take(300, noise=0.02, seed=11)
    return s, calibrate(s.take, method="paper", components=6, max_iter=300)


def test_auto_stable_markers_neutral_range_and_pose(take_and_paper):
    s, cal = take_and_paper
    assert isinstance(cal, Calibration)
    assert list(cal.stable) == list(s.skull)
    assert cal.stable_names == tuple(s.take.markers[i] for i in s.skull)
    start, end = cal.neutral_window
    assert 0 <= start < end <= s.rest_window[1]  # found inside the opening rest
    assert end - start == 30  # half a second at 60 Hz
    np.testing.assert_allclose(cal.neutral, s.expected_neutral, atol=0.03)
    assert cal.markers == s.take.markers and cal.units == "mm" and cal.rate == 60.0


def test_paper_offset_makes_the_stabilised_calibration_matrix_non_negative(take_and_paper):
    s, cal = take_and_paper
    head = own_stabilisation(s.take.frames, cal.stable, cal.neutral)
    matrix = head.reshape(head.shape[0], -1).T + cal.model.extra["offset"][:, None]
    assert matrix.min() >= 0
    # And the factorisation reproduces that matrix (the paper's M ~ B E), to well within a millimetre.
    approx = cal.model.basis @ cal.model.weights
    assert np.abs(approx - matrix).max() < 0.5


def test_paper_with_stable_none_factorises_the_raw_coordinates():
    s = make_synthetic_take(200, noise=0.02, seed=12)
    cal = calibrate(s.take, method="paper", components=6, stable="none", neutral=(0, 30), max_iter=300)
    assert cal.stable.size == 0
    raw = s.take.frames.reshape(200, -1).T + cal.model.extra["offset"][:, None]
    assert raw.min() >= 0
    # The offset was fitted to these very rows: each one's minimum sits just above zero, not far off.
    span = np.ptp(raw, axis=1)
    assert np.all(raw.min(axis=1) <= 0.1 * span + 0.01)
    error = np.abs(cal.model.basis @ cal.model.weights - raw)
    assert np.median(error) < 0.3 and error.max() < 5.0
    np.testing.assert_allclose(cal.neutral, s.take.frames[:30].mean(axis=0), atol=1e-9)


def test_weights_are_the_calibration_frames_converged_weights_on_the_final_basis(take_and_paper):
    s, cal = take_and_paper
    head = own_stabilisation(s.take.frames, cal.stable, cal.neutral)
    matrix = head.reshape(head.shape[0], -1).T + cal.model.extra["offset"][:, None]
    for j in range(0, 300, 23):
        reference = lbfgsb_projection(cal.model.basis, matrix[:, j])
        np.testing.assert_allclose(cal.model.weights[:, j], reference, atol=1e-6 * reference.max())


def test_weight_statistics_are_the_rows_mean_and_standard_deviation(take_and_paper):
    _, cal = take_and_paper
    np.testing.assert_allclose(cal.model.weight_mean, cal.model.weights.mean(axis=1), rtol=1e-12)
    np.testing.assert_allclose(cal.model.weight_std, cal.model.weights.std(axis=1), rtol=1e-12)
    assert cal.model.weights.shape == (6, 300)


def test_divergence_history_never_increases(take_and_paper):
    _, cal = take_and_paper
    d = cal.model.divergence
    assert d.size >= 2 and np.all(np.diff(d) <= 1e-6 * d[0])


def test_selective_weights_are_the_converged_weights_of_the_displacements():
    s = make_synthetic_take(300, noise=0.02, seed=13)
    cal = calibrate(s.take, method="selective", components=6, max_iter=300)
    k = len(cal.markers)
    assert cal.model.basis.shape == (6 * k, 6)
    head = own_stabilisation(s.take.frames, cal.stable, cal.neutral)
    split = split_signs((head - cal.neutral).reshape(300, -1).T)
    for j in range(40, 300, 37):
        reference = lbfgsb_projection(cal.model.basis, split[:, j])
        np.testing.assert_allclose(cal.model.weights[:, j], reference, atol=1e-6 * max(1.0, reference.max()))
    assert {"full_at", "slope_margin"} <= set(cal.params)  # the method's tunables travel with the calibration


def test_given_neutral_range_is_used():
    s = make_synthetic_take(300, seed=14)
    cal = calibrate(s.take, method="uniform", neutral=(5, 25))
    assert cal.neutral_window == (5, 25)
    np.testing.assert_allclose(cal.neutral, s.expected_neutral, atol=1e-9)


def test_named_stable_markers():
    s = make_synthetic_take(200, seed=15)
    names = ",".join(s.take.markers[i] for i in (3, 0, 2))
    cal = calibrate(s.take, method="uniform", stable=names, neutral=(0, 30))
    assert list(cal.stable) == [0, 2, 3]
    as_list = calibrate(s.take, method="uniform", stable=[s.take.markers[i] for i in (0, 2, 3)], neutral=(0, 30))
    assert list(as_list.stable) == [0, 2, 3]


def test_several_takes_make_one_calibration_whatever_their_marker_order_and_units():
    a = make_synthetic_take(200, seed=16)
    b = make_synthetic_take(200, seed=17)
    joined = calibrate([a.take, b.take], method="paper", components=5, stable="none", neutral=(0, 30), max_iter=100)
    order = list(reversed(b.take.markers))
    b_cm = b.take.reorder(order).in_units("cm")
    mixed = calibrate([a.take, b_cm], method="paper", components=5, stable="none", neutral=(0, 30), max_iter=100)
    assert mixed.markers == a.take.markers and mixed.units == "mm"
    assert mixed.model.weights.shape == (5, 400)  # every frame of both takes, none dropped or invented
    np.testing.assert_allclose(mixed.model.basis @ mixed.model.weights, joined.model.basis @ joined.model.weights,
                               rtol=1e-5)


def test_calibration_takes_with_gaps():
    s = make_synthetic_take(300, gaps=True, noise=0.02, seed=18)
    for method in ("paper", "selective"):
        cal = calibrate(s.take, method=method, components=6, max_iter=200)
        assert cal.model.weights.shape == (6, 300)
        assert np.isfinite(cal.model.weights).all() and np.isfinite(cal.model.basis).all()
        assert list(cal.stable) == list(s.skull)


def test_gaps_do_not_bias_the_paper_fit():
    # The same take with and without gaps: the basis fitted with gaps left out reproduces the full take's
    # observed coordinates as well as the basis fitted on everything.
    full = make_synthetic_take(300, noise=0.02, seed=19)
    holed = make_synthetic_take(300, noise=0.02, seed=19, gaps=True)
    kwargs = dict(method="paper", components=6, stable="none", neutral=(0, 30), max_iter=300)
    cal_full, cal_holed = calibrate(full.take, **kwargs), calibrate(holed.take, **kwargs)
    present = np.isfinite(holed.take.frames.reshape(300, -1).T)
    raw = full.take.frames.reshape(300, -1).T
    err_full = np.abs(cal_full.model.basis @ cal_full.model.weights - cal_full.model.extra["offset"][:, None] - raw)
    err_holed = np.abs(cal_holed.model.basis @ cal_holed.model.weights - cal_holed.model.extra["offset"][:, None] - raw)
    assert np.median(err_holed[present]) < 2 * np.median(err_full[present]) + 0.01


def test_regions_are_recorded_per_marker():
    s = make_synthetic_take(100, seed=20)
    regions = {s.take.markers[5]: "mouth", s.take.markers[6]: "mouth", s.take.markers[0]: "brows"}
    cal = calibrate(s.take, method="uniform", neutral=(0, 30), regions=regions)
    assert cal.regions[5] == cal.regions[6] == "mouth" and cal.regions[0] == "brows" and cal.regions[1] == ""
    assert cal.region_names() == ("brows", "mouth")


def test_check_markers_names_the_missing_ones():
    s = make_synthetic_take(100, seed=21)
    cal = calibrate(s.take, method="uniform", neutral=(0, 30))
    cal.check_markers(list(reversed(s.take.markers)) + ["extra"])
    with pytest.raises(MarkerMismatchError, match="M07"):
        cal.check_markers([m for m in s.take.markers if m != "M07"])


@pytest.mark.parametrize("problem, kwargs, match", [
    ("unknown method", {"method": "nope"}, "unknown method"),
    ("rank zero", {"components": 0}, "components"),
    ("rank too high", {"components": 10_000}, "components"),
    ("neutral outside", {"neutral": (90, 130)}, "neutral range"),
    ("neutral empty", {"neutral": (20, 20)}, "neutral range"),
    ("unknown stable", {"stable": "M00,M01,Nose"}, "Nose"),
    ("two stable", {"stable": "M00,M01"}, "at least 3"),
])
def test_bad_options_are_usage_errors(problem, kwargs, match):
    s = make_synthetic_take(100, seed=22)
    with pytest.raises(UsageError, match=match):
        calibrate(s.take, **kwargs)


def test_takes_of_other_marker_sets_are_refused():
    a = make_synthetic_take(100, seed=23)
    b = make_synthetic_take(100, seed=24, names_prefix="X")
    with pytest.raises(MarkerMismatchError, match="marker set"):
        calibrate([a.take, b.take], method="uniform", neutral=(0, 30))
    with pytest.raises(UsageError):
        calibrate([], method="uniform")


def test_resolve_stable_spellings():
    s = make_synthetic_take(100, seed=25)
    assert resolve_stable("none", s.take.markers, s.take.frames).size == 0
    assert resolve_stable(None, s.take.markers, s.take.frames).size == 0
    assert list(resolve_stable(" M02 , M00,M01 ", s.take.markers, s.take.frames)) == [0, 1, 2]
    assert list(resolve_stable("AUTO", s.take.markers, s.take.frames)) == list(s.skull)


# ------------------------------------------------------------------------------------ a take longer than the caps
@pytest.fixture(scope="module")
def long_take():
    return make_synthetic_take(1500, noise=0.02, gaps=True, seed=21)


def _split_of(s, cal):
    head = own_stabilisation(s.take.frames, cal.stable, cal.neutral)
    delta = (head - cal.neutral).reshape(len(head), -1).T
    present = np.isfinite(delta)
    return split_signs(np.where(present, delta, 0.0)), np.concatenate([present, present])


@pytest.mark.parametrize("method", ["selective", "paper"])
def test_a_take_longer_than_the_nmf_cap_learns_its_basis_from_a_subset_and_weights_every_frame(
        long_take, monkeypatch, method):
    from streamer.core import methods

    monkeypatch.setattr(methods, "NMF_MAX_FRAMES", 400)
    monkeypatch.setattr(methods, "PROJECT_CHUNK", 256)     # several chunks, the warm start carried across
    s = long_take
    cal = calibrate(s.take, method=method, components=5, max_iter=150, neutral=s.rest_window)
    assert 390 <= cal.info["nmf_basis_frames"] <= 400 and cal.info["frames"] == 1500
    weights = cal.model.weights
    assert weights.shape == (5, 1500) and np.isfinite(weights).all()
    np.testing.assert_allclose(cal.model.weight_mean, weights.mean(axis=1), rtol=1e-12)
    np.testing.assert_allclose(cal.model.weight_std, weights.std(axis=1), rtol=1e-12)
    assert np.all(np.diff(cal.model.divergence) <= 1e-6 * cal.model.divergence[0])
    if method == "selective":
        split, present = _split_of(s, cal)
        for j in range(45, 1500, 97):                  # every frame's weights, not only the subset's
            rows = present[:, j]
            reference = lbfgsb_projection(cal.model.basis[rows], split[rows, j])
            np.testing.assert_allclose(weights[:, j], reference, atol=1e-6 * max(1.0, reference.max()))
        k = len(cal.markers)
        signed = cal.model.basis[: 3 * k] - cal.model.basis[3 * k:]
        recon = (signed @ weights).T.reshape(-1, k, 3)
        np.testing.assert_allclose(cal.model.extra["marker_scale"],
                                   np.percentile(np.linalg.norm(recon, axis=2), 99.5, axis=0), rtol=1e-9)


def test_a_basis_from_the_subset_fits_the_whole_take_about_as_well_as_one_from_every_frame(long_take, monkeypatch):
    from streamer.core import methods
    from streamer.core.nmf import kl_divergence

    s = long_take
    whole = calibrate(s.take, method="selective", components=5, max_iter=150, neutral=s.rest_window)
    monkeypatch.setattr(methods, "NMF_MAX_FRAMES", 400)
    part = calibrate(s.take, method="selective", components=5, max_iter=150, neutral=s.rest_window)
    assert "nmf_basis_frames" not in whole.info and part.info["nmf_basis_frames"] <= 400
    split, present = _split_of(s, whole)
    d_whole = kl_divergence(split, whole.model.basis @ whole.model.weights, present)
    d_part = kl_divergence(split, part.model.basis @ part.model.weights, present)
    assert d_part <= 1.05 * d_whole, (d_part, d_whole)


def test_the_sweeps_reported_are_the_sweeps_run():
    # The divergence is recorded every few sweeps only: the count must not come from its length.
    s = make_synthetic_take(300, seed=3)
    cal = calibrate(s.take, method="selective", components=4, max_iter=37, tol=0)
    assert cal.info["nmf_sweeps"] == 37
    assert cal.model.divergence.size < 37


def test_the_jaw_calibration_is_the_one_the_code_before_the_caps_learnt(animface):
    """A take below the caps (the Jaw take, 1,590 frames) is calibrated as before they existed: the result that
    commit d2d453d itself recorded (tools/record_calibration.py, tests/core/data), to the float32 rounding of the
    NMF's sums (the compiled sweep adds them in another order than d2d453d's BLAS products: the basis moved by
    at most 1.1e-5 of its largest entry, the divergence and the statistics by under 5e-7 relative). The rig
    adaptation's corrections depend on the rig too: they are the ones recorded (same tool, same take) when the
    rig last changed (its ranges pulled in to where each channel alone leaves the face intact, and the lids closing
    along y; docs/design.md), which changed only them."""
    from pathlib import Path

    from streamer.formats.takes import read_take
    from streamer.rigs import load_rig

    recorded = np.load(Path(__file__).parent / "data" / "jaw-d2d453d-calibration.npz")
    take = read_take(animface / "JawMoCap.c3d")
    cal = calibrate(take, stable="ForeHead_M,ForeHead_L,ForeHead_R,NoseTop", neutral=(0, 30),
                    rig=load_rig("streamer-face"))
    m = cal.model
    np.testing.assert_allclose(m.basis, recorded["basis"], rtol=0, atol=5e-5 * np.abs(recorded["basis"]).max())
    np.testing.assert_allclose(m.divergence, recorded["divergence"], rtol=2e-6)
    for key in ("weight_mean", "weight_std"):
        np.testing.assert_allclose(getattr(m, key), recorded[key], rtol=5e-6)
    for key in ("marker_scale", "stats_scale_ratio", "noise"):
        np.testing.assert_allclose(m.extra[key], recorded[key], rtol=5e-6)
    rig_now = np.load(Path(__file__).parent / "data" / "jaw-intact-ranges-calibration.npz")
    np.testing.assert_allclose(cal.rig_adaptation.corrections, rig_now["corrections"], rtol=0, atol=1e-9)
    assert cal.info["rig_adaptation"]["frames"] == cal.info["frames"] == 1590
