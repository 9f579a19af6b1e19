"""``streamer render``: faces rendered offscreen (pyrender on EGL or OSMesa; no display or GPU needed).

Sources (one of):

* ``TAKE`` (marker take: .c3d .trc .csv .npz) or ``--synth`` (the built-in synthetic performance): exaggerated at
  each rate with the calibration (``-c CALIB.npz``; without it the take is calibrated on itself, the paper's
  setting), contractions solved on the first rig, and carried to further rigs by channel name.
* ``--contractions CSV``: contractions per frame as ``streamer solve`` writes them (``frame``, ``time``, one column
  per channel).
* ``--preset NAME``: one of the rig's expression presets (``rest`` for the rest face).

Drives (``--drive``, for a TAKE or ``--synth``): ``markers`` (default) warps the rig's mesh through the exaggerated
markers themselves (:mod:`streamer.core.warp`: every marker point on its marker, what the performer did, times Θ);
``muscles`` deforms it by the solved contractions (what engines receive). Rigs carried by channel name are always
drawn from the first rig's contractions.

Modes: ``--grid`` (the seed paper's Fig. 3: rows = the six expressions, columns = Θ, one block per rig; for a take
whose frames are guessed and do not match the expressions closely, rows = each region's largest moment),
``--frame N`` (one PNG) and ``--frames START:END`` (an image folder, or a video when ``-o`` ends in a video
suffix). Frame numbers are 0-based indices into the take or CSV, END exclusive.
"""

from __future__ import annotations

import json
import logging
import math
import re
import time
from pathlib import Path

import numpy as np

from streamer import faces, render
from streamer.commands._common import frame_range, rate_list
from streamer.core.adaptation import performer_rig
from streamer.core.calibration import calibrate
from streamer.core.synth import SynthConfig, synthesize
from streamer.errors import UsageError
from streamer.formats.calibration import load_calibration
from streamer.formats.contractions import read_contractions
from streamer.formats.takes import read_take
from streamer.formats.truth import read_truth
from streamer.rigs import load_rig

log = logging.getLogger(__name__)

NAME = "render"
HELP = ("render faces offscreen (EGL or OSMesa): the expressions x Θ grid of the seed's Fig. 3 (--grid), one frame "
        "(--frame N) or a sequence to an image folder or video (--frames START:END)")

DEFAULT_RATES = (1.0, 1.2, 1.5)
DEFAULT_CELL = (200, 240)
DEFAULT_FRAME = (480, 560)


EXAMPLES = """examples:
  streamer render --synth --grid -o grid.png                       # Fig. 3 on the built-in performance
  streamer render --synth --grid --rig streamer-face --rig tests/data/waters-simpleface -o grid.png
  streamer render take.c3d -c calib.npz --grid --expression-frames smile=209,pucker=823 -o grid.png
  streamer render take.c3d -c calib.npz --rate 1.5 --frame 388 --markers -o frame.png
  streamer render take.c3d -c calib.npz --drive muscles --grid -o grid.png   # the solved contractions' faces
  streamer render take.c3d -c calib.npz --frames 300:420 -o clip.mp4  # or clip.gif, or a folder
  streamer render --contractions contractions.csv --frames 0:120 -o frames/
  streamer render --rig tests/data/waters-simpleface --preset Happiness -o happy.png

The whole take is exaggerated and solved in order (the live pipeline's state depends on every earlier frame),
whichever frames are drawn. Rigs after the first that lack the take's marker set are driven by the first rig's
contractions, by channel name, as the same fraction of each channel's declared range."""


def add_arguments(parser):
    import argparse

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EXAMPLES
    src = parser.add_argument_group("source (one of)")
    src.add_argument("take", nargs="?", metavar="TAKE",
                     help="marker take (.c3d .trc .csv .npz) to exaggerate, solve and render")
    src.add_argument("--synth", action="store_true",
                     help="the built-in synthetic performance (as `streamer synth` makes it) instead of a take")
    src.add_argument("--contractions", metavar="CSV",
                     help="contractions per frame from `streamer solve` (columns frame, time, one per channel)")
    src.add_argument("--preset", metavar="NAME",
                     help="an expression preset of the first rig ('rest' = rest face; --list-presets shows them)")
    src.add_argument("--list-presets", action="store_true", help="print each rig's expression presets and exit")

    mode = parser.add_argument_group("mode (one of; default --grid for a take or --synth, else --frame 0)")
    modes = mode.add_mutually_exclusive_group()
    modes.add_argument("--grid", action="store_true",
                       help="rows = the six expressions, columns = the --rates, one block per --rig; -o PNG")
    modes.add_argument("--frame", type=int, metavar="N", help="frame N (0-based) to one PNG")
    modes.add_argument("--frames", metavar="START:END", type=frame_range,
                       help="frames START..END-1 to -o: a folder of PNGs, or a video if -o ends in "
                            f"{', '.join(render.VIDEO_SUFFIXES)} (.gif needs no ffmpeg)")

    take = parser.add_argument_group("take and synth options")
    take.add_argument("-c", "--calibration", metavar="CALIB.npz",
                      help="calibration to exaggerate with (default: calibrate on the take itself)")
    take.add_argument("--neutral", type=frame_range, metavar="START:END",
                      help="re-capture the neutral pose from these frames of the take (as `streamer exaggerate`)")
    take.add_argument("--drive", choices=faces.DRIVES, default=faces.DEFAULT_DRIVE,
                      help="markers (default): the mesh warped through the exaggerated markers, exact at each; "
                           "muscles: the mesh deformed by the solved contractions")
    take.add_argument("--intact", action="store_true",
                      help="--drive muscles: each frame's contractions scaled back where they would tear the "
                           "face, so the picture needs no hold (as `streamer solve --intact`)")
    take.add_argument("--rate", type=float, default=1.5, metavar="THETA",
                      help="exaggeration rate for --frame/--frames (default 1.5)")
    take.add_argument("--rates", type=rate_list, default=list(DEFAULT_RATES), metavar="T1,T2,...",
                      help="the grid's columns (default 1.0,1.2,1.5)")
    take.add_argument("--expression-frames", metavar="NAME=N,...",
                      help="which frame shows each expression (default: the peaks of --synth or --truth, else a "
                           "guess, marked ≈: the frame whose solved contractions point most nearly the rig's preset's way)")
    take.add_argument("--truth", metavar="TRUTH.npz",
                      help="for a take made by `streamer synth --truth`: the grid's rows at each expression's peak")
    take.add_argument("--seed", type=int, default=0, help="--synth: random seed (default 0)")
    take.add_argument("--seconds", type=float, default=None, help="--synth: length (default: synth's)")

    look = parser.add_argument_group("picture")
    look.add_argument("--rig", action="append", metavar="RIG",
                      help="built-in rig name, rig folder or Waters SimpleFace folder; repeat for more face "
                           "models side by side (default: the project's rig)")
    look.add_argument("--view", choices=tuple(render.VIEWS), default="front", help="camera (default front)")
    look.add_argument("--size", metavar="WxH",
                      help=f"pixels per face (default {DEFAULT_CELL[0]}x{DEFAULT_CELL[1]} in a grid, "
                           f"{DEFAULT_FRAME[0]}x{DEFAULT_FRAME[1]} otherwise)")
    look.add_argument("--markers", action="store_true",
                      help="draw markers: original (blue) and exaggerated (orange) for takes; the rig's marker "
                           "set on the deformed face otherwise")
    look.add_argument("--marker-size", type=float, default=render.RenderStyle().marker_radius, metavar="F",
                      help="marker radius as a fraction of the face's largest extent (default %(default)g)")
    look.add_argument("--fps", type=float, default=None, help="video frame rate (default: the source's)")
    look.add_argument("--gl", choices=("auto", *render.PLATFORMS), default="auto",
                      help="offscreen GL platform (default auto: PYOPENGL_PLATFORM if set, else EGL if it draws, "
                           "else OSMesa)")
    parser.add_argument("-o", "--output", metavar="OUT", help="PNG, image folder or video")


# ------------------------------------------------------------------------------------------------ parsing


def parse_size(text: str | None, default: tuple[int, int]) -> tuple[int, int]:
    if text is None:
        return default
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise UsageError(f"--size must be WIDTHxHEIGHT in pixels, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def parse_expression_frames(text: str | None) -> dict[str, int]:
    if not text:
        return {}
    out = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        if not sep or not value.strip().isdigit():
            raise UsageError(f"--expression-frames wants NAME=FRAME pairs, got {item!r}")
        out[name.strip().lower()] = int(value)
    return out


def load_rigs(specs):
    return [load_rig(spec) for spec in (specs or [None])]


# ------------------------------------------------------------------------------------------------ takes


def load_source_take(args, rigs):
    """(take, calibration, label, expression frames or None) for a TAKE or --synth."""
    expression_frames = None
    if args.synth:
        config = SynthConfig(seed=args.seed, **({"seconds": args.seconds} if args.seconds is not None else {}))
        synth = synthesize(rigs[0], config)
        take = synth.take(rigs[0].units, f"streamer synth --rig {rigs[0].name} --seed {args.seed}")
        label = f"synth (seed {args.seed})"
        expression_frames = faces.expression_peaks(synth.segments, synth.contractions, synth.ranges)
    else:
        take = read_take(args.take)
        label = Path(args.take).stem
        if args.truth:
            expression_frames = faces.truth_expression_frames(read_truth(args.truth))
    if args.calibration:
        calibration = load_calibration(args.calibration)
    else:
        log.info("no calibration given: calibrating on %s itself (the paper's setting), adapting rig %s",
                 label, rigs[0].name)
        calibration = calibrate(take, rig=rigs[0] if faces.can_solve(rigs[0], take.markers) else None)
    return take, calibration, label, expression_frames


def adapted_to(rig, calibration):
    """``rig`` adapted to the calibration's performer when the calibration holds an adaptation for it."""
    rig, status = performer_rig(rig, calibration.rig_adaptation)
    log.info("rig %s: %s", rig.name, status)
    return rig


def render_take(args, rigs, mode, out, view, platform) -> int:
    started = time.perf_counter()
    take, calibration, label, expression_frames = load_source_take(args, rigs)
    rigs = [adapted_to(rig, calibration) for rig in rigs]
    rates = list(args.rates) if mode == "grid" else [args.rate]
    if args.intact and args.drive != "muscles":
        raise UsageError("--intact changes the solved contractions, which only --drive muscles draws")
    take_faces = faces.solve_faces(take, calibration, rigs, rates, args.neutral, drive=args.drive,
                                   intact=args.intact)
    report = {"output": str(out), "source": label, "method": calibration.method, "drive": args.drive,
              "intact": bool(args.intact),
              "rates": rates,
              "rigs": [r.name for r in rigs],
              "carried_by_channel_name": [r.name for r, f in zip(rigs, take_faces.faces[rates[0]]) if not f.solved]}
    if mode == "grid":
        first = take_faces.faces[1.0 if 1.0 in take_faces.faces else rates[0]][0].solved
        frames, match = faces.choose_expression_frames(parse_expression_frames(args.expression_frames),
                                                       expression_frames, rigs[0], first.contractions)
        moments = None
        if match is not None:
            report["expression_match"] = match
            log.info("expression frames guessed from the rig's presets: %s", frames)
            if not faces.expressions_match(match):
                # Not the six expressions: show what the take does, each region at its furthest from neutral.
                moments = faces.region_moments(first.original_head, first.neutral, calibration.regions, take.rate)
                if moments:
                    frames = {region: frame for region, (frame, _) in moments.items()}
                    report["region_moments"] = {r: {"frame": f, "distance": round(d, 2)}
                                                for r, (f, d) in moments.items()}
                    log.info("expression guesses match at most %.2f: rows are the regions' largest moments %s",
                             max(match.values()), frames)
                else:
                    moments = None
        bad = {n: f for n, f in frames.items() if not 0 <= f < take.n_frames}
        if bad:
            raise UsageError(f"expression frames outside the take's {take.n_frames} frames: {bad}")
        if moments is None:
            rows = [n for n in faces.EXPRESSIONS if n in frames] + [n for n in frames if n not in faces.EXPRESSIONS]
        else:
            rows = list(frames)
        if not rows:
            raise UsageError("no expression frames: give --expression-frames NAME=FRAME,...")
        width, height = parse_size(args.size, DEFAULT_CELL)
        with render.FaceRenderer(width, height, style=_style(args), platform=platform) as renderer:
            blocks = faces.grid_blocks(renderer, take_faces, [frames[n] for n in rows], rates, view, args.markers)
        if moments is not None:
            row_labels = [f"{n.capitalize()} peak\nframe {frames[n]}" for n in rows]
            what = "region peaks"
        else:
            # A guessed frame is marked as such: the take may not hold that expression at all.
            row_labels = [f"{'≈ ' if match is not None else ''}{n.capitalize()}\nframe {frames[n]}" for n in rows]
            what = "expressions"
        grid = render.compose_grid(blocks, row_labels, [render.theta_label(t) for t in rates],
                                   group_labels=[r.name for r in rigs],
                                   title=f"{label}: {what} by Θ ({calibration.method}, {args.drive})")
        render.save_png(grid, out)
        report["rows"] = "region moments" if moments is not None else "expressions"
        report["expression_frames"] = {n: int(frames[n]) for n in rows}
    else:
        span = (args.frame, args.frame + 1) if mode == "frame" else args.frames
        if span[1] > take.n_frames:
            raise UsageError(f"{label} has {take.n_frames} frames; asked for {span[0]}:{span[1]}")
        size = parse_size(args.size, DEFAULT_FRAME)
        with render.FaceRenderer(*size, style=_style(args), platform=platform) as renderer:
            images = faces.sequence_images(renderer, take_faces, rates[0], span, view, args.markers)
        _write(images, out, mode, span, args.fps or take.rate, quiet=True)
        report["frames"] = list(span)
    report["seconds"] = round(time.perf_counter() - started, 2)
    print(json.dumps(report))
    return 0


# ------------------------------------------------------------------------------------------------ run


def _style(args) -> render.RenderStyle:
    if not (0 < args.marker_size < 0.2):
        raise UsageError(f"--marker-size must be a small positive fraction, got {args.marker_size}")
    return render.RenderStyle(marker_radius=args.marker_size)


def _check_output(args, mode):
    if not args.output:
        raise UsageError("-o OUT is required")
    out = Path(args.output)
    if mode in ("grid", "frame") and out.suffix.lower() != ".png":
        raise UsageError(f"--{mode} writes a PNG; -o must end in .png, got {out}")
    if mode == "frames" and out.suffix and out.suffix.lower() not in render.VIDEO_SUFFIXES:
        raise UsageError(f"--frames writes a folder (no suffix) or a video ({', '.join(render.VIDEO_SUFFIXES)}); "
                         f"got {out}")
    return out


def run(args) -> int:
    # (0 was taken as "not given", the source's rate used; -3 refused only when the video was written)
    if args.fps is not None and not (math.isfinite(args.fps) and args.fps > 0):
        raise UsageError(f"--fps must be a positive number, got {args.fps}")
    sources = [s for s, on in (("take", args.take), ("synth", args.synth), ("contractions", args.contractions),
                               ("preset", args.preset)) if on]
    rigs = load_rigs(args.rig)
    if args.list_presets:
        for rig in rigs:
            print(f"{rig.name}: {', '.join(['rest', *rig.expressions])}")
        return 0
    if len(sources) > 1:
        raise UsageError(f"give one source, got {', '.join(sources)}")
    if not sources:
        raise UsageError("nothing to render: give a TAKE, --synth, --contractions CSV or --preset NAME")
    source = sources[0]
    mode = "grid" if args.grid else "frames" if args.frames else "frame" if args.frame is not None else None
    if mode is None:
        mode = "grid" if source in ("take", "synth") else "frame"
    if args.frame is not None and args.frame < 0:
        raise UsageError(f"--frame must be 0 or more, got {args.frame}")
    out = _check_output(args, mode)
    view = render.view_named(args.view)
    platform = None if args.gl == "auto" else args.gl

    if source == "preset":
        if mode != "frame" or (args.frame not in (None, 0)):
            raise UsageError("--preset renders one picture (no --grid or --frames)")
        width, height = parse_size(args.size, DEFAULT_FRAME)
        with render.FaceRenderer(width, height, style=_style(args), platform=platform) as renderer:
            images = [faces.render_scenes(renderer, rig, [faces.rig_scene(
                rig, faces.preset_contractions(rig, args.preset), args.markers)], view) for rig in rigs]
            render.save_png(faces.side_by_side(images, rigs)[0], out)
        print(out)
        return 0

    if source == "contractions":
        recorded = read_contractions(args.contractions)
        channels, times, q = recorded.channels, recorded.times, recorded.values
        if mode == "grid":
            raise UsageError("--grid needs a TAKE or --synth (the contractions file has no Θ columns)")
        span = (args.frame, args.frame + 1) if mode == "frame" else args.frames
        if span[1] > len(q):
            raise UsageError(f"{args.contractions} has {len(q)} frames; asked for {span[0]}:{span[1]}")
        maps = [faces.channel_map(channels, rig) for rig in rigs]
        for rig, cmap in zip(rigs, maps):
            if cmap.dropped:
                log.info("rig %s has no channel %s; ignored", rig.name, ", ".join(cmap.dropped))
        fps = args.fps or (1.0 / float(np.median(np.diff(times))) if len(times) > 1 and np.all(np.diff(times) > 0)
                           else 30.0)
        size = parse_size(args.size, DEFAULT_FRAME)
        with render.FaceRenderer(*size, style=_style(args), platform=platform) as renderer:
            per_rig = [faces.render_scenes(renderer, rig, [faces.rig_scene(rig, cmap.apply(q[i]), args.markers)
                                                           for i in range(*span)], view)
                       for rig, cmap in zip(rigs, maps)]
            images = faces.side_by_side(per_rig, rigs)
        return _write(images, out, mode, span, fps)

    return render_take(args, rigs, mode, out, view, platform)


def _write(images, out: Path, mode: str, span, fps: float, quiet: bool = False) -> int:
    if mode == "frame":
        render.save_png(images[0], out)
    elif out.suffix:
        render.write_video(images, out, fps)
    else:
        render.write_image_folder(images, out, first_number=span[0])
    if not quiet:
        print(out)
    return 0
