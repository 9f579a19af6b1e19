"""``streamer record``: write what a daemon streams on OSC (``/streamer/markers``) to a take file."""

from __future__ import annotations

import logging
import select
import signal
import time

NAME = "record"
HELP = "record a daemon's /streamer/markers OSC stream to a take file (point its --osc-out here)"

log = logging.getLogger("streamer.record")


def add_arguments(parser) -> None:
    parser.add_argument("--from", dest="source", required=True, metavar="HOST:PORT",
                        help="where to listen (the daemon's --osc-out)")
    parser.add_argument("-o", "--output", required=True, metavar="TAKE", help="take file (.c3d .trc .csv .npz)")
    parser.add_argument("--frames", type=int, metavar="N", help="stop after N frames")
    parser.add_argument("--seconds", type=float, metavar="S", help="stop S seconds after the first frame")
    parser.add_argument("--idle", type=float, metavar="S", help="stop after S seconds without frames, once started")
    parser.add_argument("--units", default="mm", help="units of the stream (the calibration's; default mm)")


def run(args) -> int:
    from streamer.errors import InputError
    from streamer.sinks import Recorder, check_record_path
    from streamer.sources import OutputAssembler, drain, format_hostport, open_udp, parse_hostport

    check_record_path(args.output)  # the recorder itself starts at the first frame: refuse a bad path now
    host, port = parse_hostport(args.source, "--from")
    sock = open_udp(host, port)
    log.info("recording from %s to %s (Ctrl-C to stop)", format_hostport(host, sock.getsockname()[1]), args.output)
    print(f"listening {format_hostport(host, sock.getsockname()[1])}", flush=True)
    stopping = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopping.append(True))
    assembler = OutputAssembler()
    recorder = None
    first_at = last_at = None
    bad = 0
    try:
        while not stopping:
            now = time.monotonic()
            if args.seconds is not None and first_at is not None and now - first_at >= args.seconds:
                break
            if args.idle is not None and last_at is not None and now - last_at >= args.idle:
                break
            ready, _, _ = select.select([sock], [], [], 0.1)
            if not ready:
                continue
            for datagram in drain(sock, 256):
                try:
                    frames = assembler.feed(datagram.data)
                except InputError:
                    bad += 1
                    continue
                for kind, number, t, values in frames:
                    if kind != "markers":
                        continue
                    if recorder is None:
                        names = assembler.marker_names or tuple(f"M{i + 1}" for i in range(len(values)))
                        recorder = Recorder(args.output, names, args.units)
                        first_at = time.monotonic()
                    if len(values) != len(recorder.markers):
                        bad += 1
                        continue
                    recorder.write(number, t, values)
                    last_at = time.monotonic()
                if args.frames is not None and recorder is not None and recorder.frames >= args.frames:
                    stopping.append(True)
                    break
    finally:
        sock.close()
        if recorder is not None:
            names = assembler.marker_names
            if names is not None and len(names) == len(recorder.markers):
                recorder.markers = names
            elif names is None:
                log.warning("no /streamer/markers/names arrived: markers are named M1..M%d", len(recorder.markers))
            take = recorder.close()
            log.info("wrote %d frames (%d received) to %s", take.n_frames if take else 0, recorder.frames,
                     args.output)
        else:
            log.warning("no frames arrived; nothing written")
    if bad:
        log.warning("%d datagrams could not be used", bad)
    return 0
