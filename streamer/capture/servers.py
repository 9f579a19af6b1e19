"""Replay servers: play takes as a NatNet server (Motive) or a QTM RT server would, for ``streamer replay --as
natnet|qtm --serve`` and as the tests' fake Motive and fake QTM (qtm-rt, Qualisys' own client, connects to the
QTM one).

:class:`ReplayFrames` (pure) says what frame ``k`` holds: every performer's take at the same index, numbered from
the first take's first frame; a performer whose take has ended is no longer in the frame (its marker set
vanishes). The servers pace those frames by the take's rate, as :class:`streamer.sources.Replayer` does (a stall
shifts the schedule; frames are never sent in a burst).

NatNet: command port PORT, data port PORT + 1. A client that sends connect (or discovery) gets the server info and
is streamed to, unicast, from the data port to the address it connected from, until it is silent for
``client_timeout`` seconds (clients send keep-alives) or disconnects; model definitions (one marker set per
performer, named after it) go to whoever asks. QTM: a TCP server answering ``Version``, ``QTMVersion``,
``ByteOrder``, ``GetState``, ``GetParameters 3D`` (labels, prefixed ``NAME_`` per performer when there are
several), ``GetCurrentFrame`` and ``StreamFrames ... 3D|3DRes`` / ``StreamFrames Stop``; anything else gets an
error packet.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from collections import Counter

import numpy as np

from streamer.core.take import Take
from streamer.errors import CapturePacketError, UsageError
from streamer.formats import natnet as nn
from streamer.formats import qtm

log = logging.getLogger(__name__)


class ReplayFrames:
    """Frames of several performers' takes side by side.

    Args:
        performers: ``[(name, take), ...]`` with the takes already in the units and axes to send; all at one rate.
        loop: each take starts again at its own end (a shorter take's performer never leaves the stream); numbers
            and times keep rising. Without it a take that ends leaves, as a performer walking off the stage.
    """

    def __init__(self, performers, loop: bool = False):
        performers = [(str(name), take) for name, take in performers]
        if not performers:
            raise UsageError("nothing to replay")
        names = [n for n, _ in performers]
        if len(set(names)) != len(names):
            raise UsageError(f"two performers share a name: {', '.join(names)}")
        rates = {take.rate for _, take in performers}
        if len(rates) != 1:
            raise UsageError(f"the takes have different rates ({', '.join(f'{r:g}' for r in sorted(rates))} Hz)")
        if any(take.n_frames == 0 for _, take in performers):
            raise UsageError("a take has no frames")
        self.performers = performers
        self.rate = rates.pop()
        self.loop = loop
        self.length = max(take.n_frames for _, take in performers)
        self.first_frame = performers[0][1].first_frame
        self.models_changed = False  # set by a test (or a caller) that swaps performers mid-stream

    @property
    def total(self) -> int | None:
        return None if self.loop else self.length

    def frame(self, k: int) -> tuple[int, float, list]:
        """``(number, time, [(name, (K, 3) positions), ...])`` of the ``k``-th frame sent."""
        if self.loop:
            subjects = [(name, take.frames[k % take.n_frames]) for name, take in self.performers]
        else:
            subjects = [(name, take.frames[k]) for name, take in self.performers if k < take.n_frames]
        return self.first_frame + k, k / self.rate, subjects

    def replace_performers(self, performers) -> None:
        """Swap what is streamed (a model-definition change mid-stream); the next frame flags it."""
        self.performers = [(str(n), t) for n, t in performers]
        self.length = max(t.n_frames for _, t in self.performers)
        self.models_changed = True


class _Pacer:
    """Due times for frames at ``rate * speed``; a sender that fell behind more than a frame shifts the schedule."""

    def __init__(self, rate: float, speed: float):
        if not (np.isfinite(speed) and speed > 0):
            raise UsageError(f"--speed must be positive, got {speed}")
        self.interval = 1.0 / (rate * speed)
        self.start = None
        self.shifts = 0

    async def wait(self, k: int) -> None:
        now = time.monotonic()
        if self.start is None:
            self.start = now
        due = self.start + k * self.interval
        if now < due:
            await asyncio.sleep(due - now)
        elif now - due > self.interval:
            self.start += now - due
            self.shifts += 1


class _ServerBase:
    def __init__(self, frames: ReplayFrames, *, speed: float = 1.0, wait_client: bool = False):
        self.frames = frames
        self.speed = speed
        self.wait_client = wait_client
        self.sent = 0
        self.rejected: Counter = Counter()
        self.client_seen = asyncio.Event()
        self.finished = asyncio.Event()
        self._stall_until = 0.0
        self._stop = asyncio.Event()

    def stall(self, seconds: float) -> None:
        """Send nothing for ``seconds`` (then go on with the next frame), as a server that hangs does."""
        self._stall_until = time.monotonic() + seconds

    def stop(self) -> None:
        self._stop.set()

    async def stream(self, max_frames: int | None = None) -> int:
        """Send the frames, paced; returns how many were sent (stops at the end, at ``max_frames`` or on stop)."""
        if self.wait_client:
            await self._wait(self.client_seen)
        pacer = _Pacer(self.frames.rate, self.speed)
        total = self.frames.total
        if max_frames is not None:
            total = max_frames if total is None else min(total, max_frames)
        k = 0
        while (total is None or k < total) and not self._stop.is_set():
            if time.monotonic() < self._stall_until:
                await asyncio.sleep(self._stall_until - time.monotonic())
            await pacer.wait(k)
            if self._stop.is_set():  # closed while waiting: the sockets are gone
                break
            number, t, subjects = self.frames.frame(k)
            changed = self.frames.models_changed
            self.frames.models_changed = False
            self.broadcast(number, t, subjects, changed)
            k += 1
            self.sent = k
        self.finished.set()
        return k

    async def _wait(self, event: asyncio.Event) -> None:
        stop = asyncio.ensure_future(self._stop.wait())
        got = asyncio.ensure_future(event.wait())
        await asyncio.wait([stop, got], return_when=asyncio.FIRST_COMPLETED)
        stop.cancel()
        got.cancel()

    def broadcast(self, number, t, subjects, changed) -> None:
        raise NotImplementedError


# ---------------------------------------------------------------------------------------------------- NatNet
class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, handler):
        self.handler = handler

    def datagram_received(self, data, addr):
        self.handler(data, addr)

    def error_received(self, exc):
        pass  # a client that went away (ICMP port unreachable): its keep-alives stop and it times out


def _bind_pair(host: str, port: int) -> tuple[socket.socket, socket.socket]:
    """Command socket on ``port`` and data socket on ``port + 1``; port 0 picks a free pair."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    for _ in range(50):
        command = socket.socket(family, socket.SOCK_DGRAM)
        data = socket.socket(family, socket.SOCK_DGRAM)
        try:
            command.bind((host, port))
            data.bind((host, command.getsockname()[1] + 1))
            return command, data
        except OSError as exc:
            command.close()
            data.close()
            if port:
                raise UsageError(f"cannot serve NatNet on {host}:{port} and {port + 1}: {exc.strerror or exc}") \
                    from exc
    raise UsageError(f"no free pair of UDP ports on {host}")


class NatNetReplayServer(_ServerBase):
    """A NatNet server streaming :class:`ReplayFrames` (see the module docstring). ``version`` is the NatNet
    bitstream version it announces and writes (3.0 like Motive 2.x, or 4.1)."""

    def __init__(self, frames: ReplayFrames, host: str = "127.0.0.1", port: int = 0, *, version=(3, 0, 0, 0),
                 speed: float = 1.0, wait_client: bool = False, client_timeout: float = 10.0,
                 app_name: str = "streamer replay"):
        super().__init__(frames, speed=speed, wait_client=wait_client)
        self.host, self.port, self.data_port = host, port, None
        self.version = nn.check_version(version)
        self.client_timeout = client_timeout
        self.app_name = app_name
        self.clients: dict = {}
        self._command = self._data = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        command, data = _bind_pair(self.host, self.port)
        self._command, _ = await loop.create_datagram_endpoint(lambda: _Endpoint(self._on_command), sock=command)
        self._data, _ = await loop.create_datagram_endpoint(lambda: _Endpoint(lambda *a: None), sock=data)
        self.port = command.getsockname()[1]
        self.data_port = data.getsockname()[1]

    def close(self) -> None:
        self.stop()
        for transport in (self._command, self._data):
            if transport is not None:
                transport.close()

    def server_info(self) -> bytes:
        return nn.encode_server_info(nn.ServerInfo(self.app_name, (0, 1, 0, 0), self.version, 1_000_000_000,
                                                   self.data_port, False, "0.0.0.0"))

    def definitions(self) -> bytes:
        return nn.encode_model_definitions([(name, take.markers) for name, take in self.frames.performers],
                                           self.version)

    def _on_command(self, data: bytes, addr) -> None:
        try:
            message_id, payload = nn.split_message(data)
        except CapturePacketError as exc:
            self.rejected[exc.reason] += 1
            return
        now = time.monotonic()
        send = self._command.sendto
        if message_id in (nn.NAT_CONNECT, nn.NAT_DISCOVERY):
            if addr not in self.clients:
                log.info("NatNet client %s:%d connected (%s)", addr[0], addr[1], nn.decode_connect(payload)[0])
            self.clients[addr] = now
            send(self.server_info(), addr)
        elif message_id == nn.NAT_REQUEST_MODELDEF:
            send(self.definitions(), addr)
            if addr in self.clients:
                self.client_seen.set()  # --wait-client: a client with the definitions can use the first frame
        elif message_id == nn.NAT_KEEPALIVE:
            if addr in self.clients:
                self.clients[addr] = now
        elif message_id == nn.NAT_ECHOREQUEST and len(payload) == 8:
            send(nn.encode_message(nn.NAT_ECHORESPONSE, payload + time.monotonic_ns().to_bytes(8, "little")), addr)
        elif message_id == nn.NAT_DISCONNECT:
            self.clients.pop(addr, None)
        else:
            self.rejected["unexpected_message"] += 1
            send(nn.encode_message(nn.NAT_UNRECOGNIZED_REQUEST), addr)

    def send_raw(self, datagram: bytes) -> None:
        """Send bytes to every client from the data port (the tests' hostile packets)."""
        for addr in list(self.clients):
            self._data.sendto(datagram, addr)

    def broadcast(self, number, t, subjects, changed) -> None:
        now = time.monotonic()
        for addr, seen in list(self.clients.items()):
            if now - seen > self.client_timeout:
                log.info("NatNet client %s:%d timed out", addr[0], addr[1])
                del self.clients[addr]
        if not self.clients:
            return
        datagram = nn.encode_frame(number, subjects, timestamp=t, version=self.version,
                                   params=nn.FRAME_MODELS_CHANGED if changed else 0)
        for addr in self.clients:
            self._data.sendto(datagram, addr)


# ------------------------------------------------------------------------------------------------------- QTM
COMPONENT_WORDS = {"3d": qtm.COMPONENT_3D, "3dres": qtm.COMPONENT_3D_RESIDUALS}


class _QtmClient:
    def __init__(self, writer: asyncio.StreamWriter):
        self.writer = writer
        self.streaming: int | None = None  # the component type streamed, or None
        self.dropped = 0


class QtmReplayServer(_ServerBase):
    """A QTM RT server streaming :class:`ReplayFrames` (see the module docstring); labels are the marker names,
    prefixed ``NAME`` + ``separator`` per performer when there are several (or when ``prefix`` is set)."""

    def __init__(self, frames: ReplayFrames, host: str = "127.0.0.1", port: int = 0, *, speed: float = 1.0,
                 wait_client: bool = False, separator: str = "_", prefix: bool | None = None,
                 max_backlog: int = 1 << 20):
        super().__init__(frames, speed=speed, wait_client=wait_client)
        self.host, self.port = host, port
        self.separator = separator
        self.prefix = len(frames.performers) > 1 if prefix is None else prefix
        self.max_backlog = max_backlog
        self.clients: set = set()
        self.connections = 0
        self._server = None
        self._current = None

    def labels(self) -> list[str]:
        out = []
        for name, take in self.frames.performers:
            out += [f"{name}{self.separator}{m}" if self.prefix else m for m in take.markers]
        return out

    async def start(self) -> None:
        try:
            self._server = await asyncio.start_server(self._serve_client, self.host, self.port)
        except OSError as exc:
            raise UsageError(f"cannot serve QTM RT on {self.host}:{self.port}: {exc.strerror or exc}") from exc
        self.port = self._server.sockets[0].getsockname()[1]

    def close(self) -> None:
        self.stop()
        if self._server is not None:
            self._server.close()
        for client in list(self.clients):
            client.writer.close()

    def _positions(self, subjects) -> np.ndarray:
        """All performers' markers in label order; a performer whose take ended is all NaN."""
        present = dict(subjects)
        rows = [present.get(name, np.full((take.n_markers, 3), np.nan)) for name, take in self.frames.performers]
        return np.concatenate(rows) if rows else np.zeros((0, 3))

    def _data_packet(self, kind: int, number: int, t: float, positions) -> bytes:
        residuals = None
        if kind == qtm.COMPONENT_3D_RESIDUALS:
            residuals = np.where(np.isfinite(positions[:, 0]), 0.0, np.nan)
        return qtm.encode_data(number, int(round(t * 1e6)), positions, residuals)

    def broadcast(self, number, t, subjects, changed) -> None:
        positions = self._positions(subjects)
        self._current = (number, t, positions)
        packets = {}
        for client in list(self.clients):
            if client.streaming is None:
                continue
            if client.writer.transport.get_write_buffer_size() > self.max_backlog:
                client.dropped += 1  # a client that does not read is not allowed to grow our memory
                continue
            packet = packets.get(client.streaming)
            if packet is None:
                packet = packets[client.streaming] = self._data_packet(client.streaming, number, t, positions)
            client.writer.write(packet)

    async def _serve_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        client = _QtmClient(writer)
        self.clients.add(client)
        self.connections += 1
        splitter = qtm.PacketSplitter(max_packet=1 << 16)
        writer.write(qtm.encode_command(qtm.GREETING))
        try:
            while not self._stop.is_set():
                data = await reader.read(65536)
                if not data:
                    break
                try:
                    packets = splitter.feed(data)
                except CapturePacketError as exc:
                    self.rejected[exc.reason] += 1
                    writer.write(qtm.encode_text(qtm.PACKET_ERROR, str(exc)))
                    break
                for kind, payload in packets:
                    self._on_packet(client, kind, payload)
                await writer.drain()
        except (ConnectionError, OSError, asyncio.CancelledError):
            pass  # the client went away, or the server is shutting down
        finally:
            self.clients.discard(client)
            writer.close()

    def _on_packet(self, client: _QtmClient, kind: int, payload: bytes) -> None:
        write = client.writer.write
        if kind != qtm.PACKET_COMMAND:
            self.rejected["unexpected_packet"] += 1
            write(qtm.encode_text(qtm.PACKET_ERROR, f"{qtm.PACKET_NAMES[kind]} packets are not supported"))
            return
        try:
            text = qtm.decode_text(payload)
        except CapturePacketError as exc:
            self.rejected[exc.reason] += 1
            write(qtm.encode_text(qtm.PACKET_ERROR, "Parse error"))
            return
        words = text.split()
        command = words[0].lower() if words else ""
        args = [w.lower() for w in words[1:]]
        if command == "version" and args:
            write(qtm.encode_command(f"Version set to {words[1]}"))
        elif command == "version":
            write(qtm.encode_command(f"Version is {qtm.PROTOCOL_VERSION}"))
        elif command == "qtmversion":
            write(qtm.encode_command("QTM Version is streamer replay"))
        elif command == "byteorder":
            write(qtm.encode_command("Byte order is little endian"))
        elif command == "getstate":
            write(qtm.encode_event(qtm.EVENT_RT_FROM_FILE_STARTED))
        elif command == "getparameters":
            if "3d" in args or "all" in args:
                write(qtm.encode_text(qtm.PACKET_XML, qtm.encode_3d_parameters(self.labels())))
            else:
                write(qtm.encode_text(qtm.PACKET_XML, f"<QTM_Parameters_Ver_{qtm.PROTOCOL_VERSION}/>"))
        elif command == "streamframes" and args[:1] == ["stop"]:
            client.streaming = None
        elif command in ("streamframes", "getcurrentframe"):
            wanted = [COMPONENT_WORDS.get(a) for a in args if a in COMPONENT_WORDS]
            unknown = [a for a in args if a not in COMPONENT_WORDS and a != "allframes"
                       and not a.startswith("frequency")]
            if not wanted or unknown:
                self.rejected["unsupported_component"] += 1
                write(qtm.encode_text(qtm.PACKET_ERROR, f"Unsupported component(s): {' '.join(unknown) or 'none'}"))
                return
            component = qtm.COMPONENT_3D_RESIDUALS if qtm.COMPONENT_3D_RESIDUALS in wanted else qtm.COMPONENT_3D
            if command == "streamframes":
                client.streaming = component
                self.client_seen.set()  # --wait-client: the first frame goes to this client
                if self.finished.is_set():
                    write(qtm.encode_packet(qtm.PACKET_NO_MORE_DATA))
            elif self._current is None:
                write(qtm.encode_packet(qtm.PACKET_NO_MORE_DATA))
            else:
                write(self._data_packet(component, *self._current))
        else:
            self.rejected["unknown_command"] += 1
            write(qtm.encode_text(qtm.PACKET_ERROR, "Parse error"))


def performers_from_takes(takes, names=None) -> list[tuple[str, Take]]:
    """``[(name, take)]``: ``names`` (one per take) or each file's stem."""
    from pathlib import Path

    from streamer.formats.takes import read_take

    takes = list(takes)
    if names is not None and len(names) != len(takes):
        raise UsageError(f"{len(names)} names for {len(takes)} takes")
    out = []
    for i, path in enumerate(takes):
        out.append((names[i] if names else Path(path).stem, read_take(path)))
    return out
