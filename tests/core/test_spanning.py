"""The bounded subset of a long take's frames: all frames below the cap; above it, at most the cap, every
coordinate's extremes in it, the rest of the take covered evenly, the same subset every time."""

from __future__ import annotations

import numpy as np
import pytest

from streamer.core.spanning import spanning_frames
from streamer.errors import UsageError


def wandering_rows(t=5000, n=12, seed=4):
    """A slow random walk per column with a few brief spikes: extremes that a stride alone would miss."""
    rng = np.random.default_rng(seed)
    rows = np.cumsum(rng.normal(0.0, 0.1, (t, n)), axis=0)
    for c in range(n):
        at = rng.integers(0, t)
        rows[at, c] += 50.0 * (1 if c % 2 else -1)         # a one-frame extreme in each column
    return rows


def test_a_take_at_or_below_the_cap_is_used_whole():
    rows = wandering_rows(t=300)
    np.testing.assert_array_equal(spanning_frames(rows, 300), np.arange(300))
    np.testing.assert_array_equal(spanning_frames(rows, 1000), np.arange(300))


def test_a_long_take_gives_at_most_the_cap_sorted_and_distinct():
    rows = wandering_rows()
    chosen = spanning_frames(rows, 400)
    assert 390 <= chosen.size <= 400
    assert np.all(np.diff(chosen) > 0)
    assert chosen[0] == 0 and chosen[-1] == len(rows) - 1


@pytest.mark.parametrize("extremes", [1, 3])
def test_every_coordinates_extremes_are_in_the_subset(extremes):
    rows = wandering_rows()
    chosen = set(spanning_frames(rows, 400, extremes=extremes).tolist())
    for c in range(rows.shape[1]):
        order = np.argsort(rows[:, c], kind="stable")
        for frame in (*order[:extremes], *order[-extremes:]):
            assert frame in chosen, (c, frame)


def test_the_rest_of_the_take_is_covered_evenly():
    rows = wandering_rows()
    chosen = spanning_frames(rows, 400)
    # 400 frames less at most 2 x 2 x 12 extremes: no gap longer than the even stride over what is left.
    assert np.diff(chosen).max() <= int(np.ceil((len(rows) - 1) / (400 - 48 - 1))) + 1


def test_missing_values_are_never_an_extreme_and_a_column_never_seen_is_skipped():
    rows = wandering_rows()
    rows[100:4000, 3] = np.nan
    rows[:, 5] = np.nan
    chosen = spanning_frames(rows, 300)
    seen = np.flatnonzero(np.isfinite(rows[:, 3]))
    assert seen[np.argmax(rows[seen, 3])] in chosen and seen[np.argmin(rows[seen, 3])] in chosen
    assert chosen.size <= 300


def test_the_subset_is_deterministic():
    rows = wandering_rows()
    np.testing.assert_array_equal(spanning_frames(rows, 500), spanning_frames(rows.copy(), 500))


def test_more_extremes_than_room_keeps_an_even_share_of_them():
    rows = wandering_rows(t=2000, n=40)
    chosen = spanning_frames(rows, 50, extremes=3)
    assert chosen.size == 50 and np.all(np.diff(chosen) > 0)


@pytest.mark.parametrize("rows, cap", [(np.zeros(10), 5), (np.zeros((10, 2)), 1)])
def test_bad_arguments_are_usage_errors(rows, cap):
    with pytest.raises(UsageError):
        spanning_frames(rows, cap)
