"""What the reliability tools share: a calibration of the real JawMoCap take, `streamer serve` as a child process,
a UDP receiver of its output, and the offline result the live output must equal.

Not a tool itself; `tools/fuzz_daemon.py`, `tools/soak.py` and `tools/clients.py` import it.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from streamer.formats import osc  # noqa: E402
from streamer.sources import OutputAssembler  # noqa: E402

JAW = REPO / "tests" / "data" / "animface" / "JawMoCap.c3d"
RATE = 1.5


def calibration(folder: Path | None = None) -> tuple[Path, object, object]:
    """(calibration file, Calibration, the take) for JawMoCap, calibrated on its first 400 frames (rank 8)."""
    from streamer.core.calibration import calibrate
    from streamer.formats.calibration import load_calibration, save_calibration
    from streamer.formats.takes import read_take

    folder = Path(folder or tempfile.mkdtemp(prefix="streamer-tool-"))
    path = folder / "jaw.npz"
    take = read_take(JAW)
    if not path.exists():
        save_calibration(calibrate(take.slice(0, 400), components=8, max_iter=200, neutral=(0, 30)), path)
    return path, load_calibration(path), take


def frame_datagram(number: int, t: float, positions) -> bytes:
    head = osc.message_header(osc.FRAME_ADDRESS, "id" + "f" * positions.size)
    return head + struct.pack(">id", number, t) + np.asarray(positions, dtype=">f4").tobytes()


class Daemon:
    """``streamer serve`` in a child process; ``osc_in`` (host, port) and ``status()``."""

    def __init__(self, calibration_path: Path, out_port: int, *extra: str, rig: str = "none"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
        self.stderr = tempfile.TemporaryFile(mode="w+")
        cmd = [sys.executable, "-m", "streamer", "serve", "-c", str(calibration_path), "--rig", rig,
               "--stats", "frozen", "--rate", str(RATE), "--osc-in", "127.0.0.1:0", "--ws", "127.0.0.1:0",
               "--osc-out", f"127.0.0.1:{out_port}", "--status-interval", "3600", *extra]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.stderr, text=True, cwd=REPO, env=env)
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"the daemon did not start:\n{self.log()}")
        self.listening = json.loads(line)
        host, port = self.listening["osc_in"].rsplit(":", 1)
        self.osc_in = (host, int(port))
        self.ws = self.listening["ws"]

    def status(self) -> dict:
        with urllib.request.urlopen(f"http://{self.ws}/status", timeout=10) as response:
            return json.loads(response.read())

    def rss_kib(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        return 0

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        self.stderr.seek(0)
        return self.stderr.read()

    def stop(self) -> int:
        if self.alive():
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.returncode


class Stream:
    """``/mocap/frame`` datagrams of ``frames`` (looped) sent to ``address`` at ``rate`` Hz by a thread, on a
    schedule that catches up after a stall; ``sent_at[n]`` is frame n's send time (perf_counter), ``sent`` how
    many went. ``stop()`` ends it."""

    def __init__(self, frames, address, rate: float):
        self.sent_at: dict[int, float] = {}
        self.sent = 0
        self._frames, self._address, self._rate = frames, address, rate
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        interval, start, n = 1.0 / self._rate, time.perf_counter(), 0
        while not self._stop.is_set():
            due = start + n * interval
            now = time.perf_counter()
            if due > now:
                time.sleep(due - now)
            self.sent_at[n] = time.perf_counter()
            self._sock.sendto(frame_datagram(n, n / self._rate, self._frames[n % len(self._frames)]), self._address)
            n += 1
            self.sent = n

    def stop(self):
        self._stop.set()
        self._thread.join(2)
        self._sock.close()


#: Linux's socket option (and control message type) for receive times in nanoseconds; Python does not name it.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


class Receiver:
    """The daemon's OSC output on 127.0.0.1, assembled into frames by a thread: {number: (receive time, (K, 3))}.

    The receive time is when the kernel delivered the datagram to this socket (``SO_TIMESTAMPNS``), on the
    ``time.perf_counter`` clock the senders use: what the daemon's output costs, without this thread's own wait for
    the interpreter lock and a core (a Python thread that shares its process with a sender is not the daemon's
    delay). ``read_at`` keeps the time this thread read each frame, for the figure with that wait in.
    """

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        except OSError:  # not Linux: the read time stands in for the delivery time
            pass
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.frames: dict[int, tuple[float, np.ndarray]] = {}
        self.read_at: dict[int, float] = {}
        self.duplicates = 0
        self._running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def receive(self):
        """The next datagram: (bytes, delivery time, read time) on the perf_counter clock, or None (timeout)."""
        try:
            data, cmsgs, _, _ = self.sock.recvmsg(65536, socket.CMSG_SPACE(16))
        except (socket.timeout, OSError):
            return None
        now = time.perf_counter()
        delivered = now
        for level, kind, value in cmsgs:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(value) >= 16:
                seconds, nanoseconds = struct.unpack("qq", value[:16])
                # The kernel's stamp is wall-clock time: moved onto perf_counter by the two clocks read now.
                delivered = seconds + nanoseconds * 1e-9 - time.time() + time.perf_counter()
        return data, min(delivered, now), now

    def _run(self):
        assembler = OutputAssembler()
        while self._running:
            received = self.receive()
            if received is None:
                continue
            data, delivered, now = received
            for frame in assembler.feed(data):
                if frame.kind == "markers":
                    if frame.number in self.frames:
                        self.duplicates += 1
                    self.frames[frame.number] = (delivered, frame.values)
                    self.read_at[frame.number] = now

    def close(self):
        self._running = False
        self.thread.join(2)
        self.sock.close()


def offline(calibration, positions_of, numbers) -> dict[int, np.ndarray]:
    """What the pipeline makes of these frames in order (float32, as OSC carries it), frame time = number / 60."""
    from streamer.core.frames import MarkerFrame
    from streamer.core.pipeline import Pipeline

    pipeline = Pipeline(calibration, rate=RATE, stats="frozen")
    return {n: pipeline.push(MarkerFrame(n, n / 60, positions_of(n))).exaggerated.astype(np.float32)
            for n in numbers}


def compare(received: dict, expected: dict) -> tuple[int, int, float]:
    """(frames lost, frames changed beyond 1e-4, the largest difference)."""
    lost = changed = 0
    worst = 0.0
    for n, want in expected.items():
        got = received.get(n)
        if got is None:
            lost += 1
            continue
        diff = np.abs(got[1] - want)
        both = np.isfinite(diff)
        d = float(diff[both].max()) if both.any() else 0.0
        if d > 1e-4 or (np.isnan(got[1]) != np.isnan(want)).any():
            changed += 1
        worst = max(worst, d)
    return lost, changed, worst


def machine() -> str:
    load = os.getloadavg()[0]
    return f"{os.cpu_count()} CPUs, Python {sys.version.split()[0]}, load {load:.1f}"
