"""Take files: read and write a :class:`~streamer.core.take.Take` as C3D, TRC, CSV or NPZ, chosen by extension.

    take = read_take("JawMoCap.c3d")
    write_take(take, "jaw.csv")                 # numbers that read back to the same float64
    write_take(take, "jaw.trc", dtype="float32")

Every format keeps the marker order, the frame count, the rate, the units, the first frame number and the start
time; a missing marker (NaN) stays missing. Format details go to ``Take.meta`` on reading: ``source_format``
(``"c3d"``, ``"trc"``, ``"csv"``, ``"npz"``), ``dtype`` (the stored precision: ``"float32"``, ``"float64"`` or, for
integer C3D, ``"int16"``) and for C3D also ``c3d_scale``, ``c3d_processor``, ``c3d_analog_per_frame``.

``write_take(..., dtype=None)`` writes C3D as float32, and the other formats at float32 when the take was read
from float32 data (``meta["dtype"] == "float32"``), else float64. Explicit ``dtype``: ``float32`` or ``float64``
for TRC, CSV and NPZ; ``float32`` or ``int16`` (integer points, scale chosen from the data) for C3D. Files are
written to a temporary name beside the target and renamed, so a failed write never leaves half a file.

CSV layout (one row per frame, comma-separated, UTF-8)::

    # streamer take: rate=60.0 units=mm first_frame=1 start_time=0.0
    frame,time,ForeHead_M_x,ForeHead_M_y,ForeHead_M_z,ForeHead_L_x,...
    1,0.0,141.2384,841.5566,34.8062,184.0433,...
    2,0.016666666666666666,,,,184.1002,...

* The first line(s) starting with ``#`` carry ``key=value`` pairs: ``rate`` (frames per second) and ``units``
  (``mm``, ``cm``, ``m`` or ``in``) are required; ``first_frame`` and ``start_time`` are used only when the file has
  no data rows (otherwise the first row's ``frame`` and ``time`` are).
* The header row is ``frame,time`` and then ``<Marker>_x,<Marker>_y,<Marker>_z`` for each marker in order (a name
  holding a comma or a quote is quoted as CSV does).
* An empty cell or ``nan`` is missing; a marker is missing as a whole when any of its three cells is.

NPZ layout (``numpy.savez``; loaded with ``allow_pickle=False``): ``markers`` (K,) str, ``frames`` (T, K, 3) float32
or float64 with NaN for missing, ``rate`` float, ``units`` str, ``start_time`` float, ``first_frame`` int (all
scalars as 0-d arrays).

Errors: a file that cannot be read, is not of its format, or is truncated or inconsistent raises
:class:`~streamer.errors.TakeFormatError` (``.path``, ``.problem``), as does a take the format cannot hold (e.g. a
C3D label over 255 bytes); an unknown extension or a wrong ``dtype`` raises :class:`~streamer.errors.UsageError`.
"""

from __future__ import annotations

import csv
import io
import math
import re
import zipfile
from pathlib import Path

import numpy as np

from streamer.core.take import UNIT_TO_MM, Take, duplicate_names
from streamer.errors import TakeFormatError, UsageError
from streamer.formats._cells import CellError, decode_guarded, decode_text, encode_rows, parse_table
from streamer.formats._files import write_atomically
from streamer.formats.c3d import decode_c3d, encode_c3d
from streamer.formats.trc import decode_trc, encode_trc

#: File extensions :func:`read_take` and :func:`write_take` know, lower case with the dot.
TAKE_EXTENSIONS = (".c3d", ".trc", ".csv", ".npz")
#: Precisions each format can be written at.
_WRITE_DTYPES = {
    ".c3d": (np.dtype(np.float32), np.dtype(np.int16)),
    ".trc": (np.dtype(np.float32), np.dtype(np.float64)),
    ".csv": (np.dtype(np.float32), np.dtype(np.float64)),
    ".npz": (np.dtype(np.float32), np.dtype(np.float64)),
}
_NPZ_KEYS = ("markers", "frames", "rate", "units", "start_time", "first_frame")


def read_take(path) -> Take:
    """The take stored at ``path`` (format from the extension, see :data:`TAKE_EXTENSIONS`)."""
    path = Path(path)
    extension = _extension(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise TakeFormatError(path, f"cannot read the file: {exc.strerror or exc}") from exc
    decoder = {".c3d": decode_c3d, ".trc": decode_trc, ".csv": decode_csv, ".npz": decode_npz}[extension]
    return decoder(data, str(path))


def write_take(take: Take, path, *, dtype=None) -> None:
    """Write ``take`` to ``path`` in the format of its extension, at ``dtype`` precision (see the module doc)."""
    if not isinstance(take, Take):
        raise UsageError(f"write_take needs a Take, got {type(take).__name__}")
    path = Path(path)
    extension = _extension(path)
    dtype = _write_dtype(take, extension, dtype)
    encoder = {".c3d": encode_c3d, ".trc": encode_trc, ".csv": encode_csv, ".npz": encode_npz}[extension]
    data = encoder(take, dtype, str(path))
    try:
        write_atomically(path, data)
    except OSError as exc:
        raise TakeFormatError(path, f"cannot write the file: {exc.strerror or exc}") from exc


def _extension(path: Path) -> str:
    extension = path.suffix.lower()
    if extension not in TAKE_EXTENSIONS:
        raise UsageError(f"{path}: unknown take file extension {path.suffix or '(none)'!r}; "
                         f"known: {', '.join(TAKE_EXTENSIONS)}")
    return extension


def _write_dtype(take: Take, extension: str, dtype) -> np.dtype:
    allowed = _WRITE_DTYPES[extension]
    if dtype is None:
        if extension == ".c3d":
            return np.dtype(np.float32)
        return np.dtype(np.float32 if take.meta.get("dtype") == "float32" else np.float64)
    try:
        dtype = np.dtype(dtype)
    except TypeError as exc:
        raise UsageError(f"dtype {dtype!r} is not a numpy dtype") from exc
    if dtype not in allowed:
        raise UsageError(f"{extension} files are written as {' or '.join(d.name for d in allowed)}, "
                         f"not {dtype.name}")
    return dtype


# ------------------------------------------------------------------------------------------------------------ CSV

_COMMENT_PAIR = re.compile(r"([A-Za-z_]+)\s*=\s*([^\s,;]+)")
_AXES = ("x", "y", "z")


def decode_csv(data: bytes, source: str = "<bytes>") -> Take:
    """The take in CSV ``data`` (layout in the module doc); raises :class:`TakeFormatError` naming ``source``."""
    return decode_guarded(source, "CSV take", lambda d: _decode_csv(decode_text(d)), data)


def _decode_csv(text: str) -> Take:
    if not text.strip():
        raise CellError("empty file")
    lines = text.splitlines()
    settings: dict[str, str] = {}
    index = 0
    while index < len(lines) and (lines[index].startswith("#") or not lines[index].strip()):
        settings.update((k.lower(), v) for k, v in _COMMENT_PAIR.findall(lines[index]))
        index += 1
    for key in ("rate", "units"):
        if key not in settings:
            raise CellError(f"no '{key}=' in the '#' comment line before the header "
                            "(expected e.g. '# streamer take: rate=60 units=mm')")
    rate = _setting_number(settings, "rate")
    if not (math.isfinite(rate) and rate > 0):
        raise CellError(f"rate is {settings['rate']}; it must be positive")
    units = settings["units"]
    if units not in UNIT_TO_MM:
        raise CellError(f"units is {units!r}; known: {', '.join(UNIT_TO_MM)}")
    if index >= len(lines):
        raise CellError("no header row (frame,time,<Marker>_x,...)")
    header_line = index + 1
    columns = [c.strip() for c in next(csv.reader([lines[index]]))]
    markers = _csv_markers(columns, header_line)
    rows = [line for line in lines[index + 1:] if line.strip()]
    table = parse_table(rows, header_line + 1, len(columns), ",")
    if len(table):
        first = table[0, 0]
        if not (math.isfinite(first) and first == int(first)):
            raise CellError(f"line {header_line + 1}: frame {first} is not a whole number")
        first_frame, start_time = int(first), float(table[0, 1])
    else:
        first_frame = int(_setting_number(settings, "first_frame")) if "first_frame" in settings else 0
        start_time = _setting_number(settings, "start_time") if "start_time" in settings else 0.0
    frames = table[:, 2:].reshape(len(table), len(markers), 3)
    return Take(markers=markers, frames=frames, rate=rate, units=units, start_time=start_time,
                first_frame=first_frame, meta={"source_format": "csv", "dtype": "float64"})


def _csv_markers(columns: list[str], line: int) -> list[str]:
    if columns[:2] != ["frame", "time"]:
        raise CellError(f"line {line}: the header must start with 'frame,time', not {','.join(columns[:2])!r}")
    coordinate_columns = columns[2:]
    if len(coordinate_columns) % 3:
        raise CellError(f"line {line}: {len(coordinate_columns)} coordinate columns, not a multiple of 3")
    markers = []
    for start in range(0, len(coordinate_columns), 3):
        triple = coordinate_columns[start:start + 3]
        name = triple[0][:-2]
        if [c.lower() for c in triple] != [f"{name}_{axis}".lower() for axis in _AXES] or not name:
            raise CellError(f"line {line}: columns {start + 3}..{start + 5} are {','.join(triple)!r}, "
                            "expected <Marker>_x,<Marker>_y,<Marker>_z")
        markers.append(name)
    dup = duplicate_names(markers)
    if dup:
        raise CellError(f"line {line}: duplicate marker names: {', '.join(dup)}")
    return markers


def _setting_number(settings: dict, key: str) -> float:
    try:
        return float(settings[key])
    except ValueError:
        raise CellError(f"{key} is {settings[key]!r}, not a number") from None


def encode_csv(take: Take, dtype=np.float64, source: str = "<bytes>") -> bytes:
    """CSV text of ``take`` as UTF-8 bytes; numbers round-trip exactly at ``dtype`` (float64 or float32)."""
    rows = encode_rows(take, dtype, ",", "", "CSV", source)
    header = io.StringIO()
    csv.writer(header, lineterminator="\n").writerow(
        ["frame", "time"] + [f"{name}_{axis}" for name in take.markers for axis in _AXES])
    comment = (f"# streamer take: rate={float(take.rate)!r} units={take.units} first_frame={take.first_frame} "
               f"start_time={float(take.start_time)!r}\n")
    return (comment + header.getvalue() + "".join(row + "\n" for row in rows)).encode("utf-8")


# ------------------------------------------------------------------------------------------------------------ NPZ

def decode_npz(data: bytes, source: str = "<bytes>") -> Take:
    """The take in NPZ ``data`` (keys in the module doc); raises :class:`TakeFormatError` naming ``source``."""
    if not data:
        raise TakeFormatError(source, "empty file")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            absent = [key for key in _NPZ_KEYS if key not in archive.files]
            if absent:
                raise TakeFormatError(source, f"NPZ lacks the keys {', '.join(absent)} "
                                              f"(has: {', '.join(archive.files) or 'none'})")
            arrays = {key: archive[key] for key in _NPZ_KEYS}
    except TakeFormatError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        # allow_pickle=False turns object arrays into ValueError; non-archives into BadZipFile / ValueError.
        raise TakeFormatError(source, f"not a readable NPZ archive ({type(exc).__name__}: {exc})") from exc
    try:
        return _take_from_arrays(arrays)
    except CellError as exc:
        raise TakeFormatError(source, str(exc)) from None
    except UsageError as exc:  # the Take record refused what the checks above let through
        raise TakeFormatError(source, f"inconsistent NPZ take: {exc}") from exc


def _take_from_arrays(arrays: dict[str, np.ndarray]) -> Take:
    markers, frames = arrays["markers"], arrays["frames"]
    if markers.ndim != 1 or markers.dtype.kind not in "US":
        raise CellError(f"'markers' must be a 1-D string array, got {markers.dtype} of shape {markers.shape}")
    names = [m.decode("utf-8") if isinstance(m, bytes) else str(m) for m in markers.tolist()]
    if frames.dtype.kind not in "fiu" or frames.ndim != 3 or frames.shape[2] != 3:
        raise CellError(f"'frames' must be a (T, K, 3) number array, got {frames.dtype} of shape {frames.shape}")
    if frames.shape[1] != len(names):
        raise CellError(f"'frames' has {frames.shape[1]} markers, 'markers' names {len(names)}")
    dup = duplicate_names(names)
    if dup:
        raise CellError(f"duplicate marker names: {', '.join(dup)}")
    rate = _scalar(arrays, "rate", "fiu")
    if not (math.isfinite(rate) and rate > 0):
        raise CellError(f"'rate' is {rate}; it must be positive")
    units_array = arrays["units"]
    if units_array.shape != () or units_array.dtype.kind not in "US":
        raise CellError(f"'units' must be a string scalar, got {units_array.dtype} of shape {units_array.shape}")
    units = units_array.item()
    units = units.decode("utf-8") if isinstance(units, bytes) else units
    if units not in UNIT_TO_MM:
        raise CellError(f"'units' is {units!r}; known: {', '.join(UNIT_TO_MM)}")
    start_time = _scalar(arrays, "start_time", "fiu")
    if not math.isfinite(start_time):
        raise CellError(f"'start_time' is {start_time}")
    first_frame = _scalar(arrays, "first_frame", "fiu")
    if not (math.isfinite(first_frame) and first_frame == int(first_frame)):
        raise CellError(f"'first_frame' is {first_frame}, not a whole number")
    stored = frames.dtype.name if frames.dtype.kind == "f" else "float64"
    return Take(markers=names, frames=frames.astype(np.float64), rate=rate, units=units, start_time=start_time,
                first_frame=int(first_frame), meta={"source_format": "npz", "dtype": stored})


def _scalar(arrays: dict, key: str, kinds: str) -> float:
    value = arrays[key]
    if value.shape != () or value.dtype.kind not in kinds:
        raise CellError(f"'{key}' must be a number scalar, got {value.dtype} of shape {value.shape}")
    return float(value)


def encode_npz(take: Take, dtype=np.float64, source: str = "<bytes>") -> bytes:
    """NPZ archive bytes of ``take`` with frames stored at ``dtype`` (float64 or float32)."""
    try:
        markers = np.array(take.markers, dtype=str) if take.markers else np.zeros(0, dtype="<U1")
    except UnicodeError as exc:  # pragma: no cover - str arrays hold any Python str
        raise TakeFormatError(source, f"marker names cannot be stored: {exc}") from exc
    frames = take.frames.astype(dtype)
    if not np.isfinite(frames[take.present]).all():
        raise TakeFormatError(source, f"coordinates beyond the {np.dtype(dtype).name} range")
    buffer = io.BytesIO()
    np.savez(buffer, markers=markers, frames=frames, rate=np.float64(take.rate), units=np.str_(take.units),
             start_time=np.float64(take.start_time), first_frame=np.int64(take.first_frame))
    return buffer.getvalue()
