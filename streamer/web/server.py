"""The web side of the daemon: the preview page, ``/status`` and ``/stream``, served from a thread of its own.

Why a thread: a crowd of pages costs Python work (handshakes, the megabytes of mesh basis each page is sent, one
WebSocket send per client per frame: 15,000 a second for 63 clients at 240 Hz). On the daemon's one event loop that
work ran between two reads of the OSC input socket, and a frame that arrived meanwhile waited for it: 16 to 22 ms at
p99 while 300 clients connected. Here the web side has its own event loop in its own thread, and the frame path
only waits for the interpreter lock, which the running thread hands over within :data:`SWITCH_INTERVAL_S`.

Who touches what, so that nothing needs a lock but the outboxes:

- The :class:`~streamer.live.session.LiveSession` belongs to the daemon's thread (its event loop). This thread
  never calls it directly: opening and closing a client, a client's control text, a refusal to count and
  ``/status`` are handed to the daemon's loop (:meth:`WebServer._on_main`, :meth:`WebServer._ask_main`).
- Each client's :class:`~streamer.live.clients.ClientQueue` is filled by the daemon's thread and emptied by this
  one; it locks itself. Its ``notify`` schedules one wake-up of this loop, however many messages were queued
  before the wake-up runs (a frame for 63 clients is one wake-up, not 63).
- The page's files and the access rules are read-only once built.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import http
import json
import logging
import math
import os
import socket
import sys
import threading
from importlib import resources
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import broadcast, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Response
from websockets.protocol import State

from streamer.errors import ClientRefused, UsageError
from streamer.formats import wire
from streamer.live import access
from streamer.live.config import format_hostport, parse_hostport
from streamer.live.controls import MAX_CONTROL_CHARS
from streamer.live.telemetry import KindLog

log = logging.getLogger("streamer.daemon")
#: websockets logs every HTTP request at INFO; the daemon logs what matters itself.
_ws_log = logging.getLogger("streamer.daemon.websockets")
_ws_log.setLevel(logging.WARNING)

#: Kernel send buffer of each WebSocket connection (bytes).
CLIENT_SNDBUF = 64 * 1024

#: WebSocket clients sent bulk data (the preview's mesh basis, and any message of more than BULK_BYTES: the hello
#: carries the rest mesh) at once; the others wait their turn, so a crowd of pages loading their face is served a
#: few at a time instead of all holding the interpreter at once.
BULK_SENDERS = 2
BULK_BYTES = 32 * 1024

#: A connection's outgoing buffer (bytes) below which a frame is written at once, without waking its writer: the
#: websockets library's write limit (its high-water mark), so a client that stops reading still stalls its writer.
WRITE_LIMIT = 16 * 1024

#: Connections the WebSocket server accepts per turn of its loop (the listen backlog): a crowd connecting at once
#: is taken in small steps.
ACCEPT_BACKLOG = 16

#: The interpreter's thread switch interval while the daemon serves (seconds; Python's default is 0.005): how long
#: the frame path can wait for the interpreter lock while this thread runs Python.
SWITCH_INTERVAL_S = 0.0005

#: How long a request handed to the daemon's loop may take before the web side gives up on it (seconds).
MAIN_TIMEOUT_S = 5.0

#: The longest a client may go without taking a byte of what is sent to it (seconds; the default of the config's
#: ``client_timeout``): a connection that stays stuck this long (a page stalled while loading, a tablet asleep, a
#: peer that never reads) is closed and counted as ``stalled_client``; a slow but steady reader is not. Without it
#: such a client would hold a bulk sender's place for ever (two of them would keep every new page from loading),
#: and its keepalive could not end it: a ping waits for the same full buffer.
SEND_TIMEOUT_S = 5.0

#: The shortest time between two /status documents made for HTTP requests (seconds): see
#: :meth:`WebServer._status_after_request`.
STATUS_GAP_S = 0.05

#: How often a send in progress is looked at (seconds): whether the client took any of it since.
WATCH_S = 0.25

#: Clients connecting and leaving are logged at most once a second per kind, with how many more came meanwhile:
#: a peer that connects and resets in a loop would otherwise fill the log.
CLIENT_LOG_INTERVAL_S = 1.0


def load_web_files() -> dict[str, tuple[bytes, str]]:
    """The preview page's files from package data: {url path: (bytes, content type)}."""
    types = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
             ".css": "text/css; charset=utf-8", ".png": "image/png", ".ico": "image/x-icon"}
    files = {}
    root = resources.files("streamer.web")
    for entry in root.iterdir():
        suffix = Path(entry.name).suffix
        if entry.is_file() and suffix in types:
            files["/" + entry.name] = (entry.read_bytes(), types[suffix])
    if "/index.html" in files:
        files["/"] = files["/index.html"]
    return files


def set_buffer(transport, option: int, size: int) -> None:
    """A fixed kernel buffer (``socket.SO_SNDBUF`` or ``SO_RCVBUF``) on a connection's socket; a platform that
    refuses it keeps its own (the connection works either way)."""
    sock = transport.get_extra_info("socket")
    if sock is not None:
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size)
        except OSError:
            pass


async def start_web(web) -> tuple[str, float]:
    """Start ``web`` (a :class:`WebServer` or the workers' relay) from the daemon's loop: its "HOST:PORT", and the
    interpreter's switch interval as it was, for :func:`stop_web`. While the page is served the interval is at most
    ``SWITCH_INTERVAL_S``: the frame path waits for the interpreter lock while the web thread runs Python."""
    address = await asyncio.get_running_loop().run_in_executor(None, web.start)
    previous = sys.getswitchinterval()
    sys.setswitchinterval(min(previous, SWITCH_INTERVAL_S))
    if web.any_host:
        log.warning("the page is served on every interface to any Host name; list allowed_hosts to restrict it")
    return address, previous


async def stop_web(web, switch_interval: float | None) -> None:
    """Stop ``web`` (in an executor: its thread may still hand calls to the daemon's loop while it closes its
    connections) and put the switch interval back (None: :func:`start_web` did not get that far)."""
    await asyncio.get_running_loop().run_in_executor(None, web.stop)
    if switch_interval is not None:
        sys.setswitchinterval(switch_interval)


class WebServer:
    """The page and the WebSocket stream for ``session``, on ``address`` ("HOST:PORT"), in a thread of its own.

    ``main_loop`` is the daemon's event loop (the session's thread); ``status`` returns the ``/status`` document
    and is called on that loop. :meth:`start` binds (or raises :class:`UsageError`) and returns "HOST:PORT";
    :meth:`stop` closes every connection and ends the thread.
    """

    def __init__(self, session, address: str, main_loop: asyncio.AbstractEventLoop, status,
                 allowed_hosts=(), allowed_origins=(), control_token: str | None = None,
                 realtime_priority: int | None = None, send_timeout: float = SEND_TIMEOUT_S):
        self.session = session
        self.send_timeout = float(send_timeout)
        self.address = address
        self._main = main_loop
        self._status = status
        self._host, self._port = parse_hostport(address, "ws")
        self._files = load_web_files()
        self._access = access.WebAccess.for_bind(self._host, allowed_hosts, allowed_origins, control_token)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server = None
        self._bulk_gate: asyncio.Semaphore | None = None
        self._serial = 0
        self._writers: dict = {}          # ClientQueue -> its _Writer (this thread's)
        self._admitted: set = set()       # connections let through the handshake and not yet ended
        self._wake_pending = False
        self._closed = threading.Event()
        self._realtime_priority = realtime_priority

    @property
    def any_host(self) -> bool:
        return self._access.any_host

    # ------------------------------------------------------------------------------------------ life cycle

    def start(self) -> str:
        """Start the thread, bind, and return the bound "HOST:PORT"."""
        ready: concurrent.futures.Future = concurrent.futures.Future()
        self._thread = threading.Thread(target=self._run, args=(ready,), name="streamer-web", daemon=True)
        self._thread.start()
        port = ready.result()  # raises what binding raised
        return format_hostport(self._host, port)

    def _run(self, ready: concurrent.futures.Future) -> None:
        if self._realtime_priority is not None:
            # Below the frame path, above every ordinary process: this thread holds the interpreter lock while it
            # runs, and the frame path waits for the lock. Left at normal priority, it would be preempted by other
            # processes while holding it, and the frame path would wait behind them (a priority inversion).
            try:
                os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(self._realtime_priority))
            except (OSError, AttributeError):  # the daemon's own attempt says why
                pass
        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)
        try:
            try:
                port = loop.run_until_complete(self._listen())
            except BaseException as exc:
                ready.set_exception(exc)
                return
            ready.set_result(port)
            loop.run_forever()
        finally:
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
            finally:
                loop.close()
                self._closed.set()

    async def _listen(self) -> int:
        self._bulk_gate = asyncio.Semaphore(BULK_SENDERS)
        self._client_log = KindLog(log, CLIENT_LOG_INTERVAL_S)
        self._status_lock = asyncio.Lock()
        self._status_cache: tuple[float, dict] | None = None
        self._status_made_at = -math.inf
        try:
            self._server = await serve(
                self._handle, self._host, self._port, process_request=self._process_request, compression=None,
                max_size=4 * MAX_CONTROL_CHARS, max_queue=8, write_limit=WRITE_LIMIT, close_timeout=0.2,
                ping_interval=20, ping_timeout=20, server_header=None, logger=_ws_log, backlog=ACCEPT_BACKLOG)
        except OSError as exc:
            raise UsageError(f"cannot listen on {self.address}: {exc.strerror}") from exc
        return self._server.sockets[0].getsockname()[1]

    def stop(self, timeout: float = 2.0) -> None:
        """Close the connections and the server, end the thread (blocking: call it from an executor)."""
        loop = self._loop
        if loop is None or self._closed.is_set():
            return
        try:
            asyncio.run_coroutine_threadsafe(self._close(), loop).result(timeout)
        except (concurrent.futures.TimeoutError, RuntimeError):
            log.warning("some WebSocket clients did not close in time")
        try:
            loop.call_soon_threadsafe(loop.stop)
        except RuntimeError:  # already closed
            pass
        self._thread.join(timeout)

    async def _close(self) -> None:
        for writer in self._writers.values():
            writer.wake.set()
        if self._server is not None:
            self._server.close()
            try:
                await asyncio.wait_for(self._server.wait_closed(), timeout=0.5)
            except asyncio.TimeoutError:
                log.warning("some WebSocket clients did not close in time")
        # What is still running (a slow client's send, its reader) is cancelled and let finish here: left to the
        # loop's shutdown, each of its suspended generators raised "aclose(): asynchronous generator is already
        # running" into the log.
        others = [task for task in asyncio.all_tasks() if task is not asyncio.current_task()]
        for task in others:
            task.cancel()
        if others:
            await asyncio.wait(others, timeout=0.5)

    # ------------------------------------------------------------------------------------------ the daemon's side

    def _on_main(self, fn, *args) -> None:
        """Run ``fn(*args)`` on the daemon's loop, in order with everything else handed over; not waited for."""
        self._main.call_soon_threadsafe(fn, *args)

    async def _ask_main(self, fn, *args, abandoned=None):
        """``fn(*args)`` run on the daemon's loop, its result (or exception) here; :class:`TimeoutError` after
        MAIN_TIMEOUT_S. A call given up before it ran is not run; one that ran anyway (it had started) has its
        result handed to ``abandoned`` on the daemon's loop, so that what it opened is closed (a client opened
        for a handshake that gave up would otherwise hold a place for ever)."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        lock = threading.Lock()
        state = {"gave_up": False, "done": False}

        def run():
            if not future.set_running_or_notify_cancel():
                return
            try:
                result = fn(*args)
            except BaseException as exc:  # handed back to the caller, who decides
                future.set_exception(exc)
                return
            future.set_result(result)
            with lock:
                state["done"] = True
                late = state["gave_up"]
            if late and abandoned is not None:
                abandoned(result)

        self._main.call_soon_threadsafe(run)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(future), MAIN_TIMEOUT_S)
        except TimeoutError:
            with lock:
                state["gave_up"] = True
                done = state["done"]
            if done and abandoned is not None and future.exception() is None:
                self._on_main(abandoned, future.result())
            raise

    def _notify(self) -> None:
        """A client's outbox got a message (called from either thread): wake the writers, once per burst."""
        if not self._wake_pending:
            self._wake_pending = True
            try:
                self._loop.call_soon_threadsafe(self._wake_writers)
            except RuntimeError:  # the loop is closed: the daemon is stopping
                pass

    def _wake_writers(self) -> None:
        self._wake_pending = False  # first: a message queued from now on schedules another wake-up
        for client, writer in self._writers.items():
            if writer.busy or client.closed:
                writer.wake.set()
            elif client.waiting():
                self._write_now(client, writer)

    def _write_now(self, client, writer) -> None:
        """Write the client's short messages while its connection's buffer is low, in this call, without awaiting
        (a frame for 63 clients is 63 writes, not 63 task switches); what is left (bulk, a long message, a full
        buffer) wakes the client's writer, which awaits the connection."""
        connection = writer.connection
        transport = connection.transport
        while transport.get_write_buffer_size() < WRITE_LIMIT:
            text = client.next_small(BULK_BYTES)
            if text is None:
                break
            broadcast((connection,), text, text=True)  # websockets' own unawaited send: one frame, no fragments
            client.sent += 1
        if client.waiting():
            writer.wake.set()

    # ------------------------------------------------------------------------------------------ HTTP + WebSocket

    async def _process_request(self, connection, request):
        try:
            return await self._answer_request(connection, request)
        except Exception as exc:  # a request the code did not foresee: answered, logged (at most once a second)
            self._client_log("request_failed", f"{request.path[:80]!r}: {exc!r}", logging.ERROR)
            body = b"internal error\n"
            return Response(500, "Internal Server Error", Headers([("Content-Length", str(len(body))),
                                                                   ("Connection", "close")]), body)

    async def _answer_request(self, connection, request):
        def respond(status: http.HTTPStatus, body: bytes, content_type: str = "text/plain; charset=utf-8"):
            headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                               ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff"),
                               ("Connection", "close")])
            return Response(status.value, status.phrase, headers, body)

        web, session = self._access, self.session
        method = getattr(request, "method", "GET")
        if method != "GET":
            # Only GET is served (a HEAD answered with the body, as before, breaks the HTTP exchange).
            response = respond(http.HTTPStatus.METHOD_NOT_ALLOWED, b"only GET\n")
            response.headers["Allow"] = "GET"
            return response
        for header in ("Host", "Origin"):
            if len(request.headers.get_all(header)) > 1:
                # Which one would count is anybody's guess (a proxy may read the first, a check the last): refused.
                self._on_main(session.reject, "bad_request", f"refused a request with {header} given twice")
                return respond(http.HTTPStatus.BAD_REQUEST, f"{header} given twice\n".encode())
        host = request.headers.get("Host")
        if not web.host_ok(host):
            self._on_main(session.kind_log, "forbidden_host", f"refused a request for Host {host!r}")
            return respond(http.HTTPStatus.MISDIRECTED_REQUEST, b"unknown Host\n")
        url = urlsplit(request.path)
        query = parse_qs(url.query)
        if url.path == "/stream":
            token = query.get("token", [None])[0]
            role = web.role(request.headers.get("Origin"), host, token)
            if role is access.Role.FOREIGN:
                self._on_main(session.reject, "forbidden_origin",
                              f"refused a WebSocket from origin {request.headers.get('Origin')!r}")
                return respond(http.HTTPStatus.FORBIDDEN, b"origin not allowed\n")
            # Counted here, where connections are let in (the session's own count lags by a hand-over to its
            # thread, and a crowd would get past it); the session checks again when it opens the client.
            if len(self._admitted) >= session.max_clients:
                self._admitted = {c for c in self._admitted if c.state is not State.CLOSED}  # handshakes that failed
            if len(self._admitted) >= session.max_clients:
                self._on_main(session.reject, "too_many_clients",
                              f"refused a WebSocket: {session.max_clients} clients already")
                return respond(http.HTTPStatus.SERVICE_UNAVAILABLE, b"too many clients\n")
            self._admitted.add(connection)
            connection.streamer_role = role
            connection.streamer_performer = query.get("performer", [None])[0]
            return None
        if url.path == "/status":
            body = (json.dumps(wire._jsonable(await self._status_after_request()), indent=1) + "\n").encode()
            return respond(http.HTTPStatus.OK, body, "application/json")
        if url.path in self._files:
            body, content_type = self._files[url.path]
            return respond(http.HTTPStatus.OK, body, content_type)
        return respond(http.HTTPStatus.NOT_FOUND, b"not found\n")

    async def _status_after_request(self) -> dict:
        """The /status document, computed after this request came in. The document is made on the frame path (a
        millisecond or two with many performers), so requests that come together share one, and one is made at
        most every STATUS_GAP_S: a flood of requests (900 a second from one script made frames 70 ms late) costs
        the frame path a bounded share, and every request still sees the counters as they were when it asked."""
        loop = asyncio.get_running_loop()
        asked = loop.time()
        async with self._status_lock:                  # one at a time, in order of arrival
            if self._status_cache is not None and self._status_cache[0] >= asked:
                return self._status_cache[1]           # made after this request came in
            wait = self._status_made_at + STATUS_GAP_S - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            started = loop.time()
            document = await self._status_document()
            self._status_cache = (started, document)
            self._status_made_at = loop.time()
            return document

    async def _status_document(self) -> dict:
        """The /status document (the front of ``serve --workers`` gathers its workers' in its relay)."""
        return await self._ask_main(self._status)

    async def _handle(self, connection) -> None:
        # A fixed, small kernel send buffer (instead of loopback's autotuned megabytes): a client that stops
        # reading then holds only a few frames in flight, and its queue drops the oldest instead of the kernel
        # keeping seconds of stale frames for it.
        set_buffer(connection.transport, socket.SO_SNDBUF, CLIENT_SNDBUF)
        role = getattr(connection, "streamer_role", access.Role.READ)
        self._serial += 1
        peer = connection.remote_address
        name = f"ws#{self._serial} {format_hostport(*peer[:2]) if peer else '?'}"
        try:
            client = await self._ask_main(self.session.open_client, name, role,
                                          getattr(connection, "streamer_performer", None),
                                          abandoned=self.session.close_client)
        except ClientRefused as exc:
            self._admitted.discard(connection)
            await connection.close(1008 if exc.status == 404 else 1013, exc.problem[:120])
            return
        except TimeoutError:
            self._admitted.discard(connection)
            await connection.close(1013, "the daemon is busy; try again")
            return
        self._client_log("client connected", f"{name} to {client.performer}"
                         f" ({'control' if client.control_allowed else 'read only'})", logging.INFO)
        writer = _Writer(connection)
        self._writers[client] = writer
        client.notify = self._notify
        task = asyncio.create_task(self._write(client, writer))
        try:
            async for text in connection:
                # Awaited, one message at a time per client: a client that floods control messages is paced by
                # the frame path's loop (and then by TCP), never queues thousands of calls ahead of a frame.
                await self._ask_main(self.session.client_text, client, text)
        except ConnectionClosed:
            pass
        finally:
            self._admitted.discard(connection)
            self._writers.pop(client, None)
            self._on_main(self.session.close_client, client)
            task.cancel()
            self._client_log("client left", f"{name} ({client.dropped} frames dropped for it)", logging.INFO)

    async def _write(self, client, writer: "_Writer") -> None:
        """The client's writer: what :meth:`_write_now` leaves (bulk, long messages, a connection that is behind),
        awaited, in lane order."""
        connection, wake = writer.connection, writer.wake
        try:
            while not client.closed:
                item = client.next_message()
                if item is None:
                    wake.clear()
                    if client.waiting() or client.closed:  # queued between the look and the clear
                        continue
                    await wake.wait()
                    continue
                lane, text = item
                writer.busy = True
                try:
                    if lane == "bulk" or len(text) > BULK_BYTES:
                        await self._send_watched(connection, text, gated=True)
                        await asyncio.sleep(0)  # let the other clients' frames go between two bulk messages
                    else:
                        await self._send_watched(connection, text)  # frames come as UTF-8 bytes, the rest as str
                finally:
                    writer.busy = False
                client.sent += 1
        except ConnectionClosed:
            pass
        except TimeoutError:
            # A message cut off half sent leaves nothing to resume: the connection goes (its reader ends, and the
            # handler closes the client as for any other).
            connection.transport.abort()
            self._on_main(self.session.reject, "stalled_client",
                          f"closed {client.name}: it took nothing for {self.send_timeout:g} s")

    async def _send_watched(self, connection, text, gated: bool = False) -> None:
        """``connection.send(text)``, watched: :class:`TimeoutError` when the client takes no byte of it for
        ``send_timeout`` seconds (one that reads slowly but steadily, a page on a slow link, is never cut off).
        ``gated``: a bulk message, sent holding one of the BULK_SENDERS places; a client that takes nothing for
        WATCH_S gives its place to the next (its message waits in its own buffer), so stalled pages cannot keep
        the others' faces from loading."""
        loop = asyncio.get_running_loop()
        transport = connection.transport
        holding = False
        if gated:
            await self._bulk_gate.acquire()
            holding = True
        send = loop.create_task(connection.send(text, text=True))
        try:
            size, progress_at = transport.get_write_buffer_size(), loop.time()
            while True:
                done, _ = await asyncio.wait((send,), timeout=WATCH_S)
                if done:
                    send.result()  # its error, if any (ConnectionClosed)
                    return
                now, left = loop.time(), transport.get_write_buffer_size()
                if left < size:
                    progress_at = now
                size = left
                if holding and now - progress_at >= WATCH_S:
                    self._bulk_gate.release()
                    holding = False
                if now - progress_at >= self.send_timeout:
                    raise TimeoutError
        finally:
            if holding:
                self._bulk_gate.release()
            if not send.done():
                send.cancel()


class _Writer:
    """A client's connection, its writer's wake-up, and whether the writer is inside an awaited send (then
    :meth:`WebServer._write_now` leaves the connection to it, so messages keep their order)."""

    __slots__ = ("connection", "wake", "busy")

    def __init__(self, connection):
        self.connection = connection
        self.wake = asyncio.Event()
        self.busy = False
