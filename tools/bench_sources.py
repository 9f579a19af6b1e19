#!/usr/bin/env python
"""Benchmark of the capture-system sources: decode time per frame for NatNet, QTM RT and the OSC frame decoder,
at 41 and 120 markers, in one run.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_sources.py [--repeat 20000]

Rows, per marker count (positions from the AnimFace JawMoCap take, tiled to 120 markers):

* ``osc FrameDecoder.decode_datagram``: the daemon's OSC input (``/mocap/frame``, one datagram) -- the baseline.
* ``natnet decode_frame``: the codec alone; ``natnet client receive``: the whole client path (header check, decode,
  occlusion, marker names) to a ``CaptureFrame``; ``+ convert``: and the units/axes conversion of every subject.
* ``natnet package DataFrame``: the `natnet` PyPI package's decoder on the same datagram (peer).
* ``qtm decode_data``: the codec alone; ``qtm client (qtm-rt packet)``: what ``QtmSource`` does per packet
  (qtm-rt's ``QRTPacket`` header parse, our decode, split by labels); ``+ convert`` as above.
* ``qtm-rt get_3d_markers_residual``: qtm-rt's own marker parsing into an array (peer).

Each time is the best of 5 runs (the least disturbed by other processes on a shared machine) of ``--repeat`` decodes, per frame; "vs osc" is the difference to the OSC row.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from streamer.capture.convert import convert, default_conversion  # noqa: E402
from streamer.capture.natnet_client import NatNetClientProtocol  # noqa: E402
from streamer.capture.qtm_client import frame_from_qrt_packet, label_layout  # noqa: E402
from streamer.formats import natnet as nn  # noqa: E402
from streamer.formats import osc  # noqa: E402
from streamer.formats import qtm  # noqa: E402
from streamer.formats.takes import read_take  # noqa: E402


def per_frame_us(function, repeat: int) -> float:
    runs = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(repeat):
            function()
        runs.append((time.perf_counter() - start) / repeat * 1e6)
    return min(runs)


def cases(n_markers: int, take):
    tiles = -(-n_markers // take.n_markers)
    positions = np.concatenate([take.frames[100] + 50.0 * i for i in range(tiles)])[:n_markers]
    names = tuple(f"M{i}" for i in range(n_markers))
    rows = []

    decoder = osc.FrameDecoder(names)
    datagram = osc.encode_message(osc.FRAME_ADDRESS, "id" + "f" * (3 * n_markers), [7, 0.1, *positions.ravel()])
    assert decoder.decode_datagram(datagram) is not None
    rows.append(("osc FrameDecoder.decode_datagram", lambda: decoder.decode_datagram(datagram)))

    metres = positions / 1000.0
    packet = nn.encode_frame(7, [("Alice", metres)], timestamp=0.1)
    client = NatNetClientProtocol()
    client.receive(nn.encode_server_info(nn.ServerInfo("bench", (1, 0, 0, 0), (3, 0, 0, 0), 1, 1511, False,
                                                       "0.0.0.0")), 0.0)
    client.receive(nn.encode_model_definitions([("Alice", names)]), 0.0)
    assert client.receive(packet, 0.0) is not None
    payload = packet[4:]
    natnet_conversion = default_conversion("natnet", "mm")

    def natnet_full():
        frame = client.receive(packet, 0.0)
        return {n: convert(s.positions, natnet_conversion) for n, s in frame.subjects.items()}

    rows.append(("natnet decode_frame", lambda: nn.decode_frame(payload, (3, 0, 0, 0))))
    rows.append(("natnet client receive", lambda: client.receive(packet, 0.0)))
    rows.append(("natnet client receive + convert", natnet_full))
    try:
        import natnet
        from natnet.packet_buffer import PacketBuffer
        from natnet.version import Version

        version = Version(3, 0, 0, 0)

        def peer_natnet():
            buffer = PacketBuffer(packet)
            buffer.pointer = 4
            return natnet.DataFrame.read_from_buffer(buffer, version)

        rows.append(("natnet package DataFrame (peer)", peer_natnet))
    except ImportError:
        pass

    data = qtm.encode_data(7, 100_000, positions, np.zeros(n_markers))
    layout = label_layout(names)
    qtm_conversion = default_conversion("qtm", "mm")
    rows.append(("qtm decode_data", lambda: qtm.decode_data(data[8:])))
    try:
        from qtm_rt.packet import QRTPacket

        def qtm_full():
            frame = frame_from_qrt_packet(QRTPacket(data[8:]), layout)
            return {n: convert(s.positions, qtm_conversion) for n, s in frame.subjects.items()}

        def peer_qtm():
            _, markers = QRTPacket(data[8:]).get_3d_markers_residual()
            return np.array([(m.x, m.y, m.z) for m in markers])

        rows.append(("qtm client (qtm-rt packet)", lambda: frame_from_qrt_packet(QRTPacket(data[8:]), layout)))
        rows.append(("qtm client (qtm-rt packet) + convert", qtm_full))
        rows.append(("qtm-rt get_3d_markers_residual (peer)", peer_qtm))
    except ImportError:
        pass
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20000)
    parser.add_argument("--data", default=str(REPO / "tests" / "data" / "animface"))
    args = parser.parse_args()
    take = read_take(Path(args.data) / "JawMoCap.c3d")
    print(f"decode time per frame, best of 5 x {args.repeat} (Python {sys.version.split()[0]}, "
          f"numpy {np.__version__})")
    print(f"{'markers':>7}  {'decoder':<40} {'us/frame':>9} {'vs osc':>8}")
    for n in (41, 120):
        rows = cases(n, take)
        base = None
        for name, function in rows:
            us = per_frame_us(function, args.repeat)
            base = us if base is None else base
            delta = "" if us is base else f"{us - base:+8.1f}"
            print(f"{n:>7}  {name:<40} {us:9.1f} {delta:>8}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
