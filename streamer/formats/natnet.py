"""OptiTrack NatNet codec (Motive 2.x with NatNet 3.0, Motive 3.x with NatNet 4.x), both directions, no I/O.

Every NatNet message is one UDP datagram: ``uint16 message id, uint16 payload size`` and the payload, all
little-endian. The messages this module knows (ids from NatNet's SDK):

=====  =====================  ====================================================================================
id     name                   payload
=====  =====================  ====================================================================================
0      connect                client -> server on the command port: ``char name[256], uint8 app_version[4],
                              uint8 natnet_version[4]`` (NatNetLib's form; any payload is accepted)
1      server info            reply to connect: ``char name[256], uint8 app_version[4], uint8 natnet_version[4]``;
                              NatNet 3.0+ adds ``uint64 clock_frequency, uint16 data_port, uint8 multicast,
                              uint8 multicast_group[4]`` (279 bytes)
4      request model defs     client -> server, empty payload
5      model definitions      ``int32 count``, then per dataset ``int32 type`` (4.1+: ``int32 size in bytes``) and
                              the dataset: 0 marker set (name, ``int32 n``, n names), 1 rigid body, 2 skeleton, 3
                              force plate, 4 device, 5 camera, 6 asset (4.1+)
7      frame of mocap data    see :func:`decode_frame`
10     keep-alive             client -> server, empty payload (unicast clients send one every second or so)
12/13  echo request/response  ``uint64`` client time (response: and ``uint64`` server time)
14     discovery              broadcast by NatNetLib clients looking for servers (same payload as connect)
=====  =====================  ====================================================================================

Strings are NUL-terminated UTF-8, except the fixed 256-byte name fields. Versions are 4 bytes (major, minor,
build, revision); what a frame or a definition holds depends on the server's NatNet version, which comes only in
the server info: decode with the version it announced. Sections that NatNet 4.1 added a byte size to are skipped
by that size; before 4.1 each skipped item is walked by its documented layout.

Decoded frames keep positions in the server's units and axes (Motive: metres, Y up). A marker that is occluded
comes out missing (NaN): an exact (0, 0, 0) in marker-set data, a non-finite coordinate, or a labelled marker of
the same model flagged occluded (see :func:`apply_occlusion`).

Every problem with a packet raises :class:`~streamer.errors.CapturePacketError` (``protocol="natnet"``) with a
reason: ``truncated``, ``oversized``, ``unknown_id``, ``bad_value`` or ``unsupported_version``; never anything
else.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from streamer.errors import CapturePacketError, UsageError

# ---------------------------------------------------------------------------------------------- message ids
NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_DISCONNECTBYTIMEOUT = 11
NAT_ECHOREQUEST = 12
NAT_ECHORESPONSE = 13
NAT_DISCOVERY = 14
NAT_UNRECOGNIZED_REQUEST = 100

MESSAGE_NAMES = {
    NAT_CONNECT: "connect", NAT_SERVERINFO: "server info", NAT_REQUEST: "request", NAT_RESPONSE: "response",
    NAT_REQUEST_MODELDEF: "request model definitions", NAT_MODELDEF: "model definitions",
    NAT_REQUEST_FRAMEOFDATA: "request frame", NAT_FRAMEOFDATA: "frame of mocap data",
    NAT_MESSAGESTRING: "message string", NAT_DISCONNECT: "disconnect", NAT_KEEPALIVE: "keep-alive",
    NAT_DISCONNECTBYTIMEOUT: "disconnect by timeout", NAT_ECHOREQUEST: "echo request",
    NAT_ECHORESPONSE: "echo response", NAT_DISCOVERY: "discovery", NAT_UNRECOGNIZED_REQUEST: "unrecognised request",
}

#: Default ports and multicast group of Motive's streaming settings.
COMMAND_PORT = 1510
DATA_PORT = 1511
MULTICAST_GROUP = "239.255.42.99"

#: Labelled-marker ``params`` bits.
MARKER_OCCLUDED = 0x01
MARKER_POINT_CLOUD_SOLVED = 0x02
MARKER_MODEL_SOLVED = 0x04
MARKER_HAS_MODEL = 0x08
MARKER_UNLABELLED = 0x10
MARKER_ACTIVE = 0x20

#: Frame ``params`` bits.
FRAME_RECORDING = 0x01
FRAME_MODELS_CHANGED = 0x02

#: Model-definition dataset types.
DATASET_MARKER_SET, DATASET_RIGID_BODY, DATASET_SKELETON = 0, 1, 2
DATASET_FORCE_PLATE, DATASET_DEVICE, DATASET_CAMERA, DATASET_ASSET = 3, 4, 5, 6

NAME_FIELD = 256
HEADER = struct.Struct("<HH")
MAX_PAYLOAD = 0xFFFF
#: Bitstream versions this codec decodes and encodes (major numbers).
SUPPORTED_MAJORS = (3, 4)

#: One labelled marker (NatNet 3.0+): id, position, size, params, residual; 26 bytes, packed.
LABELLED_DTYPE = np.dtype([("id", "<u4"), ("pos", "<f4", (3,)), ("size", "<f4"), ("params", "<u2"),
                           ("residual", "<f4")])
#: One rigid body in a frame (NatNet 3.0+): id, position, quaternion (x, y, z, w), mean marker error, params.
RIGID_BODY_DTYPE = np.dtype([("id", "<i4"), ("pos", "<f4", (3,)), ("rot", "<f4", (4,)), ("error", "<f4"),
                             ("params", "<u2")])
_RIGID_BODY_DATA = RIGID_BODY_DTYPE.itemsize  # 38

_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_U16 = struct.Struct("<H")
_COUNT_SIZE = struct.Struct("<iI")
_SUFFIX = struct.Struct("<IId3Q")
_PRECISION = struct.Struct("<II")
_SERVER_EXTRA = struct.Struct("<QHB4s")


def _fail(reason: str, problem: str):
    return CapturePacketError("natnet", reason, problem)


#: Versions already checked (every frame is decoded for one); bounded, since any datagram can announce a new one.
_CHECKED_VERSIONS: dict = {}
_CHECKED_VERSIONS_MAX = 16


def check_version(version) -> tuple[int, int, int, int]:
    """The 4-part version as a tuple; raises ``unsupported_version`` for a bitstream this codec does not know."""
    checked = _CHECKED_VERSIONS.get(version) if isinstance(version, tuple) else None
    if checked is not None:
        return checked
    given = version
    version = tuple(int(v) for v in version) + (0,) * (4 - len(tuple(version)))
    if version[0] not in SUPPORTED_MAJORS:
        raise _fail("unsupported_version", f"NatNet {'.'.join(map(str, version))} is not supported "
                    f"(this codec reads NatNet 3.x and 4.x)")
    if isinstance(given, tuple):
        if len(_CHECKED_VERSIONS) >= _CHECKED_VERSIONS_MAX:
            _CHECKED_VERSIONS.clear()
        _CHECKED_VERSIONS[given] = version[:4]
    return version[:4]


def version_text(version) -> str:
    return ".".join(str(v) for v in version)


# ------------------------------------------------------------------------------------------------ reading
class _Reader:
    """Bounds-checked little-endian reads from one payload; every shortage is a ``truncated`` error."""

    __slots__ = ("data", "pos", "end", "what")

    def __init__(self, data, pos: int, end: int, what: str):
        self.data, self.pos, self.end, self.what = data, pos, end, what

    def need(self, n: int, item: str) -> int:
        pos = self.pos
        if n < 0 or pos + n > self.end:
            raise _fail("truncated", f"{self.what}: {item} needs {n} bytes at offset {pos}, "
                        f"{self.end - pos} left")
        self.pos = pos + n
        return pos

    def count(self, item: str, item_size: int) -> int:
        pos = self.pos
        end = self.end
        if pos + 4 > end:
            raise _fail("truncated", f"{self.what}: {item} count needs 4 bytes at offset {pos}, {end - pos} left")
        n = _I32.unpack_from(self.data, pos)[0]
        pos += 4
        self.pos = pos
        if n < 0 or n * (item_size or 1) > end - pos:
            raise _fail("truncated" if n >= 0 else "bad_value",
                        f"{self.what}: {n} {item} (of at least {item_size} bytes each) do not fit in the "
                        f"{end - pos} bytes left")
        return n

    def u32(self, item: str) -> int:
        return _U32.unpack_from(self.data, self.need(4, item))[0]

    def i32(self, item: str) -> int:
        return _I32.unpack_from(self.data, self.need(4, item))[0]

    def u16(self, item: str) -> int:
        return _U16.unpack_from(self.data, self.need(2, item))[0]

    def skip(self, n: int, item: str) -> None:
        self.need(n, item)

    def string(self, item: str) -> str:
        data, pos = self.data, self.pos
        nul = data.find(b"\0", pos, self.end)
        if nul < 0:
            raise _fail("truncated", f"{self.what}: {item} at offset {pos} has no terminating NUL")
        self.pos = nul + 1
        try:
            return data[pos:nul].decode("utf-8")
        except UnicodeDecodeError:
            raise _fail("bad_value", f"{self.what}: {item} at offset {pos} is not UTF-8") from None

    def fixed_string(self, n: int, item: str) -> str:
        pos = self.need(n, item)
        raw = self.data[pos:pos + n].split(b"\0", 1)[0]
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise _fail("bad_value", f"{self.what}: {item} is not UTF-8") from None

    def floats(self, n: int, item: str) -> np.ndarray:
        pos = self.need(4 * n, item)
        return np.frombuffer(self.data, dtype="<f4", count=n, offset=pos)

    def done(self) -> None:
        if self.pos != self.end:
            raise _fail("oversized", f"{self.what}: {self.end - self.pos} bytes left over after the last field")


def split_message(data) -> tuple[int, bytes]:
    """``(message id, payload)`` of one datagram; the header's size must match the datagram's length."""
    data = bytes(data)
    if len(data) < HEADER.size:
        raise _fail("truncated", f"{len(data)} bytes is shorter than the 4-byte message header")
    message_id, size = HEADER.unpack_from(data)
    if message_id not in MESSAGE_NAMES:
        raise _fail("unknown_id", f"unknown message id {message_id}")
    actual = len(data) - HEADER.size
    if actual < size:
        raise _fail("truncated", f"{MESSAGE_NAMES[message_id]}: header says {size} payload bytes, {actual} came")
    if actual > size:
        raise _fail("oversized", f"{MESSAGE_NAMES[message_id]}: header says {size} payload bytes, {actual} came")
    return message_id, data[HEADER.size:]


@dataclass(frozen=True)
class ServerInfo:
    """What a NatNet server says about itself (message 1). The connection fields are None before NatNet 3.0."""

    app_name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_frequency: int | None = None
    data_port: int | None = None
    multicast: bool | None = None
    multicast_group: str | None = None


def decode_server_info(payload) -> ServerInfo:
    what = "server info"
    reader = _Reader(bytes(payload), 0, len(payload), what)
    name = reader.fixed_string(NAME_FIELD, "application name")
    app = tuple(reader.data[reader.need(4, "application version"):reader.pos])
    natnet = tuple(reader.data[reader.need(4, "NatNet version"):reader.pos])
    if reader.end == reader.pos:
        return ServerInfo(name, app, natnet)
    pos = reader.need(_SERVER_EXTRA.size, "connection info")
    frequency, port, multicast, group = _SERVER_EXTRA.unpack_from(reader.data, pos)
    reader.done()
    return ServerInfo(name, app, natnet, frequency, port, bool(multicast), ".".join(str(b) for b in group))


def encode_server_info(info: ServerInfo) -> bytes:
    payload = _name_field(info.app_name) + bytes(info.app_version) + bytes(info.natnet_version)
    if info.data_port is not None:
        group = bytes(int(p) for p in (info.multicast_group or "0.0.0.0").split("."))
        payload += _SERVER_EXTRA.pack(int(info.clock_frequency or 0), int(info.data_port), int(bool(info.multicast)),
                                      group)
    return encode_message(NAT_SERVERINFO, payload)


# ------------------------------------------------------------------------------------------ model definitions
@dataclass(frozen=True)
class MarkerSetDefinition:
    name: str
    marker_names: tuple[str, ...]


@dataclass(frozen=True)
class ModelDefinitions:
    """The model definitions (message 5) that matter here: the marker sets with their marker names, and the
    streaming id of every named model (rigid body, skeleton, asset) so labelled markers can be tied to a marker set.
    ``skipped`` counts the other datasets by type name."""

    marker_sets: tuple[MarkerSetDefinition, ...]
    model_ids: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)

    def marker_set(self, name: str) -> MarkerSetDefinition | None:
        for definition in self.marker_sets:
            if definition.name == name:
                return definition
        return None


_DATASET_NAMES = {DATASET_MARKER_SET: "marker set", DATASET_RIGID_BODY: "rigid body",
                  DATASET_SKELETON: "skeleton", DATASET_FORCE_PLATE: "force plate", DATASET_DEVICE: "device",
                  DATASET_CAMERA: "camera", DATASET_ASSET: "asset"}


def decode_model_definitions(payload, version) -> ModelDefinitions:
    """Decode message 5 for a server of NatNet ``version``."""
    version = check_version(version)
    sized = version >= (4, 1)
    what = "model definitions"
    reader = _Reader(bytes(payload), 0, len(payload), what)
    n = reader.count("datasets", 8 if sized else 4)
    marker_sets, model_ids, skipped = [], {}, {}
    for index in range(n):
        kind = reader.i32("dataset type")
        if kind not in _DATASET_NAMES:
            raise _fail("unknown_id", f"{what}: dataset {index + 1} of {n} has unknown type {kind}")
        end = None
        if sized:
            size = reader.i32("dataset size")
            if size < 0 or size > reader.end - reader.pos:
                raise _fail("truncated", f"{what}: dataset {index + 1} says {size} bytes, "
                            f"{reader.end - reader.pos} left")
            end = reader.pos + size
        start = reader.pos
        if kind == DATASET_MARKER_SET:
            name = reader.string("marker set name")
            count = reader.count("marker names", 1)
            marker_sets.append(MarkerSetDefinition(name, tuple(reader.string("marker name") for _ in range(count))))
        elif sized:
            if kind in (DATASET_RIGID_BODY, DATASET_SKELETON, DATASET_ASSET):
                sub = _Reader(reader.data, start, end, what)
                name = sub.string(f"{_DATASET_NAMES[kind]} name")
                if kind == DATASET_ASSET:
                    sub.skip(4, "asset type")
                model_ids[name] = sub.u32(f"{_DATASET_NAMES[kind]} id")
            reader.pos = end
        else:
            _walk_definition(reader, kind, version, model_ids)
        if end is not None and reader.pos != end:
            raise _fail("bad_value", f"{what}: {_DATASET_NAMES[kind]} dataset read {reader.pos - start} bytes, "
                        f"its size says {end - start}")
        if kind != DATASET_MARKER_SET:
            skipped[_DATASET_NAMES[kind]] = skipped.get(_DATASET_NAMES[kind], 0) + 1
    reader.done()
    return ModelDefinitions(tuple(marker_sets), model_ids, skipped)


def _walk_rigid_body_definition(reader: _Reader, version, model_ids: dict | None) -> None:
    name = reader.string("rigid body name")
    rb_id = reader.u32("rigid body id")
    reader.skip(4 + 12, "rigid body parent and offset")
    if version >= (4, 2):
        reader.skip(16, "rigid body orientation")
    n = reader.count("rigid body markers", 16)
    reader.skip(16 * n, "rigid body marker positions and labels")
    if version >= (4, 0):
        for _ in range(n):
            reader.string("rigid body marker name")
    if model_ids is not None:
        model_ids[name] = rb_id


def _walk_definition(reader: _Reader, kind: int, version, model_ids: dict) -> None:
    """Step over one unsized dataset (before NatNet 4.1) by its documented layout."""
    if kind == DATASET_RIGID_BODY:
        _walk_rigid_body_definition(reader, version, model_ids)
    elif kind == DATASET_SKELETON:
        name = reader.string("skeleton name")
        model_ids[name] = reader.u32("skeleton id")
        for _ in range(reader.count("skeleton bones", 24)):
            _walk_rigid_body_definition(reader, version, None)
    elif kind == DATASET_FORCE_PLATE:
        reader.skip(4, "force plate id")
        reader.string("force plate serial")
        # width, length, origin (3), calibration matrix (12 x 12), corners (4 x 3), plate type, channel data type
        reader.skip(4 * (2 + 3 + 144 + 12) + 8, "force plate geometry")
        for _ in range(reader.count("force plate channels", 1)):
            reader.string("force plate channel name")
    elif kind == DATASET_DEVICE:
        reader.skip(4, "device id")
        reader.string("device name")
        reader.string("device serial")
        reader.skip(8, "device type and channel data type")
        for _ in range(reader.count("device channels", 1)):
            reader.string("device channel name")
    elif kind == DATASET_CAMERA:
        reader.string("camera name")
        reader.skip(28, "camera position and orientation")
    else:  # an asset exists only from 4.1, whose datasets are sized
        raise _fail("bad_value", f"model definitions: an asset dataset in a NatNet {version_text(version)} stream")


def encode_model_definitions(marker_sets, version=(3, 0, 0, 0)) -> bytes:
    """Message 5 holding only marker sets: ``marker_sets`` is a sequence of :class:`MarkerSetDefinition` (or
    ``(name, marker_names)`` pairs)."""
    version = check_version(version)
    out = [_I32.pack(len(marker_sets))]
    for entry in marker_sets:
        name, names = (entry.name, entry.marker_names) if isinstance(entry, MarkerSetDefinition) else entry
        body = _cstring(name) + _I32.pack(len(names)) + b"".join(_cstring(n) for n in names)
        out.append(_I32.pack(DATASET_MARKER_SET))
        if version >= (4, 1):
            out.append(_I32.pack(len(body)))
        out.append(body)
    return encode_message(NAT_MODELDEF, b"".join(out))


# ---------------------------------------------------------------------------------------------------- frames
@dataclass(frozen=True, eq=False)
class LabelledMarkers:
    """The frame's labelled markers: ``ids`` (N,) uint32 (model id << 16 | marker id), ``positions`` (N, 3),
    ``sizes`` (N,), ``params`` (N,) uint16 flag bits, ``residuals`` (N,)."""

    ids: np.ndarray
    positions: np.ndarray
    sizes: np.ndarray
    params: np.ndarray
    residuals: np.ndarray

    @property
    def model_ids(self) -> np.ndarray:
        return self.ids >> 16

    @property
    def marker_ids(self) -> np.ndarray:
        return self.ids & 0xFFFF

    @property
    def occluded(self) -> np.ndarray:
        return (self.params & MARKER_OCCLUDED) != 0

    @property
    def unlabelled(self) -> np.ndarray:
        return (self.params & MARKER_UNLABELLED) != 0

    def __len__(self) -> int:
        return len(self.ids)


_NO_XYZ = np.zeros((0, 3))
_NO_XYZ.flags.writeable = False
_NO_BODIES = np.zeros(0, dtype=RIGID_BODY_DTYPE)
_NO_BODIES.flags.writeable = False
EMPTY_LABELLED = LabelledMarkers(np.zeros(0, np.uint32), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.uint16),
                                 np.zeros(0))


@dataclass(frozen=True, eq=False)
class MocapFrame:
    """One frame of mocap data (message 7), in the server's units and axes.

    Attributes:
        number: the server's frame number.
        marker_sets: ((name, (N, 3) float64 positions), ...) in the frame's order; occluded markers are NaN.
        unlabelled: (M, 3) the "other" (legacy unlabelled) markers.
        labelled: the labelled markers (with their flags and residuals).
        rigid_bodies: the frame's rigid bodies, a structured array of :data:`RIGID_BODY_DTYPE`.
        skeletons, assets, force_plates, devices: how many of each the frame carried (skipped).
        timestamp: seconds since Motive started streaming; timecode, timecode_sub: SMPTE timecode words.
        camera_mid_exposure, data_received, transmit: the server's high-resolution clock ticks.
        precision_seconds, precision_fraction: NatNet 4.1+ precision timestamp (None before).
        params: frame flag bits (:data:`FRAME_RECORDING`, :data:`FRAME_MODELS_CHANGED`).
    """

    number: int
    marker_sets: tuple
    unlabelled: np.ndarray
    labelled: LabelledMarkers
    rigid_bodies: np.ndarray
    skeletons: int
    assets: int
    force_plates: int
    devices: int
    timecode: int
    timecode_sub: int
    timestamp: float
    camera_mid_exposure: int
    data_received: int
    transmit: int
    precision_seconds: int | None
    precision_fraction: int | None
    params: int

    @property
    def recording(self) -> bool:
        return bool(self.params & FRAME_RECORDING)

    @property
    def tracked_models_changed(self) -> bool:
        return bool(self.params & FRAME_MODELS_CHANGED)


def _positions(raw: np.ndarray) -> np.ndarray:
    """float32 triples to (N, 3) float64 with a (0, 0, 0) or non-finite marker missing."""
    if np.count_nonzero(raw) == raw.size and np.isfinite(raw).all():  # the common case, in two cheap passes
        return raw.astype(np.float64).reshape(-1, 3)
    with np.errstate(invalid="ignore"):  # a signalling NaN from the wire is just a missing marker
        positions = raw.reshape(-1, 3).astype(np.float64)
    missing = ~positions.any(axis=1) | ~np.isfinite(positions).all(axis=1)
    positions[missing] = np.nan
    return positions


def _as_float64(values: np.ndarray) -> np.ndarray:
    """float32 from the wire as float64, without a warning for a signalling NaN (it stays NaN)."""
    if np.isfinite(values).all():
        return values.astype(np.float64)
    with np.errstate(invalid="ignore"):
        return values.astype(np.float64)


def _section(reader: _Reader, sized: bool, item: str, item_size: int) -> tuple[int, int | None]:
    """``(count, end offset or None)`` of a frame section; 4.1+ sections carry their byte size after the count."""
    if not sized:
        return reader.count(item, item_size), None
    if sized:
        pos = reader.need(8, f"{item} count and size")
        count, size = _COUNT_SIZE.unpack_from(reader.data, pos)
        if count < 0:
            raise _fail("bad_value", f"{reader.what}: {count} {item}")
        if size > reader.end - reader.pos or count * item_size > size:
            raise _fail("truncated", f"{reader.what}: {count} {item} in {size} bytes, {reader.end - reader.pos} "
                        f"left")
        return count, reader.pos + size
    return reader.count(item, item_size), None


def _end_section(reader: _Reader, end: int | None, item: str) -> None:
    if end is not None and reader.pos != end:
        raise _fail("bad_value", f"{reader.what}: {item} end at offset {reader.pos}, their stated size at {end}")


def _walk_channels(reader: _Reader, item: str) -> None:
    reader.skip(4, f"{item} id")
    for _ in range(reader.count(f"{item} channels", 4)):
        reader.skip(4 * reader.count(f"{item} samples", 4), f"{item} samples")


def decode_frame(payload, version) -> MocapFrame:
    """Decode message 7 for a server of NatNet ``version`` (3.x or 4.x).

    Layout, in order (each "count" an int32; from 4.1 each count is followed by an int32 byte size of the section):
    frame number; marker sets (count; per set: name, int32 n, n x 3 float32); unlabelled markers (count, count x 3
    float32); rigid bodies (count x 38 bytes: id, position, quaternion, mean error, uint16 params); skeletons
    (count; per skeleton: id, count of rigid bodies as above); assets (4.1+: count; per asset: id, rigid bodies as
    above, markers as below); labelled markers (count x 26 bytes: uint32 id, position, float32 size, uint16 params,
    float32 residual); force plates and devices (count; per item: id, channel count, per channel a sample count and
    the float32 samples); timecode, timecode sub-frame (uint32), timestamp (float64), camera mid-exposure, data
    received and transmit ticks (uint64); 4.1+: precision timestamp seconds and fraction (uint32); uint16 frame
    params; and an int32 end-of-data tag (0) that Motive appends.
    """
    version = check_version(version)
    data = payload if isinstance(payload, bytes) else bytes(payload)
    sized = version >= (4, 1)
    reader = _Reader(data, 0, len(data), "frame")
    number = reader.i32("frame number")
    reader.what = f"frame {number}"

    count, end = _section(reader, sized, "marker sets", 5)
    marker_sets = []
    for _ in range(count):
        name = reader.string("marker set name")
        n = reader.count(f"markers of {name!r}", 12)
        marker_sets.append((name, _positions(reader.floats(3 * n, f"positions of {name!r}"))))
    _end_section(reader, end, "marker sets")

    count, end = _section(reader, sized, "unlabelled markers", 12)
    unlabelled = _as_float64(reader.floats(3 * count, "unlabelled markers")).reshape(-1, 3) if count else _NO_XYZ
    _end_section(reader, end, "unlabelled markers")

    count, end = _section(reader, sized, "rigid bodies", _RIGID_BODY_DATA)
    pos = reader.need(_RIGID_BODY_DATA * count, "rigid bodies")
    rigid_bodies = np.frombuffer(data, dtype=RIGID_BODY_DTYPE, count=count, offset=pos) if count else _NO_BODIES
    _end_section(reader, end, "rigid bodies")

    skeletons, end = _section(reader, sized, "skeletons", 8)
    if end is not None:
        reader.pos = end
    else:
        for _ in range(skeletons):
            reader.skip(4, "skeleton id")
            reader.skip(_RIGID_BODY_DATA * reader.count("skeleton bones", _RIGID_BODY_DATA), "skeleton bones")

    assets = 0
    if sized:
        assets, end = _section(reader, sized, "assets", 12)
        reader.pos = end

    count, end = _section(reader, sized, "labelled markers", LABELLED_DTYPE.itemsize)
    pos = reader.need(count * LABELLED_DTYPE.itemsize, "labelled markers")
    if count:
        records = np.frombuffer(data, dtype=LABELLED_DTYPE, count=count, offset=pos)
        labelled = LabelledMarkers(records["id"].copy(), _as_float64(records["pos"]),
                                   _as_float64(records["size"]), records["params"].copy(),
                                   _as_float64(records["residual"]))
    else:
        labelled = EMPTY_LABELLED
    _end_section(reader, end, "labelled markers")

    force_plates, end = _section(reader, sized, "force plates", 8)
    if end is not None:
        reader.pos = end
    else:
        for _ in range(force_plates):
            _walk_channels(reader, "force plate")

    devices, end = _section(reader, sized, "devices", 8)
    if end is not None:
        reader.pos = end
    else:
        for _ in range(devices):
            _walk_channels(reader, "device")

    pos = reader.need(_SUFFIX.size, "frame suffix")
    timecode, timecode_sub, timestamp, mid_exposure, received, transmit = _SUFFIX.unpack_from(data, pos)
    precision_seconds = precision_fraction = None
    if sized:
        precision_seconds, precision_fraction = _PRECISION.unpack_from(data, reader.need(_PRECISION.size,
                                                                                         "precision timestamp"))
    params = reader.u16("frame params")
    left = reader.end - reader.pos
    if left == 4:
        reader.skip(4, "end-of-data tag")
    elif left:
        raise _fail("oversized", f"frame {number}: {left} bytes after the frame params (an end-of-data tag is 4)")
    return MocapFrame(number, tuple(marker_sets), unlabelled, labelled, rigid_bodies, skeletons, assets,
                      force_plates, devices, timecode, timecode_sub, timestamp, mid_exposure, received, transmit,
                      precision_seconds, precision_fraction, params)


def apply_occlusion(frame: MocapFrame, definitions: ModelDefinitions) -> tuple:
    """The frame's marker sets with every labelled marker that is flagged occluded made missing (NaN) in the marker
    set of its model (the set named like the rigid body, skeleton or asset whose id is the label's model id; marker
    id k is the set's k-th marker)."""
    labelled = frame.labelled
    if not len(labelled) or not labelled.occluded.any():
        return frame.marker_sets
    occluded_ids = labelled.ids[labelled.occluded]
    out = []
    for name, positions in frame.marker_sets:
        model_id = definitions.model_ids.get(name)
        if model_id is not None:
            hits = occluded_ids[(occluded_ids >> 16) == model_id] & 0xFFFF
            rows = hits[(hits >= 1) & (hits <= len(positions))].astype(int) - 1
            if len(rows):
                positions = positions.copy()
                positions[rows] = np.nan
        out.append((name, positions))
    return tuple(out)


def encode_frame(number: int, marker_sets=(), *, labelled: LabelledMarkers | None = None, unlabelled=None,
                 timestamp: float = 0.0, params: int = 0, timecode: int = 0, timecode_sub: int = 0,
                 ticks=(0, 0, 0), precision=(0, 0), version=(3, 0, 0, 0)) -> bytes:
    """Message 7 with marker sets (``(name, (N, 3) positions)`` pairs; a missing marker is written as (0, 0, 0),
    as a marker-set reader takes it), optional labelled and unlabelled markers, no rigid bodies, skeletons,
    assets, force plates or devices, and the end-of-data tag."""
    version = check_version(version)
    sized = version >= (4, 1)

    def section(count: int, body: bytes) -> bytes:
        return _I32.pack(count) + (_I32.pack(len(body)) if sized else b"") + body

    parts = [_I32.pack(int(number))]
    body = []
    for name, positions in marker_sets:
        positions = np.nan_to_num(np.asarray(positions, dtype=np.float64).reshape(-1, 3), nan=0.0)
        body.append(_cstring(name) + _I32.pack(len(positions)) + positions.astype("<f4").tobytes())
    parts.append(section(len(marker_sets), b"".join(body)))
    other = np.zeros((0, 3)) if unlabelled is None else np.asarray(unlabelled, dtype=np.float64).reshape(-1, 3)
    parts.append(section(len(other), other.astype("<f4").tobytes()))
    parts.append(section(0, b""))  # rigid bodies
    parts.append(section(0, b""))  # skeletons
    if sized:
        parts.append(section(0, b""))  # assets
    if labelled is None or not len(labelled):
        parts.append(section(0, b""))
    else:
        records = np.zeros(len(labelled), dtype=LABELLED_DTYPE)
        records["id"] = labelled.ids
        records["pos"] = np.nan_to_num(labelled.positions, nan=0.0)
        records["size"] = labelled.sizes
        records["params"] = labelled.params
        records["residual"] = labelled.residuals
        parts.append(section(len(records), records.tobytes()))
    parts.append(section(0, b""))  # force plates
    parts.append(section(0, b""))  # devices
    parts.append(_SUFFIX.pack(timecode, timecode_sub, float(timestamp), *ticks))
    if sized:
        parts.append(_PRECISION.pack(*precision))
    parts.append(_U16.pack(params) + _I32.pack(0))
    return encode_message(NAT_FRAMEOFDATA, b"".join(parts))


# ------------------------------------------------------------------------------------------ client requests
def encode_message(message_id: int, payload: bytes = b"") -> bytes:
    if len(payload) > MAX_PAYLOAD:
        raise UsageError(f"a NatNet message holds at most {MAX_PAYLOAD} payload bytes, this one {len(payload)}")
    return HEADER.pack(message_id, len(payload)) + payload


def encode_connect(app_name: str = "streamer", app_version=(0, 1, 0, 0), natnet_version=(3, 0, 0, 0)) -> bytes:
    """The connect request in NatNetLib's form (name, app version, NatNet version)."""
    return encode_message(NAT_CONNECT, _name_field(app_name) + bytes(app_version) + bytes(natnet_version))


def encode_request_model_definitions() -> bytes:
    return encode_message(NAT_REQUEST_MODELDEF)


def encode_keep_alive() -> bytes:
    return encode_message(NAT_KEEPALIVE)


def encode_echo_request(client_time: int) -> bytes:
    return encode_message(NAT_ECHOREQUEST, struct.pack("<Q", client_time))


def decode_connect(payload) -> tuple[str, tuple | None, tuple | None]:
    """``(client name, app version, NatNet version)`` of a connect (or discovery) request; versions None when the
    client sent a shorter payload (the `natnet` package sends ``"Ping"``)."""
    payload = bytes(payload)
    name = payload[:NAME_FIELD].split(b"\0", 1)[0].decode("utf-8", "replace")
    if len(payload) >= NAME_FIELD + 8:
        return name, tuple(payload[NAME_FIELD:NAME_FIELD + 4]), tuple(payload[NAME_FIELD + 4:NAME_FIELD + 8])
    return name, None, None


def _cstring(text: str) -> bytes:
    raw = str(text).encode("utf-8")
    if b"\0" in raw:
        raise UsageError(f"a NatNet name cannot hold a NUL: {text!r}")
    return raw + b"\0"


def _name_field(text: str) -> bytes:
    raw = str(text).encode("utf-8")[:NAME_FIELD - 1]
    return raw + b"\0" * (NAME_FIELD - len(raw))
