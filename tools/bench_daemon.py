#!/usr/bin/env python
"""Benchmark of the live path: per-frame processing, end-to-end latency beside a bare python-osc relay, codec cost
beside python-osc's, how many performers one 2-core machine sustains at 120 Hz, and how fast the daemon stops.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_daemon.py [--data tests/data/animface] [--seconds 4]
        [--baseline ../perf-baseline] [--rounds 3] [--skip codec,latency,performers,stop]

1. Processing: ``Pipeline.push`` on every frame of the JawMoCap take (41 markers), calibrated at rank 8 and 16,
   without and with the muscle solve (rig streamer-face, adapted), statistics "running" (the daemon's default);
   p50/p99 in a tight loop and cold (a frame every 16 ms), beside the peer checkout given by ``--baseline``
   (today's code in a worktree of its own), each side in its own process, alternating; then both sides' outputs
   compared.
2. Codec: decoding a ``/mocap/frame`` and encoding ``/streamer/markers`` with ours and with python-osc.
3. End-to-end latency: one process sends ``/mocap/frame`` at 60, 120 and 240 Hz and receives ``/streamer/markers``
   (one thread that wakes once a tick to send and drain; arrival is each datagram's kernel receive timestamp,
   see ``run_streams``); the same sender and receiver measure, in the same run, a bare relay (python-osc parses each datagram and sends it on as
   /streamer/markers, in a process of its own like the daemon), the daemon with OSC out only, and the daemon with
   every output on (OSC, VMC with the head, Live Link, and a WebSocket client reading the stream from a process of
   its own). Latency = kernel receive time - send time, one clock (``CLOCK_REALTIME``).
4. Performers: one daemon with N performers (``--performer pK=CALIB``, each fed its own ``/mocap/pK/frame``
   stream and sending to its own OSC destination), at 120 and at 240 Hz; the largest N with no frame lost and an
   end-to-end p99 under 5 ms (``--performers-at`` the counts to try). With ``--workers N``, each count runs on the
   single-process daemon and then on ``serve --workers N`` in the same run; with ``--intact`` every daemon runs
   ``--intact`` (the contractions cut back where they would tear the rig's face).
5. Stop: SIGTERM to exit, with a recorder to flush.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO / "tests" / "data" / "animface"

RELAY_SOURCE = r"""
import asyncio, sys
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import AsyncIOOSCUDPServer
from pythonosc.osc_message_builder import OscMessageBuilder

host, port = sys.argv[1], int(sys.argv[2])

async def main():
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=(host, port))

    def relay(address, *args):
        builder = OscMessageBuilder("/streamer/markers")
        builder.add_arg(args[0], "i")
        builder.add_arg(args[1], "d")
        for value in args[2:]:
            builder.add_arg(value, "f")
        transport.sendto(builder.build().dgram)

    dispatcher = Dispatcher()
    dispatcher.map("/mocap/frame", relay)
    server = AsyncIOOSCUDPServer(("127.0.0.1", 0), dispatcher, loop)
    listen, _ = await server.create_serve_endpoint()
    print("127.0.0.1:%d" % listen.get_extra_info("sockname")[1], flush=True)
    await asyncio.Event().wait()

asyncio.run(main())
"""


def load() -> str:
    """The 1-minute load average: other work on the machine shows in every p99 below."""
    return "%.2f" % os.getloadavg()[0]


def percentiles(values_ms):
    values = np.asarray(values_ms, dtype=np.float64)
    if values.size == 0:
        return float("nan"), float("nan")
    p50, p99 = np.percentile(values, [50, 99])
    return float(p50), float(p99)


# ------------------------------------------------------------------------------------------- processing


def calibrations(take, folder: Path):
    from streamer.core.calibration import calibrate
    from streamer.formats.calibration import save_calibration
    from streamer.rigs import load_rig

    out = {}
    rig = load_rig("streamer-face")
    for rank in (8, 16):
        cal = calibrate(take, components=rank, neutral=(0, 30), rig=rig)   # the rig adapted, as `calibrate` does
        path = folder / f"jaw-r{rank}.npz"
        save_calibration(cal, path)
        out[rank] = (cal, path)
    return out


def run_side(root: Path, calibration: Path, take_path: Path, *extra) -> dict:
    """One side of the processing comparison, in a process of its own that imports only ``root``'s streamer
    (tools/process_frames.py)."""
    cmd = [sys.executable, str(REPO / "tools" / "process_frames.py"), "--root", str(root), "--calibration",
           str(calibration), "--take", str(take_path), *map(str, extra)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=REPO)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_processing(take_path: Path, cals, baseline: Path | None, rounds: int, folder: Path):
    """Pipeline.push with and without the muscle solve (rank 8 and 16, statistics running), this checkout against
    the peer checkout (``--baseline``) in the same run: the two sides alternate ``rounds`` times and the table
    shows each side's median over the rounds. Tight loop, and cold (one frame every 16 ms, 600 frames: the process
    sleeps between frames as a 60 Hz daemon does). Results: the peer's and ours, element by element."""
    sides = [("this checkout", REPO)] + ([("peer " + baseline.name, baseline)] if baseline else [])
    print("\n## Per-frame processing (Pipeline.push, JawMoCap, 41 markers, statistics running)\n")
    print(f"Each figure: the median over {rounds} alternating runs of each side; ratio = peer / this.\n")
    print("| rank | solve | loop | side | p50 ms | p99 ms | max ms | residual sum | ratio p50 | ratio p99 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for rank, (cal, path) in cals.items():
        for solve in (False, True):
            for loop, extra in (("tight", ()), ("cold 60 Hz", ("--interval-ms", 16, "--frames", 600))):
                if loop != "tight" and rank != 8:
                    continue
                args = (*extra, *(["--solve"] if solve else []))
                runs = {name: [] for name, _ in sides}
                for _ in range(rounds):
                    for name, root in sides:
                        runs[name].append(run_side(root, path, take_path, *args))
                median = {name: {k: float(np.median([r[k] for r in rs])) for k in rs[0]} for name, rs in runs.items()}
                ours = median["this checkout"]
                for name, _ in sides:
                    m = median[name]
                    ratio = (f"{m['p50_ms'] / ours['p50_ms']:.2f} | {m['p99_ms'] / ours['p99_ms']:.2f}"
                             if name != "this checkout" else "| ")
                    print(f"| {rank} | {'yes' if solve else 'no'} | {loop} | {name} | {m['p50_ms']:.3f} |"
                          f" {m['p99_ms']:.3f} | {m['max_ms']:.3f} | {m.get('residual_sum', float('nan')):.6g} |"
                          f" {ratio} |")
                rows.append((rank, solve, loop, median))
    if baseline:
        # The same result: both sides' outputs frame by frame (rank 8, solve on, tight loop).
        saved = {}
        for name, root in sides:
            saved[name] = folder / f"{name.replace(' ', '_')}.npz"
            run_side(root, cals[8][1], take_path, "--solve", "--save", saved[name])
        a, b = (np.load(saved[name]) for name, _ in sides)
        print("\nSame result (rank 8, solve on): largest difference this checkout - peer over the take:"
              f" markers {np.nanmax(np.abs(a['exaggerated'] - b['exaggerated'])):.2e} mm,"
              f" weights {np.nanmax(np.abs(a['weights'] - b['weights'])):.2e},"
              f" contractions {np.nanmax(np.abs(a['contractions'] - b['contractions'])):.2e};"
              f" residual sum {a['residual'].sum():.9g} vs {b['residual'].sum():.9g}")
    print(f"\nLoad average after: {load()}.")
    return rows


def bench_codec(take):
    from pythonosc.osc_message import OscMessage
    from pythonosc.osc_message_builder import OscMessageBuilder

    from streamer.formats import osc

    frame = take.frames[100]
    builder = OscMessageBuilder("/mocap/frame")
    builder.add_arg(100, "i")
    builder.add_arg(1.5, "d")
    for v in frame.reshape(-1):
        builder.add_arg(float(v), "f")
    datagram = builder.build().dgram
    decoder = osc.FrameDecoder(take.markers)
    from streamer.formats.osc_layouts import TypedLayout

    encoder = TypedLayout(take.markers)

    def ours_decode():
        decoder.decode(osc.parse_datagram(datagram)[0])

    def theirs_decode():
        message = OscMessage(datagram)
        np.array(message.params[2:], dtype=np.float64).reshape(-1, 3)

    def ours_encode():
        encoder.markers(100, 1.5, frame)

    def theirs_encode():
        b = OscMessageBuilder("/streamer/markers")
        b.add_arg(100, "i")
        b.add_arg(1.5, "d")
        for v in frame.reshape(-1).tolist():
            b.add_arg(v, "f")
        b.build().dgram

    def per_call_us(fn, n=3000):
        fn()
        start = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - start) / n * 1e6

    print("\n## OSC codec, one frame of 41 markers (µs per call)\n")
    print("| step | streamer.formats.osc | python-osc |")
    print("|---|---|---|")
    print(f"| decode /mocap/frame to (K, 3) | {per_call_us(ours_decode):.1f} | {per_call_us(theirs_decode):.1f} |")
    print(f"| encode /streamer/markers | {per_call_us(ours_encode):.1f} | {per_call_us(theirs_encode):.1f} |")


# ------------------------------------------------------------------------------------------- latency


WS_READER_SOURCE = r"""
import asyncio, sys
from websockets.asyncio.client import connect

async def main():
    async with connect(sys.argv[1], max_size=None, compression=None) as connection:
        print("ready", flush=True)
        async for _ in connection:
            pass

asyncio.run(main())
"""


def start_daemon(calibration, out_port: int, rig: bool = True, extra=(), performers: int = 0,
                 realtime: bool = False, workers: int = 1):
    """``streamer serve`` in a process of its own: one performer from ``calibration``, or ``performers`` of them
    (p0, p1, ... each with the same calibration file and its own OSC destination, ``out_port`` + k)."""
    cmd = [sys.executable, "-m", "streamer", "-q", "serve", "--stats", "frozen", "--osc-in", "127.0.0.1:0",
           "--ws", "127.0.0.1:0"]
    if performers:
        for k in range(performers):
            cmd += ["--performer", f"p{k}={calibration}", "--osc-out", f"127.0.0.1:{out_port[k]}?performer=p{k}"]
    else:
        cmd += ["-c", str(calibration), "--osc-out", f"127.0.0.1:{out_port}"]
    if rig:
        cmd += ["--rig", "streamer-face"]
    if realtime:
        cmd += ["--realtime"]
    if workers != 1:
        cmd += ["--workers", str(workers)]
    proc = subprocess.Popen([*cmd, *extra], stdout=subprocess.PIPE, text=True, cwd=REPO)
    line = proc.stdout.readline()
    if not line:
        raise SystemExit("the daemon did not start")
    listening = json.loads(line)
    host, port = listening["osc_in"].rsplit(":", 1)
    proc.status_url = f"http://{listening['ws']}/status"
    proc.ws = listening["ws"]
    return proc, (host, int(port))


def start_ws_reader(ws: str):
    """A WebSocket client reading the daemon's stream, in a process of its own (a preview page's load)."""
    proc = subprocess.Popen([sys.executable, "-c", WS_READER_SOURCE, f"ws://{ws}/stream"], stdout=subprocess.PIPE,
                            text=True, cwd=REPO)
    if proc.stdout.readline().strip() != "ready":
        raise SystemExit("the WebSocket reader did not connect")
    return proc


def daemon_status(proc) -> dict:
    import urllib.request

    with urllib.request.urlopen(proc.status_url, timeout=5) as response:
        return json.loads(response.read())


def start_relay(out_port: int):
    proc = subprocess.Popen([sys.executable, "-c", RELAY_SOURCE, "127.0.0.1", str(out_port)],
                            stdout=subprocess.PIPE, text=True)
    host, port = proc.stdout.readline().strip().rsplit(":", 1)
    return proc, (host, int(port))


def frame_datagrams(take, n_frames: int, address: str = "/mocap/frame"):
    """n_frames ``address`` datagrams (the take looped), numbered 0.. ."""
    from streamer.formats import osc

    head = osc.message_header(address, "id" + "f" * (3 * take.n_markers))
    frames = take.frames.astype(">f4")
    return [head + struct.pack(">id", i, i / take.rate) + frames[i % take.n_frames].tobytes() for i in range(n_frames)]


def run_streams(targets, rx_socks, datagrams, rate, sinks=()):
    """Send ``datagrams[j]`` to ``targets[j]`` at ``rate`` Hz (all streams in step) while receiving each stream's
    markers on ``rx_socks[j]``; ``sinks`` are other outputs' sockets, drained and otherwise ignored.

    Arrival is the kernel's receive timestamp of each datagram (``SO_TIMESTAMPNS``, taken when the datagram reaches
    the receiving socket), and the send time is read from the same clock (``CLOCK_REALTIME``) just before each
    ``sendto``. So the benchmark does not wake for every datagram: it wakes at each tick, sends, drains what has
    arrived, and sleeps to the next; what it measures is the daemon's delivery, not how soon this process was
    scheduled to read it. (Woken per datagram, at 16 performers and 240 Hz this process took 7,680 wake-ups a second
    at a priority above the daemon's, each preempting a worker on its core.)

    Returns per stream (latencies in ms, frames received)."""
    n = len(datagrams[0])
    interval = 1.0 / rate
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent_at = [np.zeros(n, dtype=np.int64) for _ in targets]
    got_at = [np.full(n, -1, dtype=np.int64) for _ in targets]
    for sock in rx_socks:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    streams = [(sock, j) for j, sock in enumerate(rx_socks)] + [(sock, None) for sock in sinks]
    clock, wall_ns = time.perf_counter, time.time_ns
    ancillary = socket.CMSG_SPACE(16)
    start = clock() + 0.05
    k = 0
    drain_until = None

    def drain():
        for sock, j in streams:
            while True:
                try:
                    data, cmsgs, _, _ = sock.recvmsg(65536, ancillary)
                except BlockingIOError:
                    break
                if j is None:
                    continue
                number = _markers_frame_number(data)
                if number is None or not 0 <= number < n or got_at[j][number] >= 0:
                    continue
                for level, kind, payload in cmsgs:
                    if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                        seconds, nanoseconds = struct.unpack("qq", payload[:16])
                        got_at[j][number] = seconds * 1_000_000_000 + nanoseconds

    while True:
        now = clock()
        if k < n:
            due = start + k * interval
            if now >= due:
                for j, target in enumerate(targets):
                    sent_at[j][k] = wall_ns()
                    tx.sendto(datagrams[j][k], target)
                k += 1
                drain()
                continue
            time.sleep(due - now)
        else:
            if drain_until is None:
                drain_until = now + 0.5
            if now >= drain_until:
                drain()
                break
            time.sleep(min(interval, drain_until - now))
            drain()
    tx.close()
    out = []
    for j in range(len(targets)):
        ok = got_at[j] >= 0
        out.append(((got_at[j][ok] - sent_at[j][ok]) / 1e6, int(ok.sum())))
    return out


#: ``SO_TIMESTAMPNS`` (Linux; Python's socket module does not name it).
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


def _markers_frame_number(datagram: bytes) -> int | None:
    """The int32 frame number of a /streamer[/NAME]/markers message (after its address and type tags), or None
    for any other message."""
    end = datagram.find(b"\x00")
    if end < 0 or not datagram[:end].endswith(b"/markers") or not datagram.startswith(b"/streamer/"):
        return None
    tags_start = (end + 4) & ~3
    tags_end = datagram.index(b"\x00", tags_start)
    return struct.unpack_from(">i", datagram, (tags_end + 4) & ~3)[0]


def receiver():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    return sock


def stop(proc):
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def bench_latency(take, calibration: Path, seconds: float, realtime: bool = False):
    sides = ("relay", "daemon, OSC", "daemon, every output")
    rows = []
    for rate in (60, 120, 240):
        n = int(rate * seconds)
        datagrams = frame_datagrams(take, n)
        results, inside = {}, {}
        for name in sides:
            rx = receiver()
            sinks = [receiver(), receiver()] if name == "daemon, every output" else []
            reader = None
            if name == "relay":
                proc, target = start_relay(rx.getsockname()[1])
            else:
                extra = ()
                if sinks:
                    extra = ("--vmc-out", f"127.0.0.1:{sinks[0].getsockname()[1]}",
                             "--livelink-out", f"127.0.0.1:{sinks[1].getsockname()[1]}")
                proc, target = start_daemon(calibration, rx.getsockname()[1], extra=extra, realtime=realtime)
                if sinks:
                    reader = start_ws_reader(proc.ws)
            try:
                time.sleep(0.3)
                [(lat, got)] = run_streams([target], [rx], [datagrams], rate, sinks)
                if name != "relay":
                    status = daemon_status(proc)
                    inside[name] = (status["latency_ms"], status["clients"])
            finally:
                if reader is not None:
                    reader.kill()
                    reader.wait()
                stop(proc)
                for sock in (rx, *sinks):
                    sock.close()
            results[name] = (percentiles(lat), n - got)
        rows.append((rate, n, results, inside))
    print(f"\n## End-to-end latency, /mocap/frame sent -> /streamer/markers received ({seconds:g} s per rate)\n")
    print(f"Daemon: JawMoCap calibration rank 8, muscle solve on (rig streamer-face), --stats frozen"
          f"{', --realtime' if realtime else ''}; every output: OSC, VMC with the head and Live Link to sockets of "
          f"this process, and a WebSocket client reading /stream in a process of its own.\n")
    print("| rate Hz | frames | relay p50 / p99 ms | daemon, OSC p50 / p99 ms | daemon, every output p50 / p99 ms "
          "| lost (relay, OSC, every) | added p50 ms (OSC, every) | added p99 ms (OSC, every) |")
    print("|---|---|---|---|---|---|---|---|")
    for rate, n, results, _ in rows:
        (r50, r99), rl = results["relay"]
        (o50, o99), ol = results["daemon, OSC"]
        (e50, e99), el = results["daemon, every output"]
        print(f"| {rate} | {n} | {r50:.3f} / {r99:.3f} | {o50:.3f} / {o99:.3f} | {e50:.3f} / {e99:.3f} | {rl}, {ol}, "
              f"{el} | {o50 - r50:.3f}, {e50 - r50:.3f} | {o99 - r99:.3f}, {e99 - r99:.3f} |")
    print(f"\nLoad average after: {load()}.")
    print("\nInside the daemon (its /status): processing (Pipeline.push and the muscle solve), and datagram read ->"
          " last /streamer/markers datagram sent (the markers go out before the solve).\n")
    print("| rate Hz | daemon | WebSocket clients | processing p50 ms | processing p99 ms | read to markers sent p50 ms "
          "| p99 ms |")
    print("|---|---|---|---|---|---|---|")
    for rate, _, _, inside in rows:
        for name, (latency, clients) in inside.items():
            p, e = latency["processing"], latency["end_to_end"]
            print(f"| {rate} | {name} | {clients} | {p['p50']:.3f} | {p['p99']:.3f} | {e['p50']:.3f} | "
                  f"{e['p99']:.3f} |")
    return rows


def process_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def daemon_processes(pid: int) -> list[int]:
    """The daemon's process and its children (serve --workers' workers), from /proc."""
    children = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            children += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return [pid, *children]


def bench_performers(take, calibration: Path, seconds: float, counts, rate: int, realtime: bool = False,
                     workers: int = 1, intact: bool = False):
    """N performers at ``rate`` for ``seconds``, each count run on the single-process daemon (the peer) and, with
    ``workers`` above 1, on ``serve --workers`` right after it, in the same run; a side stops at its first count
    that loses a frame or has a p99 of 5 ms or more. With ``intact``, the daemons run ``--intact`` (each frame's
    contractions cut back where they would tear the rig's face)."""
    sides = [("single process", 1)] + ([(f"--workers {workers}", workers)] if workers != 1 else [])
    print(f"\n## Performers at {rate} Hz (N performers, muscle solve on each, {seconds:g} s per run"
          f"{', --realtime' if realtime else ''}{', --intact' if intact else ''})\n")
    print("| performers | daemon | frames sent | lost frames | p50 ms | p99 ms | daemon's processing p99 ms "
          "(worst performer) | daemon's read to markers sent p99 ms (worst) | CPU, cores busy (front; each worker) "
          "| load before |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    n = int(rate * seconds)
    best = {name: 0 for name, _ in sides}
    failed = set()
    for count in counts:
        for name, side_workers in sides:
            if name in failed:
                continue
            # One performer is the daemon's plain case (/mocap/frame); several send /mocap/NAME/frame each.
            streams = [frame_datagrams(take, n, "/mocap/frame" if count == 1 else f"/mocap/p{k}/frame")
                       for k in range(count)]
            rxs = [receiver() for _ in range(count)]
            before = load()
            proc, target = start_daemon(calibration, [rx.getsockname()[1] for rx in rxs], performers=count,
                                        realtime=realtime, workers=side_workers,
                                        extra=("--intact",) if intact else ())
            try:
                time.sleep(0.5)
                pids = daemon_processes(proc.pid)
                cpu_before, wall_before = [process_cpu_seconds(p) for p in pids], time.perf_counter()
                results = run_streams([target] * count, rxs, streams, rate)
                wall = time.perf_counter() - wall_before
                busy = [(process_cpu_seconds(p) - b) / wall for p, b in zip(pids, cpu_before)]
                status = daemon_status(proc)
            finally:
                stop(proc)
                for rx in rxs:
                    rx.close()
            lost = sum(n - got for _, got in results)
            p50, p99 = percentiles(np.concatenate([lat for lat, _ in results]))
            def worst(kind):
                values = [p["latency_ms"][kind]["p99"] for p in status["performers"].values()]
                value = max((v for v in values if v is not None), default=None)
                return "-" if value is None else f"{value:.3f}"

            print(f"| {count} | {name} | {count * n:,} | {lost} | {p50:.3f} | {p99:.3f} | {worst('processing')} | "
                  f"{worst('end_to_end')} | {busy[0]:.2f}{''.join(f'; {b:.2f}' for b in busy[1:])} | {before} |",
                  flush=True)
            if lost or p99 >= 5.0:
                failed.add(name)
            else:
                best[name] = count
        if len(failed) == len(sides):
            break
    for name, _ in sides:
        print(f"\nMost performers sustained at {rate} Hz with no loss and p99 under 5 ms, {name}: {best[name]}")
    print(f"(load average after: {load()})")
    return best


def bench_stop(take, calibration: Path, folder: Path):
    rx = receiver()
    proc, target = start_daemon(calibration, rx.getsockname()[1], extra=("--record", str(folder / "rec.npz")))
    try:
        datagrams = frame_datagrams(take, 600)
        run_streams([target], [rx], [datagrams], 240)
        start = time.perf_counter()
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
        seconds = time.perf_counter() - start
    finally:
        if proc.poll() is None:
            proc.kill()
        rx.close()
    print(f"\n## Stop\n\nSIGTERM to exit, with 600 recorded frames flushed to a take: {seconds * 1e3:.0f} ms "
          f"(exit status {proc.returncode}, take written: {(folder / 'rec.npz').exists()})")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder with JawMoCap.c3d")
    parser.add_argument("--seconds", type=float, default=4.0, help="seconds of stream per latency measurement")
    parser.add_argument("--performers-at", default="1,2,4,6,8,10,12,14,16",
                        help="performer counts to try, in order, until one fails")
    parser.add_argument("--realtime", action="store_true", help="run the daemons with serve --realtime")
    parser.add_argument("--workers", type=int, default=1,
                        help="performers part: also run serve --workers N beside the single-process daemon")
    parser.add_argument("--performer-seconds", type=float,
                        help="seconds of stream per performers run (default: --seconds)")
    parser.add_argument("--rates", default="120,240", help="performers part: the rates to try")
    parser.add_argument("--intact", action="store_true", help="performers part: the daemons run --intact")
    parser.add_argument("--skip", default="", help="comma-separated parts to skip: processing,codec,latency,"
                                                    "performers,stop")
    parser.add_argument("--baseline", type=Path, help="peer checkout for the processing part (today's code, e.g. "
                                                      "git worktree add ../perf-baseline 7475aeb)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating runs of each side (processing)")
    args = parser.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    from streamer.formats.takes import read_take

    jaw = args.data / "JawMoCap.c3d"
    if not jaw.exists():
        raise SystemExit(f"{jaw} not found (the benchmark runs on the real AnimFace take)")
    take = read_take(jaw)
    print(f"# bench_daemon: {os.cpu_count()} CPUs, Python {sys.version.split()[0]}, OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}, load average before: {load()}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        cals = calibrations(take, folder)
        if "processing" not in skip:
            bench_processing(jaw, cals, args.baseline, args.rounds, folder)
        if "codec" not in skip:
            bench_codec(take)
        if "latency" not in skip:
            bench_latency(take, cals[8][1], args.seconds, args.realtime)
        if "performers" not in skip:
            counts = [int(c) for c in args.performers_at.split(",")]
            for rate in (int(r) for r in args.rates.split(",")):
                bench_performers(take, cals[8][1], args.performer_seconds or args.seconds, counts, rate,
                                 args.realtime, args.workers, args.intact)
        if "stop" not in skip:
            bench_stop(take, cals[8][1], folder)


if __name__ == "__main__":
    main()
