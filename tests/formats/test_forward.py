"""The front-to-worker channel's codec (serve --workers): literal bytes for the record header, round trips for the
frames, several records in one message, and a clear refusal for whatever does not decode."""

import numpy as np
import pytest

from streamer.core.frames import CaptureFrame, SubjectMarkers
from streamer.errors import ChannelError
from streamer.formats import forward


def test_an_osc_datagram_from_ipv4_is_its_bytes_after_a_36_byte_header():
    record = forward.encode_osc(b"/mocap/alice/frame\x00\x00", ("10.0.0.5", 0x1234), 0x0102030405060708)
    assert record == (b"\x01"                                # kind: an OSC datagram
                      b"\x04"                                # IPv4
                      b"\x34\x12"                            # port 0x1234, little-endian
                      b"\x14\x00\x00\x00"                    # 20 bytes of payload
                      b"\x08\x07\x06\x05\x04\x03\x02\x01"    # arrival ns
                      b"\x0a\x00\x00\x05" + bytes(12) +      # 10.0.0.5
                      b"\x00\x00\x00\x00"                    # scope id
                      b"/mocap/alice/frame\x00\x00")
    assert forward.decode(record) == [("osc", b"/mocap/alice/frame\x00\x00", ("10.0.0.5", 0x1234),
                                       0x0102030405060708)]


def test_an_ipv6_sender_keeps_its_address_port_and_scope():
    record = forward.encode_osc(b"x", ("fe80::1", 9000, 0, 3), 5)
    assert record[:8] == b"\x01\x06\x28\x23\x01\x00\x00\x00"
    assert record[16:36] == b"\xfe\x80" + bytes(13) + b"\x01" + b"\x03\x00\x00\x00"
    assert forward.decode(record) == [("osc", b"x", ("fe80::1", 9000, 0, 3), 5)]


def test_a_capture_frame_keeps_every_subject_name_and_position_bit_for_bit():
    positions = np.array([[1.0, -2.5, np.nan], [1e-300, 3.0, 4.0]])
    frame = CaptureFrame(77, 1.25, {"Alice": SubjectMarkers(("Jaw", "Brow_L"), positions),
                                    "Bob": SubjectMarkers((), np.zeros((0, 3)))})
    [(kind, decoded, peer, arrival)] = forward.decode(forward.encode_capture(frame, 99))
    assert (kind, peer, arrival, decoded.number, decoded.time) == ("capture", None, 99, 77, 1.25)
    assert list(decoded.subjects) == ["Alice", "Bob"]
    assert decoded.subjects["Alice"].names == ("Jaw", "Brow_L")
    np.testing.assert_array_equal(decoded.subjects["Alice"].positions, positions)
    assert decoded.subjects["Bob"].positions.shape == (0, 3)


def test_the_capture_layout_is_as_documented():
    frame = CaptureFrame(1, 0.5, {"A": SubjectMarkers(("m",), np.array([[1.0, 2.0, 3.0]]))})
    record = forward.encode_capture(frame, 0)
    body = (b"\x01" + bytes(7) + np.float64(0.5).tobytes() + b"\x01\x00"    # number, time, 1 subject
            b"\x01\x00A" b"\x01\x00" b"\x01\x00m" + np.array([1.0, 2.0, 3.0]).tobytes())
    assert record == b"\x02\x00\x00\x00" + len(body).to_bytes(4, "little") + bytes(28) + body


def test_records_are_packed_in_order_into_messages_of_bounded_size():
    records = [forward.encode_osc(bytes([k]) * 10_000, ("127.0.0.1", 9000 + k), k) for k in range(7)]
    messages = forward.pack(records)
    assert [count for _, count in messages] == [3, 3, 1]
    assert all(len(m) <= forward.PACK_BYTES for m, _ in messages)
    decoded = [r for m, _ in messages for r in forward.decode(m)]
    assert [(r[2][1], r[3], r[1][:1]) for r in decoded] == [(9000 + k, k, bytes([k])) for k in range(7)]


@pytest.mark.parametrize("message, problem", [
    (b"\x01\x04", "shorter than its 36-byte header"),
    (forward.HEADER.pack(9, 4, 1, 0, 0, bytes(16), 0), "unknown kind 9"),
    (forward.HEADER.pack(1, 7, 1, 0, 0, bytes(16), 0), "address family 7"),
    (forward.HEADER.pack(1, 4, 1, 5, 0, bytes(16), 0) + b"abc", "runs past the end of the message"),
    (forward.encode_capture(CaptureFrame(1, 0.0, {"A": SubjectMarkers(("m",), np.zeros((1, 3)))}), 0)[:-8],
     "runs past the end"),
    (forward.HEADER.pack(2, 0, 0, 19, 0, bytes(16), 0) + forward.encode_capture(CaptureFrame(1, 0.0, {}), 0)[36:]
     + b"\x00", "1 bytes after its end"),
    (forward.HEADER.pack(2, 0, 0, 1, 0, bytes(16), 0) + b"\x01", "malformed"),
])
def test_a_message_that_does_not_decode_is_a_channel_error(message, problem):
    with pytest.raises(ChannelError, match=problem):
        forward.decode(message)


def test_senders_addresses_are_decoded_once_and_the_cache_stays_bounded():
    # Each record's sender comes from a cache keyed by the packed address: distinct ports stay distinct, a flood
    # of source ports cannot grow the cache past MAX_PEERS, and an unknown family is still refused.
    ports = range(1000, 1000 + forward.MAX_PEERS * 3)
    for port in ports:
        [(_, _, peer, _)] = forward.decode(forward.encode_osc(b"x", ("10.0.0.5", port), 1))
        assert peer == ("10.0.0.5", port)
        assert len(forward._peers) <= forward.MAX_PEERS
    [(_, _, peer, _)] = forward.decode(forward.encode_osc(b"x", ("10.0.0.6", 1000), 1))
    assert peer == ("10.0.0.6", 1000)
    record = bytearray(forward.encode_osc(b"x", ("10.0.0.5", 1000), 1))
    record[1] = 5                                     # address family 5: neither IPv4 nor IPv6
    with pytest.raises(ChannelError, match="address family 5"):
        forward.decode(bytes(record))
