"""streamer exaggerate: exaggerate a recorded take, frame by frame, with the live pipeline."""

from __future__ import annotations

import json
import os
import signal
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from streamer.commands._common import Progress, existing_file, frame_range, param_value, region_rate
from streamer.core.pipeline import exaggerate_take
from streamer.errors import InputError, StreamerError, UsageError
from streamer.formats.calibration import load_calibration
from streamer.formats.takes import read_take, write_take

NAME = "exaggerate"
HELP = "exaggerate a take with a calibration; output format from -o's extension (.c3d .trc .csv .npz)"


def add_arguments(p):
    p.add_argument("take", type=existing_file, nargs="+",
                   help="take(s) to exaggerate; with several, -o is a folder and each output keeps its take's name")
    p.add_argument("-c", "--calibration", required=True, type=existing_file, help="calibration file (.npz)")
    p.add_argument("--rate", "-t", type=float, default=1.5, help="exaggeration rate Θ (default 1.5; 1 = unchanged)")
    p.add_argument("--region-rate", type=region_rate, action="append", default=[], metavar="REGION=THETA",
                   help="rate for one region's markers (repeatable), e.g. --region-rate brows=1.0")
    p.add_argument("-o", "--output", required=True, help="output take (a folder when several takes are given)")
    p.add_argument("--jobs", "-j", type=int, default=1,
                   help="takes exaggerated at once, each in a process of its own (default 1; 0 = one per core)")
    p.add_argument("--neutral", type=frame_range, help="re-capture the neutral pose from frames START:END of this take")
    p.add_argument("--stats", choices=("frozen", "running"), default="frozen", help="weight statistics (default frozen)")
    p.add_argument("--fill-gaps", action="store_true", help="fill missing markers from the basis instead of leaving them missing")
    p.add_argument("--param", action="append", default=[], type=param_value, metavar="NAME=VALUE",
                   help="override a method parameter (e.g. full_at=0.6)")


def exaggerate_file(take_path, calibration_path, output_path, rate, region_rates, neutral, stats, fill_gaps,
                    params, show_progress: bool = False) -> dict:
    """One take, file to file: the unit of work ``--jobs`` spreads over processes (and what an engine such as Ray or
    Dask would map over a take library). Returns the summary line's fields. ``show_progress``: a line on a
    terminal's standard error while the take is exaggerated."""
    take = read_take(take_path)
    cal = load_calibration(calibration_path)
    progress = Progress(f"exaggerating {Path(take_path).name}", take.n_frames) if show_progress else None
    started = time.perf_counter()
    out = exaggerate_take(take, cal, rate, region_rates=region_rates, neutral=neutral, stats=stats,
                          fill_gaps=fill_gaps, params=params, progress=progress)
    if progress is not None:
        progress.done()
    elapsed = time.perf_counter() - started
    write_take(out, output_path)
    return {"output": str(output_path), "frames": out.n_frames, "method": cal.method, "rate": rate,
            "seconds": round(elapsed, 3), "fps": round(out.n_frames / max(elapsed, 1e-9), 1)}


def run(args) -> int:
    takes = list(args.take)
    if args.jobs < 0:
        raise UsageError(f"--jobs must be 0 (one per core) or more, got {args.jobs}")
    if len(takes) == 1:
        outputs = [args.output]
    else:
        folder = Path(args.output)
        if folder.exists() and not folder.is_dir():
            raise UsageError(f"{folder}: with several takes, -o must be a folder")
        names = [Path(t).name for t in takes]
        if len(set(names)) < len(names):
            raise UsageError("several takes share a file name; their outputs would overwrite each other")
        folder.mkdir(parents=True, exist_ok=True)
        outputs = [folder / name for name in names]
    inputs = {Path(t).resolve() for t in takes} | {Path(args.calibration).resolve()}
    for output in outputs:   # ``-o`` the takes' own folder wrote every output over its take
        if Path(output).resolve() in inputs:
            raise UsageError(f"{output} is one of the inputs: it would be overwritten (write to another folder)")
    options = (args.rate, dict(args.region_rate), args.neutral, args.stats, args.fill_gaps, dict(args.param) or None)
    jobs = min(len(takes), args.jobs or os.cpu_count() or 1)
    if jobs <= 1:
        for take, output in zip(takes, outputs):
            print(json.dumps(exaggerate_file(take, args.calibration, output, *options, show_progress=True)),
                  flush=True)
        return 0
    failures = []
    # The workers leave Ctrl-C to this process (else each prints its own traceback), which cancels the takes not
    # started yet and lets the ones under way finish (each is written whole, atomically): a Ctrl-C once let every
    # queued take be written before the command ended.
    pool = ProcessPoolExecutor(max_workers=jobs, initializer=_ignore_interrupts)
    futures = []
    reported = set()
    try:
        futures = [pool.submit(_job, take, args.calibration, output, *options) for take, output in zip(takes, outputs)]
        for future in futures:
            summary, problem = future.result()
            reported.add(future)
            if problem is None:
                print(json.dumps(summary), flush=True)
            else:
                failures.append(problem)
    except BaseException:
        # A second Ctrl-C while the takes under way finish would leave the pool half shut (and hang the exit).
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            pool.shutdown(cancel_futures=True)
        finally:
            signal.signal(signal.SIGINT, previous)
        for future in futures:   # what was written after all is said, so the user knows which outputs exist
            if future not in reported and future.done() and not future.cancelled() and future.exception() is None:
                summary, problem = future.result()
                if problem is None:
                    print(json.dumps(summary), flush=True)
        raise
    pool.shutdown()
    if failures:
        # The other takes are written; the error names the first failure (and how many there were), and is a usage
        # error (status 2) if that one was, as it is without --jobs.
        more = f" (and {len(failures) - 1} more)" if len(failures) > 1 else ""
        usage, problem = failures[0]
        raise (UsageError if usage else InputError)(f"{problem}{more}")
    return 0


def _ignore_interrupts() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _job(*args):
    """:func:`exaggerate_file` in a worker process: a bad take comes back as its one-line message (the project's
    errors do not all survive pickling), so the other takes still finish."""
    try:
        return exaggerate_file(*args), None
    except StreamerError as exc:
        return None, (isinstance(exc, UsageError), str(exc))
