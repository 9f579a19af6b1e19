"""No frame twice: a gate over frame numbers that lives across reconnects (pure: arrival times are passed in).

The live session checks every sender's frame order in full (``streamer.live.session.FrameOrder``: late, repeated,
absurd numbers and times); this gate is the source's own, narrower promise, for every consumer of a source
(``streamer record --from`` has no session): a frame the source delivered once is never delivered again.
"""

from __future__ import annotations

from collections import Counter

#: A source silent this long may start again from any number (a restarted take or server): the session's rule.
NEW_RUN_PAUSE_S = 1.0


class FrameGate:
    """Passes each frame number once. A number not above the last one passed is refused as ``repeated`` (equal)
    or ``late`` (below), unless the source was silent for ``new_run_pause`` seconds or more: then it is a new run
    and passes. Refusals are counted in ``rejected``."""

    def __init__(self, new_run_pause: float = NEW_RUN_PAUSE_S):
        self.new_run_pause = new_run_pause
        self.rejected: Counter = Counter()
        self.runs = 0
        self.last_number: int | None = None
        self._last_arrival = 0.0

    def admit(self, number: int, arrival_s: float) -> bool:
        last = self.last_number
        if last is not None and number <= last and arrival_s - self._last_arrival < self.new_run_pause:
            self.rejected["repeated" if number == last else "late"] += 1
            return False
        if last is None or number <= last:
            self.runs += 1
        self.last_number, self._last_arrival = number, arrival_s
        return True
