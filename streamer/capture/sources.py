"""Asyncio pumps for the capture systems: :class:`NatNetSource` (UDP, unicast or multicast) and :class:`QtmSource`
(TCP through Qualisys' qtm-rt client). Thin: sockets and timers here, every decision in the sans-I/O parts.

Both call ``on_frame(frame, arrival_ns)`` (a :class:`~streamer.core.frames.CaptureFrame` in the source's units and
axes, and :func:`time.perf_counter_ns` when its packet was read) once per frame, never twice (a
:class:`~streamer.capture.order.FrameGate` spans reconnects), and expose ``status`` ("waiting" until the source
first answers, "connected", "retrying" after it went away), ``reconnects`` and ``rejected`` (a Counter by
reason). ``run()`` retries a source that is not there or goes away with a backoff that doubles from
``backoff[0]`` to ``backoff[1]`` seconds, and returns only when :meth:`stop` is called (or its task is cancelled);
an exception from ``on_frame`` is the caller's bug and is not swallowed.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import struct
import time
from collections import Counter

from streamer.capture.natnet_client import NatNetClientProtocol
from streamer.capture.order import FrameGate
from streamer.capture.qtm_client import frame_from_qrt_packet, label_layout
from streamer.capture.spec import InputSpec
from streamer.errors import CapturePacketError, UsageError
from streamer.formats import natnet as nn
from streamer.formats import qtm

log = logging.getLogger(__name__)

STATUSES = ("waiting", "connected", "retrying")


class Backoff:
    """Delays that double from ``first`` to ``cap`` seconds; :meth:`reset` after a success."""

    def __init__(self, first: float = 0.5, cap: float = 5.0):
        self.first, self.cap = first, cap
        self.next = first

    def delay(self) -> float:
        value = self.next
        self.next = min(self.cap, self.next * 2)
        return value

    def reset(self) -> None:
        self.next = self.first


class _SourceBase:
    def __init__(self, spec: InputSpec, on_frame, backoff: tuple[float, float]):
        self.spec = spec
        self.on_frame = on_frame
        self.status = "waiting"
        self.reconnects = 0
        self.frames = 0
        self.last_error: str | None = None
        self.gate = FrameGate()
        self._backoff = Backoff(*backoff)
        self._stopping = asyncio.Event()
        self._ever_connected = False

    def stop(self) -> None:
        self._stopping.set()

    def _set_connected(self) -> None:
        if self.status != "connected":
            if self._ever_connected:
                self.reconnects += 1
                log.info("%s: connected again (reconnect %d)", self.spec.url, self.reconnects)
            else:
                log.info("%s: connected", self.spec.url)
            self._ever_connected = True
            self.status = "connected"
            self._backoff.reset()

    def _set_lost(self, why: str) -> None:
        self.last_error = why
        if self.status == "connected":
            log.warning("%s: %s; retrying", self.spec.url, why)
        self.status = "retrying" if self._ever_connected else "waiting"

    def _deliver(self, frame, arrival_ns: int) -> None:
        if self.gate.admit(frame.number, arrival_ns / 1e9):
            self.frames += 1
            self.on_frame(frame, arrival_ns)

    async def run_supervised(self, on_crash, pause: float = 1.0) -> None:
        """:meth:`run` for as long as the caller runs: a run that ends on an exception (a bug: every packet's own
        faults are counted inside it) is handed to ``on_crash`` (the daemon logs it with its traceback and counts
        it) and started again after ``pause`` seconds, so one unforeseen packet cannot end the input for good."""
        while True:
            try:
                await self.run()
                return
            except asyncio.CancelledError:
                raise
            except UsageError as exc:
                # The input cannot be opened as given (an interface that is not up yet, a port taken, a multicast
                # group that cannot be joined): said once, retried with the backoff; not a bug.
                if self.last_error != str(exc):
                    log.error("%s: %s (retrying)", self.spec.url, exc)
                self._set_lost(str(exc))
                await self._pause(self._backoff.delay())
            except Exception as exc:  # noqa: BLE001 -- see the docstring
                on_crash(exc)
                self._set_lost(f"internal error: {exc!r}")
                await self._pause(pause)
            if self._stopping.is_set():
                return

    async def _pause(self, seconds: float) -> None:
        try:
            await asyncio.wait_for(self._stopping.wait(), seconds)
        except asyncio.TimeoutError:
            pass

    def describe(self) -> dict:
        return {"input": self.spec.url, "status": self.status, "reconnects": self.reconnects, "frames": self.frames,
                "rejected": dict(self.rejected), "last_error": self.last_error}


# -------------------------------------------------------------------------------------------------- NatNet
class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, queue: asyncio.Queue):
        self.queue = queue

    def datagram_received(self, data, addr):
        self.queue.put_nowait((data, time.perf_counter_ns(), addr))

    def error_received(self, exc):
        pass  # ICMP "port unreachable" after a send to a server that is not up yet: the timeout handles it


def open_natnet_sockets(spec: InputSpec) -> tuple[socket.socket, socket.socket | None]:
    """The command socket (any free port, on ``interface`` if given) and, for multicast, the data socket bound to
    the data port and joined to the group on ``interface``."""
    try:
        family = socket.AF_INET6 if ":" in spec.host else socket.AF_INET
        command = socket.socket(family, socket.SOCK_DGRAM)
        command.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        command.bind((spec.interface or ("::" if family == socket.AF_INET6 else "0.0.0.0"), 0))
        command.setblocking(False)
    except OSError as exc:
        raise UsageError(f"{spec.url}: cannot open the command socket: {exc.strerror or exc}") from exc
    if not spec.multicast:
        return command, None
    data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        data.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        data.bind(("", spec.data_port))
        membership = socket.inet_aton(spec.multicast) + socket.inet_aton(spec.interface or "0.0.0.0")
        data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
        data.setblocking(False)
    except OSError as exc:
        command.close()
        data.close()
        raise UsageError(f"{spec.url}: cannot join {spec.multicast} on port {spec.data_port}: "
                         f"{exc.strerror or exc}") from exc
    return command, data


_FRAME_ID = struct.pack("<H", nn.NAT_FRAMEOFDATA)


class NatNetSource(_SourceBase):
    """Reads a NatNet server (Motive, or ``streamer replay --as natnet``).

    "connected" means frames are coming. A server that sends no frame for ``server_timeout`` seconds is taken as
    gone: the source says "retrying" and repeats the handshake after each backoff delay until frames come again.
    """

    def __init__(self, spec: InputSpec, on_frame, *, backoff=(0.5, 5.0), server_timeout: float = 2.0,
                 protocol: NatNetClientProtocol | None = None):
        if spec.kind != "natnet":
            raise UsageError(f"NatNetSource needs a natnet:// input, got {spec.url}")
        super().__init__(spec, on_frame, backoff)
        self.protocol = protocol or NatNetClientProtocol()
        self.server_timeout = server_timeout
        self.local_address = None

    @property
    def rejected(self) -> Counter:
        return self.protocol.rejected + self.gate.rejected

    async def _server_addresses(self) -> set:
        """The (address, port) pairs the server's command replies come from: the host resolved (it may be a
        name; empty while it does not resolve), and for a wildcard host (0.0.0.0, ::: this machine) loopback."""
        try:
            infos = await asyncio.get_running_loop().getaddrinfo(self.spec.host, self.spec.port,
                                                                 type=socket.SOCK_DGRAM)
        except OSError:
            return set()
        hosts = {info[4][0] for info in infos}
        if hosts & {"0.0.0.0", "::"}:
            hosts |= {"127.0.0.1", "::1"}
        return {(host, self.spec.port) for host in hosts}

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        command, data = open_natnet_sockets(self.spec)
        queue: asyncio.Queue = asyncio.Queue()
        transports = []
        try:
            transport, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(queue), sock=command)
            transports.append(transport)
            if data is not None:
                data_transport, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(queue), sock=data)
                transports.append(data_transport)
            self.local_address = transport.get_extra_info("sockname")
            server = (self.spec.host, self.spec.port)
            replies_from = await self._server_addresses()
            protocol = self.protocol
            now = time.monotonic()
            protocol.start(now)
            next_connect = now + self._backoff.delay()
            last_heard = None
            while not self._stopping.is_set():
                now = time.monotonic()
                if self.status == "connected" and now - last_heard > self.server_timeout:
                    self._set_lost(f"no packets for {self.server_timeout:g} s")
                    next_connect = now + self._backoff.delay()
                if self.status != "connected" and now >= next_connect:
                    protocol.start(now)  # connect again: a restarted server needs the handshake
                    next_connect = now + self._backoff.delay()
                    replies_from = await self._server_addresses()   # DNS may be back, or point elsewhere now
                if self.status == "connected":
                    protocol.tick(now)
                for datagram in protocol.take_outgoing():
                    try:
                        transport.sendto(datagram, server)
                    except OSError as exc:
                        self.last_error = f"send: {exc.strerror or exc}"
                try:
                    packet, arrival_ns, sender = await asyncio.wait_for(queue.get(), 0.1)
                except asyncio.TimeoutError:
                    continue
                while True:
                    decoded = protocol.frames_decoded
                    frame = protocol.receive(packet, time.monotonic(), from_server=tuple(sender[:2]) in replies_from,
                                             sender=_address_text(sender))
                    if protocol.frames_decoded != decoded:
                        # Streaming (not just answering on the command port), and frames that decode: a stream
                        # that stops decoding times out and repeats the handshake.
                        last_heard = time.monotonic()
                        self._set_connected()
                    if frame is not None:
                        self._deliver(frame, arrival_ns)
                    try:
                        packet, arrival_ns, sender = queue.get_nowait()
                    except asyncio.QueueEmpty:
                        break
                if protocol.last_error:
                    self.last_error = protocol.last_error
        finally:
            for transport in transports:
                transport.close()


# ------------------------------------------------------------------------------------------------------ QTM
class _CheckedPacket:
    """A data packet as qtm-rt's handlers pass it on (its payload as ``data``), with the frame already decoded."""

    __slots__ = ("data", "frame")

    def __init__(self, data: bytes, frame):
        self.data, self.frame = data, frame


class _CheckedReceiver:
    """Stands in for qtm-rt's receiver (``QTMProtocol._receiver``, a private attribute of qtm-rt 3.x: the test
    that drives a source against a hostile server fails if it moves). qtm-rt's own loops forever on a header that
    says 0 bytes, and walks a data packet's declared component count (up to 2^32, an hour's loop) before anything
    checks it against the packet's size. Here the stream is cut by :class:`streamer.formats.qtm.PacketSplitter`
    (size, type, :data:`~streamer.formats.qtm.MAX_PACKET`): a header that cannot be one is counted and the
    connection closed (its framing is lost; the source reconnects). A data packet reaches qtm-rt's handler only
    once :func:`streamer.formats.qtm.decode_data` has read it whole; one it refuses is counted and dropped. The
    other packets are handed on as qtm-rt's receiver hands them."""

    def __init__(self, handlers, rejected: Counter, transport):
        self._handlers = handlers
        self._rejected = rejected
        self._transport = transport
        self._splitter = qtm.PacketSplitter()

    def data_received(self, data: bytes) -> None:
        from qtm_rt.packet import QRTEvent, QRTPacketType

        try:
            packets = self._splitter.feed(data)
        except CapturePacketError as exc:
            self._rejected[exc.reason] += 1
            log.warning("qtm: %s; dropping the connection", exc)
            self._transport.close()
            return
        for packet_type, payload in packets:
            try:
                kind = QRTPacketType(packet_type)
                if kind is QRTPacketType.PacketData:
                    value = _CheckedPacket(payload, qtm.decode_data(payload))
                elif kind in (QRTPacketType.PacketError, QRTPacketType.PacketCommand, QRTPacketType.PacketXML):
                    value = payload[:-1]
                elif kind is QRTPacketType.PacketEvent:
                    if len(payload) != 1:
                        raise CapturePacketError("qtm", "bad_value", f"an event packet of {len(payload)} bytes")
                    value = QRTEvent(payload[0])
                else:
                    value = payload
                handler = self._handlers.get(kind)
            except (CapturePacketError, ValueError) as exc:
                self._rejected[getattr(exc, "reason", "bad_value")] += 1
                continue
            if handler is not None:
                handler(value)


class QtmSource(_SourceBase):
    """Reads a QTM RT server through qtm-rt (Qualisys' asyncio client): ``Version 1.25``, ``GetParameters 3D``
    for the labels, then ``StreamFrames AllFrames 3DRes`` (3D with residuals). A connection that closes, or that
    stays silent ``stall_timeout`` seconds and then fails to answer a ``QTMVersion``, is dropped and retried.
    A frame whose marker count no longer matches the labels makes the source fetch the 3D parameters again."""

    def __init__(self, spec: InputSpec, on_frame, *, backoff=(0.5, 5.0), separator: str | None = None,
                 subjects=None, components=("3dres",), stall_timeout: float = 5.0, command_timeout: float = 5.0,
                 version: str = qtm.PROTOCOL_VERSION):
        if spec.kind != "qtm":
            raise UsageError(f"QtmSource needs a qtm:// input, got {spec.url}")
        super().__init__(spec, on_frame, backoff)
        self.separator = separator
        self.subjects = tuple(subjects) if subjects else None
        self.components = list(components)
        self.stall_timeout = stall_timeout
        self.command_timeout = command_timeout
        self.version = version
        self.layout = None
        self._rejected: Counter = Counter()
        self._connect_problem = ""
        self._last_packet = 0.0
        self._refresh = None
        self._callback_error: BaseException | None = None

    @property
    def rejected(self) -> Counter:
        return self._rejected + self.gate.rejected

    async def run(self) -> None:
        import qtm_rt

        while not self._stopping.is_set():
            lost = asyncio.Event()
            connection = await self._connect(lambda exc: lost.set())
            if connection is None:
                self._set_lost(f"cannot connect ({self._connect_problem})")
                await self._pause(self._backoff.delay())
                continue
            try:
                await self._session(connection, lost)
            except (asyncio.TimeoutError, OSError, qtm_rt.QRTCommandException, CapturePacketError) as exc:
                self._rejected["session_error"] += 1
                self._set_lost(f"{type(exc).__name__}: {exc}")
            finally:
                if connection.has_transport():
                    connection.disconnect()
            if self._callback_error is not None:
                # on_frame's own bug, not the source's: raised to the caller (a supervised source is started
                # again, so it is cleared here, or every restart would end on it at once)
                error, self._callback_error = self._callback_error, None
                raise error
            if not self._stopping.is_set():
                if self.status == "connected":
                    self._set_lost(self.last_error or "connection closed")
                await self._pause(self._backoff.delay())

    async def _connect(self, on_disconnect):
        """qtm-rt's ``connect``, with two differences: the version handshake has a timeout (qtm-rt's covers the
        TCP connect only, so a server that accepts and never answers held the source forever), and the protocol's
        packets are cut and checked by :class:`_CheckedReceiver` before qtm-rt sees them. None if it fails."""
        from qtm_rt import QRTCommandException
        from qtm_rt.protocol import QTMProtocol
        from qtm_rt.qrt import QRTConnection

        loop = asyncio.get_running_loop()
        try:
            transport, protocol = await asyncio.wait_for(
                loop.create_connection(lambda: QTMProtocol(loop=loop, on_disconnect=on_disconnect),
                                       self.spec.host, self.spec.port), self.command_timeout)
        except (OSError, asyncio.TimeoutError) as exc:
            self._connect_problem = f"{type(exc).__name__}: {exc}"
            return None
        protocol._receiver = _CheckedReceiver(protocol._handlers, self._rejected, transport)
        try:
            await asyncio.wait_for(protocol.set_version(self.version), self.command_timeout)
        except (asyncio.TimeoutError, QRTCommandException, OSError) as exc:
            self._rejected["session_error"] += 1
            self._connect_problem = f"no answer to the version handshake: {type(exc).__name__} {exc}".strip()
            transport.close()
            return None
        return QRTConnection(protocol, timeout=self.command_timeout)

    async def _fetch_layout(self, connection) -> None:
        xml = await connection.get_parameters(["3d"])
        if not isinstance(xml, (bytes, str)):  # qtm-rt pairs replies in order: a stray data packet can land here
            raise CapturePacketError("qtm", "bad_value", f"GetParameters 3D answered with {type(xml).__name__}")
        self.layout = label_layout(qtm.parse_3d_parameters(xml).labels, self.separator, self.subjects)
        log.info("%s: %d labels, subjects %s", self.spec.url, len(self.layout.labels),
                 ", ".join(self.layout.subjects) or "none")

    async def _session(self, connection, lost: asyncio.Event) -> None:
        await self._fetch_layout(connection)
        self._last_packet = time.monotonic()
        await connection.stream_frames(components=self.components, on_packet=self._on_packet)
        self._set_connected()
        while not self._stopping.is_set() and not lost.is_set() and self._callback_error is None:
            try:
                await asyncio.wait_for(lost.wait(), 0.25)
            except asyncio.TimeoutError:
                pass
            if self._refresh is not None:
                self._refresh = None
                await connection.stream_frames_stop()
                await self._fetch_layout(connection)
                await connection.stream_frames(components=self.components, on_packet=self._on_packet)
            if time.monotonic() - self._last_packet > self.stall_timeout:
                await asyncio.wait_for(connection.qtm_version(), self.command_timeout)  # raises if QTM is gone
                self._last_packet = time.monotonic()
        if lost.is_set():
            self._set_lost("connection closed")

    def _on_packet(self, packet) -> None:
        arrival_ns = time.perf_counter_ns()
        self._last_packet = time.monotonic()
        try:
            frame = frame_from_qrt_packet(packet, self.layout)
        except CapturePacketError as exc:
            self._rejected[exc.reason] += 1
            self.last_error = str(exc)
            if exc.reason == "label_mismatch":
                self._refresh = True
            return
        try:
            self._deliver(frame, arrival_ns)
        except Exception as exc:  # noqa: BLE001 -- handed to run(), which raises it (qtm-rt would swallow it)
            self._callback_error = exc


def _address_text(address) -> str:
    host, port = address[:2]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
