"""OSC output layouts, chosen per destination, and the per-destination rate cap. Pure: bytes in, bytes out.

Every layout is a class built from ``(markers, channels, prefix, max_datagram)`` with the same three methods:
``markers(number, time, exaggerated (K, 3)) -> list[bytes]``, ``muscles(number, time, contractions (C,)) ->
list[bytes]`` and ``names() -> list[bytes]``. Each returned ``bytes`` is one UDP datagram of at most
``max_datagram`` bytes (default :data:`MAX_DATAGRAM`, 1472: the UDP payload of one Ethernet frame).

``PREFIX`` below is the layout's address prefix, ``/streamer`` by default; a performer of several gets their own
(``/streamer/NAME``), so their addresses are ``/streamer/NAME/markers``, ``/streamer/NAME/muscles/jaw``, ...

OSC byte rules used throughout (OSC 1.0): big-endian; a string is its UTF-8 bytes, a NUL, then NULs up to a multiple
of 4 bytes; a message is the address string, the type tag string (``,`` then one letter per argument), then the
arguments (``i`` int32, ``f`` float32, ``d`` float64, ``s`` string); a bundle is ``#bundle\\0``, an 8-byte timetag
(1 = "immediately", the only one sent here), then per element an int32 byte count and the element.

**A missing marker** (NaN in the input) is sent as three float32 quiet NaNs (``7f c0 00 00`` each) in every layout:
OSC carries IEEE 754 floats, NaN included, so a receiver sees "no value" rather than a made-up position.

``typed`` (:class:`TypedLayout`, today's layout, the default): one message per frame, never a bundle.

* ``PREFIX/markers``: ``i`` frame number, ``d`` time (s), ``3 x K`` ``f`` (x, y, z of each marker, in the
  calibration's marker order and units). Bytes for ``/streamer``, K = 41: 20 (address) + 128 (``,id`` and 123
  ``f``, NUL, padding) + 4 + 8 + 492 = 652.
* ``PREFIX/muscles``: ``i`` frame, ``d`` time, one ``f`` per channel, in the rig's channel order.
* Too big for one datagram: consecutive ``PREFIX/markers/chunk`` (or ``.../muscles/chunk``) messages, one
  datagram each: ``i`` frame, ``d`` time, ``i`` index of the chunk's first element, ``i`` total elements, then the
  chunk's values (3 ``f`` per marker, 1 per channel). A frame is whole when ``total`` elements have come.
* :meth:`names`: ``PREFIX/markers/names`` ``s`` x K and ``PREFIX/muscles/names`` ``s`` x C (as
  ``.../names/chunk``: ``i`` first, ``i`` total, then the chunk's names, when too big). With the default prefix
  this is the daemon's output as it has always been.

``flat`` (:class:`FlatLayout`): the typed layout with the time as ``f`` (float32 seconds), so every frame message
holds only ``i`` and ``f`` arguments, which is all Unity's OscJack, extOSC, TouchDesigner and Max read (OscJack stops
at the first other tag: a ``d`` hides every value after it).

* ``PREFIX/markers``: ``i`` frame, ``f`` time, ``3 x K`` ``f``. Bytes for ``/streamer``, K = 41: 20 + 128
  (``,if`` and 123 ``f``) + 4 + 4 + 492 = 648.
* ``PREFIX/muscles``: ``i`` frame, ``f`` time, ``C`` ``f``.
* chunks: ``PREFIX/markers/chunk`` ``i`` frame, ``f`` time, ``i`` first, ``i`` total, values (as ``typed``).
* :meth:`names`: as ``typed`` (strings; a CHOP reads names with an OSC In DAT).

A float32 time keeps 1 ms up to 2^14 s (4.5 hours) of the sender's clock and 0.25 ms up to an hour.

``channels`` (:class:`ChannelsLayout`): one address per value group, so a CHOP-style receiver gets one named
channel per value; the messages of a frame are packed in order into as few bundles (timetag 1) of at most
``max_datagram`` bytes as they fit in, each bundle opening with the frame message:

* ``PREFIX/frame``: ``i`` frame number, ``f`` time (first in every bundle, so each datagram says which frame
  it belongs to);
* ``PREFIX/markers/NAME``: ``f`` x, ``f`` y, ``f`` z, one message per marker (NaN x 3 when missing);
* ``PREFIX/muscles/NAME``: ``f`` contraction, one message per channel.

  E.g. ``/streamer/muscles/jaw`` at 0.25: ``2f 73 74 72 65 61 6d 65 72 2f 6d 75 73 63 6c 65 73 2f 6a 61 77 00 00 00``
  (``/streamer/muscles/jaw``, NUL, 2 padding), ``2c 66 00 00`` (``,f``), ``3e 80 00 00`` (0.25).

  A name is used in an address as it is, except the characters OSC reserves in addresses (space ``# * , / ? [ ]
  { }``), which become ``_``; two names that would then clash are refused, and so are the names ``names`` and
  ``chunk`` (those addresses carry the name announcements). :meth:`names` sends the names
  as the typed layout does.

The rate cap (:class:`RateCap`) decides per destination which frames go out; it is independent of the layout.
"""

from __future__ import annotations

import math
import re
import struct

import numpy as np

from streamer.errors import UsageError
from streamer.formats.osc import (
    CHUNK_SUFFIX,
    MAX_DATAGRAM,
    TIMETAG_IMMEDIATE,
    encode_names,
    message_header,
)

#: The default address prefix (one performer).
DEFAULT_PREFIX = "/streamer"

#: Characters OSC 1.0 does not allow in an address part.
_RESERVED = re.compile(r"[ #*,/?\[\]{}\x00-\x1f\x7f]")

_BUNDLE_HEAD = b"#bundle\x00" + struct.pack(">Q", TIMETAG_IMMEDIATE)


def check_prefix(prefix: str) -> str:
    """``prefix`` if it is a valid address prefix (``/a`` or ``/a/b``...), else :class:`UsageError`."""
    if not isinstance(prefix, str) or not prefix.startswith("/") or prefix.endswith("/") or "//" in prefix:
        raise UsageError(f"OSC address prefix must look like /streamer or /streamer/NAME, got {prefix!r}")
    for part in prefix[1:].split("/"):
        if _RESERVED.search(part):
            raise UsageError(f"OSC address prefix {prefix!r} has a character OSC reserves (space # * , ? [ ] {{ }})")
    return prefix


def performer_prefix(name: str | None, base: str = DEFAULT_PREFIX) -> str:
    """``/streamer`` for the only performer (``name`` None), ``/streamer/NAME`` for one of several."""
    if name is None or name == "":
        return check_prefix(base)
    return check_prefix(f"{base}/{address_part(name)}")


def address_part(name: str) -> str:
    """``name`` made usable as one part of an OSC address (reserved characters become ``_``)."""
    part = _RESERVED.sub("_", str(name))
    if not part:
        raise UsageError("an empty name cannot be an OSC address part")
    return part


def int32(number) -> int:
    """A frame number as OSC's ``i`` carries it: wrapped into int32 (a source counting past 2^31 wraps, as it
    would on the wire, rather than failing the frame)."""
    return (int(number) + 2**31) % 2**32 - 2**31


_FLOAT32_MAX = 3.4028234663852886e38


def float32(value: float) -> float:
    """A time for an ``f`` argument: beyond float32's range it becomes +-inf (``struct`` would refuse it)."""
    value = float(value)
    if abs(value) > _FLOAT32_MAX and math.isfinite(value):
        return math.copysign(math.inf, value)
    return value


def _check_max_datagram(max_datagram: int) -> int:
    if isinstance(max_datagram, bool) or not isinstance(max_datagram, int) or max_datagram < 64:
        raise UsageError(f"max_datagram must be an integer of at least 64 bytes, got {max_datagram!r}")
    return max_datagram


def _header_size(address: str, n_tags: int) -> int:
    return len(message_header(address, "")) - 4 + ((n_tags + 1 + 4) & ~3)


class _FrameMessages:
    """One per-frame message (``i`` frame, time as ``time_tag``, ``width`` floats per element), chunked to fit.

    Headers are built once; a whole message is one buffer written in place (:meth:`_encode_whole`), a chunk
    costs one ``struct.pack`` and one ``tobytes``.
    """

    def __init__(self, address: str, n_elements: int, width: int, time_tag: str, max_datagram: int):
        self.address, self.n_elements, self.width = address, n_elements, width
        self._time_format = ">i" + time_tag
        time_size = 8 if time_tag == "d" else 4
        n_floats = n_elements * width
        whole = _header_size(address, 2 + n_floats) + 4 + time_size + 4 * n_floats
        if whole <= max_datagram:
            self.chunks = None
            self._head = message_header(address, "i" + time_tag + "f" * n_floats)
            # The whole message as one buffer, its header written once: a frame writes its number and time with
            # one precompiled struct and its values through a big-endian float32 view (the same cast as
            # ``astype(">f4")``), then copies the buffer out. A few calls instead of a dozen: at 240 Hz a worker
            # encodes thousands of these a second, each with cold caches.
            self._stamp = struct.Struct(self._time_format)
            self._stamp_at = len(self._head)
            self._buffer = bytearray(whole)
            self._buffer[:len(self._head)] = self._head
            self._values = np.frombuffer(self._buffer, dtype=">f4", count=n_floats,
                                         offset=len(self._head) + self._stamp.size)
            return
        chunk_address = address + CHUNK_SUFFIX
        self._time_format = ">i" + time_tag + "ii"

        def fits(count):
            return (_header_size(chunk_address, 4 + count * width) + 12 + time_size + 4 * count * width
                    <= max_datagram)

        per_chunk = 0
        while per_chunk < n_elements and fits(per_chunk + 1):
            per_chunk += 1
        if per_chunk == 0:
            raise UsageError(f"{address}: one element does not fit in {max_datagram} bytes")
        self.chunks = []
        for first in range(0, n_elements, per_chunk):
            count = min(per_chunk, n_elements - first)
            self.chunks.append((first, count,
                                message_header(chunk_address, "i" + time_tag + "ii" + "f" * (count * width))))

    def encode(self, number: int, time: float, values) -> list[bytes]:
        if self.chunks is None:
            return [self._encode_whole(number, time, values)]
        flat = np.asarray(values, dtype=">f4").reshape(-1)
        if flat.size != self.n_elements * self.width:
            raise UsageError(f"{self.address}: expected {self.n_elements * self.width} values, got {flat.size}")
        number = int32(number)
        if self._time_format[2] == "f":
            time = float32(time)
        w, fmt, total = self.width, self._time_format, self.n_elements
        return [head + struct.pack(fmt, number, time, first, total) + flat[first * w:(first + count) * w].tobytes()
                for first, count, head in self.chunks]

    def _encode_whole(self, number: int, time: float, values) -> bytes:
        if type(values) is not np.ndarray:
            values = np.asarray(values)
        if values.size != self._values.size:
            raise UsageError(f"{self.address}: expected {self.n_elements * self.width} values, got {values.size}")
        if self._stamp.format[2] == "f":
            time = float32(time)
        self._stamp.pack_into(self._buffer, self._stamp_at, int32(number), time)
        self._values[...] = values.reshape(-1)
        return bytes(self._buffer)


class TypedLayout:
    """Today's layout (``typed``, the default): ``PREFIX/markers i d f...`` (see the module docstring)."""

    name = "typed"
    _time_tag = "d"

    def __init__(self, markers, channels=(), prefix: str = DEFAULT_PREFIX, max_datagram: int = MAX_DATAGRAM):
        self.prefix = check_prefix(prefix)
        self.max_datagram = _check_max_datagram(max_datagram)
        self.marker_names = tuple(markers)
        self.channel_names = tuple(channels)
        self._markers = _FrameMessages(f"{prefix}/markers", len(self.marker_names), 3, self._time_tag, max_datagram)
        self._muscles = (_FrameMessages(f"{prefix}/muscles", len(self.channel_names), 1, self._time_tag,
                                        max_datagram) if self.channel_names else None)
        self._names = encode_names(f"{prefix}/markers/names", self.marker_names, max_datagram)
        if self.channel_names:
            self._names += encode_names(f"{prefix}/muscles/names", self.channel_names, max_datagram)

    def markers(self, number: int, time: float, exaggerated) -> list[bytes]:
        """Datagrams of one frame's markers; ``exaggerated``: (K, 3), NaN rows missing."""
        return self._markers.encode(number, time, exaggerated)

    def muscles(self, number: int, time: float, contractions) -> list[bytes]:
        """Datagrams of one frame's contractions (C,); none when the layout has no channels or ``contractions`` is
        None (no rig attached)."""
        if self._muscles is None or contractions is None:
            return []
        return self._muscles.encode(number, time, contractions)

    def names(self) -> list[bytes]:
        """Datagrams announcing the marker and channel names."""
        return list(self._names)


class FlatLayout(TypedLayout):
    """``flat``: the typed layout with the time as ``f``: only ``i`` and ``f`` in frame messages."""

    name = "flat"
    _time_tag = "f"


class _BundleTemplate:
    """Fixed-size messages packed into bundles once; a frame writes its numbers into copies of the bytes.

    Every message here has a fixed size (its address and type tags never change, its arguments are int32 and
    float32), so each bundle is a byte template with known 4-byte slots: the frame number, the time and the values.
    """

    def __init__(self, frame_message: bytes, messages: list[tuple[bytes, int]], max_datagram: int, what: str):
        # frame_message: the header of PREFIX/frame (",if"); messages: (header, number of f arguments).
        self.bundles = []  # (template bytes, slot of the frame number, slot of the time, value slots, first value)
        frame_size = len(frame_message) + 8
        base = len(_BUNDLE_HEAD) + 4 + frame_size
        current, size, first = [], base, 0
        for index, (head, n_floats) in enumerate(messages):
            need = 4 + len(head) + 4 * n_floats
            if base + need > max_datagram:
                raise UsageError(f"{what}: a message of {need} bytes does not fit in {max_datagram} bytes")
            if current and size + need > max_datagram:
                self._close(frame_message, current, first)
                current, size, first = [], base, index
            current.append((head, n_floats))
            size += need
        if current:
            self._close(frame_message, current, first)
        # Every bundle one after the other, so a frame is one copy, three assignments and one copy out.
        words, numbers, times, values, self._cuts, start = [], [], [], [], [], 0
        for template, number_slot, time_slot, slots in self.bundles:
            words.append(template)
            numbers.append(start + number_slot)
            times.append(start + time_slot)
            values.append(start + slots)
            self._cuts.append((4 * start, 4 * (start + len(template))))
            start += len(template)
        self._words = np.frombuffer(b"".join(w.tobytes() for w in words), dtype=">f4").copy()  # big-endian kept
        self._number_slots = np.array(numbers, dtype=np.intp)
        self._time_slots = np.array(times, dtype=np.intp)
        self._value_slots = np.concatenate(values) if values else np.zeros(0, dtype=np.intp)

    def _close(self, frame_message: bytes, group, first_message: int) -> None:
        parts = [_BUNDLE_HEAD, struct.pack(">i", len(frame_message) + 8), frame_message]
        offset = len(_BUNDLE_HEAD) + 4 + len(frame_message)
        number_slot, time_slot = offset // 4, offset // 4 + 1
        parts.append(b"\x00" * 8)
        offset += 8
        slots = []
        for head, n_floats in group:
            parts.append(struct.pack(">i", len(head) + 4 * n_floats))
            parts.append(head)
            offset += 4 + len(head)
            slots.extend(range(offset // 4, offset // 4 + n_floats))
            parts.append(b"\x00" * (4 * n_floats))
            offset += 4 * n_floats
        template = np.frombuffer(b"".join(parts), dtype=">f4").copy()
        self.bundles.append((template, number_slot, time_slot, np.array(slots, dtype=np.intp)))

    def encode(self, number: int, time: float, values: np.ndarray) -> list[bytes]:
        buffer = self._words.copy()
        buffer[self._value_slots] = values
        buffer[self._time_slots] = float32(time)
        buffer.view(">i4")[self._number_slots] = int32(number)
        data = buffer.tobytes()
        return [data[start:stop] for start, stop in self._cuts]


def _unique_parts(names, what: str) -> list[str]:
    parts = [address_part(n) for n in names]
    seen: dict[str, str] = {}
    for name, part in zip(names, parts):
        if part in ("names", "chunk"):
            raise UsageError(f"{what}: {name!r} cannot be sent on the channels layout: PREFIX/{what}/{part} is "
                             f"the address of the {part} messages")
        if part in seen:
            raise UsageError(f"{what} {seen[part]!r} and {name!r} would both be sent on the address part {part!r}")
        seen[part] = name
    return parts


class ChannelsLayout:
    """``channels``: one address per marker and per channel, bundled (see the module docstring)."""

    name = "channels"

    def __init__(self, markers, channels=(), prefix: str = DEFAULT_PREFIX, max_datagram: int = MAX_DATAGRAM):
        self.prefix = check_prefix(prefix)
        self.max_datagram = _check_max_datagram(max_datagram)
        self.marker_names = tuple(markers)
        self.channel_names = tuple(channels)
        frame = message_header(f"{prefix}/frame", "if")
        marker_parts = _unique_parts(self.marker_names, "markers")
        channel_parts = _unique_parts(self.channel_names, "channels")
        self._markers = _BundleTemplate(
            frame, [(message_header(f"{prefix}/markers/{p}", "fff"), 3) for p in marker_parts], max_datagram,
            f"{prefix}/markers")
        self._muscles = _BundleTemplate(
            frame, [(message_header(f"{prefix}/muscles/{p}", "f"), 1) for p in channel_parts], max_datagram,
            f"{prefix}/muscles") if self.channel_names else None
        self._names = encode_names(f"{prefix}/markers/names", self.marker_names, max_datagram)
        if self.channel_names:
            self._names += encode_names(f"{prefix}/muscles/names", self.channel_names, max_datagram)

    def markers(self, number: int, time: float, exaggerated) -> list[bytes]:
        values = np.asarray(exaggerated, dtype=np.float64).reshape(-1)
        if values.size != 3 * len(self.marker_names):
            raise UsageError(f"{self.prefix}/markers: expected {len(self.marker_names)} x 3 values, got {values.size}")
        return self._markers.encode(number, time, values)

    def muscles(self, number: int, time: float, contractions) -> list[bytes]:
        if self._muscles is None or contractions is None:
            return []
        values = np.asarray(contractions, dtype=np.float64).reshape(-1)
        if values.size != len(self.channel_names):
            raise UsageError(f"{self.prefix}/muscles: expected {len(self.channel_names)} values, got {values.size}")
        return self._muscles.encode(number, time, values)

    def names(self) -> list[bytes]:
        return list(self._names)


#: The layouts by the name a destination chooses (``?layout=NAME``); the first is the default.
LAYOUTS = {"typed": TypedLayout, "flat": FlatLayout, "channels": ChannelsLayout}
DEFAULT_LAYOUT = "typed"


def make_layout(name: str, markers, channels=(), prefix: str = DEFAULT_PREFIX, max_datagram: int = MAX_DATAGRAM):
    """The layout called ``name`` (one of :data:`LAYOUTS`); :class:`UsageError` for another name."""
    try:
        cls = LAYOUTS[name]
    except (KeyError, TypeError):
        raise UsageError(f"unknown OSC layout {name!r}; known: {', '.join(LAYOUTS)}") from None
    return cls(markers, channels, prefix, max_datagram)


class RateCap:
    """At most ``max_rate`` frames per second to one destination, evenly spaced; pure (the caller gives the time).

    Ask :meth:`admit` with each new frame as it is about to be sent: True means send this frame, False means drop
    it. A dropped frame is never sent later, so what goes out is always the newest frame: a cap never adds latency
    or sends a stale frame. Admitted frames keep to a grid of ``1 / max_rate`` slots (not "at least one period
    since the last one", which on a 240 Hz stream capped at 60 would wait for the 5th frame when the 4th arrives a
    hair early and send at 48 Hz): each slot takes the frame nearest to it, i.e. a frame may be taken early by up to
    half the stream's own frame interval (a running mean of it), and by at most 0.4 of a slot. So 240 Hz capped at
    60 sends every 4th frame, steadily, and 60 Hz capped at 60 passes every frame despite a few ms of arrival
    jitter. After a pause longer than a slot the grid restarts at the next frame; time running backwards (a
    restarted replay) restarts it too.

    Args:
        max_rate: frames per second, > 0; None or 0 for no cap (every frame admitted).
    """

    def __init__(self, max_rate: float | None):
        if max_rate is None or (max_rate == 0 and not isinstance(max_rate, bool)):
            self.period = 0.0
        else:
            if isinstance(max_rate, bool) or not isinstance(max_rate, (int, float)) or not math.isfinite(max_rate) \
                    or max_rate < 0:
                raise UsageError(f"max_rate must be a positive number of frames per second, got {max_rate!r}")
            self.period = 1.0 / float(max_rate)
        self.max_rate = None if self.period == 0.0 else float(max_rate)
        self._due: float | None = None
        self._last: float | None = None
        self._interval: float | None = None  # running mean of the stream's frame interval
        self.admitted = 0
        self.dropped = 0

    def admit(self, now_s: float) -> bool:
        """Whether the frame at time ``now_s`` (seconds, any monotonic origin) goes out."""
        if self.period == 0.0:
            self.admitted += 1
            return True
        last, self._last = self._last, now_s
        if last is not None and 0.0 < now_s - last < 4.0 * self.period:
            step = now_s - last
            self._interval = step if self._interval is None else self._interval + 0.1 * (step - self._interval)
        slack = 0.4 * self.period
        if self._interval is not None:
            slack = min(slack, 0.5 * self._interval)
        due = self._due
        if due is not None and now_s < due - slack:
            if now_s >= due - 2.0 * self.period:  # too early for its slot: a later frame is nearer to it
                self.dropped += 1
                return False
            due = None  # time went backwards by more than a slot: start again
        if due is None or now_s >= due + self.period:
            self._due = now_s + self.period  # first frame, or after a pause: a new grid from here
        else:
            self._due = due + self.period
        self.admitted += 1
        return True
