"""The contractions CSV that ``streamer solve`` writes and ``streamer render --contractions`` reads::

    frame,time,Left_Zygomatic_Major,Right_Zygomatic_Major,...
    1,0.000000,0.0213,0.0198,...

A header ``frame``, ``time``, then one column per channel (the rig's channel order); one row per frame: the frame
number, its time in seconds (6 decimals) and each contraction (6 significant digits). Lines starting with ``#``
are comments. Contractions must be finite numbers.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from streamer.errors import ContractionsFileError
from streamer.formats._files import write_atomically


@dataclass(frozen=True, eq=False)
class Contractions:
    """Contractions per frame: ``channels`` (C,), ``frame_numbers`` (T,), ``times`` (T,), ``values`` (T, C)."""

    channels: tuple[str, ...]
    frame_numbers: np.ndarray
    times: np.ndarray
    values: np.ndarray


def encode_contractions(frame_numbers, times, channels, contractions) -> bytes:
    """The CSV's bytes: header ``frame,time,<channels>``, one row per frame."""
    out = io.StringIO()
    out.write(",".join(["frame", "time", *channels]) + "\n")
    for number, t, row in zip(frame_numbers, times, contractions):
        out.write(f"{int(number)},{t:.6f}," + ",".join(f"{v:.6g}" for v in row) + "\n")
    return out.getvalue().encode("ascii")


def write_contractions(path, frame_numbers, times, channels, contractions) -> None:
    """Write the CSV to ``path`` atomically."""
    try:
        write_atomically(Path(path), encode_contractions(frame_numbers, times, channels, contractions))
    except OSError as exc:
        raise ContractionsFileError(path, f"cannot write the contractions: {exc.strerror or exc}") from exc


def read_contractions(path) -> Contractions:
    """The contractions in the CSV at ``path``; every problem a :class:`ContractionsFileError` naming it."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ContractionsFileError(path, f"cannot read: {exc.strerror or exc}") from exc
    return decode_contractions(data, path)


def decode_contractions(data: bytes, source="<bytes>") -> Contractions:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ContractionsFileError(source, "not a text file") from exc
    try:
        rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].startswith("#")]
    except csv.Error as exc:          # a NUL byte, an over-long field
        raise ContractionsFileError(source, f"not a CSV file ({exc})") from exc
    if not rows:
        raise ContractionsFileError(source, "empty")
    header = [h.strip() for h in rows[0]]
    if header[:2] != ["frame", "time"] or len(header) < 3:
        raise ContractionsFileError(source, "header must be frame, time, then one column per channel")
    body = rows[1:]
    if not body:
        raise ContractionsFileError(source, "no frames")
    for i, r in enumerate(body):
        if len(r) != len(header):
            raise ContractionsFileError(source, f"line {i + 2} has {len(r)} values, the header {len(header)}")
    try:
        values = np.array([[float(v) for v in r] for r in body], dtype=np.float64)
    except ValueError as exc:
        raise ContractionsFileError(source, f"a value is not a number ({exc})") from exc
    if not np.isfinite(values).all():
        raise ContractionsFileError(source, "frames, times and contractions must be finite numbers")
    return Contractions(channels=tuple(header[2:]), frame_numbers=values[:, 0].astype(np.int64),
                        times=values[:, 1], values=values[:, 2:])
