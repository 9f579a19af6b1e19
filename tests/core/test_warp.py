"""streamer/core/warp.py on the built-in rig: the marker warp lands every marker point on its marker, keeps the
skull and eyeballs still, the lips apart and the lids outside the eyeballs."""

from __future__ import annotations

import numpy as np
import pytest

from streamer.core.warp import EyeGuard, eyeballs, marker_warp
from streamer.errors import UsageError
from streamer.rigs import load_rig

LOWER_FACE = ("Mouth_Down", "Mouth_DownL", "Mouth_DownR", "Chin", "Chin_R1", "Chin_R2", "Chin_L1", "Chin_L2")


@pytest.fixture(scope="module")
def rig():
    return load_rig("streamer-face")


@pytest.fixture(scope="module")
def warp(rig):
    return marker_warp(rig)


def marker_points_on(rig, warp, vertices):
    return rig.marker_set("animface").subset(warp.markers).positions(vertices)


def test_every_marker_point_lands_on_its_marker(rig, warp):
    rng = np.random.default_rng(7)
    for scale in (1.0, 5.0, 12.0):      # mm: a twitch to a wide Θ = 2 expression
        targets = warp.rest_points + rng.normal(scale=scale, size=warp.rest_points.shape)
        moved = marker_points_on(rig, warp, warp.rest_vertices + warp.displacement(targets))
        assert np.abs(moved - targets).max() < 1e-6
        # The lid guard moves only lid vertices: every marker but the lids' own stays exact. (A lid marker pushed
        # into its eyeball rides on the ball instead, test_the_lid_guard_keeps_lids_outside_the_eyeballs.)
        guarded = marker_points_on(rig, warp, warp.vertices(targets))
        not_lids = [i for i, n in enumerate(warp.markers) if not n.startswith(("Leye", "Reye"))]
        assert np.linalg.norm(guarded - targets, axis=1)[not_lids].max() < 1e-6


def test_rest_is_rest_and_the_map_is_linear(rig, warp):
    np.testing.assert_allclose(warp.vertices(warp.rest_points), rig.vertices, atol=1e-9)
    a, b = (warp.rest_points + np.random.default_rng(s).normal(size=warp.rest_points.shape) for s in (1, 2))
    np.testing.assert_allclose(warp.displacement(a) + warp.displacement(b),
                               warp.displacement(a + b - warp.rest_points), atol=1e-9)


def test_a_jaw_opening_is_the_rigs_own_jaw_turning(rig, warp):
    # Markers moved exactly as the rig's jaw turns them at 0.3 rad: the fitted angle is that, and the face is
    # the rig's jaw rotation (W has nothing left to carry).
    turned = rig.jaw.rotate(rig.vertices, rig.jaw_weights * 0.3)
    targets = rig.marker_set("animface").subset(warp.markers).positions(turned)
    assert warp.jaw_angle(targets) == pytest.approx(0.3, abs=1e-6)
    np.testing.assert_allclose(warp.unguarded(targets), turned, atol=1e-5)


def test_skull_and_eyeballs_stay(rig, warp):
    targets = warp.rest_points + np.random.default_rng(3).normal(scale=8.0, size=warp.rest_points.shape)
    moved = warp.vertices(targets) - rig.vertices
    # Still vertices move only as the jaw turns them (the throat, with the rig's jaw weights).
    assert warp.jaw_angle(targets) != 0.0
    assert np.abs(moved[warp.still & (rig.jaw_weights == 0)]).max() < 1e-12
    turned = rig.jaw.rotate(rig.vertices, rig.jaw_weights * warp.jaw_angle(targets))
    np.testing.assert_allclose(warp.vertices(targets)[warp.still], turned[warp.still], atol=1e-12)
    assert warp.still[~rig.deformable].all()
    # Beyond the warp's reach in space, it is beyond it over the skin too: the scalp and the neck stay.
    from streamer.core.warp import DEFAULT_REACH
    # (5 mm: a support vertex sits up to an edge from its marker point.)
    far = np.linalg.norm(rig.vertices[:, None] - warp.rest_points[None], axis=2).min(axis=1) > DEFAULT_REACH + 5
    assert far.sum() > 150 and warp.still[far].all()


def test_a_jaw_opening_does_not_drag_the_upper_lip(rig, warp):
    targets = warp.rest_points.copy()
    for name in LOWER_FACE:
        targets[warp.markers.index(name), 1] -= 40.0           # the Jaw take's widest opening is 44 mm at the chin
    moved = warp.vertices(targets) - rig.vertices
    upper = warp.rest_points[warp.markers.index("Mouth_Up")]
    lower = warp.rest_points[warp.markers.index("Mouth_Down")]
    near_upper = np.linalg.norm(rig.vertices - upper, axis=1) < 6.0
    near_lower = np.linalg.norm(rig.vertices - lower, axis=1) < 6.0
    assert np.abs(moved[near_lower, 1]).min() > 30.0
    assert np.abs(moved[near_upper]).max() < 2.0   # 5% of the jaw's drop at most


def test_the_lid_guard_keeps_lids_outside_the_eyeballs(rig, warp):
    balls = eyeballs(rig.vertices, rig.triangles, rig.deformable)
    assert len(balls) == 2 and all(r == pytest.approx(12.5, abs=0.1) for _, r, _ in balls)
    targets = warp.rest_points.copy()
    for name in ("Leye_Up", "Reye_Up"):
        targets[warp.markers.index(name), 1] -= 20.0           # a blink doubled and more
    raw = warp.rest_vertices + warp.displacement(targets)
    guarded = warp.vertices(targets)
    for centre, radius, _ in balls:
        lid = rig.deformable & (np.linalg.norm(rig.vertices - centre, axis=1) < radius + 8.0)
        assert (np.linalg.norm(raw[lid] - centre, axis=1) < radius).any()        # unguarded, they go in
        assert (np.linalg.norm(guarded[lid] - centre, axis=1) >= radius).all()
    # The upper lids close onto the held lower rims and no further: every upper-lid vertex stays above its floor,
    # in the order it had (the floor is monotone), and the lower rims have not moved.
    guard = warp.guard
    def height(v):
        offset = v[guard.upper] - guard.centres[guard.upper_eye]
        return np.arctan2(offset[:, 1], offset[:, 2]) - guard.upper_floor
    assert len(guard.upper) > 100 and (height(raw) < 0).any() and (height(guarded) > 0).all()
    raw_h, guarded_h = height(raw), height(guarded)
    pairs = np.random.default_rng(1).integers(0, len(raw_h), size=(2000, 2))
    assert ((np.sign(raw_h[pairs[:, 0]] - raw_h[pairs[:, 1]]) * np.sign(guarded_h[pairs[:, 0]] -
             guarded_h[pairs[:, 1]])) >= 0).all()
    for centre, radius, _ in balls:
        rim = rig.deformable & (np.linalg.norm(rig.vertices - centre, axis=1) < radius + 2.0) & \
            (rig.vertices[:, 1] < centre[1])
        rim[warp.support] = False          # a marker's own vertices always follow it
        assert rim.sum() > 10 and warp.still[rim].all()


def test_the_compiled_lid_guard_is_the_whole_array_steps_to_rounding(rig):
    """EyeGuard.apply (compiled) against apply_reference (numpy) on the rig deformed across its ranges and past
    them, where both steps move vertices (upper lids floored, lid vertices held off the balls)."""
    from streamer.faces import deform

    guard = EyeGuard.for_mesh(rig.vertices, rig.triangles, rig.deformable)
    rng = np.random.default_rng(3)
    low, high = rig.ranges[:, 0], rig.ranges[:, 1]
    upper_moved = lids_moved = 0
    for reach in np.linspace(0.2, 1.6, 15):
        v = deform(rig, low + rng.random(len(low)) * (high - low) * reach)
        v = v + rng.normal(0.0, 1.5, v.shape) * reach      # lids pushed into the balls, beyond what a rig makes
        expected = guard.apply_reference(v)
        np.testing.assert_allclose(guard.apply(v), expected, rtol=0, atol=1e-12)
        upper_moved += np.abs(expected[guard.upper] - v[guard.upper]).max() > 1e-3
        lids_moved += np.abs(expected[guard.lids] - v[guard.lids]).max() > 1e-3
    assert upper_moved > 5 and lids_moved > 5
    original = v.copy()
    guard.apply(v)
    np.testing.assert_array_equal(v, original)            # a copy: the input is left alone


def test_guard_leaves_a_mesh_without_eyes_alone():
    v = np.random.default_rng(0).normal(size=(5, 3))
    guard = EyeGuard.for_mesh(v, np.array([[0, 1, 2]]), np.ones(5, bool))
    np.testing.assert_array_equal(guard.apply(v), v)


def test_too_few_markers_is_a_usage_error(rig):
    with pytest.raises(UsageError, match="needs 3 or more"):
        marker_warp(rig, ["Chin", "nope"])
