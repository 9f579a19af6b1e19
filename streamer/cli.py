"""Command line: argparse -> commands. No logic lives here.

Each command is a module in :mod:`streamer.commands` with ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Errors of the :class:`~streamer.errors.StreamerError` tree are printed as one line and give
exit status 2 (usage) or 1 (bad input); anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from streamer import __version__
from streamer.commands._common import invoke

#: Command modules, in the order ``streamer --help`` lists them.
COMMAND_MODULES = (
    "demo",
    "calibrate",
    "exaggerate",
    "report",
    "compare",
    "synth",
    "solve",
    "render",
    "serve",
    "control",
    "replay",
    "record",
)


def _load_commands():
    # Every command listed ships with the package: one that does not import is a broken install, and says so
    # with its traceback rather than vanishing from --help.
    return [importlib.import_module(f"streamer.commands.{name}") for name in COMMAND_MODULES]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="streamer", description="Exaggerate facial motion capture, live.")
    parser.add_argument("--version", action="version", version=f"streamer {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _load_commands():
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


class _StdoutThatOutlivesItsReader:
    """Standard output that, once its reader has gone (``streamer exaggerate A B C -o OUT | head -1``), drops what
    is written to it instead of raising: the command's work (files written, a server serving) goes on to its end;
    only its report goes nowhere."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._gone()
            return len(text)

    def flush(self):
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._gone()

    def _gone(self):
        try:  # Python's own flush at exit would raise again on the old descriptor
            os.dup2(os.open(os.devnull, os.O_WRONLY), self._stream.fileno())
        except (OSError, ValueError):
            pass
        self._stream = open(os.devnull, "w")

    def __getattr__(self, name):
        return getattr(self._stream, name)


def main(argv=None) -> int:
    streams = sys.stdout, sys.stderr
    if sys.stderr is None:      # started with standard error closed (2>&-): what would go there goes nowhere
        sys.stderr = open(os.devnull, "w")
    if sys.stdout is not None and not isinstance(sys.stdout, _StdoutThatOutlivesItsReader):
        sys.stdout = _StdoutThatOutlivesItsReader(sys.stdout)
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose > 1 else logging.INFO)
        logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                            stream=sys.stderr)
        if not getattr(args, "_run", None):
            parser.print_help()
            return 2
        return invoke(args.command, lambda: args._run(args))
    finally:
        # What the report left buffered goes out (or nowhere, its reader gone) through the wrapper, before the
        # caller's stream is back: Python's own flush at exit would raise on a closed pipe.
        if isinstance(sys.stdout, _StdoutThatOutlivesItsReader):
            sys.stdout.flush()
        sys.stdout, sys.stderr = streams   # a caller in the same process (a test, a script) gets its own back
