"""``streamer render``: faces rendered offscreen (pyrender on EGL or OSMesa; no display or GPU needed).

Sources (one of):

* ``TAKE`` (marker take: .c3d .trc .csv .npz) or ``--synth`` (the built-in synthetic performance): exaggerated at
  each rate with the calibration (``-c CALIB.npz``; without it the take is calibrated on itself, the paper's
  setting), contractions solved on the first rig, and carried to further rigs by channel name.
* ``--contractions CSV``: contractions per frame as ``streamer solve`` writes them (``frame``, ``time``, one column
  per channel).
* ``--preset NAME``: one of the rig's expression presets (``rest`` for the rest face).

Modes: ``--grid`` (the seed paper's Fig. 3: rows = the six expressions, columns = Θ, one block per rig),
``--frame N`` (one PNG) and ``--frames START:END`` (an image folder, or a video when ``-o`` ends in a video
suffix). Frame numbers are 0-based indices into the take or CSV, END exclusive.
"""

from __future__ import annotations

import csv
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from streamer import render
from streamer.commands._common import frame_range, rate_list
from streamer.errors import InputError, UsageError

log = logging.getLogger(__name__)

NAME = "render"
HELP = ("render faces offscreen (EGL or OSMesa): the expressions x Θ grid of the seed's Fig. 3 (--grid), one frame "
        "(--frame N) or a sequence to an image folder or video (--frames START:END)")

#: The six universal expressions, the grid's rows, in the seed paper's order of discussion.
EXPRESSIONS = ("surprise", "fear", "disgust", "anger", "happiness", "sadness")
DEFAULT_RATES = (1.0, 1.2, 1.5)
DEFAULT_CELL = (200, 240)
DEFAULT_FRAME = (480, 560)
#: Exaggerated markers are drawn smaller than the captured ones and a little nearer the camera: where they coincide
#: (Θ = 1, or a marker the method leaves alone) an orange dot sits inside a blue ring instead of the two fighting
#: for the same pixels.
EXAGGERATED_MARKER_SCALE = 0.7


class TruthFileError(InputError):
    """A synth truth file cannot be read: names the file and the problem."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        super().__init__(f"{path}: {problem}")


class ContractionsFileError(InputError):
    """A contractions CSV cannot be read: names the file and the problem."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        super().__init__(f"{path}: {problem}")


EXAMPLES = """examples:
  streamer render --synth --grid -o grid.png                       # Fig. 3 on the built-in performance
  streamer render --synth --grid --rig streamer-face --rig tests/data/waters-simpleface -o grid.png
  streamer render take.c3d -c calib.npz --grid --expression-frames smile=209,pucker=823 -o grid.png
  streamer render take.c3d -c calib.npz --rate 1.5 --frame 388 --markers -o frame.png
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


# ------------------------------------------------------------------------------------------------ rigs


def _norm(name: str) -> str:
    """Channel names compared loosely: case, spaces, underscores and the book's "Labi"/"Labii" spelling aside."""
    return re.sub(r"[^a-z0-9]", "", name.lower()).replace("labii", "labi").replace("corrugator", "corigator")


@dataclass(frozen=True, eq=False)
class ChannelMap:
    """How contractions in ``source`` channel order become one rig's: ``target[i] = source[index[i]]`` where
    ``index[i] >= 0``, else the rig's low end (the rig has a channel the source lacks). With ``source_ranges``
    (C_source, 2) a value moves as the same fraction of each rig's declared range (face models differ in how much
    contraction makes how much motion; their declared ranges are each one's useful span). ``dropped`` are source
    channels the rig does not have, ``missing`` the rig's channels the source lacks."""

    index: np.ndarray
    dropped: tuple[str, ...]
    missing: tuple[str, ...]
    target_ranges: np.ndarray | None = None
    source_ranges: np.ndarray | None = None

    def apply(self, contractions: np.ndarray) -> np.ndarray:
        """(..., C_source) -> (..., C_target)."""
        q = np.asarray(contractions, dtype=np.float64)
        have = self.index >= 0
        if self.source_ranges is not None and self.target_ranges is not None:
            low, span = self.source_ranges[:, 0], np.ptp(self.source_ranges, axis=1)
            fraction = (q - low) / np.where(span > 0, span, 1.0)
            t_low, t_span = self.target_ranges[:, 0], np.ptp(self.target_ranges, axis=1)
            out = np.broadcast_to(t_low, q.shape[:-1] + (len(self.index),)).copy()
            out[..., have] = t_low[have] + fraction[..., self.index[have]] * t_span[have]
            return out
        out = np.zeros(q.shape[:-1] + (len(self.index),))
        out[..., have] = q[..., self.index[have]]
        return out


def channel_map(source_channels, rig, source_ranges=None) -> ChannelMap:
    """Match channels by name (loosely, see :func:`_norm`); with ``source_ranges`` map range fractions."""
    source = {_norm(c): i for i, c in enumerate(source_channels)}
    index = np.array([source.get(_norm(c), -1) for c in rig.channels], dtype=np.int64)
    used = set(index[index >= 0].tolist())
    dropped = tuple(c for i, c in enumerate(source_channels) if i not in used)
    missing = tuple(c for c, i in zip(rig.channels, index) if i < 0)
    if not used:
        raise UsageError(f"rig {rig.name} shares no contraction channel with the source "
                         f"({', '.join(source_channels[:4])}, ...)")
    if source_ranges is not None:
        return ChannelMap(index=index, dropped=dropped, missing=missing, target_ranges=np.asarray(rig.ranges),
                          source_ranges=np.asarray(source_ranges, dtype=np.float64))
    return ChannelMap(index=index, dropped=dropped, missing=missing)


def deform(rig, contractions) -> np.ndarray:
    """(V, 3) the rig's mesh at ``contractions`` (C,), clipped to the declared ranges. Rigs marked sequential
    (Waters' book face) deform as the book does, muscle after muscle; others by their summed model, the one the
    solve inverts."""
    q = np.clip(np.asarray(contractions, dtype=np.float64), rig.ranges[:, 0], rig.ranges[:, 1])
    if rig.meta.get("sequential"):
        return rig.deform_sequential(q)
    return rig.deform(q)


def load_rigs(specs):
    from streamer.rigs import load_rig

    return [load_rig(spec) for spec in (specs or [None])]


def preset_contractions(rig, name: str) -> np.ndarray:
    if name.lower() in ("rest", "neutral"):
        return np.zeros(len(rig.channels))
    for preset, values in rig.expressions.items():
        if preset.lower() == name.lower():
            return rig.contraction_vector(values)
    known = ", ".join(["rest", *rig.expressions]) or "rest"
    raise UsageError(f"rig {rig.name} has no expression preset {name!r} (has: {known})")


# ------------------------------------------------------------------------------------------------ contractions CSV


def read_contractions_csv(path) -> tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]:
    """``(channels, frame_numbers (T,), times (T,), contractions (T, C))`` from a `streamer solve` CSV."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ContractionsFileError(path, f"cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ContractionsFileError(path, "not a text file") from exc
    rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].startswith("#")]
    if not rows:
        raise ContractionsFileError(path, "empty")
    header = [h.strip() for h in rows[0]]
    if header[:2] != ["frame", "time"] or len(header) < 3:
        raise ContractionsFileError(path, "header must be frame, time, then one column per channel")
    body = rows[1:]
    if not body:
        raise ContractionsFileError(path, "no frames")
    for i, r in enumerate(body):
        if len(r) != len(header):
            raise ContractionsFileError(path, f"line {i + 2} has {len(r)} values, the header {len(header)}")
    try:
        values = np.array([[float(v) for v in r] for r in body], dtype=np.float64)
    except ValueError as exc:
        raise ContractionsFileError(path, f"a value is not a number ({exc})") from exc
    if not np.isfinite(values[:, 2:]).all():
        raise ContractionsFileError(path, "contractions must be finite numbers")
    return tuple(header[2:]), values[:, 0].astype(np.int64), values[:, 1], values[:, 2:]


# ------------------------------------------------------------------------------------------------ drawing


SKIN = render.RenderStyle().skin
SCLERA, IRIS, PUPIL = (0.93, 0.92, 0.88), (0.30, 0.20, 0.12), (0.05, 0.04, 0.04)


def rig_colors(rig) -> np.ndarray | None:
    """(V, 3) colours: skin, and eyes where the rig has them (its non-deformable parts are its eyeballs, as the
    rig format says): white with an iris and a pupil on the front of each. None when the rig has no eyes."""
    eyes = ~rig.deformable
    if not eyes.any():
        return None
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    colors = np.tile(np.asarray(SKIN[:3], dtype=np.float64), (len(rig.vertices), 1))
    idx = np.flatnonzero(eyes)
    local = -np.ones(len(rig.vertices), dtype=np.int64)
    local[idx] = np.arange(len(idx))
    tris = rig.triangles[eyes[rig.triangles].all(axis=1)]
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(edges)), (local[edges[:, 0]], local[edges[:, 1]])), shape=(len(idx),) * 2)
    _, label = connected_components(graph, directed=False)
    for part in np.unique(label):
        members = idx[label == part]
        pts = rig.vertices[members]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre, radius = (lo + hi) / 2.0, max((hi[0] - lo[0]) / 2.0, 1e-9)
        across = np.linalg.norm(pts[:, :2] - centre[:2], axis=1) / radius
        front = pts[:, 2] > centre[2]
        colors[members] = SCLERA
        colors[members[front & (across < 0.45)]] = IRIS
        colors[members[front & (across < 0.2)]] = PUPIL
    return colors


@dataclass
class Scene:
    """One picture's content for one rig: mesh vertices and marker layers."""

    vertices: np.ndarray
    markers: tuple = ()


def _rig_marker_layer(rig, vertices) -> tuple:
    if not rig.marker_sets:
        return ()
    points = next(iter(rig.marker_sets.values())).positions(vertices)
    return (render.MarkerLayer(points, render.EXAGGERATED_MARKER_COLOR),)


def render_scenes(renderer, rig, scenes, view) -> list[np.ndarray]:
    """Images of ``scenes`` of one rig, all framed alike (on every scene's vertices and markers)."""
    points = [s.vertices for s in scenes] + [layer.points for s in scenes for layer in s.markers]
    camera = render.frame_camera(np.concatenate([p.reshape(-1, 3) for p in points]), view, renderer.aspect)
    triangles, colors = rig.triangles, rig_colors(rig)
    return [renderer.render(s.vertices, triangles, markers=s.markers, camera=camera, vertex_colors=colors)
            for s in scenes]


def side_by_side(images_per_rig, rigs) -> list[np.ndarray]:
    """Frame i of each rig next to each other, labelled with the rigs' names (one rig: the images as they are)."""
    if len(rigs) == 1:
        return list(images_per_rig[0])
    layout = render.GridLayout(row_label_width=0, title_height=0)
    return [render.compose_grid([[[imgs[i]]] for imgs in images_per_rig], [""], [""],
                                group_labels=[r.name for r in rigs], layout=layout)
            for i in range(len(images_per_rig[0]))]


# ------------------------------------------------------------------------------------------------ takes


@dataclass(frozen=True, eq=False)
class SolvedTake:
    """A take exaggerated at one rate and solved on one rig.

    Attributes:
        rate: Θ.
        contractions: (T, C) per frame, the rig's channel order.
        original: (T, K, 3) the input markers carried into the rig's frame (NaN: missing or not in the rig's set).
        exaggerated: (T, K, 3) the exaggerated markers, likewise.
    """

    rate: float
    contractions: np.ndarray
    original: np.ndarray
    exaggerated: np.ndarray


def _to_head(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(K, 3) capture-space points into the head frame (``pose`` maps head -> capture)."""
    return (points - pose[:3, 3]) @ pose[:3, :3]


def solve_take(take, calibration, rig, rate: float, neutral: tuple[int, int] | None = None) -> SolvedTake:
    """Exaggerate ``take`` at ``rate`` with the live pipeline and solve ``rig``'s contractions frame by frame
    (``neutral``: frames of the take to re-capture the neutral pose from, else the calibration's). A method that
    needs the whole take (offline only) exaggerates it at once; its output is then solved in the head frame."""
    from streamer.core.pipeline import exaggerate_take
    from streamer.core.solve import ContractionSolver
    from streamer.core.stabilise import neutral_pose, stabilise_frames

    solver = ContractionSolver(rig, calibration.markers, calibration.neutral)
    results = []
    out = exaggerate_take(take, calibration, rate, solver=solver, results=results, neutral=neutral)
    if results:
        contractions = np.array([r.contractions for r in results])
        original = np.array([solver.targets(_to_head(r.original, r.head_pose)) for r in results])
        exaggerated = np.array([solver.targets(_to_head(r.exaggerated, r.head_pose)) for r in results])
    else:
        work = take.reorder(calibration.markers).in_units(calibration.units)
        reference = calibration.neutral
        if neutral is not None:
            reference, _ = neutral_pose(work.frames, calibration.stable, tuple(neutral))
            solver.set_neutral(reference)
        stabiliser = calibration.stabiliser(reference)
        head_in, _ = stabilise_frames(work.frames, stabiliser)
        head_out, _ = stabilise_frames(out.reorder(calibration.markers).in_units(calibration.units).frames,
                                       stabiliser)
        contractions = solver.solve_take(head_out)
        original = np.array([solver.targets(f) for f in head_in])
        exaggerated = np.array([solver.targets(f) for f in head_out])
    return SolvedTake(rate=float(rate), contractions=contractions, original=original, exaggerated=exaggerated)


def can_solve(rig, markers) -> bool:
    """Whether ``rig`` has a marker set naming at least 6 of ``markers`` (what the solve needs)."""
    names = set(markers)
    return any(len(names & set(points.names)) >= 6 for points in rig.marker_sets.values())


def pick_expression_frames(rig, contractions: np.ndarray, names=EXPRESSIONS) -> dict[str, tuple[int, float]]:
    """For each expression the rig has a preset for: the frame whose contractions (T, C) point most nearly the
    preset's way (cosine of the range-normalised vectors), and that cosine. A guess for takes that do not say."""
    span = np.ptp(rig.ranges, axis=1)
    span = np.where(span > 0, span, 1.0)
    q = (contractions - rig.ranges[:, 0]) / span
    q_norm = np.linalg.norm(q, axis=1)
    out = {}
    for name in names:
        preset = next((v for k, v in rig.expressions.items() if k.lower() == name), None)
        if preset is None:
            continue
        p = (rig.contraction_vector(preset) - rig.ranges[:, 0]) / span
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = (q @ p) / (q_norm * np.linalg.norm(p))
        cos = np.where(np.isfinite(cos), cos, -1.0)
        best = int(np.argmax(cos))
        out[name] = (best, float(cos[best]))
    return out


def expression_peaks(segments, contractions, ranges, names=EXPRESSIONS) -> dict[str, int]:
    """For each expression a synthetic take plays (``segments``: (name, first frame, end frame)): the frame of its
    first appearance where the true contractions (T, C), normalised by ``ranges`` (C, 2), are strongest."""
    contractions, ranges = np.asarray(contractions, dtype=np.float64), np.asarray(ranges, dtype=np.float64)
    span = np.ptp(ranges, axis=1)
    strength = np.linalg.norm((contractions - ranges[:, 0]) / np.where(span > 0, span, 1.0), axis=1)
    frames = {}
    for name, first, end in segments:
        first, end = int(first), min(int(end), len(strength))
        if name in names and name not in frames and end > first:
            frames[str(name)] = int(first + np.argmax(strength[first:end]))
    return frames


def read_truth_frames(path) -> dict[str, int]:
    """Expression peak frames from a `streamer synth --truth` file."""
    try:
        with np.load(path, allow_pickle=False) as truth:
            names, spans = truth["segment_names"], truth["segment_frames"]
            contractions, ranges = truth["contractions"], truth["ranges"]
    except (OSError, ValueError, KeyError) as exc:
        raise TruthFileError(path, f"not a `streamer synth --truth` file ({exc})") from exc
    if len(names) != len(spans) or contractions.ndim != 2 or ranges.shape != (contractions.shape[1], 2):
        raise TruthFileError(path, "segments, contractions and ranges do not fit together")
    return expression_peaks([(n, a, b) for n, (a, b) in zip(names.tolist(), spans.tolist())], contractions, ranges)


def load_source_take(args, rigs):
    """(take, calibration, label, expression frames or None) for a TAKE or --synth."""
    from streamer.core.calibration import calibrate
    from streamer.core.take import Take
    from streamer.formats.calibration import load_calibration
    from streamer.formats.takes import read_take

    expression_frames = None
    if args.synth:
        from streamer.core.synth import SynthConfig, synthesize

        config = SynthConfig(seed=args.seed, **({"seconds": args.seconds} if args.seconds else {}))
        synth = synthesize(rigs[0], config)
        take = Take(markers=synth.markers, frames=synth.frames, rate=synth.rate, units=rigs[0].units,
                    meta={"source": f"streamer synth --rig {rigs[0].name} --seed {args.seed}"})
        label = f"synth (seed {args.seed})"
        expression_frames = expression_peaks(synth.segments, synth.contractions, synth.ranges)
    else:
        take = read_take(args.take)
        label = Path(args.take).stem
        if args.truth:
            expression_frames = read_truth_frames(args.truth)
    if args.calibration:
        calibration = load_calibration(args.calibration)
    else:
        log.info("no calibration given: calibrating on %s itself (the paper's setting), adapting rig %s",
                 label, rigs[0].name)
        calibration = calibrate(take, rig=rigs[0] if can_solve(rigs[0], take.markers) else None)
    return take, calibration, label, expression_frames


def adapted_to(rig, calibration):
    """``rig`` adapted to the calibration's performer when the calibration holds an adaptation for it."""
    from streamer.core.adaptation import performer_rig

    rig, status = performer_rig(rig, calibration.rig_adaptation)
    log.info("rig %s: %s", rig.name, status)
    return rig


def render_take(args, rigs, mode, out, view, platform) -> int:
    import json
    import time

    started = time.perf_counter()
    take, calibration, label, expression_frames = load_source_take(args, rigs)
    rigs = [adapted_to(rig, calibration) for rig in rigs]
    solvable = [can_solve(rig, calibration.markers) for rig in rigs]
    if not solvable[0]:
        raise UsageError(f"rig {rigs[0].name} has no marker set for this take's markers "
                         f"({', '.join(calibration.markers[:4])}, ...); name a rig that has one first")
    rates = list(args.rates) if mode == "grid" else [args.rate]
    # solved[rate][rig index] = SolvedTake or None (carried over from the first rig by channel name)
    solved = {rate: [solve_take(take, calibration, rig, rate, args.neutral) if ok else None
                     for rig, ok in zip(rigs, solvable)]
              for rate in rates}
    maps = [None if ok else channel_map(rigs[0].channels, rig, rigs[0].ranges) for rig, ok in zip(rigs, solvable)]

    def scene(rate, i, frame):
        rig, solution = rigs[i], solved[rate][i]
        if solution is None:
            q = maps[i].apply(solved[rate][0].contractions[frame])
            return Scene(deform(rig, q))
        markers = ()
        if args.markers:
            markers = (render.MarkerLayer(solution.original[frame], render.ORIGINAL_MARKER_COLOR),
                       render.MarkerLayer(solution.exaggerated[frame], render.EXAGGERATED_MARKER_COLOR,
                                          scale=EXAGGERATED_MARKER_SCALE, toward_camera=1.0))
        return Scene(deform(rig, solution.contractions[frame]), markers)

    report = {"output": str(out), "source": label, "method": calibration.method, "rates": rates,
              "rigs": [r.name for r in rigs],
              "carried_by_channel_name": [r.name for r, ok in zip(rigs, solvable) if not ok]}
    if mode == "grid":
        given = parse_expression_frames(args.expression_frames)
        guessed = False
        if given:
            frames = given
        elif expression_frames is not None:
            frames = expression_frames
        else:
            guessed = True
            guess = pick_expression_frames(rigs[0], solved[1.0 if 1.0 in solved else rates[0]][0].contractions)
            frames = {name: f for name, (f, _) in guess.items()}
            report["expression_match"] = {name: round(c, 3) for name, (_, c) in guess.items()}
            log.info("expression frames guessed from the rig's presets: %s", frames)
        bad = {n: f for n, f in frames.items() if not 0 <= f < take.n_frames}
        if bad:
            raise UsageError(f"expression frames outside the take's {take.n_frames} frames: {bad}")
        rows = [n for n in EXPRESSIONS if n in frames] + [n for n in frames if n not in EXPRESSIONS]
        if not rows:
            raise UsageError("no expression frames: give --expression-frames NAME=FRAME,...")
        width, height = parse_size(args.size, DEFAULT_CELL)
        blocks = []
        with render.FaceRenderer(width, height, style=_style(args), platform=platform) as renderer:
            for i, rig in enumerate(rigs):
                scenes = [scene(rate, i, frames[name]) for name in rows for rate in rates]
                images = render_scenes(renderer, rig, scenes, view)
                blocks.append([images[r * len(rates):(r + 1) * len(rates)] for r in range(len(rows))])
        # A guessed frame is marked as such: the take may not hold that expression at all.
        row_labels = [f"{'≈ ' if guessed else ''}{n.capitalize()}\nframe {frames[n]}" for n in rows]
        grid = render.compose_grid(blocks, row_labels, [render.theta_label(t) for t in rates],
                                   group_labels=[r.name for r in rigs],
                                   title=f"{label}: expressions by Θ ({calibration.method})")
        render.save_png(grid, out)
        report["expression_frames"] = {n: int(frames[n]) for n in rows}
    else:
        span = (args.frame, args.frame + 1) if mode == "frame" else args.frames
        if span[1] > take.n_frames:
            raise UsageError(f"{label} has {take.n_frames} frames; asked for {span[0]}:{span[1]}")
        size = parse_size(args.size, DEFAULT_FRAME)
        with render.FaceRenderer(*size, style=_style(args), platform=platform) as renderer:
            per_rig = [render_scenes(renderer, rig, [scene(rates[0], i, f) for f in range(*span)], view)
                       for i, rig in enumerate(rigs)]
        images = side_by_side(per_rig, rigs)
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
            images = []
            for rig in rigs:
                v = deform(rig, preset_contractions(rig, args.preset))
                scene = Scene(v, _rig_marker_layer(rig, v) if args.markers else ())
                images.append(render_scenes(renderer, rig, [scene], view))
            render.save_png(side_by_side(images, rigs)[0], out)
        print(out)
        return 0

    if source == "contractions":
        channels, _numbers, times, q = read_contractions_csv(args.contractions)
        if mode == "grid":
            raise UsageError("--grid needs a TAKE or --synth (the contractions file has no Θ columns)")
        span = (args.frame, args.frame + 1) if mode == "frame" else args.frames
        if span[1] > len(q):
            raise UsageError(f"{args.contractions} has {len(q)} frames; asked for {span[0]}:{span[1]}")
        maps = [channel_map(channels, rig) for rig in rigs]
        for rig, cmap in zip(rigs, maps):
            if cmap.dropped:
                log.info("rig %s has no channel %s; ignored", rig.name, ", ".join(cmap.dropped))
        fps = args.fps or (1.0 / float(np.median(np.diff(times))) if len(times) > 1 and np.all(np.diff(times) > 0)
                           else 30.0)
        size = parse_size(args.size, DEFAULT_FRAME)
        with render.FaceRenderer(*size, style=_style(args), platform=platform) as renderer:
            per_rig = []
            for rig, cmap in zip(rigs, maps):
                scenes = []
                for i in range(*span):
                    v = deform(rig, cmap.apply(q[i]))
                    scenes.append(Scene(v, _rig_marker_layer(rig, v) if args.markers else ()))
                per_rig.append(render_scenes(renderer, rig, scenes, view))
            images = side_by_side(per_rig, rigs)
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
