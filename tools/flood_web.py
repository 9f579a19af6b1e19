"""Floods of the daemon's web side while OSC streams: how late the frames come out during each, beside the same
stream with no flood and a flood of the page's static files (which every web server pays for) in the same run.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/flood_web.py [--seconds 5] [--rate 120] [--rounds 2]

Floods, each from a process of its own as fast as it can for ``--seconds`` (the stream's figures are over the
same seconds):

- ``none``: no flood (the peer);
- ``static``: 8 connections asking for ``/preview.js`` over and over (the peer every HTTP server pays);
- ``status``: 8 connections asking for ``/status``, which is made on the frame path;
- ``control``: 60 page connections (the daemon's own origin) each sending ``set_rate`` as fast as its socket
  takes them, every one answered;
- ``two_hosts``: 8 connections sending requests with the ``Host`` header twice.

End to end is from the send of a frame to the kernel's delivery of its ``/streamer/markers`` (one clock, see
``live_rig.Receiver``); "lost" counts frames that never came out.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import time

import numpy as np

from live_rig import Daemon, Receiver, Stream, calibration, machine

FLOODS = ("none", "static", "status", "control", "two_hosts")


def flood(kind: str, ws: str, seconds: float) -> int:
    """Run one flood against ``ws`` for ``seconds``; the requests or messages it got through."""
    host, port = ws.rsplit(":", 1)
    done = [0]

    async def http(request: bytes):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                reader, writer = await asyncio.open_connection(host, int(port))
                writer.write(request)
                await writer.drain()
                await reader.read()
                writer.close()
                done[0] += 1
            except OSError:
                await asyncio.sleep(0.01)

    async def control(i: int):
        from websockets.asyncio.client import connect

        async with connect(f"ws://{ws}/stream", origin=f"http://{ws}", max_size=None) as connection:
            async def drain():
                async for _ in connection:
                    pass

            reading = asyncio.create_task(drain())
            end, k = time.monotonic() + seconds, 0
            while time.monotonic() < end:
                k += 1
                await connection.send(json.dumps({"type": "set_rate", "value": 1.0 + (k % 10) / 10}))
                done[0] += 1
                if k % 50 == 0:
                    await asyncio.sleep(0)
            reading.cancel()
            await connection.send(json.dumps({"type": "set_rate", "value": 1.5}))

    async def main():
        if kind == "none":
            await asyncio.sleep(seconds)
        elif kind == "static":
            await asyncio.gather(*(http(f"GET /preview.js HTTP/1.1\r\nHost: {ws}\r\n\r\n".encode()) for _ in range(8)))
        elif kind == "status":
            await asyncio.gather(*(http(f"GET /status HTTP/1.1\r\nHost: {ws}\r\n\r\n".encode()) for _ in range(8)))
        elif kind == "two_hosts":
            await asyncio.gather(*(http(f"GET / HTTP/1.1\r\nHost: {ws}\r\nHost: x\r\n\r\n".encode())
                                   for _ in range(8)))
        elif kind == "control":
            await asyncio.gather(*(control(i) for i in range(60)), return_exceptions=True)

    asyncio.run(main())
    return done[0]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--rate", type=float, default=120.0)
    parser.add_argument("--rounds", type=int, default=2, help="each flood this many times, the floods alternating")
    parser.add_argument("--floods", default=",".join(FLOODS))
    args = parser.parse_args()
    kinds = [k for k in args.floods.split(",") if k]
    unknown = set(kinds) - set(FLOODS)
    if unknown:
        raise SystemExit(f"unknown floods {', '.join(sorted(unknown))}; known: {', '.join(FLOODS)}")
    path, cal, take = calibration()
    data = take.reorder(cal.markers).frames
    rx = Receiver()
    daemon = Daemon(path, rx.port)
    stream = Stream(data, daemon.osc_in, args.rate)
    sent_at = stream.sent_at
    time.sleep(2.0)
    rows = []
    try:
        with multiprocessing.get_context("spawn").Pool(1) as pool:
            for round_ in range(1, args.rounds + 1):
                for kind in kinds:
                    pending = pool.apply_async(flood, (kind, daemon.ws, args.seconds))
                    time.sleep(0.5)                         # the flood under way
                    first = stream.sent
                    time.sleep(args.seconds - 1.0)
                    last = stream.sent
                    requests = pending.get(args.seconds + 60)
                    rows.append((kind, round_, first, last, requests))
                    time.sleep(1.0)                         # the daemon catches up between floods
        stream.stop()
        time.sleep(0.5)
        status = daemon.status()
    finally:
        stream.stop()
        daemon.stop()
        rx.close()
    print(f"# flood_web: {machine()}; OSC at {args.rate:g} Hz, each flood {args.seconds:g} s, {args.rounds} round(s)\n")
    print("| flood | round | requests or messages | frames | lost | end-to-end p50 ms | p99 ms | max ms |")
    print("|---|---|---|---|---|---|---|---|")
    for kind, round_, first, last, requests in rows:
        numbers = range(first, last)
        lost = sum(1 for n in numbers if n not in rx.frames)
        latency = np.array([(rx.frames[n][0] - sent_at[n]) * 1e3 for n in numbers if n in rx.frames])
        p50, p99 = np.percentile(latency, [50, 99]) if len(latency) else (0.0, 0.0)
        worst = latency.max() if len(latency) else 0.0
        print(f"| {kind} | {round_} | {requests:,} | {last - first:,} | {lost} | {p50:.2f} | {p99:.2f} | {worst:.2f} |")
    print(f"\nthe daemon counted {status['rejected']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
