"""Hundreds of WebSocket clients connecting to `streamer serve` while OSC streams at 240 Hz, plus one that stalls:
the OSC output must lose nothing and stay fast.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/clients.py [--clients 300] [--rounds 3] [--rate 240]
        [--rig streamer-face] [--max-clients 64] [--realtime]

Each round connects the clients at once (each is sent the hello and, with a rig, the preview's mesh basis: about
5 MB for the adapted rig), reads for a few seconds, and disconnects them. The crowd runs in a process of its own:
in the process that sends and receives the OSC stream its reading would hold the sender's and the receiver's
threads back (the GIL) and put its own delays into the figures. End to end is measured by this process, one clock:
from the send of a frame to the kernel's delivery of its /streamer/markers to the receiving socket (what the
daemon adds), and to the receiving thread's read of it ("read p99": that thread's own wait for a core and the
interpreter lock in), beside the daemon's own /status (arrival to send, in the daemon).
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import time

import numpy as np

from live_rig import Daemon, Receiver, Stream, calibration, machine


def crowd(ws: str, n: int, seconds: float) -> dict:
    """``n`` clients connect at once, read for ``seconds``, leave; how many got in, were refused, got the basis."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    result = {"connected": 0, "refused": 0, "failed": 0, "complete_basis": 0, "frames": 0}

    async def client():
        try:
            async with connect(f"ws://{ws}/stream", max_size=None, compression=None, open_timeout=30) as connection:
                result["connected"] += 1
                deadline = time.monotonic() + seconds
                basis_expected = basis = None
                while time.monotonic() < deadline:
                    try:
                        text = await asyncio.wait_for(connection.recv(), max(0.01, deadline - time.monotonic()))
                    except asyncio.TimeoutError:
                        break
                    if text.startswith('{"type":"hello"'):
                        import json

                        mesh = json.loads(text)["mesh"]
                        basis_expected, basis = (mesh or {}).get("basis_channels", 0), 0
                    elif text.startswith('{"type":"basis"'):
                        basis += 1
                    elif text.startswith('{"type":"frame"'):
                        result["frames"] += 1
                if basis_expected is not None and basis == basis_expected:
                    result["complete_basis"] += 1
        except InvalidStatus:
            result["refused"] += 1
        except (OSError, asyncio.TimeoutError, Exception):
            result["failed"] += 1

    async def main():
        await asyncio.gather(*(client() for _ in range(n)))

    asyncio.run(main())
    return result


def crowd_in_a_process(ws: str, n: int, seconds: float) -> dict:
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(crowd, (ws, n, seconds))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--rate", type=float, default=240.0)
    parser.add_argument("--seconds", type=float, default=6.0, help="seconds each round's clients stay")
    parser.add_argument("--rig", default="streamer-face", help="'none' for no mesh basis")
    parser.add_argument("--max-clients", type=int, default=64)
    parser.add_argument("--realtime", action="store_true", help="run the daemon with serve --realtime")
    args = parser.parse_args()
    path, cal, take = calibration()
    data = take.reorder(cal.markers).frames
    rx = Receiver()
    daemon = Daemon(path, rx.port, "--max-clients", str(args.max_clients), *(["--realtime"] if args.realtime else []),
                    rig=args.rig)
    stalled = socket.create_connection(("127.0.0.1", int(daemon.ws.rsplit(":", 1)[1])))
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.sendall((f"GET /stream HTTP/1.1\r\nHost: {daemon.ws}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                     "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    stream = Stream(data, daemon.osc_in, args.rate)
    sent_at = stream.sent_at
    time.sleep(2.0)
    rounds = []
    try:
        for _ in range(args.rounds):
            first = stream.sent
            outcome = crowd_in_a_process(daemon.ws, args.clients, args.seconds)
            last = stream.sent
            rounds.append((first, last, outcome))
            time.sleep(1.0)
        stream.stop()
        time.sleep(0.5)
        status = daemon.status()
    finally:
        stream.stop()
        stalled.close()
        daemon.stop()
        rx.close()
    print(f"# clients: {machine()}; {args.clients} clients a round x {args.rounds}, OSC at {args.rate:g} Hz, rig "
          f"{args.rig}, max_clients {args.max_clients}, {'realtime' if args.realtime else 'normal priority'}\n")
    print("| round | OSC frames sent | lost | end-to-end p50 ms | p99 ms | max ms | read p99 ms | clients in | refused | "
          "failed | got the whole basis |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for i, (first, last, outcome) in enumerate(rounds, 1):
        numbers = range(first, last)
        lost = sum(1 for n in numbers if n not in rx.frames)
        latency = np.array([(rx.frames[n][0] - sent_at[n]) * 1e3 for n in numbers if n in rx.frames])
        p50, p99, worst = (np.percentile(latency, [50, 99]).tolist() + [latency.max()]) if len(latency) else [0] * 3
        read = [(rx.read_at[n] - sent_at[n]) * 1e3 for n in numbers if n in rx.read_at]
        read_p99 = float(np.percentile(read, 99)) if read else 0.0
        print(f"| {i} | {last - first:,} | {lost} | {p50:.2f} | {p99:.2f} | {worst:.2f} | {read_p99:.2f} | "
              f"{outcome['connected']} | "
              f"{outcome['refused']} | {outcome['failed']} | {outcome['complete_basis']} |")
    total_lost = stream.sent - len(rx.frames)
    print(f"\nall rounds: {stream.sent:,} frames sent, {total_lost} lost; the daemon counted "
          f"{status['rejected']}; its end-to-end p99 {status['latency_ms']['end_to_end']['p99']} ms")
    return 0 if total_lost == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
