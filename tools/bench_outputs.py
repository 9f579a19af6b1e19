#!/usr/bin/env python
"""Benchmark of the outputs: the cost per frame of encoding (and of encoding and sending) each output, beside the
pipeline's own processing of the same frames, measured in the same run.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_outputs.py [--data tests/data/animface] [--frames 600]

1. Processing: ``Pipeline.push`` (the muscle solve on, rig streamer-face adapted at calibration, statistics
   "running", the daemon's default) on the JawMoCap take's frames, 41 markers.
2. Outputs, each fed the pipeline's own results for the same frames (exaggerated markers, the rig's channels, the
   head pose):
   - the ``typed``, ``flat`` and ``channels`` layouts (``streamer.formats.osc_layouts``), markers and muscles;
   - VMC with the head (the ARKit 52 map applied to the contractions, ``streamer.formats.vmc.VmcEncoder``);
   - Live Link (the same map, reordered, ``streamer.formats.livelink.LiveLinkEncoder``);
   - all of them together.
   "encode" times the encoding alone; "encode + send" adds ``sendto`` of every datagram to a UDP socket on
   127.0.0.1 (drained between frames, outside the timing).
Times are per frame, p50 and p99 in microseconds, over every frame after the first 10; each measurement is made
``--repeat`` times (default 3) and the pass with the lowest p50 is shown (the machine is shared: other work only
ever adds time).
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DEFAULT_DATA = REPO / "tests" / "data" / "animface"


def percentiles(values_us):
    values = np.asarray(values_us, dtype=np.float64)[10:]
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


def prepare(take):
    """The calibration (JawMoCap frames 0:400, rank 8, the rig adapted as ``streamer calibrate`` does) and the
    adapted rig."""
    from streamer.core.adaptation import performer_rig
    from streamer.core.calibration import calibrate
    from streamer.rigs import load_rig

    calibration = calibrate(take.slice(0, 400), components=8, max_iter=200, neutral=(0, 30), rig=load_rig())
    rig, _ = performer_rig(load_rig(), calibration.rig_adaptation)
    return calibration, rig


def process(take, calibration, rig, n_frames):
    """One pass of ``Pipeline.push`` over the take's first frames: (results, per-frame times in us)."""
    from streamer.core.frames import MarkerFrame
    from streamer.core.pipeline import Pipeline
    from streamer.core.solve import ContractionSolver

    solver = ContractionSolver(rig, calibration.markers, calibration.neutral)
    pipeline = Pipeline(calibration, rate=1.5, stats="running", solver=solver)
    frames = take.frames[:n_frames]
    times = np.empty(len(frames))
    results = []
    clock = time.perf_counter_ns
    for i, f in enumerate(frames):
        start = clock()
        result = pipeline.push(MarkerFrame(i, i / take.rate, f))
        times[i] = (clock() - start) / 1e3
        results.append(result)
    return results, times


def outputs(calibration, rig):
    """{name: encode(result) -> list[bytes]}."""
    from streamer.formats.blendmap import ARKIT_52, load_vmc_map
    from streamer.formats.livelink import LiveLinkEncoder
    from streamer.formats.osc_layouts import make_layout
    from streamer.formats.vmc import VmcEncoder, head_pivot

    markers, channels = calibration.markers, rig.channels
    layouts = {name: make_layout(name, markers, channels) for name in ("typed", "flat", "channels")}
    arkit = load_vmc_map("arkit52", channels).select(ARKIT_52)
    vmc = VmcEncoder(arkit.names, calibration.units, pivot=head_pivot(calibration.neutral, calibration.units))
    livelink = LiveLinkEncoder("streamer", "0f8fad5b-d9cb-469f-a165-70867728950e", 60)

    def layout_of(layout):
        return lambda r: layout.markers(r.number, r.time, r.exaggerated) + layout.muscles(r.number, r.time,
                                                                                        r.contractions)

    def vmc_frame(r):
        return vmc.frame(r.time, arkit.apply(r.contractions), r.head_pose)

    def livelink_frame(r):
        return [livelink.frame(r.number, r.time, arkit.apply(r.contractions), r.head_pose)]

    table = {f"OSC layout {name}{' (the default)' if name == 'typed' else ''}": layout_of(layout)
             for name, layout in layouts.items()}
    table["VMC with head (ARKit 52)"] = vmc_frame
    table["Live Link (ARKit 52)"] = livelink_frame
    every = list(table.values())
    table["all of the above together"] = lambda r: [d for encode in every for d in encode(r)]
    return table


def bench(results, encode, sock=None, receiver=None):
    times = np.empty(len(results))
    sizes = []
    clock = time.perf_counter_ns
    for i, result in enumerate(results):
        if sock is None:
            start = clock()
            datagrams = encode(result)
            times[i] = (clock() - start) / 1e3
        else:
            start = clock()
            datagrams = encode(result)
            for datagram in datagrams:
                sock.send(datagram)
            times[i] = (clock() - start) / 1e3
            try:
                while True:
                    receiver.recv(65536)
            except BlockingIOError:
                pass
        sizes.append((len(datagrams), sum(len(d) for d in datagrams)))
    return times, sizes[0]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(DEFAULT_DATA), help="folder with JawMoCap.c3d")
    parser.add_argument("--frames", type=int, default=600, help="frames of the take to run (default 600)")
    parser.add_argument("--repeat", type=int, default=3, help="passes per measurement, best shown (default 3)")
    args = parser.parse_args(argv)
    from streamer.formats.takes import read_take

    take = read_take(Path(args.data) / "JawMoCap.c3d")
    calibration, rig = prepare(take)
    passes = [process(take, calibration, rig, args.frames) for _ in range(args.repeat)]
    results = passes[0][0]
    p50, p99 = min(percentiles(times) for _, times in passes)
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    receiver.setblocking(False)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(receiver.getsockname())

    print(f"# Outputs per frame: {len(calibration.markers)} markers, {len(rig.channels)} channels, "
          f"{len(results)} frames of JawMoCap (Python {sys.version.split()[0]}, load {os.getloadavg()[0]:.2f})\n")
    print("| what | datagrams | bytes | encode p50 us | encode p99 us | encode + send p50 us | encode + send p99 us |")
    print("|---|---|---|---|---|---|---|")
    print(f"| Pipeline.push (with the muscle solve) | | | {p50:.1f} | {p99:.1f} | | |")
    for name, encode in outputs(calibration, rig).items():
        e50, e99 = min(percentiles(bench(results, encode)[0]) for _ in range(args.repeat))
        s50, s99 = min(percentiles(bench(results, encode, sock, receiver)[0]) for _ in range(args.repeat))
        count, size = bench(results[:1], encode)[1]
        print(f"| {name} | {count} | {size} | {e50:.1f} | {e99:.1f} | {s50:.1f} | {s99:.1f} |")
    sock.close()
    receiver.close()


if __name__ == "__main__":
    main()
