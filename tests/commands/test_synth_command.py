"""`streamer synth` end to end: real files, read back by the project's reader and by ezc3d."""

import json

import ezc3d
import numpy as np
import pytest

from streamer import cli, rigs
from streamer.core.synth import SynthConfig
from streamer.formats.takes import read_take


def test_synth_writes_a_c3d_take_and_its_truth(tmp_path, capsys):
    take_path, truth_path = tmp_path / "demo.c3d", tmp_path / "truth.npz"
    assert cli.main(["synth", "--seconds", "12", "--seed", "7", "-o", str(take_path), "--truth", str(truth_path)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    face = rigs.load_rig()
    assert summary["frames"] == 720 and summary["markers"] == 41 and summary["channels"] == len(face.channels)
    take = read_take(take_path)
    assert take.rate == 60.0 and take.units == "mm" and take.n_frames == 720
    assert take.markers == face.marker_set("animface").names
    # An independent reader sees the same points, and the same gaps (ezc3d: NaN or a negative residual).
    c3d = ezc3d.c3d(str(take_path))
    labels = c3d["parameters"]["POINT"]["LABELS"]["value"]
    assert tuple(labels) == take.markers
    points = c3d["data"]["points"][:3].transpose(2, 1, 0)
    residual = c3d["data"]["meta_points"]["residuals"][0].T
    gone = ~np.isfinite(points[..., 0]) | (residual < 0)
    assert np.array_equal(gone, ~take.present)
    assert gone.any()
    assert np.allclose(points[~gone], take.frames[~gone], atol=1e-3)

    truth = np.load(truth_path)
    assert truth["contractions"].shape == (720, len(face.channels))
    assert list(truth["channels"]) == list(face.channels)
    assert np.array_equal(truth["ranges"], face.ranges)
    assert truth["head_pose"].shape == (720, 4, 4)
    assert truth["segment_names"][0] == "neutral" and len(truth["segment_names"]) >= 3
    assert [list(f) for f in truth["segment_frames"]] == [s[1:] for s in summary["expressions"]]
    # The truth is what made the markers: the rig's markers under those contractions, moved by the head pose.
    markers = face.marker_set("animface")
    for t in (0, 300, 700):
        clean = markers.positions(face.deform(truth["contractions"][t]))
        pose = truth["head_pose"][t]
        expected = clean @ pose[:3, :3].T + pose[:3, 3]
        seen = take.present[t]
        assert np.abs(take.frames[t][seen] - expected[seen]).max() < 1.0      # noise is 0.1 mm (SynthConfig.noise_mm)


def test_synth_is_reproducible_and_options_take_effect(tmp_path, capsys):
    a, b, c = tmp_path / "a.npz", tmp_path / "b.npz", tmp_path / "c.npz"
    for path, seed in ((a, 1), (b, 1), (c, 2)):
        assert cli.main(["synth", "--seconds", "5", "--seed", str(seed), "--noise", "0", "--gaps", "0",
                         "--head-motion", "0", "-o", str(path)]) == 0
    ta, tb, tc = read_take(a), read_take(b), read_take(c)
    assert np.array_equal(ta.frames, tb.frames)
    assert not np.array_equal(ta.frames, tc.frames)
    assert ta.present.all()                                   # no gaps
    # No noise and no head motion: the neutral start is exactly the rig's marker points, at the head's origin.
    face = rigs.load_rig()
    origin = np.array(SynthConfig.head_origin_mm)
    assert np.allclose(ta.frames[0] - origin, face.marker_set("animface").positions(face.vertices), atol=1e-4)


def test_synth_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["synth", "--seconds", "0", "-o", str(tmp_path / "x.c3d")]) == 2
    assert "error" in capsys.readouterr().err
    assert cli.main(["synth", "--rig", str(tmp_path / "nowhere"), "-o", str(tmp_path / "x.c3d")]) == 1
    assert cli.main(["synth", "-o", str(tmp_path / "x.unknown")]) == 2
    # a NaN (which no "not negative" check caught) made every marker NaN; a take too long for memory was a
    # MemoryError traceback; a truth path in no folder was found only after the take was written
    for args, says in ((["--seconds", "2", "--head-motion", "nan"], "--head-motion"),
                       (["--seconds", "2", "--noise", "nan"], "noise_mm"),
                       (["--seconds", "1e9"], "at most 864,000 frames"),
                       (["--seconds", "2", "--truth", str(tmp_path / "nodir" / "t.npz")], "does not exist")):
        capsys.readouterr()
        assert cli.main(["synth", *args, "-o", str(tmp_path / "y.c3d")]) == 2, args
        assert says in capsys.readouterr().err, args
    assert not (tmp_path / "y.c3d").exists()
