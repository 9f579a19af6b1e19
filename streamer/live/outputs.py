"""The live session's outputs: what each destination gets of a frame, encoded, with its own rate cap. Pure.

An output turns a processed frame into payloads (datagrams for the UDP outputs, a record for the recorder); the
session hands them to the pump, which owns the sockets and files. Each output keeps one encoder per performer it
serves (their markers and channels differ), and counts what it produced and what failed.
"""

from __future__ import annotations

import enum

from streamer.formats import osc


class OutputKind(enum.Enum):
    OSC = "osc"
    VMC = "vmc"
    RECORDER = "recorder"


class RateCap:
    """At most ``max_rate`` frames a second, by arrival time: a frame is sent when at least ``1 / max_rate`` has
    passed since the last one sent (less a quarter of the stream's own interval, so a 60 Hz cap on a 240 Hz stream
    sends every 4th frame steadily instead of every 5th). The frame sent is always the newest; none is held back."""

    def __init__(self, max_rate: float | None):
        self.interval = None if max_rate is None else 1.0 / float(max_rate)
        self._last_sent: float | None = None
        self._last_seen: float | None = None
        self._stream_interval = 0.0

    def admit(self, now_s: float) -> bool:
        if self.interval is None:
            return True
        if self._last_seen is not None:
            step = now_s - self._last_seen
            if step > 0:  # a running estimate of the stream's own interval
                self._stream_interval += 0.1 * (step - self._stream_interval) if self._stream_interval else step
        self._last_seen = now_s
        if self._last_sent is not None and now_s - self._last_sent < self.interval - 0.25 * self._stream_interval:
            return False
        self._last_sent = now_s
        return True


class Output:
    """Base of the outputs.

    Attributes:
        name: unique, as shown in /status and named by ``set_output`` (``"osc 127.0.0.1:9001"``).
        kind: an :class:`OutputKind`.
        destination: (host, port) for the UDP outputs, the file path for the recorder.
        performers: the performers it serves (None: all).
        enabled: False while switched off by a control request, or for good once ``failed`` is set.
        produced: payloads handed to the pump; errors: payloads the pump could not send.
    """

    kind: OutputKind

    def __init__(self, name: str, destination, performers=None, max_rate: float | None = None):
        self.name = name
        self.destination = destination
        self.performers = None if performers is None else frozenset(performers)
        self.enabled = True
        self.failed: str | None = None
        self.produced = 0
        self.errors = 0
        self.max_rate = max_rate
        self._caps: dict[str, RateCap] = {}

    def serves(self, performer: str) -> bool:
        return self.performers is None or performer in self.performers

    def admit(self, performer: str, now_s: float) -> bool:
        """Should this frame of ``performer`` go out (the rate cap)?"""
        if self.max_rate is None:
            return True
        cap = self._caps.get(performer)
        if cap is None:
            cap = self._caps[performer] = RateCap(self.max_rate)
        return cap.admit(now_s)

    # Each returns a list of payloads (possibly empty). ``view`` is the performer (see session.PerformerView).
    def markers(self, view, result) -> list:
        return []

    def muscles(self, view, result) -> list:
        return []

    def names(self, view) -> list:
        return []

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind.value, "enabled": self.enabled}

    def stats(self) -> dict:
        return {**self.describe(), "sent": self.produced - self.errors, "errors": self.errors,
                "failed": self.failed, "max_rate": self.max_rate}


def performer_prefix(view, several: bool) -> str:
    """The OSC address prefix of a performer's messages: ``/streamer`` alone, ``/streamer/NAME`` among several."""
    return f"/streamer/{view.name}" if several else "/streamer"


class OscOutput(Output):
    """``/streamer/markers`` and ``/streamer/muscles`` per frame and the names (see :mod:`streamer.formats.osc`);
    among several performers each one's under ``/streamer/NAME/...``."""

    kind = OutputKind.OSC

    def __init__(self, name, destination, views, several: bool, performers=None, max_rate=None,
                 max_datagram: int = osc.MAX_DATAGRAM):
        super().__init__(name, destination, performers, max_rate)
        self._markers, self._muscles, self._names = {}, {}, {}
        for view in views:
            if not self.serves(view.name):
                continue
            prefix = performer_prefix(view, several)
            self._markers[view.name] = osc.FrameEncoder(prefix + "/markers", len(view.markers), 3, max_datagram)
            self._muscles[view.name] = (osc.FrameEncoder(prefix + "/muscles", len(view.channels), 1, max_datagram)
                                        if view.channels else None)
            names = osc.encode_names(prefix + "/markers/names", view.markers, max_datagram)
            if view.channels:
                names += osc.encode_names(prefix + "/muscles/names", view.channels, max_datagram)
            self._names[view.name] = names

    def markers(self, view, result):
        return self._markers[view.name].encode(result.number, result.time, result.exaggerated)

    def muscles(self, view, result):
        encoder = self._muscles[view.name]
        if encoder is None or result.contractions is None:
            return []
        return encoder.encode(result.number, result.time, result.contractions)

    def names(self, view):
        return self._names[view.name]


class VmcOutput(Output):
    """The VMC protocol's blend shapes, one Apply per frame (see :mod:`streamer.formats.osc`). Serves one
    performer: an avatar is one face."""

    kind = OutputKind.VMC

    def __init__(self, name, destination, blend_map, performer: str, max_rate=None,
                 max_datagram: int = osc.MAX_DATAGRAM):
        super().__init__(name, destination, (performer,), max_rate)
        self.blend_map = blend_map
        self._encoder = osc.VmcEncoder(blend_map.names, max_datagram)

    def muscles(self, view, result):
        if result.contractions is None:
            return []
        return self._encoder.encode(result.time, self.blend_map.apply(result.contractions))


class RecorderOutput(Output):
    """The exaggerated markers of one performer, as ``(number, time, exaggerated)`` records for the pump's
    recorder (which spools them and writes the take on stop)."""

    kind = OutputKind.RECORDER

    def __init__(self, name, path, performer: str):
        super().__init__(name, path, (performer,), None)

    def markers(self, view, result):
        return [(result.number, result.time, result.exaggerated)]
