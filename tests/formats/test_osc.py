"""OSC layouts: literal datagrams written out byte by byte, python-osc and liblo's oscsend as independent peers."""

import math
import shutil
import socket
import subprocess

import numpy as np
import pytest
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

from streamer.errors import UsageError
from streamer.formats import osc

# /mocap/frame, frame 7, time 0.5 (d), markers (1, 2, NaN) -- every byte written out by hand from OSC 1.0.
FRAME_7 = (
    b"/mocap/frame\x00\x00\x00\x00"          # address, 12 chars + NUL padded to 16
    b",idfff\x00\x00"                         # type tags, 6 chars + NUL padded to 8
    b"\x00\x00\x00\x07"                       # int32 7
    b"\x3f\xe0\x00\x00\x00\x00\x00\x00"       # float64 0.5
    b"\x3f\x80\x00\x00"                       # float32 1.0
    b"\x40\x00\x00\x00"                       # float32 2.0
    b"\x7f\xc0\x00\x00"                       # float32 NaN
)

# A bundle (timetag far in the future, which must not delay anything) holding /streamer/rate 1.25 (f).
RATE_BUNDLE = (
    b"#bundle\x00"
    b"\xff\xff\xff\xff\x00\x00\x00\x00"       # timetag: year 2106
    b"\x00\x00\x00\x18"                       # element size 24
    b"/streamer/rate\x00\x00"                 # 14 chars + NUL padded to 16
    b",f\x00\x00"
    b"\x3f\xa0\x00\x00"                       # float32 1.25
)


def test_parse_literal_frame():
    [message] = osc.parse_datagram(FRAME_7)
    assert message.address == "/mocap/frame" and message.types == "idfff"
    assert message.args[:4] == (7, 0.5, 1.0, 2.0) and math.isnan(message.args[4])


def test_parse_literal_bundle_ignores_its_timetag():
    [message] = osc.parse_datagram(RATE_BUNDLE)
    assert message == osc.OscMessage("/streamer/rate", "f", (1.25,))


def test_encode_matches_literal_frame():
    assert osc.encode_message("/mocap/frame", "idfff", [7, 0.5, 1.0, 2.0, float("nan")]) == FRAME_7


def test_nested_bundles_in_order():
    inner = osc.encode_bundle([osc.encode_message("/a", "i", [2]), osc.encode_message("/b", "s", ["x"])])
    outer = osc.encode_bundle([osc.encode_message("/first", "", []), inner, osc.encode_message("/last", "d", [3.5])])
    assert [(m.address, m.args) for m in osc.parse_datagram(outer)] == [
        ("/first", ()), ("/a", (2,)), ("/b", ("x",)), ("/last", (3.5,))]


def test_parse_messages_built_by_python_osc():
    builder = OscMessageBuilder("/x/y")
    for value, tag in [(3, "i"), (2.5, "f"), (-1.25, "d"), ("héllo", "s"), (b"\x01\x02\x03", "b"), (True, "T"),
                       (None, "N"), (2**40, "h")]:
        builder.add_arg(value, tag)
    [message] = osc.parse_datagram(builder.build().dgram)
    assert message.types == "ifdsbTNh"
    assert message.args == (3, 2.5, -1.25, "héllo", b"\x01\x02\x03", True, None, 2**40)
    bundle = OscBundleBuilder(IMMEDIATELY)
    bundle.add_content(builder.build())
    bundle.add_content(OscMessageBuilder("/z").build())
    assert [m.address for m in osc.parse_datagram(bundle.build().dgram)] == ["/x/y", "/z"]


@pytest.mark.parametrize("datagram, why", [
    (b"", "empty"),
    (b"mocap/frame\x00,i\x00\x00\x00\x00\x00\x01", "no leading slash"),
    (b"/mocap/frame", "unterminated address"),
    (b"/a\x00\x00,i\x00\x00\x00\x00", "int32 cut short"),
    (b"/a\x00\x00,d\x00\x00\x00\x00\x00\x00", "float64 cut short"),
    (b"/a\x00\x00,s\x00\x00abc", "string without terminator"),
    (b"/a\x00\x00,b\x00\x00\x00\x00\x00\x10ab\x00\x00", "blob longer than the datagram"),
    (b"/a\x00\x00,q\x00\x00", "unknown type tag"),
    (b"/a\x00\x00i\x00\x00\x00", "type tags without comma"),
    (b"/a\x00\x00,s\x00\x00\xff\xfe\x00\x00", "string not UTF-8"),
    (b"#bundle\x00\x00\x00\x00\x00", "bundle header cut short"),
    (b"#bundle\x00" + b"\x00" * 7 + b"\x01" + b"\x00\x00\x00\x40/a\x00\x00", "element larger than the bundle"),
    (b"#bundle\x00" + b"\x00" * 7 + b"\x01" + b"\x00\x00\x00\x05/a\x00\x00\x00", "element size not a multiple of 4"),
])
def test_malformed_datagrams_are_rejected(datagram, why):
    with pytest.raises(osc.OscRejected) as info:
        osc.parse_datagram(datagram)
    assert info.value.reason == "malformed", why


def test_deeply_nested_bundle_is_rejected():
    packet = osc.encode_message("/a", "", [])
    for _ in range(osc.MAX_BUNDLE_DEPTH + 1):
        packet = osc.encode_bundle([packet])
    with pytest.raises(osc.OscRejected, match="nested"):
        osc.parse_datagram(packet)


def test_one_bad_element_rejects_the_whole_bundle():
    good = osc.encode_message("/streamer/rate", "f", [1.1])
    bad = b"/a\x00\x00,i\x00\x00"  # int32 missing
    with pytest.raises(osc.OscRejected):
        osc.parse_datagram(osc.encode_bundle([good, bad]))


@pytest.mark.parametrize("short", [
    b"/a\x00\x00,i\x00\x00",                          # int32 missing
    b"/a\x00\x00,ff\x00",                              # a run of floats missing
    b"/a\x00\x00,d\x00\x00",                           # float64 missing
    b"/a\x00\x00,s\x00\x00abcd",                       # string whose terminator would be in the next element
    b"/a\x00\x00,b\x00\x00",                           # blob size missing
])
def test_an_element_never_reads_into_the_next_one(short):
    """Elements are parsed in place: each read is bounded by its own element, not by the datagram's end."""
    follower = osc.encode_message("/next", "ifs", [7, 1.0, "tail\x00"[:4]])
    with pytest.raises(osc.OscRejected) as info:
        osc.parse_datagram(osc.encode_bundle([short, follower]))
    assert info.value.reason == "malformed"


class _SliceRecorder(bytes):
    """bytes that remember the longest slice taken of them (a copy of that many bytes)."""

    longest = 0

    def __getitem__(self, key):
        if isinstance(key, slice):
            start, stop, _ = key.indices(len(self))
            type(self).longest = max(type(self).longest, stop - start)
        return super().__getitem__(key)


def test_a_bundle_element_is_parsed_without_copying_the_datagram():
    """Parsing element i used to copy the datagram up to it: quadratic in the elements of a bundle."""
    elements = [osc.encode_message("/m", "if", [i, 0.5]) for i in range(200)]
    data = osc.encode_bundle(elements)
    offset = 16 + sum(4 + len(e) for e in elements[:100]) + 4  # element 100: after the header and 100 elements
    _SliceRecorder.longest = 0
    message = osc.parse_message(_SliceRecorder(data), offset, offset + len(elements[100]))
    assert (message.address, message.args) == ("/m", (100, 0.5))
    assert _SliceRecorder.longest <= 4  # the one-byte probes and the two-byte address, never the datagram


def test_at_most_max_messages_per_datagram():
    one = osc.encode_message("/streamer/rate", "f", [1.1])
    assert osc.MAX_MESSAGES == 256
    assert len(osc.parse_datagram(osc.encode_bundle([one] * 256))) == 256
    for datagram in (osc.encode_bundle([one] * 257),
                     osc.encode_bundle([osc.encode_bundle([one] * 200), osc.encode_bundle([one] * 57)])):
        with pytest.raises(osc.OscRejected) as info:
            osc.parse_datagram(datagram)
        assert info.value.reason == "too_many"


# ------------------------------------------------------------------------------------------ input decoding


def frame_message(number, time, coords, time_tag="d"):
    builder = OscMessageBuilder("/mocap/frame")
    builder.add_arg(number, "i")
    builder.add_arg(time, time_tag)
    for value in np.asarray(coords, dtype=float).reshape(-1):
        builder.add_arg(float(value), "f")
    return osc.parse_datagram(builder.build().dgram)[0]


def test_decode_frame_in_calibration_order_with_float32_time():
    decoder = osc.FrameDecoder(["a", "b"])
    frame = decoder.decode(frame_message(3, 0.5, [[1, 2, 3], [4, 5, 6]], time_tag="f"))
    assert (frame.number, frame.time) == (3, 0.5)
    np.testing.assert_array_equal(frame.positions, [[1, 2, 3], [4, 5, 6]])


def test_partially_nan_marker_is_missing_as_a_whole():
    frame = osc.FrameDecoder(["a", "b"]).decode(frame_message(1, 0.0, [[1, np.nan, 3], [4, 5, 6]]))
    assert np.isnan(frame.positions[0]).all() and np.isfinite(frame.positions[1]).all()


def test_sender_order_is_mapped_by_name():
    decoder = osc.FrameDecoder(["a", "b", "c"])
    names = osc.parse_datagram(osc.encode_message("/mocap/markers", "ssss", ["c", "extra", "a", "zz"]))[0]
    assert decoder.declare(names) == ("b",)  # b is not sent: it will be missing
    frame = decoder.decode(frame_message(1, 0.0, [[3, 3, 3], [9, 9, 9], [1, 1, 1], [8, 8, 8]]))
    np.testing.assert_array_equal(frame.positions[0], [1, 1, 1])
    assert np.isnan(frame.positions[1]).all()
    np.testing.assert_array_equal(frame.positions[2], [3, 3, 3])
    with pytest.raises(osc.OscRejected) as info:  # the old count no longer fits
        decoder.decode(frame_message(2, 0.1, np.zeros((3, 3))))
    assert info.value.reason == "bad_count"


def test_markers_of_another_calibration_are_refused_and_change_nothing():
    decoder = osc.FrameDecoder(["a", "b"])
    foreign = osc.OscMessage("/mocap/markers", "ss", ("x", "y"))
    with pytest.raises(osc.OscRejected) as info:
        decoder.declare(foreign)
    assert info.value.reason == "unknown_markers"
    assert decoder.decode(frame_message(1, 0.0, np.ones((2, 3)))).positions.shape == (2, 3)
    with pytest.raises(osc.OscRejected) as info:
        decoder.declare(osc.OscMessage("/mocap/markers", "ss", ("a", "a")))
    assert info.value.reason == "bad_value"
    with pytest.raises(osc.OscRejected) as info:
        decoder.declare(osc.OscMessage("/mocap/markers", "si", ("a", 1)))
    assert info.value.reason == "bad_types"


def test_frames_from_senders_of_floats_and_doubles_decode_as_the_typed_one():
    # A sender whose values are all floats (TouchDesigner's) sends the frame number as f; others send d
    # coordinates or an int64 number: the same frame.
    decoder = osc.FrameDecoder(["a", "b"])
    coords = (1.0, 2.0, 3.0, 4.0, float("nan"), 6.0)
    expected = decoder.decode(osc.OscMessage("/mocap/frame", "idffffff", (7, 0.5) + coords))
    for types, number in (("ffffffff", 7.0), ("dddddddd", 7.0), ("hdffffff", 7), ("idfdfdfd", 7)):
        got = decoder.decode(osc.OscMessage("/mocap/frame", types, (number, 0.5) + coords))
        assert got.number == 7 and isinstance(got.number, int) and got.time == 0.5, types
        np.testing.assert_array_equal(got.positions, expected.positions)
    datagram = osc.encode_message("/mocap/frame", "ffffffff", [7.0, 0.5, *coords])     # through the real parser
    (message,) = osc.parse_datagram(datagram)
    np.testing.assert_array_equal(decoder.decode(message).positions, expected.positions)


@pytest.mark.parametrize("message, reason", [
    (osc.OscMessage("/mocap/frame", "idff", (1, 0.0, 1.0, 2.0)), "bad_count"),
    (osc.OscMessage("/mocap/frame", "idfffffff", (1, 0.0) + (1.0,) * 7), "bad_count"),
    (osc.OscMessage("/mocap/frame", "ddffffff", (1.5, 0.0) + (1.0,) * 6), "bad_value"),
    (osc.OscMessage("/mocap/frame", "ddffffff", (float("nan"), 0.0) + (1.0,) * 6), "non_finite"),
    (osc.OscMessage("/mocap/frame", "ddffffff", (2.0 ** 63, 0.0) + (1.0,) * 6), "bad_value"),  # beyond int64
    (osc.OscMessage("/mocap/frame", "sdffffff", ("1", 0.0) + (1.0,) * 6), "bad_types"),
    (osc.OscMessage("/mocap/frame", "iiffffff", (1, 0) + (1.0,) * 6), "bad_types"),
    (osc.OscMessage("/mocap/frame", "idffiffff"[:8], (1, 0.0, 1.0, 1.0, 1, 1.0, 1.0, 1.0)), "bad_types"),
    (osc.OscMessage("/mocap/frame", "idfffffs", (1, 0.0) + (1.0,) * 5 + ("x",)), "bad_types"),
    (osc.OscMessage("/mocap/frame", "", ()), "bad_types"),
    (osc.OscMessage("/mocap/frame", "idffffff", (1, float("nan")) + (1.0,) * 6), "non_finite"),
    (osc.OscMessage("/mocap/frame", "idffffff", (1, float("inf")) + (1.0,) * 6), "non_finite"),
    (osc.OscMessage("/mocap/frame", "idffffff", (1, 0.0) + (1.0,) * 5 + (float("-inf"),)), "non_finite"),
])
def test_bad_frames_are_rejected_by_kind(message, reason):
    with pytest.raises(osc.OscRejected) as info:
        osc.FrameDecoder(["a", "b"]).decode(message)
    assert info.value.reason == reason


@pytest.mark.skipif(shutil.which("oscsend") is None, reason="liblo-tools (oscsend) is not installed")
def test_datagrams_from_liblo_oscsend():
    """liblo is an independent OSC implementation: what it sends must parse as what it was told to send."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5)
    port = sock.getsockname()[1]
    try:
        subprocess.run(["oscsend", "127.0.0.1", str(port), "/mocap/frame", "idfff", "42", "1.5", "1", "-2", "3.25"],
                       check=True, timeout=5)
        subprocess.run(["oscsend", "127.0.0.1", str(port), "/mocap/markers", "ss", "left", "right"],
                       check=True, timeout=5)
        [frame] = osc.parse_datagram(sock.recv(2048))
        [names] = osc.parse_datagram(sock.recv(2048))
    finally:
        sock.close()
    assert frame == osc.OscMessage("/mocap/frame", "idfff", (42, 1.5, 1.0, -2.0, 3.25))
    assert names == osc.OscMessage("/mocap/markers", "ss", ("left", "right"))


@pytest.mark.parametrize("time_tag", ["d", "f"])
def test_fast_frame_path_agrees_with_the_parser(time_tag):
    decoder = osc.FrameDecoder(["a", "b"])
    coords = [[1, 2, 3], [4, np.nan, 6]]
    builder = OscMessageBuilder("/mocap/frame")
    builder.add_arg(12, "i")
    builder.add_arg(0.75, time_tag)
    for value in np.asarray(coords, dtype=float).reshape(-1):
        builder.add_arg(float(value), "f")
    datagram = builder.build().dgram
    fast = decoder.decode_datagram(datagram)
    slow = decoder.decode(osc.parse_datagram(datagram)[0])
    assert (fast.number, fast.time) == (slow.number, slow.time) == (12, 0.75)
    np.testing.assert_array_equal(fast.positions, slow.positions)
    assert np.isnan(fast.positions[1]).all()


def test_fast_frame_path_leaves_everything_else_to_the_parser():
    decoder = osc.FrameDecoder(["a", "b"])
    whole = frame_message(1, 0.0, np.ones((2, 3)))
    datagram = osc.encode_message(whole.address, whole.types, whole.args)
    assert decoder.decode_datagram(datagram) is not None
    assert decoder.decode_datagram(osc.encode_bundle([datagram])) is None         # bundled
    assert decoder.decode_datagram(datagram[:-4]) is None                         # cut short
    assert decoder.decode_datagram(osc.encode_message("/mocap/frame", "idfff", [1, 0.0, 1, 2, 3])) is None
    assert decoder.decode_datagram(FRAME_7) is None                               # one marker, not two
    with pytest.raises(osc.OscRejected) as info:
        decoder.decode_datagram(osc.encode_message("/mocap/frame", "id" + "f" * 6, [1, math.inf] + [0.0] * 6))
    assert info.value.reason == "non_finite"
    with pytest.raises(osc.OscRejected) as info:
        decoder.decode_datagram(osc.encode_message("/mocap/frame", "id" + "f" * 6, [1, 0.0] + [math.inf] * 6))
    assert info.value.reason == "non_finite"
    decoder.declare(osc.OscMessage("/mocap/markers", "s", ("b",)))               # now one marker per frame
    frame = decoder.decode_datagram(osc.encode_message("/mocap/frame", "idfff", [2, 0.1, 7, 8, 9]))
    assert np.isnan(frame.positions[0]).all() and (frame.positions[1] == [7, 8, 9]).all()


def test_a_string_holding_a_nul_is_refused_not_sent_cut():
    # OSC ends a string at its first NUL: "jaw\0Open" would reach a receiver as "jaw" and the rest as garbage.
    with pytest.raises(UsageError, match="NUL"):
        osc.encode_message("/streamer/markers/names", "ss", ["Jaw", "jaw\x00Open"])
    with pytest.raises(UsageError, match="NUL"):
        osc.encode_message("/a\x00b", "i", [1])
