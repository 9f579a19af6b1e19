"""The NatNet client protocol as an object with no I/O: bytes in (from the command or the data socket), bytes out
(to send to the server's command port) and :class:`~streamer.core.frames.CaptureFrame` out.

The handshake: :meth:`NatNetClientProtocol.start` queues a connect request; the server's reply (server info)
gives the NatNet version that every later message is decoded with, and the protocol then asks for the model
definitions, which hold the marker names. They are asked for again whenever a frame says the tracked models
changed, a frame carries a marker set the definitions do not name or of another marker count, or the server info
changes (another server, a new version). Until definitions arrive, frames are counted (``no_definitions``), not
delivered. :meth:`tick` queues keep-alives (a unicast server drops clients that fall silent) and repeats a
request that went unanswered.

Each marker set becomes one subject named like the set; Motive's own ``all`` set (every labelled marker again) is
left out unless ``include_all``. Positions stay in the server's units and axes, occluded markers NaN.
"""

from __future__ import annotations

import logging
from collections import Counter

from streamer.core.frames import CaptureFrame, SubjectMarkers
from streamer.errors import CapturePacketError
from streamer.formats import natnet as nn

log = logging.getLogger(__name__)

ALL_MARKERS_SET = "all"


class NatNetClientProtocol:
    """One client's view of one NatNet server.

    Attributes:
        server_info: the last :class:`~streamer.formats.natnet.ServerInfo` (None before the handshake).
        definitions: the last :class:`~streamer.formats.natnet.ModelDefinitions` (None until they come).
        rejected: Counter of packets and subjects not delivered, by reason (a
            :class:`~streamer.errors.CapturePacketError` reason, ``no_server_info``, ``no_definitions``,
            ``unknown_marker_set``, ``definition_mismatch``, ``unexpected_message``, ``foreign_sender``).
        events: Counter of notable things: ``models_changed``, ``definitions``, ``marker_set_vanished``,
            ``marker_set_appeared``, ``server_info``.
    """

    def __init__(self, *, client_name: str = "streamer", keepalive_interval: float = 1.0,
                 retry_interval: float = 1.0, include_all: bool = False):
        self.client_name = client_name
        self.keepalive_interval = keepalive_interval
        self.retry_interval = retry_interval
        self.include_all = include_all
        self.server_info: nn.ServerInfo | None = None
        self.definitions: nn.ModelDefinitions | None = None
        self.rejected: Counter = Counter()
        self.events: Counter = Counter()
        self.last_error: str | None = None
        self._outbox: list[bytes] = []
        self._connect_sent_at: float | None = None
        self._definitions_asked_at: float | None = None
        self._last_keepalive: float | None = None
        self._last_subjects: frozenset = frozenset()
        self._names_cache: dict = {}
        self._handshake_pending = False
        #: Frames that decoded (whether or not they carried a marker set this client delivers).
        self.frames_decoded = 0

    # -------------------------------------------------------------------------------------------- sending
    def start(self, now: float) -> None:
        """Begin the handshake, or begin it again after the server went silent: queue a connect request. What is
        known of the server is kept until its reply says otherwise, so frames that come first still decode; the
        reply asks for the definitions again (a restarted server may stream other models)."""
        self._handshake_pending = True
        self._queue_connect(now)

    def take_outgoing(self) -> list[bytes]:
        """The datagrams to send to the server's command port, oldest first (the queue is emptied)."""
        out, self._outbox = self._outbox, []
        return out

    def tick(self, now: float) -> None:
        """Queue what time calls for once the server has answered: a keep-alive every ``keepalive_interval``, and
        the definitions request again when it went unanswered for ``retry_interval``. (Repeating the connect
        request is the pump's, with its backoff.)"""
        if self.server_info is None:
            return
        if self._definitions_asked_at is not None and now - self._definitions_asked_at >= self.retry_interval:
            self._ask_definitions(now)
        if self._last_keepalive is None or now - self._last_keepalive >= self.keepalive_interval:
            self._outbox.append(nn.encode_keep_alive())
            self._last_keepalive = now

    def _queue_connect(self, now: float) -> None:
        self._outbox.append(nn.encode_connect(self.client_name))
        self._connect_sent_at = now

    def _ask_definitions(self, now: float) -> None:
        """Queue a definitions request, at most one per ``retry_interval`` while one is outstanding."""
        if self._definitions_asked_at is not None and now - self._definitions_asked_at < self.retry_interval:
            return
        self._outbox.append(nn.encode_request_model_definitions())
        self._definitions_asked_at = now

    # ------------------------------------------------------------------------------------------ receiving
    def receive(self, data: bytes, now: float, from_server: bool = True,
                sender: str | None = None) -> CaptureFrame | None:
        """Take one datagram; returns the frame it carried (None for anything else or a refused packet, which is
        counted in :attr:`rejected` with :attr:`last_error` saying why). ``from_server``: the datagram came from the
        server's command port (the pump knows the sender's address). Only such a datagram, and only while this
        client waits for one, may tell it the server's version or its models: a stray or forged server info or
        model definitions (from anyone on the network) would otherwise make every later frame undecodable or
        relabel its markers. :attr:`frames_decoded` counts the frames that decoded (what "the server is
        streaming" means). ``sender``: the datagram's source address as text, named when it is refused."""
        try:
            message_id, payload = nn.split_message(data)
            if message_id == nn.NAT_FRAMEOFDATA:
                return self._frame(payload, now)
            if message_id in (nn.NAT_SERVERINFO, nn.NAT_MODELDEF) and not from_server:
                # Named, so that a server with several interfaces (one for the cameras, one for the studio
                # network) that answers from another address than the one given is a one-line fix to see.
                self._reject("foreign_sender", f"{nn.MESSAGE_NAMES[message_id]} from {sender or 'another address'},"
                                               f" not the server's command port (a server with several addresses:"
                                               f" give the one it answers from)")
            elif message_id == nn.NAT_SERVERINFO:
                if not self._handshake_pending:
                    self._reject("unexpected_message", "a server info nobody asked for")
                else:
                    self._server_info(nn.decode_server_info(payload), now)
            elif message_id == nn.NAT_MODELDEF:
                if self.server_info is None:
                    self._reject("no_server_info", "model definitions before the server info")
                elif self._definitions_asked_at is None:
                    self._reject("unexpected_message", "model definitions nobody asked for")
                else:
                    self._definitions(nn.decode_model_definitions(payload, self.server_info.natnet_version))
            elif message_id in (nn.NAT_RESPONSE, nn.NAT_MESSAGESTRING, nn.NAT_ECHORESPONSE):
                pass  # replies to commands this client does not send, or a server's log line
            else:
                self._reject("unexpected_message", f"unexpected {nn.MESSAGE_NAMES[message_id]} from the server")
        except CapturePacketError as exc:
            self._reject(exc.reason, str(exc))
        return None

    def _reject(self, reason: str, problem: str) -> None:
        self.rejected[reason] += 1
        self.last_error = problem

    def _server_info(self, info: nn.ServerInfo, now: float) -> None:
        nn.check_version(info.natnet_version)
        changed = self.server_info is None or info != self.server_info
        self.server_info = info
        self.events["server_info"] += 1
        if changed:
            log.info("NatNet server %s %s, NatNet %s", info.app_name, nn.version_text(info.app_version),
                     nn.version_text(info.natnet_version))
            self.definitions = None
        if changed or self._handshake_pending:
            self._handshake_pending = False
            self._definitions_asked_at = None
            self._ask_definitions(now)

    def _definitions(self, definitions: nn.ModelDefinitions) -> None:
        self.definitions = definitions
        self._definitions_asked_at = None
        self._names_cache = {}
        self.events["definitions"] += 1
        log.info("NatNet model definitions: %s", ", ".join(
            f"{m.name} ({len(m.marker_names)} markers)" for m in definitions.marker_sets) or "no marker sets")

    def _frame(self, payload: bytes, now: float) -> CaptureFrame | None:
        if self.server_info is None:
            self._reject("no_server_info", "a frame before the server info (its NatNet version is unknown)")
            return None
        frame = nn.decode_frame(payload, self.server_info.natnet_version)
        self.frames_decoded += 1
        if frame.tracked_models_changed:
            self.events["models_changed"] += 1
            self.definitions = None
            self._ask_definitions(now)
        definitions = self.definitions
        if definitions is None:
            self._ask_definitions(now)
            self._reject("no_definitions", f"frame {frame.number} before the model definitions")
            return None
        subjects = {}
        for name, positions in nn.apply_occlusion(frame, definitions):
            if name == ALL_MARKERS_SET and not self.include_all:
                continue
            names = self._names_cache.get(name)
            if names is None:
                definition = definitions.marker_set(name)
                if definition is None:
                    self._reject("unknown_marker_set", f"frame {frame.number}: marker set {name!r} is not in the "
                                 f"model definitions")
                    self._ask_definitions(now)
                    continue
                names = self._names_cache[name] = definition.marker_names
            if len(names) != len(positions):
                self._reject("definition_mismatch", f"frame {frame.number}: marker set {name!r} has "
                             f"{len(positions)} markers, its definition {len(names)}")
                self._ask_definitions(now)
                continue
            subjects[name] = SubjectMarkers(names, positions)
        present = frozenset(subjects)
        if present != self._last_subjects:
            for name in sorted(self._last_subjects - present):
                self.events["marker_set_vanished"] += 1
                log.warning("NatNet marker set %r is no longer in the stream (frame %d)", name, frame.number)
            for name in sorted(present - self._last_subjects):
                self.events["marker_set_appeared"] += 1
            self._last_subjects = present
        if not subjects:
            return None
        return CaptureFrame(frame.number, frame.timestamp, subjects)
