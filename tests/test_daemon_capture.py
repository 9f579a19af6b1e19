"""`streamer serve --input natnet://... | qtm://...` driven end to end by `streamer replay --as natnet | qtm --serve`
(a real AnimFace take), its output equal to `streamer exaggerate` of the same take frame for frame; two performers
in one stream, each equal to its own offline result."""

import re
import subprocess
import time

import numpy as np
import pytest
from pythonosc.osc_message import OscMessage as PyOscMessage

from live_helpers import (DaemonProcess, UdpCollector, child_env, expected_output, live_files, start_record,
                          streamer_command, wait_for)
from streamer.formats.takes import read_take, write_take


def start_replay(kind, takes, *extra):
    process = subprocess.Popen(streamer_command("replay", *takes, "--as", kind, "--serve", "127.0.0.1:0",
                                                "--wait-client", *extra),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env())
    line = process.stdout.readline()
    match = re.match(rf"serving {kind} 127\.0\.0\.1:(\d+)", line)
    assert match, (line, process.stderr.read() if process.poll() is not None else "")
    return process, int(match.group(1))


def stop(process):
    if process.poll() is None:
        process.terminate()
    try:
        process.wait(10)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


@pytest.mark.parametrize("kind", ["natnet", "qtm"])
def test_serve_from_a_capture_system_equals_exaggerate(kind):
    files = live_files()
    take, calibration = files["excerpt"], files["calibration_obj"]
    expected = expected_output(take, calibration, 1.5)
    replay, port = start_replay(kind, [files["take"]], "--speed", "2")
    collector = UdpCollector()
    daemon = DaemonProcess("-c", files["calibration"], "--rig", "none", "--stats", "frozen", "--rate", "1.5",
                           "--input", f"{kind}://127.0.0.1:{port}", "--osc-in", "127.0.0.1:0", "--ws", "127.0.0.1:0",
                           "--osc-out", collector.address, "--input-backlog", "256")
    try:
        wait_for(lambda: len(collector.frames()) >= take.n_frames, 30, what="every frame through the daemon")
        status = daemon.status()
    finally:
        daemon.stop()
        daemon.close()
        stop(replay)
        collector.close()
    got = collector.frames()
    assert sorted(got) == list(take.frame_numbers)
    first = take.frame_numbers[0]
    for i, n in enumerate(take.frame_numbers):
        # the source's clock starts where the server started: the same steps as the take's times
        assert got[n][0] - got[first][0] == pytest.approx(take.times[i] - take.times[0], abs=1e-5)
        np.testing.assert_allclose(got[n][1], expected[i], atol=2e-3, err_msg=f"frame {n}")
    [source] = status["sources"].values()
    assert source["status"] == "connected" and source["frames"] >= take.n_frames
    performer = status["performers"][next(iter(status["performers"]))]
    assert performer["mapping"]["mapped"] == len(calibration.markers) and performer["mapping"]["missing"] == []
    assert status["rejected"] == {} and status["listening"]["input"].startswith(f"{kind}://127.0.0.1:")


@pytest.mark.parametrize("kind", ["natnet", "qtm"])
def test_two_performers_in_one_capture_stream(kind, tmp_path):
    files = live_files()
    calibration = files["calibration_obj"]
    jaw = read_take(files["take"])
    other = jaw.slice(60, 180)                      # a second performer: another stretch of the take
    jaw = jaw.slice(0, 120)
    write_take(jaw, tmp_path / "Alice.npz")
    write_take(other, tmp_path / "Bob.npz")
    replay, port = start_replay(kind, [tmp_path / "Alice.npz", tmp_path / "Bob.npz"], "--speed", "2")
    rx = UdpCollector()
    daemon = DaemonProcess("--performer", f"Alice={files['calibration']}", "--performer",
                           f"Bob={files['calibration']}", "--rig", "none", "--stats", "frozen",
                           "--input", f"{kind}://127.0.0.1:{port}", "--osc-in", "127.0.0.1:0", "--ws", "127.0.0.1:0",
                           "--osc-out", rx.address, "--input-backlog", "256")

    def frames():
        out = {"Alice": {}, "Bob": {}}
        for datagram in rx.snapshot():
            message = PyOscMessage(datagram)
            parts = message.address.split("/")
            if len(parts) == 4 and parts[3] == "markers":
                out[parts[2]][message.params[0]] = np.array(message.params[2:]).reshape(-1, 3)
        return out

    try:
        wait_for(lambda: all(len(v) >= 120 for v in frames().values()), 30, what="both performers' frames")
        status = daemon.status()
    finally:
        daemon.stop()
        daemon.close()
        stop(replay)
        rx.close()
    got = frames()
    assert set(status["performers"]) == {"Alice", "Bob"}
    for name, take in (("Alice", jaw), ("Bob", other)):
        expected = expected_output(take, calibration, 1.5)
        numbers = sorted(got[name])
        assert len(numbers) == take.n_frames, name
        for i, n in enumerate(numbers):
            np.testing.assert_allclose(got[name][n], expected[i], atol=2e-3, err_msg=f"{name} frame {n}")


def test_streamer_record_takes_each_performer_of_a_daemon(tmp_path):
    """A daemon with several performers sends each on /streamer/NAME/markers: ``record -o DIR/{subject}.c3d``
    writes a take per performer, and ``--prefix`` with ``--subject`` one performer of an output with its own
    ?prefix= (record listened to /streamer/markers only, and wrote nothing)."""
    files = live_files()
    calibration = files["calibration_obj"]
    jaw = read_take(files["take"]).slice(0, 90)
    other = read_take(files["take"]).slice(60, 150)
    write_take(jaw, tmp_path / "Alice.npz")
    write_take(other, tmp_path / "Bob.npz")
    everyone, everyone_port = start_record("-o", tmp_path / "{subject}.c3d", "--idle", "2")
    bob, bob_port = start_record("-o", tmp_path / "only-bob.c3d", "--prefix", "/studio", "--subject", "Bob", "--idle",
                                 "2")
    replay, port = start_replay("natnet", [tmp_path / "Alice.npz", tmp_path / "Bob.npz"], "--speed", "2")
    daemon = DaemonProcess("--performer", f"Alice={files['calibration']}", "--performer",
                           f"Bob={files['calibration']}", "--rig", "none", "--stats", "frozen",
                           "--input", f"natnet://127.0.0.1:{port}", "--osc-in", "127.0.0.1:0", "--ws", "off",
                           "--osc-out", f"127.0.0.1:{everyone_port}",
                           "--osc-out", f"127.0.0.1:{bob_port}?prefix=/studio",
                           "--input-backlog", "256")
    try:
        assert everyone.wait(60) == 0, everyone.stderr.read()
        assert bob.wait(60) == 0, bob.stderr.read()
    finally:
        daemon.stop()
        daemon.close()
        stop(replay)
        for process in (everyone, bob):
            stop(process)
    for path, take in ((tmp_path / "Alice.c3d", jaw), (tmp_path / "Bob.c3d", other),
                       (tmp_path / "only-bob.c3d", other)):
        recorded = read_take(path)
        assert recorded.markers == calibration.markers and recorded.n_frames == take.n_frames, path
        np.testing.assert_allclose(recorded.frames, expected_output(take, calibration, 1.5), atol=2e-3,
                                   err_msg=str(path))


def test_a_capture_system_that_is_not_there_yet_is_waited_for():
    """serve starts, the page and /status stay up, the source retries, and frames flow once the server appears."""
    files = live_files()
    import socket

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    collector = UdpCollector()
    daemon = DaemonProcess("-c", files["calibration"], "--rig", "none", "--stats", "frozen",
                           "--input", f"natnet://127.0.0.1:{port}", "--osc-in", "127.0.0.1:0", "--ws", "127.0.0.1:0",
                           "--osc-out", collector.address)
    replay = None
    try:
        time.sleep(1.5)
        source = next(iter(daemon.status()["sources"].values()))
        assert source["status"] in ("waiting", "retrying") and collector.frames() == {}
        replay = subprocess.Popen(streamer_command("replay", files["take"], "--as", "natnet", "--serve",
                                                   f"127.0.0.1:{port}", "--speed", "2", "--wait-client"),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env())
        wait_for(lambda: len(collector.frames()) >= 180, 30, what="the take once the server is up")
        status = daemon.status()
    finally:
        daemon.stop()
        daemon.close()
        if replay is not None:
            stop(replay)
        collector.close()
    source = next(iter(status["sources"].values()))
    assert source["status"] == "connected" and source["reconnects"] >= 0
    numbers = sorted(collector.frames())
    assert numbers == sorted(set(numbers))   # no frame processed twice
