"""Bad input and unlucky outputs at a running daemon through real sockets: the pump's share (every kind of bad input
is sent at the session itself, without sockets, in tests/live/test_session.py)."""

import json
import logging
import socket
import time

import numpy as np

import pytest

from live_helpers import Reader, ThreadDaemon, UdpCollector, frame_datagram, live_files, stalled_client, wait_for
from streamer.core.frames import MarkerFrame
from streamer.core.pipeline import Pipeline
from streamer.daemon import DaemonConfig
from streamer.formats.osc import encode_message


def test_bad_inputs_at_a_running_daemon_through_real_sockets(caplog):
    """The pump's share of the bad inputs (every kind is in tests/live/test_session.py, without sockets): junk
    between good frames, a renderer that vanishes, a client that stalls; every good frame comes out right."""
    files = live_files()
    calibration = files["calibration_obj"]
    data = files["excerpt"].reorder(calibration.markers).frames
    good = UdpCollector()
    vanishing = UdpCollector()
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    gone = "127.0.0.1:%d" % probe.getsockname()[1]
    probe.close()  # a renderer that was never there (closed port)
    config = DaemonConfig(calibration=files["calibration"], rig="none", stats="frozen", osc_in="127.0.0.1:0",
                          ws="127.0.0.1:0", osc_out=(good.address, vanishing.address, gone), input_backlog=64,
                          status_interval=60.0, log_interval=60.0)
    caplog.set_level(logging.INFO, logger="streamer.daemon")
    daemon = ThreadDaemon(config)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stalled = stalled_client(daemon.ws)  # a client that connects and never reads, all along
    junk = [b"\x00garbage\xff", frame_datagram(999_999, 0.0, data[0])[:-7],
            encode_message("/mocap/frame", "i", [3]), encode_message("/streamer/rate", "s", ["fast"])]
    try:
        for n in range(20):
            tx.sendto(frame_datagram(n, n / 60, data[n]), daemon.osc_in)
            time.sleep(0.003)
        wait_for(lambda: len(good.frames()) == 20, 10, what="the first 20 frames")
        vanishing.close()  # a renderer vanishes while the stream goes on
        for n in range(20, 180):  # ~3 kB frames for the stalled client: far more than its buffers hold
            if n % 4 == 0:
                tx.sendto(junk[n // 4 % len(junk)], daemon.osc_in)
            tx.sendto(frame_datagram(n, n / 60, data[n]), daemon.osc_in)
            time.sleep(0.003)
        wait_for(lambda: len(good.frames()) == 180, 10, what="every good frame")
        status = daemon.status()
    finally:
        tx.close()
        stalled.close()
        daemon.stop()
        good.close()
    out = good.frames()
    assert sorted(out) == list(range(180))
    assert status["rejected"] == {"malformed": 20, "bad_types": 20}
    reference = Pipeline(calibration, rate=1.5, stats="frozen")
    for n in range(180):
        expected = reference.push(MarkerFrame(n, n / 60, data[n])).exaggerated.astype(np.float32)
        np.testing.assert_allclose(out[n][1], expected, atol=1e-4, err_msg=f"frame {n}")
    errors = {o["name"]: o["errors"] for o in status["outputs"]}
    assert errors[f"osc {config.osc_out[0]}"] == 0 and errors[f"osc {gone}"] > 0   # counted, not fatal
    dropped = status["dropped"]
    assert len(dropped) == 1 and list(dropped.values())[0] > 0  # the stalled client lost frames, nobody else


def test_frames_from_outside_allow_from_are_refused_at_the_socket():
    files = live_files()
    collector = UdpCollector()
    daemon = ThreadDaemon(DaemonConfig(calibration=files["calibration"], rig="none", stats="frozen",
                                       osc_in="127.0.0.1:0", ws="127.0.0.1:0", osc_out=(collector.address,),
                                       allow_from=("10.9.0.0/16",), status_interval=60.0))
    data = files["excerpt"].reorder(files["calibration_obj"].markers).frames
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for n in range(5):
            tx.sendto(frame_datagram(n, n / 60, data[n]), daemon.osc_in)
        wait_for(lambda: daemon.status()["rejected"].get("forbidden_sender") == 5, 10, what="the refusals")
    finally:
        tx.close()
        daemon.stop()
        collector.close()
    assert collector.frames() == {}


def test_more_websocket_clients_than_the_limit_are_refused():
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    files = live_files()
    daemon = ThreadDaemon(DaemonConfig(calibration=files["calibration"], rig="none", osc_in="127.0.0.1:0",
                                       ws="127.0.0.1:0", max_clients=2, status_interval=60.0))
    try:
        first, second = Reader(f"ws://{daemon.ws}/stream"), Reader(f"ws://{daemon.ws}/stream")
        wait_for(lambda: first.of_type("hello") and second.of_type("hello"), 10, what="two hellos")
        with pytest.raises(InvalidStatus) as refused:
            connect(f"ws://{daemon.ws}/stream", open_timeout=10)
        assert refused.value.response.status_code == 503
        first.close()
        wait_for(lambda: daemon.status()["clients"] == 1, 10, what="the first client to leave")
        third = Reader(f"ws://{daemon.ws}/stream")
        wait_for(lambda: third.of_type("hello"), 10, what="a hello for the next client")
        third.close()
        second.close()
    finally:
        daemon.stop()


def test_listening_beyond_loopback_generates_a_control_token():
    files = live_files()
    daemon = ThreadDaemon(DaemonConfig(calibration=files["calibration"], rig="none", osc_in="127.0.0.1:0",
                                       ws="0.0.0.0:0", status_interval=60.0))
    try:
        token = daemon.listening["control_token"]
        port = daemon.ws.rsplit(":", 1)[1]
        page = f"http://127.0.0.1:{port}"
        without = Reader(f"ws://127.0.0.1:{port}/stream", origin=page)
        with_token = Reader(f"ws://127.0.0.1:{port}/stream?token={token}", origin=page)
        wait_for(lambda: without.of_type("hello") and with_token.of_type("hello"), 10, what="the hellos")
        assert without.of_type("hello")[0]["control"] is False and with_token.of_type("hello")[0]["control"] is True
        status_text = json.dumps(daemon.status())
        assert token not in status_text and daemon.status()["listening"]["control"] == "token required"
        without.close()
        with_token.close()
    finally:
        daemon.stop()
    assert len(token) >= 16


def test_a_recorder_on_a_full_disk_stops_itself_and_the_stream_goes_on(tmp_path, caplog):
    """A sink that raises (the recorder's spool on a full disk: /dev/full) must not cost the other outputs, the
    muscle solve, the WebSocket clients or the rest of the read batch anything."""
    files = live_files()
    calibration = files["calibration_obj"]
    data = files["excerpt"].reorder(calibration.markers).frames
    collector = UdpCollector()
    caplog.set_level(logging.INFO, logger="streamer.daemon")
    daemon = ThreadDaemon(DaemonConfig(calibration=files["calibration"], rig="streamer-face", stats="frozen",
                                       osc_in="127.0.0.1:0", ws="127.0.0.1:0", osc_out=(collector.address,),
                                       record=tmp_path / "rec.npz", input_backlog=256, client_queue=128,
                                       status_interval=60.0, log_interval=60.0))
    [(output, recorder)] = daemon.daemon.recorders.items()
    spool = recorder._spool
    recorder._spool = open("/dev/full", "wb", buffering=0)  # every write fails with ENOSPC, as on a full disk
    spool.close()
    page = Reader(f"ws://{daemon.ws}/stream", origin=f"http://{daemon.ws}")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n_frames = 40
    try:
        wait_for(lambda: page.of_type("hello"), 10, what="the hello")
        for n in range(n_frames):  # back to back: most arrive in one read batch
            tx.sendto(frame_datagram(n, n / 60, data[n]), daemon.osc_in)
        wait_for(lambda: len(collector.frames("muscles")) == n_frames, 20, what="every frame's muscles")
        wait_for(lambda: len(page.of_type("frame")) == n_frames, 10, what="every frame at the page")
        page.connection.send(json.dumps({"type": "set_output", "name": output.name, "enabled": True}))
        wait_for(lambda: page.of_type("error"), 10, what="the refusal to turn the failed recorder on")
        status = daemon.status()
    finally:
        tx.close()
        page.close()
        daemon.stop()
        collector.close()
    assert sorted(collector.frames()) == sorted(collector.frames("muscles")) == list(range(n_frames))
    assert status["frames_out"] == n_frames and status["rejected"] == {"bad_control": 1}
    assert status["output_errors"] == {output.name: 1}  # it failed once, then disabled itself
    [stats] = [o for o in status["outputs"] if o["name"] == output.name]
    assert stats["enabled"] is False and "No space left" in stats["failed"]
    assert "cannot be turned on" in page.of_type("error")[0]["problem"]
    errors = [r.getMessage() for r in caplog.records if r.getMessage().startswith("output_error")]
    assert len(errors) == 1 and "disabled" in errors[0], errors
    # and the values are the pipeline's, as if no output had failed
    reference = Pipeline(calibration, rate=1.5, stats="frozen")
    out = collector.frames()
    for n in range(n_frames):
        expected = reference.push(MarkerFrame(n, n / 60, data[n])).exaggerated.astype(np.float32)
        np.testing.assert_allclose(out[n][1], expected, atol=1e-4, err_msg=f"frame {n}")


def test_an_engine_whose_name_resolves_only_later_gets_the_stream_once_it_does(monkeypatch):
    """An output whose machine is not up yet (its name unknown to the resolver) once stopped the daemon at start.
    Now the daemon starts, the other outputs get every frame, /status says why that one cannot send, and once the
    name resolves (here the resolver's answer is switched on mid-stream) the frames reach it."""
    files = live_files()
    calibration = files["calibration_obj"]
    data = files["excerpt"].reorder(calibration.markers).frames
    good, late = UdpCollector(), UdpCollector()
    good_name, late_port = f"osc {good.address}", int(late.address.rsplit(":", 1)[1])
    real = socket.getaddrinfo
    known = {"up": False}

    def resolver(host, *args, **kwargs):
        if host == "engine-pc.studio":
            if not known["up"]:
                raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
            host = "127.0.0.1"
        return real(host, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", resolver)
    config = DaemonConfig(calibration=files["calibration"], rig="none", stats="frozen", osc_in="127.0.0.1:0",
                          ws="127.0.0.1:0", osc_out=(good.address, f"engine-pc.studio:{late_port}"),
                          status_interval=60.0, log_interval=60.0)
    daemon = ThreadDaemon(config)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for n in range(30):
            tx.sendto(frame_datagram(n, n / 60, data[n]), daemon.osc_in)
            time.sleep(0.01)
        wait_for(lambda: len(good.frames()) == 30, 10, what="the first 30 frames at the good output")
        before = daemon.status()
        known["up"] = True
        n = 30
        deadline = time.monotonic() + 15
        while not late.frames() and time.monotonic() < deadline:   # the retry comes within RETRY_S
            tx.sendto(frame_datagram(n, n / 60, data[n % len(data)]), daemon.osc_in)
            n += 1
            time.sleep(0.02)
        wait_for(lambda: len(good.frames()) == n, 10, what="every frame at the good output")
        after = daemon.status()
    finally:
        tx.close()
        daemon.stop()
        good.close()
        late.close()
    outputs = {o["name"]: o for o in before["outputs"]}
    late_name = f"osc engine-pc.studio:{late_port}"
    assert "cannot send to engine-pc.studio" in outputs[late_name]["problem"]
    assert outputs[late_name]["errors"] > 0 and outputs[good_name]["problem"] is None
    assert sorted(good.frames()) == list(range(n))
    got = sorted(late.frames())
    assert got and got[-1] == n - 1 and got == list(range(got[0], n))   # every frame since it resolved
    assert {o["name"]: o for o in after["outputs"]}[late_name]["problem"] is None


def test_a_name_lookup_that_hangs_does_not_hold_the_daemon_at_stop(monkeypatch):
    """An output's name is looked up again every 2 s in a thread; a lookup that hangs (a resolver that does not
    answer) once held the daemon's stop until it ended, and a `serve --workers` front then killed its workers."""
    files = live_files()
    real = socket.getaddrinfo
    calls = []

    def resolver(host, *args, **kwargs):
        if host == "engine-pc.studio":
            calls.append(time.monotonic())
            if len(calls) > 1:
                time.sleep(8.0)                       # the retry's lookup hangs
            raise socket.gaierror(socket.EAI_AGAIN, "Temporary failure in name resolution")
        return real(host, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", resolver)
    daemon = ThreadDaemon(DaemonConfig(calibration=files["calibration"], rig="none", osc_in="127.0.0.1:0",
                                       ws=None, osc_out=("engine-pc.studio:9001",), status_interval=60.0))
    try:
        wait_for(lambda: len(calls) >= 2, 10, what="the retry's lookup under way")
    finally:
        started = time.monotonic()
        daemon.stop()
        took = time.monotonic() - started
    assert took < 3.0, took
