"""C3D codec: against ezc3d (an independent implementation), against hand-built files, and against bad files."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import ezc3d  # a test dependency: the independent C3D implementation
import numpy as np
import pytest

from streamer.core.take import Take
from streamer.errors import TakeFormatError
from streamer.formats.c3d import decode_c3d, encode_c3d
from streamer.formats.takes import read_take, write_take

ANIMFACE = Path(__file__).resolve().parents[1] / "data" / "animface"
TAKES = ("JawMoCap", "CheeksMoCap")


# --------------------------------------------------------------------------------------- independent C3D builder
# A deliberately plain writer (struct, one value at a time) that follows the C3D manual, used to make files with
# features our writer never produces: DEC and MIPS processors, integer data, analog samples, locked parameters,
# LABELS2, the "offset 0 ends the section" convention. ezc3d reads what it makes, which checks the builder itself.

def _vax_float(value: float) -> bytes:
    """VAX F-float from first principles: value = 0.1f x 2^(e - 128), stored as two little-endian words,
    the sign/exponent word first. VAX has no NaN: its "reserved operand" (sign set, exponent 0) stands for one."""
    if math.isnan(value):
        return struct.pack("<HH", 0x8000, 0)
    if value == 0:
        return bytes(4)
    mantissa, exponent = math.frexp(abs(value))  # value = mantissa * 2**exponent, mantissa in [0.5, 1)
    fraction = round((mantissa * 2 - 1) * (1 << 23))  # the 23 bits after the hidden leading 1 of 0.1fff
    if fraction == 1 << 23:
        fraction, exponent = 0, exponent + 1
    high = (0x8000 if value < 0 else 0) | ((exponent + 128) << 7) | (fraction >> 16)
    return struct.pack("<HH", high, fraction & 0xFFFF)


class _Packer:
    def __init__(self, processor: str):
        self.processor = processor
        self.end = ">" if processor == "mips" else "<"

    def i16(self, value: int) -> bytes:
        return struct.pack(self.end + "h", value)

    def u16(self, value: int) -> bytes:
        return struct.pack(self.end + "H", value)

    def f32(self, value: float) -> bytes:
        return _vax_float(value) if self.processor == "dec" else struct.pack(self.end + "f", value)


def build_c3d(points, *, labels, rate=100.0, residuals=None, scale=-1.0, processor="intel", units="mm",
              analog_per_frame=0, first_frame=1, labels_per_param=255, lock=False, header_points=None,
              last_frame=None, declared_scale=None) -> bytes:
    """C3D bytes of (T, P, 3) ``points``; ``header_points``, ``last_frame`` and ``declared_scale`` override what
    the header / POINT:SCALE claim, to make inconsistent files."""
    points = np.asarray(points, dtype=float)
    n_frames, n_points, _ = points.shape
    if residuals is None:
        residuals = np.zeros((n_frames, n_points))
    pack = _Packer(processor)
    stated_scale = scale if declared_scale is None else declared_scale

    def record(name: str, group_id: int, body: bytes, last: bool = False) -> bytes:
        name_len = -len(name) if lock else len(name)
        return (struct.pack("bb", name_len, group_id) + name.encode() + pack.i16(0 if last else 2 + len(body))
                + body)

    def param(name, group_id, type_code, dims, data, last=False):
        return record(name, group_id, struct.pack("bB", type_code, len(dims)) + bytes(dims) + data + b"\x00",
                      last)

    def chars(strings, width):
        return b"".join(s.encode().ljust(width) for s in strings)

    width = max(len(s) for s in labels)
    label_params = []
    for index, start in enumerate(range(0, n_points, labels_per_param)):
        chunk = labels[start:start + labels_per_param]
        name = "LABELS" if index == 0 else f"LABELS{index + 1}"
        label_params.append(param(name, 1, -1, [width, len(chunk)], chars(chunk, width)))

    def section(data_block: int) -> bytes:
        body = record("POINT", -1, b"\x00")
        body += param("USED", 1, 2, [], pack.i16(n_points))
        body += param("SCALE", 1, 4, [], pack.f32(stated_scale))
        body += param("RATE", 1, 4, [], pack.f32(rate))
        body += param("DATA_START", 1, 2, [], pack.i16(data_block))
        body += param("UNITS", 1, -1, [len(units)], units.encode())
        body += b"".join(label_params)
        body += record("ANALOG", -2, b"\x00")
        body += param("USED", 2, 2, [], pack.i16(analog_per_frame))
        if analog_per_frame:  # one sample per channel per frame; the per-channel fields other readers need
            n = analog_per_frame
            body += param("LABELS", 2, -1, [4, n], chars([f"A{i:03d}" for i in range(n)], 4))
            body += param("UNITS", 2, -1, [1, n], b"V" * n)
            body += param("SCALE", 2, 4, [n], b"".join(pack.f32(1.0) for _ in range(n)))
            body += param("OFFSET", 2, 2, [n], b"".join(pack.i16(0) for _ in range(n)))
            body += param("GEN_SCALE", 2, 4, [], pack.f32(1.0))
        body += param("RATE", 2, 4, [], pack.f32(rate), last=True)
        return body

    n_blocks = -(-(4 + len(section(0))) // 512)
    data_block = 2 + n_blocks
    params = bytes([1, 0x50, n_blocks, {"intel": 84, "dec": 85, "mips": 86}[processor]]) + section(data_block)
    params = params.ljust(n_blocks * 512, b"\x00")

    last = first_frame + n_frames - 1 if last_frame is None else last_frame
    header = bytes([2, 0x50]) + pack.u16(n_points if header_points is None else header_points)
    header += pack.u16(analog_per_frame) + pack.u16(first_frame) + pack.u16(last) + pack.u16(0)
    header += pack.f32(stated_scale) + pack.u16(data_block) + pack.u16(1 if analog_per_frame else 0) + pack.f32(rate)
    header = header.ljust(512, b"\x00")

    is_float = scale < 0
    value = pack.f32 if is_float else (lambda v: pack.i16(int(round(v))))
    analog_value = 0.5 if is_float else 7  # arbitrary non-zero samples that must not leak into the points
    data = bytearray()
    for t in range(n_frames):
        for p in range(n_points):
            coords = points[t, p] if is_float else points[t, p] / scale
            for c in coords:
                data += value(float(c))
            data += pack.f32(float(residuals[t, p])) if is_float else pack.i16(int(residuals[t, p]))
        for _ in range(analog_per_frame):
            data += value(analog_value)
    return header + params + bytes(data)


def _known_points(n_frames=6, n_points=3, seed=0, step=None):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-900, 900, size=(n_frames, n_points, 3))
    if step:  # exactly representable on the integer grid
        points = np.round(points / step) * step
    return np.asarray(points, dtype=np.float32).astype(float)


def _ezc3d_points(path) -> tuple[np.ndarray, list[str], dict]:
    c = ezc3d.c3d(str(path))
    labels = list(c["parameters"]["POINT"]["LABELS"]["value"])
    index = 2
    while f"LABELS{index}" in c["parameters"]["POINT"]:
        labels += list(c["parameters"]["POINT"][f"LABELS{index}"]["value"])
        index += 1
    points = np.asarray(c["data"]["points"][:3]).transpose(2, 1, 0)  # (3, K, T) -> (T, K, 3)
    return points, labels, c


# ---------------------------------------------------------------------------------------------- real files

@pytest.mark.parametrize("name", TAKES)
def test_animface_reads_like_ezc3d(name):
    path = ANIMFACE / f"{name}.c3d"
    take = read_take(path)
    points, labels, c = _ezc3d_points(path)
    assert take.markers == tuple(labels)
    assert take.rate == c["parameters"]["POINT"]["RATE"]["value"][0]
    assert take.units == c["parameters"]["POINT"]["UNITS"]["value"][0] == "mm"
    assert take.first_frame == c["header"]["points"]["first_frame"] + 1  # ezc3d counts from 0, the file from 1
    assert take.n_frames == points.shape[0] == c["header"]["points"]["last_frame"] + 1
    np.testing.assert_array_equal(take.present, ~np.isnan(points).any(axis=2))
    np.testing.assert_array_equal(take.frames, points)  # both decode the same float32 values
    assert take.meta["dtype"] == "float32" and take.meta["c3d_scale"] < 0
    assert take.meta["c3d_processor"] == "intel"


@pytest.mark.parametrize("name", TAKES)
def test_animface_c3d_agrees_with_its_trc(name):
    c3d = read_take(ANIMFACE / f"{name}.c3d")
    trc = read_take(ANIMFACE / f"{name}.trc")
    assert c3d.markers == trc.markers
    assert (c3d.n_frames, c3d.rate, c3d.units, c3d.first_frame) == (trc.n_frames, trc.rate, trc.units,
                                                                     trc.first_frame)
    assert c3d.start_time == pytest.approx(trc.start_time)
    # The TRC has 4 decimals; float32 at ~1000 mm is 6e-5 apart.
    np.testing.assert_allclose(c3d.frames, trc.frames, rtol=0, atol=1e-4)


def test_ours_written_is_read_by_ezc3d_with_gaps(tmp_path):
    take = read_take(ANIMFACE / "JawMoCap.c3d")
    frames = take.frames.copy()
    frames[100:130, 5] = np.nan  # a gap
    frames[0, :] = np.nan  # a frame with nothing
    frames[:, 40] = np.nan  # a marker never seen
    gappy = take.replace(frames=frames)
    path = tmp_path / "gappy.c3d"
    write_take(gappy, path)
    points, labels, c = _ezc3d_points(path)
    assert labels == list(take.markers)
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == take.rate
    assert c["parameters"]["POINT"]["UNITS"]["value"][0] == "mm"
    assert c["header"]["points"]["first_frame"] + 1 == take.first_frame
    np.testing.assert_array_equal(np.isnan(points), np.isnan(frames))
    np.testing.assert_array_equal(np.nan_to_num(points), np.nan_to_num(frames))
    # Missing points carry residual -1 (not just NaN) so readers that look only at residuals agree.
    residuals = np.asarray(c["data"]["meta_points"]["residuals"][0]).T
    assert (residuals[np.isnan(frames[..., 0])] < 0).all()
    assert (residuals[~np.isnan(frames[..., 0])] >= 0).all()
    back = read_take(path)
    np.testing.assert_array_equal(back.frames, frames)


def test_ezc3d_written_is_read_by_ours(tmp_path):
    points = _known_points(n_frames=40, n_points=5)
    points[3:9, 1] = np.nan
    points[:, 4] = np.nan
    labels = ["Nose", "Chin", "Mouth_L", "Mouth_R", "Brow"]
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [120.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    data = np.ones((4, 5, 40))
    data[:3] = points.transpose(2, 1, 0)
    c["data"]["points"] = data
    path = tmp_path / "by_ezc3d.c3d"
    c.write(str(path))
    take = read_take(path)
    assert take.markers == tuple(labels)
    assert take.rate == 120.0 and take.units == "mm" and take.n_frames == 40
    np.testing.assert_array_equal(np.isnan(take.frames), np.isnan(points))
    np.testing.assert_array_equal(np.nan_to_num(take.frames), np.nan_to_num(points))


def test_many_labels_go_to_labels2_both_ways(tmp_path):
    n = 300
    labels = [f"marker_with_a_longish_name_{i:03d}" for i in range(n)]
    rng = np.random.default_rng(3)
    frames = rng.uniform(-500, 500, size=(4, n, 3)).astype(np.float32).astype(float)
    frames[2, 280] = np.nan
    take = Take(markers=labels, frames=frames, rate=50.0)
    path = tmp_path / "many.c3d"
    write_take(take, path)
    points, ez_labels, c = _ezc3d_points(path)
    assert "LABELS2" in c["parameters"]["POINT"]
    assert ez_labels == labels
    np.testing.assert_array_equal(np.isnan(points), np.isnan(frames))
    assert read_take(path).markers == tuple(labels)

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [50.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    data = np.ones((4, n, 4))
    data[:3] = np.nan_to_num(frames).transpose(2, 1, 0)
    c["data"]["points"] = data
    c.write(str(tmp_path / "many_ez.c3d"))
    theirs = read_take(tmp_path / "many_ez.c3d")
    assert theirs.markers == tuple(labels)
    np.testing.assert_array_equal(theirs.frames, np.nan_to_num(frames))


def test_int16_written_is_read_by_ezc3d_within_half_a_step(tmp_path):
    frames = _known_points(n_frames=30, n_points=4, seed=5)
    frames[7, 2] = np.nan
    take = Take(markers=["a", "b", "c", "d"], frames=frames, rate=60.0, units="mm", first_frame=12)
    path = tmp_path / "int.c3d"
    write_take(take, path, dtype=np.int16)
    points, _, c = _ezc3d_points(path)
    scale = c["parameters"]["POINT"]["SCALE"]["value"][0]
    assert scale > 0
    np.testing.assert_array_equal(np.isnan(points), np.isnan(frames))
    assert np.nanmax(np.abs(points - frames)) <= scale / 2 * 1.001
    back = read_take(path)
    assert back.meta["dtype"] == "int16" and back.meta["c3d_scale"] == pytest.approx(scale)
    np.testing.assert_allclose(back.frames, points, rtol=0, atol=1e-9)
    assert back.first_frame == 12


# ---------------------------------------------------------------------------------------------- hand-built files

@pytest.mark.parametrize("processor", ["intel", "dec", "mips"])
@pytest.mark.parametrize("kind", ["float", "int"])
def test_processors_formats_and_analog_samples(processor, kind):
    scale = -0.1 if kind == "float" else 0.05
    points = _known_points(n_frames=7, n_points=3, step=None if kind == "float" else 0.05)
    residuals = np.zeros((7, 3))
    residuals[2, 1] = -1  # a gap marked by the residual alone; its coordinates are garbage
    if kind == "float":
        points[4, 0] = np.nan  # a gap marked by NaN with a valid residual
    data = build_c3d(points, labels=["a", "bb", "c"],
                     rate=250.0, residuals=residuals, scale=scale, processor=processor, units="cm",
                     analog_per_frame=6, first_frame=3, lock=True)
    take = decode_c3d(data, "built.c3d")
    expected = points.copy()
    expected[2, 1] = np.nan
    assert take.markers == ("a", "bb", "c")
    assert take.rate == 250.0 and take.units == "cm" and take.first_frame == 3
    assert take.start_time == pytest.approx(2 / 250.0)
    assert take.meta["c3d_processor"] == processor and take.meta["c3d_analog_per_frame"] == 6
    np.testing.assert_array_equal(np.isnan(take.frames), np.isnan(expected))
    np.testing.assert_allclose(take.frames, expected, rtol=1e-6, atol=1e-9)


def test_builder_agrees_with_ezc3d(tmp_path):
    """The hand builder is itself checked against ezc3d, so the known answers above are trustworthy. (ezc3d 1.7
    refuses MIPS files; the MIPS builder differs from Intel's only in struct's byte order.)"""
    points = _known_points(n_frames=5, n_points=2, step=0.05)
    for processor in ("intel", "dec"):
        for scale in (-1.0, 0.05):
            path = tmp_path / f"{processor}{scale}.c3d"
            path.write_bytes(build_c3d(points, labels=["p", "q"], rate=200.0, scale=scale, processor=processor,
                                       analog_per_frame=2))
            theirs, labels, c = _ezc3d_points(path)
            assert labels == ["p", "q"]
            assert c["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(200.0)
            np.testing.assert_allclose(theirs, points, rtol=1e-6, atol=1e-6, err_msg=f"{processor} {scale}")
            np.testing.assert_allclose(read_take(path).frames, points, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("units, expected", [("mm", "mm"), ("cm", "cm"), ("m", "m"), ("", "mm")])
def test_point_units_are_honoured(units, expected):
    data = build_c3d(_known_points(2, 1), labels=["a"], units=units or " ")
    assert decode_c3d(data).units == expected


def test_labels2_from_another_writer():
    labels = [f"m{i}" for i in range(7)]
    take = decode_c3d(build_c3d(_known_points(3, 7), labels=labels, labels_per_param=3))
    assert take.markers == tuple(labels)


def test_round_trip_keeps_frame_numbers_beyond_16_bits_and_start_time():
    frames = np.zeros((70_000, 1, 3))
    frames[:, 0, 0] = np.arange(70_000)
    frames[69_999] = np.nan
    take = Take(markers=["m"], frames=frames, rate=1000.0, first_frame=100_000, start_time=12.345678901234)
    back = decode_c3d(encode_c3d(take))
    assert back.n_frames == 70_000 and back.first_frame == 100_000
    assert back.start_time == take.start_time
    np.testing.assert_array_equal(back.frames, frames)
    zero_based = take.slice(0, 10).replace(first_frame=0, start_time=0.0)
    back = decode_c3d(encode_c3d(zero_based))
    assert (back.first_frame, back.start_time, back.n_frames) == (0, 0.0, 10)


def test_empty_take_round_trips():
    take = Take(markers=["a", "b"], frames=np.zeros((0, 2, 3)), rate=30.0, first_frame=5)
    back = decode_c3d(encode_c3d(take))
    assert back.markers == ("a", "b") and back.n_frames == 0 and back.first_frame == 5


def test_float32_round_trip_precision_and_gaps():
    rng = np.random.default_rng(11)
    frames = rng.normal(0, 300, size=(50, 6, 3))
    frames[rng.random((50, 6)) < 0.2] = np.nan
    take = Take(markers=list("abcdef"), frames=frames, rate=59.94, units="m")
    back = decode_c3d(encode_c3d(take))
    assert back.units == "m" and back.rate == pytest.approx(59.94, rel=1e-7)
    np.testing.assert_array_equal(np.isnan(back.frames), np.isnan(frames))
    np.testing.assert_allclose(back.frames, frames, rtol=2 ** -24, atol=0)


# ---------------------------------------------------------------------------------------------- bad files

def _real_c3d_bytes() -> bytes:
    return (ANIMFACE / "CheeksMoCap.c3d").read_bytes()


def _expect_problem(tmp_path, data: bytes, fragment: str):
    path = tmp_path / "bad.c3d"
    path.write_bytes(data)
    with pytest.raises(TakeFormatError) as info:
        read_take(path)
    assert info.value.path == str(path)
    assert fragment in info.value.problem, info.value.problem
    return info.value


def test_empty_file(tmp_path):
    _expect_problem(tmp_path, b"", "empty file")


def test_garbage_bytes(tmp_path):
    _expect_problem(tmp_path, np.random.default_rng(0).bytes(4000).replace(b"P", b"Q"), "not a C3D file")


def test_truncated_header(tmp_path):
    _expect_problem(tmp_path, _real_c3d_bytes()[:300], "truncated header")


def test_truncated_data_block(tmp_path):
    data = _real_c3d_bytes()
    error = _expect_problem(tmp_path, data[: len(data) - 20_000], "truncated data")
    assert "complete frames" in error.problem


def test_header_claims_more_frames_than_present(tmp_path):
    data = bytearray(_real_c3d_bytes())
    last = struct.unpack_from("<H", data, 8)[0]
    struct.pack_into("<H", data, 8, last + 500)
    _expect_problem(tmp_path, bytes(data), "truncated data")


def test_cut_inside_the_parameter_section(tmp_path):
    _expect_problem(tmp_path, _real_c3d_bytes()[:512 + 100], "parameter section")


def test_unknown_parameter_type(tmp_path):
    data = bytearray(_real_c3d_bytes())
    start = 512 * (data[0] - 1) + 4
    used = data.index(b"USED", start)  # POINT:USED: name, offset word, then the type byte
    data[used + 6] = 7
    _expect_problem(tmp_path, bytes(data), "unknown data type")


def test_unknown_processor(tmp_path):
    data = bytearray(_real_c3d_bytes())
    data[512 * (data[0] - 1) + 3] = 99
    _expect_problem(tmp_path, bytes(data), "unknown processor type 99")


def test_point_count_disagrees_with_header(tmp_path):
    data = build_c3d(_known_points(3, 2), labels=["a", "b"], header_points=3)
    _expect_problem(tmp_path, data, "inconsistent point count")


@pytest.mark.parametrize("rate", [0.0, -60.0])
def test_zero_or_negative_rate(tmp_path, rate):
    _expect_problem(tmp_path, build_c3d(_known_points(3, 2), labels=["a", "b"], rate=rate), "frame rate")


def test_zero_scale(tmp_path):
    _expect_problem(tmp_path, build_c3d(_known_points(3, 2), labels=["a", "b"], declared_scale=0.0), "scale")


def test_unknown_units(tmp_path):
    _expect_problem(tmp_path, build_c3d(_known_points(3, 1), labels=["a"], units="furlong"), "POINT:UNITS")


def test_duplicate_labels(tmp_path):
    _expect_problem(tmp_path, build_c3d(_known_points(3, 2), labels=["a", "a"]), "duplicate marker labels")


def test_last_frame_before_first(tmp_path):
    data = build_c3d(_known_points(3, 1), labels=["a"], first_frame=10, last_frame=5)
    _expect_problem(tmp_path, data, "before first frame")


def test_flipped_bytes_and_cuts_never_escape_as_raw_errors():
    """Random damage in the header and parameters (and random cuts) either still decodes or is a TakeFormatError
    with a specific problem, not the generic wrapper of an unexpected parser exception."""
    original = _real_c3d_bytes()
    rng = np.random.default_rng(1234)
    param_end = 512 * (original[0] - 1) + 512 * original[512 * (original[0] - 1) + 2]
    outcomes = {"read": 0, "rejected": 0}
    for _ in range(200):
        data = bytearray(original)
        for position in rng.integers(0, param_end, size=rng.integers(1, 6)):
            data[position] = rng.integers(0, 256)
        if rng.random() < 0.3:
            data = data[: rng.integers(0, len(data))]
        try:
            decode_c3d(bytes(data), "damaged.c3d")
            outcomes["read"] += 1
        except TakeFormatError as error:
            assert not error.problem.startswith("malformed C3D file"), error.problem
            outcomes["rejected"] += 1
    assert outcomes["rejected"] > 20 and outcomes["read"] > 20


def test_labels_too_long_to_write():
    take = Take(markers=["x" * 300], frames=np.zeros((1, 1, 3)), rate=10.0)
    with pytest.raises(TakeFormatError, match="255 bytes"):
        encode_c3d(take, source="long.c3d")


@pytest.mark.parametrize("name", ["", " padded", "trailing "])
def test_names_a_reader_would_change_are_refused(name):
    take = Take(markers=[name, "ok"], frames=np.zeros((1, 2, 3)), rate=10.0)
    with pytest.raises(TakeFormatError, match="cannot be a C3D label"):
        encode_c3d(take, source="bad.c3d")


def test_non_ascii_names_round_trip():
    take = Take(markers=["Lippe_Öffnung", "mouth"], frames=np.ones((2, 2, 3)), rate=10.0)
    assert decode_c3d(encode_c3d(take)).markers == take.markers


def test_header_wins_over_stale_private_fields():
    """Another tool that crops a file updates the header, not our STREAMER group: the header decides."""
    frames = _known_points(n_frames=10, n_points=2)
    data = bytearray(encode_c3d(Take(markers=["a", "b"], frames=frames, rate=10.0, first_frame=1, start_time=5.0)))
    struct.pack_into("<H", data, 8, 6)  # last frame 10 -> 6
    take = decode_c3d(bytes(data))
    assert (take.n_frames, take.first_frame, take.start_time) == (6, 1, 0.0)
    np.testing.assert_array_equal(take.frames, frames[:6])
