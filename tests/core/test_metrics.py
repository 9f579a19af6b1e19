"""Quality figures on constructed takes whose answers are known by construction or worked out by hand."""

import numpy as np
import pytest

from conftest import mouth_neutral
from streamer.core import metrics
from streamer.core.lips import pair_lip_markers
from streamer.errors import UsageError


def _synthetic(n_frames=200, seed=0):
    """A small face: markers 0-1 skull-rigid (still up to 0.2 mm jitter), 2-6 moving with different amplitudes."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)
    neutral = rng.normal(scale=50.0, size=(7, 3))
    frames = np.repeat(neutral[None], n_frames, axis=0).copy()
    frames[:, :2] += rng.uniform(-0.1, 0.1, size=(n_frames, 2, 3))
    for k, amp in zip(range(2, 7), (30.0, 20.0, 12.0, 6.0, 2.0)):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        frames[:, k] += amp * (0.5 - 0.5 * np.cos(2 * np.pi * t / 80 + k))[:, None] * direction
    return frames, neutral


def test_uniform_scaling_gives_theta_pop_one_and_subtle_theta():
    frames, neutral = _synthetic()
    rate = 1.5
    out = neutral + rate * (frames - neutral)
    q = metrics.quality_figures(frames, out, neutral, rate, stable_idx=[0, 1], n_movers=4)
    assert q.movers == (2, 3, 4, 5)        # the amplitudes' order; stable markers left out
    assert q.peak_gain == pytest.approx([rate] * 4, abs=1e-12)
    assert q.peak_gain_min == pytest.approx(rate) and q.peak_gain_max == pytest.approx(rate)
    assert q.pop_ratio == pytest.approx(1.0, abs=1e-12)
    assert q.pop_ratio_global == pytest.approx(1.0, abs=1e-12)
    assert q.pop_ratio_movers == pytest.approx(1.0, abs=1e-12)
    assert q.subtle_gain == pytest.approx(rate, abs=1e-12)
    assert q.subtle_movers == 4
    assert q.stable_drift == pytest.approx(rate * q.stable_drift_input, rel=1e-12)
    # The stable markers jitter by at most 0.1 mm per axis: sqrt(3) * 0.1 bounds their drift.
    assert 0 < q.stable_drift_input <= np.sqrt(3) * 0.1


def test_identity_output_has_gain_one():
    frames, neutral = _synthetic()
    q = metrics.quality_figures(frames, frames.copy(), neutral, 1.0, stable_idx=[0, 1])
    assert q.peak_gain == pytest.approx([1.0] * len(q.movers))
    assert q.pop_ratio == pytest.approx(1.0)
    assert q.subtle_gain == pytest.approx(1.0)
    assert q.stable_drift == q.stable_drift_input


def test_constructed_jump_gives_hand_computed_pop_ratio():
    # Marker 0 moves 1 mm per frame along x for 21 frames; marker 1 moves 2 mm per frame along y.
    # The output scales both by 1.5 but marker 0 snaps 3 mm further from frame 10 on.
    n = 21
    neutral = np.array([[0.0, 0, 0], [100.0, 0, 0]])
    frames = np.repeat(neutral[None], n, axis=0).copy()
    frames[:, 0, 0] += np.arange(n) * 1.0
    frames[:, 1, 1] += np.arange(n) * 2.0
    rate = 1.5
    out = neutral + rate * (frames - neutral)
    out[10:, 0, 0] += 3.0
    q = metrics.quality_figures(frames, out, neutral, rate, stable_idx=[])
    # Output steps: marker 0 is 1.5 everywhere but 1.5 + 3 = 4.5 at 9 -> 10; marker 1 is 3.0 everywhere.
    # Global: 4.5 / (1.5 * 2.0) = 1.5.  Marker 0 against itself: 4.5 / (1.5 * 1.0) = 3.0.  Marker 1: 1.0.
    assert q.pop_ratio_global == pytest.approx(1.5)
    assert q.pop_ratio_movers == pytest.approx(3.0)
    assert q.pop_ratio == pytest.approx(3.0)
    # Peak distances: marker 1 (40 mm) before marker 0 (20 mm); marker 0's output peak is 1.5 * 20 + 3 = 33.
    assert q.movers == (1, 0)
    assert q.peak_gain == pytest.approx([1.5, 33.0 / 20.0])


def test_subtle_gain_sees_gain_one_below_the_band_edge():
    # One mover ramps 0 -> 10 mm in 0.1 mm steps; the output keeps displacements up to 3 mm and scales beyond.
    d = np.arange(101) * 0.1
    neutral = np.zeros((2, 3))
    frames = np.zeros((101, 2, 3))
    frames[:, 0, 2] = d
    frames[:, 1, 2] = d * 0.05           # a second mover that never leaves the 1 mm floor: never qualifies
    rate = 1.5
    out = frames.copy()
    out[d > 3.0, 0, 2] *= rate
    q = metrics.quality_figures(frames, out, neutral, rate, stable_idx=[])
    # Subtle band of marker 0: 1 mm <= d <= 0.3 * 10 mm: 21 frames, all with gain 1.
    assert q.subtle_gain == pytest.approx(1.0)
    assert q.subtle_movers == 1
    assert q.peak_gain[0] == pytest.approx(rate)


def test_subtle_band_honours_units():
    d = np.arange(101) * 0.1
    frames = np.zeros((101, 1, 3))
    frames[:, 0, 0] = d
    out = frames.copy()
    out[d < 2.0, 0, 0] *= 2.0            # gain 2 on [1, 2) mm, 1 on [2, 3] mm: 10 frames of 2, 11 of 1 -> median 1
    neutral = np.zeros((1, 3))
    q_mm = metrics.quality_figures(frames, out, neutral, 1.5, [])
    q_cm = metrics.quality_figures(frames / 10, out / 10, neutral, 1.5, [], units="cm")
    assert q_mm.subtle_gain == pytest.approx(1.0)
    assert q_cm.subtle_gain == pytest.approx(1.0)
    # Read as metres, 1 mm is 0.001: the band starts at the ramp's first nonzero frame and the median moves to 2.
    q_m = metrics.quality_figures(frames, out, neutral, 1.5, [], units="m")
    assert q_m.subtle_gain == pytest.approx(2.0)


def test_steps_across_gaps_do_not_count_and_missing_markers_are_not_movers():
    n = 20
    neutral = np.zeros((3, 3))
    frames = np.zeros((n, 3, 3))
    frames[:, 0, 0] = np.arange(n) * 1.0
    frames[5:8, 0] = np.nan                 # a gap in marker 0 ...
    frames[8:, 0, 0] += 50.0                # ... across which it jumps
    frames[:, 2] = np.nan                   # marker 2 never seen
    out = 2.0 * frames
    q = metrics.quality_figures(frames, out, neutral, 2.0, [])
    assert q.pop_ratio == pytest.approx(1.0)
    assert 2 not in q.movers
    assert q.peak_gain[0] == pytest.approx(2.0)


def test_markers_that_never_move_a_millimetre_are_not_movers():
    frames, neutral = _synthetic(50)
    frames[:, 6] = neutral[6] + 0.4            # 0.69 mm from neutral throughout: still, up to an offset
    q = metrics.quality_figures(frames, frames, neutral, 1.0, [0, 1], n_movers=8)
    assert q.movers == (2, 3, 4, 5)


def test_no_stable_markers_gives_nan_drift():
    frames, neutral = _synthetic(50)
    q = metrics.quality_figures(frames, frames, neutral, 1.0, [])
    assert np.isnan(q.stable_drift) and np.isnan(q.stable_drift_input)


def test_quality_figures_rejects_bad_shapes_and_rates():
    frames, neutral = _synthetic(20)
    with pytest.raises(UsageError):
        metrics.quality_figures(frames, frames[:10], neutral, 1.5)
    with pytest.raises(UsageError):
        metrics.quality_figures(frames, frames, neutral[:3], 1.5)
    with pytest.raises(UsageError):
        metrics.quality_figures(frames, frames, neutral, 0.0)


def test_identity_error_measures_present_coordinates_and_counts_missing_changes():
    a = np.zeros((4, 3, 3))
    a[1, 2] = np.nan
    a[3, 0] = np.nan
    b = a.copy()
    b[0, 1, 2] = 0.004
    b[2, 0, 0] = -0.007
    check = metrics.identity_error(a, b)
    assert check.max_error == pytest.approx(0.007)
    assert check.missing_kept
    b[1, 2] = 5.0          # a missing marker came back: 1 appeared
    b[0, 0] = np.nan       # a present one vanished
    check = metrics.identity_error(a, b)
    assert (check.appeared, check.vanished) == (1, 1)
    assert not check.missing_kept
    assert check.max_error == pytest.approx(0.007)


def test_change_rate_is_the_norm_of_the_whole_displacement():
    neutral = np.zeros((2, 3))
    frames = np.zeros((3, 2, 3))
    frames[0] = [[3, 0, 0], [0, 4, 0]]      # sqrt(9 + 16) = 5
    frames[1] = [[1, 2, 2], [np.nan] * 3]   # the missing marker is left out: 3
    frames[2] = np.nan                      # nothing seen: NaN
    curve = metrics.change_rate(frames, neutral)
    assert curve[:2] == pytest.approx([5.0, 3.0])
    assert np.isnan(curve[2])


def test_max_distances_per_marker():
    neutral = np.array([[0.0, 0, 0], [10, 0, 0], [0, 0, 0]])
    frames = np.repeat(neutral[None], 5, axis=0).copy()
    frames[2, 0] = [0, 6, 8]                # 10
    frames[4, 1] = [10, 0, -2]              # 2
    frames[:, 2] = np.nan
    result = metrics.max_distances(frames, neutral)
    assert result[:2] == pytest.approx([10.0, 2.0])
    assert np.isnan(result[2])


def test_curve_peaks_finds_bumps_and_the_maximum_at_the_end():
    t = np.arange(300)
    curve = 10 * np.exp(-0.5 * ((t - 60) / 8) ** 2) + 6 * np.exp(-0.5 * ((t - 170) / 8) ** 2) + 12 * (t / 299) ** 8
    peaks = metrics.curve_peaks(curve, min_separation=30, prominence=0.25)
    assert list(peaks) == [60, 170, 299]


def test_lip_crossings_count_only_frames_the_input_does_not_cross():
    neutral = mouth_neutral()
    n = 12
    frames = np.repeat(neutral[None], n, axis=0).copy()
    frames[8, 0, 1] = -11.0          # the input itself crosses at frame 8 (centre pair)
    out = frames.copy()
    out[5:8, 0, 1] = -10.5           # the output crosses at 5, 6, 7 (centre pair: upper below lower at -10)
    out[8, 0, 1] = -12.0             # and at 8, where the input does too: not counted
    out[10, 1, 1] = -7.9             # the left upper marker goes just below its partner (-8)
    out[10, 5] = np.nan              # ... but that partner is missing there: not counted
    pairs = pair_lip_markers(neutral, [0, 1, 2], [3, 4, 5], [0.0, 1.0, 0.0])
    crossed = metrics.lip_crossing_frames(frames, out, pairs, [0.0, 1.0, 0.0])
    assert list(np.flatnonzero(crossed)) == [5, 6, 7]
    assert metrics.lip_crossings(frames, out, pairs, [0.0, 1.0, 0.0]) == 3
