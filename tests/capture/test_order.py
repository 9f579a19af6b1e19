"""The sources' frame gate: each frame number once, and one stray number costs no good frame."""

from streamer.capture.order import FrameGate


def feed(gate, numbers, start=0.0, step=1 / 60):
    return [n for i, n in enumerate(numbers) if gate.admit(n, start + i * step)]


def test_each_number_passes_once_in_order():
    gate = FrameGate()
    assert feed(gate, [1, 2, 2, 3, 1, 4]) == [1, 2, 3, 4]
    assert dict(gate.rejected) == {"repeated": 1, "late": 1} and gate.runs == 1


def test_one_stray_number_far_ahead_costs_no_good_frame():
    """Review 2026-12-25: one well-formed frame numbered 2^31 - 1 passed, and every good frame after it was
    refused as late until the source fell silent for a second (60 frames at 60 Hz; all of them if the stray
    frame came back every 0.9 s)."""
    gate = FrameGate()
    numbers = list(range(30)) + [2**31 - 1] + list(range(30, 90)) + [2**31 - 1] + list(range(90, 120))
    assert feed(gate, numbers) == list(range(120))
    assert dict(gate.rejected) == {"out_of_sequence": 2} and gate.runs == 1


def test_a_source_that_really_jumps_loses_one_frame_then_goes_on():
    gate = FrameGate()
    assert feed(gate, list(range(10)) + list(range(50_000, 50_010))) == list(range(10)) + list(range(50_001, 50_010))
    assert gate.runs == 2


def test_a_counter_that_wraps_goes_on():
    gate = FrameGate()
    numbers = [2**31 - 3 + i for i in range(3)] + [-(2**31) + i for i in range(3)] + [2**32 - 2, 2**32 - 1, 0, 1]
    assert feed(gate, numbers[:6]) == numbers[:6]
    assert feed(FrameGate(), numbers[6:]) == numbers[6:]


def test_after_a_silence_any_number_starts_a_new_run():
    gate = FrameGate()
    feed(gate, list(range(100, 110)))
    assert gate.admit(5, 10.0) and gate.runs == 2
