"""Running a streamer command inside a tool's own process (shared by the tools that print the docs' figures)."""

from __future__ import annotations

import contextlib

from streamer.cli import main as streamer_main


def streamer(argv) -> str:
    """Run a streamer command in this process; returns its standard output (raises on a non-zero status)."""
    captured = []

    class Collect:
        def write(self, text):
            captured.append(text)

        def flush(self):
            pass

    with contextlib.redirect_stdout(Collect()):
        code = streamer_main([str(a) for a in argv])
    if code:
        raise SystemExit(f"streamer {' '.join(map(str, argv))} exited with {code}")
    return "".join(captured)
