"""OSC 1.0 layouts of the live stream: a small strict codec, pure (no sockets).

Input (what a mocap system sends to ``streamer serve``):

* ``/mocap/frame``: ``i`` frame number, ``d`` or ``f`` time in seconds, then ``3 x K`` ``f`` (x, y, z of each
  marker, NaN for a missing one; ``h`` or a whole ``f``/``d`` frame number and ``d`` coordinates are taken too), in
  the calibration's marker order, or in the order the sender declared last with
* ``/mocap/markers``: ``K`` ``s``, the sender's marker names. The daemon maps them to the calibration's by name;
  calibration markers the sender does not name are missing, names the calibration does not know are ignored.
* Control: ``/streamer/rate f``, ``/streamer/rate/REGION f``, ``/streamer/neutral i`` and more, decoded by
  :mod:`streamer.live.controls` (one vocabulary with the WebSocket's JSON).
* With several performers, each sends ``/mocap/NAME/frame`` and ``/mocap/NAME/markers`` (NAME: the performer's).

Bundles (nested too) are unpacked in order and their timetags are ignored: a frame is processed when it arrives.
A datagram may carry at most :data:`MAX_MESSAGES` messages (bundles nested at most :data:`MAX_BUNDLE_DEPTH` deep);
one with more is refused as a whole (reason ``too_many``).

Output: the layouts each ``--osc-out`` can take (``typed``, the default: ``/streamer/markers i d f...``; ``flat``;
``channels``) are written out byte by byte in :mod:`streamer.formats.osc_layouts`; VMC in
:mod:`streamer.formats.vmc`. This module holds what they share: message and bundle encoding, the names messages
(``/streamer/markers/names``, chunked as ``ADDRESS/chunk``: ``i`` first index, ``i`` total, then the chunk's
names), and the limits: no datagram is larger than :data:`MAX_DATAGRAM` (1472 bytes, the UDP payload of one
Ethernet frame).

Every rejection is an :class:`OscRejected` carrying one of the :data:`REJECT_REASONS`, so the daemon can count and
log by kind.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from streamer.core.take import duplicate_names
# (OscRejected is raised here and is part of this codec's interface)
from streamer.errors import OscRejected, UsageError  # noqa: F401

#: Largest datagram the daemon sends: 1500-byte Ethernet MTU minus 20 (IPv4) and 8 (UDP) header bytes.
MAX_DATAGRAM = 1472
#: The same over IPv6, whose header is 20 bytes longer (1500 - 40 - 8): a larger datagram goes out in fragments,
#: which one lost piece loses whole.
MAX_DATAGRAM_IPV6 = 1452

#: Nesting limit for bundles in bundles (a hostile datagram must not recurse without end).
MAX_BUNDLE_DEPTH = 8

#: Most messages one datagram may carry (in bundles): more is refused as a whole, so a datagram of thousands of
#: tiny messages cannot hold the loop (a frame is one message; a sender bundling a few frames stays far below).
MAX_MESSAGES = 256

#: OSC timetag 1: "immediately".
TIMETAG_IMMEDIATE = 1

BUNDLE_TAG = b"#bundle\x00"

FRAME_ADDRESS = "/mocap/frame"
MARKERS_ADDRESS = "/mocap/markers"
RATE_ADDRESS = "/streamer/rate"
NEUTRAL_ADDRESS = "/streamer/neutral"

OUT_MARKERS = "/streamer/markers"
OUT_MUSCLES = "/streamer/muscles"
OUT_MARKER_NAMES = "/streamer/markers/names"
OUT_MUSCLE_NAMES = "/streamer/muscles/names"
CHUNK_SUFFIX = "/chunk"


#: Why an incoming message was refused.
REJECT_REASONS = (
    "malformed",        # not a valid OSC packet (truncated, bad padding, unknown type tag, bad bundle)
    "unknown_address",  # an address the daemon does not serve
    "bad_types",        # right address, wrong argument types
    "bad_count",        # right address and types, wrong number of arguments
    "non_finite",       # Inf in a coordinate, NaN or Inf in a time or control value
    "bad_value",        # a finite value out of range (negative frame count, duplicate marker names, ...)
    "unknown_markers",  # /mocap/markers names none of the calibration's markers
    "too_many",         # a datagram of more than MAX_MESSAGES messages
)


@dataclass(frozen=True)
class OscMessage:
    """One decoded OSC message: ``types`` is the type tag string without its leading comma."""

    address: str
    types: str
    args: tuple


# --------------------------------------------------------------------------------------------------- decoding


def _read_string(data: bytes, offset: int, end: int) -> tuple[str, int]:
    """The string at ``data[offset:]`` that ends before ``end``, and the offset after its padding."""
    terminator = data.find(b"\x00", offset, end)
    if terminator < 0:
        raise OscRejected("malformed", f"unterminated string at byte {offset}")
    stop = (terminator + 4) & ~3  # the terminator plus padding to a multiple of 4
    if stop > end:
        raise OscRejected("malformed", f"string at byte {offset} runs past the end")
    try:
        text = data[offset:terminator].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise OscRejected("malformed", f"string at byte {offset} is not UTF-8") from exc
    return text, stop


_FIXED = {"i": (">i", 4), "f": (">f", 4), "d": (">d", 8), "h": (">q", 8), "t": (">Q", 8), "c": (">I", 4),
          "r": (">I", 4), "m": (">I", 4)}
_NO_DATA = {"T": True, "F": False, "N": None, "I": math.inf}


def parse_message(data: bytes, offset: int = 0, end: int | None = None) -> OscMessage:
    """Decode one OSC message from ``data[offset:end]``; raises :class:`OscRejected` ("malformed").

    Reads ``data`` in place by offsets (a bundle element is never copied out of its datagram); every read is checked
    against ``end`` before it is made.
    """
    end = len(data) if end is None else end
    if offset >= end or data[offset:offset + 1] != b"/":
        raise OscRejected("malformed", "an OSC message must start with '/'")
    address, pos = _read_string(data, offset, end)
    if pos >= end:  # OSC 1.0 allows a missing type tag string; treat it as "no arguments"
        return OscMessage(address, "", ())
    if data[pos:pos + 1] != b",":
        raise OscRejected("malformed", "type tag string must start with ','", address)
    tags, pos = _read_string(data, pos, end)
    types = tags[1:]
    args = []
    i, n = 0, len(types)
    try:
        while i < n:
            tag = types[i]
            if tag == "f":  # runs of floats are the bulk of every frame: decode them in one call
                rest = types[i:]
                count = len(rest) - len(rest.lstrip("f"))
                if pos + 4 * count > end:
                    raise OscRejected("malformed", "arguments run past the end of the message", address)
                args.extend(struct.unpack_from(f">{count}f", data, pos))
                pos += 4 * count
                i += count
                continue
            if tag in _FIXED:
                fmt, size = _FIXED[tag]
                if pos + size > end:
                    raise OscRejected("malformed", "arguments run past the end of the message", address)
                args.append(struct.unpack_from(fmt, data, pos)[0])
                pos += size
            elif tag == "s" or tag == "S":
                text, pos = _read_string(data, pos, end)
                args.append(text)
            elif tag == "b":
                if pos + 4 > end:
                    raise OscRejected("malformed", "blob runs past the end", address)
                (size,) = struct.unpack_from(">i", data, pos)
                if size < 0 or pos + 4 + size > end:
                    raise OscRejected("malformed", "blob runs past the end", address)
                args.append(bytes(data[pos + 4:pos + 4 + size]))
                pos += 4 + ((size + 3) & ~3)
            elif tag in _NO_DATA:
                args.append(_NO_DATA[tag])
            else:
                raise OscRejected("malformed", f"unsupported type tag {tag!r}", address)
            i += 1
    except struct.error as exc:
        raise OscRejected("malformed", "arguments run past the end of the datagram", address) from exc
    if pos > end:
        raise OscRejected("malformed", "arguments run past the end of the datagram", address)
    return OscMessage(address, types, tuple(args))


def parse_datagram(data: bytes) -> list[OscMessage]:
    """All messages of one datagram, bundles unpacked in order (timetags ignored).

    Raises :class:`OscRejected` ("malformed") if any part of it is invalid, ("too_many") if it holds more than
    :data:`MAX_MESSAGES` messages; then nothing of it is used.
    """
    messages: list[OscMessage] = []
    _parse_packet(bytes(data), 0, len(data), 0, messages)
    return messages


def _parse_packet(data: bytes, start: int, end: int, depth: int, out: list) -> None:
    if data.startswith(BUNDLE_TAG, start):
        if depth >= MAX_BUNDLE_DEPTH:
            raise OscRejected("malformed", f"bundles nested deeper than {MAX_BUNDLE_DEPTH}")
        pos = start + 16  # tag and timetag
        if pos > end:
            raise OscRejected("malformed", "bundle shorter than its header")
        while pos < end:
            if pos + 4 > end:
                raise OscRejected("malformed", "bundle element size runs past the end")
            (size,) = struct.unpack_from(">i", data, pos)
            pos += 4
            if size <= 0 or size % 4 or pos + size > end:
                raise OscRejected("malformed", f"bad bundle element size {size}")
            _parse_packet(data, pos, pos + size, depth + 1, out)
            pos += size
    else:
        if len(out) >= MAX_MESSAGES:
            raise OscRejected("too_many", f"more than {MAX_MESSAGES} messages in one datagram")
        out.append(parse_message(data, start, end))


# --------------------------------------------------------------------------------------------------- encoding


def _pad_string(text: str) -> bytes:
    if "\x00" in text:
        # OSC ends a string at its first NUL: the rest would be read as the next arguments (garbage values).
        raise UsageError(f"OSC cannot carry a string holding a NUL character: {text!r}")
    raw = text.encode("utf-8") + b"\x00"
    return raw + b"\x00" * (-len(raw) % 4)


def encode_message(address: str, types: str, args) -> bytes:
    """Encode one OSC message. ``types`` has no leading comma; supports every tag the decoder reads: i f d h t c r
    m s S b T F N I."""
    parts = [_pad_string(address), _pad_string("," + types)]
    it = iter(args)
    for tag in types:
        if tag in _NO_DATA:
            continue
        value = next(it)
        if tag in _FIXED:
            parts.append(struct.pack(_FIXED[tag][0], value))
        elif tag == "s" or tag == "S":      # a string, or a symbol (the same bytes)
            parts.append(_pad_string(value))
        elif tag == "b":
            value = bytes(value)
            parts.append(struct.pack(">i", len(value)) + value + b"\x00" * (-len(value) % 4))
        else:
            raise ValueError(f"unsupported type tag {tag!r}")
    return b"".join(parts)


def encode_bundle(elements, timetag: int = TIMETAG_IMMEDIATE) -> bytes:
    """An OSC bundle of already encoded messages (or bundles)."""
    parts = [BUNDLE_TAG, struct.pack(">Q", timetag)]
    for element in elements:
        parts.append(struct.pack(">i", len(element)))
        parts.append(element)
    return b"".join(parts)


def message_header(address: str, types: str) -> bytes:
    """The address and type tag string of a message: append the packed arguments to get the whole message."""
    return _pad_string(address) + _pad_string("," + types)




def _header_size(address: str, n_tags: int) -> int:
    """Bytes of an address and a type tag string of ``n_tags`` tags (plus the comma)."""
    return len(_pad_string(address)) + ((n_tags + 1 + 4) & ~3)


def encode_names(address: str, names, max_datagram: int = MAX_DATAGRAM) -> list[bytes]:
    """Datagrams announcing ``names`` on ``address`` (whole, or as ``ADDRESS/chunk`` messages if too big)."""
    names = list(names)
    whole = encode_message(address, "s" * len(names), names)
    if len(whole) <= max_datagram:
        return [whole]
    chunk_address = address + CHUNK_SUFFIX
    out, first = [], 0
    while first < len(names):
        count = 1
        datagram = encode_message(chunk_address, "ii" + "s", [first, len(names), names[first]])
        if len(datagram) > max_datagram:
            raise ValueError(f"{address}: name {names[first]!r} does not fit in {max_datagram} bytes")
        while first + count < len(names):
            trial = encode_message(chunk_address, "ii" + "s" * (count + 1),
                                   [first, len(names), *names[first:first + count + 1]])
            if len(trial) > max_datagram:
                break
            datagram, count = trial, count + 1
        out.append(datagram)
        first += count
    return out


# ------------------------------------------------------------------------------------- input frames, control


@dataclass(frozen=True)
class DecodedFrame:
    """A ``/mocap/frame`` mapped to the calibration's marker order.

    Attributes:
        number: frame number; time: seconds.
        positions: (K, 3) float64, NaN rows for missing markers (a marker with any NaN coordinate is missing).
    """

    number: int
    time: float
    positions: np.ndarray


class FrameDecoder:
    """Turns ``/mocap/frame`` and ``/mocap/markers`` messages into frames in the calibration's marker order.

    Holds the sender's declared marker order, nothing else. A rejected message leaves it unchanged.

    Args:
        markers: the calibration's K marker names.
        address: the frame address it decodes (``/mocap/frame``, or ``/mocap/NAME/frame`` for one performer of
            several).
    """

    def __init__(self, markers, address: str = FRAME_ADDRESS):
        self.markers = tuple(markers)
        self.address = address
        self._index = {name: i for i, name in enumerate(self.markers)}
        self.sender_markers: tuple[str, ...] | None = None
        self._n_floats = 3 * len(self.markers)
        self._src = self._dst = None  # index maps when the sender's order differs from the calibration's
        self._fast = None  # byte layouts of the fast path, for the current marker count

    def _fast_layouts(self, n_floats: int) -> dict:
        """{total length: (prefix bytes, number and time struct, offset of the coordinates)} of a plain
        /mocap/frame for ``n_floats`` coordinates (a ``d`` time and an ``f`` time give different lengths)."""
        layouts = {}
        for time_tag in ("d", "f"):
            head = message_header(self.address, "i" + time_tag + "f" * n_floats)
            stamp = struct.Struct(">i" + time_tag)
            layouts[len(head) + stamp.size + 4 * n_floats] = (head, stamp, len(head) + stamp.size)
        return layouts

    def decode_datagram(self, data: bytes) -> DecodedFrame | None:
        """Fast path for a datagram that is exactly one well-formed ``/mocap/frame`` of the expected size: the
        frame, or None when the datagram is anything else (then parse it with :func:`parse_datagram` and
        :meth:`decode`, which accept or reject it by the same rules). Raises :class:`OscRejected` for a bad time or
        an infinite coordinate."""
        fast = self._fast
        if fast is None:
            fast = self._fast = self._fast_layouts(self._n_floats)
        layout = fast.get(len(data))
        if layout is None:
            return None
        head, stamp, at = layout
        if not data.startswith(head):
            return None
        number, time = stamp.unpack_from(data, len(head))
        if not math.isfinite(time):
            raise OscRejected("non_finite", f"frame {number}: time is {time}", self.address)
        coords = np.frombuffer(data, dtype=">f4", count=self._n_floats, offset=at).astype(np.float64)
        return self._finish(number, time, coords.reshape(-1, 3))

    def declare(self, message: OscMessage) -> tuple[str, ...]:
        """Apply a ``/mocap/markers`` message; returns the calibration markers the sender does not send."""
        if message.types.strip("s") or not message.types:
            raise OscRejected("bad_types", f"expected K strings, got ',{message.types}'", message.address)
        names = tuple(message.args)
        dup = duplicate_names(names)
        if dup:
            raise OscRejected("bad_value", f"duplicate marker names: {', '.join(dup)}", message.address)
        pairs = [(s, self._index[n]) for s, n in enumerate(names) if n in self._index]
        if not pairs:
            raise OscRejected("unknown_markers", f"none of the {len(names)} declared markers is in the calibration "
                              f"(it has {', '.join(self.markers[:4])}, ...)", message.address)
        self.sender_markers = names
        self._n_floats = 3 * len(names)
        self._fast = None
        if names == self.markers:
            self._src = self._dst = None
        else:
            self._src = np.array([s for s, _ in pairs], dtype=np.intp)
            self._dst = np.array([d for _, d in pairs], dtype=np.intp)
        named = set(names)
        return tuple(m for m in self.markers if m not in named)

    def decode(self, message: OscMessage) -> DecodedFrame:
        """Decode one ``/mocap/frame``; raises :class:`OscRejected`. Besides the layout above it takes what other
        senders make of it: the frame number as ``h`` (int64) or as a whole ``f``/``d`` (a sender whose values
        are all floats, TouchDesigner's for one), and ``d`` coordinates."""
        types, address = message.types, message.address
        if len(types) < 2 or types[0] not in "ihfd" or types[1] not in "df" or types[2:].strip("fd"):
            raise OscRejected("bad_types", f"expected ',i(d|f)f...' (or an h, f or d frame number, d coordinates),"
                                           f" got ',{types}'", address)
        n_floats = len(types) - 2
        if n_floats != self._n_floats:
            raise OscRejected("bad_count", f"expected {self._n_floats} coordinates "
                              f"({self._n_floats // 3} markers x 3), got {n_floats}", address)
        args = message.args
        number = args[0]
        if types[0] in "fd":
            if not math.isfinite(number):
                raise OscRejected("non_finite", f"frame number is {number}", address)
            if not -2**63 <= number < 2**63:
                raise OscRejected("bad_value", f"frame number {number} is out of range", address)
            if number != int(number):
                raise OscRejected("bad_value", f"frame number {number} is not a whole number", address)
        time = float(args[1])
        if not math.isfinite(time):
            raise OscRejected("non_finite", f"frame {args[0]}: time is {time}", address)
        return self._finish(int(number), time, np.array(args[2:], dtype=np.float64).reshape(-1, 3))

    def _finish(self, number: int, time: float, coords: np.ndarray) -> DecodedFrame:
        """Missing markers as whole rows, Inf refused, mapped to the calibration's order. ``coords`` is owned."""
        # The common case costs one reduction: the sum of float32-range values cannot overflow float64, so it is
        # finite exactly when every coordinate is (a NaN or an Inf makes it NaN or Inf).
        if not math.isfinite(coords.sum()):
            if np.isinf(coords).any():
                raise OscRejected("non_finite", f"frame {number}: infinite coordinate", self.address)
            coords[np.isnan(coords).any(axis=1)] = np.nan  # a marker is missing as a whole
        if self._src is not None:
            positions = np.full((len(self.markers), 3), np.nan)
            positions[self._dst] = coords[self._src]
        else:
            positions = coords
        return DecodedFrame(number, time, positions)
