"""The per-frame Pipeline and exaggerate_take: live and offline agree frame for frame, bad frames change nothing,
controls apply from the next frame, the Θ = 1 identity holds through head motion, gaps and frames far outside
the calibration, and takes keep their own order, units and timing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import make_synthetic_take
from streamer.core.calibration import calibrate
from streamer.core.frames import MarkerFrame
from streamer.core.methods import METHODS
from streamer.core.pipeline import Pipeline, check_rate, exaggerate_take
from streamer.errors import InputError, MarkerMismatchError, OfflineOnlyError, UsageError


@pytest.fixture(scope="module")
def scene():
    """A take with head motion, noise and gaps, and its calibrations per method."""
    s = make_synthetic_take(300, noise=0.02, gaps=True, seed=31)
    cals = {m: calibrate(s.take, method=m, components=6, max_iter=200) for m in METHODS}
    return s, cals


#: Every method gives its input back at Θ = 1 except caricature, whose Θ = 1 output is f - 0.5 r by definition.
IDENTITY_METHODS = [m for m in METHODS if m != "caricature"]


def frames_of(take):
    return [MarkerFrame(int(n), float(t), take.frames[i]) for i, (n, t) in
            enumerate(zip(take.frame_numbers, take.times))]


def run(pipeline, frames):
    return np.array([pipeline.push(f).exaggerated for f in frames])


# ----------------------------------------------------------------------------------------- live == offline
@pytest.mark.parametrize("method", ["paper", "selective", "uniform"])
def test_pipeline_frame_by_frame_equals_exaggerate_take(method, scene):
    s, cals = scene
    results = []
    offline = exaggerate_take(s.take, cals[method], 1.5, results=results)
    live = run(Pipeline(cals[method], rate=1.5), frames_of(s.take))
    np.testing.assert_array_equal(live, offline.frames)
    assert [r.number for r in results] == list(s.take.frame_numbers)
    np.testing.assert_array_equal(np.array([r.exaggerated for r in results]), offline.frames)


def test_exaggerate_take_reports_its_progress_and_gives_the_same_take(scene):
    from streamer.core.pipeline import PROGRESS_EVERY

    s, cals = scene
    seen = []
    with_progress = exaggerate_take(s.take, cals["selective"], 1.5, progress=seen.append)
    np.testing.assert_array_equal(with_progress.frames, exaggerate_take(s.take, cals["selective"], 1.5).frames)
    assert seen == list(range(0, s.take.n_frames, PROGRESS_EVERY)) + [s.take.n_frames]


def test_frame_result_carries_number_time_original_weights_and_head_pose(scene):
    s, cals = scene
    cal = cals["paper"]
    pipeline = Pipeline(cal, rate=1.5)
    r0, t0 = s.rotations[0], s.translations[0]
    for i, frame in enumerate(frames_of(s.take)):
        result = pipeline.push(frame)
        assert result.number == frame.number and result.time == frame.time
        np.testing.assert_array_equal(result.original, frame.positions)
        assert result.weights.shape == (6,)
        if i in (0, 120, 250):  # all skull markers seen: the pose is the known head motion relative to P0
            r_expected = s.rotations[i] @ r0.T
            np.testing.assert_allclose(result.head_pose[:3, :3], r_expected, atol=2e-3)
            np.testing.assert_allclose(result.head_pose[:3, 3], s.translations[i] - r_expected @ t0, atol=0.3)


# ------------------------------------------------------------------------------------------ Θ = 1 identity
@pytest.mark.parametrize("method", IDENTITY_METHODS)
def test_theta_one_identity_through_exaggerate_take_with_head_motion_and_gaps(method, scene):
    s, cals = scene
    out = exaggerate_take(s.take, cals[method], 1.0)
    present = np.isfinite(s.take.frames[..., 0])
    np.testing.assert_array_equal(np.isfinite(out.frames[..., 0]), present)
    np.testing.assert_allclose(out.frames[present], s.take.frames[present], rtol=0, atol=1e-9)


@pytest.mark.parametrize("method", IDENTITY_METHODS)
def test_theta_one_identity_far_outside_the_calibration(method, scene, outside):
    s, cals = scene
    far = s.take.replace(frames=outside(s.take.frames))
    out = exaggerate_take(far, cals[method], 1.0)
    present = np.isfinite(far.frames[..., 0])
    np.testing.assert_array_equal(np.isfinite(out.frames[..., 0]), present)
    np.testing.assert_allclose(out.frames[present], far.frames[present], rtol=0, atol=1e-9)


@pytest.mark.parametrize("method", IDENTITY_METHODS)
def test_theta_one_identity_on_another_performance_with_a_recaptured_neutral(method, scene):
    s, cals = scene
    other = make_synthetic_take(240, noise=0.02, gaps=True, seed=32)  # another face (same marker names)
    out = exaggerate_take(other.take, cals[method], 1.0, neutral=(0, 30))
    present = np.isfinite(other.take.frames[..., 0])
    np.testing.assert_array_equal(np.isfinite(out.frames[..., 0]), present)
    np.testing.assert_allclose(out.frames[present], other.take.frames[present], rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------------------ bad frames
@pytest.mark.parametrize("shape", [(17, 3), (19, 3), (18, 2), (18, 3, 1), ()], ids=str)
def test_wrong_shape_raises_input_error_and_changes_no_state(shape, scene):
    s, cals = scene
    frames = frames_of(s.take)[:40]
    pipeline = Pipeline(cals["paper"], rate=1.5)
    pipeline.capture_neutral(30)  # a capture in progress must not count the bad frame either
    reference_pipeline = Pipeline(cals["paper"], rate=1.5)
    reference_pipeline.capture_neutral(30)
    reference = run(reference_pipeline, frames)
    out = []
    for i, frame in enumerate(frames):
        if i == 20:
            bad = MarkerFrame(999, frame.time, np.zeros(shape))
            with pytest.raises(InputError, match="999"):
                pipeline.push(bad)
        out.append(pipeline.push(frame).exaggerated)
    np.testing.assert_array_equal(np.array(out), reference)
    np.testing.assert_array_equal(pipeline.neutral, reference_pipeline.neutral)


@pytest.mark.parametrize("value", [np.inf, -np.inf, np.nan, 1e20, -3e38])
def test_non_finite_coordinates_are_missing_markers(value, scene):
    # 1e20 and -3e38: finite, but no marker's (beyond 1 km of the origin), so missing too (a review found one such
    # frame bent the output for 30 s after it)
    s, cals = scene
    frames = frames_of(s.take)[100:130]
    k = 9
    odd, nan_frames = [], []
    for f in frames:
        p = f.positions.copy()
        p[k, 1] = value  # one bad coordinate
        odd.append(MarkerFrame(f.number, f.time, p))
        q = f.positions.copy()
        q[k] = np.nan
        nan_frames.append(MarkerFrame(f.number, f.time, q))
    for method in ("paper", "selective"):
        a = Pipeline(cals[method], rate=1.5)
        b = Pipeline(cals[method], rate=1.5)
        for f, g in zip(odd, nan_frames):
            ra, rb = a.push(f), b.push(g)
            assert np.isnan(ra.exaggerated[k]).all() and np.isnan(ra.original[k]).all()
            np.testing.assert_array_equal(ra.exaggerated, rb.exaggerated)


# --------------------------------------------------------------------------------------------- controls
def test_set_rate_applies_from_the_next_frame(scene):
    s, cals = scene
    frames = frames_of(s.take)[60:120]
    at_15 = run(Pipeline(cals["paper"], rate=1.5), frames)
    at_12 = run(Pipeline(cals["paper"], rate=1.2), frames)
    pipeline = Pipeline(cals["paper"], rate=1.5)
    out = []
    for i, frame in enumerate(frames):
        out.append(pipeline.push(frame).exaggerated)
        if i == 29:
            pipeline.set_rate(1.2)
            assert pipeline.rate == 1.2
    out = np.array(out)
    np.testing.assert_array_equal(out[:30], at_15[:30])
    # After the change: the rate-1.2 run's frames (warm starts differ only at the projection's precision).
    np.testing.assert_allclose(out[30:], at_12[30:], atol=1e-6, equal_nan=True)
    assert np.nanmax(np.abs(at_15[30:] - at_12[30:])) > 0.5  # the rates do differ


def regions_calibration(s):
    regions = {s.take.markers[i]: "mouth" for i in range(8, 14)}
    regions.update({s.take.markers[i]: "brows" for i in range(4, 8)})
    return calibrate(s.take, method="uniform", stable="none", neutral=(0, 30), regions=regions)


def test_region_rates_scale_each_region_by_its_own_rate():
    s = make_synthetic_take(200, head_motion=False, seed=33)
    cal = regions_calibration(s)
    frames = frames_of(s.take)
    pipeline = Pipeline(cal, rate=1.5, region_rates={"brows": 1.0})
    n = cal.neutral
    rates = np.full(len(cal.markers), 1.5)
    rates[4:8] = 1.0
    for i, frame in enumerate(frames[::20]):
        out = pipeline.push(frame).exaggerated
        np.testing.assert_allclose(out, n + rates[:, None] * (frame.positions - n), atol=1e-9)
    np.testing.assert_array_equal(pipeline.marker_rates, rates)


def test_set_region_rate_and_clear_apply_from_the_next_frame():
    s = make_synthetic_take(200, head_motion=False, seed=34)
    cal = regions_calibration(s)
    n = cal.neutral
    frames = frames_of(s.take)[100:110]
    pipeline = Pipeline(cal, rate=1.5)
    first = pipeline.push(frames[0]).exaggerated
    np.testing.assert_allclose(first, n + 1.5 * (frames[0].positions - n), atol=1e-9)
    pipeline.set_region_rate("mouth", 2.0)
    second = pipeline.push(frames[1]).exaggerated
    rates = np.full(len(cal.markers), 1.5)
    rates[8:14] = 2.0
    np.testing.assert_allclose(second, n + rates[:, None] * (frames[1].positions - n), atol=1e-9)
    pipeline.clear_region_rate("mouth")
    third = pipeline.push(frames[2]).exaggerated
    np.testing.assert_allclose(third, n + 1.5 * (frames[2].positions - n), atol=1e-9)


def test_unknown_region_and_bad_rates_are_usage_errors():
    s = make_synthetic_take(100, head_motion=False, seed=35)
    cal = regions_calibration(s)
    pipeline = Pipeline(cal, rate=1.5)
    with pytest.raises(UsageError, match="unknown region 'cheeks'"):
        pipeline.set_region_rate("cheeks", 1.2)
    for bad in (-0.5, 4.5, np.nan, "fast", None):
        with pytest.raises(UsageError):
            pipeline.set_rate(bad)
        with pytest.raises(UsageError):
            pipeline.set_region_rate("mouth", bad)
    assert pipeline.rate == 1.5
    with pytest.raises(UsageError):
        Pipeline(cal, rate=9.0)
    with pytest.raises(UsageError):
        Pipeline(cal, region_rates={"cheeks": 1.2})
    assert check_rate("1.25") == 1.25


def test_capture_neutral_applies_from_the_frame_after_the_capture():
    s = make_synthetic_take(200, head_motion=False, seed=36)
    cal = calibrate(s.take, method="uniform", stable="none", neutral=(0, 30))
    frames = frames_of(s.take)
    a = int(np.argmax(s.activations.sum(axis=1))) - 2  # capture mid-expression: the two neutrals differ
    pipeline = Pipeline(cal, rate=1.5)
    old = cal.neutral
    for frame in frames[:a]:
        pipeline.push(frame)
    pipeline.capture_neutral(5)
    captured = [pipeline.push(f) for f in frames[a : a + 5]]
    new = np.mean([f.positions for f in frames[a : a + 5]], axis=0)
    assert np.abs(new - old).max() > 1.0
    for f, result in zip(frames[a : a + 4], captured[:4]):  # during the capture: the old neutral
        np.testing.assert_allclose(result.exaggerated, old + 1.5 * (f.positions - old), atol=1e-9)
    np.testing.assert_allclose(pipeline.neutral, new, atol=1e-9)
    after = pipeline.push(frames[a + 5]).exaggerated
    np.testing.assert_allclose(after, new + 1.5 * (frames[a + 5].positions - new), atol=1e-9)


def test_capture_neutral_keeps_the_old_position_of_a_marker_hidden_throughout():
    s = make_synthetic_take(100, head_motion=False, seed=37)
    cal = calibrate(s.take, method="uniform", stable="none", neutral=(0, 30))
    pipeline = Pipeline(cal, rate=1.5)
    pipeline.capture_neutral(3)
    a = int(np.argmax(s.activations.sum(axis=1)))
    for f in frames_of(s.take)[a : a + 3]:
        p = f.positions.copy()
        p[6] = np.nan
        pipeline.push(MarkerFrame(f.number, f.time, p))
    np.testing.assert_array_equal(pipeline.neutral[6], cal.neutral[6])
    assert not np.allclose(pipeline.neutral[5], cal.neutral[5])
    with pytest.raises(UsageError):
        pipeline.capture_neutral(0)
    with pytest.raises(UsageError):
        pipeline.set_neutral(np.zeros((3, 3)))


def test_set_param_applies_from_the_next_frame(scene):
    s, cals = scene
    cal = cals["selective"]
    frames = frames_of(s.take)[60:160]
    base = run(Pipeline(cal, rate=1.5), frames)
    changed = run(Pipeline(cal, rate=1.5, params={"full_at": 0.3}), frames)
    assert np.nanmax(np.abs(base - changed)) > 0.1
    pipeline = Pipeline(cal, rate=1.5)
    out = []
    for i, frame in enumerate(frames):
        out.append(pipeline.push(frame).exaggerated)
        if i == 49:
            pipeline.set_param("full_at", 0.3)
    out = np.array(out)
    np.testing.assert_array_equal(out[:50], base[:50])
    np.testing.assert_allclose(out[50:], changed[50:], atol=1e-6, equal_nan=True)
    with pytest.raises(UsageError, match="unknown parameter"):
        pipeline.set_param("loudness", 2.0)
    with pytest.raises(UsageError):
        pipeline.set_param("full_at", -1.0)
    with pytest.raises(UsageError, match="must be a number, got True"):   # Python would take it as 1.0
        pipeline.set_param("full_at", True)


# ------------------------------------------------------------------------------------------- statistics
def test_statistics_are_frozen_unless_running_is_asked_for(scene):
    s, cals = scene
    cal = cals["paper"]
    frames = frames_of(s.take)
    default = run(Pipeline(cal, rate=1.5), frames)
    frozen = run(Pipeline(cal, rate=1.5, stats="frozen"), frames)
    running = run(Pipeline(cal, rate=1.5, stats="running", stats_time_constant=1.0), frames)
    np.testing.assert_array_equal(default, frozen)
    np.testing.assert_array_equal(default, exaggerate_take(s.take, cal, 1.5).frames)
    assert np.nanmax(np.abs(running - frozen)) > 0.01
    assert np.isfinite(running[np.isfinite(s.take.frames)]).all()
    identity = run(Pipeline(cal, rate=1.0, stats="running", stats_time_constant=1.0), frames)
    present = np.isfinite(s.take.frames)
    np.testing.assert_allclose(identity[present], s.take.frames[present], atol=1e-9)
    with pytest.raises(UsageError):
        Pipeline(cal, stats="sometimes")


# ------------------------------------------------------------------------------------------- gap filling
def test_fill_gaps_fills_missing_markers_from_the_basis(scene):
    s, cals = scene
    missing = ~np.isfinite(s.take.frames[..., 0])
    face_missing = missing.copy()
    face_missing[:, s.skull] = False
    for method in ("paper", "selective"):
        filled = exaggerate_take(s.take, cals[method], 1.0, fill_gaps=True)
        assert np.isfinite(filled.frames[face_missing]).all()
        truth = np.einsum("tij,tkj->tki", s.rotations, s.head_truth) + s.translations[:, None, :]
        error = np.linalg.norm(filled.frames - truth, axis=2)[face_missing]
        assert np.median(error) < 3.0
        present = ~missing
        np.testing.assert_allclose(filled.frames[present], s.take.frames[present], atol=1e-9)
    plain = exaggerate_take(s.take, cals["paper"], 1.0)
    assert np.isnan(plain.frames[missing]).all()


# ------------------------------------------------------------------------------------------ take handling
def test_output_keeps_the_takes_order_units_rate_and_times(scene):
    s, cals = scene
    cal = cals["selective"]
    reference = exaggerate_take(s.take, cal, 1.5)
    order = list(reversed(s.take.markers))
    extra = np.random.default_rng(0).normal(0, 10, (300, 1, 3))
    shuffled = s.take.reorder(order)
    shuffled = shuffled.replace(markers=tuple(order) + ("Extra",),
                                frames=np.concatenate([shuffled.frames, extra], axis=1),
                                start_time=2.5, first_frame=150).in_units("cm")
    out = exaggerate_take(shuffled, cal, 1.5)
    assert out.markers == shuffled.markers and out.units == "cm" and out.rate == 60.0
    assert out.n_frames == 300 and out.start_time == 2.5 and out.first_frame == 150
    np.testing.assert_allclose(out.frames[:, :-1] * 10.0, reference.reorder(order).frames, atol=1e-9)
    np.testing.assert_array_equal(out.frames[:, -1], shuffled.frames[:, -1])  # unknown marker passes through


def test_take_lacking_calibration_markers_is_refused(scene):
    s, cals = scene
    partial = s.take.reorder(s.take.markers[:-2])
    with pytest.raises(MarkerMismatchError, match=s.take.markers[-1]):
        exaggerate_take(partial, cals["paper"], 1.5)


def test_neutral_range_outside_the_take_is_a_usage_error(scene):
    s, cals = scene
    with pytest.raises(UsageError, match="neutral range"):
        exaggerate_take(s.take, cals["paper"], 1.5, neutral=(290, 330))


def test_offline_only_methods_refuse_to_run_live():
    offline = [name for name, m in METHODS.items() if not m.causal]
    assert offline, "the offline-only method (cartoon) is registered"
    s = make_synthetic_take(200, seed=38)
    cal = calibrate(s.take, method=offline[0], neutral=(0, 30))
    with pytest.raises(OfflineOnlyError):
        Pipeline(cal, rate=1.5)
    out = exaggerate_take(s.take, cal, 1.0)  # offline it runs
    np.testing.assert_allclose(out.frames, s.take.frames, atol=1e-9)


def test_push_without_solve_then_solve_equals_one_push_across_a_neutral_capture():
    # The daemon sends markers before it solves: push(solve=False) + solve must give what one push gives, even
    # when a neutral capture completes on a frame (the solver must solve that frame with the old neutral).
    from streamer.core.solve import ContractionSolver
    from streamer.core.synth import SynthConfig, synthesize
    from streamer.core.take import Take
    from streamer.rigs import load_rig

    rig = load_rig()
    synth = synthesize(rig, SynthConfig(seconds=4.0, seed=3))
    take = Take(markers=synth.markers, frames=synth.frames, rate=synth.rate)
    cal = calibrate(take, components=6, neutral=(0, 30), max_iter=100)

    def pipeline():
        return Pipeline(cal, rate=1.5, solver=ContractionSolver(rig, cal.markers, cal.neutral))

    whole, split = pipeline(), pipeline()
    for i, positions in enumerate(take.frames[:120]):
        if i == 40:
            whole.capture_neutral(10)
            split.capture_neutral(10)
        frame = MarkerFrame(i, i / take.rate, positions)
        a = whole.push(frame)
        b = split.push(frame, solve=False)
        assert b.contractions is None
        b = split.solve(b)
        np.testing.assert_allclose(a.contractions, b.contractions, rtol=0, atol=1e-12)
        # Every other field as one push gives it (solve builds the result field by field).
        for field in dataclasses.fields(a):
            if field.name != "contractions":
                x, y = getattr(a, field.name), getattr(b, field.name)
                assert (np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y), field.name
