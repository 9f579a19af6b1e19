"""C3D take codec: a pure-numpy reader and writer of the 3D point part of C3D files.

Reading
    * Processor types Intel (little-endian IEEE), MIPS/SGI (big-endian IEEE) and DEC (little-endian integers,
      VAX F-floats) are all decoded.
    * Integer point data (POINT:SCALE > 0: coordinates are int16 times the scale) and float point data
      (POINT:SCALE < 0: float32 coordinates as they are).
    * A point is missing when its residual word is negative **or** any of its coordinates is NaN (writers differ:
      some mark gaps with residual -1, ezc3d writes NaN coordinates with residual 0).
    * Analog samples stored between the point frames (header word 3 per frame) are skipped, not decoded.
    * Marker names come from POINT:LABELS, LABELS2, LABELS3 ... in that order; rate from POINT:RATE (else the
      header); units from POINT:UNITS (``mm``, ``cm``, ``m``, ``in``; absent means ``mm``).
    * Frame numbers: ``Take.first_frame`` is the header's (1-based) first frame, or TRIAL:ACTUAL_START_FIELD when
      the 16-bit header field is too small for it; C3D has no time stamps, so ``Take.start_time`` is
      ``(first_frame - 1) / rate`` (the convention of TRC exporters: frame 1 at time 0).
    * The file's details go to ``Take.meta``: ``dtype`` (``"float32"`` or ``"int16"``: the stored precision),
      ``c3d_scale`` (POINT:SCALE), ``c3d_processor`` (``"intel"``, ``"dec"``, ``"mips"``) and
      ``c3d_analog_per_frame`` (analog samples skipped per frame).

Writing
    Intel processor type, float32 (POINT:SCALE -1) or int16 points (positive scale chosen from the data),
    no analog channels. A missing point is written as coordinates 0 with residual -1; present points get
    residual 0. The standard fields are filled (POINT:USED/LABELS[2..]/RATE/SCALE/UNITS/DATA_START/FRAMES,
    ANALOG:USED, TRIAL:ACTUAL_START_FIELD/ACTUAL_END_FIELD) and a private STREAMER group keeps, as text, what the
    16-bit header cannot hold exactly: the first frame number, the frame count and the start time. A reader of
    ours uses those only when they agree with the header, so a file cropped by another tool is read by its header.

Both directions are pure: :func:`decode_c3d` takes bytes, :func:`encode_c3d` returns bytes; file I/O is in
:mod:`streamer.formats.takes`. Errors are :class:`~streamer.errors.TakeFormatError` naming the source.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from streamer.core.take import UNIT_TO_MM, Take, duplicate_names
from streamer.errors import TakeFormatError
from streamer.formats._cells import decode_guarded

BLOCK = 512
#: Second byte of the header and of the parameter section: the C3D key.
C3D_KEY = 0x50
PROCESSORS = {84: "intel", 85: "dec", 86: "mips"}
#: POINT:UNITS spellings seen in files -> Take units.
_UNIT_ALIASES = {"mm": "mm", "millimeters": "mm", "millimetres": "mm", "cm": "cm", "m": "m", "meters": "m",
                 "metres": "m", "in": "in", "inch": "in", "inches": "in"}
#: Labels per LABELS/LABELSn parameter (one dimension of a parameter is one byte).
_MAX_LABELS_PER_PARAM = 255
#: A parameter's data plus its bookkeeping must fit the signed 16-bit "offset to next" field.
_MAX_PARAM_DATA = 32000
#: The C3D manual allows parameter arrays of up to 7 dimensions.
_MAX_DIMENSIONS = 7
_INT16_LIMIT = 32000  # largest |int16| the integer writer uses, a little below 32767 for rounding headroom


class _Malformed(Exception):
    """Internal: the bytes are not a valid C3D; the message is the problem text."""


# ----------------------------------------------------------------------------------------------- number decoding

class _Numbers:
    """Decodes the processor's int16 / uint16 / float32 from bytes (scalars and whole arrays)."""

    def __init__(self, processor: str):
        self.processor = processor
        endian = ">" if processor == "mips" else "<"
        self.i2 = np.dtype(endian + "i2")
        self.u2 = np.dtype(endian + "u2")
        self.f4 = np.dtype(endian + "f4")

    def floats(self, buf, count: int | None = None, offset: int = 0) -> np.ndarray:
        """float64 array of ``count`` float32 values from ``buf`` at ``offset`` (all when count is None)."""
        if count is None:
            count = (len(buf) - offset) // 4
        if self.processor != "dec":
            return np.frombuffer(buf, self.f4, count, offset).astype(np.float64)
        # VAX F-float: word 0 holds sign, exponent and the high fraction bits, word 1 the low fraction bits;
        # swapping the words gives IEEE's bit layout with an exponent 2 too large (bias 128 and a 0.1f mantissa).
        words = np.frombuffer(buf, "<u2", 2 * count, offset).reshape(count, 2).astype(np.uint32)
        bits = (words[:, 0] << 16) | words[:, 1]
        values = bits.view(np.float32).astype(np.float64) / 4.0
        zero_exponent = (bits & 0x7F800000) == 0
        values[zero_exponent] = 0.0
        values[zero_exponent & (bits >= 0x80000000)] = np.nan  # VAX's "reserved operand": no number
        return values

    def point_block(self, buf, offset: int, n_frames: int, frame_words: int, keep: int, is_float: bool):
        """(n_frames, keep) float64: the first ``keep`` words of each ``frame_words``-word frame (the analog
        samples after them are sliced off before any conversion)."""
        if not is_float:
            words = np.frombuffer(buf, self.i2, n_frames * frame_words, offset).reshape(n_frames, frame_words)
            return words[:, :keep].astype(np.float64)
        if self.processor != "dec":
            words = np.frombuffer(buf, self.f4, n_frames * frame_words, offset).reshape(n_frames, frame_words)
            return words[:, :keep].astype(np.float64)
        halves = np.frombuffer(buf, "<u2", 2 * n_frames * frame_words, offset).reshape(n_frames, 2 * frame_words)
        return self.floats(np.ascontiguousarray(halves[:, :2 * keep]).tobytes()).reshape(n_frames, keep)

    def float(self, buf, offset: int) -> float:
        return float(self.floats(buf, 1, offset)[0])

    def ints(self, buf, count: int, offset: int = 0) -> np.ndarray:
        return np.frombuffer(buf, self.i2, count, offset)

    def word(self, buf, offset: int) -> int:
        """Unsigned 16-bit word."""
        return int(np.frombuffer(buf, self.u2, 1, offset)[0])


# ------------------------------------------------------------------------------------------------ parameter section

def _parse_parameters(data: bytes, numbers: _Numbers, start: int, end: int) -> dict[str, dict[str, object]]:
    """{GROUP: {PARAM: value}} from the parameter section ``data[start:end]`` (after its 4-byte header).

    Values: a str (1-D char), a list of str (2-D char), or a numpy array (numbers, Fortran dimension order
    reversed to C order; a scalar is a 0-d array).
    """
    groups: dict[int, str] = {}
    params: list[tuple[int, str, object]] = []
    pos = start
    while pos + 2 <= end:
        name_len = abs(struct.unpack_from("b", data, pos)[0])  # negative length = locked
        if name_len == 0:
            break
        group_id = struct.unpack_from("b", data, pos + 1)[0]
        name_start = pos + 2
        if name_start + name_len + 2 > end:
            raise _Malformed(f"parameter section: record at byte {pos} runs past the section")
        name = data[name_start:name_start + name_len].decode("latin-1").strip().upper()
        offset_pos = name_start + name_len
        next_offset = int(numbers.ints(data, 1, offset_pos)[0])
        body = offset_pos + 2
        if group_id < 0:
            groups[-group_id] = name
        elif group_id > 0:
            params.append((group_id, name, _parse_value(data, numbers, body, end, name)))
        if next_offset == 0:
            break
        if next_offset < 0:
            # Offsets are positive in every writer we know; a negative one would make the walk loop or go back.
            raise _Malformed(f"parameter section: parameter {name!r} points backwards ({next_offset})")
        pos = offset_pos + next_offset
    result: dict[str, dict[str, object]] = {name: {} for name in groups.values()}
    for group_id, name, value in params:
        group = groups.get(group_id, f"#{group_id}")
        result.setdefault(group, {})[name] = value
    return result


def _parse_value(data: bytes, numbers: _Numbers, pos: int, end: int, name: str):
    if pos + 2 > end:
        raise _Malformed(f"parameter section: parameter {name!r} is cut off")
    dtype_code, ndims = struct.unpack_from("bB", data, pos)
    pos += 2
    if pos + ndims > end:
        raise _Malformed(f"parameter section: parameter {name!r} is cut off")
    if ndims > _MAX_DIMENSIONS:
        raise _Malformed(f"parameter section: parameter {name!r} has {ndims} dimensions (at most "
                         f"{_MAX_DIMENSIONS})")
    dims = list(data[pos:pos + ndims])
    pos += ndims
    size = {-1: 1, 1: 1, 2: 2, 4: 4}.get(dtype_code)
    if size is None:
        raise _Malformed(f"parameter section: parameter {name!r} has unknown data type {dtype_code}")
    count = math.prod(dims) if dims else 1
    nbytes = count * size
    if pos + nbytes > end:
        raise _Malformed(f"parameter section: parameter {name!r} data runs past the section")
    raw = data[pos:pos + nbytes]
    if dtype_code == -1:
        if not dims:
            return raw.decode("latin-1")
        width = dims[0]
        strings = [_decode_text(raw[i:i + width]) for i in range(0, nbytes, width)] if width else [""] * (
            math.prod(dims[1:]))
        return strings[0] if ndims == 1 else strings
    if dtype_code == 1:
        values = np.frombuffer(raw, np.int8)
    elif dtype_code == 2:
        values = numbers.ints(raw, count)
    else:
        values = numbers.floats(raw, count)
    return values.reshape(dims[::-1]) if dims else values.reshape(())


def _decode_text(raw: bytes) -> str:
    raw = raw.rstrip(b" \x00")
    try:
        return raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        return raw.decode("latin-1").strip()


def _first_number(params, group: str, name: str):
    value = params.get(group, {}).get(name)
    if isinstance(value, np.ndarray) and value.size:
        return value.reshape(-1)[0]
    return None


def _as_uint16(value) -> int:
    # 16-bit counts are stored in signed parameters; writers let them wrap past 32767.
    return int(value) & 0xFFFF


def _trial_field(params, name: str) -> int | None:
    value = params.get("TRIAL", {}).get(name)
    if not isinstance(value, np.ndarray) or value.size < 2:
        return None
    low, high = (int(v) & 0xFFFF for v in value.reshape(-1)[:2])
    return low + (high << 16)


def _private(params, name: str) -> str | None:
    value = params.get("STREAMER", {}).get(name)
    return value if isinstance(value, str) else None


# ------------------------------------------------------------------------------------------------------ reading

def decode_c3d(data: bytes, source: str = "<bytes>") -> Take:
    """The take in C3D ``data``; raises :class:`TakeFormatError` (naming ``source``) when it is not a valid one."""
    raw = memoryview(data).tobytes() if not isinstance(data, bytes) else data
    return decode_guarded(source, "C3D file", _decode, raw, expected=(_Malformed,))


def _decode(data: bytes) -> Take:
    """The steps of reading a C3D: header, parameters, the points' layout, the frame span, the point block."""
    header, numbers, params = _header_and_parameters(data)
    n_points, scale, rate = _point_layout(header, params)
    units = _units(params)
    markers = _labels(params, n_points)
    first_frame, n_frames, start_time = _frame_span(header, params, rate)
    frames = _read_points(data, header, numbers, n_points, n_frames, scale, first_frame)
    meta = {
        "source_format": "c3d",
        "dtype": "float32" if scale < 0 else "int16",
        "c3d_scale": scale,
        "c3d_processor": numbers.processor,
        "c3d_analog_per_frame": header.analog_per_frame,
    }
    return Take(markers=markers, frames=frames, rate=rate, units=units, start_time=start_time,
                first_frame=first_frame, meta=meta)


@dataclass(frozen=True)
class _Header:
    """The fields of the 512-byte header the reader uses (``param_start``: byte offset of the parameters)."""

    param_start: int
    points: int
    analog_per_frame: int
    first: int
    last: int
    scale: float
    data_block: int
    rate: float


def _header_and_parameters(data: bytes) -> tuple[_Header, _Numbers, dict]:
    """The header, the number format its processor type names, and the parsed parameter groups."""
    if not data:
        raise _Malformed("empty file")
    if len(data) < BLOCK:
        raise _Malformed(f"truncated header: {len(data)} bytes, a C3D header has {BLOCK}")
    if data[1] != C3D_KEY:
        raise _Malformed(f"not a C3D file (byte 2 is 0x{data[1]:02x}, expected 0x{C3D_KEY:02x})")
    param_block = data[0]
    param_start = (param_block - 1) * BLOCK
    if param_block < 2 or param_start + 4 > len(data):
        raise _Malformed(f"parameter section (block {param_block}) is not in the file")
    n_param_blocks, processor_code = data[param_start + 2], data[param_start + 3]
    if processor_code not in PROCESSORS:
        raise _Malformed(f"unknown processor type {processor_code} (known: 84 Intel, 85 DEC, 86 MIPS)")
    numbers = _Numbers(PROCESSORS[processor_code])
    param_end = min(len(data), param_start + max(n_param_blocks, 1) * BLOCK)
    params = _parse_parameters(data, numbers, param_start + 4, param_end)
    header = _Header(param_start=param_start, points=numbers.word(data, 2), analog_per_frame=numbers.word(data, 4),
                     first=numbers.word(data, 6), last=numbers.word(data, 8), scale=numbers.float(data, 12),
                     data_block=numbers.word(data, 16), rate=numbers.float(data, 20))
    return header, numbers, params


def _point_layout(header: _Header, params) -> tuple[int, float, float]:
    """(point count, scale (negative: float data), frame rate): the parameters', else the header's."""
    used = _first_number(params, "POINT", "USED")
    n_points = header.points if used is None else _as_uint16(used)
    if used is not None and n_points != header.points:
        raise _Malformed(f"inconsistent point count: header says {header.points}, POINT:USED says {n_points}")
    scale = _first_number(params, "POINT", "SCALE")
    scale = header.scale if scale is None else float(scale)
    if not math.isfinite(scale) or scale == 0:
        raise _Malformed(f"point scale is {scale}; it must be non-zero (negative: float data)")
    rate = _first_number(params, "POINT", "RATE")
    rate = header.rate if rate is None else float(rate)
    if not (math.isfinite(rate) and rate > 0):
        raise _Malformed(f"frame rate is {rate}; it must be positive")
    return n_points, scale, rate


def _frame_span(header: _Header, params, rate: float) -> tuple[int, int, float]:
    """(first frame number, frame count, start time): our own exact record when it still fits the header."""
    first_frame, n_frames = _frame_range(params, header.first, header.last)
    start_time = (first_frame - 1) / rate
    exact = _exact_range(params, header.first, header.last)
    if exact is not None:
        first_frame, n_frames, exact_start = exact
        start_time = (first_frame - 1) / rate if exact_start is None else exact_start
    return first_frame, n_frames, start_time


def _read_points(data: bytes, header: _Header, numbers: _Numbers, n_points: int, n_frames: int, scale: float,
                 first_frame: int) -> np.ndarray:
    """(T, K, 3) the point block's coordinates, NaN where a point is missing (negative residual or NaN)."""
    is_float = scale < 0
    word_size = 4 if is_float else 2
    frame_words = 4 * n_points + header.analog_per_frame
    frame_bytes = frame_words * word_size
    data_start = (header.data_block - 1) * BLOCK
    if header.data_block < 1 or data_start > len(data):
        raise _Malformed(f"data section (block {header.data_block}) is beyond the end of the file "
                         f"({len(data)} bytes)")
    if data_start < header.param_start + 4:
        raise _Malformed(f"data section (block {header.data_block}) overlaps the header or the parameters")
    available = (len(data) - data_start) // frame_bytes if frame_bytes else n_frames
    if available < n_frames:
        raise _Malformed(
            f"truncated data: header says {n_frames} frames ({first_frame}..{first_frame + n_frames - 1}) of "
            f"{frame_bytes} bytes, the file holds {available} complete frames")
    points = numbers.point_block(data, data_start, n_frames, frame_words, 4 * n_points, is_float)
    points = points.reshape(n_frames, n_points, 4)
    xyz = points[..., :3] if is_float else points[..., :3] * scale
    missing = (points[..., 3] < 0) | np.isnan(xyz).any(axis=2)
    return np.where(missing[..., None], np.nan, xyz)


def _units(params) -> str:
    value = params.get("POINT", {}).get("UNITS")
    if isinstance(value, list):
        value = value[0] if value else None
    if value is None or not value.strip():
        return "mm"  # the C3D default
    unit = _UNIT_ALIASES.get(value.strip().lower())
    if unit is None:
        raise _Malformed(f"POINT:UNITS is {value.strip()!r}; known: {', '.join(UNIT_TO_MM)}")
    return unit


def _labels(params, n_points: int) -> tuple[str, ...]:
    point = params.get("POINT", {})
    labels: list[str] = []
    for index in range(1, 1000):
        name = "LABELS" if index == 1 else f"LABELS{index}"
        if name not in point:
            break
        value = point[name]
        labels.extend([value] if isinstance(value, str) else list(value) if isinstance(value, list) else [])
    if len(labels) < n_points:
        labels.extend([""] * (n_points - len(labels)))
    # Blank or absent labels get a stable placeholder so the take still has one name per point.
    labels = [label or f"point_{i + 1}" for i, label in enumerate(labels[:n_points])]
    dup = duplicate_names(labels)
    if dup:
        raise _Malformed(f"duplicate marker labels: {', '.join(dup)}")
    return tuple(labels)


def _frame_range(params, header_first: int, header_last: int) -> tuple[int, int]:
    """(first frame number, frame count) from the header, with TRIAL's 32-bit fields where 16 bits overflow."""
    first, last = header_first, header_last
    trial_start, trial_end = _trial_field(params, "ACTUAL_START_FIELD"), _trial_field(params, "ACTUAL_END_FIELD")
    if trial_start is not None and trial_start > 0xFFFF:
        first = trial_start
    if trial_end is not None and trial_end >= first and (header_last == 0xFFFF or trial_end > 0xFFFF):
        last = trial_end
    if last < first - 1:
        raise _Malformed(f"last frame {last} is before first frame {first}")
    return first, last - first + 1


def _exact_range(params, header_first: int, header_last: int) -> tuple[int, int, float | None] | None:
    """(first frame, frame count, start time or None) from our private STREAMER group, or None when it is absent,
    unreadable, or no longer agrees with the header (another tool may have cropped the file)."""
    first_text, count_text = _private(params, "FIRST_FRAME"), _private(params, "FRAMES")
    if first_text is None or count_text is None:
        return None
    try:
        first, count = int(first_text), int(count_text)
        start_text = _private(params, "START_TIME")
        start = float(start_text) if start_text is not None else None
    except ValueError:
        return None
    if count < 0 or _header_range(first, count) != (header_first, header_last):
        return None
    return first, count, start if start is None or math.isfinite(start) else None


def _header_range(first: int, n_frames: int) -> tuple[int, int]:
    """The 16-bit header's (first, last) frame words our writer stores for a take: saturated to 1..65535, and
    last = first - 1 for an empty take."""
    header_first = min(max(first, 1), 0xFFFF)
    if n_frames == 0:
        return header_first, header_first - 1
    return header_first, min(max(first + n_frames - 1, header_first), 0xFFFF)


# ------------------------------------------------------------------------------------------------------ writing

def encode_c3d(take: Take, dtype=np.float32, source: str = "<bytes>") -> bytes:
    """The C3D bytes of ``take`` (Intel; ``dtype`` float32 or int16 points). Raises TakeFormatError when the take
    does not fit C3D (labels over 255 bytes, more than 65535 markers, coordinates beyond float32)."""
    if take.n_markers > 0xFFFF:
        raise TakeFormatError(source, f"C3D holds at most 65535 markers, the take has {take.n_markers}")
    block, scale = _point_block(take, np.dtype(dtype), source)
    labels = _label_bytes(take.markers, source)
    groups = _parameter_groups(take, scale, labels)
    section = _parameter_section(groups, data_start_block=0)
    n_blocks = -(-(4 + len(section)) // BLOCK)
    if n_blocks > 255:
        raise TakeFormatError(source, f"the C3D parameter section would need {n_blocks} blocks (at most 255)")
    data_block = 2 + n_blocks
    # Written again now that DATA_START is known (its length does not change).
    section = _parameter_section(groups, data_start_block=data_block)
    param_bytes = bytes([1, C3D_KEY, n_blocks, 84]) + section
    param_bytes += bytes(n_blocks * BLOCK - len(param_bytes))
    body = block.tobytes()
    body += bytes(-len(body) % BLOCK)
    return _header_bytes(take, scale, data_block) + param_bytes + body


def _point_block(take: Take, dtype: np.dtype, source: str) -> tuple[np.ndarray, float]:
    """((T, K, 4) the point records, the scale): float32 (scale -1) or int16 scaled to the largest coordinate,
    the fourth word -1 for a missing point."""
    n_frames, n_points = take.n_frames, take.n_markers
    present = take.present
    frames = np.where(present[..., None], take.frames, 0.0)
    if dtype == np.float32:
        scale = -1.0
        coords = frames.astype(np.float32)
        if not np.isfinite(coords).all():
            raise TakeFormatError(source, "coordinates beyond the float32 range cannot be written to C3D")
        block = np.empty((n_frames, n_points, 4), "<f4")
        block[..., :3] = coords
        block[..., 3] = np.where(present, 0.0, -1.0)
    elif dtype == np.int16:
        largest = float(np.abs(frames).max()) if frames.size else 0.0
        # The file stores the scale as float32: quantise with exactly the value a reader will multiply by.
        scale = float(np.float32(largest / _INT16_LIMIT)) if largest > 0 else 1.0
        block = np.empty((n_frames, n_points, 4), "<i2")
        block[..., :3] = np.rint(frames / scale)
        block[..., 3] = np.where(present, 0, -1)
    else:
        raise TakeFormatError(source, f"C3D points are float32 or int16, not {dtype}")
    return block, scale


def _label_bytes(markers, source: str) -> list[bytes]:
    """The markers' names as C3D labels (UTF-8, at most 255 bytes, that a reader gives back as they are)."""
    unreadable = [m for m in markers if not m or m != m.strip() or "\x00" in m]
    if unreadable:
        # A reader strips label padding, so these names would not come back as they are.
        raise TakeFormatError(source, f"marker name {unreadable[0]!r} cannot be a C3D label "
                                      "(empty, padded with spaces, or holding NUL)")
    labels = [m.encode("utf-8") for m in markers]
    too_long = [m for m, b in zip(markers, labels) if len(b) > 255]
    if too_long:
        raise TakeFormatError(source, f"C3D labels are at most 255 bytes; too long: {too_long[0][:40]!r}...")
    return labels


def _parameter_groups(take: Take, scale: float, labels: list[bytes]) -> list:
    """POINT (with the labels split over LABELS, LABELS2, ... as the standard allows), ANALOG, TRIAL (32-bit
    frame range) and our private STREAMER group (the exact first frame, count and start time)."""
    n_frames, n_points = take.n_frames, take.n_markers
    first, last = take.first_frame, take.first_frame + n_frames - 1
    point = [
        _int_param("USED", [n_points]),
        _int_param("FRAMES", [min(n_frames, 0xFFFF)]),
        _int_param("DATA_START", [0]),  # patched by _parameter_section once the section's length is known
        _float_param("SCALE", [scale]),
        _float_param("RATE", [take.rate]),
        _char_param("UNITS", [take.units.encode("ascii")]),
    ]
    width = max([len(b) for b in labels] + [1])
    per_param = max(1, min(_MAX_LABELS_PER_PARAM, _MAX_PARAM_DATA // width))
    for index, chunk_start in enumerate(range(0, max(n_points, 1), per_param)):
        name = "LABELS" if index == 0 else f"LABELS{index + 1}"
        point.append(_char_param(name, labels[chunk_start:chunk_start + per_param], width, array=True))
    analog = [_int_param("USED", [0]), _float_param("RATE", [take.rate])]
    trial = []
    if first >= 1:
        trial = [_int_param("ACTUAL_START_FIELD", [first & 0xFFFF, first >> 16]),
                 _int_param("ACTUAL_END_FIELD", [max(last, 0) & 0xFFFF, max(last, 0) >> 16])]
    private = [_char_param(name, [repr(value).encode("ascii")]) for name, value in
               (("FIRST_FRAME", first), ("FRAMES", n_frames), ("START_TIME", float(take.start_time)))]
    return [("POINT", point), ("ANALOG", analog), ("TRIAL", trial), ("STREAMER", private)]


def _header_bytes(take: Take, scale: float, data_block: int) -> bytes:
    """The 512-byte header (Intel words)."""
    header = np.zeros(BLOCK // 2, "<u2")
    header[0] = 2 | (C3D_KEY << 8)
    header[1] = take.n_markers
    header[2] = 0  # no analog samples
    header[3], header[4] = _header_range(take.first_frame, take.n_frames)
    header[5] = 0  # max interpolation gap
    header[6:8] = np.frombuffer(struct.pack("<f", scale), "<u2")
    header[8] = data_block
    header[9] = 0  # analog samples per channel per frame
    header[10:12] = np.frombuffer(struct.pack("<f", take.rate), "<u2")
    return header.tobytes()


def _int_param(name: str, values) -> tuple:
    raw = np.asarray(values, dtype=np.int64).astype(np.uint16).astype("<u2").tobytes()
    return name, 2, [len(values)], raw


def _float_param(name: str, values) -> tuple:
    return name, 4, [len(values)], np.asarray(values, "<f4").tobytes()


def _char_param(name: str, strings: list[bytes], width: int | None = None, *, array: bool = False) -> tuple:
    """A char parameter: one string (1-D, ``array`` False) or an array of ``width``-padded strings (2-D)."""
    width = max([len(s) for s in strings] + [1]) if width is None else width
    raw = b"".join(s.ljust(width, b" ") for s in strings)
    return name, -1, [width, len(strings)] if array else [width], raw


def _parameter_section(groups, data_start_block: int) -> bytes:
    """Group and parameter records. Every record points at the next one; the section ends with zero bytes (a
    record of name length 0 and offset 0), which stops readers that look for either convention."""
    out = bytearray()
    for group_id, (group_name, params) in enumerate(groups, start=1):
        out += _record(group_name, -group_id, b"\x00")  # no description
        for name, type_code, dims, raw in params:
            if name == "DATA_START" and group_name == "POINT":
                raw = struct.pack("<H", data_start_block)
            body = struct.pack("bB", type_code, len(dims)) + bytes(dims) + raw + b"\x00"
            out += _record(name, group_id, body)
    return bytes(out) + bytes(4)


def _record(name: str, group_id: int, body: bytes) -> bytes:
    encoded = name.encode("ascii")
    return struct.pack("bb", len(encoded), group_id) + encoded + struct.pack("<h", 2 + len(body)) + body
