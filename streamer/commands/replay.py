"""``streamer replay``: play a recorded take live: as ``/mocap/frame`` OSC to a daemon (``--to``), or as a NatNet
(Motive) or QTM RT server (``--as natnet|qtm --serve HOST:PORT``), paced by its frame times."""

from __future__ import annotations

import asyncio
import logging
import signal

NAME = "replay"
HELP = "play a take live: /mocap/frame OSC (--to), or as a NatNet or QTM RT server (--as natnet|qtm --serve)"

log = logging.getLogger("streamer.replay")


def add_arguments(parser) -> None:
    parser.add_argument("takes", nargs="+", metavar="TAKE",
                        help="take file (.c3d .trc .csv .npz); several (NatNet, QTM) stream several performers")
    parser.add_argument("--as", dest="protocol", choices=("osc", "natnet", "qtm"), default="osc",
                        help="what to play as (default osc)")
    parser.add_argument("--to", metavar="HOST:PORT", help="osc: where the daemon listens (--osc-in)")
    parser.add_argument("--serve", metavar="HOST:PORT",
                        help="natnet: command port PORT, data port PORT + 1; qtm: the RT port (0 = any free)")
    parser.add_argument("--names", metavar="A,B,...",
                        help="performer names, one per take (default: each file's name without extension); "
                             "NatNet marker-set names, QTM label prefixes")
    parser.add_argument("--wait-client", action="store_true",
                        help="natnet/qtm: start the take at its first frame once the first client is ready")
    parser.add_argument("--natnet-version", default="3.0", choices=("3.0", "4.1"),
                        help="natnet: bitstream version to announce and write (default 3.0, Motive 2.x's)")
    parser.add_argument("--label-separator", default="_", metavar="SEP",
                        help="qtm: between performer name and marker name in a label (several takes; default _)")
    parser.add_argument("--axes", metavar="AXES",
                        help="natnet/qtm: the server's axes as --input-axes names them (default: the system's own: "
                             "natnet x,y,z, qtm y,z,x); the take's axes are the calibration's")
    parser.add_argument("--speed", type=float, default=1.0, metavar="X", help="play X times faster (default 1)")
    parser.add_argument("--loop", action="store_true", help="start again at the end; numbers and times keep rising")
    parser.add_argument("--start", type=int, default=0, metavar="N", help="first frame (index into the take)")
    parser.add_argument("--frames", type=int, metavar="N", help="send at most N frames")
    parser.add_argument("--units", metavar="UNITS",
                        help="convert to these units before sending (mm, cm, m, in; natnet default m, qtm mm)")


def run(args) -> int:
    from streamer.errors import UsageError

    if args.start < 0:   # -3 played the last three frames
        raise UsageError(f"--start must not be negative, got {args.start}")
    if args.frames is not None and args.frames < 1:
        raise UsageError(f"--frames must be at least 1, got {args.frames}")
    if args.protocol == "osc":
        if len(args.takes) != 1:
            raise UsageError("OSC replay plays one take (several takes need --as natnet or --as qtm)")
        if not args.to:
            raise UsageError("--as osc needs --to HOST:PORT")
        return _run_osc(args)
    if not args.serve:
        raise UsageError(f"--as {args.protocol} needs --serve HOST:PORT")
    return asyncio.run(_run_server(args))


def _run_osc(args) -> int:
    from streamer.errors import UsageError
    from streamer.formats.takes import read_take
    from streamer.sources import Replayer, ReplaySchedule, UdpSender, parse_hostport

    take = read_take(args.takes[0])
    if args.units:
        take = take.in_units(args.units)
    if args.start:
        take = take.slice(args.start, take.n_frames)
    host, port = parse_hostport(args.to, "--to")
    if port == 0:
        raise UsageError(f"--to {args.to}: port 0 is nobody's; give the daemon's --osc-in port")
    schedule = ReplaySchedule(take, speed=args.speed, loop=args.loop)
    sender = UdpSender(host, port)
    stopping = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopping.append(True))
    replayer = Replayer(schedule, sender)
    # The units said: OSC carries none, and the daemon reads the numbers in its calibration's (--units converts).
    log.info("replaying %s: %d frames, %d markers in %s at %.4g Hz x %.4g to %s%s", args.takes[0], take.n_frames,
             take.n_markers, take.units, take.rate, args.speed, args.to, " (looping)" if args.loop else "")
    sent = replayer.run(max_frames=args.frames, stop=lambda: bool(stopping))
    sender.close()
    log.info("sent %d frames%s", sent, f" ({replayer.shifts} schedule shifts after stalls)" if replayer.shifts else "")
    if sender.errors:
        # Nobody listening yet is normal for a replay (the receiver may start later): said, not an error.
        log.warning("%d of them could not be sent (%s)", sender.errors, sender.last_error)
    return 0


def source_takes(performers, protocol: str, units: str | None, axes: str | None):
    """The takes (in the calibration's frame) turned into what ``protocol``'s server sends: its units and axes,
    the inverse of what ``--input`` of that kind converts back (so the round trip gives the take)."""
    import numpy as np

    from streamer.capture.convert import default_conversion

    out = []
    for name, take in performers:
        conversion = default_conversion(protocol, take.units, units, axes)
        to_source = np.linalg.inv(conversion.matrix)
        frames = take.frames @ to_source.T
        out.append((name, take.replace(frames=frames, units=conversion.units or take.units)))
    return out


async def _run_server(args) -> int:
    from streamer.capture.servers import NatNetReplayServer, QtmReplayServer, ReplayFrames, performers_from_takes
    from streamer.errors import UsageError
    from streamer.sources import format_hostport, parse_hostport

    names = [n.strip() for n in args.names.split(",")] if args.names else None
    performers = performers_from_takes(args.takes, names)
    if args.start:
        performers = [(n, t.slice(args.start, t.n_frames)) for n, t in performers]
    if any(t.n_frames == 0 for _, t in performers):
        raise UsageError("a take has no frames after --start")
    performers = source_takes(performers, args.protocol, args.units, args.axes)
    frames = ReplayFrames(performers, loop=args.loop)
    host, port = parse_hostport(args.serve, "--serve")
    if args.protocol == "natnet" and port == 65535:
        raise UsageError(f"--serve {args.serve}: NatNet serves on the port and the next one; 65535 has none after it")
    if args.protocol == "natnet":
        version = tuple(int(p) for p in args.natnet_version.split(".")) + (0, 0)
        server = NatNetReplayServer(frames, host, port, version=version, speed=args.speed,
                                    wait_client=args.wait_client)
    else:
        server = QtmReplayServer(frames, host, port, speed=args.speed, wait_client=args.wait_client,
                                 separator=args.label_separator)
    await server.start()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, server.stop)
    where = format_hostport(host, server.port)
    extra = f" (data port {server.data_port})" if args.protocol == "natnet" else ""
    print(f"serving {args.protocol} {where}{extra}", flush=True)
    log.info("replaying %s as %s on %s%s: %s at %.4g Hz x %.4g%s", ", ".join(args.takes), args.protocol, where, extra,
             ", ".join(f"{n} ({t.n_markers} markers, {t.n_frames} frames)" for n, t in performers), frames.rate,
             args.speed, " (waiting for a client)" if args.wait_client else "")
    try:
        sent = await server.stream(max_frames=args.frames)
        await asyncio.sleep(0.2)  # let the last frames leave before the sockets close
    finally:
        server.close()
    log.info("sent %d frames%s", sent, f"; refused {dict(server.rejected)}" if server.rejected else "")
    return 0
