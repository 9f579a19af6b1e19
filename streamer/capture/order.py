"""No frame twice: a gate over frame numbers that lives across reconnects (pure: arrival times are passed in).

The live session checks every sender's frame order in full (``streamer.live.session.FrameOrder``: late, repeated,
absurd numbers and times); this gate is the source's own, narrower promise, for every consumer of a source
(``streamer record --from`` has no session): a frame the source delivered once is never delivered again.
"""

from __future__ import annotations

from collections import Counter

from streamer.core.frames import MAX_NUMBER_JUMP, NEW_RUN_PAUSE_S, number_step


class FrameGate:
    """Passes each frame number once. A number not above the last one passed is refused as ``repeated`` (equal)
    or ``late`` (below), unless the source was silent for ``new_run_pause`` seconds or more: then it is a new run
    and passes. A number more than ``max_number_jump`` above the last is refused as ``out_of_sequence`` and
    remembered: if the next one continues from it, the source really jumped and that one starts a new run;
    otherwise the jump was one stray datagram and cost nothing (before this rule a single forged frame numbered
    2^31 - 1 made every later frame late until the source fell silent for a second). Numbers are compared modulo
    2^32. Refusals are counted in ``rejected``."""

    def __init__(self, new_run_pause: float = NEW_RUN_PAUSE_S, max_number_jump: int = MAX_NUMBER_JUMP):
        self.new_run_pause = new_run_pause
        self.max_number_jump = max_number_jump
        self.rejected: Counter = Counter()
        self.runs = 0
        self.last_number: int | None = None
        self._last_arrival = 0.0
        self._suspect: int | None = None

    def _follows(self, number: int, last: int) -> bool:
        return 0 < number_step(number, last) <= self.max_number_jump

    def admit(self, number: int, arrival_s: float) -> bool:
        last = self.last_number
        new_run = last is None or arrival_s - self._last_arrival >= self.new_run_pause
        if not new_run and not self._follows(number, last):
            if self._suspect is not None and self._follows(number, self._suspect):
                new_run = True                      # it continues from the jump: the source really jumped
            else:
                ahead = number_step(number, last)
                if ahead == 0:
                    reason = "repeated"
                elif ahead > 0:
                    reason, self._suspect = "out_of_sequence", number
                else:
                    reason = "late"
                self.rejected[reason] += 1
                return False
        if new_run:
            self.runs += 1
        self.last_number, self._last_arrival, self._suspect = number, arrival_s, None
        return True
