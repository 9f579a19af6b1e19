"""The web side in a thread of its own, on a real socket, beside a session that lives on another thread (the frame
path's event loop): every call into the session runs on the session's thread, never on the web thread; the page
gets its hello, answers to its controls and the frames the session queues, and /status is the session's."""

from __future__ import annotations

import asyncio
import json
import threading
import urllib.error
import urllib.request

import pytest

from live_helpers import Reader, frame_datagram, live_files, wait_for
from streamer.core.pipeline import Pipeline
from streamer.live.session import LiveSession, PerformerSetup
from streamer.sources import Datagram
from streamer.web.server import WebServer


class FramePath:
    """A session on an event loop in a thread of its own, recording which thread calls each of its entry points."""

    CALLS = ("open_client", "close_client", "client_text", "status", "reject", "kind_log")

    def __init__(self):
        files = live_files()
        self.calibration = files["calibration_obj"]
        self.data = files["excerpt"].reorder(self.calibration.markers).frames
        setup = PerformerSetup("jaw", Pipeline(self.calibration, rate=1.5, stats="frozen"), regions={})
        self.session = LiveSession([setup], [])
        self.callers: dict[str, set[int]] = {}
        for name in self.CALLS:
            self._record(name)
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def _record(self, name):
        method = getattr(self.session, name)

        def recorded(*args, **kwargs):
            self.callers.setdefault(name, set()).add(threading.get_ident())
            return method(*args, **kwargs)

        setattr(self.session, name, recorded)

    def feed(self, n: int) -> None:
        """Frame ``n`` through the session, on its thread (as the daemon's input socket would)."""
        def run():
            list(self.session.receive_datagrams([Datagram(frame_datagram(n, n / 60, self.data[n]), ("127.0.0.1", 1),
                                                          self.session.clock())]))
        self.loop.call_soon_threadsafe(run)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


def test_the_session_is_only_called_on_its_own_thread():
    path = FramePath()
    web = WebServer(path.session, "127.0.0.1:0", path.loop, lambda: path.session.status({"ws": "test"}))
    address = web.start()
    page = Reader(f"ws://{address}/stream", origin=f"http://{address}")
    try:
        [hello] = wait_for(lambda: page.of_type("hello"), 10, what="the hello")
        page.connection.send(json.dumps({"type": "set_rate", "value": 1.25}))
        wait_for(lambda: page.of_type("ack"), 10, what="the ack")
        for n in range(5):
            path.feed(n)
        wait_for(lambda: len(page.of_type("frame")) == 5, 10, what="five frames")
        with urllib.request.urlopen(f"http://{address}/status", timeout=5) as response:
            status = json.loads(response.read())
        with pytest.raises(urllib.error.HTTPError) as refused:  # a foreign Host: refused, logged on the session's
            urllib.request.urlopen(urllib.request.Request(f"http://{address}/status", headers={"Host": "evil.test"}),
                                   timeout=5)
        assert refused.value.code == 421
    finally:
        page.close()
        wait_for(lambda: not path.session.clients, 10, what="the client closed in the session")
        web.stop()
        path.close()
    assert hello["control"] is True and hello["markers"] == list(path.calibration.markers)
    assert [f["n"] for f in page.of_type("frame")] == list(range(5))
    assert status["state"]["rate"] == 1.25 and status["frames_out"] == 5 and status["listening"] == {"ws": "test"}
    assert set(path.callers) >= {"open_client", "close_client", "client_text", "status", "kind_log"}
    assert all(callers == {path.thread.ident} for callers in path.callers.values()), path.callers


def test_a_crowd_beyond_the_limit_is_refused_at_the_handshake():
    """The limit is counted where connections are let in (the web thread), so a crowd arriving at once cannot get
    past it before the session's own count catches up: every connection beyond it gets HTTP 503."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    path = FramePath()
    path.session.max_clients = 3
    web = WebServer(path.session, "127.0.0.1:0", path.loop, lambda: path.session.status({}))
    address = web.start()
    admitted, refused = [], []

    def one():
        try:
            admitted.append(connect(f"ws://{address}/stream", open_timeout=10, legacy=True))
        except InvalidStatus as exc:
            refused.append(exc.response.status_code)

    crowd = [threading.Thread(target=one) for _ in range(12)]
    try:
        for thread in crowd:
            thread.start()
        for thread in crowd:
            thread.join(20)
        wait_for(lambda: len(path.session.clients) == 3, 10, what="three clients in the session")
    finally:
        for connection in admitted:
            connection.close()
        web.stop()
        path.close()
    assert len(admitted) == 3 and refused == [503] * 9
