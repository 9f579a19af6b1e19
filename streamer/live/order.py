"""Frame order of one sender: late, repeated, restarted and absurd frame numbers and time stamps. Pure.

A live sender's frames come with rising numbers and times. The session keeps one :class:`FrameOrder` per sender
(per source address and performer), so one sender's numbers never decide another's. For each decoded frame
:meth:`FrameOrder.classify` answers one of the :class:`Arrival` kinds, and :meth:`FrameOrder.accept` records a
frame once it has really been used (a rejected frame never becomes the last one).

The rules, for a frame ``(number, time)`` arriving at ``arrival`` (seconds, the pump's clock):

* The first frame of a sender starts run 1.
* After a silence of :data:`NEW_RUN_PAUSE_S` or more, any frame starts a new run (the sender restarted).
* Otherwise a number at or below the last accepted one is ``REPEATED`` or ``LATE``.
* A number more than :data:`MAX_NUMBER_JUMP` above the last, or a time that runs backwards or jumps more than
  :data:`MAX_TIME_STEP_S` ahead, is ``SUSPECT``: refused, and remembered. If the next frame continues from it (a
  sender that really jumped), that frame starts a new run; if the stream goes on from before (one absurd
  datagram), nothing changed. So one forged frame number costs nothing, and a real jump costs one frame.

Times feed the running statistics and the slew limit, which decay by elapsed time: :meth:`FrameOrder.pipeline_time`
gives the time to hand the pipeline, equal to the frame's own time until a new run re-bases it so that the
pipeline never sees a step longer than :data:`MAX_TIME_STEP_S` or a step backwards.
"""

from __future__ import annotations

import enum
import math

#: A sender whose frame number falls back after at least this long a silence starts a new run.
NEW_RUN_PAUSE_S = 1.0

#: The largest rise of the frame number from one frame to the next that is taken without question (a few
#: seconds of frames at the highest capture rates; a sender that skips more has restarted).
MAX_NUMBER_JUMP = 1000

#: The largest step of the frame time from one frame to the next taken without question, seconds.
MAX_TIME_STEP_S = 5.0

#: Frame times beyond this magnitude are refused outright (about 31 years of seconds): the pipeline's time
#: arithmetic keeps microsecond precision far beyond any real session.
MAX_ABS_TIME_S = 1e9


class Arrival(enum.Enum):
    OK = "ok"
    NEW_RUN = "new_run"
    LATE = "late"
    REPEATED = "repeated"
    SUSPECT = "out_of_sequence"
    BAD_TIME = "bad_time"

    @property
    def accepted(self) -> bool:
        return self in (Arrival.OK, Arrival.NEW_RUN)


class FrameOrder:
    """One sender's frame order (see the module docstring)."""

    def __init__(self, new_run_pause: float = NEW_RUN_PAUSE_S, max_number_jump: int = MAX_NUMBER_JUMP,
                 max_time_step: float = MAX_TIME_STEP_S):
        self.new_run_pause = new_run_pause
        self.max_number_jump = max_number_jump
        self.max_time_step = max_time_step
        self.last_number: int | None = None
        self.last_time: float | None = None
        self.last_arrival: float | None = None
        self.runs = 0
        self._suspect: tuple[int, float] | None = None
        self._offset = 0.0           # pipeline time - frame time, changed only when a run starts
        self._last_pipeline_time: float | None = None

    def _continues(self, number: int, time: float, from_number: int, from_time: float) -> bool:
        step = time - from_time
        return 0 < number - from_number <= self.max_number_jump and 0.0 <= step <= self.max_time_step

    def classify(self, number: int, time: float, arrival: float) -> Arrival:
        """What this frame is; changes nothing."""
        if not (math.isfinite(time) and abs(time) <= MAX_ABS_TIME_S):
            return Arrival.BAD_TIME
        if self.last_number is None:
            return Arrival.NEW_RUN
        if arrival - self.last_arrival >= self.new_run_pause:
            return Arrival.NEW_RUN
        if number == self.last_number:
            return Arrival.REPEATED
        if number < self.last_number:
            return Arrival.LATE
        if self._continues(number, time, self.last_number, self.last_time):
            return Arrival.OK
        if self._suspect is not None and self._continues(number, time, *self._suspect):
            return Arrival.NEW_RUN
        return Arrival.SUSPECT

    def refuse(self, number: int, time: float, kind: Arrival) -> None:
        """Record a refused frame (only a suspect one is remembered, to recognise a real jump)."""
        if kind is Arrival.SUSPECT:
            self._suspect = (number, time)

    def pipeline_time(self, time: float, kind: Arrival) -> float:
        """The time to hand the pipeline for an accepted frame of this kind (call before :meth:`accept`)."""
        if kind is Arrival.NEW_RUN and self._last_pipeline_time is not None:
            step = time - self.last_time
            if not 0.0 <= step <= self.max_time_step:
                # The sender's clock restarted or jumped: carry on from the last pipeline time with no time
                # elapsed (the statistics neither decay nor jump on an interval nobody measured).
                self._offset = self._last_pipeline_time - time
        return time + self._offset

    def accept(self, number: int, time: float, arrival: float, kind: Arrival) -> None:
        if kind is Arrival.NEW_RUN:
            self.runs += 1
        self._last_pipeline_time = time + self._offset
        self.last_number, self.last_time, self.last_arrival = number, time, arrival
        self._suspect = None
