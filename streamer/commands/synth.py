"""streamer synth: a synthetic performance on a rig (the built-in demo take), with its truth."""

from __future__ import annotations

import json

import numpy as np

from streamer.core.synth import SynthConfig, synthesize
from streamer.errors import UsageError
from streamer.formats.takes import write_take
from streamer.formats.truth import write_truth
from streamer.rigs import DEFAULT_RIG, load_rig
from streamer.sinks import check_record_path

NAME = "synth"
HELP = ("synthesise a performance on a rig (six expressions with attack/sustain/relaxation, every channel "
        "exercised, head motion, noise, occlusion gaps); optionally write its true contractions")


def add_arguments(p):
    p.add_argument("--rig", default=DEFAULT_RIG, help=f"rig name or folder (default {DEFAULT_RIG})")
    p.add_argument("--marker-set", default="animface", help="the rig's marker set to record (default animface)")
    p.add_argument("--seconds", type=float, default=40.0, help="length in seconds (default 40)")
    p.add_argument("--fps", type=float, default=60.0, help="frame rate in Hz (default 60)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0; same seed, same take)")
    p.add_argument("--noise", type=float, default=SynthConfig.noise_mm, metavar="MM",
                   help=f"marker noise standard deviation in mm (default {SynthConfig.noise_mm})")
    p.add_argument("--gaps", type=float, default=SynthConfig.gaps_per_marker_minute, metavar="PER_MINUTE",
                   help=f"occlusion gaps per marker per minute (default {SynthConfig.gaps_per_marker_minute})")
    p.add_argument("--head-motion", type=float, default=1.0, metavar="SCALE",
                   help="scale of the rigid head motion (default 1; 0 keeps the head still)")
    p.add_argument("-o", "--output", required=True, help="take file to write (.c3d .trc .csv .npz)")
    p.add_argument("--truth", help="NPZ to write the truth to (contractions, channels, ranges, head_pose)")


def run(args) -> int:
    rig = load_rig(args.rig)
    if not args.head_motion >= 0 or not np.isfinite(args.head_motion):
        raise UsageError(f"--head-motion must be a finite number, not negative, got {args.head_motion}")
    check_record_path(args.output)
    if args.truth:   # checked before the take is written: a bad truth path left the take without its truth
        check_record_path(args.truth, check_format=False)
    config = SynthConfig(seconds=args.seconds, fps=args.fps, seed=args.seed, noise_mm=args.noise,
                         gaps_per_marker_minute=args.gaps,
                         head_rotation_deg=SynthConfig.head_rotation_deg * args.head_motion,
                         head_translation_mm=SynthConfig.head_translation_mm * args.head_motion)
    synth = synthesize(rig, config, marker_set=args.marker_set)
    take = synth.take(rig.units, f"streamer synth --rig {rig.name} --seed {args.seed}")
    write_take(take, args.output)
    if args.truth:
        write_truth(synth, args.truth)
    print(json.dumps({
        "output": str(args.output), "truth": args.truth, "rig": rig.name, "frames": int(take.n_frames),
        "markers": int(take.n_markers), "rate": take.rate, "channels": len(synth.channels),
        "missing_fraction": round(float(np.isnan(synth.frames[..., 0]).mean()), 4),
        "expressions": [[name, int(a), int(b)] for name, a, b in synth.segments],
    }))
    return 0
