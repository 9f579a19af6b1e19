"""streamer/formats/_files.py: the atomic write every writer uses, and the NPZ size check before inflating."""

from __future__ import annotations

import io
import os
import zipfile

import numpy as np
import pytest

from streamer.formats._files import NpzTooLarge, check_npz_sizes, load_npz, write_atomically


def test_an_atomic_write_replaces_the_file_and_leaves_nothing_else(tmp_path):
    path = tmp_path / "out.bin"
    path.write_bytes(b"old")
    write_atomically(path, b"new contents")
    assert path.read_bytes() == b"new contents"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]


def test_a_failed_rename_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    # The destination is a non-empty folder: the write succeeds, the rename fails (IsADirectoryError).
    path = tmp_path / "taken"
    path.mkdir()
    (path / "inside").write_bytes(b"keep")
    with pytest.raises(OSError):
        write_atomically(path, b"data")
    assert (path / "inside").read_bytes() == b"keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


def test_a_temporary_lives_beside_the_destination(tmp_path, monkeypatch):
    seen = []
    real_replace = os.replace

    def spy(src, dst):
        seen.append((os.path.dirname(src), os.path.basename(src)))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", spy)
    write_atomically(tmp_path / "x.npz", b"1")
    assert seen[0][0] == str(tmp_path) and seen[0][1].startswith(".x.npz.")


def npz_bytes(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def test_sizes_within_the_limits_pass_and_load():
    data = npz_bytes(a=np.zeros(1000), b=np.arange(10))
    check_npz_sizes(data, max_member_bytes=8200, max_total_bytes=9000)
    arrays = load_npz(data)
    assert sorted(arrays) == ["a", "b"] and arrays["a"].shape == (1000,)


def test_a_member_declaring_too_much_is_named():
    data = npz_bytes(small=np.zeros(3), big=np.zeros(100_000))    # 800 kB of zeros deflates to ~1 kB
    assert len(data) < 5000
    with pytest.raises(NpzTooLarge, match=r"key 'big' declares 800,128 bytes"):
        check_npz_sizes(data, max_member_bytes=100_000, max_total_bytes=10**9)


def test_all_members_together_are_bounded():
    data = npz_bytes(a=np.zeros(1000), b=np.zeros(1000))
    with pytest.raises(NpzTooLarge, match="the archive declares"):
        check_npz_sizes(data, max_member_bytes=10_000, max_total_bytes=10_000)


def test_not_a_zip_raises_what_zipfile_raises():
    with pytest.raises(zipfile.BadZipFile):
        check_npz_sizes(b"not a zip at all", 10, 10)
