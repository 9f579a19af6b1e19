"""streamer/faces.py without a GL context: channel maps between rigs, the expression frames a grid shows, and a
take's faces on a rig that was solved and on one carried over by channel name."""

from __future__ import annotations

import numpy as np
import pytest

from streamer import faces
from streamer.core.calibration import calibrate
from streamer.core.synth import SynthConfig, synthesize
from streamer.errors import UsageError
from streamer.rigs import load_rig


def test_channel_map_matches_names_loosely():
    class FakeRig:  # only the attribute channel_map reads
        name = "r"
        channels = ("Left_Zygomatic_Major", "Right_Labii_Nasi", "jaw", "Left_Lateral_Corrugator")

    cmap = faces.channel_map(["left zygomatic major", "Right_Labi_Nasi", "Left_Lateral_Corigator", "x"],
                                  FakeRig())
    assert cmap.index.tolist() == [0, 1, -1, 2]
    assert cmap.dropped == ("x",) and cmap.missing == ("jaw",)
    assert cmap.apply(np.array([[0.1, 0.2, 0.3, 0.4]])).tolist() == [[0.1, 0.2, 0.0, 0.3]]


def test_expression_frames_come_from_the_user_then_the_truth_then_a_guess():
    rig = load_rig("streamer-face")
    # Frame i holds the i-th preset at full strength: the guess must find each preset at its own frame.
    names = list(rig.expressions)
    q = np.array([rig.contraction_vector(rig.expressions[n]) for n in names])
    assert faces.choose_expression_frames({"smile": 2}, {"happiness": 4}, rig, q) == ({"smile": 2}, None)
    assert faces.choose_expression_frames({}, {"happiness": 4}, rig, q) == ({"happiness": 4}, None)
    frames, match = faces.choose_expression_frames({}, None, rig, q)
    assert frames == {n: i for i, n in enumerate(names) if n in faces.EXPRESSIONS}
    assert all(c == pytest.approx(1.0) for c in match.values())


def test_a_take_is_solved_on_a_rig_with_its_markers_and_carried_to_one_without():
    from pathlib import Path

    rig = load_rig("streamer-face")
    waters = load_rig(Path(__file__).resolve().parent / "data" / "waters-simpleface")
    take = synthesize(rig, SynthConfig(seconds=2.0, seed=3)).take(rig.units, "test")
    cal = calibrate(take, method="uniform")
    with pytest.raises(UsageError, match="no marker set"):
        faces.solve_faces(take, cal, [waters, rig], [1.5])
    got = faces.solve_faces(take, cal, [rig, waters], [1.0, 1.5])
    solved, carried = got.faces[1.5]
    assert solved.solved is not None and carried.solved is None and carried.channel_map is not None
    frame = 40
    # The muscles drive's picture: the rig deformed by the contractions, the lids then kept on the eyeballs.
    np.testing.assert_array_equal(got.scene(1.5, 0, frame).vertices,
                                  faces.lid_guard(rig).apply(faces.deform(rig, solved.solved.contractions[frame])))
    np.testing.assert_array_equal(got.scene(1.5, 1, frame).vertices,
                                  faces.deform(waters, carried.channel_map.apply(solved.solved.contractions[frame])))
    with_markers = got.scene(1.5, 0, frame, markers=True)
    assert len(with_markers.markers) == 2
    np.testing.assert_array_equal(with_markers.markers[1].points, solved.exaggerated[frame])


def test_the_markers_drive_puts_the_mesh_on_the_exaggerated_markers():
    rig = load_rig("streamer-face")
    take = synthesize(rig, SynthConfig(seconds=2.0, seed=3)).take(rig.units, "test")
    cal = calibrate(take, method="uniform")
    got = faces.solve_faces(take, cal, [rig], [1.5], drive="markers")
    face, warp = got.faces[1.5][0], got.warps[0]
    points = rig.marker_set("animface").subset(warp.markers)
    not_lids = [i for i, n in enumerate(warp.markers) if not n.startswith(("Leye", "Reye"))]
    for frame in (0, 40, 90):
        on_mesh = points.positions(got.scene(1.5, 0, frame).vertices)
        gap = np.linalg.norm(on_mesh - face.exaggerated[frame], axis=1)
        assert gap[not_lids].max() < 0.5
        assert gap.max() < 2.0          # a lid marker rides on its eyeball at most this far off
    # The input's face too: on the input's markers.
    on_mesh = points.positions(got.vertices(1.5, 0, 40, "original"))
    assert np.linalg.norm(on_mesh - face.original[40], axis=1)[not_lids].max() < 0.5
    with pytest.raises(UsageError, match="drive must be"):
        faces.solve_faces(take, cal, [rig], [1.5], drive="paint")


def test_region_moments_are_each_regions_furthest_frame_once_per_moment():
    # Four markers: two mouth, one brow, one forehead; 100 frames at 10 Hz.
    t = 100
    neutral = np.zeros((4, 3))
    head = np.zeros((t, 4, 3))
    head[30, 0, 1] = -20.0           # the mouth opens most at frame 30
    head[32, 3, 1] = 5.0             # the forehead peaks 0.2 s later: the same moment
    head[70, 2, 1] = 4.0             # the brow peaks alone at frame 70
    head[50, 1] = np.nan             # a missing marker is left out, not a NaN peak
    regions = ("mouth", "mouth", "brows", "forehead")
    moments = faces.region_moments(head, neutral, regions, rate=10.0)
    assert list(moments) == ["mouth", "brows"]
    assert moments["mouth"][0] == 30 and moments["brows"][0] == 70
    assert moments["mouth"][1] == pytest.approx(np.sqrt(400 / 2))
    # A region moving less than a tenth of the largest is still: no row.
    head[70, 2, 1] = 0.5
    assert list(faces.region_moments(head, neutral, regions, rate=10.0)) == ["mouth"]


def test_expression_guesses_count_only_when_close():
    assert faces.expressions_match(None)
    assert faces.expressions_match({"happiness": 0.95, "sadness": 0.91})
    assert not faces.expressions_match({"happiness": 0.95, "sadness": 0.80})
    assert not faces.expressions_match({})
