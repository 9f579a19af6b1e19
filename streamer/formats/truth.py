"""The truth file of a synthetic take (``streamer synth --truth``): an NPZ, loaded with ``allow_pickle=False``.

==================  =========================================================================================
``contractions``    (T, C) the true contractions, the rig's channel order
``channels``        (C,) channel names
``ranges``          (C, 2) each channel's declared range
``head_pose``       (T, 4, 4) head frame -> capture space
``markers``         (K,) marker names
``rate``            frame rate (Hz)
``segment_names``   (S,) each expression segment's name (and the neutral start's)
``segment_frames``  (S, 2) its first and end-exclusive frame
==================  =========================================================================================
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from streamer.errors import TruthFileError
from streamer.formats._files import write_atomically

KEYS = ("contractions", "channels", "ranges", "head_pose", "markers", "rate", "segment_names", "segment_frames")


@dataclass(frozen=True, eq=False)
class Truth:
    """What a synthetic take was made from (the keys above; ``segments``: (name, first, end) tuples)."""

    contractions: np.ndarray
    channels: tuple[str, ...]
    ranges: np.ndarray
    head_pose: np.ndarray
    markers: tuple[str, ...]
    rate: float
    segments: tuple[tuple[str, int, int], ...]


def truth_arrays(synth) -> dict[str, np.ndarray]:
    """The truth NPZ's arrays of a :class:`~streamer.core.synth.SynthTake`."""
    return {
        "contractions": synth.contractions, "channels": np.array(synth.channels), "ranges": synth.ranges,
        "head_pose": synth.head_pose, "markers": np.array(synth.markers), "rate": np.array(synth.rate),
        "segment_names": np.array([s[0] for s in synth.segments]),
        "segment_frames": np.array([s[1:] for s in synth.segments]).reshape(-1, 2),
    }


def write_truth(synth, path) -> None:
    """Write ``synth``'s truth to ``path`` atomically."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **truth_arrays(synth))
    try:
        write_atomically(Path(path), buffer.getvalue())
    except OSError as exc:
        raise TruthFileError(path, f"cannot write the truth file: {exc.strerror or exc}") from exc


def read_truth(path) -> Truth:
    """The truth at ``path``; every problem a :class:`TruthFileError` naming it."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in KEYS if key in npz.files}
    except Exception as exc:  # noqa: BLE001 - zipfile, zlib and numpy's header parser: all "not readable"
        raise TruthFileError(path, f"not a `streamer synth --truth` file ({exc})") from exc
    missing = [key for key in KEYS if key not in arrays]
    if missing:
        raise TruthFileError(path, f"not a `streamer synth --truth` file (lacks {', '.join(missing)})")
    q, ranges, spans = arrays["contractions"], arrays["ranges"], arrays["segment_frames"]
    names, channels = arrays["segment_names"], arrays["channels"]
    if (q.dtype.kind not in "fiu" or q.ndim != 2 or ranges.dtype.kind not in "fiu"
            or ranges.shape != (q.shape[1], 2) or channels.shape != (q.shape[1],)):
        raise TruthFileError(path, "contractions, channels and ranges do not fit together")
    if names.ndim != 1 or spans.dtype.kind not in "iu" or spans.shape != (len(names), 2):
        raise TruthFileError(path, "segments, contractions and ranges do not fit together")
    pose, rate = arrays["head_pose"], arrays["rate"]
    if pose.dtype.kind not in "fiu" or pose.shape != (len(q), 4, 4) or rate.dtype.kind not in "fiu" or rate.shape:
        raise TruthFileError(path, "head_pose must be (T, 4, 4) numbers and rate one number")
    if not (np.isfinite(q).all() and np.isfinite(ranges).all()):
        raise TruthFileError(path, "contractions and ranges must be finite")
    return Truth(contractions=q.astype(np.float64), channels=tuple(map(str, channels.tolist())),
                 ranges=ranges.astype(np.float64), head_pose=pose.astype(np.float64),
                 markers=tuple(map(str, arrays["markers"].tolist())), rate=float(rate),
                 segments=tuple((str(n), int(a), int(b)) for n, (a, b) in zip(names.tolist(), spans.tolist())))
