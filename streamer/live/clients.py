"""A WebSocket client's outbox, pure: control messages, frames and bulk data kept apart.

Three lanes, taken in this order by the client's writer:

1. **control** (hello, acks, errors, state, status): few, always delivered, in order. Beyond ``control_maxlen``
   waiting (a client that stopped reading through a minute of status pushes) the oldest are dropped, except the
   latest state message, which is never dropped: a stalled client may miss intermediate states but always gets
   the current one.
2. **frames** (JSON as UTF-8 bytes, encoded once for every client): the newest ``maxlen``; older ones are
   dropped (counted in ``dropped``). A slow client loses its oldest frames and never slows anyone else.
3. **bulk** (the preview mesh's basis, megabytes for an adapted rig): sent only when no frame is waiting, so a
   page that is still loading its face never delays its frames, and the pump paces bulk sends across clients.

Nothing here blocks or awaits: the pump sets :attr:`ClientQueue.notify` to wake its writer when a message arrives.
The session's thread fills a queue and the web server's thread empties it, so each queue locks itself (briefly:
never while calling ``notify``).
"""

from __future__ import annotations

import collections
import threading

from streamer.errors import UsageError


class ClientQueue:
    #: Control messages kept waiting at most by default (a minute of status pushes and more).
    CONTROL_MAXLEN = 64

    def __init__(self, name: str, maxlen: int, control_maxlen: int = CONTROL_MAXLEN, performer: str | None = None,
                 control: bool = False):
        if maxlen < 1 or control_maxlen < 2:
            raise UsageError(f"client queue lengths must be at least 1 (frames) and 2 (control), got {maxlen}, "
                             f"{control_maxlen}")
        self.name = name
        self.performer = performer
        self.control_allowed = control
        self.frames: collections.deque = collections.deque(maxlen=maxlen)
        self.control: collections.deque = collections.deque()  # bounded by hand: see put_control
        self.bulk: collections.deque = collections.deque()
        self.control_maxlen = control_maxlen
        self._latest_state = None  # the newest state message, while it waits in ``control``
        self.dropped = 0
        self.sent = 0
        self.closed = False
        self._lock = threading.Lock()
        #: Called (no arguments) whenever a message is queued; the pump's wake-up.
        self.notify = _nothing

    def put_frame(self, text) -> None:
        with self._lock:
            if len(self.frames) == self.frames.maxlen:
                self.dropped += 1
            self.frames.append(text)
        self.notify()

    def put_control(self, text) -> None:
        with self._lock:
            self._put_control(text)
        self.notify()

    def _put_control(self, text) -> None:
        control = self.control
        control.append(text)
        if len(control) > self.control_maxlen:
            if control[0] is self._latest_state:
                del control[1]  # the oldest other message goes; the current state stays
            else:
                control.popleft()

    def put_state(self, text) -> None:
        """A state message: queued like any control message, and never the one dropped while it is the latest."""
        with self._lock:
            self._latest_state = text
            self._put_control(text)
        self.notify()

    def put_bulk(self, texts) -> None:
        with self._lock:
            self.bulk.extend(texts)
        self.notify()

    def waiting(self) -> bool:
        """Whether a message waits in any lane."""
        return bool(self.control or self.frames or self.bulk)

    def next_message(self) -> tuple[str, object] | None:
        """``(lane, message)`` of the next message to send ("control", "frame" or "bulk"), or None."""
        with self._lock:
            if self.control:
                text = self.control.popleft()
                if text is self._latest_state:
                    self._latest_state = None
                return "control", text
            if self.frames:
                return "frame", self.frames.popleft()
            if self.bulk:
                return "bulk", self.bulk.popleft()
            return None

    def next_small(self, max_bytes: int):
        """The next control or frame message if it is at most ``max_bytes`` long, else None (a bulk message, a long
        one or none: it stays, for :meth:`next_message`)."""
        with self._lock:
            lane = self.control if self.control else self.frames
            if not lane or len(lane[0]) > max_bytes:
                return None
            text = lane.popleft()
            if text is self._latest_state:
                self._latest_state = None
            return text

    def close(self) -> None:
        self.closed = True
        self.notify()


def _nothing() -> None:
    pass
