"""QTM RT data to :class:`~streamer.core.frames.CaptureFrame` (pure): labels from the 3D parameters, split into
subjects by their prefix.

QTM streams every labelled trajectory of the measurement in one 3D component, in the order of the 3D parameters'
labels. Several performers are told apart by a label prefix: with ``separator="_"``, ``Alice_ForeHead_M`` is
marker ``ForeHead_M`` of subject ``Alice``. ``subjects`` (the performers' names) makes the split exact: a label
belongs to the subject whose name and separator start it; labels of no subject are ignored. Without ``subjects``
the prefix is everything before the first separator. Without a separator (the default) every label is a marker of
one subject, :data:`SINGLE_SUBJECT`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from streamer.core.frames import CaptureFrame, SubjectMarkers
from streamer.errors import CapturePacketError, UsageError
from streamer.formats import qtm

#: The subject's name when the labels carry no prefix.
SINGLE_SUBJECT = "qtm"


@dataclass(frozen=True, eq=False)
class LabelLayout:
    """Which label indices make each subject: {subject: (indices (n,) int array, marker names)}; ``ignored``
    holds the labels of no subject."""

    labels: tuple[str, ...]
    subjects: dict
    ignored: tuple[str, ...] = ()


def label_layout(labels, separator: str | None = None, subjects=None) -> LabelLayout:
    labels = tuple(labels)
    if not separator:
        if subjects and len(subjects) > 1:
            raise UsageError("several QTM subjects need a label separator (e.g. '_')")
        name = subjects[0] if subjects else SINGLE_SUBJECT
        return LabelLayout(labels, {name: (np.arange(len(labels)), labels)})
    groups: dict[str, list] = {}
    ignored = []
    known = sorted(subjects or (), key=len, reverse=True)  # "Al" must not take "Alice_"'s labels
    for index, label in enumerate(labels):
        if known:
            owner = next((s for s in known if label.startswith(s + separator)), None)
            if owner is None:
                ignored.append(label)
                continue
            marker = label[len(owner) + len(separator):]
        else:
            owner, sep, marker = label.partition(separator)
            if not sep or not owner or not marker:
                owner, marker = SINGLE_SUBJECT, label
        groups.setdefault(owner, []).append((index, marker))
    out = {}
    for owner, entries in groups.items():
        names = tuple(m for _, m in entries)
        if len(set(names)) != len(names):
            raise CapturePacketError("qtm", "bad_value", f"subject {owner!r} has two markers of the same name")
        out[owner] = (np.array([i for i, _ in entries], dtype=int), names)
    return LabelLayout(labels, out, tuple(ignored))


def capture_frame(frame: qtm.QtmFrame, layout: LabelLayout) -> CaptureFrame:
    """One QTM data frame as a CaptureFrame (time in seconds from QTM's microsecond stamp); raises
    ``bad_value`` when the frame has no 3D markers or not one per label (the labels changed: fetch them again)."""
    positions = frame.positions
    if positions is None:
        raise CapturePacketError("qtm", "bad_value", f"frame {frame.number} has no 3D component")
    if len(positions) != len(layout.labels):
        raise CapturePacketError("qtm", "label_mismatch", f"frame {frame.number} has {len(positions)} markers, "
                                 f"the 3D parameters {len(layout.labels)} labels")
    subjects = {name: SubjectMarkers(names, positions[indices]) for name, (indices, names) in layout.subjects.items()}
    return CaptureFrame(frame.number, frame.timestamp_us / 1e6, subjects)


def frame_from_qrt_packet(packet, layout: LabelLayout) -> CaptureFrame:
    """A qtm-rt ``QRTPacket`` (what its ``stream_frames`` hands ``on_packet``) as a CaptureFrame: its payload
    bytes are decoded and checked by :func:`streamer.formats.qtm.decode_data` (or were already, by the source's
    checked receiver: its packets carry the decoded ``frame``)."""
    frame = getattr(packet, "frame", None)
    return capture_frame(frame if frame is not None else qtm.decode_data(bytes(packet.data)), layout)
