"""read_take / write_take: dispatch by extension, the CSV and NPZ codecs, round trips through every format."""

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

from streamer.core.take import Take
from streamer.errors import TakeFormatError, UsageError
from streamer.formats.takes import TAKE_EXTENSIONS, read_take, write_take

ANIMFACE = Path(__file__).resolve().parents[1] / "data" / "animface"


def gappy_take(n_frames=60, markers=("Nose", "Chin", "Brow_L", "Brow R", "Mouth,Corner"), seed=4, **fields):
    rng = np.random.default_rng(seed)
    frames = rng.normal(0, 250, size=(n_frames, len(markers), 3))
    frames[rng.random((n_frames, len(markers))) < 0.2] = np.nan
    frames[:, 1] = np.nan  # one marker never seen
    frames[3] = np.nan  # one frame with nothing
    values = dict(rate=120.0, units="mm", first_frame=17, start_time=0.5)
    values.update(fields)
    return Take(markers=markers, frames=frames, **values)


# ---------------------------------------------------------------------------------------------- dispatch

def test_extensions():
    assert TAKE_EXTENSIONS == (".c3d", ".trc", ".csv", ".npz")


@pytest.mark.parametrize("name", ["take.txt", "take", "take.c3d.bak"])
def test_unknown_extension_lists_the_known_ones(tmp_path, name):
    for call in (lambda: read_take(tmp_path / name), lambda: write_take(gappy_take(), tmp_path / name)):
        with pytest.raises(UsageError) as info:
            call()
        assert all(ext in str(info.value) for ext in TAKE_EXTENSIONS)


def test_extension_case_does_not_matter(tmp_path):
    write_take(gappy_take(), tmp_path / "UPPER.CSV")
    assert read_take(tmp_path / "UPPER.CSV").n_frames == 60


def test_missing_file(tmp_path):
    with pytest.raises(TakeFormatError, match="cannot read the file"):
        read_take(tmp_path / "absent.c3d")


def test_unwritable_place(tmp_path):
    with pytest.raises(TakeFormatError, match="cannot write the file"):
        write_take(gappy_take(), tmp_path / "no" / "such" / "dir" / "take.npz")


@pytest.mark.parametrize("extension, dtype", [(".c3d", np.float64), (".trc", np.int16), (".npz", np.complex64),
                                              (".csv", "not-a-dtype")])
def test_wrong_dtype_is_a_usage_error(tmp_path, extension, dtype):
    with pytest.raises(UsageError):
        write_take(gappy_take(), tmp_path / f"take{extension}", dtype=dtype)


def test_write_needs_a_take(tmp_path):
    with pytest.raises(UsageError):
        write_take(np.zeros((2, 1, 3)), tmp_path / "take.npz")


# ---------------------------------------------------------------------------------------------- every format

@pytest.mark.parametrize("extension", TAKE_EXTENSIONS)
def test_float32_round_trip_keeps_everything(tmp_path, extension):
    take = gappy_take(units="cm")
    path = tmp_path / f"take{extension}"
    write_take(take, path, dtype=np.float32)
    back = read_take(path)
    assert back.markers == take.markers
    assert (back.n_frames, back.rate, back.units, back.first_frame) == (60, 120.0, "cm", 17)
    assert back.start_time == pytest.approx(0.5, abs=1e-12)
    np.testing.assert_array_equal(back.present, take.present)
    # A present coordinate comes back within float32 precision (float32 rounding plus, for text, its shortest
    # decimal form).
    np.testing.assert_allclose(back.frames, take.frames, rtol=2 ** -23, atol=0)
    assert back.meta["source_format"] == extension[1:]


@pytest.mark.parametrize("extension", [".trc", ".csv", ".npz"])
def test_float64_round_trip_is_exact(tmp_path, extension):
    take = gappy_take(rate=59.94005994005994, start_time=1234.000001, first_frame=-3)
    path = tmp_path / f"take{extension}"
    write_take(take, path)
    back = read_take(path)
    np.testing.assert_array_equal(back.frames, take.frames)
    assert (back.rate, back.start_time, back.first_frame) == (take.rate, take.start_time, take.first_frame)
    assert back.times.tolist() == take.times.tolist()


@pytest.mark.parametrize("extension", TAKE_EXTENSIONS)
def test_animface_c3d_through_every_format(tmp_path, extension):
    take = read_take(ANIMFACE / "JawMoCap.c3d")
    path = tmp_path / f"jaw{extension}"
    write_take(take, path)  # dtype None: the take came from float32, so float32 digits suffice
    back = read_take(path)
    assert back.markers == take.markers
    np.testing.assert_array_equal(back.frames.astype(np.float32), take.frames.astype(np.float32))
    assert (back.rate, back.units, back.first_frame, back.start_time) == (60.0, "mm", 1, 0.0)


def test_default_precision_follows_the_source(tmp_path):
    c3d = read_take(ANIMFACE / "JawMoCap.c3d")
    write_take(c3d, tmp_path / "short.csv")
    write_take(c3d, tmp_path / "long.csv", dtype=np.float64)
    short = (tmp_path / "short.csv").read_text().splitlines()[2].split(",")
    long = (tmp_path / "long.csv").read_text().splitlines()[2].split(",")
    assert short[2] == "141.2384"  # float32's shortest form of the value the TRC export shows as 141.2384
    assert float(long[2]) == float(np.float32(141.2384))
    write_take(c3d, tmp_path / "t.npz")
    with np.load(tmp_path / "t.npz") as archive:
        assert archive["frames"].dtype == np.float32
    write_take(read_take(ANIMFACE / "JawMoCap.trc"), tmp_path / "from_text.npz")
    with np.load(tmp_path / "from_text.npz") as archive:
        assert archive["frames"].dtype == np.float64


def test_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "take.c3d"
    write_take(gappy_take(), path)
    before = path.read_bytes()
    too_long = Take(markers=["x" * 300], frames=np.zeros((1, 1, 3)), rate=10.0)
    with pytest.raises(TakeFormatError):
        write_take(too_long, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.c3d"]


# ---------------------------------------------------------------------------------------------- CSV

CSV_TEXT = """# streamer take: rate=30 units=m
frame,time,Nose_x,Nose_y,Nose_z,Chin_x,Chin_y,Chin_z
4,0.1,0.5,0.25,-1,,,
5,0.13333,NaN,nan,nan,2,3,4
6,0.16667,0.5,,1,2,3,4
"""


def test_documented_csv_layout(tmp_path):
    take = Take(markers=["Nose", "Chin"], frames=np.array([[[1.5, 2.0, -3.0], [np.nan] * 3]]), rate=60.0,
                units="mm", first_frame=1)
    write_take(take, tmp_path / "t.csv")
    assert (tmp_path / "t.csv").read_text() == (
        "# streamer take: rate=60.0 units=mm first_frame=1 start_time=0.0\n"
        "frame,time,Nose_x,Nose_y,Nose_z,Chin_x,Chin_y,Chin_z\n"
        "1,0.0,1.5,2.0,-3.0,,,\n"
    )


def test_hand_written_csv(tmp_path):
    (tmp_path / "hand.csv").write_text(CSV_TEXT)
    take = read_take(tmp_path / "hand.csv")
    assert take.markers == ("Nose", "Chin") and take.rate == 30.0 and take.units == "m"
    assert take.first_frame == 4 and take.start_time == 0.1
    expected = np.array([[[0.5, 0.25, -1], [np.nan] * 3],
                         [[np.nan] * 3, [2, 3, 4]],
                         [[np.nan] * 3, [2, 3, 4]]])  # one empty cell makes the whole marker missing
    np.testing.assert_array_equal(take.frames, expected)


def test_csv_names_with_commas_are_quoted(tmp_path):
    take = gappy_take(markers=("a,b", 'say "hi"', "plain"))
    write_take(take, tmp_path / "q.csv")
    assert read_take(tmp_path / "q.csv").markers == take.markers


def test_csv_without_rows_keeps_its_numbers(tmp_path):
    take = Take(markers=["a"], frames=np.zeros((0, 1, 3)), rate=25.0, first_frame=9, start_time=3.0)
    write_take(take, tmp_path / "empty.csv")
    back = read_take(tmp_path / "empty.csv")
    assert (back.n_frames, back.first_frame, back.start_time, back.rate) == (0, 9, 3.0, 25.0)


def _csv_problem(tmp_path, text) -> str:
    path = tmp_path / "bad.csv"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(TakeFormatError) as info:
        read_take(path)
    assert info.value.path == str(path)
    return info.value.problem


@pytest.mark.parametrize("text, fragment", [
    ("", "empty file"),
    (bytes(range(256)) * 4, "no 'rate='"),
    (CSV_TEXT.replace("# streamer take: rate=30 units=m\n", ""), "no 'rate='"),
    (CSV_TEXT.replace("units=m", ""), "no 'units='"),
    (CSV_TEXT.replace("rate=30", "rate=0"), "rate is 0"),
    (CSV_TEXT.replace("rate=30", "rate=-5"), "must be positive"),
    (CSV_TEXT.replace("rate=30", "rate=fast"), "not a number"),
    (CSV_TEXT.replace("units=m", "units=parsec"), "units is 'parsec'"),
    ("# rate=30 units=mm\n", "no header row"),
    (CSV_TEXT.replace("frame,time", "time,frame"), "must start with 'frame,time'"),
    (CSV_TEXT.replace(",Chin_z\n", "\n"), "not a multiple of 3"),
    (CSV_TEXT.replace("Chin_y", "Jaw_y"), "expected <Marker>_x,<Marker>_y,<Marker>_z"),
    (CSV_TEXT.replace("Chin", "Nose"), "duplicate marker names: Nose"),
    (CSV_TEXT.replace("4,0.1,0.5,0.25,-1,,,", "4,0.1,0.5,0.25,-1,,"), "line 3 has 7 columns, expected 8"),
    (CSV_TEXT.replace("2,3,4\n6", "2,3,4,5\n6"), "line 4 has 9 columns"),
    (CSV_TEXT.replace("0.25", "0.2.5"), "line 3, column 4: '0.2.5' is not a number"),
    (CSV_TEXT.replace("\n4,", "\n4.5,"), "not a whole number"),
])
def test_bad_csv(tmp_path, text, fragment):
    assert fragment in _csv_problem(tmp_path, text)


# ---------------------------------------------------------------------------------------------- NPZ

def _npz(path, **arrays):
    np.savez(path, **arrays)
    return path


def _good_arrays():
    return dict(markers=np.array(["a", "b"]), frames=np.zeros((3, 2, 3)), rate=np.float64(50.0),
                units=np.str_("mm"), start_time=np.float64(0.0), first_frame=np.int64(1))


def test_npz_keys_and_allow_pickle_false(tmp_path):
    take = gappy_take()
    write_take(take, tmp_path / "t.npz")
    with np.load(tmp_path / "t.npz", allow_pickle=False) as archive:
        assert sorted(archive.files) == sorted(["markers", "frames", "rate", "units", "start_time", "first_frame"])
        assert archive["markers"].tolist() == list(take.markers)
        np.testing.assert_array_equal(archive["frames"], take.frames)
        assert archive["rate"] == 120.0 and str(archive["units"]) == "mm" and archive["first_frame"] == 17


def test_npz_written_by_hand(tmp_path):
    arrays = _good_arrays()
    arrays["frames"] = np.arange(18, dtype=np.float32).reshape(3, 2, 3)
    arrays["frames"][1, 0, 2] = np.nan
    take = read_take(_npz(tmp_path / "hand.npz", **arrays))
    assert take.markers == ("a", "b") and take.meta["dtype"] == "float32"
    assert take.present.tolist() == [[True, True], [False, True], [True, True]]
    assert take.frames[2, 1].tolist() == [15.0, 16.0, 17.0]


@pytest.mark.parametrize("change, fragment", [
    (dict(rate=None), "lacks the keys rate"),
    (dict(frames=None, units=None), "lacks the keys frames, units"),
    (dict(frames=np.zeros((3, 2))), "'frames' must be a (T, K, 3)"),
    (dict(frames=np.zeros((3, 2, 4))), "'frames' must be a (T, K, 3)"),
    (dict(frames=np.zeros((3, 5, 3))), "'frames' has 5 markers, 'markers' names 2"),
    (dict(frames=np.array([["x"] * 3] * 2)[None]), "number array"),
    (dict(markers=np.array([["a", "b"]])), "'markers' must be a 1-D string array"),
    (dict(markers=np.array([1, 2])), "'markers' must be a 1-D string array"),
    (dict(markers=np.array(["a", "a"])), "duplicate marker names: a"),
    (dict(rate=np.float64(0.0)), "'rate' is 0.0"),
    (dict(rate=np.float64(-1.0)), "must be positive"),
    (dict(rate=np.array([50.0, 60.0])), "'rate' must be a number scalar"),
    (dict(units=np.str_("furlong")), "'units' is 'furlong'"),
    (dict(units=np.array(["mm", "cm"])), "'units' must be a string scalar"),
    (dict(first_frame=np.float64(1.5)), "not a whole number"),
    (dict(start_time=np.float64(np.inf)), "'start_time' is inf"),
    (dict(markers=np.array(["a", "b"], dtype=object)), "not a readable NPZ"),  # needs pickle: refused
])
def test_bad_npz(tmp_path, change, fragment):
    arrays = _good_arrays()
    for key, value in change.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    path = _npz(tmp_path / "bad.npz", **arrays)
    with pytest.raises(TakeFormatError) as info:
        read_take(path)
    assert info.value.path == str(path)
    assert fragment in info.value.problem, info.value.problem


@pytest.mark.parametrize("data, fragment", [
    (b"", "empty file"),
    (bytes(range(256)) * 4, "not a readable NPZ"),
    (b"PK\x03\x04" + bytes(100), "not a readable NPZ"),
])
def test_npz_not_an_archive(tmp_path, data, fragment):
    (tmp_path / "bad.npz").write_bytes(data)
    with pytest.raises(TakeFormatError, match=fragment):
        read_take(tmp_path / "bad.npz")


def test_npz_truncated_and_damaged(tmp_path):
    write_take(gappy_take(n_frames=500), tmp_path / "t.npz")
    data = (tmp_path / "t.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(TakeFormatError, match="not a readable NPZ"):
        read_take(tmp_path / "cut.npz")
    # A member whose bytes were damaged: the zip's CRC check catches it.
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        info = archive.getinfo("frames.npy")
    damaged = bytearray(data)
    damaged[info.header_offset + 200] ^= 0xFF
    (tmp_path / "flip.npz").write_bytes(bytes(damaged))
    with pytest.raises(TakeFormatError):
        read_take(tmp_path / "flip.npz")


def test_no_temporary_files_left(tmp_path):
    for extension in TAKE_EXTENSIONS:
        write_take(gappy_take(), tmp_path / f"t{extension}")
    assert sorted(os.listdir(tmp_path)) == sorted(f"t{e}" for e in TAKE_EXTENSIONS)
