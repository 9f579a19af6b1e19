"""The synthetic take's truth file (streamer/formats/truth.py): the documented keys, round trip, clear errors."""

from __future__ import annotations

import re

import numpy as np
import pytest

import streamer.formats.truth as truth_format
from streamer.core.synth import SynthConfig, synthesize
from streamer.errors import TruthFileError
from streamer.formats.truth import read_truth, truth_arrays, write_truth
from streamer.rigs import load_rig


@pytest.fixture(scope="module")
def synth():
    return synthesize(load_rig("streamer-face"), SynthConfig(seconds=3.0, seed=5))


def test_the_file_holds_the_documented_keys_and_round_trips(synth, tmp_path):
    documented = re.findall(r"^``(\w+)``", truth_format.__doc__, flags=re.M)
    assert tuple(documented) == truth_format.KEYS
    path = tmp_path / "truth.npz"
    write_truth(synth, path)
    with np.load(path, allow_pickle=False) as npz:
        assert sorted(npz.files) == sorted(truth_format.KEYS)
    back = read_truth(path)
    np.testing.assert_array_equal(back.contractions, synth.contractions)
    np.testing.assert_array_equal(back.ranges, synth.ranges)
    np.testing.assert_array_equal(back.head_pose, synth.head_pose)
    assert back.channels == tuple(synth.channels) and back.markers == tuple(synth.markers)
    assert back.rate == synth.rate
    assert back.segments == tuple((str(n), int(a), int(b)) for n, a, b in synth.segments)


@pytest.mark.parametrize("change, fragment", [
    ("drop ranges", "lacks ranges"),
    ("short ranges", "do not fit"),
    ("segment frames as floats", "segments"),
    ("nan contraction", "finite"),
    ("rate as text", "rate"),
])
def test_a_damaged_file_is_named(change, fragment, synth, tmp_path):
    arrays = truth_arrays(synth)
    if change == "drop ranges":
        del arrays["ranges"]
    elif change == "short ranges":
        arrays["ranges"] = arrays["ranges"][:-1]
    elif change == "segment frames as floats":
        arrays["segment_frames"] = arrays["segment_frames"].astype(float)
    elif change == "nan contraction":
        arrays["contractions"] = arrays["contractions"].copy()
        arrays["contractions"][3, 2] = np.nan
    elif change == "rate as text":
        arrays["rate"] = np.array("sixty")
    path = tmp_path / "truth.npz"
    np.savez(path, **arrays)
    with pytest.raises(TruthFileError) as info:
        read_truth(path)
    assert str(info.value).startswith(f"{path}: ") and fragment in str(info.value)


def test_not_an_npz(tmp_path):
    path = tmp_path / "truth.npz"
    path.write_bytes(b"PK\x03\x04 garbage")
    with pytest.raises(TruthFileError, match="not a `streamer synth --truth` file"):
        read_truth(path)
