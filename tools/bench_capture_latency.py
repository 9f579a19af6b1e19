"""End-to-end latency of a NatNet frame through `streamer serve`, beside a bare relay of the same packets, same run.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_capture_latency.py [--seconds 10] [--rates 60,120,240]

A NatNet replay server (streamer's own, in this process) streams the real JawMoCap take (41 markers) and stamps
each frame when it sends it. Two consumers, one after the other, at each rate:

* **relay**: a child process that does the NatNet handshake (connect, definitions, keep-alives) and forwards every
  frame-of-data packet as it is, decoding nothing: the floor of a NatNet consumer in Python on this machine;
* **daemon**: `streamer serve --input natnet://... --rig none --stats frozen`, which decodes, maps by name,
  exaggerates and sends `/streamer/markers`.

This process receives both on loopback and times send -> receive on one clock. Prints p50, p99 and lost per
rate, and the daemon's extra latency over the relay.
"""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import threading
import time

import numpy as np

from live_rig import REPO, Daemon, Receiver, calibration, machine

RELAY = r"""
import socket, sys, time
sys.path.insert(0, sys.argv[4])
from streamer.capture.natnet_client import NatNetClientProtocol
from streamer.formats import natnet as nn
server = (sys.argv[1], int(sys.argv[2]))
out = ("127.0.0.1", int(sys.argv[3]))
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.bind(("127.0.0.1", 0))
sock.settimeout(0.5)
tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
protocol = NatNetClientProtocol(client_name="relay")
protocol.start(time.monotonic())
print("ready", flush=True)
while True:
    for datagram in protocol.take_outgoing():
        sock.sendto(datagram, server)
    try:
        data = sock.recv(65536)
    except socket.timeout:
        protocol.tick(time.monotonic())
        continue
    if data[:2] == bytes([nn.NAT_FRAMEOFDATA, 0]):
        tx.sendto(data, out)            # forwarded as it is: nothing decoded
    else:
        protocol.receive(data, time.monotonic())
    protocol.tick(time.monotonic())
"""


class Server:
    """The replay server on a loop of its own, with the send time of every frame number."""

    def __init__(self, take, rate: float):
        from streamer.capture.servers import NatNetReplayServer, ReplayFrames

        self.sent_at: dict[int, float] = {}
        self.loop = asyncio.new_event_loop()
        self.server = NatNetReplayServer(ReplayFrames([("JawMoCap", take)], loop=True), speed=rate / take.rate,
                                         wait_client=True)
        original = self.server.broadcast

        def stamped(number, t, subjects, changed):
            self.sent_at[number] = time.perf_counter()
            original(number, t, subjects, changed)

        self.server.broadcast = stamped
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        asyncio.run_coroutine_threadsafe(self.server.start(), self.loop).result(10)
        self.task = None

    def stream(self, frames: int):
        self.task = asyncio.run_coroutine_threadsafe(self.server.stream(frames), self.loop)

    def close(self):
        self.loop.call_soon_threadsafe(self.server.close)
        if self.task is not None:
            try:
                self.task.result(5)
            except Exception:
                pass
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


class RawReceiver(Receiver):
    """NatNet frame-of-data packets forwarded by the relay: {frame number: (receive time, None)}."""

    def _run(self):
        while self._running:
            received = self.receive()
            if received is None:
                continue
            data, _, now = received
            number = int.from_bytes(data[4:8], "little", signed=True)  # the payload starts with the frame number
            self.frames[number] = (now, None)  # the read time, as this benchmark's figures were measured


def measure(kind: str, path, take, rate: float, seconds: float) -> tuple[float, float, int, int]:
    frames = int(rate * seconds)
    server = Server(take, rate)
    receiver = RawReceiver() if kind == "relay" else Receiver()
    if kind == "relay":
        consumer = subprocess.Popen([sys.executable, "-c", RELAY, "127.0.0.1", str(server.server.port),
                                     str(receiver.port), str(REPO)], stdout=subprocess.PIPE, text=True)
        consumer.stdout.readline()
        stop = consumer.terminate
    else:
        daemon = Daemon(path, receiver.port, "--input", f"natnet://127.0.0.1:{server.server.port}")
        stop = daemon.stop
    try:
        server.stream(frames)
        server.task.result(seconds * 3 + 30)
        time.sleep(0.3)
    finally:
        stop()
        server.close()
        receiver.close()
    numbers = sorted(server.sent_at)[int(rate):]   # the first second is the warm-up
    latency = np.array([(receiver.frames[n][0] - server.sent_at[n]) * 1e3 for n in numbers if n in receiver.frames])
    lost = sum(1 for n in numbers if n not in receiver.frames)
    p50, p99 = np.percentile(latency, [50, 99]) if len(latency) else (float("nan"),) * 2
    return float(p50), float(p99), lost, len(numbers)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rates", default="60,120,240")
    args = parser.parse_args()
    path, cal, take = calibration()
    take_m = take.in_units("m")   # what Motive sends: metres (the daemon converts back by the NatNet defaults)
    print(f"# bench_capture_latency: {machine()}, JawMoCap (41 markers), {args.seconds:g} s per run\n")
    print("| rate Hz | relay p50 ms | relay p99 ms | relay lost | daemon p50 ms | daemon p99 ms | daemon lost | "
          "daemon - relay, p50 ms |")
    print("|---|---|---|---|---|---|---|---|")
    for rate in (float(r) for r in args.rates.split(",")):
        relay = measure("relay", path, take_m, rate, args.seconds)
        daemon = measure("daemon", path, take_m, rate, args.seconds)
        print(f"| {rate:g} | {relay[0]:.3f} | {relay[1]:.3f} | {relay[2]}/{relay[3]} | {daemon[0]:.3f} | "
              f"{daemon[1]:.3f} | {daemon[2]}/{daemon[3]} | {daemon[0] - relay[0]:+.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
