"""The front-to-worker channel's codec (serve --workers): literal bytes for the header, round trips for the frames,
and a clear refusal for whatever does not decode."""

import numpy as np
import pytest

from streamer.core.frames import CaptureFrame, SubjectMarkers
from streamer.errors import ChannelError
from streamer.formats import forward


def test_an_osc_datagram_from_ipv4_is_its_bytes_after_a_32_byte_header():
    message = forward.encode_osc(b"/mocap/alice/frame\x00\x00", ("10.0.0.5", 0x1234), 0x0102030405060708)
    assert message == (b"\x01"            # kind: an OSC datagram
                       b"\x04"            # IPv4
                       b"\x34\x12"        # port 0x1234, little-endian
                       b"\x00\x00\x00\x00"  # scope id
                       b"\x08\x07\x06\x05\x04\x03\x02\x01"  # arrival ns
                       b"\x0a\x00\x00\x05" + bytes(12) +     # 10.0.0.5
                       b"/mocap/alice/frame\x00\x00")
    assert forward.decode(message) == ("osc", b"/mocap/alice/frame\x00\x00", ("10.0.0.5", 0x1234),
                                       0x0102030405060708)


def test_an_ipv6_sender_keeps_its_address_port_and_scope():
    message = forward.encode_osc(b"x", ("fe80::1", 9000, 0, 3), 5)
    assert message[:8] == b"\x01\x06\x28\x23\x03\x00\x00\x00"
    assert message[16:32] == b"\xfe\x80" + bytes(13) + b"\x01"
    assert forward.decode(message) == ("osc", b"x", ("fe80::1", 9000, 0, 3), 5)


def test_a_capture_frame_keeps_every_subject_name_and_position_bit_for_bit():
    positions = np.array([[1.0, -2.5, np.nan], [1e-300, 3.0, 4.0]])
    frame = CaptureFrame(77, 1.25, {"Alice": SubjectMarkers(("Jaw", "Brow_L"), positions),
                                    "Bob": SubjectMarkers((), np.zeros((0, 3)))})
    kind, decoded, peer, arrival = forward.decode(forward.encode_capture(frame, 99))
    assert (kind, peer, arrival, decoded.number, decoded.time) == ("capture", None, 99, 77, 1.25)
    assert list(decoded.subjects) == ["Alice", "Bob"]
    assert decoded.subjects["Alice"].names == ("Jaw", "Brow_L")
    np.testing.assert_array_equal(decoded.subjects["Alice"].positions, positions)
    assert decoded.subjects["Bob"].positions.shape == (0, 3)


def test_the_capture_layout_is_as_documented():
    frame = CaptureFrame(1, 0.5, {"A": SubjectMarkers(("m",), np.array([[1.0, 2.0, 3.0]]))})
    body = forward.encode_capture(frame, 0)[forward.HEADER_SIZE:]
    assert body == (b"\x01" + bytes(7) + np.float64(0.5).tobytes() + b"\x01\x00"   # number, time, 1 subject
                    b"\x01\x00A" b"\x01\x00" b"\x01\x00m" + np.array([1.0, 2.0, 3.0]).tobytes())


@pytest.mark.parametrize("message, problem", [
    (b"\x01\x04", "shorter than its 32-byte header"),
    (b"\x09" + bytes(31), "unknown kind 9"),
    (b"\x01\x07" + bytes(30), "address family 7"),
    (forward.encode_capture(CaptureFrame(1, 0.0, {"A": SubjectMarkers(("m",), np.zeros((1, 3)))}), 0)[:-8],
     "run past the end"),
    (forward.encode_capture(CaptureFrame(1, 0.0, {}), 0) + b"\x00", "1 bytes after its end"),
    (forward.HEADER.pack(2, 0, 0, 0, 0, bytes(16)) + b"\x01", "malformed"),
])
def test_a_message_that_does_not_decode_is_a_channel_error(message, problem):
    with pytest.raises(ChannelError, match=problem):
        forward.decode(message)
