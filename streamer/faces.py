"""What ``streamer render`` draws, as library pieces: rigs deformed by contractions or warped through the markers,
contractions carried from one rig to another by channel name, the eyes' colours, scenes framed and rendered, and
the frames that show each expression (or each region's largest moment).

A take's faces (:func:`solve_faces`) are the take exaggerated at each rate and solved on each rig that has a
marker set for it (:func:`streamer.core.solved.solve_take`); a rig without one is driven by the first rig's
contractions, by channel name, as the same fraction of each channel's declared range. A rig with a marker set is
drawn by one of two drives: ``markers`` (the default: its mesh warped through the exaggerated markers themselves,
:mod:`streamer.core.warp`, exact at every marker) or ``muscles`` (its mesh deformed by the solved contractions,
what engines receive).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from streamer import render
from streamer.core.solve import ContractionSolver
from streamer.core.solved import SolvedTake, solve_take
from streamer.core.intact import IntactLimiter, IntactSolver
from streamer.core.meshcheck import MeshChecker
from streamer.core.warp import EyeGuard, marker_warp
from streamer.errors import UsageError

#: The six universal expressions, the grid's rows, in the seed paper's order of discussion.
EXPRESSIONS = ("surprise", "fear", "disgust", "anger", "happiness", "sadness")
#: How a solved rig's face is drawn: warped through the markers, or deformed by the solved contractions.
DRIVES = ("markers", "muscles")
DEFAULT_DRIVE = "markers"
#: A guessed expression frame counts as showing its expression when the solved contractions point within this
#: cosine of the rig's preset; a take whose guesses are all weaker than this is not the six expressions (the Jaw
#: take's best were 0.50 to 0.80, all mouth-closed frames), and its grid shows its regions' largest moments instead.
EXPRESSION_MATCH_MIN = 0.9
#: Two regions whose largest moments are closer than this (seconds) show the same moment: one row for both.
SAME_MOMENT_SECONDS = 1.0
#: Rows of a grid of region moments at the most.
MAX_MOMENT_ROWS = 6
#: A region whose largest moment moves it less than this fraction of the take's largest is still (the Jaw take's
#: forehead: 0.6 mm against the jaw's 21 mm, the head stabilisation's own markers): no row.
MOMENT_FLOOR = 0.1
#: Exaggerated markers are drawn smaller than the captured ones and a little nearer the camera: where they coincide
#: (Θ = 1, or a marker the method leaves alone) an orange dot sits inside a blue ring instead of the two fighting
#: for the same pixels.
EXAGGERATED_MARKER_SCALE = 0.7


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


def preset_contractions(rig, name: str) -> np.ndarray:
    if name.lower() in ("rest", "neutral"):
        return np.zeros(len(rig.channels))
    for preset, values in rig.expressions.items():
        if preset.lower() == name.lower():
            return rig.contraction_vector(values)
    known = ", ".join(["rest", *rig.expressions]) or "rest"
    raise UsageError(f"rig {rig.name} has no expression preset {name!r} (has: {known})")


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


def rig_marker_layer(rig, vertices) -> tuple:
    if not rig.marker_sets:
        return ()
    points = next(iter(rig.marker_sets.values())).positions(vertices)
    return (render.MarkerLayer(points, render.EXAGGERATED_MARKER_COLOR),)


def _made_once(cache: dict, rig, make):
    """``make(rig)``, made once per rig and kept in ``cache`` (keyed by identity: rigs are not hashable)."""
    entry = cache.get(id(rig))
    if entry is None or entry[0] is not rig:
        entry = cache[id(rig)] = (rig, make(rig))
    return entry[1]


def lid_guard(rig) -> EyeGuard:
    """The rig's lid guard (:class:`~streamer.core.warp.EyeGuard`), made once per rig: every picture of a face
    deformed by contractions keeps its lids on its eyeballs (the lids' sphincters push them through at the top of
    their ranges), whichever source the contractions come from."""
    return _made_once(_LID_GUARDS, rig, lambda r: EyeGuard.for_mesh(r.vertices, r.triangles, r.deformable))


def skin_checker(rig) -> MeshChecker:
    """The rig's :class:`~streamer.core.meshcheck.MeshChecker`, made once per rig."""
    return _made_once(_CHECKERS, rig, lambda r: MeshChecker(r.vertices, r.triangles, r.deformable))


_LID_GUARDS: dict = {}
_CHECKERS: dict = {}


def intact(rig, vertices) -> np.ndarray:
    """``vertices`` of ``rig`` as every picture draws them: the lids slid over the eyeballs (the lid guard), then
    whatever would still be torn held back toward rest (:meth:`~streamer.core.meshcheck.MeshChecker.hold_intact`)."""
    return skin_checker(rig).hold_intact(lid_guard(rig).apply(vertices))


def intact_limiter(rig) -> IntactLimiter:
    """The rig's :class:`~streamer.core.intact.IntactLimiter`, made once per rig: it checks the face as the
    pictures deform it (:func:`deform`, then the lid guard), and a channel's influence on a vertex is how far it
    moves the vertex on the rest face at the larger end of its range (the jaw's rotation: its weight there times
    the vertex's distance from the hinge's axis, times the range's end)."""
    return _made_once(_LIMITERS, rig, _make_limiter)


def _make_limiter(rig) -> IntactLimiter:
    field = rig.mesh_field
    ranges = rig.ranges
    reach = np.maximum(np.abs(ranges[:, 0]), np.abs(ranges[:, 1]))
    n_muscles = len(field.muscles)
    influence = np.zeros((len(rig.channels), len(rig.vertices)))
    influence[:n_muscles] = np.linalg.norm(field.directions, axis=2) * reach[:n_muscles, None]
    if field.jaw is not None:
        rel = rig.vertices - field.jaw.pivot
        from_axis = np.linalg.norm(rel - (rel @ field.jaw.axis)[:, None] * field.jaw.axis, axis=1)
        influence[-1] = field.jaw_weights * reach[-1] * from_axis
    guard = lid_guard(rig)
    rest = np.clip(0.0, ranges[:, 0], ranges[:, 1])
    # The jaw (the hinge's turn of the whole lower face) is given back after the cut where the cut took it to rest.
    return IntactLimiter(skin_checker(rig), lambda q: guard.apply(deform(rig, q)), rest, influence,
                         along=lambda q, step: _along(rig, guard, q, step),
                         restorable=(len(rig.channels) - 1,) if field.jaw is not None else (), ranges=ranges)


def _along(rig, guard, contractions, step):
    """The limiter's cheap faces along a segment (:meth:`~streamer.core.muscles.MuscleField.along`), the lid guard
    after, as :func:`deform` and the guard give them; None where that does not apply: a rig deformed muscle after
    muscle, or a segment whose ends :func:`deform` would clip to the declared ranges (then every face between is
    clipped as a whole, not along the segment)."""
    if rig.meta.get("sequential"):
        return None
    q = np.asarray(contractions, dtype=np.float64)
    far = q - np.asarray(step, dtype=np.float64)
    low, high = rig.ranges[:, 0], rig.ranges[:, 1]
    if not ((low <= q) & (q <= high) & (low <= far) & (far <= high)).all():
        return None
    at = rig.mesh_field.along(q, step)
    if at is None:
        return None
    return lambda c, g: guard.apply(at(c, g))


_LIMITERS: dict = {}


def rig_scene(rig, contractions, markers: bool = False) -> Scene:
    """``rig`` deformed by ``contractions`` (C,) as every picture draws it (:func:`intact`); with ``markers`` its
    first marker set drawn on the face."""
    vertices = intact(rig, deform(rig, contractions))
    return Scene(vertices, rig_marker_layer(rig, vertices) if markers else ())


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


# ------------------------------------------------------------------------------------------------ expressions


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


def truth_expression_frames(truth) -> dict[str, int]:
    """Expression peak frames of a synthetic take from its :class:`~streamer.formats.truth.Truth`."""
    return expression_peaks(truth.segments, truth.contractions, truth.ranges)


def choose_expression_frames(given: dict[str, int], known: dict[str, int] | None, rig, contractions
                             ) -> tuple[dict[str, int], dict[str, float] | None]:
    """The frame of each expression for the grid: ``given`` (the user's), else ``known`` (a synthetic take's
    peaks), else a guess from ``rig``'s presets on the solved ``contractions`` (T, C). Returns (frames, the
    guess's cosine per expression, or None when not guessed)."""
    if given:
        return given, None
    if known is not None:
        return known, None
    guess = pick_expression_frames(rig, contractions)
    return {name: f for name, (f, _) in guess.items()}, {name: round(c, 3) for name, (_, c) in guess.items()}


def region_moments(original_head, neutral, regions, rate: float, max_rows: int = MAX_MOMENT_ROWS,
                   same_moment: float = SAME_MOMENT_SECONDS) -> dict[str, tuple[int, float]]:
    """A take's own largest moments, for a grid of a take that is not the six expressions: for each region (the
    markers' ``regions``, K names, "" for none) the frame where its markers are furthest from ``neutral`` (K, 3)
    (root mean square over the region's seen markers of ``original_head`` (T, K, 3)), and that distance, largest
    first. A region whose moment falls within ``same_moment`` seconds of a larger one's is the same moment and
    left out, as is one that hardly moves (:data:`MOMENT_FLOOR`); at most ``max_rows``."""
    head = np.asarray(original_head, dtype=np.float64)
    offset = np.sum((head - np.asarray(neutral, dtype=np.float64)[None]) ** 2, axis=-1)   # (T, K)
    peaks = []
    for region in sorted({r for r in regions if r}):
        cols = [k for k, r in enumerate(regions) if r == region]
        part = offset[:, cols]
        seen = np.isfinite(part)
        count = seen.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(np.where(seen, part, 0.0).sum(axis=1) / count)
        rms = np.where(count > 0, rms, -1.0)
        best = int(np.argmax(rms))
        if rms[best] > 0:
            peaks.append((float(rms[best]), region, best))
    out: dict[str, tuple[int, float]] = {}
    window = same_moment * float(rate)
    floor = MOMENT_FLOOR * max((p[0] for p in peaks), default=0.0)
    for distance, region, frame in sorted(peaks, reverse=True):
        if distance >= floor and all(abs(frame - f) > window for f, _ in out.values()) and len(out) < max_rows:
            out[region] = (frame, distance)
    return out


def expressions_match(match: dict[str, float] | None, floor: float = EXPRESSION_MATCH_MIN) -> bool:
    """Whether a guess of expression frames (cosine per expression) found the expressions: every one at ``floor``
    or closer. None (the frames were given or known, not guessed) matches."""
    return match is None or (bool(match) and min(match.values()) >= floor)


# ------------------------------------------------------------------------------------------------ a take's faces


@dataclass(frozen=True, eq=False)
class RigFaces:
    """One rig's faces of a take at one rate: solved on it (``solved``, and the original and exaggerated markers
    carried into the rig's frame, (T, K, 3)), or carried over from the first rig (``channel_map``)."""

    solved: SolvedTake | None = None
    original: np.ndarray | None = None
    exaggerated: np.ndarray | None = None
    channel_map: ChannelMap | None = None


@dataclass(frozen=True, eq=False)
class TakeFaces:
    """A take's faces: ``faces[rate][i]`` for rig ``rigs[i]``, drawn by ``drive`` (see :data:`DRIVES`) where the rig
    was solved (``warps[i]``: its marker warp, whose lid guard the muscles drive uses too)."""

    rigs: tuple
    faces: dict
    drive: str = "muscles"
    warps: tuple = ()

    def scene(self, rate: float, i: int, frame: int, markers: bool = False) -> Scene:
        """Rig ``i``'s face at ``frame`` of the take at ``rate``; with ``markers`` the original (blue) and
        exaggerated (orange) markers where the rig was solved."""
        face = self.faces[rate][i]
        if face.solved is None:
            return Scene(self.vertices(rate, i, frame))
        layers = ()
        if markers:
            layers = (render.MarkerLayer(face.original[frame], render.ORIGINAL_MARKER_COLOR),
                      render.MarkerLayer(face.exaggerated[frame], render.EXAGGERATED_MARKER_COLOR,
                                         scale=EXAGGERATED_MARKER_SCALE, toward_camera=1.0))
        return Scene(self.vertices(rate, i, frame), layers)

    def vertices(self, rate: float, i: int, frame: int, which: str = "exaggerated") -> np.ndarray:
        """(V, 3) rig ``i``'s mesh at ``frame`` of the take at ``rate`` by this drive; ``which`` = "original" for
        the input's face (the markers drive only: the solve has no input contractions)."""
        face = self.faces[rate][i]
        if face.solved is None:
            return deform(self.rigs[i], face.channel_map.apply(self.faces[rate][0].solved.contractions[frame]))
        if self.drive == "markers":
            points = face.original[frame] if which == "original" else face.exaggerated[frame]
            # The warp was built on the solver's marker points, in their order: the targets' order.
            return intact(self.rigs[i], self.warps[i].unguarded(points))
        if which == "original":
            raise UsageError("the muscles drive has no input face (the solve sees only the exaggerated markers)")
        # The muscles move the lids through the eyeballs at the top of their ranges (the lids' sphincters): the
        # picture keeps them on the balls as the markers drive does.
        return intact(self.rigs[i], deform(self.rigs[i], face.solved.contractions[frame]))


def solve_faces(take, calibration, rigs, rates, neutral: tuple[int, int] | None = None,
                drive: str = "muscles", intact: bool = False) -> TakeFaces:
    """``take`` exaggerated at each of ``rates`` with ``calibration`` and solved on each of ``rigs`` that has a
    marker set for it; the first rig must have one (``neutral``: frames to re-capture the neutral pose from).
    ``drive``: how solved rigs are drawn (:data:`DRIVES`); ``intact``: every frame's contractions scaled back
    where they would tear the rig's face (:func:`intact_limiter`)."""
    if drive not in DRIVES:
        raise UsageError(f"drive must be one of {', '.join(DRIVES)}, got {drive!r}")
    solvable = [can_solve(rig, calibration.markers) for rig in rigs]
    warps = [None] * len(rigs)
    if not solvable[0]:
        raise UsageError(f"rig {rigs[0].name} has no marker set for this take's markers "
                         f"({', '.join(calibration.markers[:4])}, ...); name a rig that has one first")
    faces = {}
    for rate in rates:
        row = []
        for rig, ok in zip(rigs, solvable):
            if not ok:
                row.append(RigFaces(channel_map=channel_map(rigs[0].channels, rig, rigs[0].ranges)))
                continue
            solver = ContractionSolver(rig, calibration.markers, calibration.neutral)
            if intact:
                solver = IntactSolver(solver, intact_limiter(rig))
            solved = solve_take(take, calibration, solver, rate, neutral)
            row.append(RigFaces(solved=solved,
                                original=np.array([solver.targets(f) for f in solved.original_head]),
                                exaggerated=np.array([solver.targets(f) for f in solved.exaggerated_head])))
            if warps[len(row) - 1] is None:
                warps[len(row) - 1] = marker_warp(rig, solver.surface.names, solver.marker_set)
        faces[rate] = row
    warps = tuple(warps)
    return TakeFaces(rigs=tuple(rigs), faces=faces, drive=drive, warps=warps)


def grid_blocks(renderer, faces: TakeFaces, frames: list[int], rates, view, markers: bool = False) -> list:
    """The grid's images, ``blocks[rig][row][column]``: each of ``frames`` (a row each) at each of ``rates`` (a
    column each), one block per rig, every image of a rig framed alike."""
    blocks = []
    for i, rig in enumerate(faces.rigs):
        scenes = [faces.scene(rate, i, frame, markers) for frame in frames for rate in rates]
        images = render_scenes(renderer, rig, scenes, view)
        blocks.append([images[r * len(rates):(r + 1) * len(rates)] for r in range(len(frames))])
    return blocks


def sequence_images(renderer, faces: TakeFaces, rate: float, span: tuple[int, int], view, markers: bool = False
                    ) -> list[np.ndarray]:
    """Frames ``span`` (start, end) of the take at ``rate``, every rig side by side in each image."""
    per_rig = [render_scenes(renderer, rig, [faces.scene(rate, i, f, markers) for f in range(*span)], view)
               for i, rig in enumerate(faces.rigs)]
    return side_by_side(per_rig, faces.rigs)
