"""Rig files: the project's format round trip, the built-in rig, and Waters' SimpleFace against its known answer."""

from pathlib import Path

import numpy as np
import pytest

from streamer import rigs
from streamer.errors import RigError, UsageError

REPO = Path(__file__).resolve().parents[1]
WATERS = REPO / "tests" / "data" / "waters-simpleface"


@pytest.fixture(scope="module")
def waters():
    return rigs.load_rig(WATERS)


def test_waters_reader_builds_the_mirrored_welded_face(waters):
    ref = np.load(WATERS / "expressions-reference.npz")
    assert waters.vertices.shape == (478, 3)
    assert np.array_equal(waters.vertices, ref["rest_vertices"])
    assert np.array_equal(waters.triangles, ref["triangles"])
    assert waters.channels == tuple(ref["muscles"])
    assert tuple(waters.expressions) == tuple(ref["expressions"])
    for name, row in zip(ref["expressions"], ref["contractions"]):
        assert waters.contraction_vector(waters.expressions[name]) == pytest.approx(row, abs=0)


def test_waters_macros_reproduce_the_independent_reference(waters):
    ref = np.load(WATERS / "expressions-reference.npz")
    for name, q, expected in zip(ref["expressions"], ref["contractions"], ref["deformed_vertices"]):
        got = waters.deform_sequential(q)
        moved = np.abs(expected - ref["rest_vertices"]).max()
        assert moved > 0.5, name      # the macro really moves the face (so the comparison means something)
        assert np.abs(got - expected).max() < 1e-9, name


def test_waters_ranges_cover_the_books_macros(waters):
    ranges = waters.ranges
    for values in waters.expressions.values():
        q = waters.contraction_vector(values)
        assert (q >= ranges[:, 0]).all() and (q <= ranges[:, 1]).all()


def _write_simpleface(folder: Path, index_lines, n_index=None):
    folder.mkdir()
    (folder / "faceline.dat").write_text("4\n0 0 1\n-1 0 1\n-1 1 1\n0 1 1\n")
    n_index = len(index_lines) if n_index is None else n_index
    (folder / "index.dat").write_text(f"{n_index}\n" + "".join(line + "\n" for line in index_lines))
    (folder / "muscle.dat").write_text("1\nLeft_M\n-0.5 0.5 1\n-0.5 0.5 0\n0.1 2 40 1\n")
    (folder / "expression-macros.dat").write_text("1\nSmile\nLeft_M 0.5\n")


def test_simpleface_quad_split_triangle_marker_and_mirror(tmp_path):
    # One quad and one "1000" triangle; an extra line after the announced count must be ignored.
    _write_simpleface(tmp_path / "f", ["1 2 3 4", "1000 1 2 3", "9 9 9 9"], n_index=2)
    rig = rigs.load_rig(tmp_path / "f")
    # Vertices 0 and 3 lie on x = 0 and are shared; 1 and 2 get mirrored copies 4 and 5.
    assert rig.vertices[4:].tolist() == [[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]]
    assert rig.triangles.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2], [4, 0, 5], [5, 0, 3], [4, 0, 5]]
    assert rig.channels == ("Left_M",)
    assert rig.ranges.tolist() == [[0.0, 1.0]]


def test_simpleface_errors_name_the_file(tmp_path):
    _write_simpleface(tmp_path / "f", ["1 2 3 99"])
    with pytest.raises(RigError, match="index.dat"):
        rigs.load_rig(tmp_path / "f")
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "faceline.dat").write_text("2\n0 0 0\n")
    with pytest.raises(RigError, match="missing SimpleFace files"):
        rigs.load_rig(tmp_path / "g")
    with pytest.raises(RigError, match="no such rig"):
        rigs.load_rig(tmp_path / "absent")
    with pytest.raises(UsageError, match="no built-in rig"):
        rigs.load_rig("no-such-rig-name")


def test_rig_format_round_trip(tmp_path, waters):
    folder = rigs.write_rig(waters, tmp_path / "copy")
    again = rigs.load_rig(folder)
    assert np.array_equal(again.vertices, waters.vertices)
    assert np.array_equal(again.triangles, waters.triangles)
    assert again.channels == waters.channels
    assert np.array_equal(again.ranges, waters.ranges)
    q = waters.contraction_vector(waters.expressions["Anger"])
    assert np.abs(again.deform_sequential(q) - waters.deform_sequential(q)).max() < 1e-9


def test_bad_rig_json_is_an_input_error(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "rig.json").write_text("{not json")
    with pytest.raises(RigError, match="rig.json"):
        rigs.load_rig(tmp_path / "r")
    (tmp_path / "r" / "rig.json").write_text('{"format": "something-else"}')
    with pytest.raises(RigError, match="not a streamer-rig"):
        rigs.load_rig(tmp_path / "r")


# ------------------------------------------------------------------------------------------ the project's rig

#: The 41 AnimFace marker names, as tests/data/README.md lists them.
ANIMFACE = """ForeHead_M ForeHead_L ForeHead_R Leyebrow_M Leyebrow_Inside Leyebrow_Outside Eyebrow_Center Reyebrow_M
Reyebrow_Inside Reyebrow_Outside NoseTop NoseHead NoseHead_L NoseHead_R Leye_Up Leye_Down Leye_Inside Leye_Outside
Reye_Up Reye_Down Reye_Inside Reye_Outside Lcheek_Up Lcheek_Down Lcheek_Outside Rcheek_Up Rcheek_Down Rcheek_Outside
Mouth_Up Mouth_Down Mouth_UpL1 Mouth_Lend Mouth_UpR1 Mouth_Rend Mouth_DownL Mouth_DownR Chin Chin_R1 Chin_R2 Chin_L1
Chin_L2""".split()

LINEAR = ["Zygomatic_Major", "Angular_Depressor", "Frontalis_Inner", "Frontalis_Major", "Frontalis_Outer",
          "Labi_Nasi", "Inner_Labi_Nasi", "Lateral_Corigator", "Secondary_Frontalis"]
#: The linear muscles streamer-face has beyond the book's nine (tools/build_rig.py), after them in channel order.
EXTRA_LINEAR = ["Levator_Anguli_Oris", "Risorius", "Orbicularis_Oculi_Orbital", "Platysma"]
#: Its tissue regions, after the jaw's slides (side regions left then right, then the lips).
REGIONS = ["Left_Cheek_Puff", "Right_Cheek_Puff", "Left_Cheek_Raise", "Right_Cheek_Raise", "Upper_Lip_Protrude",
           "Lower_Lip_Protrude"]


@pytest.fixture(scope="module")
def face():
    return rigs.load_rig()


def test_default_rig_is_the_projects_face_with_all_channels(face):
    assert face.name == rigs.DEFAULT_RIG == "streamer-face"
    assert "streamer-face" in rigs.list_rigs()
    # The book's 18 first, in its order, then the further linear muscles, the 3 sphincters, the slides, the tissue
    # regions, the jaw.
    expected = [f"{side}_{m}" for m in LINEAR + EXTRA_LINEAR for side in ("Left", "Right")]
    expected += ["Orbicularis_Oris", "Left_Orbicularis_Oculi", "Right_Orbicularis_Oculi", "jaw_forward", "jaw_left",
                 *REGIONS, "jaw"]
    assert list(face.channels) == expected
    kinds = [m.kind for m in face.muscles]
    n_linear = 2 * len(LINEAR + EXTRA_LINEAR)
    assert kinds == ["linear"] * n_linear + ["sphincter"] * 3 + ["slide"] * 2 + ["region"] * len(REGIONS)
    lo, hi = face.ranges.T
    assert (hi > lo).all()
    assert (lo[:n_linear + 3] == 0).all()                # muscles pull; slides go either way
    assert -0.15 < lo[-1] < 0 < 0.4 < hi[-1]             # the jaw opens, and closes a little past a relaxed neutral
    assert (lo[n_linear + 3:n_linear + 5] < 0).all()


def test_left_muscles_sit_on_the_subjects_left(face):
    # x points toward the subject's left: every Left_* muscle's skin end has x > 0, its Right_* twin mirrors it.
    by_name = {m.name: m for m in face.muscles}
    for m in LINEAR + EXTRA_LINEAR:
        left, right = by_name[f"Left_{m}"], by_name[f"Right_{m}"]
        assert left.head[0] > 0
        assert right.head == pytest.approx(left.head * [-1, 1, 1])


def test_face_is_human_sized_in_mm(face):
    assert face.units == "mm"
    lm = dict(zip(face.landmarks.names, face.landmarks.positions(face.vertices)))
    assert 170 < lm["forehead"][1] - lm["chin"][1] < 200          # AnimFace: forehead marker to chin 186 mm
    assert 55 < lm["left_eye"][0] - lm["right_eye"][0] < 75
    assert lm["nose_tip"][2] > max(lm["left_eye"][2], lm["chin"][2], lm["forehead"][2])


def test_animface_marker_set_has_every_marker_with_a_region(face):
    markers = face.marker_set("animface")
    assert sorted(markers.names) == sorted(ANIMFACE)
    allowed = {"forehead", "brows", "eyes", "nose", "cheeks", "mouth", "jaw"}
    regions = dict(zip(markers.names, markers.regions))
    assert set(regions.values()) <= allowed
    assert regions["Mouth_Lend"] == "mouth" and regions["Chin"] == "jaw" and regions["Leye_Up"] == "eyes"
    pos = dict(zip(markers.names, markers.positions(face.vertices)))
    for name in ANIMFACE:               # left-side markers on the left (x > 0), right on the right
        if name.startswith(("L", "Mouth_UpL", "Mouth_DownL")) or name.endswith(("_L", "L1", "L2", "Lend")):
            assert pos[name][0] > 5, name
    assert pos["NoseHead"][2] == max(p[2] for p in pos.values())  # the nose tip is the most forward


def test_jaw_opens_the_lips_apart_and_leaves_the_upper_face(face):
    q = face.contraction_vector({"jaw": 0.3})
    moved = face.deform(q)
    lm = face.landmarks.names
    before, after = face.landmarks.positions(face.vertices), face.landmarks.positions(moved)
    drop = before[:, 1] - after[:, 1]
    assert drop[lm.index("lower_lip")] > 20
    assert drop[lm.index("chin")] > 15
    assert abs(drop[lm.index("upper_lip")]) < 0.5
    assert np.abs(after[lm.index("nose_tip")] - before[lm.index("nose_tip")]).max() < 1e-9
    # Corners follow about half way: the weights blend there.
    corner = drop[lm.index("left_mouth_corner")] / drop[lm.index("lower_lip")]
    assert 0.2 < corner < 0.8


def test_lips_meet_only_at_the_corners(face):
    # The opening at rest is a thin lens: no triangle edge crosses between the lips.
    lm = dict(zip(face.landmarks.names, face.landmarks.vertices[:, 0]))
    v = face.vertices
    tri = face.triangles
    edges = np.unique(np.sort(np.vstack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1), axis=0)
    # The mouth line: a parabola through the two corners and the middle of the opening.
    centre_y = v[lm["upper_lip"], 1] / 2 + v[lm["lower_lip"], 1] / 2
    corner_x, corner_y = abs(v[lm["left_mouth_corner"], 0]), v[lm["left_mouth_corner"], 1]

    def below_line(p):
        return p[:, 1] - (centre_y + (corner_y - centre_y) * (p[:, 0] / corner_x) ** 2)

    a, b = v[edges[:, 0]], v[edges[:, 1]]
    between_corners = np.abs(a[:, 0] + b[:, 0]) / 2 < corner_x - 2
    crosses = (below_line(a) * below_line(b) < 0) & between_corners
    near_lips = (np.abs(below_line(a)) < 5) & (np.abs(below_line(b)) < 5) & face.deformable[edges[:, 0]]
    assert between_corners[near_lips].sum() > 50           # the test looks at the lips at all
    assert not (crosses & near_lips).any()


def test_eyeballs_do_not_deform_but_lids_close(face):
    q = face.contraction_vector({"Left_Orbicularis_Oculi": 1.0, "Left_Frontalis_Major": 2.0})
    moved = face.deform(q)
    rigid = ~face.deformable
    assert rigid.sum() > 100
    assert np.array_equal(moved[rigid], face.vertices[rigid])
    markers = face.marker_set("animface")
    before, after = markers.positions(face.vertices), markers.positions(moved)
    up, down = markers.names.index("Leye_Up"), markers.names.index("Leye_Down")
    assert after[down, 1] - before[down, 1] > 2      # the lower lid region rises


def test_marker_points_are_linear_in_the_muscles_within_their_ranges(face):
    # The collapse guard must stay inert on the marker points inside the declared ranges: there the summed
    # model is exactly linear in the muscle contractions.
    markers = face.marker_set("animface")
    rng = np.random.default_rng(0)
    hi = face.ranges[:, 1].copy()
    hi[-1] = 0.0                                     # jaw off: the jaw is a rotation, not linear
    q = rng.uniform(0, 1, size=len(hi)) * hi
    rest = markers.positions(face.vertices)
    each = sum(markers.positions(face.deform(np.where(np.arange(len(q)) == i, q, 0.0))) - rest
               for i in range(len(q) - 1))
    assert markers.positions(face.deform(q)) - rest == pytest.approx(each, abs=1e-9)
    assert np.abs(each).max() > 5


def test_expression_presets_are_the_six_and_in_range(face):
    assert set(face.expressions) == {"surprise", "fear", "disgust", "anger", "happiness", "sadness"}
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    for name, values in face.expressions.items():
        q = face.contraction_vector(values)
        assert (q >= face.ranges[:, 0]).all() and (q <= face.ranges[:, 1]).all(), name
        assert np.linalg.norm(markers.positions(face.deform(q)) - rest, axis=1).max() > 4, name


def test_every_channel_alone_at_either_end_of_its_range_leaves_the_face_intact(face):
    # What tools/build_rig.py's ranges promise, checked here by the torn-geometry checker on the shipped rig, with
    # the lid guard every picture applies first: each channel at its low and its high end, the others at rest.
    from streamer import faces

    checker, guard = faces.skin_checker(face), faces.lid_guard(face)
    torn = []
    for i, name in enumerate(face.channels):
        for end in face.ranges[i]:
            if end:
                q = np.zeros(len(face.channels))
                q[i] = end
                faults = checker.check(guard.apply(face.deform(q)))
                if faults.torn:
                    torn.append((name, float(end), faults))
    assert not torn
    # And the check can see a tear: the lids' channel past its end folds the lid.
    q = face.contraction_vector({"Left_Orbicularis_Oculi": 0.6})
    assert checker.check(guard.apply(face.deform(q))).torn


def test_committed_rig_is_what_the_build_script_makes(tmp_path, face):
    import subprocess
    import sys
    subprocess.run([sys.executable, str(REPO / "tools" / "build_rig.py"), "--out", str(tmp_path / "r")],
                   check=True, capture_output=True)
    built = rigs.load_rig(tmp_path / "r")
    assert built.channels == face.channels
    assert built.vertices.shape == face.vertices.shape
    assert np.abs(built.vertices - face.vertices).max() < 1e-3
    assert np.array_equal(built.triangles, face.triangles)
    assert np.array_equal(built.ranges, face.ranges)


def test_project_rig_round_trips_through_the_format(tmp_path, face):
    again = rigs.load_rig(rigs.write_rig(face, tmp_path / "copy"))
    assert again.channels == face.channels
    assert np.array_equal(again.ranges, face.ranges)
    assert [m.kind for m in again.muscles] == [m.kind for m in face.muscles]
    sphincters = [(m.name, m.core, m.x_squeeze) for m in face.muscles if m.kind == "sphincter"]
    assert [(m.name, m.core, m.x_squeeze) for m in again.muscles if m.kind == "sphincter"] == sphincters
    assert dict((n, c) for n, c, _ in sphincters)["Orbicularis_Oris"] > 0   # the mouth's midline kept whole
    assert dict((n, x) for n, _, x in sphincters)["Left_Orbicularis_Oculi"] == 0.0   # lids close along y
    assert again.landmarks.names == face.landmarks.names
    assert again.marker_set("animface").regions == face.marker_set("animface").regions
    assert again.expressions == face.expressions
    q = np.random.default_rng(0).uniform(0, 1, len(face.channels)) * face.ranges[:, 1]
    assert np.abs(again.deform(q) - face.deform(q)).max() < 1e-3        # JSON keeps 4 decimals of a mm


def test_bulge_round_trips_through_the_format(tmp_path, face):
    from dataclasses import replace
    muscles = tuple(replace(m, bulge=0.5, bulge_radius=12.0, outward=(0.0, 0.6, 0.8)) if m.kind == "linear" else m
                    for m in face.muscles)
    bulging = replace(face, muscles=muscles)
    again = rigs.load_rig(rigs.write_rig(bulging, tmp_path / "bulging"))
    assert [(m.bulge, m.bulge_radius) for m in again.muscles if m.kind == "linear"] == [(0.5, 12.0)] * len(
        [m for m in face.muscles if m.kind == "linear"])
    q = face.contraction_vector({"Left_Zygomatic_Major": 2.0})
    assert np.abs(again.deform(q) - bulging.deform(q)).max() < 1e-3
    assert np.abs(bulging.deform(q) - face.deform(q)).max() > 1.0     # the bulge is really on


def test_the_further_muscles_move_the_face_as_their_anatomy_says(face):
    markers = face.marker_set("animface")
    rest = dict(zip(markers.names, markers.positions(face.vertices)))

    def moved(channel, marker):
        q = face.contraction_vector({channel: face.ranges[face.channels.index(channel), 1]})
        return dict(zip(markers.names, markers.positions(face.deform(q))))[marker] - rest[marker]

    corner = moved("Left_Levator_Anguli_Oris", "Mouth_Lend")         # the corner goes up more than sideways
    assert corner[1] > 4.0 and corner[1] > 2 * abs(corner[0])
    corner = moved("Left_Risorius", "Mouth_Lend")          # drawn level toward the ear: out (+x on the left), back
    assert corner[0] > 3.0 and corner[2] < -3.0 and abs(corner[1]) < 1.0
    lip = moved("Left_Platysma", "Mouth_DownL")                      # the lower lip pulled down toward the neck
    assert lip[1] < -3.0 and moved("Left_Platysma", "Mouth_Lend")[1] < -3.0
    cheek, lid = moved("Left_Orbicularis_Oculi_Orbital", "Lcheek_Up"), moved("Left_Orbicularis_Oculi_Orbital",
                                                                             "Leye_Up")
    assert cheek[1] > 3.0 and np.linalg.norm(lid) < 0.5              # the cheek rises; the upper lid stays open
    assert np.linalg.norm(moved("Left_Risorius", "Mouth_Rend")) < 1e-9   # each side moves its own side only


def test_the_tissue_regions_move_the_face_as_their_actions_do(face):
    markers = face.marker_set("animface")
    rest = dict(zip(markers.names, markers.positions(face.vertices)))

    def moved(channel, marker, end=1):
        q = face.contraction_vector({channel: face.ranges[face.channels.index(channel), end]})
        return dict(zip(markers.names, markers.positions(face.deform(q))))[marker] - rest[marker]

    puff = moved("Left_Cheek_Puff", "Lcheek_Down")             # the cheek blown out: sideways (+x on the left)
    assert puff[0] > 4.0 and puff[0] > abs(puff[1])
    assert moved("Left_Cheek_Puff", "Lcheek_Down", end=0)[0] < -1.0     # sucked in: the other way
    assert np.linalg.norm(moved("Left_Cheek_Puff", "Rcheek_Down")) < 1e-9
    raised = moved("Left_Cheek_Raise", "Lcheek_Up")            # the cheek up and forward, the lower lid with it
    assert raised[1] > 6.0 and raised[2] > 1.0 and moved("Left_Cheek_Raise", "Leye_Down")[1] > 2.0
    assert np.linalg.norm(moved("Left_Cheek_Raise", "Leye_Up")) < 0.5 * raised[1]
    upper, lower = moved("Upper_Lip_Protrude", "Mouth_Up"), moved("Upper_Lip_Protrude", "Mouth_Down")
    assert upper[2] > 8.0 and np.linalg.norm(lower) < 0.1 * upper[2]       # one lip, not the other
    lower = moved("Lower_Lip_Protrude", "Mouth_Down")
    assert lower[2] > 8.0 and np.linalg.norm(moved("Lower_Lip_Protrude", "Mouth_Up")) < 0.1 * lower[2]
