"""Argument parsing helpers shared by the commands."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

from streamer.errors import InputError, StreamerError, UsageError

log = logging.getLogger(__name__)


def invoke(command: str, run) -> int:
    """``run()``'s exit status, with the package's own errors printed as one line: status 2 for bad usage, 1 for
    bad input. A file the command cannot write (a folder in the way, no permission, a full disk) is one line too,
    status 1 (standard output's reader leaving is no error at all: see ``streamer.cli``). Anything else is a bug
    and keeps its traceback."""
    try:
        return int(run() or 0)
    except UsageError as exc:
        _say(f"streamer {command}: error: {exc}")
        return 2
    except (InputError, StreamerError) as exc:
        _say(f"streamer {command}: error: {exc}")
        return 1
    except KeyboardInterrupt:
        return 130
    except OSError as exc:
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        _say(f"streamer {command}: error: {where}{exc.strerror or exc or type(exc).__name__}")
        return 1


def check_output_path(output, suffix: str, inputs=()) -> Path:
    """``output`` as a path, refused (:class:`UsageError`) unless it ends in ``suffix`` and is none of ``inputs``:
    a command that wrote its result over its own input (``calibrate take.c3d -o take.c3d``) destroyed the take."""
    path = Path(output)
    if path.suffix.lower() != suffix:
        raise UsageError(f"-o {output}: the output must be a {suffix} file")
    for given in inputs:
        try:
            same = path.resolve() == Path(given).resolve()
        except OSError:
            same = False
        if same:
            raise UsageError(f"-o {output} is one of the inputs: it would be overwritten")
    return path


def check_output_folder(output) -> Path:
    """``output`` as a folder to write into, refused (:class:`UsageError`) before any work when a file is in its
    place (the report, written after the whole evaluation, then failed on it)."""
    path = Path(output)
    if path.exists() and not path.is_dir():
        raise UsageError(f"-o {output}: a file is there; the output is a folder")
    return path


def _say(text: str) -> None:
    """A line on standard error, if there is one (``2>&-`` closes it)."""
    if sys.stderr is not None:
        try:
            print(text, file=sys.stderr)
        except (OSError, ValueError):
            pass


def stderr_is_terminal() -> bool:
    """Whether standard error is a terminal (False when it is closed: ``2>&-``)."""
    try:
        return sys.stderr is not None and sys.stderr.isatty()
    except (OSError, ValueError):
        return False


def frame_range(text: str) -> tuple[int, int]:
    """``START:END`` (frames, end exclusive) -> (start, end)."""
    try:
        start_s, end_s = text.split(":")
        start, end = int(start_s), int(end_s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END frames (end exclusive), got {text!r}") from None
    if start < 0 or end <= start:
        raise argparse.ArgumentTypeError(f"need 0 <= START < END, got {text!r}")
    return start, end


def rate_list(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated rates, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("no rates given")
    return values


def region_rate(text: str, form: str = "REGION=THETA") -> tuple[str, float]:
    """``REGION=THETA`` (or, for ``form``, another ``NAME=NUMBER``)."""
    name, sep, value = text.partition("=")
    try:
        if not sep or not name:
            raise ValueError
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}") from None


def param_value(text: str) -> tuple[str, float]:
    """``NAME=VALUE``, a method parameter."""
    return region_rate(text, "NAME=VALUE (a method parameter and a number)")


def existing_file(text: str) -> Path:
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return path


def regions_for(markers, rig_name=None, marker_set: str | None = None) -> dict[str, str]:
    """Marker -> region: from a marker-set file (``marker_set`` is a path to a .json file), from the rig's marker
    set of that name, or from the rig's first marker set that names every marker.

    Returns an empty mapping when no rig is available or no marker set fits (regions are then unavailable).
    """
    from streamer.formats.markerset import read_marker_set
    from streamer.rigs import load_rig

    if marker_set is not None and marker_set.lower().endswith(".json"):
        regions = read_marker_set(Path(marker_set))
        unknown = sorted(set(markers) - set(regions))
        if unknown:
            raise UsageError(f"{marker_set} gives no region for {len(unknown)} of the take's markers: "
                             f"{', '.join(unknown[:8])}{' ...' if len(unknown) > 8 else ''}")
        return regions

    try:
        rig = load_rig(rig_name)
    except StreamerError as exc:
        if rig_name is not None or marker_set is not None:
            raise
        # Regions are optional when nobody asked for a rig; a damaged built-in rig is still worth a warning.
        log.warning("no regions from the built-in rig: %s", exc)
        return {}
    sets = getattr(rig, "marker_sets", {}) or {}
    if marker_set is not None:
        if marker_set not in sets:
            raise UsageError(f"rig has no marker set {marker_set!r}; it has: {', '.join(sets) or 'none'}")
        chosen = [sets[marker_set]]
    else:
        chosen = [s for s in sets.values() if set(markers) <= set(s.names)]
    if not chosen:
        return {}
    points = chosen[0]
    return {name: region for name, region in zip(points.names, points.regions) if region}


class Progress:
    """One-line progress on stderr for long work, at most every ``interval`` seconds; silent when not a TTY
    unless ``always``."""

    def __init__(self, label: str, total: int | None = None, interval: float = 0.5, always: bool = False):
        self.label = label
        self.total = total
        self.interval = interval
        self.enabled = always or stderr_is_terminal()
        self._last = 0.0

    def __call__(self, step: int, value: float | None = None) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < self.interval and (self.total is None or step < self.total):
            return
        self._last = now
        total = f"/{self.total}" if self.total else ""
        extra = f"  D = {value:.6g}" if value is not None else ""
        print(f"\r{self.label}: {step}{total}{extra}   ", end="", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.enabled:
            print(file=sys.stderr)
