"""Several performers in one daemon, configured in TOML: each its own pipeline, OSC prefix, page and status."""

import socket
import time

import numpy as np
from pythonosc.osc_message import OscMessage as PyOscMessage

from live_helpers import Reader, ThreadDaemon, live_files, wait_for
from streamer.core.frames import MarkerFrame
from streamer.core.pipeline import Pipeline
from streamer.formats.osc import encode_message
from streamer.live.config import load_config, make_config


def test_two_performers_from_a_config_file(tmp_path):
    files = live_files()
    calibration = files["calibration_obj"]
    data = files["excerpt"].reorder(calibration.markers).frames
    k = len(calibration.markers)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5)
    config_file = tmp_path / "stage.toml"
    config_file.write_text(f'''
rig = "none"
stats = "frozen"
osc_in = "127.0.0.1:0"
ws = "127.0.0.1:0"
osc_out = ["127.0.0.1:{rx.getsockname()[1]}"]
status_interval = 60.0

[performers.alice]
calibration = "{files["calibration"]}"
rate = 1.5

[performers.bob]
calibration = "{files["calibration"]}"
subject = "Bob_Face"
rate = 1.0
''')
    config = make_config(load_config(config_file), {})
    assert [p.name for p in config.performers] == ["alice", "bob"] and config.performers[1].subject == "Bob_Face"
    daemon = ThreadDaemon(config)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got = {"alice": {}, "bob": {}}
    page = Reader(f"ws://{daemon.ws}/stream?performer=bob")
    try:
        wait_for(lambda: page.of_type("hello"), 10, what="bob's hello")
        for n in range(30):
            for name, shift in (("alice", 0), ("bob", 60)):
                values = [float(v) for v in data[n + shift].reshape(-1)]
                tx.sendto(encode_message(f"/mocap/{name}/frame", "id" + "f" * 3 * k, [n, n / 60, *values]),
                          daemon.osc_in)
            time.sleep(0.004)
        deadline = time.monotonic() + 10
        while (len(got["alice"]) < 30 or len(got["bob"]) < 30) and time.monotonic() < deadline:
            try:
                message = PyOscMessage(rx.recv(65536))
            except (socket.timeout, ValueError):
                continue
            parts = message.address.split("/")
            if len(parts) == 4 and parts[3] == "markers":
                got[parts[2]][message.params[0]] = np.array(message.params[2:]).reshape(-1, 3)
        wait_for(lambda: len(page.of_type("frame")) >= 30, 10, what="bob's frames at his page")
        status = daemon.status()
    finally:
        tx.close()
        rx.close()
        page.close()
        daemon.stop()
    hello = page.of_type("hello")[0]
    assert hello["performer"] == "bob" and hello["performers"] == ["alice", "bob"] and hello["state"]["rate"] == 1.0
    assert {f["performer"] for f in page.of_type("frame")} == {"bob"}
    assert set(status["performers"]) == {"alice", "bob"}
    assert status["performers"]["bob"]["subject"] == "Bob_Face"
    for name, shift, rate in (("alice", 0, 1.5), ("bob", 60, 1.0)):
        reference = Pipeline(calibration, rate=rate, stats="frozen")
        assert sorted(got[name]) == list(range(30)), name
        for n in range(30):
            expected = reference.push(MarkerFrame(n, n / 60, data[n + shift])).exaggerated.astype(np.float32)
            np.testing.assert_allclose(got[name][n], expected, atol=1e-4, err_msg=f"{name} frame {n}")
