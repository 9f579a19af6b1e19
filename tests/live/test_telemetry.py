"""The live session's logs: changes of a setting logged at most once a second each, the last one never lost."""

from __future__ import annotations

import logging

from streamer.live.telemetry import ChangeLog


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def records(caplog):
    return [r.getMessage() for r in caplog.records]


def test_a_dragged_slider_logs_its_first_and_its_last_value(caplog):
    caplog.set_level(logging.INFO, logger="test.changes")
    clock = Clock()
    changes = ChangeLog(logging.getLogger("test.changes"), 1.0, clock)
    for i in range(50):  # 50 changes in half a second, as a page sends them while its slider moves
        changes("alice rate", f"alice: rate -> {1 + i / 100:.2f}")
        clock.now += 0.01
    changes("bob rate", "bob: rate -> 2.00")  # another key is not held back by alice's
    assert records(caplog) == ["alice: rate -> 1.00", "bob: rate -> 2.00"]
    changes.flush()  # too early: alice's last change was logged less than a second ago
    assert len(caplog.records) == 2
    clock.now = 1.2
    changes.flush()
    assert records(caplog)[2] == "alice: rate -> 1.49 (the last of 49 changes in 1.2 s)"
    changes.flush()
    assert len(caplog.records) == 3  # nothing held back any more


def test_a_change_after_the_interval_is_logged_at_once_and_supersedes_the_held_one(caplog):
    caplog.set_level(logging.INFO, logger="test.changes")
    clock = Clock()
    changes = ChangeLog(logging.getLogger("test.changes"), 1.0, clock)
    changes("k", "a")
    clock.now = 0.5
    changes("k", "b")   # held back
    clock.now = 1.5
    changes("k", "c")   # logged at once; "b" is no longer the value in effect
    clock.now = 1.7
    changes("k", "d")   # held back
    changes.flush(force=True)  # at stop: whatever is held goes out
    assert records(caplog) == ["a", "c", "d"]


def test_the_latency_window_keeps_the_last_durations_once_it_wraps():
    from streamer.live.telemetry import LatencyWindow

    window = LatencyWindow(size=4)
    assert window.summary() == {"count": 0, "p50": None, "p99": None, "max": None}
    for ns in (9_000_000, 9_000_000, 1_000_000, 2_000_000, 3_000_000, 4_000_000):   # the two 9 ms ones drop out
        window.add(ns)
    summary = window.summary()
    assert summary["count"] == 6 and summary["max"] == 4.0 and summary["p50"] == 2.5


def test_distinct_faults_are_logged_apart_and_numbers_do_not_make_them_distinct(caplog, monkeypatch):
    """A refused control is logged per distinct refusal: two typos are two lines, a slider past the end sending
    4.05, 4.1, 4.2... is one; however many distinct keys come from the network, memory stays bounded and a flood
    of them is still limited, by kind."""
    from streamer.live import telemetry
    from streamer.live.telemetry import KindLog, fault_key

    caplog.set_level(logging.WARNING)
    clock = Clock()
    kind_log = KindLog(logging.getLogger("t"), 10.0, clock=clock)
    for text in ("unknown region 'mouht'", "unknown region 'brws'", "rate must be between 0.0 and 4.0, got 4.05",
                 "rate must be between 0.0 and 4.0, got 4.1", "rate must be between 0.0 and 4.0, got 42"):
        kind_log("bad_control", text, key=fault_key("bad_control", text))
    assert records(caplog) == ["bad_control: unknown region 'mouht'", "bad_control: unknown region 'brws'",
                               "bad_control: rate must be between 0.0 and 4.0, got 4.05"]
    caplog.clear()
    monkeypatch.setattr(telemetry, "MAX_KEYS", 8)
    for i in range(50):
        kind_log("bad_control", f"unknown region 'r{chr(97 + i % 26)}{i}'", key=f"bad_control r{chr(97 + i % 26)}")
    assert len(kind_log._last) <= 8 + 1 and len(records(caplog)) < 10      # the keys, and the kind's own
    clock.now += 11.0                       # an interval later the old keys limit nothing: they are forgotten
    kind_log("bad_control", "unknown region 'late'", key="bad_control late")
    assert records(caplog)[-1] == "bad_control: unknown region 'late'" and len(kind_log._last) <= 8 + 1
