"""The live session's outputs: what each destination gets of a frame, encoded, with its own rate cap. Pure.

An output turns a processed frame into payloads (datagrams for the UDP outputs, a record for the recorder); the
session hands them to the pump, which owns the sockets and files. Each output keeps one encoder per performer it
serves (their markers and channels differ), and counts what it produced and what failed. The byte layouts are the
codecs' (:mod:`streamer.formats.osc_layouts`, :mod:`streamer.formats.vmc`, :mod:`streamer.formats.livelink`).
"""

from __future__ import annotations

import enum

import numpy as np

from streamer.formats import osc
from streamer.formats.blendmap import ARKIT_52, BlendMap, parse_vmc_map, vmc_names
from streamer.formats.livelink import LiveLinkEncoder
from streamer.formats.osc_layouts import DEFAULT_PREFIX, RateCap, make_layout, performer_prefix
from streamer.formats.vmc import MAX_BUNDLE, VmcEncoder, head_pivot


class OutputKind(enum.Enum):
    OSC = "osc"
    VMC = "vmc"
    LIVELINK = "livelink"
    RECORDER = "recorder"


class Output:
    """Base of the outputs.

    Attributes:
        name: unique, as shown in /status and named by ``set_output`` (``"osc 127.0.0.1:9001"``).
        kind: an :class:`OutputKind`.
        destination: (host, port) for the UDP outputs, the file path for the recorder.
        performers: the performers it serves (None: all).
        enabled: False while switched off by a control request, or for good once ``failed`` is set.
        problem: why the pump cannot send to it now (it keeps trying), or None.
        produced: payloads handed to the pump; errors: payloads the pump could not send.
    """

    kind: OutputKind

    def __init__(self, name: str, destination, performers=None, max_rate: float | None = None):
        self.name = name
        self.destination = destination
        self.performers = None if performers is None else frozenset(performers)
        self.enabled = True
        self.failed: str | None = None
        #: Why the pump cannot send to it now (its destination does not resolve or cannot be reached; it is tried
        #: again), None while it can: set by the pump.
        self.problem: str | None = None
        self.produced = 0
        self.errors = 0          # payloads the pump could not send
        self.encode_errors = 0   # frames the encoder failed on (a bug)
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
                "encode_errors": self.encode_errors, "failed": self.failed, "problem": self.problem,
                "max_rate": self.max_rate}


class OscOutput(Output):
    """Markers and contractions per frame and the names, in the destination's layout (``typed``: today's
    ``/streamer/markers i d f...``; ``flat``; ``channels``); among several performers each one's under
    ``PREFIX/NAME/...``."""

    kind = OutputKind.OSC

    def __init__(self, name, destination, views, several: bool, performers=None, max_rate=None,
                 layout: str = "typed", prefix: str = DEFAULT_PREFIX, max_datagram: int = osc.MAX_DATAGRAM):
        super().__init__(name, destination, performers, max_rate)
        self.layout = layout
        self._layouts = {}
        for view in views:
            if self.serves(view.name):
                self._layouts[view.name] = make_layout(layout, view.markers, view.channels,
                                                       performer_prefix(view.name if several else None, prefix),
                                                       max_datagram)

    def markers(self, view, result):
        return self._layouts[view.name].markers(result.number, result.time, result.exaggerated)

    def muscles(self, view, result):
        return self._layouts[view.name].muscles(result.number, result.time, result.contractions)

    def names(self, view):
        return self._layouts[view.name].names()

    def describe(self) -> dict:
        return {**super().describe(), "layout": self.layout}


class VmcOutput(Output):
    """The VMC protocol: the blend shapes (one Apply per frame) and the head (``Root/Pos`` and the ``Head`` bone,
    in Unity's frame). Serves one performer: an avatar is one face."""

    kind = OutputKind.VMC

    def __init__(self, name, destination, blend_map, performer: str, units: str, neutral, max_rate=None,
                 max_bundle: int = MAX_BUNDLE, names: str = "map"):
        super().__init__(name, destination, (performer,), max_rate)
        self.blend_map = blend_map
        self.name_style = names
        self._encoder = VmcEncoder(vmc_names(blend_map.names, names), units, max_bundle,
                                   pivot=head_pivot(neutral, units))

    def describe(self) -> dict:
        return {**super().describe(), "names": self.name_style}

    def muscles(self, view, result):
        if result.contractions is None:
            return []
        return self._encoder.frame(result.time, self.blend_map.apply(result.contractions), result.head_pose)


class LiveLinkOutput(Output):
    """What Unreal's Live Link Face source reads: the 52 ARKit values, the head's yaw, pitch and roll, one datagram
    per frame. Serves one performer (the subject Unreal shows)."""

    kind = OutputKind.LIVELINK

    def __init__(self, name, destination, arkit_map, performer: str, subject: str, device_id: str,
                 fps: float = 60.0, max_rate=None):
        super().__init__(name, destination, (performer,), max_rate)
        self.arkit_map = arkit_map
        self.subject = subject
        self._encoder = LiveLinkEncoder(subject, device_id, fps)

    def muscles(self, view, result):
        if result.contractions is None:
            return []
        return [self._encoder.frame(result.number, result.time, self.arkit_map.apply(result.contractions),
                                    result.head_pose)]


class RecorderOutput(Output):
    """The exaggerated markers of one performer, as ``(number, time, exaggerated)`` records for the pump's
    recorder (which spools them and writes the take on stop)."""

    kind = OutputKind.RECORDER

    def __init__(self, name, path, performer: str):
        super().__init__(name, path, (performer,), None)

    def markers(self, view, result):
        return [(result.number, result.time, result.exaggerated)]


def warm_up() -> None:
    """Compile (or load from the cache) the outputs' kernels, the blend shape map's and the Live Link packet's, so a daemon's first frame compiles nothing (:func:`streamer.core.compiled.warm_up`
    does the same for the pipeline's)."""
    channels = ("a", "b")
    contractions = np.zeros(len(channels))
    BlendMap.identity(channels).apply(contractions)
    in_parts = parse_vmc_map('[blend]\nup = { "a+" = 1 }\n', channels)
    LiveLinkEncoder("warm-up", "warm-up").frame(0, 0.0, np.resize(in_parts.apply(contractions), len(ARKIT_52)),
                                                np.eye(4))
