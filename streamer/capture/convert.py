"""Units and axes: what a capture system sends, turned into the calibration's frame (a pure function).

``--input-axes`` names, for each calibration axis in turn (x, y, z), the source axis that feeds it, with a sign:
``x,y,z`` keeps the axes, ``x,-z,y`` makes the calibration's y the source's -z and its z the source's y. The
calibration frame of the project's takes is x toward the performer's left, y up, z forward (out of the face).

Defaults, for a performer facing the capture volume's forward direction:

* Motive (NatNet): metres, Y up, and a performer facing +Z has +X on their left: ``m`` and ``x,y,z``.
* QTM: millimetres, Z up, and a performer facing +X has +Y on their left: ``mm`` and ``y,z,x``.

A performer facing elsewhere needs their own ``--input-axes`` (e.g. Motive, facing -Z: ``-x,y,-z``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from streamer.core.take import UNIT_TO_MM, unit_scale
from streamer.errors import UsageError

#: (units, axes) each source sends by default.
SOURCE_DEFAULTS = {"natnet": ("m", "x,y,z"), "qtm": ("mm", "y,z,x"), "osc": (None, "x,y,z")}
AXIS_NAMES = "xyz"


@dataclass(frozen=True, eq=False)
class Conversion:
    """``calibration = matrix @ source`` for every marker: ``matrix`` (3, 3) holds the axis choice and the unit
    scale. ``axes`` and ``units`` are what it was made from."""

    matrix: np.ndarray
    axes: str
    units: str | None
    target_units: str | None

    def __post_init__(self):
        # The per-frame path picks columns and scales them; worked out once here, not per frame.
        columns = tuple(int(np.flatnonzero(row)[0]) for row in self.matrix)
        factors = np.array([self.matrix[i, c] for i, c in enumerate(columns)])
        object.__setattr__(self, "columns", np.array(columns, dtype=np.intp))
        object.__setattr__(self, "factors", factors)
        object.__setattr__(self, "identity", columns == (0, 1, 2) and bool(np.all(factors == 1.0)))
        object.__setattr__(self, "uniform_scale", float(factors[0]) if columns == (0, 1, 2)
                           and bool(np.all(factors == factors[0])) else None)


def parse_axes(text: str) -> tuple[tuple[int, int, int], tuple[float, float, float]]:
    """``"x,-z,y"`` -> source axis index and sign for each calibration axis."""
    parts = [p.strip().lower() for p in str(text).split(",")]
    if len(parts) != 3:
        raise UsageError(f"--input-axes {text!r}: expected three axes like x,y,z or x,-z,y")
    indices, signs = [], []
    for part in parts:
        sign = -1.0 if part.startswith("-") else 1.0
        name = part.lstrip("+-")
        if name not in AXIS_NAMES or len(part) - len(name) > 1:
            raise UsageError(f"--input-axes {text!r}: {part!r} is not x, y or z with an optional sign")
        indices.append(AXIS_NAMES.index(name))
        signs.append(sign)
    if len(set(indices)) != 3:
        raise UsageError(f"--input-axes {text!r}: each of x, y and z must appear once")
    return tuple(indices), tuple(signs)


def make_conversion(units: str | None, axes: str = "x,y,z", target_units: str | None = None) -> Conversion:
    """The conversion from a source in ``units`` and ``axes`` to a calibration in ``target_units`` (no unit change
    when either is None)."""
    indices, signs = parse_axes(axes)
    for name in (units, target_units):
        if name is not None and name not in UNIT_TO_MM:
            raise UsageError(f"--input-units {name!r}: known units are {', '.join(UNIT_TO_MM)}")
    scale = 1.0 if units is None or target_units is None else unit_scale(units, target_units)
    matrix = np.zeros((3, 3))
    for row, (column, sign) in enumerate(zip(indices, signs)):
        matrix[row, column] = sign * scale
    return Conversion(matrix, axes, units, target_units)


def default_conversion(kind: str, target_units: str | None, units: str | None = None,
                       axes: str | None = None) -> Conversion:
    """The conversion for source ``kind`` ("natnet", "qtm", "osc"), with the user's ``units``/``axes`` overriding
    the source's defaults (:data:`SOURCE_DEFAULTS`)."""
    default_units, default_axes = SOURCE_DEFAULTS[kind]
    return make_conversion(units or default_units, axes or default_axes, target_units)


def convert(positions: np.ndarray, conversion: Conversion) -> np.ndarray:
    """(N, 3) source positions -> (N, 3) calibration positions; a missing (NaN) marker stays missing."""
    positions = np.asarray(positions, dtype=np.float64)
    if conversion.identity:
        return positions
    if conversion.uniform_scale is not None:
        return positions * conversion.uniform_scale
    return positions.take(conversion.columns, axis=1) * conversion.factors
