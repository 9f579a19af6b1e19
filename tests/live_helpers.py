"""Helpers for the live tests: a calibration and a short take from the real AnimFace data, a daemon run as a
subprocess or in a thread of the test process (real sockets on 127.0.0.1 either way), and UDP receivers."""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import re
import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from streamer.sources import OutputAssembler

REPO = Path(__file__).resolve().parents[1]
ANIMFACE = REPO / "tests" / "data" / "animface"
JAW = ANIMFACE / "JawMoCap.c3d"

#: The excerpt the live tests replay: frames [EXCERPT_START, EXCERPT_STOP) of JawMoCap (60 Hz): the jaw opens (by
#: 34 mm) and closes again, partly beyond the frames the calibration saw.
EXCERPT_START, EXCERPT_STOP = 300, 480

_cache: dict = {}


def live_files() -> dict:
    """{"calibration": path, "take": path, "excerpt": Take, "calibration_obj": Calibration} built once per process.

    The calibration is fitted on JawMoCap frames 0:400 (rank 8, 200 sweeps: enough for a stable basis; the live
    tests check transport against ``exaggerate_take`` of the same calibration, not the calibration's quality).
    """
    if "files" not in _cache:
        from streamer.core.calibration import calibrate
        from streamer.formats.calibration import load_calibration, save_calibration
        from streamer.formats.takes import read_take, write_take

        folder = Path(tempfile.mkdtemp(prefix="streamer-live-"))
        atexit.register(shutil.rmtree, folder, True)
        from streamer.rigs import load_rig

        take = read_take(JAW)
        marker_set = load_rig("streamer-face").marker_sets["animface"]  # its regions: brows, mouth, jaw, ...
        # The rig adapted to the performer, as `streamer calibrate` does: the live tests run the daemon's solver
        # and the preview on the adapted rig.
        calibration = calibrate(take.slice(0, 400), components=8, max_iter=200, neutral=(0, 30),
                                regions=dict(zip(marker_set.names, marker_set.regions)),
                                rig=load_rig("streamer-face"))
        save_calibration(calibration, folder / "jaw.npz")
        excerpt = take.slice(EXCERPT_START, EXCERPT_STOP)
        write_take(excerpt, folder / "excerpt.npz")
        _cache["files"] = {"calibration": folder / "jaw.npz", "take": folder / "excerpt.npz", "excerpt": excerpt,
                           "calibration_obj": load_calibration(folder / "jaw.npz"), "folder": folder}
    return _cache["files"]


def streamer_command(*args) -> list[str]:
    return [sys.executable, "-m", "streamer", *map(str, args)]


def child_env() -> dict:
    env = dict(os.environ)
    env["OPENBLAS_NUM_THREADS"] = "1"  # two cores, shared with the test process
    env["PYTHONUNBUFFERED"] = "1"
    return env


class DaemonProcess:
    """``streamer serve ARGS`` as a child process; ``listening`` is what it announced on its first stdout line."""

    def __init__(self, *args, startup_timeout: float = 60.0):
        self.stderr_file = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(streamer_command("serve", *args), stdout=subprocess.PIPE,
                                     stderr=self.stderr_file, text=True, env=child_env(), cwd=REPO)
        ready, _, _ = select.select([self.proc.stdout], [], [], startup_timeout)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"the daemon did not start:\n{self.stderr()}")
        self.listening = json.loads(line)

    @property
    def osc_in(self) -> str:
        return self.listening["osc_in"]

    @property
    def ws(self) -> str:
        return self.listening["ws"]

    def status(self) -> dict:
        with urllib.request.urlopen(f"http://{self.ws}/status", timeout=5) as response:
            return json.loads(response.read())

    def stderr(self) -> str:
        self.stderr_file.seek(0)
        return self.stderr_file.read()

    def stop(self, sig=signal.SIGTERM, timeout: float = 10.0) -> tuple[int, float]:
        """Send ``sig`` and wait; returns (exit status, seconds it took)."""
        start = time.monotonic()
        self.proc.send_signal(sig)
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"the daemon did not stop within {timeout} s:\n{self.stderr()}") from None
        return code, time.monotonic() - start

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()
        self.stderr_file.close()


class ThreadDaemon:
    """A :class:`streamer.daemon.Daemon` on its own event loop in a thread of the test process."""

    def __init__(self, config):
        from streamer.daemon import Daemon

        self.daemon = Daemon(config)
        self._ready = threading.Event()
        self._error = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        if not self._ready.wait(30) or self._error:
            raise AssertionError(f"the daemon did not start: {self._error!r}")

    def _run(self):
        async def main():
            self.loop = asyncio.get_running_loop()
            try:
                self.listening = await self.daemon.start()
            except BaseException as exc:
                self._error = exc
                self._ready.set()
                await self.daemon.stop()
                return
            self._ready.set()
            await self.daemon.wait_stopped()
            await self.daemon.stop()

        asyncio.run(main())

    @property
    def osc_in(self) -> tuple[str, int]:
        host, port = self.listening["osc_in"].rsplit(":", 1)
        return host, int(port)

    @property
    def ws(self) -> str:
        return self.listening["ws"]

    def status(self) -> dict:
        with urllib.request.urlopen(f"http://{self.ws}/status", timeout=5) as response:
            return json.loads(response.read())

    def stop(self) -> None:
        if self.thread.is_alive():
            self.loop.call_soon_threadsafe(self.daemon.request_stop)
            self.thread.join(10)


class UdpCollector:
    """Receives datagrams on 127.0.0.1 (an ephemeral port) in a background thread."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.datagrams: list[bytes] = []
        self._lock = threading.Lock()
        self._running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @property
    def address(self) -> str:
        return "127.0.0.1:%d" % self.sock.getsockname()[1]

    def _run(self):
        while self._running:
            try:
                data = self.sock.recv(65536)
            except (socket.timeout, OSError):
                continue
            with self._lock:
                self.datagrams.append(data)

    def snapshot(self) -> list[bytes]:
        with self._lock:
            return list(self.datagrams)

    def frames(self, kind: str = "markers") -> dict[int, tuple[float, np.ndarray]]:
        """{frame number: (time, values)} of the complete frames received so far."""
        assembler = OutputAssembler()
        out = {}
        for data in self.snapshot():
            for frame in assembler.feed(data):
                if frame.kind == kind:
                    out[frame.number] = (frame.time, frame.values)
        return out

    def close(self):
        self._running = False
        self.thread.join(2)
        self.sock.close()


def wait_for(predicate, timeout: float = 20.0, interval: float = 0.02, what: str = "the condition"):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def expected_output(take, calibration, rate: float = 1.5, **kwargs) -> np.ndarray:
    """(T, K, 3) ``streamer exaggerate`` of ``take`` (frozen statistics), as float32 like OSC carries it."""
    from streamer.core.pipeline import exaggerate_take

    return exaggerate_take(take, calibration, rate, stats="frozen", **kwargs).reorder(
        calibration.markers).frames.astype(np.float32)


def frame_datagram(number: int, time_s: float, positions) -> bytes:
    """A ``/mocap/frame`` datagram built by python-osc (an independent encoder)."""
    from pythonosc.osc_message_builder import OscMessageBuilder

    builder = OscMessageBuilder("/mocap/frame")
    builder.add_arg(int(number), "i")
    builder.add_arg(float(time_s), "d")
    for value in np.asarray(positions, dtype=np.float64).reshape(-1):
        builder.add_arg(float(value), "f")
    return builder.build().dgram


def stalled_client(ws: str) -> socket.socket:
    """A WebSocket client that completes the handshake and then never reads again (tiny receive buffer)."""
    host, port = ws.rsplit(":", 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, int(port)))
    sock.sendall((f"GET /stream HTTP/1.1\r\nHost: {ws}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    assert sock.recv(12) == b"HTTP/1.1 101"
    return sock


@contextlib.contextmanager
def stalled_clients(ws: str, count: int):
    """``count`` of :func:`stalled_client`, closed when the block ends."""
    sockets = []
    try:
        sockets.extend(stalled_client(ws) for _ in range(count))
        yield sockets
    finally:
        for sock in sockets:
            sock.close()


def start_record(*args) -> tuple[subprocess.Popen, int]:
    """``streamer record --from 127.0.0.1:0 ARGS`` as a child process, and the port it listens on."""
    process = subprocess.Popen(streamer_command("record", "--from", "127.0.0.1:0", *map(str, args)),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env())
    match = re.match(r"listening 127\.0\.0\.1:(\d+)", process.stdout.readline())
    assert match, process.stderr.read() if process.poll() is not None else ""
    return process, int(match.group(1))


class Reader:
    """A WebSocket client that reads everything in a thread of its own."""

    def __init__(self, uri, **kwargs):
        from websockets.sync.client import connect

        self.connection = connect(uri, max_queue=None, open_timeout=10, legacy=True, **kwargs)
        self.messages = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        try:
            for text in self.connection:
                self.messages.append(json.loads(text))
        except Exception:
            pass

    def of_type(self, kind):
        return [m for m in list(self.messages) if m["type"] == kind]

    def close(self):
        self.connection.close()
        self.thread.join(5)


def load_a_page(ws: str, timeout: float, performer: str | None = None):
    """A page (a :class:`Reader`) that connects to ``ws`` and takes its face: (reader, seconds to its hello), once
    the hello and every channel's basis arrived."""
    query = f"?performer={performer}" if performer else ""
    started = time.monotonic()
    reader = Reader(f"ws://{ws}/stream{query}")
    try:
        wait_for(lambda: reader.of_type("hello"), timeout, what="the page's hello")
        waited = time.monotonic() - started
        channels = reader.of_type("hello")[0]["mesh"]["basis_channels"]
        wait_for(lambda: len(reader.of_type("basis")) == channels, timeout, what="every channel's basis")
    except BaseException:
        reader.close()
        raise
    return reader, waited
