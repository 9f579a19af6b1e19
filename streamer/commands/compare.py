"""``streamer compare TAKE [TAKE ...] --methods LIST --rates 1.0,1.2,1.5 -o DIR [--calibrate-on TAKE ...]``:
every method on every take, measured on the same figures, in one DIR/report.md with plots."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from streamer.commands._common import frame_range, rate_list, regions_for

NAME = "compare"
HELP = "exaggeration methods side by side on takes: quality figures, curves, change rate, Table 1 in DIR/report.md"

log = logging.getLogger(__name__)


def add_arguments(parser) -> None:
    parser.add_argument("takes", nargs="+", metavar="TAKE", help="takes to exaggerate (.c3d .trc .csv .npz)")
    parser.add_argument("--methods", default=None,
                        help="comma-separated methods (default: every method there is)")
    parser.add_argument("--rates", type=rate_list, default=[1.0, 1.2, 1.5], metavar="T1,T2,...", help="comma-separated rates Θ (default 1.0,1.2,1.5)")
    parser.add_argument("-o", "--output", required=True, help="folder for report.md and the plots (made if absent)")
    parser.add_argument("--calibrate-on", nargs="+", metavar="TAKE", default=None,
                        help="calibrate every method on these takes and exaggerate the others (cross-take, the "
                             "live setting); default: each take calibrates on itself (the paper's setting). "
                             "Give the TAKEs first: names after --calibrate-on belong to it")
    parser.add_argument("--components", type=int, default=8, help="NMF rank r (default 8)")
    parser.add_argument("--stable", default="auto", help="skull-rigid markers: auto (default), none, or names")
    parser.add_argument("--neutral", metavar="START:END", type=frame_range,
                        help="neutral range of each exaggerated take (end exclusive). Same-take: the calibration's "
                             "neutral range (default: found automatically). Cross-take: re-captured from the "
                             "exaggerated take (default: found automatically in it), as a performer does")
    parser.add_argument("--calibration-neutral", metavar="START:END", type=frame_range,
                        help="cross-take: neutral range in the first --calibrate-on take (default: automatic)")
    parser.add_argument("--max-iter", type=int, default=400, help="NMF iteration cap (default 400)")
    parser.add_argument("--markers", metavar="NAMES", help="comma-separated markers whose curves to draw")
    parser.add_argument("--lips", metavar="UPPER,...:LOWER,...", default="auto",
                        help="lip markers for the crossing count: auto (default, by name), none, or names")


def _timed_calibration(takes, method, args, neutral):
    from streamer.core.calibration import calibrate

    began = time.perf_counter()
    calibration = calibrate(takes, method=method, components=args.components, stable=args.stable,
                            neutral=neutral, max_iter=args.max_iter)
    return calibration, time.perf_counter() - began


def run(args) -> int:
    from streamer.commands._common import check_output_folder
    from streamer.core.calibration import auto_neutral_window

    check_output_folder(args.output)
    from streamer.core.methods import METHODS
    from streamer.errors import UsageError
    from streamer.formats.takes import read_take
    from streamer.report import evaluate, parse_lips, write_comparison

    rates = args.rates
    window = args.neutral
    calibration_window = args.calibration_neutral
    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods is not None else list(METHODS)
    if not methods:
        raise UsageError("--methods names no method")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise UsageError(f"unknown methods: {', '.join(unknown)}; known: {', '.join(METHODS)}")
    names = [n.strip() for n in args.markers.split(",") if n.strip()] if args.markers else None
    takes = [(Path(p).name, read_take(p)) for p in args.takes]
    if names:   # checked before the calibrations, which take minutes (it failed only when the figures were drawn)
        for _, take in takes:
            take.marker_indices(names)
    first_markers = takes[0][1].markers
    regions = regions_for(first_markers)          # the rig's marker set, where one fits: may name the lips
    lips = parse_lips(args.lips, first_markers, [regions.get(m, "") for m in first_markers])

    evaluations = []
    setup = [f"Methods: {', '.join(methods)}; NMF rank {args.components}, at most {args.max_iter} iterations; "
             f"skull markers: {args.stable}."]
    if args.calibrate_on:
        calibration_takes = [read_take(p) for p in args.calibrate_on]
        calibrated_on = ", ".join(Path(p).name for p in args.calibrate_on)
        setup.append(f"Cross-take: every method calibrated on {calibrated_on}; each exaggerated take's neutral pose "
                     "re-captured from its own frames (the only thing taken from it).")
        for method in methods:
            log.info("calibrating %s on %s", method, calibrated_on)
            calibration, seconds = _timed_calibration(calibration_takes, method, args, calibration_window)
            for take_name, take in takes:
                take_window = window
                if take_window is None:
                    calibration.check_markers(take.markers, take_name)
                    ordered = take.reorder(calibration.markers)
                    take_window = auto_neutral_window(ordered, calibration.stable)
                log.info("%s on %s", method, take_name)
                evaluations.append(evaluate(
                    take, calibration, rates, label=method, take_name=take_name, calibrated_on=calibrated_on,
                    neutral_window=take_window, lips=lips, calibration_seconds=seconds))
    else:
        setup.append("Same-take: every method calibrated on the take it exaggerates (the paper's setting).")
        for method in methods:
            for take_name, take in takes:
                log.info("calibrating %s on %s", method, take_name)
                calibration, seconds = _timed_calibration([take], method, args, window)
                evaluations.append(evaluate(
                    take, calibration, rates, label=method, take_name=take_name, calibrated_on=take_name,
                    lips=lips, calibration_seconds=seconds))
    order = {name: i for i, (name, _) in enumerate(takes)}
    evaluations.sort(key=lambda ev: order[ev.take_name])          # stable: methods keep their order per take
    path = write_comparison(evaluations, args.output, curve_names=names, setup_lines=setup)
    print(path)
    return 0
