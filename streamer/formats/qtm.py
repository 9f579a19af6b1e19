"""Qualisys QTM real-time (RT) protocol codec, both directions, no I/O (written from Qualisys' RT protocol
documentation; the little-endian port, 22223 by default).

Every packet on the TCP stream is ``uint32 size`` (of the whole packet, header included), ``uint32 type`` and the
payload:

====  ==============  ================================================================================================
type  name            payload
====  ==============  ================================================================================================
0     error           NUL-terminated text ("Parse error", ...)
1     command         NUL-terminated text: a client's command, or the server's reply ("Version set to 1.25")
2     XML             NUL-terminated XML (the reply to ``GetParameters``)
3     data            ``int64`` timestamp (microseconds), ``uint32`` frame number, ``uint32`` component count, then
                      each component: ``uint32 size`` (its header included), ``uint32 type`` and its data
4     no more data    empty: the server has no (more) frames to stream
6     event           one byte: the event number (1 connected, 3 capture started, 4 capture stopped, ...)
====  ==============  ================================================================================================

The 3D component (type 1) is ``uint32 marker count, uint16 2D drop rate, uint16 out-of-sync rate`` and per marker
``float32 x, y, z`` in mm in label order (the labels come from ``GetParameters 3D``); "3D with residuals" (type 9)
adds ``float32 residual`` per marker. A marker not seen in the frame is NaN. Other components are skipped by their
size.

A session: the server greets with the command "QTM RT Interface connected"; the client sends ``Version 1.25``
(answered "Version set to 1.25"), ``GetParameters 3D`` (answered with the XML) and ``StreamFrames AllFrames 3D``
(answered with data packets until ``StreamFrames Stop``). Commands are case-insensitive.

Problems raise :class:`~streamer.errors.CapturePacketError` (``protocol="qtm"``) with a reason: ``truncated``,
``oversized``, ``unknown_id`` or ``bad_value``.
"""

from __future__ import annotations

import struct
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from xml.sax.saxutils import escape

import numpy as np

from streamer.errors import CapturePacketError, UsageError

PORT = 22223
PROTOCOL_VERSION = "1.25"

PACKET_ERROR, PACKET_COMMAND, PACKET_XML, PACKET_DATA, PACKET_NO_MORE_DATA = 0, 1, 2, 3, 4
PACKET_C3D_FILE, PACKET_EVENT, PACKET_DISCOVER, PACKET_QTM_FILE = 5, 6, 7, 8
PACKET_NAMES = {PACKET_ERROR: "error", PACKET_COMMAND: "command", PACKET_XML: "XML", PACKET_DATA: "data",
                PACKET_NO_MORE_DATA: "no more data", PACKET_C3D_FILE: "C3D file", PACKET_EVENT: "event",
                PACKET_DISCOVER: "discover", PACKET_QTM_FILE: "QTM file"}

COMPONENT_3D = 1
COMPONENT_3D_NO_LABELS = 2
COMPONENT_3D_RESIDUALS = 9

EVENT_CONNECTED, EVENT_CONNECTION_CLOSED, EVENT_CAPTURE_STARTED, EVENT_CAPTURE_STOPPED = 1, 2, 3, 4
EVENT_RT_FROM_FILE_STARTED, EVENT_RT_FROM_FILE_STOPPED = 8, 9

GREETING = "QTM RT Interface connected"

HEADER = struct.Struct("<II")
DATA_HEADER = struct.Struct("<qII")
COMPONENT_HEADER = struct.Struct("<II")
MARKERS_3D_HEADER = struct.Struct("<IHH")
#: A packet longer than this is refused before it is buffered (a 3D frame of 10 000 markers is 160 kB).
MAX_PACKET = 16 << 20


def _fail(reason: str, problem: str):
    return CapturePacketError("qtm", reason, problem)


# ---------------------------------------------------------------------------------------------- framing
def encode_packet(packet_type: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(payload), packet_type) + payload


def encode_text(packet_type: int, text: str) -> bytes:
    """A command, XML or error packet: the text and its terminating NUL."""
    return encode_packet(packet_type, text.encode("utf-8") + b"\0")


def encode_command(text: str) -> bytes:
    return encode_text(PACKET_COMMAND, text)


def encode_event(event: int) -> bytes:
    return encode_packet(PACKET_EVENT, bytes([event]))


def decode_text(payload: bytes) -> str:
    if not payload.endswith(b"\0"):
        raise _fail("bad_value", "a text packet does not end in NUL")
    try:
        return payload[:-1].decode("utf-8")
    except UnicodeDecodeError:
        raise _fail("bad_value", "a text packet is not UTF-8") from None


class PacketSplitter:
    """Cuts a TCP byte stream into ``(type, payload)`` packets. A header that cannot be one (size below 8 or above
    :data:`MAX_PACKET`, unknown type) raises: the stream has lost its framing and must be dropped."""

    def __init__(self, max_packet: int = MAX_PACKET):
        self.max_packet = max_packet
        self._buffer = bytearray()

    @property
    def pending(self) -> int:
        return len(self._buffer)

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        buffer = self._buffer
        buffer += data
        out = []
        start = 0
        while len(buffer) - start >= HEADER.size:
            size, packet_type = HEADER.unpack_from(buffer, start)
            if packet_type not in PACKET_NAMES:
                del buffer[:start]
                raise _fail("unknown_id", f"unknown packet type {packet_type}")
            if size < HEADER.size:
                del buffer[:start]
                raise _fail("truncated", f"{PACKET_NAMES[packet_type]} packet says {size} bytes, less than its header")
            if size > self.max_packet:
                del buffer[:start]
                raise _fail("oversized", f"{PACKET_NAMES[packet_type]} packet says {size} bytes (at most "
                            f"{self.max_packet})")
            if len(buffer) - start < size:
                break
            out.append((packet_type, bytes(buffer[start + HEADER.size:start + size])))
            start += size
        del buffer[:start]
        return out


# ------------------------------------------------------------------------------------------------ data
@dataclass(frozen=True, eq=False)
class QtmFrame:
    """One data packet's 3D markers.

    Attributes:
        number: QTM's frame number; timestamp_us: its time stamp in microseconds.
        positions: (N, 3) float64 in label order, mm, NaN where QTM did not see the marker; None when the packet
            had no 3D component.
        residuals: (N,) float64 or None (only the "3D with residuals" component has them).
        drop_rate, out_of_sync_rate: the 3D component's 2D drop and out-of-sync rates.
        skipped: types of the other components, skipped.
    """

    number: int
    timestamp_us: int
    positions: np.ndarray | None
    residuals: np.ndarray | None = None
    drop_rate: int = 0
    out_of_sync_rate: int = 0
    skipped: tuple = ()


def decode_data(payload: bytes) -> QtmFrame:
    """Decode a data packet's payload (after the 8-byte packet header)."""
    n = len(payload)
    if n < DATA_HEADER.size:
        raise _fail("truncated", f"data packet of {n} bytes is shorter than its {DATA_HEADER.size}-byte header")
    timestamp, number, count = DATA_HEADER.unpack_from(payload)
    pos = DATA_HEADER.size
    positions = residuals = None
    drop = sync = 0
    skipped = []
    for index in range(count):
        if n - pos < COMPONENT_HEADER.size:
            raise _fail("truncated", f"frame {number}: component {index + 1} of {count} is cut off")
        size, kind = COMPONENT_HEADER.unpack_from(payload, pos)
        if size < COMPONENT_HEADER.size or size > n - pos:
            raise _fail("truncated", f"frame {number}: component {index + 1} says {size} bytes, {n - pos} left")
        end = pos + size
        if kind in (COMPONENT_3D, COMPONENT_3D_RESIDUALS):
            width = 3 if kind == COMPONENT_3D else 4
            body = pos + COMPONENT_HEADER.size
            if end - body < MARKERS_3D_HEADER.size:
                raise _fail("truncated", f"frame {number}: 3D component too short for its header")
            markers, drop, sync = MARKERS_3D_HEADER.unpack_from(payload, body)
            body += MARKERS_3D_HEADER.size
            expected = markers * 4 * width
            if end - body != expected:
                raise _fail("truncated" if end - body < expected else "oversized",
                            f"frame {number}: {markers} markers need {expected} bytes, the component holds "
                            f"{end - body}")
            if positions is not None:
                raise _fail("bad_value", f"frame {number}: two 3D components")
            with np.errstate(invalid="ignore"):
                values = np.frombuffer(payload, dtype="<f4", count=markers * width, offset=body)
                values = values.reshape(markers, width).astype(np.float64)
            positions = values[:, :3]
            missing = ~np.isfinite(positions).all(axis=1)
            if missing.any():
                positions[missing] = np.nan
            if width == 4:
                residuals = values[:, 3]
        else:
            skipped.append(kind)
        pos = end
    if pos != n:
        raise _fail("oversized", f"frame {number}: {n - pos} bytes after the last component")
    return QtmFrame(number, timestamp, positions, residuals, drop, sync, tuple(skipped))


def encode_data(number: int, timestamp_us: int, positions, residuals=None, *, drop_rate: int = 0,
                out_of_sync_rate: int = 0) -> bytes:
    """A data packet with one 3D component (with residuals when ``residuals`` is given); NaN stays NaN."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if residuals is None:
        kind, values = COMPONENT_3D, positions
    else:
        kind = COMPONENT_3D_RESIDUALS
        values = np.column_stack([positions, np.asarray(residuals, dtype=np.float64).reshape(-1)])
    body = MARKERS_3D_HEADER.pack(len(positions), drop_rate, out_of_sync_rate) + values.astype("<f4").tobytes()
    component = COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(body), kind) + body
    return encode_packet(PACKET_DATA, DATA_HEADER.pack(int(timestamp_us), int(number), 1) + component)


# ------------------------------------------------------------------------------------------ 3D parameters
@dataclass(frozen=True)
class Parameters3D:
    """The 3D settings: ``labels`` in the data's marker order, ``axis_upwards`` ("+Z" by QTM's default)."""

    labels: tuple[str, ...]
    axis_upwards: str | None = None


def parse_3d_parameters(text) -> Parameters3D:
    """Read the labels from the XML that ``GetParameters 3D`` returns."""
    if isinstance(text, (bytes, bytearray)):
        text = bytes(text).rstrip(b"\0").decode("utf-8", "replace")
    try:
        root = ElementTree.fromstring(text)
    except ElementTree.ParseError as exc:
        raise _fail("bad_value", f"3D parameters are not XML: {exc}") from None
    the_3d = root if root.tag == "The_3D" else root.find("The_3D")
    if the_3d is None:
        raise _fail("bad_value", "3D parameters XML has no The_3D element")
    labels = tuple((label.findtext("Name") or "").strip() for label in the_3d.findall("Label"))
    if any(not name for name in labels):
        raise _fail("bad_value", "a 3D label has no name")
    declared = the_3d.findtext("Labels")
    # ASCII digits only: str.isdigit() also takes the likes of "²", which int() then refuses.
    declared = declared.strip() if declared is not None else None
    if declared and declared.isascii() and declared.isdigit() and int(declared) != len(labels):
        raise _fail("bad_value", f"3D parameters say {declared} labels but list {len(labels)}")
    axis = the_3d.findtext("AxisUpwards")
    return Parameters3D(labels, axis.strip() if axis else None)


def encode_3d_parameters(labels, axis_upwards: str = "+Z", version: str = PROTOCOL_VERSION) -> str:
    """The XML QTM returns for ``GetParameters 3D`` (the elements a client reads: axis, label count, labels)."""
    if not all(str(name) for name in labels):
        raise UsageError("QTM labels cannot be empty")
    rows = "".join(f"<Label><Name>{escape(str(name))}</Name><RGBColor>65280</RGBColor>"
                   f"<Trajectory_Type>Measured</Trajectory_Type></Label>" for name in labels)
    tag = f"QTM_Parameters_Ver_{version}"
    return (f"<{tag}><The_3D><AxisUpwards>{escape(axis_upwards)}</AxisUpwards>"
            f"<CalibrationTime>2026-12-17 00:00:00</CalibrationTime><Labels>{len(labels)}</Labels>{rows}"
            f"<Bones/></The_3D></{tag}>")
