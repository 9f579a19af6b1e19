"""serve --workers N: the performers split among worker processes the daemon starts itself. Real UDP sockets, the
real CLI as a child process, python-osc as the receiver: each performer's stream through the workers equals
`streamer exaggerate` of its frames; what no worker takes is refused once, in the front; /status merges every
worker; /stream is relayed to the performer's worker; a worker that dies is restarted; nothing is left running."""

import json
import os
import signal
import socket
import time

import numpy as np
import pytest
from pythonosc.osc_message import OscMessage as PyOscMessage

from live_helpers import DaemonProcess, Reader, UdpCollector, expected_output, live_files, wait_for
from streamer.formats.osc import encode_message
from streamer.formats.takes import read_take, write_take
from test_daemon_capture import start_replay, stop

NAMES = ("alice", "bob", "carol")


def by_performer(datagrams, kind="markers"):
    out = {}
    for datagram in datagrams:
        message = PyOscMessage(datagram)
        parts = message.address.split("/")
        if len(parts) == 4 and parts[3] == kind:
            out.setdefault(parts[2], {})[message.params[0]] = np.array(message.params[2:]).reshape(-1, 3)
    return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by its parent) is not running either.
    with open(f"/proc/{pid}/stat") as stat:
        return stat.read().rsplit(")", 1)[1].split()[0] != "Z"


def start(collector, *extra):
    files = live_files()
    performers = [a for name in NAMES for a in ("--performer", f"{name}={files['calibration']}")]
    return DaemonProcess(*performers, "--workers", "2", "--rig", "none", "--stats", "frozen", "--osc-in",
                         "127.0.0.1:0", "--ws", "127.0.0.1:0", "--osc-out", collector.address,
                         "--status-interval", "60", *extra)


def send_frames(daemon, data, k, frames, shifts, tx):
    host, port = daemon.osc_in.rsplit(":", 1)
    for n in frames:
        for name in NAMES:  # every performer of a tick at once, as a capture system delivers them
            values = [float(v) for v in data[n + shifts[name]].reshape(-1)]
            tx.sendto(encode_message(f"/mocap/{name}/frame", "id" + "f" * 3 * k, [n, n / 60, *values]),
                      (host, int(port)))
        time.sleep(0.004)


def test_three_performers_on_two_workers_each_equal_exaggerate_and_one_status():
    files = live_files()
    calibration = files["calibration_obj"]
    data = files["excerpt"].reorder(calibration.markers).frames
    k = len(calibration.markers)
    shifts = {"alice": 0, "bob": 60, "carol": 120}
    collector = UdpCollector()
    destination = collector.address
    daemon = start(collector)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    host, port = daemon.osc_in.rsplit(":", 1)
    target = (host, int(port))
    page = None
    try:
        status = daemon.status()
        assert [w["performers"] for w in status["workers"]] == [["alice", "carol"], ["bob"]]
        assert all(w["state"] == "running" and w["answered"] for w in status["workers"])
        # A rate for bob alone, through the front to his worker; then bad input the front refuses itself.
        tx.sendto(encode_message("/streamer/bob/rate", "f", [1.0]), target)
        tx.sendto(encode_message("/mocap/dave/frame", "idfff", [0, 0.0, 1.0, 2.0, 3.0]), target)
        tx.sendto(b"not osc at all", target)
        tx.sendto(encode_message("/streamer/rate", "f", [99.0]), target)
        tx.sendto(b"/mocap/carol/frame\x00\x00,i\x00\x00", target)  # carol's, malformed: refused by her worker
        page = Reader(f"ws://{daemon.ws}/stream?performer=bob", origin=f"http://{daemon.ws}")  # the daemon's page
        watcher = Reader(f"ws://{daemon.ws}/stream?performer=alice")  # a tool without the origin: may only read
        wait_for(lambda: page.of_type("hello") and watcher.of_type("hello"), 20, what="the hellos through the relay")
        time.sleep(0.3)
        send_frames(daemon, data, k, range(30), shifts, tx)
        wait_for(lambda: all(len(by_performer(collector.snapshot()).get(n, {})) >= 30 for n in NAMES), 20,
                 what="every performer's 30 frames")
        wait_for(lambda: len(page.of_type("frame")) >= 30, 20, what="bob's frames at his page")
        page.connection.send('{"type": "set_rate", "value": 1.25}')
        watcher.connection.send('{"type": "set_rate", "value": 2.0}')
        wait_for(lambda: page.of_type("ack"), 10, what="the ack of a control sent through the relay")
        wait_for(lambda: watcher.of_type("error"), 10, what="the read-only client's refusal")
        status = daemon.status()
    finally:
        tx.close()
        if page is not None:
            page.close()
            watcher.close()
        code, seconds = daemon.stop()
        daemon.close()
        collector.close()
    got = by_performer(collector.snapshot())
    for name in NAMES:
        # `streamer exaggerate` of the 30 frames this performer was sent (bob at his own rate).
        expected = expected_output(files["excerpt"].slice(shifts[name], shifts[name] + 30), calibration,
                                   1.0 if name == "bob" else 1.5)
        assert sorted(got[name]) == list(range(30)), name
        for n in range(30):
            np.testing.assert_allclose(got[name][n], expected[n], atol=1e-4, err_msg=f"{name} frame {n}")
    assert page.of_type("hello")[0]["performer"] == "bob" and page.of_type("hello")[0]["control"] is True
    assert page.of_type("hello")[0]["performers"] == list(NAMES)  # the page can pick any, whichever worker has it
    assert watcher.of_type("hello")[0]["performer"] == "alice" and watcher.of_type("hello")[0]["control"] is False
    assert watcher.of_type("error")[0]["reason"] == "forbidden"
    assert {f["performer"] for f in page.of_type("frame")} == {"bob"}
    assert list(status["performers"]) == list(NAMES)
    assert {n: p["frames_out"] for n, p in status["performers"].items()} == {n: 30 for n in NAMES}
    assert status["performers"]["bob"]["state"]["rate"] == 1.25  # the page's control reached bob's pipeline
    assert status["performers"]["alice"]["state"]["rate"] == 1.5   # the read-only client's did not reach alice's
    assert status["rejected"] == {"unknown_address": 1, "malformed": 2, "bad_control": 1, "ws_forbidden": 1}
    assert status["frames_in"] == 3 * 30 + 1   # dave's frame counted in by the front, as a single daemon counts it
    assert status["frames_out"] == 90 and status["clients"] == 2  # the page and the watcher, one per worker
    [output] = status["outputs"]
    assert output["name"] == f"osc {destination}" and output["errors"] == 0 and output["sent"] >= 90
    assert code == 0 and seconds < 10
    assert not any(alive(w["pid"]) for w in status["workers"]), "a worker outlived the daemon"


def test_a_worker_that_dies_is_restarted_and_its_performers_stream_again():
    files = live_files()
    calibration = files["calibration_obj"]
    data = files["excerpt"].reorder(calibration.markers).frames
    k = len(calibration.markers)
    collector = UdpCollector()
    daemon = start(collector)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    pids = []
    try:
        before = daemon.status()["workers"]
        pids = [w["pid"] for w in before]
        os.kill(pids[1], signal.SIGKILL)  # bob's worker
        time.sleep(0.2)  # it is down for longer than this (a restart waits 0.5 s, then the worker builds its pipeline)
        send_frames(daemon, data, k, range(5), {"alice": 0, "bob": 0, "carol": 0}, tx)
        wait_for(lambda: daemon.status()["rejected"].get("worker_down") == 5, 10, what="bob's frames counted")
        status = wait_for(lambda: (lambda s: s if s["workers"][1]["state"] == "running" and
                                   s["workers"][1]["restarts"] == 1 else None)(daemon.status()), 60,
                          what="bob's worker to be running again")
        assert status["workers"][1]["last_exit"] == -signal.SIGKILL and status["workers"][1]["pid"] != pids[1]
        assert status["workers"][0]["restarts"] == 0 and status["workers"][0]["pid"] == pids[0]
        pids.append(status["workers"][1]["pid"])
        assert status["rejected"] == {"worker_down": 5}  # alice's and carol's frames went on meanwhile
        assert status["performers"]["alice"]["frames_out"] == 5 and status["performers"]["bob"]["frames_out"] == 0
        send_frames(daemon, data, k, range(5, 25), {"alice": 0, "bob": 0, "carol": 0}, tx)
        # The restarted worker's pipeline is new: bob's stream starts afresh (a new run), alice's goes on.
        wait_for(lambda: len(by_performer(collector.snapshot()).get("bob", {})) >= 20, 20,
                 what="bob's frames after the restart")
    finally:
        tx.close()
        daemon.proc.send_signal(signal.SIGKILL)  # the front dies without a word: its workers must notice
        daemon.proc.wait()
        daemon.close()
        collector.close()
    assert "worker 1 (bob) exited with status -9" in daemon_log(daemon)
    wait_for(lambda: not any(alive(pid) for pid in pids), 15, what="the workers to stop after their front died")


def daemon_log(daemon):
    try:
        return daemon.stderr()
    except ValueError:  # closed: read what was kept
        return daemon.kept_stderr


@pytest.fixture(autouse=True)
def keep_stderr(monkeypatch):
    """DaemonProcess.close() closes its log file: keep the text for the assertions after it."""
    original = DaemonProcess.close

    def close(self):
        self.kept_stderr = self.stderr()
        original(self)

    monkeypatch.setattr(DaemonProcess, "close", close)


@pytest.mark.parametrize("kind", ["natnet", "qtm"])
def test_a_capture_stream_through_two_workers_counts_a_stranger_once(kind, tmp_path):
    files = live_files()
    calibration = files["calibration_obj"]
    jaw = read_take(files["take"])
    takes = {"Alice": jaw.slice(0, 120), "Bob": jaw.slice(60, 180), "Stranger": jaw.slice(30, 150)}
    for name, take in takes.items():
        write_take(take, tmp_path / f"{name}.npz")
    replay, port = start_replay(kind, [tmp_path / f"{n}.npz" for n in takes], "--speed", "2")
    rx = UdpCollector()
    daemon = DaemonProcess("--performer", f"Alice={files['calibration']}", "--performer",
                           f"Bob={files['calibration']}", "--workers", "2", "--rig", "none", "--stats", "frozen",
                           "--input", f"{kind}://127.0.0.1:{port}", "--osc-in", "127.0.0.1:0", "--ws", "127.0.0.1:0",
                           "--osc-out", rx.address, "--input-backlog", "256")
    try:
        wait_for(lambda: all(len(by_performer(rx.snapshot()).get(n, {})) >= 120 for n in ("Alice", "Bob")), 40,
                 what="both performers' frames")
        status = daemon.status()
    finally:
        daemon.stop()
        daemon.close()
        stop(replay)
        rx.close()
    got = by_performer(rx.snapshot())
    assert [w["performers"] for w in status["workers"]] == [["Alice"], ["Bob"]]
    for name in ("Alice", "Bob"):
        expected = expected_output(takes[name], calibration, 1.5)
        numbers = sorted(got[name])
        assert len(numbers) == 120, name
        for i, n in enumerate(numbers):
            np.testing.assert_allclose(got[name][n], expected[i], atol=2e-3, err_msg=f"{name} frame {n}")
        assert status["performers"][name]["mapping"]["mapped"] == len(calibration.markers)
    [source] = status["sources"].values()
    assert source["status"] == "connected"
    assert status["frames_in"] >= 120
    if kind == "natnet":  # one stranger subject in every frame: counted once a frame (in the front), not per worker
        assert status["rejected"] == {"unknown_subject": status["frames_in"]}
    else:  # the QTM source asks only for the performers' label prefixes, as a single daemon does
        assert status["rejected"] == {}


def test_each_worker_gets_its_performers_and_the_outputs_that_serve_them():
    from streamer.errors import UsageError
    from streamer.live.config import PerformerConfig, make_config
    from streamer.workers import worker_configs

    calibration = live_files()["calibration"]
    performers = {"performers": tuple(PerformerConfig(n, calibration) for n in NAMES)}
    config = make_config({}, {**performers, "workers": 2, "osc_out": ("127.0.0.1:9001", "127.0.0.1:9002?performer=bob"),
                              "vmc_out": ("127.0.0.1:39539?performer=carol",), "input": "natnet://10.0.0.5",
                              "ws": "0.0.0.0:8765", "allowed_hosts": ("stage.local",)})
    first, second = worker_configs(config, 2)
    assert [p.name for p in first.performers] == ["alice", "carol"] and [p.name for p in second.performers] == ["bob"]
    assert first.osc_out == ("127.0.0.1:9001",) and second.osc_out == ("127.0.0.1:9001", "127.0.0.1:9002?performer=bob")
    assert first.vmc_out == ("127.0.0.1:39539?performer=carol",) and second.vmc_out == ()
    # The capture source and the user's page are the front's; a worker's page is on loopback for the relay only.
    assert {c.input for c in (first, second)} == {None} and {c.ws for c in (first, second)} == {"127.0.0.1:0"}
    whose = make_config({}, {**performers, "workers": 2, "vmc_out": ("127.0.0.1:39539",)})
    with pytest.raises(UsageError, match="say whose face it drives"):
        worker_configs(whose, 2)


def test_errors_at_start_are_one_line_and_leave_nothing_running(tmp_path):
    import subprocess

    from live_helpers import child_env, streamer_command

    files = live_files()

    def serve(*args):
        return subprocess.run(streamer_command("serve", "--performer", f"a={files['calibration']}", *args,
                                               "--workers", "2", "--osc-in", "127.0.0.1:0", "--ws", "off"),
                              capture_output=True, text=True, env=child_env(), timeout=120)

    before = set(os.listdir("/proc"))
    result = serve("--performer", f"b={tmp_path / 'absent.npz'}")
    assert result.returncode == 1 and "absent.npz" in result.stderr and "[worker" not in result.stderr  # no worker was started
    # A worker that cannot build its share says why, and the front says which worker.
    result = serve("--performer", f"b={files['calibration']}", "--rig", "none", "--vmc-out",
                   "127.0.0.1:9?performer=b")
    assert result.returncode == 2 and "VMC needs muscle channels" in result.stderr
    assert "worker 1 (b) exited with status 2 before it was ready" in result.stderr
    leftovers = [pid for pid in set(os.listdir("/proc")) - before if pid.isdigit() and alive(int(pid))
                 and b"streamer.workers" in open(f"/proc/{pid}/cmdline", "rb").read()]
    assert leftovers == []


def test_a_stalled_page_through_the_relay_loses_its_oldest_frames_and_stops_no_one():
    """The slow-client rule through the front: a client that never reads stalls its relay, the relay stops reading
    the worker, and the worker's queue drops that client's oldest frames; a reading client on the same worker,
    and the OSC outputs, get every frame."""
    from live_helpers import stalled_client

    files = live_files()
    calibration = files["calibration_obj"]
    data = files["excerpt"].reorder(calibration.markers).frames
    k = len(calibration.markers)
    collector = UdpCollector()
    # (--client-timeout: the stalled client stays for the whole test on a busy machine, so its drops are counted)
    daemon = start(collector, "--client-queue", "16", "--client-timeout", "120")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    host, port = daemon.osc_in.rsplit(":", 1)
    stalled = stalled_client(daemon.ws)  # alice's (the first performer), like the reader
    reader = Reader(f"ws://{daemon.ws}/stream?performer=alice")
    n_frames = 540  # ~3 kB each: far more than the stalled client's buffers and queue hold
    try:
        wait_for(lambda: reader.of_type("hello"), 20, what="the hello")
        for n in range(n_frames):
            values = [float(v) for v in data[n % len(data)].reshape(-1)]
            tx.sendto(encode_message("/mocap/alice/frame", "id" + "f" * 3 * k, [n, n / 360, *values]),
                      (host, int(port)))
            time.sleep(1 / 360)
        wait_for(lambda: reader.of_type("frame") and reader.of_type("frame")[-1]["n"] == n_frames - 1, 20,
                 what="the last frame at the reading client")
        status = daemon.status()
    finally:
        tx.close()
        stalled.close()
        reader.close()
        daemon.stop()
        daemon.close()
        collector.close()
    numbers = [f["n"] for f in reader.of_type("frame")]
    drops = sorted(status["dropped"].values())
    # In order, and every frame but those the worker counted as dropped for the reader (a reading test thread on a
    # loaded 2-core machine can fall behind for a moment: the drop-oldest queue's job).
    assert numbers == sorted(set(numbers)) and numbers[-1] == n_frames - 1
    assert n_frames - len(numbers) == drops[0], (len(numbers), drops)
    assert drops[-1] > 100 and drops[-1] > 2 * drops[0]  # the stalled client's, dropped by alice's worker
    assert len(by_performer(collector.snapshot())["alice"]) == n_frames
    assert status["performers"]["alice"]["frames_out"] == n_frames and status["rejected"] == {}


def test_pages_stalled_while_loading_through_the_relay_are_closed_and_the_next_page_loads():
    """Through the front: pages that stop reading during their face's bulk messages stall their relays, which
    stall the worker's sends to them; the front closes such a page and the worker its relay after
    client_timeout, so a page after them loads."""
    from live_helpers import load_a_page, stalled_clients

    collector = UdpCollector()
    daemon = start(collector, "--rig", "streamer-face", "--client-timeout", "1")
    reader = None
    try:
        with stalled_clients(daemon.ws, 2):
            time.sleep(1.0)
            reader, _ = load_a_page(daemon.ws, 30, performer="alice")
            wait_for(lambda: daemon.status()["rejected"].get("stalled_client", 0) >= 2, 20,
                     what="the stalled pages counted")
            time.sleep(2.5)             # a worker that counted them too would have done so by now
            status = daemon.status()
    finally:
        if reader is not None:
            reader.close()
        daemon.stop()
        daemon.close()
        collector.close()
    assert status["clients"] == 1, status["clients"]
    assert status["rejected"]["stalled_client"] == 2      # each page once: by the front, not again by its worker


def test_a_page_that_turns_an_output_off_turns_it_off_on_every_worker():
    """Review 2026-12-25: the page's set_output reached its own worker only, so the output went on carrying the
    other workers' performers (OSC's /streamer/output reached every worker that has the output)."""
    files = live_files()
    calibration = files["calibration_obj"]
    data = files["excerpt"].reorder(calibration.markers).frames
    k = len(calibration.markers)
    shifts = {n: 0 for n in NAMES}
    collector = UdpCollector()
    daemon = start(collector)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    page = None
    try:
        page = Reader(f"ws://{daemon.ws}/stream?performer=alice", origin=f"http://{daemon.ws}")
        wait_for(lambda: page.of_type("hello"), 20, what="hello")
        send_frames(daemon, data, k, range(0, 10), shifts, tx)
        wait_for(lambda: all(len(by_performer(collector.snapshot()).get(n, {})) >= 10 for n in NAMES), 20,
                 what="10 frames of each performer")
        page.connection.send(json.dumps({"type": "set_output", "name": f"osc {collector.address}", "enabled": False}))
        wait_for(lambda: page.of_type("ack") or page.of_type("error"), 10, what="the page's ack")
        assert page.of_type("ack") and not page.of_type("error")
        wait_for(lambda: not any(o["enabled"] for o in daemon.status()["outputs"]), 10, what="every worker's output off")
        before = {n: len(v) for n, v in by_performer(collector.snapshot()).items()}
        send_frames(daemon, data, k, range(10, 40), shifts, tx)
        time.sleep(1.0)
        after = {n: len(v) for n, v in by_performer(collector.snapshot()).items()}
        assert {n: after.get(n, 0) - before.get(n, 0) for n in NAMES} == {n: 0 for n in NAMES}
    finally:
        tx.close()
        if page is not None:
            page.close()
        daemon.stop()
        daemon.close()
        collector.close()
