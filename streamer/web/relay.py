"""The front's page server with ``serve --workers N``: the page, ``/status`` merged from every worker, and
``/stream`` relayed to the worker that serves the client's performer.

Each worker serves its performers' WebSocket clients itself, as a single daemon does (the hello, the mesh basis,
frames, acks, its client queue that drops a slow client's oldest frames), on a loopback port of its own that only
this relay uses. The front keeps the rules of the user's port: the Host check, the origin and token roles and
``max_clients`` are decided here, in the handshake (:class:`~streamer.web.server.WebServer`'s), before a worker is
asked; a control client is relayed with the workers' own token (which only the front has), a read-only one
without it, so a worker gives each the role the front gave it.

The relay is message for message, both ways, one awaited send at a time. A client that stops reading stalls its
relay, the relay stops reading the worker (a small receive buffer and a short queue), and the worker's client
queue drops that client's oldest frames: the slow-client rule is the worker's, unchanged, and no frame waits in
the front. A page that takes no message for ``client_timeout`` seconds is closed here (and its relay by the
worker, by the same rule), so stalled pages cannot hold the worker's bulk senders or the front's places.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import socket
import time
from urllib.parse import urlencode

from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from streamer.errors import UsageError, WireRejected
from streamer.formats import forward, osc
from streamer.live import access, controls
from streamer.live.router import merge_status
from streamer.web.server import CLIENT_SNDBUF, SEND_TIMEOUT_S, WebServer, _ws_log, log, set_buffer

#: The relay's receive buffer from a worker (bytes) and the messages it queues: small, so a client that stops
#: reading backs up into the worker's client queue (which drops its oldest frames) instead of into the front.
UPSTREAM_RCVBUF = 64 * 1024
UPSTREAM_QUEUE = 4
#: How long a worker's /status may take to answer (seconds); one that does not is shown as not answering.
STATUS_TIMEOUT_S = 2.0


class RelayWebServer(WebServer):
    """``front`` is the :class:`streamer.workers.FrontDaemon` (it counts refusals like a session does)."""

    def __init__(self, front, address: str, main_loop, allowed_hosts=(), allowed_origins=(),
                 control_token: str | None = None, realtime_priority: int | None = None,
                 send_timeout: float = SEND_TIMEOUT_S):
        super().__init__(front, address, main_loop, front.front_status, allowed_hosts, allowed_origins,
                         control_token, realtime_priority, send_timeout)
        self._front = front

    async def _status_document(self) -> dict:
        front = await self._ask_main(self._front.front_status)
        docs = await asyncio.gather(*(self._worker_status(ws) for ws in front["workers_ws"]))
        return merge_status(front, docs)

    async def _worker_status(self, ws: str | None) -> dict | None:
        if ws is None:
            return None
        host, port = ws.rsplit(":", 1)
        try:
            async with asyncio.timeout(STATUS_TIMEOUT_S):
                reader, writer = await asyncio.open_connection(host, int(port))
                try:
                    writer.write(f"GET /status HTTP/1.1\r\nHost: {ws}\r\nConnection: close\r\n\r\n".encode())
                    await writer.drain()
                    response = await reader.read()
                finally:
                    writer.close()
            head, _, body = response.partition(b"\r\n\r\n")
            if not head.startswith(b"HTTP/1.1 200"):
                return None
            return json.loads(body)
        except (OSError, TimeoutError, ValueError) as exc:
            log.warning("a worker's /status at %s did not answer: %r", ws, exc)
            return None

    def _fan_out(self, text, performer: str) -> None:
        """A page's ``set_output`` reaches the other workers that have the output too (the page's own worker
        applies it and answers): an output is the daemon's, not one worker's, and OSC's ``/streamer/output`` reaches
        every worker that has it the same way (:meth:`~streamer.live.router.Router.route`). Anything else, or what
        the worker will refuse, goes to the page's worker alone."""
        front = self._front
        try:
            request = controls.from_json(text)
        except (WireRejected, ValueError, TypeError):
            return
        if not isinstance(request, controls.SetOutput):
            return
        try:
            # every worker that has the output, as OSC's request finds them (the output is the daemon's, whoever
            # the page shows)
            workers = front.router.request_workers(dataclasses.replace(request, performer=None))
        except UsageError:
            return                                           # no worker has it: the page's worker says so
        own = front.router.owners.get(performer)
        token = front.control_token
        try:
            message = osc.encode_message("/streamer/output", "si" + ("s" if token else ""),
                                         [request.name, int(bool(request.enabled))] + ([token] if token else []))
        except (ValueError, UnicodeError):   # a name OSC cannot carry: no output has it; the page's worker says so
            return
        # As sent from an address the workers' sender filter allows (they filter what the front forwards as the
        # front does): the page itself was admitted by the page server's own rules, which are not allow_from's.
        networks = front.router.sender_filter.networks
        if not networks:
            return
        peer = (str(networks[0].network_address), 0)
        for index in workers:
            if index != own:
                for packed, count in forward.pack([forward.encode_osc(message, peer, time.perf_counter_ns())]):
                    front._forward(index, packed, count)

    async def _handle(self, connection) -> None:
        set_buffer(connection.transport, socket.SO_SNDBUF, CLIENT_SNDBUF)
        try:
            await self._relay(connection)
        finally:
            self._admitted.discard(connection)

    async def _relay(self, connection) -> None:
        front = self._front
        role = getattr(connection, "streamer_role", access.Role.READ)
        performer = getattr(connection, "streamer_performer", None) or next(iter(front.router.owners))
        if performer not in front.router.owners:
            await connection.close(1008, f"no performer named {performer!r}; performers: "
                                         f"{', '.join(front.router.owners)}"[:120])
            return
        ws = await self._ask_main(front.worker_ws, performer)
        if ws is None:
            await connection.close(1013, f"{performer}'s worker is starting again; retry shortly"[:120])
            return
        query = {"performer": performer}
        if role is access.Role.CONTROL:
            query["token"] = front.web_token
        try:
            upstream = await connect(f"ws://{ws}/stream?{urlencode(query)}", max_size=None, compression=None,
                                     max_queue=UPSTREAM_QUEUE, open_timeout=5, close_timeout=0.2,
                                     ping_interval=None, logger=_ws_log)
        except (OSError, InvalidHandshake, TimeoutError) as exc:
            log.warning("relay to %s's worker at %s failed: %r", performer, ws, exc)
            await connection.close(1013, f"{performer}'s worker did not answer"[:120])
            return
        set_buffer(upstream.transport, socket.SO_RCVBUF, UPSTREAM_RCVBUF)

        async def down():
            while True:
                message = await upstream.recv(decode=False)  # the worker's UTF-8 text, sent on as it is
                try:
                    await self._send_watched(connection, message)
                except TimeoutError:
                    # A page that takes nothing for that long is gone (the worker's rule for its own clients).
                    connection.transport.abort()
                    self._on_main(front.reject, "stalled_client",
                                  f"closed a relayed page of {performer}: it took nothing for {self.send_timeout:g} s")
                    return

        async def up():
            async for text in connection:
                await upstream.send(text)
                if role is access.Role.CONTROL:
                    self._fan_out(text, performer)

        tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            code, reason = upstream.close_code, upstream.close_reason
            await upstream.close()
            if code is not None and code != 1000:  # the worker refused or ended it: the client hears why
                try:
                    await connection.close(code if code in (1008, 1011, 1013) else 1011, (reason or "")[:120])
                except ConnectionClosed:
                    pass
            else:
                await connection.close()
