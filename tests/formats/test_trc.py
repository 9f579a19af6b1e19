"""TRC codec: the AnimFace exports, hand-written files, round trips and bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from streamer.core.take import Take
from streamer.errors import TakeFormatError
from streamer.formats.takes import read_take, write_take
from streamer.formats.trc import decode_trc, encode_trc

ANIMFACE = Path(__file__).resolve().parents[1] / "data" / "animface"

# The marker list as the data README states it.
ANIMFACE_MARKERS = (
    "ForeHead_M ForeHead_L ForeHead_R Leyebrow_M Leyebrow_Inside Leyebrow_Outside Eyebrow_Center Reyebrow_M "
    "Reyebrow_Inside Reyebrow_Outside NoseTop NoseHead NoseHead_L NoseHead_R Leye_Up Leye_Down Leye_Inside "
    "Leye_Outside Reye_Up Reye_Down Reye_Inside Reye_Outside Lcheek_Up Lcheek_Down Lcheek_Outside Rcheek_Up "
    "Rcheek_Down Rcheek_Outside Mouth_Up Mouth_Down Mouth_UpL1 Mouth_Lend Mouth_UpR1 Mouth_Rend Mouth_DownL "
    "Mouth_DownR Chin Chin_R1 Chin_R2 Chin_L1 Chin_L2"
).split()


def trc_text(rows, *, markers=("A", "B"), rate="100.00", units="mm", num_frames=None, num_markers=None,
             blank_after_header=True, newline="\n") -> bytes:
    """A TRC written by hand, as an exporter lays it out."""
    num_frames = len(rows) if num_frames is None else num_frames
    num_markers = len(markers) if num_markers is None else num_markers
    lines = [
        "PathFileType\t4\t(X/Y/Z)\thand.trc",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate}\t{rate}\t{num_frames}\t{num_markers}\t{units}\t{rate}\t1\t{num_frames}",
        "Frame#\tTime\t" + "".join(f"{m}\t\t\t" for m in markers),
        "\t\t" + "\t".join(f"{a}{i + 1}" for i in range(len(markers)) for a in "XYZ"),
    ]
    if blank_after_header:
        lines.append("")
    lines += rows
    return (newline.join(lines) + newline).encode()


ROWS = [
    "7\t0.06\t1.5\t2.5\t3.5\t10\t20\t30",
    "8\t0.07\t\t\t\t11\t21\t31",  # A missing: blank fields
    "9\t0.08\t1.7\t2.7\t3.7\tnan\tnan\tnan",  # B missing: NaN text
]


@pytest.mark.parametrize("name, n_frames", [("JawMoCap", 1590), ("CheeksMoCap", 1499)])
def test_animface_trc(name, n_frames):
    path = ANIMFACE / f"{name}.trc"
    take = read_take(path)
    assert take.markers == tuple(ANIMFACE_MARKERS)
    assert (take.n_frames, take.rate, take.units, take.first_frame, take.start_time) == (n_frames, 60.0, "mm", 1,
                                                                                          0.0)
    independent = np.genfromtxt(path, delimiter="\t", skip_header=6)  # numpy's own text reader
    assert independent.shape == (n_frames, 2 + 3 * 41)
    np.testing.assert_array_equal(take.frames.reshape(n_frames, -1), independent[:, 2:])
    np.testing.assert_array_equal(take.frame_numbers, independent[:, 0])
    np.testing.assert_allclose(take.times, independent[:, 1], atol=5e-6)  # the file's times have 5 decimals


def test_hand_written_trc_blank_and_nan_fields_are_missing():
    take = decode_trc(trc_text(ROWS), "hand.trc")
    assert take.markers == ("A", "B")
    assert take.rate == 100.0 and take.units == "mm"
    assert take.first_frame == 7 and take.start_time == 0.06
    expected = np.array([[[1.5, 2.5, 3.5], [10, 20, 30]],
                         [[np.nan] * 3, [11, 21, 31]],
                         [[1.7, 2.7, 3.7], [np.nan] * 3]])
    np.testing.assert_array_equal(take.frames, expected)


def test_variants_exporters_produce():
    plain = decode_trc(trc_text(ROWS))
    for variant in (trc_text(ROWS, newline="\r\n"), trc_text(ROWS, blank_after_header=False),
                    trc_text([row + "\t" for row in ROWS]), trc_text(ROWS) + b"\n\n"):
        take = decode_trc(variant)
        np.testing.assert_array_equal(take.frames, plain.frames)
        assert take.markers == plain.markers


@pytest.mark.parametrize("units", ["mm", "cm", "m"])
def test_units_come_from_the_header(units):
    assert decode_trc(trc_text(ROWS, units=units)).units == units


def test_a_marker_with_one_blank_coordinate_is_missing_whole():
    take = decode_trc(trc_text(["1\t0\t1\t\t3\t4\t5\t6"]))
    assert np.isnan(take.frames[0, 0]).all() and take.present.tolist() == [[False, True]]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_round_trip_with_gaps(tmp_path, dtype):
    rng = np.random.default_rng(2)
    frames = rng.normal(0, 400, size=(40, 5, 3))
    frames[rng.random((40, 5)) < 0.25] = np.nan
    frames[:, 3] = np.nan
    take = Take(markers=["Nose", "Chin", "Brow L", "ÄÖ", "x"], frames=frames, rate=119.88, units="cm",
                first_frame=250, start_time=2.075)
    path = tmp_path / "take.trc"
    write_take(take, path, dtype=dtype)
    back = read_take(path)
    assert back.markers == take.markers
    assert (back.rate, back.units, back.first_frame, back.start_time) == (119.88, "cm", 250, 2.075)
    np.testing.assert_array_equal(np.isnan(back.frames), np.isnan(frames))
    if dtype == np.float64:
        np.testing.assert_array_equal(back.frames, frames)
    else:
        np.testing.assert_array_equal(back.frames.astype(np.float32), frames.astype(np.float32))
        # Rounding to float32 (half a step) plus its shortest decimal (another half step at most).
        np.testing.assert_allclose(back.frames, frames, rtol=2 ** -23, atol=0)


def test_animface_round_trip_is_exact(tmp_path):
    take = read_take(ANIMFACE / "CheeksMoCap.trc")
    write_take(take, tmp_path / "copy.trc")
    back = read_take(tmp_path / "copy.trc")
    np.testing.assert_array_equal(back.frames, take.frames)
    assert back.times.tolist() == take.times.tolist()


def test_written_layout_matches_the_exporters():
    take = Take(markers=["A", "B"], frames=np.array([[[1.5, 2, 3], [np.nan] * 3]]), rate=60.0, first_frame=1)
    lines = encode_trc(take, source="out/x.trc").decode().split("\n")
    assert lines[0] == "PathFileType\t4\t(X/Y/Z)\tx.trc"
    assert lines[1].split("\t") == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                                    "OrigDataStartFrame", "OrigNumFrames"]
    assert lines[2].split("\t") == ["60.0", "60.0", "1", "2", "mm", "60.0", "1", "1"]
    assert lines[3].split("\t")[:6] == ["Frame#", "Time", "A", "", "", "B"]
    assert lines[4] == "\t\tX1\tY1\tZ1\tX2\tY2\tZ2"
    assert lines[5] == ""
    assert lines[6] == "1\t0.0\t1.5\t2.0\t3.0\t\t\t"


# ---------------------------------------------------------------------------------------------- bad files

def _problem(tmp_path, data: bytes) -> str:
    path = tmp_path / "bad.trc"
    path.write_bytes(data)
    with pytest.raises(TakeFormatError) as info:
        read_take(path)
    assert info.value.path == str(path)
    return info.value.problem


@pytest.mark.parametrize("data, fragment", [
    (b"", "empty file"),
    (b"\n \n", "empty file"),
    (bytes(range(256)) * 8, "not a TRC file"),
    (b"PathFileType\t4\t(X/Y/Z)\tx.trc\nDataRate\n", "truncated header"),
    (trc_text(ROWS[:1] + ["8\t0.07\t1\t2\t3\t4\t5"]), "line 8 has 7 columns, expected 8"),
    (trc_text(ROWS[:1] + ["8\t0.07\t1\t2\t3\t4\t5\t6\t7"]), "line 8 has 9 columns"),
    (trc_text(["7\t0.06\t1.5\t2.5\tabc\t10\t20\t30"]), "line 7, column 5: 'abc' is not a number"),
    (trc_text(ROWS, num_frames=10), "header says 10 frames, the file has 3 data rows"),
    (trc_text(ROWS, num_markers=3), "header says 3 markers, line 4 names 2"),
    (trc_text(ROWS, rate="0"), "frame rate"),
    (trc_text(ROWS, rate="-30"), "frame rate"),
    (trc_text(ROWS, rate="fast"), "not a number"),
    (trc_text(ROWS, units="furlong"), "Units is 'furlong'"),
    (trc_text(ROWS, markers=("A", "A")), "duplicate marker names: A"),
    (trc_text([ROWS[0], "", ROWS[1]]), "blank inside the data"),
    (trc_text(["7.5\t0.06\t1.5\t2.5\t3.5\t10\t20\t30"]), "not a whole number"),
])
def test_bad_trc(tmp_path, data, fragment):
    assert fragment in _problem(tmp_path, data)


def test_truncated_real_file(tmp_path):
    data = (ANIMFACE / "JawMoCap.trc").read_bytes()
    cut = data[: len(data) // 2]
    problem = _problem(tmp_path, cut)
    assert "columns" in problem or "frames" in problem  # cut mid-row, or cut between rows
    whole_rows = cut[: cut.rindex(b"\n") + 1]
    assert "header says 1590 frames" in _problem(tmp_path, whole_rows)


def test_names_that_cannot_be_written(tmp_path):
    take = Take(markers=["tab\there"], frames=np.zeros((1, 1, 3)), rate=10.0)
    with pytest.raises(TakeFormatError, match="cannot be written to TRC"):
        write_take(take, tmp_path / "x.trc")
    assert list(tmp_path.iterdir()) == []  # nothing half-written
