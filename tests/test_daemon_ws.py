"""The daemon's WebSocket and HTTP side on a running daemon: hello then every frame, a stalled client that does not
stop the others, control from the daemon's own page only (or a listed origin), the page and /status served."""

import contextlib
import http.client
import json
import socket
import time

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from live_helpers import (Reader, ThreadDaemon, UdpCollector, expected_output, frame_datagram, live_files,
                          load_a_page, stalled_client, stalled_clients, wait_for)
from streamer.core.frames import MarkerFrame
from streamer.core.pipeline import Pipeline
from streamer.daemon import DaemonConfig
from streamer.sources import Replayer, ReplaySchedule, UdpSender


def make_daemon(collector=None, **changes):
    files = live_files()
    values = dict(calibration=files["calibration"], rig="none", stats="frozen", osc_in="127.0.0.1:0", ws="127.0.0.1:0",
                  osc_out=(collector.address,) if collector else (), client_queue=16, status_interval=60.0,
                  input_backlog=256)  # tests that count every frame must not lose any to a stall of a busy machine
    values.update(changes)
    return ThreadDaemon(DaemonConfig(**values))


def send_take(daemon, take, n_frames, speed):
    sender = UdpSender(*daemon.osc_in)
    try:
        Replayer(ReplaySchedule(take, speed=speed, loop=True), sender).run(max_frames=n_frames)
    finally:
        sender.close()


def test_hello_then_every_frame_and_a_stalled_client_does_not_stop_the_others():
    files = live_files()
    take, calibration = files["excerpt"], files["calibration_obj"]
    collector = UdpCollector()
    # The stalled client stays connected throughout (a busy machine must not let it reach the stall limit, which
    # has a test of its own below), so that its drops are counted.
    daemon = make_daemon(collector, client_timeout=60.0)
    stalled = stalled_client(daemon.ws)
    reader = Reader(f"ws://{daemon.ws}/stream")
    try:
        wait_for(lambda: reader.of_type("hello"), 10, what="the hello")
        n_frames = 3 * take.n_frames  # 540 frames of ~3 kB: far more than the stalled client's buffers hold
        send_take(daemon, take, n_frames, speed=6.0)  # 360 Hz
        last = take.first_frame + n_frames - 1
        wait_for(lambda: reader.of_type("frame") and reader.of_type("frame")[-1]["n"] == last, 20,
                 what="the last frame at the reading client")
        status = daemon.status()
    finally:
        stalled.close()
        reader.close()
        daemon.stop()
        collector.close()
    hello = reader.messages[0]
    assert hello["type"] == "hello" and hello["markers"] == list(calibration.markers)
    assert hello["control"] is False  # no Origin header: a tool may read, not control
    assert hello["state"]["rate"] == 1.5 and hello["channels"] == [] and hello["mesh"] is None
    frames = reader.of_type("frame")
    numbers = [f["n"] for f in frames]
    # In order, and every frame but those the daemon counted as dropped for this client: at 360 Hz on a loaded
    # 2-core machine the reading test thread itself can fall behind for a moment (the drop-oldest queue's job).
    assert numbers == sorted(set(numbers)) and numbers[0] == take.first_frame and numbers[-1] == last
    missing = n_frames - len(numbers)
    drops = sorted(status["dropped"].values())
    assert missing == (drops[0] if len(drops) > 1 else 0) and missing <= 5, (missing, status["dropped"])
    osc = collector.frames()
    assert sorted(osc) == list(range(take.first_frame, last + 1))
    expected = expected_output(take, calibration, 1.5)
    for f in frames[:take.n_frames]:
        exag = np.array([np.nan if v is None else v for v in f["exag"]]).reshape(-1, 3)
        np.testing.assert_allclose(exag, expected[f["n"] - take.first_frame], atol=1e-3)
        np.testing.assert_allclose(exag, osc[f["n"]][1], atol=1e-3)
    assert max(status["dropped"].values()) > 100, status["dropped"]          # the stalled client's
    assert status["frames_out"] == n_frames and status["rejected"] == {}


def test_control_only_from_the_own_page_or_listed_origins():
    daemon = make_daemon(allowed_origins=("http://studio.example:3000",))
    ws = daemon.ws
    try:
        # a page on another site: refused at the handshake, nothing changes
        with pytest.raises(InvalidStatus) as info:
            connect(f"ws://{ws}/stream", origin="http://evil.example", open_timeout=10)
        assert info.value.response.status_code == 403
        # a tool without Origin: reads, but its control is refused
        tool = Reader(f"ws://{ws}/stream")
        wait_for(lambda: tool.of_type("hello"), 10, what="the hello")
        tool.connection.send(json.dumps({"type": "set_rate", "value": 1.1}))
        [error] = wait_for(lambda: tool.of_type("error"), 10, what="the refusal")
        assert error["reason"] == "forbidden"
        assert daemon.status()["state"]["rate"] == 1.5
        # the daemon's own page (same origin as the page it serves): accepted, applied, broadcast
        page = Reader(f"ws://{ws}/stream", origin=f"http://{ws}")
        wait_for(lambda: page.of_type("hello"), 10, what="the hello")
        assert page.of_type("hello")[0]["control"] is True
        page.connection.send(json.dumps({"type": "set_rate", "value": 1.25}))
        wait_for(lambda: page.of_type("ack"), 10, what="the ack")
        assert daemon.status()["state"]["rate"] == 1.25
        wait_for(lambda: any(m["state"]["rate"] == 1.25 for m in tool.of_type("state")), 10, what="the state")
        # a bad request from an allowed origin is answered, not applied
        studio = Reader(f"ws://{ws}/stream", origin="http://studio.example:3000")
        wait_for(lambda: studio.of_type("hello"), 10, what="the hello")
        studio.connection.send(json.dumps({"type": "set_rate", "value": 99}))
        studio.connection.send(json.dumps({"type": "set_region_rate", "region": "nowhere", "value": 1.2}))
        studio.connection.send("{not json")
        wait_for(lambda: len(studio.of_type("error")) == 3, 10, what="three errors")
        assert daemon.status()["state"]["rate"] == 1.25
        status = daemon.status()
        for page_client in (tool, page, studio):
            page_client.close()
    finally:
        daemon.stop()
    assert status["rejected"]["forbidden_origin"] == 1 and status["rejected"]["ws_forbidden"] == 1
    assert status["rejected"]["bad_control"] == 2 and status["rejected"]["ws_malformed"] == 1


def test_page_status_and_host_check_over_http():
    daemon = make_daemon()
    host, port = daemon.ws.rsplit(":", 1)
    try:
        def get(path, host_header=None):
            connection = http.client.HTTPConnection(host, int(port), timeout=5)
            connection.request("GET", path, headers={"Host": host_header or daemon.ws})
            response = connection.getresponse()
            body = response.read()
            connection.close()
            return response.status, response.getheader("Content-Type"), body

        status, kind, body = get("/")
        assert status == 200 and kind.startswith("text/html") and b"preview.js" in body
        status, kind, body = get("/preview.js")
        assert status == 200 and kind.startswith("text/javascript") and b"WebSocket" in body
        status, kind, body = get("/status")
        assert status == 200 and kind == "application/json" and json.loads(body)["frames_in"] == 0
        assert get("/nothing-here")[0] == 404
        assert get("/", host_header=f"localhost:{port}")[0] == 200
        # DNS rebinding: a foreign name that resolves to 127.0.0.1 must not reach the page or the status
        assert get("/status", host_header=f"evil.example:{port}")[0] == 421
    finally:
        daemon.stop()


def test_osc_control_changes_the_next_frames():
    files = live_files()
    take, calibration = files["excerpt"], files["calibration_obj"]
    collector = UdpCollector()
    daemon = make_daemon(collector)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    frames = take.reorder(calibration.markers).frames
    try:
        from streamer.formats.osc import encode_message

        for i in range(10):
            tx.sendto(frame_datagram(i, i / 60, frames[i]), daemon.osc_in)
        wait_for(lambda: len(collector.frames()) == 10, 10, what="10 frames")
        tx.sendto(encode_message("/streamer/rate", "f", [1.0]), daemon.osc_in)
        for i in range(10, 20):
            tx.sendto(frame_datagram(i, i / 60, frames[i]), daemon.osc_in)
        wait_for(lambda: len(collector.frames()) == 20, 10, what="20 frames")
    finally:
        tx.close()
        daemon.stop()
        collector.close()
    out = collector.frames()
    # the reference: the pipeline fed the same frames, the rate set to 1.0 between frames 9 and 10
    reference, unchanged = (Pipeline(calibration, rate=1.5, stats="frozen") for _ in range(2))
    for i in range(20):
        if i == 10:
            reference.set_rate(1.0)
        expected = reference.push(MarkerFrame(i, i / 60, frames[i])).exaggerated
        kept = unchanged.push(MarkerFrame(i, i / 60, frames[i])).exaggerated
        np.testing.assert_allclose(out[i][1], expected.astype(np.float32), atol=1e-4, err_msg=f"frame {i}")
        if i >= 10:  # the change shows from the very next frame
            assert np.nanmax(np.abs(expected - kept)) > 1e-3


def test_page_controls_parameters_and_outputs():
    files = live_files()
    data = files["excerpt"].reorder(files["calibration_obj"].markers).frames
    collector = UdpCollector()
    daemon = make_daemon(collector)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    page = Reader(f"ws://{daemon.ws}/stream", origin=f"http://{daemon.ws}")
    try:
        [hello] = wait_for(lambda: page.of_type("hello"), 10, what="the hello")
        assert hello["outputs"] == [{"name": f"osc {collector.address}", "kind": "osc", "enabled": True,
                                     "layout": "typed"}]
        name, value = next(iter(hello["state"]["params"].items()))
        page.connection.send(json.dumps({"type": "set_param", "name": name, "value": value * 1.1}))
        page.connection.send(json.dumps({"type": "set_param", "name": "no_such_parameter", "value": 1.0}))
        page.connection.send(json.dumps({"type": "set_output", "name": f"osc {collector.address}", "enabled": False}))
        wait_for(lambda: len(page.of_type("ack")) == 2 and page.of_type("error"), 10, what="the answers")
        assert daemon.status()["state"]["params"][name] == pytest.approx(value * 1.1)
        for n in range(5):  # the output is off: processed, not sent there
            tx.sendto(frame_datagram(n, n / 60, data[n]), daemon.osc_in)
        wait_for(lambda: daemon.status()["frames_out"] == 5, 10, what="5 frames processed")
        page.connection.send(json.dumps({"type": "set_output", "name": f"osc {collector.address}", "enabled": True}))
        wait_for(lambda: len(page.of_type("ack")) == 3, 10, what="the ack")
        for n in range(5, 10):
            tx.sendto(frame_datagram(n, n / 60, data[n]), daemon.osc_in)
        wait_for(lambda: len(collector.frames()) == 5, 10, what="5 frames at the output")
        states = page.of_type("state")
    finally:
        tx.close()
        page.close()
        daemon.stop()
        collector.close()
    assert sorted(collector.frames()) == [5, 6, 7, 8, 9]
    assert [s["outputs"][0]["enabled"] for s in states] == [True, False, True]  # one state per change
    assert page.of_type("error")[0]["reason"] == "bad_value"


def test_region_rate_by_osc_applies_to_that_region_only():
    files = live_files()
    take, calibration = files["excerpt"], files["calibration_obj"]
    frames = take.reorder(calibration.markers).frames
    mouth = np.array([r == "mouth" for r in calibration.regions])
    assert 3 <= mouth.sum() < len(mouth)
    collector = UdpCollector()
    daemon = make_daemon(collector)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        from streamer.formats.osc import encode_message

        tx.sendto(encode_message("/streamer/rate/mouth", "f", [1.0]), daemon.osc_in)
        wait_for(lambda: daemon.status()["state"]["region_rates"] == {"mouth": 1.0}, 10, what="the region rate")
        for i in range(60, 90):  # the jaw is open here: every region moves
            tx.sendto(frame_datagram(i, i / 60, frames[i]), daemon.osc_in)
            time.sleep(0.002)
        wait_for(lambda: len(collector.frames()) == 30, 10, what="30 frames")
        hello_regions = Reader(f"ws://{daemon.ws}/stream")
        wait_for(lambda: hello_regions.of_type("hello"), 10, what="the hello")
        hello_regions.close()
    finally:
        tx.close()
        daemon.stop()
        collector.close()
    out = collector.frames()
    assert set(hello_regions.messages[0]["regions"]) >= {"mouth", "jaw", "brows"}
    assert hello_regions.messages[0]["regions"]["mouth"] == [m for m, r in zip(calibration.markers,
                                                                               calibration.regions) if r == "mouth"]
    others = max(np.nanmax(np.abs(out[i][1][~mouth] - frames[i][~mouth])) for i in range(60, 90))
    mouth_error = max(np.nanmax(np.abs(out[i][1][mouth] - frames[i][mouth])) for i in range(60, 90))
    assert others > 1.0            # Θ = 1.5 elsewhere
    assert mouth_error < 0.01, mouth_error     # the mouth at Θ = 1: the input (to float32 precision)


def test_the_page_gets_the_adapted_face_one_channel_a_message_after_the_hello():
    """With a rig the hello carries the mesh and says how many basis messages follow; each muscle channel's
    displacement then comes in a message of its own (the adapted rig moves most of the face with most channels:
    about 5 MB as one message, more than a client takes by default), and together they are the daemon's basis."""
    from streamer.daemon import build_solver

    files = live_files()
    daemon = make_daemon(rig="streamer-face")
    reader = Reader(f"ws://{daemon.ws}/stream")           # the websockets client's default limit: 1 MiB a message
    try:
        wait_for(lambda: reader.of_type("hello"), 10, what="the hello")
        channels = reader.of_type("hello")[0]["mesh"]["basis_channels"]
        wait_for(lambda: len(reader.of_type("basis")) == channels, 10, what="every channel's basis")
    finally:
        reader.close()
        daemon.stop()
    solver, mesh = build_solver("streamer-face", files["calibration_obj"])
    assert solver.rig.corrections is not None and channels == len(mesh["basis"]) == len(solver.rig.muscles)
    assert [m["type"] for m in reader.messages[:channels + 1]] == ["hello"] + ["basis"] * channels
    for message in reader.of_type("basis"):
        got = np.zeros_like(mesh["basis"][0])
        got[message["index"]] = np.reshape(message["delta"], (-1, 3))
        np.testing.assert_allclose(got, mesh["basis"][message["channel"]], atol=1e-6)
    assert sorted(m["channel"] for m in reader.of_type("basis")) == list(range(channels))


def test_pages_stalled_while_loading_are_closed_and_the_next_page_loads():
    """Two pages that stop reading during their face's bulk messages (a tablet asleep while loading) once held
    both bulk senders' places for ever, and every page after them got nothing, not even frames (their keepalive
    could not end them: a ping waits on the same full buffer). Now a client that takes no message for
    client_timeout is closed and counted, and the next page loads."""
    daemon = make_daemon(rig="streamer-face", client_timeout=1.0)
    reader = None
    try:
        with stalled_clients(daemon.ws, 2):
            time.sleep(0.5)                                 # both stalled in their hello and basis by now
            reader, waited = load_a_page(daemon.ws, 20)
            wait_for(lambda: daemon.status()["rejected"].get("stalled_client") == 2, 10,
                     what="both stalled pages counted")
            status = daemon.status()
    finally:
        if reader is not None:
            reader.close()
        daemon.stop()
    assert waited < 15, waited
    assert status["clients"] == 1, status["clients"]        # the stalled pages are gone, the new one stays


def test_a_flood_of_control_messages_is_answered_in_order_and_frames_keep_flowing():
    """A page that sends 2,000 control messages as fast as its socket takes them, while frames stream: each message
    is handed to the frame path one at a time (the page's reader waits for each answer), so every one is answered
    in order, the last value is the one in effect, and no frame is lost meanwhile."""
    data = live_files()["excerpt"].reorder(live_files()["calibration_obj"].markers).frames
    values = [1.0 + (i % 100) / 100 for i in range(2000)]
    with contextlib.ExitStack() as stack:
        collector = stack.enter_context(contextlib.closing(UdpCollector()))
        daemon = make_daemon(collector)
        stack.callback(daemon.stop)
        page = stack.enter_context(contextlib.closing(Reader(f"ws://{daemon.ws}/stream",
                                                             origin=f"http://{daemon.ws}")))
        tx = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
        wait_for(lambda: page.of_type("hello"), 10, what="the hello")
        for i, value in enumerate(values):
            page.connection.send(json.dumps({"type": "set_rate", "value": value}))
            if i % 10 == 0:
                tx.sendto(frame_datagram(i // 10, i / 600, data[(i // 10) % len(data)]), daemon.osc_in)
        wait_for(lambda: len(page.of_type("ack")) == len(values), 60, what="every answer")
        wait_for(lambda: len(collector.frames()) == len(values) // 10, 20, what="every frame at the output")
        status = daemon.status()
    assert [a["request"]["value"] for a in page.of_type("ack")] == pytest.approx(values)
    assert status["state"]["rate"] == pytest.approx(values[-1])
    assert sorted(collector.frames()) == list(range(len(values) // 10))


def test_the_marker_views_warp_follows_the_basis_a_marker_a_message():
    """The marker view's W reaches the page after the basis, one message per warp marker (each well under the
    client's 1 MiB), and together they are the daemon's warp; the hello carries the registration that carries
    the markers onto the rig."""
    from streamer.daemon import build_solver

    files = live_files()
    daemon = make_daemon(rig="streamer-face")
    reader = Reader(f"ws://{daemon.ws}/stream")
    try:
        wait_for(lambda: reader.of_type("hello"), 10, what="the hello")
        hello = reader.of_type("hello")[0]["mesh"]
        columns = len(hello["warp"]["markers"])
        wait_for(lambda: len(reader.of_type("warp")) == columns, 20, what="every column of the warp")
    finally:
        reader.close()
        daemon.stop()
    solver, mesh = build_solver("streamer-face", files["calibration_obj"])
    warp = mesh["warp"]
    channels = hello["basis_channels"]
    assert [m["type"] for m in reader.messages[:1 + channels + columns]] == \
        ["hello"] + ["basis"] * channels + ["warp"] * columns
    assert hello["warp"]["markers"] == np.flatnonzero(solver.used).tolist() and columns == len(warp.markers)
    got = np.zeros_like(warp.weights)
    for message in reader.of_type("warp"):
        got[message["index"], message["marker"]] = message["weight"]
    np.testing.assert_allclose(got, warp.weights, atol=1e-5)
    # The registration as sent carries the calibration's neutral markers onto the rig's marker points, and a
    # displaced marker as the solver does.
    r = hello["registration"]
    neutral, jacobians = np.reshape(r["neutral"], (-1, 3)), np.reshape(r["jacobians"], (-1, 3, 3))
    np.testing.assert_allclose(neutral, calibration_used(files, solver), atol=1e-6)
    moved = neutral + np.random.default_rng(0).normal(scale=3.0, size=neutral.shape)
    full = files["calibration_obj"].neutral.copy()
    full[solver.used] = moved
    np.testing.assert_allclose(warp.rest_points + np.einsum("kij,kj->ki", jacobians, moved - neutral),
                               solver.targets(full), atol=1e-5)


def calibration_used(files, solver):
    return files["calibration_obj"].neutral[solver.used]


def test_a_page_on_a_slow_but_steady_link_is_never_cut_off():
    """The stall limit counts time without progress, not a whole message's time: a reader taking 200 kB/s needs
    over 3 s for the rig's 650 kB hello, more than client_timeout here, and must get all of it."""
    daemon = make_daemon(rig="streamer-face", client_timeout=1.0)
    host, port = daemon.ws.rsplit(":", 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8192)
    received = 0
    try:
        sock.connect((host, int(port)))
        sock.sendall((f"GET /stream HTTP/1.1\r\nHost: {daemon.ws}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                      "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        sock.settimeout(5)
        started = time.monotonic()
        while received < 700_000:                 # the hello and the first basis messages
            chunk = sock.recv(4096)
            assert chunk, f"closed after {received} bytes, {time.monotonic() - started:.1f} s"
            received += len(chunk)
            time.sleep(0.02)                      # about 200 kB/s
        took = time.monotonic() - started
        status = daemon.status()
    finally:
        sock.close()
        daemon.stop()
    assert took > 2.0, took                       # slower than client_timeout per message: the case at hand
    assert "stalled_client" not in status["rejected"], status["rejected"]


def test_a_dozen_stalled_pages_do_not_hold_back_the_next_pages_face():
    """A page that takes nothing gives its bulk sender's place to the next after WATCH_S (its message waits in
    its own buffer): twelve stalled pages once made an honest page wait for six times client_timeout."""
    daemon = make_daemon(rig="streamer-face", client_timeout=60.0)
    reader = None
    try:
        with stalled_clients(daemon.ws, 12):
            time.sleep(0.5)
            reader, waited = load_a_page(daemon.ws, 30)
    finally:
        if reader is not None:
            reader.close()
        daemon.stop()
    assert waited < 10, waited                    # 12 x 0.25 s of places given up, at most, on a loaded machine


def test_a_request_with_a_header_given_twice_is_refused_and_counted():
    """Two Host (or Origin) headers made the server raise, answer 500 and log a traceback per request."""
    daemon = make_daemon()
    host, port = daemon.ws.rsplit(":", 1)
    answers = []
    try:
        for headers in (f"Host: {daemon.ws}\r\nHost: evil.example\r\n",
                        f"Host: {daemon.ws}\r\nOrigin: http://{daemon.ws}\r\nOrigin: http://evil.example\r\n"):
            with socket.create_connection((host, int(port)), timeout=5) as sock:
                sock.sendall(f"GET /status HTTP/1.1\r\n{headers}\r\n".encode())
                answers.append(sock.recv(200).split(b"\r\n")[0])
        status = daemon.status()
    finally:
        daemon.stop()
    assert answers == [b"HTTP/1.1 400 Bad Request"] * 2
    assert status["rejected"].get("bad_request") == 2


def test_a_flood_of_status_requests_shares_documents_each_made_after_its_request(monkeypatch):
    """Every /status document is made on the frame path: 900 requests a second made frames 70 ms late. Requests
    that come together now share one, one is made at most every STATUS_GAP_S, and each is made after its request
    came in (so a test, or a tool, that reads /status after an event sees it)."""
    import threading as _threading

    from streamer.web import server

    files = live_files()
    collector = UdpCollector()
    daemon = make_daemon(collector)
    made = []
    real = daemon.daemon.session.status

    def counted(*args, **kwargs):
        made.append(time.monotonic())
        return real(*args, **kwargs)

    monkeypatch.setattr(daemon.daemon.session, "status", counted)
    data = files["excerpt"].reorder(files["calibration_obj"].markers).frames
    stop = _threading.Event()
    answered = []

    def flood():
        while not stop.is_set():
            answered.append(daemon.status()["frames_in"])

    threads = [_threading.Thread(target=flood) for _ in range(8)]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        started = time.monotonic()
        for thread in threads:
            thread.start()
        for n in range(60):
            tx.sendto(frame_datagram(n, n / 60, data[n]), daemon.osc_in)
            time.sleep(1 / 60)
        wait_for(lambda: len(collector.frames()) == 60, 10, what="every frame")
        fresh = daemon.status()                      # asked after the last frame went out, amid the flood
        stop.set()
        for thread in threads:
            thread.join(10)
        elapsed = time.monotonic() - started
    finally:
        tx.close()
        daemon.stop()
        collector.close()
    assert fresh["frames_in"] == fresh["frames_out"] == 60
    assert len(answered) > 2 * len(made)             # documents shared
    assert len(made) <= elapsed / server.STATUS_GAP_S + 3, (len(made), elapsed)


def test_pages_whose_hand_over_timed_out_do_not_keep_their_places(monkeypatch):
    """A page's connection is handed to the frame path's loop; when that took longer than MAIN_TIMEOUT_S, the
    page was dropped but the client the loop opened later stayed, holding a place for good (max_clients of them
    and no page could connect). Here the loop is held up on purpose; afterwards a page connects as usual."""
    from websockets.exceptions import ConnectionClosed

    monkeypatch.setattr("streamer.web.server.MAIN_TIMEOUT_S", 0.5)
    daemon = make_daemon(max_clients=2)
    early = []
    reader = None
    try:
        daemon.loop.call_soon_threadsafe(time.sleep, 2.0)            # the frame path's loop busy for 2 s
        for _ in range(2):
            with connect(f"ws://{daemon.ws}/stream", open_timeout=5) as page:
                try:
                    page.recv(timeout=5)
                except (ConnectionClosed, TimeoutError) as exc:
                    early.append(type(exc).__name__)
        time.sleep(2.5)                                              # the loop free again
        reader = Reader(f"ws://{daemon.ws}/stream")
        wait_for(lambda: reader.of_type("hello"), 10, what="a page's hello after the stall")
        status = daemon.status()
    finally:
        if reader is not None:
            reader.close()
        daemon.stop()
    assert early == ["ConnectionClosedError"] * 2, early                  # told to come back
    assert status["clients"] == 1 and "too_many_clients" not in status["rejected"], status


def test_only_get_is_served():
    """HEAD and OPTIONS were answered with the whole body (a HEAD response has none)."""
    daemon = make_daemon()
    host, port = daemon.ws.rsplit(":", 1)
    answers = []
    try:
        for method in ("HEAD", "OPTIONS", "POST"):
            with socket.create_connection((host, int(port)), timeout=5) as sock:
                sock.sendall(f"{method} /preview.js HTTP/1.1\r\nHost: {daemon.ws}\r\n\r\n".encode())
                answers.append(sock.recv(4096))
    finally:
        daemon.stop()
    for answer in answers:
        head, _, body = answer.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 405") and b"Allow: GET" in head and len(body) < 20, answer[:200]


def test_stopping_with_a_slow_page_still_loading_logs_no_errors(caplog):
    """A page that was still taking its face when the daemon stopped left its sends and reader to the loop's
    shutdown, which logged "aclose(): asynchronous generator is already running" for each."""
    import logging
    import threading

    caplog.set_level(logging.WARNING)
    daemon = make_daemon(rig="streamer-face")
    host, port = daemon.ws.rsplit(":", 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8192)
    sock.connect((host, int(port)))
    sock.sendall((f"GET /stream HTTP/1.1\r\nHost: {daemon.ws}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    reading = threading.Event()
    reading.set()

    def slowly():
        while reading.is_set():
            try:
                if not sock.recv(4096):
                    return
            except OSError:
                return
            time.sleep(0.05)

    reader = threading.Thread(target=slowly, daemon=True)
    reader.start()
    try:
        time.sleep(1.5)                        # its face's messages under way, far from all taken
    finally:
        daemon.stop()
        reading.clear()
        sock.close()
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors == [], [r.getMessage() for r in errors]
