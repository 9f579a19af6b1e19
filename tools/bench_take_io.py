#!/usr/bin/env python
"""Benchmark: reading and writing take files with streamer.formats against independent peers, in one process.

C3D against ezc3d (C++ with Python bindings); TRC against numpy's ``genfromtxt`` (which parses the same numbers
but no header); NPZ against a bare ``numpy.load``. Best of ``--repeat`` runs, in milliseconds.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_take_io.py [--data tests/data/animface] [--repeat 7]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from streamer.formats.takes import read_take, write_take  # noqa: E402


def best_ms(function, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1000 * min(times)


def ezc3d_write(take, path):
    import ezc3d

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [take.rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = take.markers
    points = np.ones((4, take.n_markers, take.n_frames))
    points[:3] = take.frames.transpose(2, 1, 0)
    c["data"]["points"] = points
    c.write(str(path))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1] / "tests" / "data" /
                        "animface")
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    c3d_path, trc_path = args.data / "JawMoCap.c3d", args.data / "JawMoCap.trc"
    if not c3d_path.exists():
        print(f"no {c3d_path}; pass --data")
        return 1
    try:
        import ezc3d
    except ImportError:
        ezc3d = None
    take = read_take(c3d_path)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        size = c3d_path.stat().st_size / 1e6
        peer = best_ms(lambda: ezc3d.c3d(str(c3d_path)), args.repeat) if ezc3d else float("nan")
        rows.append((f"read C3D ({size:.1f} MB)", best_ms(lambda: read_take(c3d_path), args.repeat), "ezc3d", peer))
        peer = best_ms(lambda: ezc3d_write(take, tmp / "ez.c3d"), args.repeat) if ezc3d else float("nan")
        rows.append(("write C3D", best_ms(lambda: write_take(take, tmp / "t.c3d"), args.repeat), "ezc3d", peer))
        size = trc_path.stat().st_size / 1e6
        rows.append((f"read TRC ({size:.1f} MB)", best_ms(lambda: read_take(trc_path), args.repeat),
                     "np.genfromtxt", best_ms(lambda: np.genfromtxt(trc_path, delimiter="\t", skip_header=6),
                                              args.repeat)))
        trc_take = read_take(trc_path)
        rows.append(("write TRC", best_ms(lambda: write_take(trc_take, tmp / "t.trc"), args.repeat),
                     "np.savetxt %.9g", best_ms(lambda: np.savetxt(tmp / "s.txt", trc_take.frames.reshape(
                         trc_take.n_frames, -1), fmt="%.9g", delimiter="\t"), args.repeat)))
        write_take(take, tmp / "t.csv")
        rows.append(("read CSV", best_ms(lambda: read_take(tmp / "t.csv"), args.repeat),
                     "np.genfromtxt", best_ms(lambda: np.genfromtxt(tmp / "t.csv", delimiter=",", skip_header=2),
                                              args.repeat)))
        write_take(take, tmp / "t.npz")

        def bare_load():
            with np.load(tmp / "t.npz") as archive:
                return archive["frames"]

        rows.append(("read NPZ", best_ms(lambda: read_take(tmp / "t.npz"), args.repeat), "np.load", best_ms(
            bare_load, args.repeat)))
    print(f"{'operation':<22}{'streamer ms':>12}  {'peer':<16}{'peer ms':>9}")
    for name, ours, peer_name, peer in rows:
        print(f"{name:<22}{ours:>12.1f}  {peer_name:<16}{peer:>9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
