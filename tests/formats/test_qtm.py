"""QTM RT codec: packets written out byte by byte from Qualisys' RT protocol documentation, qtm-rt's own packet
parser as the independent peer, and hostile streams."""

import struct

import numpy as np
import pytest

import qtm_rt.packet as qtm_packet

from streamer.errors import CapturePacketError  # noqa: E402
from streamer.formats import qtm  # noqa: E402

# Frame 7 at 1 000 000 us: one 3D component of two markers, (1, 2, 3) mm and one not seen (NaN).
FRAME_7 = (
    b"\x40\x00\x00\x00" b"\x03\x00\x00\x00"           # packet size 64, type 3 (data)
    b"\x40\x42\x0f\x00\x00\x00\x00\x00"               # int64 timestamp 1 000 000 us
    b"\x07\x00\x00\x00" b"\x01\x00\x00\x00"           # frame 7, one component
    b"\x28\x00\x00\x00" b"\x01\x00\x00\x00"           # component size 40, type 1 (3D)
    b"\x02\x00\x00\x00" b"\x00\x00" b"\x00\x00"       # 2 markers, drop rate 0, out of sync 0
    b"\x00\x00\x80\x3f" b"\x00\x00\x00\x40" b"\x00\x00\x40\x40"   # 1.0, 2.0, 3.0
    b"\x00\x00\xc0\x7f" b"\x00\x00\xc0\x7f" b"\x00\x00\xc0\x7f"   # NaN, NaN, NaN
)


def test_literal_data_packet():
    [(kind, payload)] = qtm.PacketSplitter().feed(FRAME_7)
    assert kind == qtm.PACKET_DATA
    frame = qtm.decode_data(payload)
    assert (frame.number, frame.timestamp_us) == (7, 1_000_000)
    np.testing.assert_array_equal(frame.positions[0], [1, 2, 3])
    assert np.isnan(frame.positions[1]).all() and frame.residuals is None


def test_encode_matches_literal():
    assert qtm.encode_data(7, 1_000_000, [[1, 2, 3], [np.nan] * 3]) == FRAME_7


def test_literal_text_packets():
    assert qtm.encode_command("Version 1.25") == b"\x15\x00\x00\x00\x01\x00\x00\x00Version 1.25\x00"
    assert qtm.encode_event(qtm.EVENT_CAPTURE_STARTED) == b"\x09\x00\x00\x00\x06\x00\x00\x00\x03"
    assert qtm.encode_packet(qtm.PACKET_NO_MORE_DATA) == b"\x08\x00\x00\x00\x04\x00\x00\x00"
    assert qtm.decode_text(b"Version set to 1.25\x00") == "Version set to 1.25"


@pytest.mark.parametrize("with_residuals", [False, True])
def test_encoded_frames_read_by_qtm_rt(with_residuals):
    rng = np.random.default_rng(3)
    positions = rng.normal(0, 100, (41, 3))
    positions[5] = np.nan
    residuals = rng.uniform(0, 1, 41) if with_residuals else None
    data = qtm.encode_data(1234, 5_000_000, positions, residuals)
    packet = qtm_packet.QRTPacket(data[8:])
    assert (packet.framenumber, packet.timestamp) == (1234, 5_000_000)
    if with_residuals:
        info, markers = packet.get_3d_markers_residual()
        np.testing.assert_array_equal([m.residual for m in markers], residuals.astype(np.float32))
    else:
        info, markers = packet.get_3d_markers()
    assert info.marker_count == 41
    theirs = np.array([[m.x, m.y, m.z] for m in markers])
    np.testing.assert_array_equal(theirs, positions.astype(np.float32))
    ours = qtm.decode_data(data[8:])
    np.testing.assert_array_equal(ours.positions, theirs)
    if with_residuals:
        np.testing.assert_array_equal(ours.residuals, residuals.astype(np.float32))


def test_other_components_are_skipped():
    analog = struct.pack("<II", 8 + 4, 3) + struct.pack("<i", 0)  # analog component, 0 devices
    marker = struct.pack("<IHH", 1, 0, 0) + struct.pack("<3f", 4, 5, 6)
    component = struct.pack("<II", 8 + len(marker), 1) + marker
    payload = struct.pack("<qII", 10, 3, 2) + analog + component
    frame = qtm.decode_data(payload)
    assert frame.skipped == (3,) and frame.positions.tolist() == [[4, 5, 6]]


def test_3d_parameters_round_trip_and_literal():
    labels = ("Alice_ForeHead_M", "Alice_Chin", "Bob <x> & y")
    text = qtm.encode_3d_parameters(labels)
    assert qtm.parse_3d_parameters(text) == qtm.Parameters3D(labels, "+Z")
    literal = ("<QTM_Parameters_Ver_1.25><The_3D><AxisUpwards>+Y</AxisUpwards><Labels>2</Labels>"
               "<Label><Name>Nose</Name><RGBColor>255</RGBColor></Label>"
               "<Label><Name>Chin</Name><RGBColor>255</RGBColor></Label></The_3D></QTM_Parameters_Ver_1.25>")
    assert qtm.parse_3d_parameters(literal.encode() + b"\0") == qtm.Parameters3D(("Nose", "Chin"), "+Y")


@pytest.mark.parametrize("text", ["<QTM_Parameters_Ver_1.25><The_3D><Labels>3</Labels><Label><Name>a</Name>"
                                  "</Label></The_3D></QTM_Parameters_Ver_1.25>",
                                  "<QTM_Parameters_Ver_1.25></QTM_Parameters_Ver_1.25>",
                                  "<not xml", "<The_3D><Label><Name></Name></Label></The_3D>"])
def test_bad_3d_parameters(text):
    with pytest.raises(CapturePacketError) as info:
        qtm.parse_3d_parameters(text)
    assert info.value.reason == "bad_value"


def test_splitter_any_chunking():
    stream = qtm.encode_command(qtm.GREETING) + FRAME_7 + qtm.encode_text(qtm.PACKET_XML, "<a/>") + FRAME_7
    rng = np.random.default_rng(5)
    for _ in range(50):
        splitter = qtm.PacketSplitter()
        cuts = sorted(rng.choice(np.arange(1, len(stream)), size=6, replace=False))
        got = []
        for a, b in zip([0, *cuts], [*cuts, len(stream)]):
            got += splitter.feed(stream[a:b])
        assert [kind for kind, _ in got] == [1, 3, 2, 3] and splitter.pending == 0


def test_every_truncation_of_a_data_payload():
    payload = FRAME_7[8:]
    for cut in range(len(payload)):
        with pytest.raises(CapturePacketError) as info:
            qtm.decode_data(payload[:cut])
        assert info.value.reason in ("truncated", "oversized")
    with pytest.raises(CapturePacketError) as info:
        qtm.decode_data(payload + b"\0")
    assert info.value.reason == "oversized"


def test_bad_headers():
    for data, reason in [(struct.pack("<II", 12, 99) + b"abcd", "unknown_id"),
                         (struct.pack("<II", 4, 3), "truncated"),
                         (struct.pack("<II", qtm.MAX_PACKET + 1, 3), "oversized")]:
        with pytest.raises(CapturePacketError) as info:
            qtm.PacketSplitter().feed(data)
        assert info.value.reason == reason


def test_random_bit_flips_never_crash():
    rng = np.random.default_rng(8)
    payload = qtm.encode_data(9, 1, rng.normal(size=(41, 3)), rng.uniform(size=41))[8:]
    for _ in range(3000):
        flipped = bytearray(payload)
        bit = int(rng.integers(0, 8 * len(payload)))
        flipped[bit // 8] ^= 1 << (bit % 8)
        try:
            frame = qtm.decode_data(bytes(flipped))
        except CapturePacketError:
            continue
        assert frame.positions is None or frame.positions.shape[1] == 3
        assert frame.positions is None or not np.isinf(frame.positions).any()  # non-finite is missing


def test_a_label_count_in_other_digits_is_not_a_count():
    """Review 2026-12-25: "²" passes str.isdigit() and int() refuses it: the ValueError ended the QTM source."""
    xml = ("<QTM_Parameters_Ver_1.25><The_3D><Labels>\u00b2</Labels><Label><Name>a</Name></Label></The_3D>"
           "</QTM_Parameters_Ver_1.25>")
    assert qtm.parse_3d_parameters(xml).labels == ("a",)
