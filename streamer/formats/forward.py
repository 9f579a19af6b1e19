"""The channel between the daemon's front and its workers (``serve --workers N``): what the front read, forwarded
with who sent it and when it arrived. Pure codec.

A message on the channel (one AF_UNIX datagram) is one or more records back to back (the front sends a worker
everything of one read of the input socket that is that worker's in one message: one wake-up of the worker, and
every performer of a capture tick in one batch). Each record is a fixed 36-byte little-endian header::

    offset  size  field
    0       1     kind: 1 = an OSC datagram as it came in, 2 = a capture-system frame (the worker's subjects only)
    1       1     the sender's address family: 4, 6, or 0 (none: a capture frame)
    2       2     the sender's UDP port
    4       4     the payload's length in bytes
    8       8     arrival: time.perf_counter_ns() when the front read it (CLOCK_MONOTONIC, one clock for every
                  process of the machine, so the worker's end-to-end latency runs from the front's read)
    16      16    the sender's address (IPv4 in the first 4 bytes, the rest zero)
    32      4     the sender's IPv6 scope id (0 for IPv4)

then the payload: for kind 1 the datagram's bytes unchanged; for kind 2 the frame::

    int64 number, float64 time, uint16 subjects, then per subject:
        uint16 length + UTF-8 name, uint16 markers, per marker uint16 length + UTF-8 name,
        markers x 3 float64 positions (the source's units and axes; NaN rows missing)

So the worker sees the real sender (its allow-from rules, its frame order and marker declarations are that
sender's) and the real arrival time. The channel is private to the daemon's own processes; a message that does
not decode is still refused with a :class:`~streamer.errors.ChannelError`, never a crash.
"""

from __future__ import annotations

import socket
import struct

import numpy as np

from streamer.core.frames import CaptureFrame, SubjectMarkers
from streamer.errors import ChannelError

KIND_OSC = 1
KIND_CAPTURE = 2

HEADER = struct.Struct("<BBHIQ16sI")
HEADER_SIZE = HEADER.size  # 36

#: The largest channel message: the front packs a worker's records into messages of about
#: :data:`PACK_BYTES` (one record may take it past that, up to a whole UDP datagram and its header).
PACK_BYTES = 32 * 1024
MAX_MESSAGE = PACK_BYTES + HEADER_SIZE + 65536

_FRAME = struct.Struct("<qdH")
_U16 = struct.Struct("<H")


def pack(records) -> list[tuple[bytes, int]]:
    """Records joined into as few channel messages as :data:`PACK_BYTES` allows, in order: ``(message, how many
    records it holds)`` each."""
    messages, current, size = [], [], 0
    for record in records:
        if current and size + len(record) > PACK_BYTES:
            messages.append((b"".join(current), len(current)))
            current, size = [], 0
        current.append(record)
        size += len(record)
    if current:
        messages.append((b"".join(current), len(current)))
    return messages


def encode_osc(data: bytes, peer, arrival_ns: int) -> bytes:
    """The record of an OSC datagram ``data`` from ``peer`` (``(host, port)`` or IPv6's ``(host, port, flow,
    scope)``)."""
    host, port = peer[0], peer[1]
    if ":" in host:
        family, packed = 6, socket.inet_pton(socket.AF_INET6, host.split("%", 1)[0])
        scope = peer[3] if len(peer) > 3 else 0
    else:
        family, packed, scope = 4, socket.inet_pton(socket.AF_INET, host), 0
    return HEADER.pack(KIND_OSC, family, port, len(data), arrival_ns, packed, scope) + data


def _name(text: str) -> bytes:
    raw = text.encode("utf-8")
    return _U16.pack(len(raw)) + raw


def encode_capture(frame: CaptureFrame, arrival_ns: int) -> bytes:
    """A capture frame (already cut to one worker's subjects)."""
    parts = [_FRAME.pack(int(frame.number), float(frame.time), len(frame.subjects))]
    for subject, markers in frame.subjects.items():
        names = tuple(markers.names)
        positions = np.ascontiguousarray(markers.positions, dtype="<f8").reshape(len(names), 3)
        parts.append(_name(subject))
        parts.append(_U16.pack(len(names)))
        parts.extend(_name(n) for n in names)
        parts.append(positions.tobytes())
    body = b"".join(parts)
    return HEADER.pack(KIND_CAPTURE, 0, 0, len(body), arrival_ns, bytes(16), 0) + body


def decode(message: bytes) -> list:
    """Every record of a channel message, in order: ``("osc", data, peer, arrival_ns)`` or ``("capture",
    CaptureFrame, None, arrival_ns)``; raises :class:`ChannelError` (then nothing of the message is used)."""
    records = []
    offset, total = 0, len(message)
    while offset < total:
        if total - offset < HEADER_SIZE:
            raise ChannelError(f"a channel record of {total - offset} bytes is shorter than its {HEADER_SIZE}-byte "
                               f"header")
        kind, family, port, length, arrival_ns, packed, scope = HEADER.unpack_from(message, offset)
        start = offset + HEADER_SIZE
        end = start + length
        if end > total:
            raise ChannelError(f"a channel record's payload of {length} bytes runs past the end of the message")
        if kind == KIND_OSC:
            key = (family, port, packed, scope)
            peer = _peers.get(key)
            if peer is None:
                peer = _peer(family, port, packed, scope)
                if len(_peers) >= MAX_PEERS:
                    _peers.clear()
                _peers[key] = peer
            records.append(("osc", message[start:end], peer, arrival_ns))
        elif kind == KIND_CAPTURE:
            records.append(("capture", _decode_capture(message[start:end]), None, arrival_ns))
        else:
            raise ChannelError(f"a channel record of unknown kind {kind}")
        offset = end
    return records


#: The senders' addresses decoded so far (a stream's records all carry the same few): a dict lookup instead of an
#: ``inet_ntop`` per record. Cleared when it reaches :data:`MAX_PEERS` (a flood of source ports).
MAX_PEERS = 256
_peers: dict = {}


def _peer(family: int, port: int, packed: bytes, scope: int) -> tuple:
    if family == 4:
        return (socket.inet_ntop(socket.AF_INET, packed[:4]), port)
    if family == 6:
        return (socket.inet_ntop(socket.AF_INET6, packed), port, 0, scope)
    raise ChannelError(f"an OSC datagram on the channel with address family {family}")


def _decode_capture(message: bytes) -> CaptureFrame:
    try:
        number, time, n_subjects = _FRAME.unpack_from(message, 0)
        offset = _FRAME.size
        subjects = {}

        def read_name():
            nonlocal offset
            (length,) = _U16.unpack_from(message, offset)
            end = offset + 2 + length
            if end > len(message):
                raise ChannelError("a name runs past the end of the capture frame")
            text = message[offset + 2:end].decode("utf-8")
            offset = end
            return text

        for _ in range(n_subjects):
            subject = read_name()
            (count,) = _U16.unpack_from(message, offset)
            offset += 2
            names = tuple(read_name() for _ in range(count))
            end = offset + count * 24
            if end > len(message):
                raise ChannelError(f"subject {subject!r}'s positions run past the end of the capture frame")
            positions = np.frombuffer(message, dtype="<f8", count=count * 3, offset=offset).reshape(count, 3)
            offset = end
            subjects[subject] = SubjectMarkers(names, positions.astype(np.float64))
    except (struct.error, UnicodeDecodeError) as exc:
        raise ChannelError(f"a capture frame on the channel is malformed: {exc}") from exc
    if offset != len(message):
        raise ChannelError(f"a capture frame on the channel has {len(message) - offset} bytes after its end")
    return CaptureFrame(number, time, subjects)
