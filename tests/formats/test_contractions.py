"""The contractions CSV (streamer/formats/contractions.py): literal bytes, round trip, clear errors naming the file."""

from __future__ import annotations

import numpy as np
import pytest

from streamer.errors import ContractionsFileError
from streamer.formats.contractions import decode_contractions, encode_contractions, read_contractions, \
    write_contractions

LITERAL = b"frame,time,jaw,Left_Frontalis\n1,0.000000,0.25,0\n2,0.016667,0.125,1e-07\n"


def test_the_writer_makes_these_exact_bytes():
    data = encode_contractions([1, 2], [0.0, 1 / 60], ("jaw", "Left_Frontalis"), [[0.25, 0.0], [0.125, 1e-7]])
    assert data == LITERAL


def test_the_reader_reads_them_back():
    got = decode_contractions(LITERAL, "x.csv")
    assert got.channels == ("jaw", "Left_Frontalis")
    assert got.frame_numbers.tolist() == [1, 2] and got.frame_numbers.dtype == np.int64
    assert got.times.tolist() == [0.0, 0.016667]
    assert got.values.tolist() == [[0.25, 0.0], [0.125, 1e-7]]


def test_a_file_round_trips_and_the_write_is_atomic(tmp_path):
    path = tmp_path / "q.csv"
    path.write_bytes(b"old")
    write_contractions(path, [5], [0.5], ("a",), [[0.5]])
    assert read_contractions(path).values.tolist() == [[0.5]]
    assert [p.name for p in tmp_path.iterdir()] == ["q.csv"]


@pytest.mark.parametrize("data, fragment", [
    (b"", "empty"),
    (b"\xff\xfe", "not a text file"),
    (b"frame,time\n1,0\n", "header"),
    (b"frame,time,a\n", "no frames"),
    (b"frame,time,a\n1,0,nan\n", "finite"),
    (b"frame,time,a\nnan,0,1\n", "finite"),
    (b"frame,time,a\n1,0,1,2\n", "line 2 has 4 values"),
])
def test_bad_files_name_the_file_and_the_problem(data, fragment, tmp_path):
    path = tmp_path / "bad.csv"
    path.write_bytes(data)
    with pytest.raises(ContractionsFileError) as info:
        read_contractions(path)
    assert str(info.value).startswith(f"{path}: ") and fragment in str(info.value)


def test_an_unreadable_place(tmp_path):
    with pytest.raises(ContractionsFileError, match="cannot read"):
        read_contractions(tmp_path / "absent.csv")
    with pytest.raises(ContractionsFileError, match="cannot write"):
        write_contractions(tmp_path / "no" / "q.csv", [1], [0.0], ("a",), [[0.0]])
