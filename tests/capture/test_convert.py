"""Units and axes into the calibration frame, checked on a face whose orientation is known."""

import numpy as np
import pytest

from streamer.capture.convert import convert, default_conversion, make_conversion, parse_axes
from streamer.errors import UsageError
from streamer.formats.takes import read_take


def test_parse_axes():
    assert parse_axes("x,y,z") == ((0, 1, 2), (1, 1, 1))
    assert parse_axes("x, -Z, +y") == ((0, 2, 1), (1, -1, 1))
    for bad in ("x,y", "x,x,z", "x,y,w", "--x,y,z"):
        with pytest.raises(UsageError):
            parse_axes(bad)
    with pytest.raises(UsageError):
        make_conversion("furlong", "x,y,z", "mm")


def test_convert_picks_and_scales():
    conversion = make_conversion("m", "x,-z,y", "mm")
    out = convert(np.array([[1.0, 2.0, 3.0], [np.nan] * 3]), conversion)
    np.testing.assert_array_equal(out[0], [1000.0, -3000.0, 2000.0])
    assert np.isnan(out[1]).all()


def face_facts(positions, names):
    """Nose forward, head up, left on +x: the facts tests/data/README.md states for the AnimFace axes."""
    index = {n: i for i, n in enumerate(names)}
    nose, chin, forehead = positions[index["NoseTop"]], positions[index["Chin"]], positions[index["ForeHead_M"]]
    centre = np.nanmean(positions, axis=0)
    return {
        "nose_forward": positions[:, 2].argmax() in [index[n] for n in ("NoseTop", "NoseHead")],
        "head_up": forehead[1] > nose[1] > chin[1],
        "left_is_plus_x": positions[index["Lcheek_Outside"], 0] > centre[0] > positions[index["Rcheek_Outside"], 0],
    }


@pytest.fixture(scope="module")
def face(animface):
    take = read_take(animface / "JawMoCap.c3d")
    return take.frames[0], take.markers


def test_animface_itself_has_the_facts(face):
    assert all(face_facts(*face).values())


def test_motive_default_on_a_face_seen_by_motive(face):
    positions, names = face
    # Motive: metres, Y up; the performer faces +Z, so their left is +X (right-handed: X = Y x Z).
    seen = positions / 1000.0
    out = convert(seen, default_conversion("natnet", "mm"))
    assert all(face_facts(out, names).values())
    np.testing.assert_allclose(out, positions)


def test_qtm_default_on_a_face_seen_by_qtm(face):
    positions, names = face
    # QTM: mm, Z up; the performer faces +X, so their left is +Y (Y = Z x X). Written out column by column:
    left, up, forward = positions[:, 0], positions[:, 1], positions[:, 2]
    seen = np.column_stack([forward, left, up])
    assert not all(face_facts(seen, names).values())
    out = convert(seen, default_conversion("qtm", "mm"))
    assert all(face_facts(out, names).values())
    np.testing.assert_allclose(out, positions)


def test_a_wrong_axes_setting_breaks_the_facts(face):
    positions, names = face
    seen = np.column_stack([positions[:, 2], positions[:, 0], positions[:, 1]])
    out = convert(seen, default_conversion("qtm", "mm", axes="x,y,z"))
    facts = face_facts(out, names)
    assert not facts["nose_forward"] and not facts["head_up"]
