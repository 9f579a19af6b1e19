#!/usr/bin/env python
"""Where a live frame's CPU goes under the real load: ``serve --workers N`` with P performers at R Hz (the setup of
``tools/bench_daemon.py --performers-at``), each daemon process sampled by py-spy while the stream runs, and each
process's samples grouped into the frame path's stages.

    OPENBLAS_NUM_THREADS=1 chrt -r 30 .venv/bin/python tools/profile_workers.py [--performers 16] [--rate 240]
        [--workers 2] [--seconds 20] [--realtime]

py-spy (``pip install py-spy``; not a dependency of the project) samples each process from outside without pausing
it (``--nonblocking``), 200 times a second. A sample counts where the thread is running (Python code, a compiled
kernel it called, or a system call such as ``sendto``); samples of a thread waiting in the event loop's ``epoll``
are idle. Each busy sample is given to the innermost frame of its stack that a stage below names (so numpy called
by the pipeline is the pipeline's, and the session's own lines are the session's). Besides the shares, the table
gives each stage's CPU per frame: the process's CPU time over the run (``/proc``) times the stage's share of its
busy samples, divided by the frames it handled.
"""

from __future__ import annotations

import argparse
import collections
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))

import bench_daemon as bench  # noqa: E402

#: (stage, [(file name, function or None for any)]), looked up from the innermost frame outwards; the first match
#: names the stage. py-spy shows a file as its path inside the package (``streamer/live/session.py``); numpy's own
#: Python frames (``numpy/_core/...``) match nothing, so their time goes to the streamer frame that called them.
STAGES = (
    # (Also every sample with IntactLimiter's code anywhere on its stack: see stage_of.)
    ("contraction limiter (--intact)", [("core/intact.py", None)]),
    ("muscle solve (Pipeline.solve)", [("core/pipeline.py", "solve"), ("core/solve.py", None),
                                       ("core/solved.py", None)]),
    ("exaggeration (Pipeline.push)", [("core/pipeline.py", None), ("streamer/core/", None)]),
    ("OSC input decode", [("formats/osc.py", None)]),
    ("channel decode (forward)", [("formats/forward.py", None)]),
    ("output encode", [("formats/osc_layouts.py", None), ("live/outputs.py", None), ("formats/vmc.py", None),
                       ("formats/livelink.py", None)]),
    ("telemetry (latency windows, logs)", [("live/telemetry.py", None)]),
    ("page frames (wire, clients)", [("formats/wire.py", None), ("live/clients.py", None)]),
    ("send (sendto)", [("daemon.py", "_send"), ("sinks.py", None)]),
    ("session: routing, frame order, bookkeeping", [("live/session.py", None)]),
    ("front: route (router)", [("live/router.py", None)]),
    ("front: read, pack, forward", [("workers.py", "_on_readable"), ("workers.py", "_forward"),
                                    ("sources.py", "drain")]),
    ("worker: channel read (recv)", [("daemon.py", "_on_channel")]),
    ("status, periodic chores", [("daemon.py", None), ("workers.py", None), ("web/", None)]),
    ("event loop (asyncio, selectors)", [("asyncio/", None), ("selectors.py", None)]),
)


def stage_of(stack: list[str]) -> str:
    """The stage of one sample (frames innermost first, each ``function (file:line)``). Everything the contraction
    limiter calls is the limiter's, wherever it lives (the rig's deformation, the lid guard, the checks)."""
    if any(frame.startswith("IntactLimiter.") for frame in stack):
        return STAGES[0][0]
    for frame in stack:
        function, _, where = frame.partition(" (")
        path = where.rsplit(":", 1)[0]
        for stage, rules in STAGES:
            for file, name in rules:
                if file in path and (name is None or function.rsplit(".", 1)[-1] == name):
                    return stage
    return "other"


def read_raw(path: Path) -> tuple[collections.Counter, int]:
    """Busy samples per stage, and idle samples, from py-spy's raw (collapsed) output."""
    stages: collections.Counter = collections.Counter()
    idle = 0
    for line in path.read_text().splitlines():
        stack_text, _, count = line.rpartition(" ")
        if not stack_text:
            continue
        frames = stack_text.split(";")
        if frames and frames[0].startswith("thread ") or frames and frames[0].startswith("process "):
            frames = frames[1:]
        frames = frames[::-1]  # innermost first
        leaf = frames[0] if frames else ""
        if leaf.startswith(("poll (", "select (")) and "selectors.py" in leaf:
            idle += int(count)
            continue
        stages[stage_of(frames)] += int(count)
    return stages, idle


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--performers", type=int, default=16)
    ap.add_argument("--rate", type=int, default=240)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds sampled (the stream runs 2 s longer)")
    ap.add_argument("--realtime", action="store_true")
    ap.add_argument("--intact", action="store_true", help="the daemon runs --intact")
    ap.add_argument("--data", type=Path, default=bench.DEFAULT_DATA)
    ap.add_argument("--keep", type=Path, help="copy py-spy's raw samples (one file per process) into this folder")
    args = ap.parse_args()
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    if not Path(spy).exists():
        raise SystemExit("py-spy not found: pip install py-spy")
    from streamer.formats.takes import read_take

    take = read_take(args.data / "JawMoCap.c3d")
    count, rate = args.performers, args.rate
    n = int(rate * (args.seconds + 3.0))
    print(f"# profile_workers: {count} performers at {rate} Hz, --workers {args.workers}"
          f"{', --realtime' if args.realtime else ''}{', --intact' if args.intact else ''}, {args.seconds:g} s sampled;"
          f" load before {bench.load()}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        calibration = bench.calibrations(take, folder)[8][1]
        # One performer is the daemon's plain case (/mocap/frame), as in bench_daemon.
        streams = [bench.frame_datagrams(take, n, "/mocap/frame" if count == 1 else f"/mocap/p{k}/frame")
                   for k in range(count)]
        rxs = [bench.receiver() for _ in range(count)]
        proc, target = bench.start_daemon(calibration, [rx.getsockname()[1] for rx in rxs], performers=count,
                                          realtime=args.realtime, workers=args.workers,
                                          extra=("--intact",) if args.intact else ())
        try:
            time.sleep(0.5)
            pids = bench.daemon_processes(proc.pid)
            names = ["front" if args.workers > 1 else "daemon"] + [f"worker {k}" for k in range(len(pids) - 1)]
            spies = []
            for pid in pids:
                out = folder / f"{pid}.txt"
                spies.append((subprocess.Popen([spy, "record", "--pid", str(pid), "--duration", str(round(args.seconds)),
                                                "--rate", "200", "--nonblocking", "--format", "raw",
                                                "--output", str(out)], stdout=subprocess.DEVNULL,
                                               stderr=open(folder / f"{pid}.err", "w")), out))
            cpu_before, wall_before = [bench.process_cpu_seconds(p) for p in pids], time.perf_counter()
            import threading

            done = {}

            def measure():
                time.sleep(1.0 + args.seconds)
                done["busy"] = [(bench.process_cpu_seconds(p) - b) for p, b in zip(pids, cpu_before)]
                done["wall"] = time.perf_counter() - wall_before

            watcher = threading.Thread(target=measure)
            watcher.start()
            results = bench.run_streams([target] * count, rxs, streams, rate)
            watcher.join()
            status = bench.daemon_status(proc)
            for spy_proc, _ in spies:
                spy_proc.wait(30)
        finally:
            bench.stop(proc)
            for rx in rxs:
                rx.close()
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            for name, (_, out) in zip(names, spies):
                shutil.copy(out, args.keep / (name.replace(" ", "-") + ".txt"))
        lost = sum(n - got for _, got in results)
        print(f"\n{count * n:,} frames sent, {lost} lost; load after {bench.load()}")
        frames_per_s = count * rate
        per_process = []
        for name, (_, out), cpu in zip(names, spies, done["busy"]):
            if not out.exists():
                raise SystemExit(f"py-spy wrote nothing for {name}: {out.with_suffix('.err').read_text()}")
            stages, idle = read_raw(out)
            busy = sum(stages.values())
            handled = frames_per_s / (len(pids) - 1) if name.startswith("worker") else frames_per_s
            per_process.append((name, stages, busy, idle, cpu / done["wall"], handled))
        every = sorted({s for _, stages, *_ in per_process for s in stages},
                       key=lambda s: -sum(p[1][s] for p in per_process))
        print("\nCPU per frame, µs (and share of the process's busy samples):\n")
        print("| stage | " + " | ".join(p[0] for p in per_process) + " |")
        print("|---|" + "---|" * len(per_process))
        for stage in every:
            cells = []
            for _, stages, busy, _, cores, handled in per_process:
                share = stages[stage] / busy if busy else 0.0
                cells.append(f"{share * cores / handled * 1e6:.1f} ({share:.0%})" if stages[stage] else "")
            print(f"| {stage} | " + " | ".join(cells) + " |")
        print("| **whole frame** | " + " | ".join(f"**{cores / handled * 1e6:.1f}**" for _, _, _, _, cores, handled
                                                in per_process) + " |")
        print("| cores busy (/proc) | " + " | ".join(f"{p[4]:.2f}" for p in per_process) + " |")
        print("| samples busy / idle | " + " | ".join(f"{p[2]} / {p[3]}" for p in per_process) + " |")
        worst = max(p["latency_ms"]["processing"]["p99"] or 0 for p in status["performers"].values())
        print(f"\n(frames per process and second: {frames_per_s} at the front, {frames_per_s // max(1, len(pids) - 1)}"
              f" per worker; daemon's worst processing p99 {worst:.3f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
