#!/usr/bin/env python
"""A receiver for streamer's OSC output with python-osc: prints each frame's markers and contractions.

    python tools/examples/osc_receiver.py --port 9001 [--prefix /streamer] [--count N]

Works with every layout (``typed``, ``flat``, ``channels``; see docs/engines/python.md): it maps the addresses each
one uses. Prints one JSON line per frame and part, e.g.
``{"frame": 12, "time": 0.2, "markers": {"ForeHead_M": [x, y, z], ...}}`` and ``{"frame": 12, ..., "muscles":
{"jaw": 0.1, ...}}`` (a missing marker prints as null). Stops after ``--count`` lines (default: never).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import BlockingOSCUDPServer


class Receiver:
    def __init__(self, prefix: str, count: int | None):
        self.prefix = prefix
        self.count = count
        self.printed = 0
        self.marker_names: list[str] = []
        self.channel_names: list[str] = []
        self.pending: dict = {}     # channels layout: {kind: {name: values}} of the current frame
        self.frame = None
        self.server = None

    def route(self, address, *args):
        p = self.prefix
        if not address.startswith(p + "/"):
            return
        rest = address[len(p) + 1:].split("/")
        if rest[0] == "frame" and len(rest) == 1:
            self.frame_message(address, *args)
        elif rest[0] in ("markers", "muscles"):
            if len(rest) == 1:
                self.whole(address, *args)
            elif rest[1:] == ["chunk"]:
                self.chunk(address, *args)
            elif rest[1] == "names":
                if len(rest) == 2:
                    self.names(address, *args)
                else:                                         # names/chunk: i first, i total, names
                    self.names_chunk(address, *args)
            elif len(rest) == 2:
                self.value(address, *args)

    def names_chunk(self, address, first, total, *names):
        kind = address.split("/")[-3]
        target = self.marker_names if kind == "markers" else self.channel_names
        if len(target) != total:
            target[:] = [""] * total
        target[first:first + len(names)] = names

    # -- names (every layout) --
    def names(self, address, *names):
        kind = address.split("/")[-2]
        if kind == "markers":
            self.marker_names = list(names)
        else:
            self.channel_names = list(names)

    # -- typed and flat: one message per frame part (chunks: i first, i total before the values) --
    def whole(self, address, number, time, *values):
        kind = address.rsplit("/", 1)[1]
        self.emit(kind, number, time, values)

    def chunk(self, address, number, time, first, total, *values):
        kind = address.split("/")[-2]
        width = 3 if kind == "markers" else 1
        key = (kind, number)
        parts = self.pending.setdefault(key, [None] * (total * width))
        parts[first * width:first * width + len(values)] = values
        if all(v is not None for v in parts):
            del self.pending[key]
            self.emit(kind, number, time, parts)

    # -- channels: /frame, then one address per marker or channel --
    def frame_message(self, address, number, time):
        if self.frame is not None and self.frame[0] != number:
            self.flush()
        self.frame = (number, time)

    def value(self, address, *values):
        kind, name = address.split("/")[-2:]
        self.pending.setdefault(kind, {})[name] = _xyz(values) if kind == "markers" else values[0]

    def flush(self):
        number, time = self.frame
        for kind, values in sorted(self.pending.items()):
            self.print({"frame": number, "time": time, kind: values})
        self.pending = {}

    # -- output --
    def emit(self, kind, number, time, values):
        if kind == "markers":
            names = self.marker_names or [f"marker{i}" for i in range(len(values) // 3)]
            data = {n: _xyz(values[3 * i:3 * i + 3]) for i, n in enumerate(names)}
        else:
            names = self.channel_names or [f"channel{i}" for i in range(len(values))]
            data = dict(zip(names, values))
        self.print({"frame": number, "time": time, kind: data})

    def print(self, record):
        if self.count is not None and self.printed >= self.count:
            return
        print(json.dumps(record), flush=True)
        self.printed += 1
        if self.count is not None and self.printed >= self.count:
            raise SystemExit(0)


def _xyz(values):
    return None if any(math.isnan(v) for v in values) else list(values)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=9001)
    parser.add_argument("--prefix", default="/streamer", help="the performer's address prefix")
    parser.add_argument("--count", type=int, default=None, help="stop after this many lines")
    args = parser.parse_args(argv)
    receiver = Receiver(args.prefix, args.count)
    p = args.prefix
    dispatcher = Dispatcher()
    dispatcher.set_default_handler(receiver.route)       # one router: the layouts share address stems
    server = BlockingOSCUDPServer((args.host, args.port), dispatcher)
    print(json.dumps({"listening": f"{args.host}:{server.server_address[1]}"}), flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        if receiver.frame is not None and receiver.pending:
            receiver.flush()
        server.server_close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
