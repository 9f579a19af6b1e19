"""Fuzz a running `streamer serve` with malformed, truncated, bit-flipped, oversized, deeply nested and
hostile-but-valid datagrams from several senders, interleaved with a real take's good frames, and check every good
frame that comes out against the offline result of the same frames.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/fuzz_daemon.py [--datagrams 1000000] [--per-frame 50] [--seed 1]

The bad datagrams come from four other sender sockets (the good frames from one of their own), as fast as the
daemon takes them: the sender keeps at most a few good frames in flight (sent but not yet seen on the daemon's
output), so the kernel's receive buffer never overflows and every good frame must arrive. Prints a table: what was
sent by kind, what the daemon counted by reason, good frames lost or changed, and whether the daemon survived.
"""

from __future__ import annotations

import argparse
import math
import socket
import struct
import sys
import time

import numpy as np

from live_rig import Daemon, Receiver, calibration, compare, frame_datagram, machine, offline

from streamer.formats.osc import encode_bundle, encode_message  # noqa: E402

IN_FLIGHT = 8


class BadDatagrams:
    """A seeded stream of bad datagrams by kind (a weighted mix)."""

    def __init__(self, rng: np.random.Generator, good_frame: bytes, n_markers: int):
        self.rng = rng
        self.good = good_frame
        self.k = n_markers
        coords = [0.0] * (3 * n_markers)
        self.kinds = {
            "random bytes": lambda: rng.bytes(int(rng.integers(1, 1500))),
            "truncated frame": lambda: self.good[:int(rng.integers(1, len(self.good)))],
            "bit-flipped frame": self.bit_flipped,
            # (as large as one UDP datagram can be: 12,000 floats and their type tags, about 60 kB)
            "oversized": lambda: encode_message("/mocap/frame", "id" + "f" * 12000, [1, 0.0] + [0.0] * 12000),
            "deeply nested bundle": self.nested,
            "too many messages": lambda: encode_bundle([encode_message("/streamer/rate", "f", [99.0])] * 300),
            "malformed bundle elements": lambda: b"#bundle\x00" + struct.pack(">Q", 1) + (
                struct.pack(">i", 16) + b"/mocap/frame\x00\x00\x00\x00") * 32,
            "bad bundle size": lambda: b"#bundle\x00" + struct.pack(">Qi", 1, 1 << 30) + b"\x00" * 16,
            "foreign declaration": lambda: encode_message("/mocap/markers", "s", ["ForeHead_M"]),
            "absurd frame number": lambda: encode_message("/mocap/frame", "id" + "f" * 3 * self.k,
                                                          [2**31 - 1, 0.0] + [math.nan] * 3 * self.k),
            "absurd time": lambda: encode_message("/mocap/frame", "id" + "f" * 3 * self.k,
                                                  [int(rng.integers(0, 2**31)), 1e300] + coords),
            "wrong marker count": lambda: encode_message("/mocap/frame", "id" + "f" * 9, [5, 0.1] + [1.0] * 9),
            "infinite coordinate": lambda: encode_message("/mocap/frame", "id" + "f" * 3 * self.k,
                                                          [7, 0.1] + [math.inf] * 3 * self.k),
            "bad control": self.bad_control,
            "unknown address": lambda: encode_message("/mocap/frame/x" * int(rng.integers(1, 4)), "i", [1]),
        }
        self.names = list(self.kinds)
        weights = np.array([6, 4, 6, 1, 1, 1, 2, 1, 1, 1, 1, 1, 1, 2, 1], dtype=float)
        self.p = weights / weights.sum()

    def bit_flipped(self) -> bytes:
        data = bytearray(self.good)
        for _ in range(int(self.rng.integers(1, 9))):
            bit = int(self.rng.integers(0, 8 * len(data)))
            data[bit // 8] ^= 1 << (bit % 8)
        return bytes(data)

    def nested(self) -> bytes:
        packet = encode_message("/streamer/rate", "f", [1.0])
        for _ in range(int(self.rng.integers(9, 40))):
            packet = encode_bundle([packet])
        return packet

    def bad_control(self) -> bytes:
        choice = int(self.rng.integers(0, 4))
        if choice == 0:
            return encode_message("/streamer/rate", "f", [float(self.rng.choice([99.0, -1.0, math.nan]))])
        if choice == 1:
            return encode_message("/streamer/rate/nowhere", "f", [1.2])
        if choice == 2:
            return encode_message("/streamer/neutral", "i", [0])
        return encode_message("/streamer/param/nothing", "f", [1.0])

    def __call__(self) -> tuple[str, bytes]:
        name = self.names[int(self.rng.choice(len(self.names), p=self.p))]
        return name, self.kinds[name]()


def run(n_datagrams: int, per_frame: int, seed: int) -> int:
    path, cal, take = calibration()
    data = take.reorder(cal.markers).frames
    rx = Receiver()
    daemon = Daemon(path, rx.port, "--input-backlog", "32")
    good_tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bad_tx = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
    rng = np.random.default_rng(seed)
    bad = BadDatagrams(rng, frame_datagram(0, 0.0, data[0]), len(cal.markers))
    sent_by_kind: dict[str, int] = {}
    n_good = n_datagrams // per_frame
    start = time.perf_counter()
    sent_bad = 0
    try:
        for n in range(n_good):
            while n - len(rx.frames) > IN_FLIGHT:   # closed loop: as fast as the daemon takes them
                time.sleep(0.0002)
                if not daemon.alive():
                    raise SystemExit(f"the daemon died:\n{daemon.log()[-3000:]}")
                if not rx.thread.is_alive():        # its traceback is above: a closed loop would wait forever
                    raise SystemExit("the benchmark's receiver stopped")
            good_tx.sendto(frame_datagram(n, n / 60, data[n % len(data)]), daemon.osc_in)
            for i in range(per_frame):
                kind, datagram = bad()
                sent_by_kind[kind] = sent_by_kind.get(kind, 0) + 1
                try:
                    bad_tx[i % len(bad_tx)].sendto(datagram, daemon.osc_in)
                except OSError:  # larger than the kernel takes: counted as sent, never arrives
                    pass
                sent_bad += 1
            if n % 2000 == 0:
                print(f"  {sent_bad:,} bad datagrams, {n:,} good frames", file=sys.stderr, flush=True)
        deadline = time.monotonic() + 10
        while len(rx.frames) < n_good and time.monotonic() < deadline:
            time.sleep(0.05)
        elapsed = time.perf_counter() - start
        status = daemon.status()
        alive = daemon.alive()
    finally:
        code = daemon.stop()
        rx.close()
    expected = offline(cal, lambda m: data[m % len(data)], range(n_good))
    lost, changed, worst = compare(rx.frames, expected)
    print(f"# fuzz_daemon: {machine()}, seed {seed}\n")
    print(f"{sent_bad:,} bad datagrams and {n_good:,} good frames in {elapsed:.1f} s "
          f"({(sent_bad + n_good) / elapsed:,.0f} datagrams/s)\n")
    print("| bad datagrams sent | count |\n|---|---|")
    for kind in bad.names:
        print(f"| {kind} | {sent_by_kind.get(kind, 0):,} |")
    print("\n| the daemon's rejections (/status) | count |\n|---|---|")
    for reason, count in sorted(status["rejected"].items()):
        print(f"| {reason} | {count:,} |")
    print("\n| result | value |\n|---|---|")
    print(f"| daemon alive at the end | {'yes' if alive else 'NO'} (exit status on SIGTERM {code}) |")
    print(f"| internal errors (tracebacks) | {status['rejected'].get('internal_error', 0)} |")
    print(f"| good frames sent | {n_good:,} |")
    print(f"| good frames lost | {lost} |")
    print(f"| good frames changed (> 1e-4 from offline) | {changed} (largest difference {worst:.2e}) |")
    print(f"| good frames received twice | {rx.duplicates} |")
    ok = alive and lost == 0 and changed == 0 and status["rejected"].get("internal_error", 0) == 0
    return 0 if ok else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datagrams", type=int, default=1_000_000, help="bad datagrams to send (default 10^6)")
    parser.add_argument("--per-frame", type=int, default=50, help="bad datagrams after each good frame")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    return run(args.datagrams, args.per_frame, args.seed)


if __name__ == "__main__":
    raise SystemExit(main())
