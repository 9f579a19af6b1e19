"""``streamer control``: send control requests to a running daemon over OSC (from a script, a stage-side laptop).

It sends through python-osc, the OSC library most users' own scripts use, so what it sends is what theirs would:
an independent encoder against the daemon's strict decoder.
"""

from __future__ import annotations

from streamer.errors import UsageError

NAME = "control"
HELP = "send control requests to a running daemon over OSC (rate, region rates, neutral capture, parameters)"

EPILOG = """examples:
  streamer control 127.0.0.1:9000 --rate 1.3
  streamer control 127.0.0.1:9000 --region-rate mouth=1.6 --region-rate brows=1.0
  streamer control 127.0.0.1:9000 --clear-region-rate mouth        # mouth follows --rate again
  streamer control 10.0.0.5:9000 --neutral 60 --performer alice --token TOKEN
"""


def add_arguments(parser) -> None:
    parser.epilog = EPILOG
    parser.formatter_class = __import__("argparse").RawDescriptionHelpFormatter
    parser.add_argument("daemon", metavar="HOST:PORT", help="the daemon's OSC input (its --osc-in)")
    parser.add_argument("--rate", type=float, metavar="THETA", help="the exaggeration rate")
    parser.add_argument("--region-rate", action="append", metavar="REGION=THETA", help="one region's rate")
    parser.add_argument("--clear-region-rate", action="append", metavar="REGION",
                        help="the region follows the global rate again")
    parser.add_argument("--neutral", type=int, metavar="FRAMES", help="capture the neutral pose from the next frames")
    parser.add_argument("--param", action="append", metavar="NAME=VALUE", help="a method parameter")
    parser.add_argument("--output", action="append", metavar="NAME=on|off", help="switch an output on or off")
    parser.add_argument("--performer", help="which performer; with several, everything but --rate needs it (a rate "
                        "without it goes to every performer)")
    parser.add_argument("--token", help="the daemon's control token (needed when it listens beyond loopback)")


def messages(args) -> list[tuple[str, list]]:
    """(address, arguments) of every request asked for, in order."""
    from streamer.commands.serve import _pairs
    from streamer.core.pipeline import check_rate

    prefix = "/streamer" + (f"/{args.performer}" if args.performer else "")
    out = []
    # Checked as the daemon checks them, so that a value it would refuse is an error here, not "sent".
    if args.rate is not None:
        out.append((f"{prefix}/rate", [check_rate(args.rate, "--rate")]))
    for region, value in (_pairs(args.region_rate, "--region-rate") or {}).items():
        out.append((f"{prefix}/rate/{region}", [check_rate(value, f"--region-rate {region}")]))
    for region in args.clear_region_rate or ():
        if not region or "/" in region:
            raise UsageError(f"--clear-region-rate {region!r}: expected a region's name")
        out.append((f"{prefix}/rate/{region}", []))
    if args.neutral is not None:
        if args.neutral < 1:
            raise UsageError("--neutral takes a positive number of frames")
        out.append((f"{prefix}/neutral", [int(args.neutral)]))
    for name, value in (_pairs(args.param, "--param") or {}).items():
        out.append((f"{prefix}/param/{name}", [value]))
    for text in args.output or ():
        name, sep, state = text.rpartition("=")
        if not sep or state not in ("on", "off"):
            raise UsageError(f"--output {text!r}: expected NAME=on or NAME=off")
        out.append((f"{prefix}/output", [name, 1 if state == "on" else 0]))
    if not out:
        raise UsageError("nothing to send: give --rate, --region-rate, --clear-region-rate, --neutral, --param or "
                         "--output")
    if args.token:
        out = [(address, [*values, args.token]) for address, values in out]
    return out


def run(args) -> int:
    import sys

    from pythonosc.udp_client import SimpleUDPClient

    from streamer.live.config import parse_hostport

    host, port = parse_hostport(args.daemon, "daemon")
    if port == 0:
        raise UsageError(f"daemon {args.daemon!r}: port 0 is no daemon's; give its --osc-in port")
    requests = messages(args)
    try:
        client = SimpleUDPClient(host, port)
    except OSError as exc:   # a name that does not resolve (socket.gaierror is an OSError)
        raise UsageError(f"daemon {args.daemon!r}: {exc.strerror or exc}") from None
    for address, values in requests:
        client.send_message(address, values)
        shown = values[:-1] if args.token else values  # the token is not for the terminal's scrollback
        print(f"sent {address} {' '.join(map(str, shown))}".rstrip())
    # Said, because "sent" is all OSC can tell: nothing comes back over UDP, not even whether a daemon listens.
    print("(OSC has no reply: a request the daemon refuses is logged by it and counted in its /status, under "
          "rejected)", file=sys.stderr)
    return 0
