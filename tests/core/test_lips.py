"""The lip guard: exaggeration never makes the lips cross where the input does not."""

import numpy as np

from conftest import mouth_neutral
from streamer.core.lips import LipGuard, face_vertical, guess_lip_markers, pair_lip_markers

MARKERS = ("ForeHead_M", "ForeHead_L", "ForeHead_R", "Mouth_Up", "Mouth_Down", "Mouth_Lend")
NEUTRAL = np.array([[0, 100, 0], [30, 95, -5], [-30, 95, -5], [0, 2, 10], [0, -2, 10], [25, 0, 5]], dtype=float)


def guard():
    g = LipGuard.for_markers(MARKERS, (), NEUTRAL, stable=[0, 1, 2])
    assert g is not None
    return g


def test_names_and_pairing():
    lips = guess_lip_markers(MARKERS)
    assert lips.upper == ("Mouth_Up",) and lips.lower == ("Mouth_Down",)
    g = guard()
    assert g.pairs.tolist() == [[3, 4]]
    assert g.vertical[1] > 0.98  # up the face, from the lower lip to the forehead


def test_crossing_output_is_opened_and_the_rest_untouched():
    g = guard()
    original = NEUTRAL.copy()
    original[3, 1] = 0.5  # upper lip dropped to 1 mm above the lower: still apart
    out = NEUTRAL.copy()
    out[3, 1] = -3.0      # the exaggeration pushed it 1 mm below the lower lip (at -2)
    before = out.copy()
    assert g.apply(original, out) == 1
    gap_in = (original[3] - original[4]) @ g.vertical
    gap_out = (out[3] - out[4]) @ g.vertical
    assert 0 < gap_out <= gap_in
    np.testing.assert_allclose(gap_out, 0.01 * gap_in, rtol=1e-9)
    # Both lips moved by the same amount, in opposite directions, along the vertical only.
    np.testing.assert_allclose(out[3] - before[3], -(out[4] - before[4]), atol=1e-12)
    np.testing.assert_array_equal(out[[0, 1, 2, 5]], before[[0, 1, 2, 5]])


def test_lips_crossed_in_the_input_or_missing_are_left_alone():
    g = guard()
    original = NEUTRAL.copy()
    original[3, 1] = -3.0  # crossed in the input (whatever the reason): the output may follow
    out = original.copy()
    out[3, 1] = -5.0
    assert g.apply(original, out) == 0 and out[3, 1] == -5.0
    original = NEUTRAL.copy()
    original[4] = np.nan
    out = original.copy()
    assert g.apply(original, out) == 0


def test_no_guard_without_lip_markers():
    assert LipGuard.for_markers(("A", "B", "C"), (), np.eye(3)) is None


def test_lips_pair_by_position_across_the_face():
    neutral = mouth_neutral()
    vertical = face_vertical(neutral, [6], [3, 4, 5])
    assert vertical[1] > 0.9
    pairs = pair_lip_markers(neutral, [0, 1, 2], [3, 4, 5], vertical)
    assert sorted(map(tuple, pairs)) == [(0, 4), (1, 5), (2, 3)]
