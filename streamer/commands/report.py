"""``streamer report TAKE -c CALIB.npz -o DIR``: the paper's validation (Fig. 1, Fig. 2, Table 1) and the quality
figures of a calibration on a take, as PNG plots and DIR/report.md."""

from __future__ import annotations

import logging
from pathlib import Path

from streamer.commands._common import frame_range, rate_list

NAME = "report"
HELP = "the paper's figures and tables and the quality figures for a take: PNG plots and DIR/report.md"

log = logging.getLogger(__name__)


def add_arguments(parser) -> None:
    parser.add_argument("take", help="take to exaggerate and measure (.c3d .trc .csv .npz)")
    parser.add_argument("-c", "--calibration", required=True, help="calibration file (.npz) from streamer calibrate")
    parser.add_argument("-o", "--output", required=True, help="folder for report.md and the plots (made if absent)")
    parser.add_argument("--rates", type=rate_list, default=[1.0, 1.2, 1.5], metavar="T1,T2,...",
                        help="comma-separated exaggeration rates Θ (default: the paper's 1.0,1.2,1.5)")
    parser.add_argument("--neutral", metavar="START:END", type=frame_range,
                        help="re-capture the neutral pose from these frames of the take (end exclusive), as "
                             "`exaggerate --neutral` does; default: the calibration's")
    parser.add_argument("--markers", metavar="NAMES",
                        help="comma-separated markers whose curves to draw (default: the markers that move most "
                             "and the 8th most)")
    parser.add_argument("--lips", metavar="UPPER,...:LOWER,...", default="auto",
                        help="upper and lower lip markers for the lip-crossing count; 'auto' (default) recognises "
                             "them by name, 'none' skips the count")


def run(args) -> int:
    from streamer.commands._common import check_output_folder
    from streamer.formats.calibration import load_calibration

    check_output_folder(args.output)
    from streamer.formats.takes import read_take
    from streamer.report import evaluate, parse_lips, write_report

    rates = args.rates
    window = args.neutral
    calibration = load_calibration(args.calibration)
    take = read_take(args.take)
    lips = parse_lips(args.lips, calibration.markers, calibration.regions)
    names = [n.strip() for n in args.markers.split(",") if n.strip()] if args.markers else None
    if names:
        take.marker_indices(names)          # a clear error before the work, naming the unknown markers
    log.info("exaggerating %s at %s", args.take, ", ".join(f"{r:g}" for r in rates))
    evaluation = evaluate(
        take, calibration, rates, take_name=Path(args.take).name, neutral_window=window, lips=lips,
        calibrated_on=", ".join(Path(str(t)).name for t in calibration.info.get("takes", [])),
    )
    path = write_report(evaluation, args.output, curve_names=names)
    print(path)
    return 0
