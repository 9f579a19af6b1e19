#!/usr/bin/env python
"""A ``serve --workers`` worker's whole frame path, receive to send, in CPU time per frame: this checkout beside a
peer checkout (``--baseline``, e.g. ``git worktree add ../frame-base 1241645``), each side in a process of its own
that imports only its own code, the sides alternating ``--rounds`` times.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_frame_path.py --baseline ../frame-base [--performers 8]
        [--ticks 2400] [--rate 240] [--rounds 3]

Each side builds a worker as ``serve --workers`` builds it (:func:`streamer.daemon.build_session` for its share of
the performers, each the JawMoCap calibration at rank 8 with the rig's muscle solve, ``--stats frozen``, one OSC
destination per performer: a UDP socket of this process) and a real AF_UNIX channel. Per capture tick the
benchmark writes every performer's ``/mocap/pK/frame`` into the channel as the front does (one record each, packed
into one channel message), then calls the worker's channel reader once, as its event loop does when the channel
is readable: channel read, record decode, OSC decode, frame order, the pipeline and the muscle solve, every
output's encoding and ``send``, the counters. The CPU time of that call (``time.thread_time_ns``: the kernel's
share of each ``send``, delivery to the receiving socket included, is in it) over the tick's frames is one
sample; between ticks the benchmark drains the receiving sockets (not timed) and sleeps to the next tick, so each
tick finds the caches as a worker at that rate does. The first 10% of ticks are not counted.

Both sides must send the same bytes: each side hashes every datagram its destinations received, in order, and the
table says whether the digests agree.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO / "tests" / "data" / "animface"


def child(args) -> int:
    root = args.root.resolve()
    sys.path.insert(0, str(root))
    import socket
    import struct

    import numpy as np

    import streamer
    from streamer.core.compiled import warm_up
    from streamer.daemon import Daemon, build_session
    from streamer.formats import forward, osc
    from streamer.formats.takes import read_take
    from streamer.live import outputs as live_outputs
    from streamer.live.config import DaemonConfig, PerformerConfig
    from streamer.sinks import UdpTransport

    if Path(streamer.__file__).resolve().parents[1] != root:
        raise SystemExit(f"imported {streamer.__file__}, not {root}")
    warm_up()
    live_outputs.warm_up()
    take = read_take(args.take)
    count = args.performers
    receivers = []
    for _ in range(count):
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        receivers.append(rx)
    names = [f"p{k}" for k in range(count)]
    config = DaemonConfig(
        performers=tuple(PerformerConfig(n, args.calibration) for n in names), rig="streamer-face", stats="frozen",
        osc_out=tuple(f"127.0.0.1:{rx.getsockname()[1]}?performer={n}" for n, rx in zip(names, receivers)),
        ws=None, osc_in="127.0.0.1:0")
    session, recorders = build_session(config, several=True)
    front_end, worker_end = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    front_end.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    worker_end.setblocking(False)
    daemon = Daemon(config, session, recorders, channel=worker_end)
    for output in session.outputs:
        daemon._transports[output] = UdpTransport(*output.destination)
    frames = take.frames.astype(">f4")
    heads = [osc.message_header(f"/mocap/{n}/frame", "id" + "f" * (3 * take.n_markers)) for n in names]
    peers = [("127.0.0.1", 40000 + k) for k in range(count)]
    digest = hashlib.sha256()
    received = 0
    samples = []
    interval = 1.0 / args.rate
    skip = args.ticks // 10
    next_tick = time.perf_counter()
    for tick in range(args.ticks):
        body = frames[tick % take.n_frames].tobytes()
        stamp = struct.pack(">id", tick, tick / args.rate)
        arrival = time.perf_counter_ns()
        records = [forward.encode_osc(head + stamp + body, peer, arrival) for head, peer in zip(heads, peers)]
        for message, _ in forward.pack(records):
            front_end.send(message)
        start = time.thread_time_ns()
        daemon._on_channel()
        spent = time.thread_time_ns() - start
        if tick >= skip:
            samples.append(spent / count)
        for rx in receivers:
            while True:
                try:
                    data = rx.recv(65536)
                except BlockingIOError:
                    break
                digest.update(data)
                received += 1
        next_tick += interval
        pause = next_tick - time.perf_counter()
        if pause > 0:
            time.sleep(pause)
        else:
            next_tick = time.perf_counter()
    for transport in daemon._transports.values():
        transport.close()
    status = session.status()
    per_frame = np.asarray(samples) / 1e3
    print(json.dumps({"p50_us": float(np.percentile(per_frame, 50)), "p99_us": float(np.percentile(per_frame, 99)),
                      "mean_us": float(per_frame.mean()), "digest": digest.hexdigest(), "received": received,
                      "frames_out": status["frames_out"], "rejected": status["rejected"]}))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, help=argparse.SUPPRESS)  # child mode: the checkout to import
    ap.add_argument("--calibration", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--take", type=Path, default=DEFAULT_DATA / "JawMoCap.c3d")
    ap.add_argument("--baseline", type=Path, help="peer checkout (today's code in a worktree of its own)")
    ap.add_argument("--performers", type=int, default=8, help="performers of the worker (8: 16 over 2 workers)")
    ap.add_argument("--ticks", type=int, default=2400, help="capture ticks per run")
    ap.add_argument("--rate", type=float, default=240.0, help="ticks per second")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    if args.root is not None:
        return child(args)
    sys.path.insert(0, str(REPO))
    from streamer.core.calibration import calibrate
    from streamer.formats.calibration import save_calibration
    from streamer.formats.takes import read_take
    from streamer.rigs import load_rig

    sides = [("this checkout", REPO)] + ([("baseline", args.baseline.resolve())] if args.baseline else [])
    print(f"# bench_frame_path: {os.cpu_count()} CPUs, Python {sys.version.split()[0]}, {args.performers} performers, "
          f"{args.ticks} ticks at {args.rate:g} Hz, load before {os.getloadavg()[0]:.2f}")
    results = {name: [] for name, _ in sides}
    with tempfile.TemporaryDirectory() as tmp:
        calibration = Path(tmp) / "jaw-r8.npz"
        save_calibration(calibrate(read_take(args.take), components=8, neutral=(0, 30), rig=load_rig("streamer-face")),
                         calibration)
        for round_ in range(args.rounds):
            for name, root in sides:
                cmd = [sys.executable, __file__, "--root", str(root), "--calibration", str(calibration), "--take",
                       str(args.take), "--performers", str(args.performers), "--ticks", str(args.ticks), "--rate",
                       str(args.rate)]
                out = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
                if out.returncode:
                    raise SystemExit(f"{name} failed:\n{out.stderr}")
                result = json.loads(out.stdout.strip().splitlines()[-1])
                result["load"] = os.getloadavg()[0]
                results[name].append(result)
                print(f"round {round_ + 1}, {name}: p50 {result['p50_us']:.1f} µs, p99 {result['p99_us']:.1f} µs, "
                      f"mean {result['mean_us']:.1f} µs a frame; {result['received']} datagrams received, "
                      f"rejected {result['rejected']}; load {result['load']:.2f}", flush=True)
    print("\n| side | CPU per frame p50 µs | p99 µs | mean µs | datagrams received | rejected | load during |")
    print("|---|---|---|---|---|---|---|")
    import statistics

    medians = {}
    for name, _ in sides:
        rows = results[name]
        medians[name] = {key: statistics.median(r[key] for r in rows) for key in ("p50_us", "p99_us", "mean_us")}
        m = medians[name]
        loads = [r["load"] for r in rows]
        print(f"| {name} | {m['p50_us']:.1f} | {m['p99_us']:.1f} | {m['mean_us']:.1f} | {rows[0]['received']} | "
              f"{sum(sum(r['rejected'].values()) for r in rows)} | {min(loads):.2f} to {max(loads):.2f} |")
    if args.baseline:
        ours, theirs = medians["this checkout"], medians["baseline"]
        print(f"\nRatio (baseline / this checkout): p50 {theirs['p50_us'] / ours['p50_us']:.2f}x, p99 "
              f"{theirs['p99_us'] / ours['p99_us']:.2f}x, mean {theirs['mean_us'] / ours['mean_us']:.2f}x (median of "
              f"{args.rounds} rounds each)")
        digests = {r["digest"] for rows in results.values() for r in rows}
        print("Bytes sent: " + ("identical on both sides in every round (one SHA-256 of every datagram received)"
                                if len(digests) == 1 else f"DIFFERENT ({len(digests)} digests)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
