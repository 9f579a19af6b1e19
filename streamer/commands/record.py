"""``streamer record``: write a take file from what a daemon streams on OSC (``/streamer/markers``; from a daemon
with several performers one take each, ``/streamer/NAME/markers``), or from a capture system's raw input
(``--from natnet://...`` or ``qtm://...``) through the same source the live session uses, converted by
``--input-units`` / ``--input-axes`` into the calibration's frame; one take per subject."""

from __future__ import annotations

import collections
import logging
import select
import signal
import time

NAME = "record"
HELP = ("record a take: a daemon's /streamer/markers OSC (--from HOST:PORT, its --osc-out) or a capture system's "
        "input (--from natnet://... | qtm://...)")

log = logging.getLogger("streamer.record")

#: With several performers and --frames, how long the recording waits for a performer it has not seen yet once
#: every take it has is full (each performer's frames come in datagrams of their own).
NEW_PERFORMER_GRACE_S = 1.0
#: The only performer of a daemon that streams one (on PREFIX/markers), as counts and messages name it.
ONLY_PERFORMER = "the only performer"


def add_arguments(parser) -> None:
    parser.add_argument("--from", dest="source", required=True, metavar="SOURCE",
                        help="HOST:PORT or osc://HOST:PORT to listen for a daemon's --osc-out; natnet://HOST[:PORT] "
                             "or qtm://HOST[:PORT] to record a capture system's input")
    parser.add_argument("-o", "--output", required=True, metavar="TAKE",
                        help="take file (.c3d .trc .csv .npz); for several subjects a folder ending in / or a "
                             "name with {subject}")
    parser.add_argument("--input-units", metavar="UNITS", help="natnet/qtm: units the source sends (default: natnet "
                        "m, qtm mm)")
    parser.add_argument("--input-axes", metavar="AXES", help="natnet/qtm: which source axis feeds each calibration "
                        "axis, e.g. x,-z,y (default: natnet x,y,z, qtm y,z,x)")
    parser.add_argument("--subject", action="append", metavar="NAME",
                        help="record only this subject (natnet/qtm: marker set, label prefix; a daemon's OSC: "
                             "performer); repeatable")
    parser.add_argument("--prefix", default="/streamer", metavar="PREFIX",
                        help="a daemon's OSC: the output's ?prefix= (default /streamer)")
    parser.add_argument("--label-separator", metavar="SEP", help="qtm: split labels NAME<SEP>MARKER into subjects")
    parser.add_argument("--frames", type=int, metavar="N", help="stop after N frames (in each performer's take)")
    parser.add_argument("--seconds", type=float, metavar="S", help="stop S seconds after the first frame")
    parser.add_argument("--idle", type=float, metavar="S",
                        help="stop after S seconds without a frame recorded, once started")
    parser.add_argument("--units", default="mm", help="units of the take (the calibration's; default mm)")


def run(args) -> int:
    from streamer.core.take import unit_scale
    from streamer.errors import UsageError

    # Checked before anything is recorded: a unit the take cannot have was found only at the end, the session's
    # frames left in a spool file.
    unit_scale(args.units, "mm")
    for name, value in (("--frames", args.frames), ("--seconds", args.seconds), ("--idle", args.idle)):
        if value is not None and not value > 0:
            raise UsageError(f"{name} must be above 0, got {value}")
    text = str(args.source)
    if text.startswith(("natnet://", "qtm://")):
        import asyncio

        return asyncio.run(_record_capture(args))
    if text.startswith("osc://"):
        args.source = text[len("osc://"):]
    return _record_osc(args)


async def _record_capture(args) -> int:
    import asyncio

    from streamer.capture.convert import convert, default_conversion
    from streamer.capture.sources import NatNetSource, QtmSource
    from streamer.capture.spec import parse_input
    from streamer.errors import UsageError
    from streamer.sinks import SubjectRecorders

    spec = parse_input(args.source)
    conversion = default_conversion(spec.kind, args.units, args.input_units, args.input_axes)
    takes = SubjectRecorders(str(args.output), args.units, args.subject, lambda p: convert(p, conversion))
    wanted, recorders, refused = takes.wanted, takes.recorders, takes.refused
    state = {"first": None, "last": None, "frames": 0}
    done = asyncio.Event()
    loop = asyncio.get_running_loop()

    def on_frame(frame, arrival_ns):
        if args.frames is not None and state["frames"] >= args.frames:
            return  # --frames N: exactly N, though the source delivers more before the recording stops
        takes.add(frame)
        state["frames"] += 1
        state["last"] = loop.time()
        if state["first"] is None:
            state["first"] = state["last"]
        if args.frames is not None and state["frames"] >= args.frames:
            done.set()

    if spec.kind == "natnet":
        source = NatNetSource(spec, on_frame)
    else:
        source = QtmSource(spec, on_frame, separator=args.label_separator)
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, done.set)
    print(f"recording from {spec.url}", flush=True)
    task = asyncio.create_task(source.run())
    try:
        while not done.is_set() and not task.done():
            await asyncio.sleep(0.05)
            now = loop.time()
            if args.seconds is not None and state["first"] is not None and now - state["first"] >= args.seconds:
                break
            if args.idle is not None and state["last"] is not None and now - state["last"] >= args.idle:
                break
    finally:
        source.stop()
        await task
        takes.close()
    if not recorders:
        log.warning("no frames arrived from %s; nothing written", spec.url)
    if refused:
        log.warning("frames not recorded: %s", ", ".join(f"{n}: {c}" for n, c in refused.items()))
    if source.rejected:
        log.warning("refused from the source: %s", dict(source.rejected))
    if not recorders and not wanted:
        return 0
    if wanted - set(recorders):
        raise UsageError(f"no frames of {', '.join(sorted(wanted - set(recorders)))} came from {spec.url}")
    return 0


def _record_osc(args) -> int:
    from streamer.errors import InputError, UsageError
    from streamer.formats.osc_layouts import check_prefix
    from streamer.sinks import Recorder, check_take_pattern, output_path
    from streamer.sources import OutputAssembler, drain, format_hostport, open_udp, parse_hostport

    pattern = str(args.output)
    # A daemon with several performers sends each on PREFIX/NAME/markers: one take each, by -o DIR/ or {subject}.
    several = check_take_pattern(pattern, args.subject or ())
    assembler = OutputAssembler(check_prefix(args.prefix))
    wanted = set(args.subject or ())
    host, port = parse_hostport(args.source, "--from")
    sock = open_udp(host, port)
    log.info("recording from %s to %s (Ctrl-C to stop)", format_hostport(host, sock.getsockname()[1]), args.output)
    print(f"listening {format_hostport(host, sock.getsockname()[1])}", flush=True)
    stopping = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopping.append(True))
    recorders: dict[str | None, Recorder] = {}
    refused: collections.Counter = collections.Counter()
    # --seconds runs from the first frame of anyone; --idle from the last frame recorded (frames of a performer
    # whose take is full, or not asked for, do not keep it waiting for one that stopped short of --frames).
    first_at = last_at = None
    newest_performer_at = None
    bad = 0

    def full(now: float) -> bool:
        """--frames N reached: every take has N frames, and with several performers none is still to come (the
        ones asked for with --subject, or none new for a second: each performer comes in datagrams of its own)."""
        if args.frames is None or not recorders or any(r.frames < args.frames for r in recorders.values()):
            return False
        if not several:
            return True
        if wanted:
            return wanted <= set(recorders)
        return now - newest_performer_at >= NEW_PERFORMER_GRACE_S

    try:
        while not stopping:
            now = time.monotonic()
            if args.seconds is not None and first_at is not None and now - first_at >= args.seconds:
                break
            if args.idle is not None and last_at is not None and now - last_at >= args.idle:
                break
            if full(now):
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
                for frame in frames:
                    if frame.kind != "markers":
                        continue
                    now = time.monotonic()
                    first_at = first_at or now
                    performer = frame.performer
                    who = performer or ONLY_PERFORMER          # how the counts and messages name it
                    if wanted and performer not in wanted:
                        refused[who] += 1
                        continue
                    recorder = recorders.get(performer)
                    if recorder is None:
                        if recorders and not several:
                            if who not in refused:
                                log.warning("%s not recorded: -o names one file (use DIR/ or {subject})", who)
                            refused[who] += 1
                            continue
                        names = (assembler.names("markers", performer)
                                 or tuple(f"M{i + 1}" for i in range(len(frame.values))))
                        recorder = recorders[performer] = Recorder(
                            output_path(pattern, performer or "streamer", several), names, args.units)
                        newest_performer_at = now
                        log.info("recording %s (%d markers) to %s", performer or "the performer", len(names),
                                 recorder.path)
                    if args.frames is not None and recorder.frames >= args.frames:
                        continue
                    if len(frame.values) != len(recorder.markers):
                        bad += 1
                        continue
                    recorder.write(frame.number, frame.time, frame.values)
                    last_at = now
    finally:
        sock.close()
        failed = []
        for performer, recorder in recorders.items():
            names = assembler.names("markers", performer)
            if names is not None and len(names) == len(recorder.markers):
                recorder.markers = names
            elif names is None:
                log.warning("no %s/markers/names arrived: markers are named M1..M%d",
                            assembler.prefix + (f"/{performer}" if performer else ""), len(recorder.markers))
            try:
                take = recorder.close()
            except Exception as exc:   # the spool is kept and its path logged: close the others all the same
                log.error("could not write %s: %s", recorder.path, exc)
                failed.append(recorder.path)
                continue
            log.info("wrote %d frames (%d received) to %s", take.n_frames if take else 0, recorder.frames,
                     recorder.path)
        if not recorders:
            log.warning("no frames arrived on %s/markers or %s/NAME/markers; nothing written", assembler.prefix,
                        assembler.prefix)
    if refused:
        log.warning("frames not recorded: %s", ", ".join(f"{n}: {c}" for n, c in refused.items()))
    if bad:
        log.warning("%d datagrams could not be used", bad)
    if failed:
        raise OSError(f"could not write {', '.join(map(str, failed))} (their frames are kept in spool files, "
                      f"logged above)")
    if wanted - set(recorders) and first_at is not None:
        only = (f" (the daemon streams one performer, on {assembler.prefix}/markers)"
                if ONLY_PERFORMER in refused else "")
        raise UsageError(f"no frames of {', '.join(sorted(wanted - set(recorders)))} came from {args.source}{only}")
    return 0
