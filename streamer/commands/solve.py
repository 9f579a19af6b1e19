"""streamer solve: muscle contractions per frame of an exaggerated take, on a rig.

The take is exaggerated at Θ with the calibration (the live pipeline, frame by frame, as ``streamer exaggerate``
does), and each frame's exaggerated markers, in the head's frame, are solved for the rig's contractions (bounded
least squares, every channel inside its declared range). Output: a CSV with ``frame``, ``time`` and one column per
channel; the last line printed is a JSON summary with ``frames``, ``fit_rms_mm`` (root mean square over all
observed markers and frames of the distance between the markers the solved contractions produce and the
exaggerated markers) and ``displacement_rms_mm`` (likewise between the exaggerated markers and the neutral pose),
both in the head's frame and in the take's units, over the markers the rig's marker set knows.

With ``--intact`` each frame's contractions are scaled back where the rig deformed by them would tear (folded or
stretched skin, a lid in its eyeball; :mod:`streamer.core.intact`), and the summary's ``intact_limited_frames``
counts the frames that were.

When the calibration holds a rig adaptation for this rig (``streamer calibrate`` learns one by default,
:mod:`streamer.core.adaptation`), the solve runs on the rig adapted to the performer; the summary's ``rig_fit``
says which (``adapted``, ``as built``, or why the adaptation did not apply).
"""

from __future__ import annotations

import json
import sys
import time

from streamer.commands._common import check_output_path, existing_file, frame_range
from streamer.core.adaptation import performer_rig
from streamer.core.intact import IntactSolver
from streamer.core.solve import ContractionSolver
from streamer.core.solved import fit_figures, solve_take
from streamer.core.take import unit_scale
from streamer.faces import intact_limiter
from streamer.formats.calibration import load_calibration
from streamer.formats.contractions import write_contractions
from streamer.formats.takes import read_take
from streamer.rigs import DEFAULT_RIG, load_rig

NAME = "solve"
HELP = "solve a rig's muscle contractions for each frame of an exaggerated take; writes a CSV"


def add_arguments(p):
    p.add_argument("take", type=existing_file, help="take to exaggerate and solve (.c3d .trc .csv .npz)")
    p.add_argument("-c", "--calibration", required=True, type=existing_file, help="calibration file (.npz)")
    p.add_argument("--rig", default=DEFAULT_RIG, help=f"rig name or folder (default {DEFAULT_RIG})")
    p.add_argument("--marker-set", help="the rig's marker set (default: the one sharing most markers)")
    p.add_argument("--rate", "-t", type=float, default=1.5, help="exaggeration rate Θ (default 1.5; 1 = unchanged)")
    p.add_argument("--neutral", type=frame_range, help="re-capture the neutral pose from frames START:END of this take")
    p.add_argument("--intact", action="store_true",
                   help="scale each frame's contractions back where they would tear the rig's face (the summary "
                        "counts the frames it limited)")
    p.add_argument("-o", "--output", required=True, help="contractions CSV to write")


def run(args) -> int:
    check_output_path(args.output, ".csv", (args.take, args.calibration))
    take = read_take(args.take)
    cal = load_calibration(args.calibration)
    rig, rig_fit = performer_rig(load_rig(args.rig), cal.rig_adaptation)
    if rig_fit not in ("adapted", "as built"):
        print(f"note: {rig_fit}", file=sys.stderr)
    solver = ContractionSolver(rig, cal.markers, cal.neutral, marker_set=args.marker_set)
    if args.intact:
        solver = IntactSolver(solver, intact_limiter(rig))
    started = time.perf_counter()
    solved = solve_take(take, cal, solver, args.rate, neutral=args.neutral)
    elapsed = time.perf_counter() - started
    figures = fit_figures(solved, solver)
    write_contractions(args.output, take.frame_numbers, take.times, solver.channels, solved.contractions)
    scale = unit_scale(cal.units, take.units)
    fit, disp = figures.fit_rms * scale, figures.displacement_rms * scale
    print(json.dumps({
        "output": str(args.output), "rig": rig.name, "rig_fit": rig_fit, "rate": args.rate,
        "frames": int(len(solved.contractions)), "channels": len(solver.channels),
        "markers_used": int(solver.used.sum()), "units": take.units,
        "fit_rms_mm": round(float(fit), 4), "displacement_rms_mm": round(float(disp), 4),
        "fit_ratio": round(float(fit / disp), 4) if disp > 0 else None,
        "at_upper_bound": {c: round(float(f), 3) for c, f in zip(solver.channels, figures.at_upper_bound) if f > 0.01},
        "intact_limited_frames": solver.limited if args.intact else None,
        "seconds": round(elapsed, 3),
    }))
    return 0
