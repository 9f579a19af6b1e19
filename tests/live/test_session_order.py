"""The session's frame order of one sender: late, repeated, restarted, absurd numbers and times."""

import math

from streamer.live.session import Arrival, FrameOrder


def accept(order, n, t, arrival):
    kind = order.classify(n, t, arrival)
    if kind.accepted:
        order.pipeline_time(t, kind)
        order.accept(n, t, arrival, kind)
    else:
        order.refuse(n, t, kind)
    return kind


def test_late_repeated_and_new_run():
    order = FrameOrder(new_run_pause=1.0)
    assert accept(order, 10, 0.0, 0.0) is Arrival.NEW_RUN and order.runs == 1
    assert order.classify(11, 0.01, 0.01) is Arrival.OK
    assert order.classify(10, 0.01, 0.02) is Arrival.REPEATED
    assert order.classify(3, 0.01, 0.02) is Arrival.LATE
    assert order.last_number == 10   # classify changes nothing: a rejected frame never becomes the last one
    accept(order, 12, 0.03, 0.03)
    assert order.classify(1, 0.5, 0.5) is Arrival.LATE        # fell back without a pause: late
    assert accept(order, 1, 1.03, 1.03) is Arrival.NEW_RUN    # after a second of silence: the sender restarted
    assert order.runs == 2 and order.last_number == 1
    assert order.classify(2, 1.04, 1.04) is Arrival.OK


def test_one_absurd_number_is_refused_and_forgotten():
    order = FrameOrder()
    for n in range(5):
        accept(order, n, n / 60, n / 60)
    assert accept(order, 2**31 - 1, 5 / 60, 5 / 60) is Arrival.SUSPECT
    assert accept(order, 5, 5 / 60, 5.01 / 60) is Arrival.OK     # the stream goes on from before
    assert order.last_number == 5 and order.runs == 1


def test_a_real_jump_starts_a_new_run_on_its_second_frame():
    order = FrameOrder()
    accept(order, 0, 0.0, 0.0)
    assert accept(order, 5000, 1 / 60, 1 / 60) is Arrival.SUSPECT
    assert accept(order, 5001, 2 / 60, 2 / 60) is Arrival.NEW_RUN and order.runs == 2


def test_times_that_run_backwards_or_leap_are_suspect_and_never_reach_the_pipeline():
    order = FrameOrder()
    accept(order, 0, 100.0, 0.0)
    accept(order, 1, 100.0 + 1 / 60, 1 / 60)
    assert order.classify(2, 99.0, 2 / 60) is Arrival.SUSPECT                # backwards
    assert order.classify(2, 200.0, 2 / 60) is Arrival.SUSPECT               # a leap of 100 s
    assert order.classify(2, math.inf, 2 / 60) is Arrival.BAD_TIME
    assert order.classify(2, 1e300, 2 / 60) is Arrival.BAD_TIME
    assert order.classify(2, 100.0 + 1 / 60, 2 / 60) is Arrival.OK           # the same time again: coarse clocks
    # a clock that leaps and stays: the second frame after the leap starts a run, the pipeline sees no leap
    assert accept(order, 2, 5000.0, 2 / 60) is Arrival.SUSPECT
    kind = order.classify(3, 5000.0 + 1 / 60, 3 / 60)
    assert kind is Arrival.NEW_RUN
    assert abs(order.pipeline_time(5000.0 + 1 / 60, kind) - (100.0 + 1 / 60)) < 1e-9  # on from the last time
    order.accept(3, 5000.0 + 1 / 60, 3 / 60, kind)
    kind = order.classify(4, 5000.0 + 2 / 60, 4 / 60)
    assert kind is Arrival.OK and abs(order.pipeline_time(5000.0 + 2 / 60, kind) - (100.0 + 2 / 60)) < 1e-9


def test_pipeline_time_is_the_frame_time_while_nothing_happened():
    order = FrameOrder()
    for n in range(100):
        t = 1234.5 + n / 240
        kind = order.classify(n, t, n / 240)
        assert order.pipeline_time(t, kind) == t   # exactly: the live path equals the offline one bit for bit
        order.accept(n, t, n / 240, kind)


def test_a_frame_from_before_a_wrap_is_late_after_it():
    """Review 2026-12-25: just after an int32 wrap, a reordered frame from before it counted as a jump ahead, and
    two of them in a row were taken as a new run going backwards."""
    from streamer.live.session import Arrival, FrameOrder

    order = FrameOrder()
    sequence = [(2**31 - 3, 0.00), (2**31 - 2, 0.01), (2**31 - 1, 0.02), (-(2**31), 0.03), (-(2**31) + 1, 0.04),
                (2**31 - 2, 0.01), (2**31 - 1, 0.02), (-(2**31) + 2, 0.05)]
    kinds = []
    for i, (number, time) in enumerate(sequence):
        kind = order.classify(number, time, i / 100)
        kinds.append(kind)
        if kind.accepted:
            order.accept(number, time, i / 100, kind)
        else:
            order.refuse(number, time, kind)
    assert kinds == [Arrival.NEW_RUN] + [Arrival.OK] * 4 + [Arrival.LATE, Arrival.LATE, Arrival.OK]
