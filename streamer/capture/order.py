"""No frame twice: a gate over frame numbers that lives across reconnects (pure: arrival times are passed in)."""

from __future__ import annotations

from collections import Counter

from streamer.sources import NEW_RUN_PAUSE_S, FrameOrder


class FrameGate:
    """Passes each frame number once. A number not above the last one passed is refused as ``repeated`` (equal)
    or ``late`` (below), unless the source was silent for ``new_run_pause`` seconds or more: then it is a new run
    (a restarted take or server) and passes. Refusals are counted in ``rejected``."""

    def __init__(self, new_run_pause: float = NEW_RUN_PAUSE_S):
        self._order = FrameOrder(new_run_pause)
        self.rejected: Counter = Counter()

    @property
    def runs(self) -> int:
        return self._order.runs

    @property
    def last_number(self) -> int | None:
        return self._order.last_number

    def admit(self, number: int, arrival_s: float) -> bool:
        kind = self._order.classify(number, arrival_s)
        if kind in ("repeated", "late"):
            self.rejected[kind] += 1
            return False
        self._order.accept(number, arrival_s, kind)
        return True
