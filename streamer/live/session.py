"""The live session: everything the daemon decides, without sockets or clocks of its own (sans-I/O).

The pump (:mod:`streamer.daemon`) feeds it what arrives and sends what it returns, in the way websockets'
``protocol.py`` and h11 work::

    session = LiveSession(performers, outputs)
    for send in session.receive_datagrams(batch):     # OSC datagrams read from the input socket
        transport[send.output].send(send.payload)     # yielded as soon as each is ready
    for send in session.receive_capture(frame, arrival_ns, source="natnet 10.0.0.5:1510"):
        ...
    client = session.open_client("ws#1", Role.CONTROL)  # a WebSocket client's outbox (streamer.live.clients)
    session.client_text(client, text)                   # a control message it sent

A batch of datagrams is decoded first, in order: marker declarations apply to the sender that made them from the
next frame on; frames that do not decode are rejected and counted at once and never count toward the backlog.
Then, per sender, if more than ``input_backlog`` decoded frames wait, the oldest are dropped as ``burst`` (the output
stays current). Control requests apply in their place in the batch, from the next frame on. Each frame is
checked against its sender's frame order (:class:`FrameOrder`), pushed through its performer's pipeline, and
its markers go out (yielded) before its muscle solve is paid for; then the contractions; then one JSON message for
the performer's WebSocket clients.

Every rejection is counted by reason (:data:`REASONS`) in /status and logged at most once per interval. The frame
order rules are written out above :class:`FrameOrder`.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import json
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from streamer.core.frames import MAX_NUMBER_JUMP, NEW_RUN_PAUSE_S, MarkerFrame, number_step
from streamer.errors import ClientRefused, InputError, OscRejected, UsageError, WireRejected
from streamer.formats import osc, wire
from streamer.live import controls
from streamer.live.access import Role, SenderFilter, parse_networks, token_matches
from streamer.live.clients import ClientQueue
from streamer.live.config import format_hostport
from streamer.live.telemetry import ChangeLog, KindLog, LatencyWindow, fault_key

log = logging.getLogger("streamer.daemon")

# ------------------------------------------------------------------------------------------------ frame order
#
# Frame order of one sender: late, repeated, restarted and absurd frame numbers and time stamps.
#
# A live sender's frames come with rising numbers and times. The session keeps one :class:`FrameOrder` per sender
# (per source address and performer), so one sender's numbers never decide another's. For each decoded frame
# :meth:`FrameOrder.classify` answers one of the :class:`Arrival` kinds, and :meth:`FrameOrder.accept` records a
# frame once it has really been used (a rejected frame never becomes the last one).
#
# The rules, for a frame ``(number, time)`` arriving at ``arrival`` (seconds, the pump's clock):
#
# * The first frame of a sender starts run 1.
# * After a silence of :data:`NEW_RUN_PAUSE_S` or more, any frame starts a new run (the sender restarted).
# * Otherwise a number at or below the last accepted one is ``REPEATED`` or ``LATE``, except where a 32-bit counter
#   wrapped: numbers are compared modulo 2^32, so 2^31 - 1 followed by -2^31 (or 2^32 - 1 by 0) continues.
# * A number more than :data:`MAX_NUMBER_JUMP` above the last, or a time that runs backwards or jumps more than
#   :data:`MAX_TIME_STEP_S` ahead, is ``SUSPECT``: refused, and remembered. If the next frame continues from it (a
#   sender that really jumped), that frame starts a new run; if the stream goes on from before (one absurd
#   datagram), nothing changed. So one forged frame number costs nothing, and a real jump costs one frame.
#
# Times feed the running statistics and the slew limit, which decay by elapsed time: :meth:`FrameOrder.pipeline_time`
# gives the time to hand the pipeline, equal to the frame's own time until a new run re-bases it so that the
# pipeline never sees a step longer than :data:`MAX_TIME_STEP_S` or a step backwards.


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


#: :attr:`Arrival.accepted` as a set, for the per-frame check.
_ACCEPTED = frozenset(kind for kind in Arrival if kind.accepted)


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
        self._rebase_from: float | None = None   # set on a takeover: the pipeline time the next frame follows

    def _continues(self, number: int, time: float, from_number: int, from_time: float) -> bool:
        step = time - from_time
        # Numbers compared modulo 2^32 (number_step): a 32-bit counter that wraps goes on counting.
        return 0 < number_step(number, from_number) <= self.max_number_jump and 0.0 <= step <= self.max_time_step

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
        if self._continues(number, time, self.last_number, self.last_time):
            return Arrival.OK
        if number_step(number, self.last_number) < 0:   # behind, across a wrap too
            return Arrival.LATE
        if self._suspect is not None and self._continues(number, time, *self._suspect):
            return Arrival.NEW_RUN
        return Arrival.SUSPECT

    def refuse(self, number: int, time: float, kind: Arrival) -> None:
        """Record a refused frame (only a suspect one is remembered, to recognise a real jump)."""
        if kind is Arrival.SUSPECT:
            self._suspect = (number, time)

    def take_over(self, pipeline_time: float | None) -> None:
        """This sender takes a performer over from another whose frames left the pipeline at ``pipeline_time``:
        its next frame is re-based as a restart of the same sender would be, against the pipeline's own time (its
        own last time, if it streamed the performer before, is not what the pipeline saw last)."""
        self._rebase_from = pipeline_time

    def pipeline_time(self, time: float, kind: Arrival) -> float:
        """The time to hand the pipeline for an accepted frame of this kind (call before :meth:`accept`)."""
        if self._rebase_from is not None:
            step = time - self._rebase_from
            self._offset = 0.0 if 0.0 <= step <= self.max_time_step else self._rebase_from - time
        elif kind is Arrival.NEW_RUN and self._last_pipeline_time is not None:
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
        self._rebase_from = None


# ------------------------------------------------------------------------------------------------ the session

#: Why a frame, message or connection was refused (keys of /status ``rejected``), beyond the OSC codec's own
#: (``streamer.formats.osc.REJECT_REASONS``) and the frame order's (:class:`Arrival`).
REASONS = (
    "burst",               # more than input_backlog frames waiting: the oldest dropped
    "pipeline",            # the pipeline refused the frame (InputError)
    "internal_error",      # a bug; logged with its traceback
    "bad_control",         # a control request the pipeline refused (out of range, unknown region...)
    "forbidden_sender",    # a datagram from outside --allow-from
    "bad_token",           # a control request without the control token
    "unknown_performer",   # a frame or control for a performer this daemon does not serve
    "other_sender",        # a frame for a performer another sender is streaming (it takes over after a pause)
    "unknown_subject",     # a capture subject no performer is bound to (counted once per frame)
    "too_many_clients",    # a WebSocket beyond max_clients
    "forbidden_origin",    # a WebSocket from a foreign web page
    "stalled_client",      # a WebSocket client that took no message for a while (closed)
)

#: Senders remembered per performer (their marker order and frame order); the least recently heard is forgotten.
MAX_SENDERS = 64


@dataclass
class PerformerSetup:
    """A performer as the daemon built it: a ready pipeline and what the page shows of it.

    Attributes:
        name: the performer's name (OSC prefix, page label).
        pipeline: its :class:`~streamer.core.pipeline.Pipeline` (with the rig's solver, if any).
        subject: the capture system's subject that streams it (None: the first whose markers fit).
        mesh: the preview's face (see :func:`streamer.formats.wire.encode_hello`), or None.
        regions: {region: [marker names]}; units: the calibration's length unit.
    """

    name: str
    pipeline: object
    subject: str | None = None
    mesh: dict | None = None
    regions: dict = field(default_factory=dict)
    units: str = "mm"

    @property
    def markers(self) -> tuple[str, ...]:
        return tuple(self.pipeline.markers)

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.pipeline.channels)


class Send:
    """A payload for one output: bytes for the UDP outputs, a ``(number, time, exaggerated)`` record for the
    recorder. (A plain class with slots: one is made for every datagram sent.)"""

    __slots__ = ("output", "payload")

    def __init__(self, output, payload):
        self.output = output
        self.payload = payload

    def __repr__(self) -> str:
        return f"Send({self.output!r}, {self.payload!r})"


class _Sender:
    """One sender of one performer: its declared marker order and its frame order."""

    __slots__ = ("key", "decoder", "order")

    def __init__(self, key, decoder, order):
        self.key, self.decoder, self.order = key, decoder, order


class Performer:
    """A performer's live state in the session: its pipeline, its senders and its counters."""

    def __init__(self, setup: PerformerSetup, several: bool):
        self.name = setup.name
        self.pipeline = setup.pipeline
        self.subject = setup.subject
        self.mesh = setup.mesh
        self.regions = setup.regions or {}
        self.units = setup.units or "mm"
        self.markers = setup.markers
        self.channels = setup.channels
        self.frame_address = f"/mocap/{self.name}/frame" if several else osc.FRAME_ADDRESS
        self.markers_address = f"/mocap/{self.name}/markers" if several else osc.MARKERS_ADDRESS
        self.senders: collections.OrderedDict = collections.OrderedDict()
        self.frames_out = 0
        self.last_number: int | None = None
        self.runs = 0                  # runs of frames taken (a sender's first frames, or a restart), only rising
        self.owner = None              # the sender whose frames this performer takes (see LiveSession._process)
        self.outputs: list = []        # the session's outputs that serve this performer (set by the session)
        self.owner_arrival = 0.0
        self.last_pipeline_time: float | None = None   # the time the pipeline last saw (any sender's)
        self.processing = LatencyWindow()
        self.end_to_end = LatencyWindow()
        self.rejected: collections.Counter = collections.Counter()
        self.mappings: dict[tuple, tuple] = {}   # capture marker names -> (source index, calibration index)
        self.mapping_status: dict = {}
        self._index = {name: i for i, name in enumerate(self.markers)}
        # The hello's mesh and the basis messages are encoded once; every client gets the same text.
        self.mesh_json = None if self.mesh is None else wire.encode_mesh(self.mesh)
        basis = None if self.mesh is None else self.mesh.get("basis")
        # The mesh basis goes to each page as one message per channel after the hello: encoded once.
        self.basis_messages = [] if basis is None else [wire.encode_basis(c, b) for c, b in enumerate(basis)]
        # The marker view's W, one message per marker column after the basis, encoded once too.
        warp = None if self.mesh is None else self.mesh.get("warp")
        self.warp_messages = [] if warp is None else [wire.encode_warp(k, warp.weights[:, k])
                                                       for k in range(warp.weights.shape[1])]

    def sender(self, key) -> _Sender:
        state = self.senders.get(key)
        if state is None:
            if len(self.senders) >= MAX_SENDERS:
                # Forget the least recently heard sender, never the one streaming: a flood of new source ports
                # must not reset the stream's own marker order.
                oldest = next(k for k in self.senders if k != self.owner)
                del self.senders[oldest]
            state = self.senders[key] = _Sender(key, osc.FrameDecoder(self.markers, self.frame_address), FrameOrder())
        else:
            self.senders.move_to_end(key)
        return state

    def mapping(self, names: tuple) -> tuple:
        """(source indices, calibration indices, calibration markers missing, source names ignored) for a capture
        subject's marker names."""
        found = self.mappings.get(names)
        if found is None:
            pairs = [(s, self._index[n]) for s, n in enumerate(names) if n in self._index]
            named = set(names)
            found = (np.array([s for s, _ in pairs], dtype=np.intp), np.array([d for _, d in pairs], dtype=np.intp),
                     tuple(m for m in self.markers if m not in named),
                     tuple(n for n in names if n not in self._index))
            if len(self.mappings) > 16:  # a source that renames its markers over and over
                self.mappings.clear()
            self.mappings[names] = found
        return found


class LiveSession:
    """See the module docstring.

    Args:
        performers: :class:`PerformerSetup` each (one for the single-calibration form).
        outputs: :class:`~streamer.live.outputs.Output` each.
        input_backlog: decoded frames per sender per batch beyond which the oldest are dropped.
        allow_from: networks that may send OSC frames and control (``ADDRESS[/BITS]`` strings or networks).
        control_token: required of every control request, or None.
        client_queue: frames queued per WebSocket client; max_clients: clients served at once.
        log_interval: seconds between two log lines of one kind of fault.
        several: the performers are some of several (addresses ``/mocap/NAME/...``); default: more than one here.
        clock: ``() -> int`` nanoseconds, monotonic (arrival times come from the same clock);
        wall_clock: ``() -> float`` Unix seconds (the ``sent`` field of the page's frames).
    """

    def __init__(self, performers, outputs=(), *, input_backlog: int = 32, allow_from=("127.0.0.0/8", "::1/128"),
                 control_token: str | None = None, client_queue: int = 32, max_clients: int = 64,
                 log_interval: float = 10.0, clock=time.perf_counter_ns, wall_clock=time.time,
                 several: bool | None = None):
        performers = list(performers)
        if not performers:
            raise UsageError("a live session needs at least one performer")
        if several is None:  # a worker of several (serve --workers) serves one of many: it says so
            several = len(performers) > 1
        self.performers = {p.name: Performer(p, several) for p in performers}
        self.several = several
        # The names a page may pick from: this session's, or (a worker of serve --workers) the whole daemon's.
        self.performer_names = list(self.performers)
        self.outputs = list(outputs)
        names = [o.name for o in self.outputs]
        if len(set(names)) != len(names):
            raise UsageError(f"an output is given twice: {', '.join(sorted({n for n in names if names.count(n) > 1}))}")
        self.input_backlog = input_backlog
        networks = allow_from if allow_from and not isinstance(allow_from[0], str) else parse_networks(allow_from)
        self.sender_filter = SenderFilter(networks)
        self.control_token = control_token
        self.client_queue = client_queue
        self.max_clients = max_clients
        self.clock = clock
        self.wall_clock = wall_clock
        self.kind_log = KindLog(log, log_interval, clock=lambda: self.clock() * 1e-9)
        self.change_log = ChangeLog(log, 1.0, clock=lambda: self.clock() * 1e-9)
        self.frames_in = 0
        self.rejected: collections.Counter = collections.Counter()
        self.output_errors: collections.Counter = collections.Counter()
        self.clients: set[ClientQueue] = set()
        self.client_dropped: dict[str, int] = {}
        self.sources: dict[str, dict] = {}   # capture sources' own status, set by the pump
        for p in self.performers.values():  # the outputs that serve each performer (fixed once built)
            p.outputs = [o for o in self.outputs if o.serves(p.name)]
        self._by_frame_address = {p.frame_address: p for p in self.performers.values()}
        self._by_markers_address = {p.markers_address: p for p in self.performers.values()}
        self._by_subject = {p.subject: p for p in self.performers.values() if p.subject is not None}
        self._unbound = [p for p in self.performers.values() if p.subject is None]
        self._started_ns = clock()

    # -------------------------------------------------------------------------------------------- bookkeeping

    def reject(self, reason: str, text: str, performer: Performer | None = None, key: str | None = None) -> None:
        """Count a refusal and log it (once per interval per ``key``, default the reason)."""
        self.rejected[reason] += 1
        if performer is not None:
            performer.rejected[reason] += 1
        self.kind_log(reason, text, key=key)

    def output_failed(self, output, what: str, exc: BaseException, disable: bool = False) -> None:
        """An output could not take a payload (the pump's send failed, or its encoder raised): count it by output,
        log it once per interval, go on. ``disable``: it gave up for good (the recorder on a full disk)."""
        output.errors += 1
        self.output_errors[output.name] += 1
        if disable:
            output.enabled = False
            output.failed = output.failed or f"{what}: {getattr(exc, 'strerror', None) or exc}"
        gave_up = "; it is disabled" if not output.enabled else ""
        self.kind_log(f"output_error {output.name}", f"{what} failed: {exc!r}{gave_up}",
                      logging.ERROR if disable or not isinstance(exc, OSError) else logging.WARNING)

    def _who(self, peer) -> str:
        if peer and peer[0] == "capture":
            return str(peer[1])
        return format_hostport(*peer[:2]) if peer else "?"

    # -------------------------------------------------------------------------------------------- OSC input

    def receive_datagrams(self, batch):
        """Handle a batch of :class:`~streamer.sources.Datagram` (data, peer, arrival_ns), in order. Decodes the
        whole batch at once, then returns an iterator that processes its frames and yields :class:`Send` items as
        each is ready (so a frame's markers go out before its muscles are solved): the pump must exhaust it."""
        return self._act(self._decode_batch(batch))

    def _act(self, events):
        """Second pass: per performer and sender only the newest ``input_backlog`` frames (another sender's flood
        never trims the stream's own frames); controls in their place."""
        skip = collections.Counter()
        for event in events:
            if event[0] == "frame":
                skip[event[2]] += 1
        for sender in list(skip):
            skip[sender] -= self.input_backlog
        # Every performer's markers of the batch go out before any of their muscle solves is paid for (a capture
        # tick's performers arrive together, and the last one's markers need not wait for the others' solves). A
        # performer's second frame in the batch, or a control request, first finishes what was deferred, so each
        # pipeline sees exactly the calls it would one frame at a time.
        deferred: list = []
        waiting = set()  # the performers with a frame in deferred
        for event in events:
            if event[0] == "control":
                yield from self._finish_deferred(deferred)
                waiting.clear()
                _, request, who = event
                self.control(request, who)
                continue
            _, performer, sender, frame, arrival_ns = event
            if skip[sender] > 0:
                skip[sender] -= 1
                self.reject("burst", f"more than {self.input_backlog} frames waiting for {performer.name}; dropped "
                                     f"the oldest to stay current", performer)
                continue
            if performer in waiting:
                yield from self._finish_deferred(deferred)
                waiting.clear()
            yield from self._process(performer, sender, frame.number, frame.time, frame.positions, arrival_ns,
                                     deferred)
            if deferred and deferred[-1][0] is performer:
                waiting.add(performer)
        yield from self._finish_deferred(deferred)

    def _decode_batch(self, batch) -> list:
        """First pass: every datagram decoded in order; returns the frames and control requests to act on."""
        events = []
        allows = self.sender_filter.allows
        for datagram in batch:
            peer = datagram.peer
            if not allows(peer[0]):
                self.reject("forbidden_sender", f"from {self._who(peer)}: not in allow_from")
                continue
            data = datagram.data
            # The fast path: one plain frame message of the layout its sender uses.
            if data[:7] == b"/mocap/":
                end = data.find(b"\0", 7)
                performer = self._by_frame_address.get(data[:end].decode("latin-1")) if end > 0 else None
                if performer is not None:
                    sender = performer.sender(peer)
                    try:
                        frame = sender.decoder.decode_datagram(data)
                    except OscRejected as exc:
                        self.frames_in += 1
                        self.reject(exc.reason, f"from {self._who(peer)}: {exc}", performer)
                        continue
                    if frame is not None:
                        self.frames_in += 1
                        events.append(("frame", performer, sender, frame, datagram.arrival_ns))
                        continue
            try:
                messages = osc.parse_datagram(data)
            except OscRejected as exc:
                self.reject(exc.reason, f"from {self._who(peer)}: {exc}")
                continue
            for message in messages:
                self._decode_message(message, datagram, events)
        return events

    def _decode_message(self, message, datagram, events) -> None:
        peer, address = datagram.peer, message.address
        try:
            performer = self._by_frame_address.get(address) or self._by_markers_address.get(address)
            if performer is not None:
                self._decode_performer_message(performer, message, datagram, events)
                return
            if address.startswith("/mocap/"):
                self.frames_in += address.endswith("/frame")
                raise OscRejected("unknown_address", "no performer sends here" + (
                    f"; performers send to /mocap/NAME/frame with NAME one of {', '.join(self.performers)}"
                    if self.several else ""), address)
            message, token = controls.split_token(message, self.control_token is not None)
            request = controls.from_osc(message)
        except OscRejected as exc:
            self.reject(exc.reason, f"from {self._who(peer)}: {exc}")
            return
        if not token_matches(token, self.control_token):
            self.reject("bad_token", f"{request.type} from {self._who(peer)}: the control token is missing or wrong")
            return
        events.append(("control", request, f"osc {self._who(peer)}"))

    def _decode_performer_message(self, performer: Performer, message, datagram, events) -> None:
        """A frame or a marker declaration of one performer: a refusal is that performer's too."""
        sender = performer.sender(datagram.peer)
        try:
            if message.address == performer.frame_address:
                self.frames_in += 1
                events.append(("frame", performer, sender, sender.decoder.decode(message), datagram.arrival_ns))
            else:
                self._declare(performer, sender.decoder, message, datagram.peer)
        except OscRejected as exc:
            self.reject(exc.reason, f"from {self._who(datagram.peer)}: {exc}", performer)

    def _declare(self, performer: Performer, decoder, message, peer) -> None:
        if decoder.sender_markers == tuple(message.args) and message.types == "s" * len(message.args):
            return  # the periodic repeat of the same order
        absent = decoder.declare(message)
        log.info("sender %s declared %d markers for %s%s", self._who(peer), len(message.args), performer.name,
                 f"; not sent (missing): {', '.join(absent)}" if absent else "")

    # -------------------------------------------------------------------------------------------- capture input

    def receive_capture(self, frame, arrival_ns: int, source: str, convert=None, counted: bool = True):
        """Handle one :class:`~streamer.core.frames.CaptureFrame` from a capture-system source; yields
        :class:`Send` items. ``convert``: ``(N, 3) -> (N, 3)``, the source's units and axes to the calibrations'.
        ``counted=False``: the frame was counted in ``frames_in`` already (by the front of ``serve --workers``,
        which hands each worker its share of one frame)."""
        self.frames_in += counted
        unbound = []
        deferred: list = []
        for subject, markers in frame.subjects.items():
            performer = self._performer_for_subject(subject, markers.names)
            if performer is None:
                unbound.append(subject)
                continue
            src, dst, missing, ignored = performer.mapping(markers.names)
            if len(src) == 0:
                self.reject("unknown_markers", f"{source}: subject {subject!r} names none of {performer.name}'s "
                                               f"markers", performer)
                continue
            status = {"source": source, "subject": subject, "mapped": int(len(src)), "missing": list(missing),
                      "ignored": list(ignored)}
            if performer.mapping_status != status:
                performer.mapping_status = status
                log.info("performer %s: subject %s of %s: %d of %d markers mapped%s%s", performer.name, subject,
                         source, len(src), len(performer.markers),
                         f"; missing: {', '.join(missing)}" if missing else "",
                         f"; ignored: {', '.join(ignored)}" if ignored else "")
            positions = np.asarray(markers.positions, dtype=np.float64)
            if convert is not None:
                positions = convert(positions)
            full = np.full((len(performer.markers), 3), np.nan)
            full[dst] = positions[src]
            if np.isinf(full).any():
                self.reject("non_finite", f"{source}: frame {frame.number}: infinite coordinate", performer)
                continue
            full[np.isnan(full).any(axis=1)] = np.nan
            sender = performer.sender(("capture", source))
            # Each subject's markers out before the subjects' solves (see _act).
            yield from self._process(performer, sender, int(frame.number), float(frame.time), full, arrival_ns,
                                     deferred)
        yield from self._finish_deferred(deferred)
        if unbound:  # once a frame, however many subjects nobody takes
            self.reject("unknown_subject", f"{source}: no performer is bound to subject(s) {', '.join(unbound)} "
                                           f"(performers: {', '.join(f'{p.name}={p.subject}' for p in self.performers.values())})")

    def _performer_for_subject(self, subject: str, names) -> Performer | None:
        performer = self._by_subject.get(subject)
        if performer is not None or not self._unbound:
            return performer
        # An unbound performer (the single-calibration form) takes the first subject that names three of its markers.
        for candidate in self._unbound:
            if len(set(names) & set(candidate.markers)) >= 3:
                self._unbound.remove(candidate)
                candidate.subject = subject
                self._by_subject[subject] = candidate
                log.info("performer %s bound to subject %s", candidate.name, subject)
                return candidate
        return None

    # -------------------------------------------------------------------------------------------- one frame

    def _process(self, performer: Performer, sender: _Sender, number: int, frame_time: float, positions,
                 arrival_ns: int, deferred: list | None = None):
        """One frame: checks, the pipeline's push, its markers out (yielded); then its solve, muscles and page
        message (:meth:`_finish`), at once or, with ``deferred``, appended there for the caller to finish after
        the other performers' markers of the same batch are out."""
        arrival_s = arrival_ns * 1e-9
        if sender.key != performer.owner:
            # One sender streams a performer at a time: another is refused until the first has been silent for
            # the new-run pause (then it takes over), so no second sender can mix its frames into the stream.
            silent = arrival_s - performer.owner_arrival
            if performer.owner is not None and silent < NEW_RUN_PAUSE_S:
                self.reject("other_sender", f"{performer.name}: frame {number} from {self._who(sender.key)} while "
                                            f"{self._who(performer.owner)} streams it", performer)
                return
            if performer.owner is not None:
                log.info("%s: sender %s takes over from %s (silent for %.1f s)", performer.name,
                         self._who(sender.key), self._who(performer.owner), silent)
                # Its times are re-based against what the pipeline saw last, as a restart of the same sender's
                # are (the running statistics and the slew limit decay by the elapsed time).
                sender.order.take_over(performer.last_pipeline_time)
            performer.owner = sender.key
        order = sender.order
        kind = order.classify(number, frame_time, arrival_s)
        if kind not in _ACCEPTED:
            order.refuse(number, frame_time, kind)
            self.reject(kind.value, f"{performer.name}: frame {number} (time {frame_time:.6g}) after frame "
                                    f"{order.last_number}", performer)
            return
        clock = self.clock
        start = clock()
        pipeline = performer.pipeline
        if (np.abs(positions) > pipeline.max_coordinate).any():
            # Refused, as an infinite coordinate is: a marker 1 km from the origin is a corrupt packet.
            self.reject("bad_value", f"{performer.name}: frame {number}: a coordinate of "
                                     f"{np.nanmax(np.abs(positions)):.3g}, beyond any marker", performer)
            return
        try:
            pipeline_time = order.pipeline_time(frame_time, kind)
            # Markers go out before the muscle solve is paid for (push then solve is the same as one push).
            result = pipeline.push(MarkerFrame(number, pipeline_time, positions), solve=False)
        except InputError as exc:
            self.reject("pipeline", f"{performer.name}: frame {number}: {exc}", performer)
            return
        except Exception as exc:  # a bug; keep streaming, but say so loudly (with the traceback, rate-limited)
            self.rejected["internal_error"] += 1
            performer.rejected["internal_error"] += 1
            self.kind_log("internal_error", f"{performer.name}: frame {number}: {exc!r}", logging.ERROR,
                          exc_info=True)
            return
        if pipeline_time != frame_time:
            result = dataclasses.replace(result, time=frame_time)  # outputs carry the sender's own time
        processed = clock()
        if kind is Arrival.NEW_RUN:
            performer.runs += 1
            if order.last_number is not None:
                log.info("new run: %s frame %d after %d", performer.name, number, order.last_number)
        if result.neutral_captured:
            log.info("%s: neutral pose re-captured (frames up to %d; applies from the next frame)", performer.name,
                     number)
        order.accept(number, frame_time, arrival_s, kind)
        performer.last_pipeline_time = pipeline_time
        performer.last_number = number
        performer.owner_arrival = arrival_s
        name = performer.name
        targets = [o for o in performer.outputs if o.enabled and o.admit(name, arrival_s)]
        for output in targets:
            for payload in self._payloads(output, "markers", performer, result, number):
                yield Send(output, payload)
        sent = clock()
        if deferred is not None:
            deferred.append((performer, result, targets, number, processed - start, sent, arrival_ns))
            return
        yield from self._finish(performer, result, targets, number, processed - start, sent, arrival_ns)

    def _finish_deferred(self, deferred: list):
        """Finish the deferred frames in their order (each performer's solves stay in its frames' order)."""
        while deferred:
            yield from self._finish(*deferred.pop(0))

    def _finish(self, performer: Performer, result, targets, number: int, push_ns: int, sent: int,
                arrival_ns: int):
        """A frame whose markers are out: its muscle solve and muscles, its counters, its page message."""
        clock = self.clock
        pipeline = performer.pipeline
        solve_ns = 0
        if pipeline.solver is not None:
            solve_start = clock()
            try:
                result = pipeline.solve(result)
            except Exception as exc:  # a bug in the solve: the markers are out, keep streaming
                self.rejected["internal_error"] += 1
                performer.rejected["internal_error"] += 1
                self.kind_log("internal_error", f"{performer.name}: frame {number} (solve): {exc!r}", logging.ERROR,
                              exc_info=True)
            solve_ns = clock() - solve_start
            for output in targets:
                for payload in self._payloads(output, "muscles", performer, result, number):
                    yield Send(output, payload)
        performer.frames_out += 1
        # Processing: the pipeline's work on this frame (exaggeration and solve); end to end: arrival to markers out.
        performer.processing.add(push_ns + solve_ns)
        performer.end_to_end.add(sent - arrival_ns)
        clients = [c for c in self.clients if c.performer == performer.name] if self.clients else None
        if clients:
            try:
                # Encoded once, as UTF-8 bytes: each client's writer sends them as a text frame without re-encoding.
                text = wire.encode_frame(result.number, result.time, result.original, result.exaggerated,
                                         result.head_pose, result.contractions, (sent - arrival_ns) / 1e6,
                                         self.wall_clock(), performer.name)
            except Exception as exc:  # a bug: the outputs have the frame; the pages miss it, counted
                self.rejected["internal_error"] += 1
                self.kind_log("internal_error", f"{performer.name}: frame {number} (page): {exc!r}", logging.ERROR,
                              exc_info=True)
                return
            for client in clients:
                client.put_frame(text)

    def _payloads(self, output, what: str, performer: Performer, result, number: int) -> list:
        """The output's ``what`` payloads (its ``markers`` or ``muscles`` encoder), counted; an encoder that fails
        (a bug) is counted and logged and gives nothing."""
        try:
            payloads = getattr(output, what)(performer, result)
        except Exception as exc:
            output.encode_errors += 1
            self.output_errors[output.name] += 1
            self.kind_log(f"output_error {output.name}", f"frame {number} {what}: encoding failed: {exc!r}",
                          logging.ERROR, exc_info=True)
            return []
        output.produced += len(payloads)
        return payloads

    def names(self) -> list:
        """The marker and channel names for every OSC output (sent at start and every ``names_interval``)."""
        sends = []
        for output in self.outputs:
            if not output.enabled:
                continue
            for performer in self.performers.values():
                if output.serves(performer.name):
                    payloads = output.names(performer)
                    output.produced += len(payloads)
                    sends.extend(Send(output, p) for p in payloads)
        return sends

    # -------------------------------------------------------------------------------------------- control

    def _target(self, request, default: str | None = None) -> list[Performer]:
        name = request.performer or default
        if name is None:
            if len(self.performers) == 1 or isinstance(request, controls.SetRate):
                return list(self.performers.values())  # one performer, or a rate for everyone
            raise UsageError(f"{request.type}: name the performer (one of {', '.join(self.performers)})")
        if name not in self.performers:
            raise UsageError(f"no performer named {name!r}; performers: {', '.join(self.performers)}")
        return [self.performers[name]]

    def control(self, request, who: str, default_performer: str | None = None) -> str | None:
        """Apply a control request from the next frame on; returns an error text or None."""
        try:
            if isinstance(request, controls.SetOutput):
                self._set_output(request, who)
                changed = list(self.performers.values())
            else:
                changed = self._target(request, default_performer)
                for performer in changed:
                    self._apply(performer, request, who)
        except (UsageError, InputError) as exc:
            text = str(exc) or repr(exc)
            # Each distinct refusal is logged (a person typed it and looks for why); the same one again, or with
            # other numbers (a slider past the end), once per interval.
            self.reject("bad_control", f"{request.type} from {who}: {text}", key=fault_key("bad_control", text))
            return text
        except Exception as exc:  # a bug: counted and logged with its traceback, the stream goes on
            self.rejected["internal_error"] += 1
            self.kind_log("internal_error", f"{request.type} from {who}: {exc!r}", logging.ERROR, exc_info=True)
            return f"internal error: {exc!r}"
        self._broadcast_state(changed)
        return None

    def _apply(self, performer: Performer, request, who: str) -> None:
        p = performer.pipeline
        # The log says from which frame a change applies: the one after the last frame processed.
        since = "the first frame" if performer.last_number is None else f"after frame {performer.last_number}"
        if isinstance(request, controls.SetRate):
            before = p.rate
            p.set_rate(request.value)
            self.change_log(f"{performer.name} rate", f"{performer.name}: rate {before} -> {request.value} {since} "
                                                      f"(from {who})")
        elif isinstance(request, controls.SetRegionRate):
            p.set_region_rate(request.region, request.value)
            self.change_log(f"{performer.name} region {request.region}",
                            f"{performer.name}: rate of region {request.region} -> {request.value} {since} "
                            f"(from {who})")
        elif isinstance(request, controls.ClearRegionRate):
            p.clear_region_rate(request.region)
            self.change_log(f"{performer.name} region {request.region}",
                            f"{performer.name}: region {request.region} follows the rate ({p.rate}) again {since} "
                            f"(from {who})")
        elif isinstance(request, controls.CaptureNeutral):
            p.capture_neutral(request.frames)
            log.info("%s: capturing the neutral pose from the next %d frames, %s (from %s)", performer.name,
                     request.frames, since, who)
        elif isinstance(request, controls.SetParam):
            p.set_param(request.name, request.value)
            self.change_log(f"{performer.name} param {request.name}",
                            f"{performer.name}: parameter {request.name} -> {request.value!r} {since} (from {who})")
        else:  # pragma: no cover - every request type is handled above
            raise UsageError(f"unknown control request {request!r}")

    def _set_output(self, request: controls.SetOutput, who: str) -> None:
        output = next((o for o in self.outputs if o.name == request.name), None)
        if output is None:
            raise UsageError(f"no output named {request.name!r}; outputs: "
                             f"{', '.join(o.name for o in self.outputs) or 'none'}")
        if request.enabled and output.failed:
            raise UsageError(f"{output.name} failed ({output.failed}) and cannot be turned on again")
        output.enabled = request.enabled
        self.change_log(f"output {output.name}", f"output {output.name} {'on' if output.enabled else 'off'} "
                                                 f"(from {who})")

    def outputs_described(self) -> list[dict]:
        return [o.describe() for o in self.outputs]

    def _broadcast_state(self, performers) -> None:
        # Encoded once per performer, not once per client: with 60 pages open, a control message cost the frame
        # path 0.57 ms when every client's copy was encoded apart (review 2026-12-25).
        names = {p.name for p in performers}
        texts: dict[str, str] = {}
        for client in self.clients:
            if client.performer in names:
                text = texts.get(client.performer)
                if text is None:
                    text = texts[client.performer] = wire.encode_state(
                        self.performers[client.performer].pipeline.state(), self.outputs_described())
                client.put_state(text)

    # -------------------------------------------------------------------------------------------- WebSocket

    def open_client(self, name: str, role: Role, performer: str | None = None) -> ClientQueue:
        """A new WebSocket client's outbox, with the hello (and the mesh basis and warp) queued; raises
        :class:`ClientRefused`."""
        if len(self.clients) >= self.max_clients:
            self.reject("too_many_clients", f"refused {name}: {self.max_clients} clients already")
            raise ClientRefused("too_many_clients", f"{self.max_clients} clients already connected", 503)
        if performer is None:
            performer = next(iter(self.performers))
        if performer not in self.performers:
            raise ClientRefused("unknown_performer", f"no performer named {performer!r}; performers: "
                                f"{', '.join(self.performers)}", 404)
        p = self.performers[performer]
        client = ClientQueue(name, self.client_queue, performer=performer, control=role is Role.CONTROL)
        client.put_control(wire.encode_hello(
            markers=p.markers, channels=p.channels, units=p.units, regions=p.regions, state=p.pipeline.state(),
            control=client.control_allowed, outputs=self.outputs_described(), mesh_json=p.mesh_json,
            performer=p.name, performers=list(self.performer_names)))
        client.put_bulk(p.basis_messages + p.warp_messages)
        self.clients.add(client)
        return client

    def close_client(self, client: ClientQueue) -> None:
        self.clients.discard(client)
        client.close()
        self.client_dropped[client.name] = client.dropped
        if len(self.client_dropped) > 64:  # keep the status short: only the latest clients
            self.client_dropped.pop(next(iter(self.client_dropped)))

    def client_text(self, client: ClientQueue, text) -> None:
        """A message from a WebSocket client: a control request, answered in its outbox (ack or error)."""
        try:
            if not client.control_allowed:
                raise WireRejected("forbidden", "this connection may read the stream but not control it "
                                                "(control needs the daemon's page or an allowed origin, and the "
                                                "control token where the daemon requires one)")
            request = controls.from_json(text)
        except WireRejected as exc:
            self.reject(f"ws_{exc.reason}", f"{client.name}: {exc}")
            client.put_control(wire.encode_error(exc.reason, str(exc)))
            return
        problem = self.control(request, client.name, default_performer=client.performer)
        client.put_control(wire.encode_ack(request) if problem is None else wire.encode_error("bad_value", problem))

    def push_status(self, listening: dict | None = None) -> None:
        """The status to every client (about once a second); held-back change logs out."""
        self.change_log.flush()
        if self.clients:
            status = self.status(listening)
            for client in self.clients:
                client.put_control(wire.encode_status(status, client.dropped))

    # -------------------------------------------------------------------------------------------- status

    def status(self, listening: dict | None = None) -> dict:
        dropped = dict(self.client_dropped)
        for client in self.clients:
            dropped[client.name] = client.dropped
        performers = {}
        for p in self.performers.values():
            performers[p.name] = {
                "frames_out": p.frames_out, "rejected": dict(sorted(p.rejected.items())),
                "last_frame": p.last_number, "runs": p.runs, "senders": len(p.senders),
                "latency_ms": {"processing": p.processing.summary(), "end_to_end": p.end_to_end.summary()},
                "subject": p.subject, "mapping": p.mapping_status or None, "state": p.pipeline.state(),
                # Frames whose contractions were cut back to keep the face intact (None: --intact is off).
                "intact_limited": getattr(p.pipeline.solver, "limited", None),
            }
        first = next(iter(performers.values()))
        status = {
            "frames_in": self.frames_in, "frames_out": sum(p["frames_out"] for p in performers.values()),
            "rejected": dict(sorted(self.rejected.items())), "dropped": dropped,
            "output_errors": dict(self.output_errors),
            "clients": len(self.clients), "outputs": [o.stats() for o in self.outputs],
            "uptime_s": round((self.clock() - self._started_ns) * 1e-9, 3),
            "performers": performers, "sources": dict(self.sources),
        }
        if listening is not None:
            status["listening"] = dict(listening)
        if len(performers) == 1:  # the single-performer form's keys, as before
            status.update(latency_ms=first["latency_ms"], last_frame=first["last_frame"], runs=first["runs"],
                          state=first["state"])
        return status

    def log_status(self) -> None:
        self.change_log.flush(force=True)
        s = self.status()
        parts = []
        for name, p in s["performers"].items():
            proc, e2e = p["latency_ms"]["processing"], p["latency_ms"]["end_to_end"]
            parts.append(f"{name}: out {p['frames_out']}, processing p50 {proc['p50']} p99 {proc['p99']} ms, "
                         f"end-to-end p50 {e2e['p50']} p99 {e2e['p99']} ms")
        log.info("status: in %d, rejected %s, dropped %s, clients %d; %s%s", s["frames_in"],
                 json.dumps(s["rejected"]), json.dumps(s["dropped"]), s["clients"], "; ".join(parts),
                 f"; output errors {json.dumps(s['output_errors'])}" if s["output_errors"] else "")

