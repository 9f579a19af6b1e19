"""streamer calibrate: learn an exaggeration calibration from one or more takes of one marker set.

Besides the method's model (NMF basis, weight statistics, neutral pose), the calibration adapts the rig
(``--rig``, default the built-in one) to the performer from the same takes: each muscle's field corrected to how
this face moves (:mod:`streamer.core.adaptation`); ``solve``, ``render`` and ``serve`` then use the adapted rig.
``--no-rig-fit`` leaves the rig as built.
"""

from __future__ import annotations

import json
import sys

from streamer.commands._common import Progress, check_output_path, existing_file, frame_range, regions_for
from streamer.core.adaptation import DEFAULT_ROUNDS, DEFAULT_STRENGTH
from streamer.core.calibration import calibrate
from streamer.core.methods import DEFAULT_METHOD, METHODS
from streamer.errors import UsageError
from streamer.formats.calibration import save_calibration
from streamer.formats.takes import read_take
from streamer.rigs import load_rig

NAME = "calibrate"
HELP = "learn a calibration (NMF basis, weight statistics, neutral pose) from calibration takes"


def add_arguments(p):
    p.add_argument("takes", nargs="+", type=existing_file, metavar="TAKE", help="calibration takes (.c3d .trc .csv .npz)")
    p.add_argument("-o", "--output", required=True, help="calibration file to write (.npz)")
    p.add_argument("--method", default=DEFAULT_METHOD, choices=sorted(METHODS), help=f"exaggeration method (default {DEFAULT_METHOD})")
    p.add_argument("--components", "-r", type=int, default=8, help="NMF rank r (default 8)")
    p.add_argument("--stable", default="auto", help="skull-rigid markers: auto (default), none, or comma-separated names")
    p.add_argument("--neutral", type=frame_range, help="neutral range START:END in the first take (default: found automatically)")
    p.add_argument("--iterations", type=int, default=400, help="NMF sweep cap (default 400)")
    p.add_argument("--tol", type=float, default=1e-6, help="NMF relative-decrease tolerance (default 1e-6)")
    p.add_argument("--rig", help="rig to adapt to the performer, whose marker set also gives the regions "
                                 "(default: the built-in rig)")
    p.add_argument("--no-rig-fit", action="store_true", help="do not adapt the rig to the performer")
    p.add_argument("--rig-fit-strength", type=float, default=DEFAULT_STRENGTH,
                   help=f"how strongly the adaptation keeps the rig as built (ridge weight, default {DEFAULT_STRENGTH})")
    p.add_argument("--marker-set", help="regions for per-region rates: a marker-set file (.json, see the README) or the "
                                        "name of the rig's marker set (default: the rig's set that names every marker)")


class RigFitProgress(Progress):
    """Progress of the rig adaptation's refits, with the fit so far, on its own line after the NMF's."""

    def __init__(self, before: Progress):
        super().__init__("rig fit", DEFAULT_ROUNDS)
        self.before = before
        self.started = False

    def __call__(self, step: int, rounds: int, ratio: float) -> None:  # type: ignore[override]
        if not self.enabled:
            return
        if not self.started:
            self.before.done()                 # end the NMF's line before this one starts
            self.started = True
        print(f"\r{self.label}: {step}/{rounds} refits, fit ratio {ratio:.3f}   ", end="", file=sys.stderr,
              flush=True)

    def done(self) -> None:
        if self.started:
            print(file=sys.stderr)


def run(args) -> int:
    check_output_path(args.output, ".npz", args.takes)
    if args.iterations < 1:   # 0 wrote an unfitted basis
        raise UsageError(f"--iterations must be at least 1, got {args.iterations}")
    if not args.tol >= 0:
        raise UsageError(f"--tol must not be negative, got {args.tol}")
    takes = []
    for path in args.takes:
        take = read_take(path)
        take.meta["source"] = str(path)
        takes.append(take)
    regions = regions_for(takes[0].markers, args.rig, args.marker_set)
    rig = None if args.no_rig_fit else load_rig(args.rig)
    progress = Progress("NMF sweep", args.iterations)
    rig_progress = RigFitProgress(progress)
    cal = calibrate(
        takes, method=args.method, components=args.components, stable=args.stable, neutral=args.neutral,
        regions=regions, max_iter=args.iterations, tol=args.tol, progress=progress,
        rig=rig, rig_strength=args.rig_fit_strength, rig_progress=rig_progress,
    )
    if rig_progress.started:
        rig_progress.done()
    else:
        progress.done()
    save_calibration(cal, args.output)
    div = cal.model.divergence
    summary = {
        "output": str(args.output), "method": cal.method, "markers": len(cal.markers), "frames": cal.info["frames"],
        "components": cal.nmf.rank if METHODS[cal.method].uses_nmf else 0,
        "nmf_sweeps": cal.info["nmf_sweeps"], "divergence": float(div[-1]) if div.size else None,
        "neutral": list(cal.neutral_window), "stable": list(cal.stable_names),
        "regions": list(cal.region_names()),
        "rig_fit": cal.info.get("rig_adaptation", "off"),
    }
    if "nmf_basis_frames" in cal.info:
        summary["nmf_basis_frames"] = cal.info["nmf_basis_frames"]
    print(f"neutral pose: frames {cal.neutral_window[0]}:{cal.neutral_window[1]} of {takes[0].meta['source']}"
          f"{' (found automatically)' if args.neutral is None else ''}")
    print(f"stable markers: {', '.join(cal.stable_names) or 'none (no head stabilisation)'}")
    if "nmf_basis_frames" in cal.info:
        print(f"NMF basis learnt from {cal.info['nmf_basis_frames']} of the {cal.info['frames']} frames (a subset "
              "spanning the takes' motion); every frame weighted")
    fit = cal.info.get("rig_adaptation")
    if isinstance(fit, dict):
        subset = (f", learnt from {fit['frames']} of its {fit['take_frames']} frames"
                  if fit.get("take_frames", fit["frames"]) > fit["frames"] else "")
        print(f"rig {fit['rig']} adapted to the performer: the solve leaves {fit['fit_ratio_adapted']:.1%} of the "
              f"calibration's motion (rig as built: {fit['fit_ratio_template']:.1%}){subset}")
    elif fit:
        print(f"rig not adapted: {fit}")
    print(json.dumps(summary))
    return 0
