"""The performer's rig adaptation: it finds corrections a performer's face really has, leaves a rig alone on the
rig's own motion, puts exactly the fitted corrections under the markers on the mesh (and nothing far from them),
and refuses a rig it was not learnt for."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from streamer.core.adaptation import (
    DEFAULT_STRENGTH,
    RigAdaptation,
    adapt_rig,
    extend_to_mesh,
    fit_adaptation,
    muscle_fields_at,
    performer_rig,
    rig_fingerprint,
)
from streamer.core.solve import ContractionSolver
from streamer.core.synth import SynthConfig, synthesize
from streamer.errors import UsageError
from streamer.rigs import load_rig, write_rig

STILL = dict(noise_mm=0.0, gaps_per_marker_minute=0.0, head_rotation_deg=0.0, head_translation_mm=0.0)


@pytest.fixture(scope="module")
def rig():
    return load_rig("streamer-face")


@pytest.fixture(scope="module")
def points(rig):
    return rig.marker_set("animface")


def _span_complement(rig, points):
    """(3 K, 3 K) projector onto what no combination of the rig's muscles can do at the markers."""
    own = muscle_fields_at(rig, points).reshape(len(rig.muscles), -1).T        # (3 K, M)
    u, sing, _ = np.linalg.svd(own, full_matrices=False)
    u = u[:, sing > 1e-9 * sing[0]]
    return np.eye(len(own)) - u @ u.T


def _local_corrections(rig, points, channels, rng, fraction=0.35):
    """(M, K, 3) corrections on ``channels``: a smooth bump of displacement where the channel acts (around the
    marker it moves most, fading with its own field), ``fraction`` of the channel's own field in size: a performer
    whose muscle moves their skin a little differently."""
    own = muscle_fields_at(rig, points)
    xyz = points.positions(rig.vertices)
    out = np.zeros_like(own)
    for c in channels:
        reach = np.linalg.norm(own[c], axis=1)
        centre = xyz[np.argmax(reach)]
        bump = np.exp(-np.sum((xyz - centre) ** 2, axis=1) / (2 * 20.0**2)) * reach / reach.max()
        field = bump[:, None] * rng.normal(size=3)
        out[c] = fraction * np.linalg.norm(own[c]) * field / np.linalg.norm(field)
    return out


def _adaptation(rig, points, corrections, strength=0.3):
    m = len(rig.muscles)
    return RigAdaptation(rig=rig.name, fingerprint=rig_fingerprint(rig, "animface"), marker_set="animface",
                         markers=points.names, channels=rig.channels[:m], corrections=corrections, strength=strength)


def _channel(rig, name):
    return rig.channels.index(name)


def test_finds_the_corrections_a_performer_has(rig, points):
    """A performer whose face moves differently from the rig (known corrections on four muscles): the adaptation
    learnt from their take finds those corrections and leaves the other muscles' fields nearly alone."""
    rng = np.random.default_rng(5)
    changed = [_channel(rig, n) for n in ("Left_Zygomatic_Major", "Right_Angular_Depressor", "Left_Labi_Nasi",
                                          "Orbicularis_Oris")]
    truth = _local_corrections(rig, points, changed, rng)
    # The synthetic performer's face is the truth, whatever it does (not a rig shown to anyone: not kept intact).
    performer = adapt_rig(rig, _adaptation(rig, points, truth), intact=False)
    take = synthesize(performer, SynthConfig(seconds=30, seed=2, **STILL))
    complement = _span_complement(rig, points)
    own = muscle_fields_at(rig, points)
    others = [c for c in range(len(rig.muscles)) if c not in changed]
    sizes = {}
    for strength in (DEFAULT_STRENGTH, 0.03):
        fitted = fit_adaptation(rig, take.markers, take.clean[0], take.clean, strength=strength)
        assert fitted.info["fit_ratio_adapted"] < 0.5 * fitted.info["fit_ratio_template"], fitted.info
        index = {n: i for i, n in enumerate(fitted.markers)}
        found = fitted.corrections[:, [index[n] for n in points.names]]
        # What other muscles could do instead is a matter of choice between them; what none can do is determined.
        for c in changed:
            seen, true = complement @ found[c].ravel(), complement @ truth[c].ravel()
            cos = seen @ true / (np.linalg.norm(seen) * np.linalg.norm(true))
            assert cos > 0.9, (rig.channels[c], strength, cos)
            sizes[strength, c] = np.linalg.norm(seen) / np.linalg.norm(true)
        if strength == DEFAULT_STRENGTH:      # (a weaker ridge lets the other muscles drift further)
            drift = np.linalg.norm(found[others]) / np.linalg.norm(own[others])
            assert drift < 0.1, drift
    # The ridge holds each correction back toward the rig as built, the more the less the take uses the muscle;
    # weaker, it lets the corrections reach nearer their true size (and not far past it).
    for c in changed:
        assert 0.2 < sizes[DEFAULT_STRENGTH, c] < sizes[0.03, c] < 1.2, (rig.channels[c], sizes)


def test_a_take_longer_than_the_cap_is_learnt_from_a_subset_that_still_finds_the_corrections(rig, points):
    """Above ``max_frames`` the adaptation learns from a subset spanning the take (its extremes and a stride):
    the same performer's corrections are still found, and the fit ratio on the whole take is about the fit's on
    every frame."""
    rng = np.random.default_rng(5)
    changed = [_channel(rig, n) for n in ("Left_Zygomatic_Major", "Right_Angular_Depressor")]
    truth = _local_corrections(rig, points, changed, rng)
    performer = adapt_rig(rig, _adaptation(rig, points, truth), intact=False)     # the truth, as above
    take = synthesize(performer, SynthConfig(seconds=30, seed=2, **STILL))
    whole = fit_adaptation(rig, take.markers, take.clean[0], take.clean)
    part = fit_adaptation(rig, take.markers, take.clean[0], take.clean, max_frames=400)
    assert part.info["frames"] == 400 and part.info["take_frames"] == whole.info["frames"] == len(take.clean)
    complement = _span_complement(rig, points)
    index = {n: i for i, n in enumerate(part.markers)}
    found = part.corrections[:, [index[n] for n in points.names]]
    for c in changed:
        seen, true = complement @ found[c].ravel(), complement @ truth[c].ravel()
        assert seen @ true / (np.linalg.norm(seen) * np.linalg.norm(true)) > 0.9, rig.channels[c]
    solver = ContractionSolver(adapt_rig(rig, part), take.markers, take.clean[0])
    q = solver.solve_take(take.clean)
    model = solver.forward_rig_many(q)
    targets = np.array([solver.targets(f) for f in take.clean])
    ratio = np.sqrt(np.sum((model - targets) ** 2) / np.sum((targets - solver.rest_points[None]) ** 2))
    assert ratio <= 1.1 * whole.info["fit_ratio_adapted"], (ratio, whole.info)


def test_a_rig_on_its_own_motion_stays_as_built(rig, points):
    """The rig's own synthetic take (marker noise, gaps): nothing to correct, so the corrections stay small and
    the solve on the adapted rig still recovers the truth."""
    take = synthesize(rig, SynthConfig(seconds=24, seed=3, head_rotation_deg=0.0, head_translation_mm=0.0))
    head = take.frames - take.head_pose[:, None, :3, 3]                        # no head rotation: a shift
    fitted = fit_adaptation(rig, take.markers, take.clean[0], head)
    index = {n: i for i, n in enumerate(fitted.markers)}
    own = muscle_fields_at(rig, points)[:, [index[n] for n in points.names]]
    assert np.linalg.norm(fitted.corrections) < 0.05 * np.linalg.norm(own)
    adapted = adapt_rig(rig, fitted)
    solver = ContractionSolver(adapted, take.markers, take.clean[0])
    q = solver.solve_take(head)
    span = rig.ranges[:, 1] - rig.ranges[:, 0]
    engaged = take.contractions > rig.ranges[:, 0] + 0.05 * span
    error = np.abs(q - take.contractions) / span
    worst = max(np.median(error[engaged[:, c], c]) for c in range(len(rig.channels)))
    assert worst < 0.05, worst


def test_the_mesh_carries_exactly_the_fitted_corrections_under_the_markers(rig, points):
    rng = np.random.default_rng(8)
    m = len(rig.muscles)
    corrections = rng.normal(scale=0.5, size=(m, len(points.names), 3))
    adaptation = _adaptation(rig, points, corrections)
    adapted = adapt_rig(rig, adaptation, intact=False)   # what is carried, before any is scaled back (tested below)
    q = np.zeros(len(rig.channels))
    q[:m] = rng.uniform(rig.ranges[:m, 0], rig.ranges[:m, 1])                 # jaw shut: the additive part only
    moved = adapted.marker_positions(q, "animface") - rig.marker_positions(q, "animface")
    # (to the rounding of the rig file's blend weights, which sum to 1 within 1e-6)
    np.testing.assert_allclose(moved, np.einsum("c,ckd->kd", q[:m], corrections), atol=1e-5 * np.abs(moved).max())
    # Nothing moves on the eyes and teeth, or far from every marker (the back of the head).
    on_mesh = extend_to_mesh(rig, adaptation)
    assert np.all(on_mesh[:, ~rig.deformable] == 0)
    nearest = np.min(np.linalg.norm(rig.vertices[:, None] - points.positions(rig.vertices)[None], axis=-1), axis=1)
    far = nearest > 60.0
    assert far.sum() > 100 and np.all(on_mesh[:, far] == 0)
    # Between markers the field is smooth and not much larger than what the markers hold (a biharmonic
    # extension may overshoot a little: it has no maximum principle).
    assert np.abs(on_mesh).max() <= 1.5 * np.abs(corrections).max()


def test_the_lips_keep_their_own_corrections(rig, points):
    """A correction of the lower lip's marker only, carried over the skin: it reaches the chin below far more than
    the upper lip across the mouth's opening, though both are as near in space."""
    m = len(rig.muscles)
    corrections = np.zeros((m, len(points.names), 3))
    corrections[:, points.names.index("Mouth_Down"), 1] = 1.0
    on_mesh = extend_to_mesh(rig, _adaptation(rig, points, corrections))[0, :, 1]
    xyz = points.positions(rig.vertices)
    lower, upper = xyz[points.names.index("Mouth_Down")], xyz[points.names.index("Mouth_Up")]
    distance = np.linalg.norm(upper - lower)
    skin = np.flatnonzero(rig.deformable)
    near_upper = skin[np.linalg.norm(rig.vertices[skin] - upper, axis=1) < 8.0]
    near_upper = near_upper[np.linalg.norm(rig.vertices[near_upper] - lower, axis=1) < distance]
    as_far_below = skin[(np.abs(np.linalg.norm(rig.vertices[skin] - lower, axis=1) - distance + 4.0) < 3.0)
                        & (rig.vertices[skin, 1] < lower[1] - 10.0)]
    assert len(near_upper) and len(as_far_below)
    assert on_mesh[as_far_below].mean() > 3 * max(on_mesh[near_upper].mean(), 1e-6)


def test_a_rig_it_was_not_learnt_for_is_used_as_built(rig, points):
    m = len(rig.muscles)
    adaptation = _adaptation(rig, points, np.full((m, len(points.names), 3), 0.1))
    adapted, status = performer_rig(rig, adaptation)
    assert status == "adapted" and adapted.corrections is not None
    assert performer_rig(rig, None) == (rig, "as built")
    other = dataclasses.replace(adaptation, rig="another-face")
    same, status = performer_rig(rig, other)
    assert same is rig and "another-face" in status
    changed_muscle = dataclasses.replace(rig.muscles[0], high=rig.muscles[0].high * 2)
    changed = dataclasses.replace(rig, muscles=(changed_muscle, *rig.muscles[1:]))
    same, status = performer_rig(changed, adaptation)
    assert same is changed and "differs" in status
    moved_jaw = dataclasses.replace(rig, jaw=dataclasses.replace(rig.jaw, pivot=rig.jaw.pivot + [0.0, 0.0, 5.0]))
    assert "differs" in performer_rig(moved_jaw, adaptation)[1]            # the jaw is part of what was fitted
    with pytest.raises(UsageError, match="adapted to a performer"):
        write_rig(adapted, "/nonexistent/never-written")                   # rig files hold rigs as built
    with pytest.raises(UsageError, match="already adapted"):
        fit_adaptation(adapted, points.names, points.positions(rig.vertices), np.zeros((3, len(points.names), 3)))


def test_refuses_frames_without_motion_and_bad_settings(rig, points):
    rest = points.positions(rig.vertices)
    frames = np.repeat(rest[None], 10, axis=0)
    with pytest.raises(UsageError, match="do not move"):
        fit_adaptation(rig, points.names, rest, frames)
    with pytest.raises(UsageError, match="strength"):
        fit_adaptation(rig, points.names, rest, frames, strength=0.0)
    with pytest.raises(UsageError, match="frames must be"):
        fit_adaptation(rig, points.names, rest, frames[:, :5])
    with pytest.raises(UsageError, match="corrections must be"):
        _adaptation(rig, points, np.zeros((2, 3, 3)))


def test_an_adaptation_never_makes_a_channel_alone_tear_the_face_within_its_range(rig, points):
    """The rig's ranges keep each channel alone intact; corrections that would undo that (here: random ones,
    larger than a performer's) are scaled back, channel by channel, only as far as needed, and only on the
    channels that tear."""
    from streamer.core.meshcheck import MeshChecker
    from streamer.core.warp import EyeGuard

    rng = np.random.default_rng(8)
    m = len(rig.muscles)
    adaptation = _adaptation(rig, points, rng.normal(scale=0.5, size=(m, len(points.names), 3)))
    checker = MeshChecker(rig.vertices, rig.triangles, rig.deformable)
    guard = EyeGuard.for_mesh(rig.vertices, rig.triangles, rig.deformable)
    rest = np.clip(0.0, rig.ranges[:, 0], rig.ranges[:, 1])

    def torn_alone(adapted):
        torn = set()
        for c in range(len(rig.channels)):
            for end in rig.ranges[c]:
                q = rest.copy()
                q[c] = end
                if checker.check(guard.apply(adapted.deform(q))).torn:
                    torn.add(rig.channels[c])
        return torn

    assert not torn_alone(rig)                                  # the rig as built: each channel alone intact
    loose = adapt_rig(rig, adaptation, intact=False)
    kept = adapt_rig(rig, adaptation)
    tearing = torn_alone(loose)
    assert tearing and not torn_alone(kept)
    scaled = kept.meta["adapted"]["intact_scaled"]
    assert set(scaled) == tearing and all(0.0 < share < 1.0 for share in scaled.values())
    for i, muscle in enumerate(rig.muscles):
        np.testing.assert_array_equal(kept.corrections[i], scaled.get(muscle.name, 1.0) * loose.corrections[i])
