"""Soak `streamer serve`: a real take at 240 Hz for a given time, with WebSocket readers (one of them stalled), the
daemon's memory and latency sampled every 30 s, every frame checked on arrival.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/soak.py [--minutes 60] [--rate 240] [--readers 3] [--every 30]

Prints one row per sample (frames sent and received, the daemon's resident memory, end-to-end p50/p99 from its
/status, what its readers lost) and a summary: frames lost, memory growth per hour after the first sample
(allocator warm-up), and the daemon's exit status.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import threading
import time

from live_rig import Daemon, Receiver, calibration, frame_datagram, machine


def start_readers(ws: str, n: int) -> tuple[list, threading.Thread]:
    """``n`` WebSocket readers that read everything, and one that connects and never reads."""
    counts = [0] * n
    stop = threading.Event()

    async def reader(i):
        from websockets.asyncio.client import connect

        async with connect(f"ws://{ws}/stream", max_size=None, compression=None) as connection:
            while not stop.is_set():
                try:
                    await asyncio.wait_for(connection.recv(), 1.0)
                    counts[i] += 1
                except asyncio.TimeoutError:
                    pass

    def run():
        async def main():
            await asyncio.gather(*(reader(i) for i in range(n)), return_exceptions=True)

        asyncio.run(main())

    stalled = socket.create_connection(tuple(ws.rsplit(":", 1)[0:1]) + (int(ws.rsplit(":", 1)[1]),))
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.sendall((f"GET /stream HTTP/1.1\r\nHost: {ws}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                     "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return counts, thread, stop, stalled


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=240.0, help="frames per second sent")
    parser.add_argument("--readers", type=int, default=3, help="WebSocket readers (plus one stalled client)")
    parser.add_argument("--every", type=float, default=30.0, help="seconds between samples")
    parser.add_argument("--realtime", action="store_true", help="run the daemon with serve --realtime")
    args = parser.parse_args()
    path, cal, take = calibration()
    data = take.reorder(cal.markers).frames
    rx = Receiver()
    daemon = Daemon(path, rx.port, *(["--realtime"] if args.realtime else []), rig="streamer-face")
    counts, thread, stop, stalled = start_readers(daemon.ws, args.readers)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    print(f"# soak: {machine()}; {args.minutes:g} min at {args.rate:g} Hz, {args.readers} WebSocket readers and "
          f"a stalled one, rig streamer-face (muscle solve on)\n")
    print("| minute | sent | received | lost | daemon RSS MiB | end-to-end p50 ms | p99 ms | readers' frames |")
    print("|---|---|---|---|---|---|---|---|", flush=True)
    interval = 1.0 / args.rate
    start = time.perf_counter()
    end = start + args.minutes * 60
    next_sample = start + args.every
    samples = []
    n = 0
    try:
        while True:
            now = time.perf_counter()
            if now >= end:
                break
            due = start + n * interval
            if due > now:
                time.sleep(due - now)
            tx.sendto(frame_datagram(n, n / args.rate, data[n % len(data)]), daemon.osc_in)
            n += 1
            if time.perf_counter() >= next_sample:
                next_sample += args.every
                time.sleep(0.05)  # let the last frames arrive before counting
                status = daemon.status()
                e2e = status["latency_ms"]["end_to_end"]
                rss = daemon.rss_kib() / 1024
                received = len(rx.frames)
                samples.append(((time.perf_counter() - start) / 60, rss))
                print(f"| {samples[-1][0]:.1f} | {n:,} | {received:,} | {n - received:,} | {rss:.1f} | "
                      f"{e2e['p50']} | {e2e['p99']} | {sum(counts):,} |", flush=True)
        time.sleep(0.5)
        status = daemon.status()
    finally:
        stop.set()
        stalled.close()
        code = daemon.stop()
        rx.close()
    lost = n - len(rx.frames)
    growth = (samples[-1][1] - samples[0][1]) / max(samples[-1][0] - samples[0][0], 1e-9) * 60 if len(samples) > 1 \
        else float("nan")
    print(f"\nframes sent {n:,}, lost {lost:,}, duplicated {rx.duplicates}; daemon rejected "
          f"{sum(status['rejected'].values())}; memory growth after the first sample {growth:+.2f} MiB per hour; "
          f"exit status on SIGTERM {code}")
    return 0 if lost == 0 and code == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
