"""``streamer serve``: the live daemon (marker frames in, exaggerated markers and contractions out)."""

from __future__ import annotations

import json
import sys

from streamer.errors import UsageError

NAME = "serve"
HELP = "run the live daemon: OSC marker frames in; OSC, VMC and WebSocket out; a preview page"


def _pairs(values, what: str) -> dict:
    out = {}
    for text in values or ():
        name, sep, value = text.partition("=")
        if not sep or not name:
            raise UsageError(f"{what} {text!r}: expected NAME=VALUE")
        try:
            out[name] = float(value)
        except ValueError:
            raise UsageError(f"{what} {text!r}: {value!r} is not a number") from None
    return out or None


def add_arguments(parser) -> None:
    parser.add_argument("--config", metavar="FILE.toml", help="config file (keys: docs/live.md); flags override it")
    parser.add_argument("-c", "--calibration", metavar="CALIB.npz", help="the performer's calibration")
    parser.add_argument("--performer", action="append", metavar="NAME=CALIB.npz",
                        help="one performer of several (repeatable): NAME is the performer's subject in the capture "
                             "stream (NatNet marker set, QTM label prefix) and its OSC prefix (/mocap/NAME/frame)")
    parser.add_argument("--rig", help="rig for the muscle solve and the preview's face (built-in name or folder; "
                                      "default: the rig the calibration was adapted for; 'none' for markers only)")
    parser.add_argument("--rate", type=float, metavar="THETA", help="exaggeration rate (default 1.5)")
    parser.add_argument("--intact", action="store_true", default=None,
                        help="scale each frame's muscle contractions back where they would tear the rig's face, so "
                             "engines receive an intact face (about half a millisecond a frame, a few on the frames it "
                             "cuts; live, one performer at 120 Hz a worker: see --workers)")
    parser.add_argument("--region-rate", action="append", metavar="REGION=THETA", help="rate of one region")
    parser.add_argument("--param", action="append", metavar="NAME=VALUE", help="a method parameter")
    parser.add_argument("--stats", choices=("running", "frozen"),
                        help="weight statistics: follow the performance (running, default) or keep the "
                             "calibration's (frozen: output equals `streamer exaggerate`)")
    parser.add_argument("--stats-time-constant", type=float, metavar="S",
                        help="seconds over which running statistics forget (default 30)")
    parser.add_argument("--input", metavar="URL",
                        help="where frames come from: osc://HOST:PORT (default, the same as --osc-in), "
                             "natnet://HOST[:PORT][?multicast=GROUP&interface=ADDR] (OptiTrack Motive; PORT is its "
                             "command port, 1510), qtm://HOST[:PORT] (Qualisys QTM, 22223)")
    parser.add_argument("--input-units", choices=("m", "cm", "mm"),
                        help="units the source sends (default: Motive m, QTM mm)")
    parser.add_argument("--input-axes", metavar="AXES",
                        help="which source axis feeds each calibration axis, e.g. x,-z,y (default: Motive x,y,z; "
                             "QTM y,z,x)")
    parser.add_argument("--label-separator", metavar="CHAR",
                        help="QTM: between a performer's label prefix and the marker name (default: _ with several "
                             "performers; with one, labels are taken whole)")
    parser.add_argument("--osc-in", metavar="HOST:PORT",
                        help="where OSC frames and control arrive (default 127.0.0.1:9000)")
    parser.add_argument("--allow-from", action="append", metavar="ADDRESS[/BITS]",
                        help="a network that may send frames and control over OSC (repeatable; default loopback only)")
    parser.add_argument("--control-token", metavar="TOKEN",
                        help="the token control requests must carry (default: generated and printed when listening "
                             "beyond loopback; 'off' for none)")
    parser.add_argument("--osc-out", action="append", metavar="HOST:PORT[?OPTIONS]",
                        help="send markers and contractions here (repeatable; options: layout=typed|flat|channels, "
                             "prefix=/ADDR, max_rate=HZ, performer=NAME)")
    parser.add_argument("--vmc-out", action="append", metavar="HOST:PORT[?OPTIONS]",
                        help="send the VMC protocol (blend shapes and the head) here (repeatable; needs a rig; "
                             "options: max_rate=HZ, max_bundle=BYTES, names=vrm|map, performer=NAME; names=vrm, the "
                             "default with a shipped map, capitalises the first letter as VRM expressions are "
                             "named)")
    parser.add_argument("--livelink-out", action="append", metavar="HOST:PORT[?OPTIONS]",
                        help="send what Unreal's Live Link Face source reads here (repeatable; usually port 11111; "
                             "needs a rig; options: subject=NAME, fps=HZ, max_rate=HZ, performer=NAME)")
    parser.add_argument("--vmc-map", metavar="FILE.toml",
                        help="channel -> blend shape map for VMC and Live Link: 'arkit52' (the shipped map of all "
                             "52 ARKit shapes, Live Link's default) or a file")
    parser.add_argument("--ws", metavar="HOST:PORT",
                        help="preview page, /stream and /status (default 127.0.0.1:8765; 'off' for none)")
    parser.add_argument("--allow-origin", action="append", metavar="ORIGIN",
                        help="a web origin allowed to control the daemon besides its own page (repeatable)")
    parser.add_argument("--record", metavar="TAKE", help="record the exaggerated stream to this take file")
    parser.add_argument("--client-queue", type=int, metavar="N", help="frames queued per WebSocket client")
    parser.add_argument("--client-timeout", type=float, metavar="S",
                        help="seconds a WebSocket client may go without taking a byte of what is sent to it "
                             "before it is closed (default 5)")
    parser.add_argument("--max-clients", type=int, metavar="N",
                        help="WebSocket clients served at once (default 64; more are refused)")
    parser.add_argument("--input-backlog", type=int, metavar="N",
                        help="waiting input frames beyond which the oldest are dropped (default 32)")
    parser.add_argument("--status-interval", type=float, metavar="S", help="seconds between status log lines")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="split the performers among N frame-path processes (default 1: this process alone; 0: "
                             "one per core); this process stays the front: input, page, /status")
    parser.add_argument("--realtime", action="store_true", default=None,
                        help="run the frame path at a real-time priority (Linux SCHED_RR; needs CAP_SYS_NICE or an "
                             "rtprio limit), so other processes on the machine never delay a frame")


def _performers(values):
    from pathlib import Path

    from streamer.live.config import PerformerConfig

    performers = []
    for text in values or ():
        name, sep, path = text.partition("=")
        if not sep or not name or not path:
            raise UsageError(f"--performer {text!r}: expected NAME=CALIB.npz")
        performers.append(PerformerConfig(name, Path(path)))
    return tuple(performers) or None


def config_from_args(args):
    from streamer.live.config import load_config, make_config

    file_values = load_config(args.config) if args.config else {}
    overrides = {
        "calibration": args.calibration, "performers": _performers(args.performer), "rig": args.rig,
        "rate": args.rate, "allow_from": tuple(args.allow_from) if args.allow_from else None,
        "input_units": args.input_units, "input_axes": args.input_axes, "label_separator": args.label_separator,
        "control_token": args.control_token, "max_clients": args.max_clients,
        "region_rates": _pairs(args.region_rate, "--region-rate"), "params": _pairs(args.param, "--param"),
        "stats": args.stats, "stats_time_constant": args.stats_time_constant, "osc_in": args.osc_in,
        "osc_out": tuple(args.osc_out) if args.osc_out else None,
        "vmc_out": tuple(args.vmc_out) if args.vmc_out else None,
        "livelink_out": tuple(args.livelink_out) if args.livelink_out else None,
        "vmc_map": args.vmc_map, "allowed_origins": tuple(args.allow_origin) if args.allow_origin else None,
        "record": args.record, "client_queue": args.client_queue, "client_timeout": args.client_timeout,
        "input_backlog": args.input_backlog,
        "status_interval": args.status_interval, "input": args.input, "ws": args.ws, "realtime": args.realtime,
        "workers": args.workers, "intact": args.intact,
    }
    return make_config(file_values, overrides)


def run(args) -> int:
    import logging

    from streamer.core.compiled import warm_up
    from streamer.daemon import serve
    from streamer.live import outputs

    config = config_from_args(args)
    # The per-frame kernels compile on first use (about a minute on a fresh install, a second from the cache):
    # before listening, so the first live frame is not the one that pays for it. Said first: nothing listens yet.
    logger = logging.getLogger("streamer.serve")
    logger.info("loading the per-frame kernels (a second from the cache; about a minute to compile them after an "
                "install or update); not listening yet")
    seconds = warm_up()
    outputs.warm_up()
    logger.info("per-frame kernels ready in %.1f s", seconds)

    def ready(listening):
        # One machine-readable line on standard output, for scripts (and tests) that start the daemon.
        print(json.dumps({"event": "listening", **listening}), flush=True)
        if "ws" in listening:
            token = listening.get("control_token")
            print(f"preview: http://{listening['ws']}/" + (f"?token={token}" if token else ""), file=sys.stderr,
                  flush=True)

    serve(config, ready)
    return 0
