"""Where live frames come from: OSC over UDP, and replay of a recorded take (paced by an injected clock).

Thin pumps around :mod:`streamer.formats.osc`; no per-frame maths here.
"""

from __future__ import annotations

import errno
import logging
import socket
import struct
import time as _time
from typing import NamedTuple

import numpy as np

from streamer.core.take import Take
from streamer.errors import UsageError
from streamer.formats import osc
from streamer.formats.osc_layouts import DEFAULT_PREFIX
from streamer.live.config import format_hostport, parse_hostport  # noqa: F401  (re-exported: one parser of addresses)

log = logging.getLogger(__name__)

#: Receive buffer asked of the kernel for the input socket (bytes): room for a few hundred frames of 41 markers.
INPUT_RCVBUF = 1 << 20


def open_udp(host: str, port: int, *, rcvbuf: int | None = INPUT_RCVBUF) -> socket.socket:
    """A non-blocking UDP socket bound to ``host:port`` (IPv4 or IPv6 by the host's form)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise UsageError(f"cannot resolve {host!r}: {exc.strerror}") from exc
    family, _, _, _, address = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        if rcvbuf:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise UsageError(f"cannot listen on {format_hostport(host, port)}: {exc.strerror}") from exc
    sock.setblocking(False)
    return sock


class Datagram(NamedTuple):
    """A received datagram: ``arrival_ns`` is :func:`time.perf_counter_ns` right after it was read. (A named tuple:
    one is made for every datagram read, and a tuple is the cheapest object to make.)"""

    data: bytes
    peer: tuple
    arrival_ns: int


def drain(sock: socket.socket, limit: int) -> list[Datagram]:
    """Read what is waiting on a non-blocking socket, at most ``limit`` datagrams, without blocking."""
    out = []
    recv = sock.recvfrom
    clock = _time.perf_counter_ns
    for _ in range(limit):
        try:
            data, peer = recv(65536)
        except (BlockingIOError, InterruptedError):
            break
        except OSError as exc:
            # ICMP errors from earlier sends on this socket surface here on some systems; they are not input.
            if exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET, errno.EHOSTUNREACH, errno.ENETUNREACH):
                continue
            raise
        out.append(Datagram(data, peer, clock()))
    return out


# ------------------------------------------------------------------------------------------------------ replay


class ReplaySchedule:
    """Which frame to send when, for a take replayed at ``speed`` times its rate, optionally looped.

    Frame ``k`` (counting across loops) carries number ``first_frame + k`` and time ``start_time + k / rate`` and is
    due ``k / (rate * speed)`` seconds after the start, so numbers and times keep increasing across loops.
    """

    def __init__(self, take: Take, speed: float = 1.0, loop: bool = False):
        if not (np.isfinite(speed) and speed > 0):
            raise UsageError(f"--speed must be positive, got {speed}")
        if take.n_frames == 0:
            raise UsageError("the take has no frames")
        self.take = take
        self.speed = float(speed)
        self.loop = loop
        self.interval = 1.0 / (take.rate * self.speed)
        last = take.first_frame + (take.n_frames - 1)
        if last > 2**31 - 1 or take.first_frame < -(2**31):
            raise UsageError("frame numbers do not fit in OSC's int32")

    @property
    def total(self) -> int | None:
        """Frames in the whole replay (None when looping forever)."""
        return None if self.loop else self.take.n_frames

    def frame(self, k: int) -> tuple[int, float, np.ndarray]:
        """Number, time and (K, 3) positions of the ``k``-th frame sent."""
        take = self.take
        return take.first_frame + k, take.start_time + k / take.rate, take.frames[k % take.n_frames]

    def due(self, k: int) -> float:
        return k * self.interval


class Replayer:
    """Sends a take as ``/mocap/frame`` datagrams, paced by the frame times.

    ``clock()`` returns seconds, ``sleep(s)`` waits; both injected so a test can drive time. When the sender falls
    behind by more than one frame interval (the machine stalled), the schedule shifts instead of sending the missed
    frames back to back: every frame is sent, never in a burst. The marker names go out on ``/mocap/markers`` first
    and again every ``names_every`` seconds.

    Args:
        send: called with each datagram (bytes).
    """

    def __init__(self, schedule: ReplaySchedule, send, *, clock=_time.monotonic, sleep=_time.sleep,
                 names_every: float = 1.0):
        self.schedule = schedule
        self.send = send
        self.clock = clock
        self.sleep = sleep
        self.names_every = names_every
        take = schedule.take
        self._names = osc.encode_message(osc.MARKERS_ADDRESS, "s" * take.n_markers, take.markers)
        self._head = osc.message_header(osc.FRAME_ADDRESS, "id" + "f" * (3 * take.n_markers))
        self.sent = 0
        self.shifts = 0

    def encode_frame(self, k: int) -> bytes:
        number, t, positions = self.schedule.frame(k)
        return self._head + struct.pack(">id", number, t) + np.asarray(positions, dtype=">f4").tobytes()

    def run(self, max_frames: int | None = None, stop=lambda: False) -> int:
        """Send frames until the take ends (or ``max_frames``, or ``stop()`` is true); returns frames sent."""
        total = self.schedule.total
        if max_frames is not None:
            total = max_frames if total is None else min(total, max_frames)
        interval = self.schedule.interval
        start = self.clock()
        next_names = start
        k = 0
        while (total is None or k < total) and not stop():
            due = start + self.schedule.due(k)
            now = self.clock()
            if now < due:
                self.sleep(due - now)
                now = self.clock()
            elif now - due > interval:
                start += now - due  # fell behind: shift the schedule rather than burst
                self.shifts += 1
            if now >= next_names:
                self.send(self._names)
                next_names = now + self.names_every
            self.send(self.encode_frame(k))
            k += 1
        self.sent = k
        return k


class UdpSender:
    """Sends datagrams to one ``host:port`` from an unbound UDP socket."""

    def __init__(self, host: str, port: int):
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise UsageError(f"cannot resolve {host!r}: {exc.strerror}") from exc
        family, _, _, _, self.address = infos[0]
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.errors = 0
        self.last_error: str | None = None

    def __call__(self, datagram: bytes) -> None:
        try:
            self.sock.sendto(datagram, self.address)
        except OSError as exc:
            self.errors += 1  # nobody listening yet is normal for a replay; the receiver may start later
            self.last_error = exc.strerror or str(exc)

    def close(self):
        self.sock.close()


# ------------------------------------------------------------------------------------------- daemon output


#: Most elements (markers, channels or names) a chunked output message may announce: a receiver allocates
#: ``total`` slots when the first chunk comes, so a hostile or corrupt count must not decide that alone.
MAX_OUTPUT_ELEMENTS = 65536


class OutputFrame(NamedTuple):
    """A frame :class:`OutputAssembler` put together: ``kind`` "markers" (values (K, 3)) or "muscles" ((C,)), and
    the performer whose address it came on (None: the only performer's, ``PREFIX/markers``)."""

    kind: str
    number: int
    time: float
    values: np.ndarray
    performer: str | None = None


#: What follows ``PREFIX/`` (or ``PREFIX/NAME/``) in the daemon's OSC output: (kind, part).
_OUTPUT_PARTS = {
    f"{kind}{tail}": (kind, part)
    for kind in ("markers", "muscles")
    for tail, part in (("", "frame"), (osc.CHUNK_SUFFIX, "chunk"), ("/names", "names"),
                       ("/names" + osc.CHUNK_SUFFIX, "names chunk"))
}


class OutputAssembler:
    """Reads what the daemon sends on ``--osc-out`` back into frames (for ``streamer record`` and tests).

    Feed it datagrams; it assembles ``PREFIX/markers`` (whole or in chunks) into (K, 3) frames, and keeps the
    latest marker and channel names; ``PREFIX/muscles`` frames the same way. With several performers the daemon
    sends each on ``PREFIX/NAME/...``: each performer's frames and names are assembled on their own, and each
    :class:`OutputFrame` says whose it is. ``prefix``: the output's ``?prefix=`` (default ``/streamer``).

    Everything read from the network is checked before it is used: argument types, ``0 <= first < total <=``
    :data:`MAX_OUTPUT_ELEMENTS`, chunks that fit inside ``total`` and agree with the frame's earlier chunks. A chunk
    that repeats elements already received (a duplicated datagram) adds nothing: a frame is complete when every
    element has come once. A refused message raises :class:`~streamer.formats.osc.OscRejected` and changes nothing.
    """

    def __init__(self, prefix: str = DEFAULT_PREFIX):
        self.prefix = prefix.rstrip("/")
        self._names: dict[tuple[str | None, str], tuple[str, ...]] = {}
        self._partial: dict[tuple[str | None, str, int], dict] = {}
        self._names_partial: dict[tuple[str | None, str], dict] = {}

    @property
    def marker_names(self) -> tuple[str, ...] | None:
        """The only performer's marker names (None until announced); :meth:`names` for one of several."""
        return self.names("markers")

    @property
    def channel_names(self) -> tuple[str, ...] | None:
        return self.names("muscles")

    def names(self, kind: str, performer: str | None = None) -> tuple[str, ...] | None:
        """The latest ``kind`` ("markers" or "muscles") names announced for ``performer``, or None."""
        return self._names.get((performer, kind))

    def _route(self, address: str):
        """(performer, kind, part) of one of the daemon's output addresses, or None for any other address."""
        head = self.prefix + "/"
        if not address.startswith(head):
            return None
        rest = address[len(head):]
        known = _OUTPUT_PARTS.get(rest)
        if known is not None:
            return (None, *known)
        performer, _, tail = rest.partition("/")
        known = _OUTPUT_PARTS.get(tail)
        return (performer, *known) if known is not None and performer else None

    def feed(self, data: bytes) -> list[OutputFrame]:
        """The frames this datagram completes. Raises :class:`~streamer.formats.osc.OscRejected` for a malformed
        datagram."""
        out = []
        for message in osc.parse_datagram(data):
            route = self._route(message.address)
            if route is None:
                continue
            performer, kind, part = route
            address, args = message.address, message.args
            if part == "frame":
                width = 3 if kind == "markers" else 1
                _check_types(message, "id", "f")
                values = np.array(args[2:], dtype=np.float64)
                if len(values) % width:
                    raise osc.OscRejected("bad_count", f"{len(values)} values are not whole markers", address)
                out.append(OutputFrame(kind, args[0], float(args[1]),
                                       values.reshape(-1, 3) if kind == "markers" else values, performer))
            elif part == "chunk":
                frame = self._chunk(message, performer, kind)
                if frame is not None:
                    out.append(frame)
            elif part == "names":
                _check_types(message, "", "s")
                self._names[(performer, kind)] = tuple(args)
            else:
                _check_types(message, "ii", "s")
                first, total = args[0], args[1]
                names = args[2:]
                _check_span(first, total, len(names), address)
                key = (performer, kind)
                entry = self._names_partial.get(key)
                if entry is None or len(entry["names"]) != total:  # a new announcement (e.g. a restarted daemon)
                    entry = self._names_partial[key] = {"names": [None] * total}
                entry["names"][first:first + len(names)] = names
                if all(n is not None for n in entry["names"]):
                    self._names[key] = tuple(entry["names"])
                    del self._names_partial[key]
        return out

    def _chunk(self, message: osc.OscMessage, performer: str | None, kind: str) -> OutputFrame | None:
        """Store one frame chunk; the whole frame once all its elements came."""
        address, args = message.address, message.args
        width = 3 if kind == "markers" else 1
        _check_types(message, "idii", "f")
        number, t, first, total = args[0], float(args[1]), args[2], args[3]
        n_values = len(args) - 4
        if n_values % width:
            raise osc.OscRejected("bad_count", f"{n_values} values are not whole markers", address)
        count = n_values // width
        _check_span(first, total, count, address)
        key = (performer, kind, number)
        entry = self._partial.get(key)
        if entry is not None and len(entry["seen"]) != total:
            raise osc.OscRejected("bad_value", f"frame {number}: chunk says {total} elements, an earlier chunk of "
                                  f"the same frame said {len(entry['seen'])}", address)
        if entry is None:
            entry = self._partial[key] = {"values": np.full(total * width, np.nan),
                                          "seen": np.zeros(total, dtype=bool), "missing": total}
            if len(self._partial) > 64:  # chunks of frames that never completed (lost datagrams)
                self._partial.pop(next(iter(self._partial)))
        entry["values"][first * width:(first + count) * width] = args[4:]
        seen = entry["seen"][first:first + count]
        entry["missing"] -= count - int(np.count_nonzero(seen))  # a repeated element is not counted twice
        seen[:] = True
        if entry["missing"] > 0:
            return None
        del self._partial[key]
        values = entry["values"]
        return OutputFrame(kind, number, t, values.reshape(-1, 3) if kind == "markers" else values, performer)


def _check_types(message: osc.OscMessage, head: str, rest: str) -> None:
    """Refuse a message whose type tags are not ``head`` followed by any number of ``rest``."""
    types = message.types
    if not types.startswith(head) or types[len(head):].strip(rest):
        raise osc.OscRejected("bad_types", f"expected ',{head}{rest}...', got ',{types}'", message.address)


def _check_span(first: int, total: int, count: int, address: str) -> None:
    """Refuse a chunk unless ``0 <= first < total <= MAX_OUTPUT_ELEMENTS`` and its ``count`` elements fit."""
    if not 0 < total <= MAX_OUTPUT_ELEMENTS:
        raise osc.OscRejected("bad_value", f"total of {total} elements is outside 1..{MAX_OUTPUT_ELEMENTS}", address)
    if not 0 <= first < total:
        raise osc.OscRejected("bad_value", f"first element {first} is outside 0..{total - 1}", address)
    if count < 1 or first + count > total:
        raise osc.OscRejected("bad_count", f"{count} elements from {first} do not fit in {total}", address)
