"""QTM labels into subjects, and data packets into CaptureFrames."""

import numpy as np
import pytest

from streamer.capture.qtm_client import SINGLE_SUBJECT, capture_frame, frame_from_qrt_packet, label_layout
from streamer.errors import CapturePacketError
from streamer.formats import qtm

import qtm_rt.packet as qtm_packet

LABELS = ("Alice_ForeHead_M", "Alice_Chin", "Bob_ForeHead_M", "Bob_Chin", "Stick")


def test_prefixes_split_by_separator():
    layout = label_layout(LABELS, "_")
    assert {k: (v[0].tolist(), v[1]) for k, v in layout.subjects.items()} == {
        "Alice": ([0, 1], ("ForeHead_M", "Chin")), "Bob": ([2, 3], ("ForeHead_M", "Chin")),
        SINGLE_SUBJECT: ([4], ("Stick",))}


def test_named_subjects_are_exact():
    layout = label_layout(("Al_x", "Alice_x", "Alice_y", "Zed_q"), "_", subjects=("Al", "Alice"))
    assert {k: v[1] for k, v in layout.subjects.items()} == {"Al": ("x",), "Alice": ("x", "y")}
    assert layout.ignored == ("Zed_q",)


def test_no_separator_is_one_subject_with_full_names():
    layout = label_layout(("ForeHead_M", "Chin"))
    assert list(layout.subjects) == [SINGLE_SUBJECT] and layout.subjects[SINGLE_SUBJECT][1] == ("ForeHead_M", "Chin")


def test_capture_frame_from_a_qtm_rt_packet():
    positions = np.arange(15, dtype=float).reshape(5, 3)
    positions[1] = np.nan
    data = qtm.encode_data(42, 2_500_000, positions, np.zeros(5))
    frame = frame_from_qrt_packet(qtm_packet.QRTPacket(data[8:]), label_layout(LABELS, "_"))
    assert frame.number == 42 and frame.time == 2.5
    np.testing.assert_array_equal(frame.subjects["Bob"].positions, positions[2:4])
    assert np.isnan(frame.subjects["Alice"].positions[1]).all()


def test_marker_count_change_is_a_label_mismatch():
    frame = qtm.decode_data(qtm.encode_data(1, 0, np.zeros((4, 3)))[8:])
    with pytest.raises(CapturePacketError) as info:
        capture_frame(frame, label_layout(LABELS, "_"))
    assert info.value.reason == "label_mismatch"
