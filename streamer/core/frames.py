"""Per-frame records that flow through the live pipeline. Frames carry their own number and time: the core never
reads a clock."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The frame-number rules the live session's frame order and the capture sources' gate share.

#: A sender whose frame number falls back after at least this long a silence starts a new run.
NEW_RUN_PAUSE_S = 1.0

#: The largest rise of the frame number from one frame to the next that is taken without question (a few
#: seconds of frames at the highest capture rates; a sender that skips more has restarted).
MAX_NUMBER_JUMP = 1000

#: Frame numbers are counted modulo this (see :func:`number_step`).
NUMBER_MODULUS = 2**32


def number_step(number: int, last: int) -> int:
    """How far frame ``number`` is ahead of ``last``, in [-2^31, 2^31): negative is behind. Counted modulo 2^32,
    so a 32-bit counter that wraps (2^31 - 1 to -2^31 as OSC's int32 carries it, or 2^32 - 1 to 0) steps by 1."""
    step = (number - last) % NUMBER_MODULUS
    return step - NUMBER_MODULUS if step >= NUMBER_MODULUS // 2 else step


@dataclass(frozen=True, eq=False)
class MarkerFrame:
    """One frame of marker positions.

    Attributes:
        number: the sender's frame number (kept from input to output).
        time: the sender's time stamp in seconds.
        positions: (K, 3) float64 in the calibration's marker order and units; NaN rows are missing markers.
    """

    number: int
    time: float
    positions: np.ndarray


@dataclass(frozen=True, eq=False)
class FrameResult:
    """What the pipeline makes of one :class:`MarkerFrame`.

    Attributes:
        number, time: copied from the input frame.
        original: (K, 3) the input positions (NaN where missing).
        exaggerated: (K, 3) the exaggerated positions, in the input's (unstabilised) space; NaN where the input
            marker is missing.
        weights: (r,) the frame's NMF weights (empty for methods without a basis).
        contractions: (C,) muscle contractions in the rig's channel order, or None when no rig is attached.
        head_pose: (4, 4) rigid transform from the head frame to the capture space.
        exaggerated_head: (K, 3) the exaggerated positions in the head frame (what the muscle solve fits).
        neutral_captured: a neutral capture completed with this frame (the next frame uses the new neutral).
    """

    number: int
    time: float
    original: np.ndarray
    exaggerated: np.ndarray
    weights: np.ndarray
    contractions: np.ndarray | None
    head_pose: np.ndarray
    exaggerated_head: np.ndarray | None = None
    neutral_captured: bool = False


@dataclass(frozen=True, eq=False)
class SubjectMarkers:
    """One subject's labelled markers in a frame from a capture system (a NatNet marker set, a QTM label prefix).

    Attributes:
        names: the marker names as the source labels them, without the subject's prefix.
        positions: (N, 3) float64 in the source's own units and axes; NaN rows are missing (occluded) markers.
    """

    names: tuple[str, ...]
    positions: np.ndarray


@dataclass(frozen=True, eq=False)
class CaptureFrame:
    """One frame from a capture system, every subject it streams, before mapping onto any calibration.

    Attributes:
        number: the source's frame number.
        time: the source's time stamp in seconds.
        subjects: {subject name: its markers}; one subject per performer (NatNet: the marker set's name; QTM: the
            label prefix or body name).
    """

    number: int
    time: float
    subjects: dict
