"""A performer's rig adaptation: each muscle's displacement field corrected to one performer's face, learnt at
calibration from the calibration take (example-based rig adaptation, as in Li, Weise and Pauly, "Example-based
facial rigging", SIGGRAPH 2010, and as production solvers fit a template rig to each actor).

Why. A template rig's muscles move the skin the way its own face does. A performer's cheek raise, puff or pucker
moves their markers in directions no placement of the template's muscles reaches: on the AnimFace Cheeks take the
rig's first 32 channels left 44% of the motion (root mean square) even with unbounded contractions (the tissue
regions brought that to 35%, bounded 46%), while three principal components of the same motion leave 35%
(``tools/rig_ceiling.py``, README). So the calibration that learns the performer's NMF basis also learns how each
of the rig's muscles moves *this* face.

Model. Channel c moves marker point k by ``v_ck + d_ck`` per unit contraction: the template's field plus a
correction. The frames' markers in the rig's frame are explained as ``y_t = x(q_t) + J_tk sum_c q_tc d_ck`` with x
the template's forward model and ``J_tk`` the jaw's rotation at the marker (the rig adds the corrections before
the jaw turns the lower face, so the fit turns each residual back by the marker's jaw angle). Alternating, for a
few rounds: solve every frame's contractions with the current rig (the solve itself: bounded, warm-started, the
markers a frame lacks left out), then the corrections that best explain what the template leaves, by ridge least
squares per marker point::

    min_D  sum_t |r_tk - D_k s_t|^2 + lambda |D_k|^2,   r_tk = J_tk^T (y_tk - x_k(q_t)),   s_t = q_t / span

(s_t: the contractions in units of each channel's declared range, so one ridge suits every channel; lambda =
``strength`` times the mean over channels of ``sum_t s_tc^2`` for the rig as built, fixed for all rounds, so each
round lowers the one penalised objective). The ridge pulls every correction toward zero, the rig as built: a
channel the take hardly uses keeps its template field, and a performer the template already fits (a synthetic take
made by the rig itself) leaves the rig as it was. It is also local: at a marker a muscle barely reaches (its own
field there a small fraction of its largest anywhere on the face), the ridge on that muscle's correction is that
much stronger, so a muscle is reshaped where it acts and does not take over another region's motion (the brow's
muscles and the mouth move together in a take; without this the fit gave the brow muscles the mouth's motion).
The jaw's rotation gets no correction (its field is a rotation; its slides, which are displacements, do), nor does
a channel whose range starts above zero (its correction would act at rest). Frames with fewer than three markers
seen (the solve keeps the previous frame's answer there) teach nothing.

On the mesh. The corrections are known at the marker points. Each marker's three support vertices take its
correction (so the solve sees exactly what was fitted: the blend of three equal values is that value; where two
markers share a vertex it holds their mean, which streamer-face's marker set never needs) and a
biharmonic extension over the skin (the mesh's graph, uniform weights) carries them smoothly to the other
deformable vertices, falling to zero by ``fade`` from the nearest marker (the back of the head and the neck stay
as built). Following the mesh rather than space keeps the lips apart: a correction of the lower lip does not
reach the upper lip across the mouth's opening.

Pure: a rig, markers and frames in, a :class:`RigAdaptation` (small arrays) out; :func:`adapt_rig` turns it and
the rig back into a :class:`~streamer.core.muscles.Rig` with :attr:`~streamer.core.muscles.Rig.corrections`.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from streamer.core.muscles import Rig
from streamer.core.solve import ContractionSolver
from streamer.core.spanning import spanning_frames
from streamer.errors import UsageError

#: Ridge weight, relative to the mean energy of the channels' contractions (module docstring). Chosen on held-out
#: frames (``tools/rig_fit_holdout.py``: fit on one half of a take, measured on the other half and on the other
#: take): stronger fits them worse (1: about as well on Cheeks, worse on Jaw; 3: worse on both) and fits the
#: frames it saw worse too.
DEFAULT_STRENGTH = 0.3
#: Alternating rounds (solve all frames, then refit the corrections). Each lowers the one objective; by the eighth
#: a round changes the fit ratio on the AnimFace takes by under 2% of itself at the default strength.
DEFAULT_ROUNDS = 8
#: Locality: at a marker where a muscle's own field is the fraction ``reach`` of its largest, the ridge on its
#: correction is ``reach ** -REACH_POWER`` times stronger (``reach`` floored at ``REACH_FLOOR``). Without it the
#: adaptation gave the brow's muscles the mouth's motion (they move together in a take: 56-90% of those muscles'
#: own field size moved onto the mouth and chin markers); with it, 2-3%. (Power 2 leaves none there but fits
#: every column of ``tools/rig_fit_holdout.py`` worse.)
REACH_POWER = 1.0
REACH_FLOOR = 0.01
#: Frames the adaptation learns from at most: a longer take gives it a subset that spans its motion
#: (:func:`streamer.core.spanning.spanning_frames`: each coordinate's extremes and an even stride). Above both
#: AnimFace takes (1,590 and 1,499 frames), so they are used whole; docs/rig-fit.md has what a smaller subset
#: changes on them.
DEFAULT_MAX_FRAMES = 3000
#: Bisection steps for the share of a channel's correction that keeps the face intact with that channel alone at
#: its range's ends (:func:`intact_corrections`): 2^-10 of the correction.
INTACT_BISECTIONS = 10


@dataclass(frozen=True, eq=False)
class RigAdaptation:
    """A performer's corrections to a rig's muscle fields, at the rig's marker points.

    Attributes:
        rig: the rig's name.
        fingerprint: digest of the rig as built (mesh, channels, ranges, the muscles' fields at the markers'
            vertices, the marker set): the corrections only fit that rig.
        marker_set: the rig marker set the corrections sit on.
        markers: K marker names (the rig points they sit on).
        channels: M corrected channels (the rig's muscles, in order).
        corrections: (M, K, 3) displacement per unit contraction added at each marker point, rig frame and units.
        strength: the ridge weight used.
        info: provenance: frames, rounds, the fit on the calibration frames before and after.
    """

    rig: str
    fingerprint: str
    marker_set: str
    markers: tuple[str, ...]
    channels: tuple[str, ...]
    corrections: np.ndarray
    strength: float = DEFAULT_STRENGTH
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        corrections = np.asarray(self.corrections, dtype=np.float64)
        shape = (len(self.channels), len(self.markers), 3)
        if corrections.shape != shape or not np.isfinite(corrections).all():
            raise UsageError(f"rig adaptation: corrections must be finite {shape}, got {corrections.shape}")
        object.__setattr__(self, "corrections", corrections)
        object.__setattr__(self, "markers", tuple(str(m) for m in self.markers))
        object.__setattr__(self, "channels", tuple(str(c) for c in self.channels))
        if len(set(self.markers)) != len(self.markers) or len(set(self.channels)) != len(self.channels):
            raise UsageError("rig adaptation: duplicate marker or channel names")
        object.__setattr__(self, "strength", check_strength(self.strength))


def check_strength(strength) -> float:
    """``strength`` as a float; a UsageError unless it is finite and > 0."""
    value = float(strength)
    if not (math.isfinite(value) and value > 0):
        raise UsageError(f"rig adaptation strength must be > 0, got {strength}")
    return value


def rig_fingerprint(rig: Rig, marker_set: str) -> str:
    """A short digest of what the corrections depend on in ``rig`` as built (its corrections ignored)."""
    points = rig.marker_set(marker_set)
    support = np.unique(points.vertices)
    template = _with_corrections(rig, None)
    field_at_support = template.field_on(support)
    jaw = () if rig.jaw is None else (rig.jaw.pivot, rig.jaw.axis)
    h = hashlib.sha1()
    for arr in (rig.vertices, rig.triangles, rig.ranges, points.vertices, points.weights, field_at_support.directions,
                field_at_support.collapse, rig.jaw_weights[support], rig.deformable[support], *jaw):
        # (+ 0.0: a rounded -0.0 has other bytes than 0.0)
        h.update(np.ascontiguousarray(np.round(np.asarray(arr, dtype=np.float64), 6) + 0.0).tobytes())
    h.update("\0".join(rig.channels + points.names).encode())
    return h.hexdigest()[:16]


def muscle_fields_at(rig: Rig, points) -> np.ndarray:
    """(M, K, 3) each muscle's displacement per unit contraction at the surface ``points`` (rig as built or
    adapted: its vertex fields, blended)."""
    support, inverse = np.unique(points.vertices, return_inverse=True)
    directions = rig.field_on(support).directions                             # (M, n, 3)
    return np.einsum("kj,mkjd->mkd", points.weights, directions[:, inverse.reshape(-1, 3)])


def _marker_corrections(rig: Rig, surface, corrections: np.ndarray) -> np.ndarray:
    """(M, V, 3) vertex corrections holding ``corrections`` (M, K, 3) on each marker's support vertices only (what
    the solve reads); a vertex two markers share takes their mean."""
    out = np.zeros((len(rig.muscles), len(rig.vertices), 3))
    count = np.zeros(len(rig.vertices))
    for k, verts in enumerate(surface.vertices):
        for v in np.unique(verts):
            out[:, v] += corrections[:, k]
            count[v] += 1
    hit = count > 0
    out[:, hit] /= count[hit][None, :, None]
    return out


def _unturn(rig: Rig, surface):
    """``unturn(residuals (T, K, 3), q (T, C))``: each marker's residual turned back by its jaw angle (its blended
    jaw weight times the frame's opening), into the frame the corrections are added in, before the jaw turns them.
    The identity for a rig without a jaw."""
    if rig.jaw is None:
        return lambda residuals, q: residuals
    weight = np.einsum("kj,kj->k", surface.weights, rig.jaw_weights[surface.vertices])       # (K,)
    axis = rig.jaw.axis

    def unturn(residuals, q):
        angle = -weight[None, :] * q[:, -1:]                                                 # (T, K)
        cos, sin = np.cos(angle)[..., None], np.sin(angle)[..., None]
        along = (residuals @ axis)[..., None] * axis
        return residuals * cos + np.cross(axis, residuals) * sin + along * (1.0 - cos)
    return unturn


def _with_corrections(rig: Rig, vertex_corrections: np.ndarray | None) -> Rig:
    return replace(rig, meta=dict(rig.meta), corrections=vertex_corrections)


def _fit_ratio(solver: ContractionSolver, targets: np.ndarray, q: np.ndarray) -> float:
    model = solver.forward_rig_many(q)
    rest = solver.rest_points[None]
    seen = np.isfinite(targets[..., 0])
    err = np.sum((model - targets) ** 2, axis=-1)[seen].sum()
    disp = np.sum((targets - rest) ** 2, axis=-1)[seen].sum()
    return float(np.sqrt(err / disp)) if disp > 0 else 0.0


def fit_adaptation(rig: Rig, markers, neutral, frames, *, strength: float = DEFAULT_STRENGTH,
                   rounds: int = DEFAULT_ROUNDS, max_frames: int | None = None,
                   marker_set: str | None = None, progress=None) -> RigAdaptation:
    """Learn a performer's :class:`RigAdaptation` of ``rig`` from their head-frame ``frames`` (T, K, 3) and
    ``neutral`` (K, 3) pose (calibration's marker order ``markers``). ``progress(refits, rounds, fit_ratio)`` is
    called before each refit and once at the end (fit_ratio: the solve's fit_rms / displacement_rms on these
    frames with the corrections so far; 0 refits: the rig as built). Above ``max_frames`` frames
    (:data:`DEFAULT_MAX_FRAMES` when None) it learns from a subset that spans them
    (:func:`~streamer.core.spanning.spanning_frames`); ``info`` then says how many of how many.

    Raises :class:`~streamer.errors.MarkerMismatchError` when too few markers are in the rig's marker set, and
    UsageError when the frames hold no motion to learn from.
    """
    if rig.corrections is not None:
        raise UsageError(f"rig {rig.name} is already adapted; fit from the rig as built")
    check_strength(strength)
    if int(rounds) < 1:
        raise UsageError(f"rig adaptation needs at least one round, got {rounds}")
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 3 or frames.shape[1:] != (len(markers), 3):
        raise UsageError(f"frames must be (T, {len(markers)}, 3), got {frames.shape}")
    total_frames = len(frames)
    max_frames = DEFAULT_MAX_FRAMES if max_frames is None else int(max_frames)
    if total_frames > max_frames:
        # A long take: a subset that spans its motion (each coordinate's extremes and an even stride).
        frames = frames[spanning_frames((frames - np.asarray(neutral, dtype=np.float64)).reshape(total_frames, -1),
                                        max_frames)]
    template = ContractionSolver(rig, markers, neutral, marker_set=marker_set)
    surface = template.surface
    targets = np.array([template.targets(f) for f in frames])            # (T, K, 3) rig frame, NaN: missing
    seen = np.isfinite(targets[..., 0])
    if not np.any(np.sum((targets - template.rest_points[None]) ** 2, axis=-1)[seen] > 0):
        raise UsageError("the calibration frames do not move: nothing to adapt the rig to")
    m = len(rig.muscles)
    low, high = template.ranges[:m, 0], template.ranges[:m, 1]
    span = high - low
    adaptable = np.flatnonzero(low <= 0)           # (a range above zero would put the correction on at rest)
    corrections = np.zeros((m, len(surface.names), 3))
    # Each muscle is corrected where it acts: the ridge grows where its own field is weak (module docstring).
    own = np.linalg.norm(muscle_fields_at(rig, surface), axis=-1)               # (M, K)
    peak = np.linalg.norm(rig.field_on().directions, axis=-1).max(axis=1)       # (M,) anywhere on the face
    reach = own / np.maximum(peak, 1e-12 * max(float(peak.max()), 1e-300))[:, None]
    local = np.maximum(reach, REACH_FLOOR) ** -REACH_POWER
    # Frames that teach: at least three markers seen (else the solve returns the previous frame's answer).
    teaching = seen & (seen.sum(axis=1) >= 3)[:, None]
    unturn = _unturn(rig, surface)
    solver, before, ridge, done = template, None, None, 0
    for r in range(1, int(rounds) + 1):
        q = solver.solve_take(frames)
        ratio = _fit_ratio(solver, targets, q)
        before = ratio if before is None else before
        if progress is not None:
            progress(r - 1, rounds, ratio)
        left = unturn(targets - template.forward_rig_many(q), q)                     # what the rig leaves
        s = q[:, adaptable] / span[adaptable]                                          # in range units
        if ridge is None:
            ridge = strength * float(np.mean(np.sum(s**2, axis=0)))     # fixed from here: one objective
        if ridge <= 0 or not len(adaptable):
            break                                                        # no muscle moved: nothing to learn
        n = len(adaptable)
        for k in range(len(surface.names)):
            rows = teaching[:, k]
            sk = s[rows]
            gram = sk.T @ sk
            gram.flat[:: n + 1] += ridge * local[adaptable, k]
            corrections[adaptable, k] = np.linalg.solve(gram, sk.T @ left[rows, k]) / span[adaptable, None]
        done = r
        solver = ContractionSolver(_with_corrections(rig, _marker_corrections(rig, surface, corrections)),
                                   markers, neutral, marker_set=template.marker_set)
    after = _fit_ratio(solver, targets, solver.solve_take(frames))
    if progress is not None:
        progress(done, rounds, after)
    info = {"frames": int(len(frames)), "take_frames": int(total_frames), "rounds": done,
            "fit_ratio_template": round(before, 4),
            "fit_ratio_adapted": round(after, 4)}
    return RigAdaptation(rig=rig.name, fingerprint=rig_fingerprint(rig, template.marker_set),
                         marker_set=template.marker_set, markers=surface.names, channels=rig.channels[:m],
                         corrections=corrections, strength=float(strength), info=info)


def mesh_laplacian(n_vertices: int, triangles: np.ndarray) -> sp.csr_matrix:
    """The mesh graph's uniform Laplacian (degree minus adjacency), (V, V) sparse."""
    tri = np.asarray(triangles, dtype=np.int64)
    i = np.concatenate([tri[:, 0], tri[:, 1], tri[:, 2], tri[:, 1], tri[:, 2], tri[:, 0]])
    j = np.concatenate([tri[:, 1], tri[:, 2], tri[:, 0], tri[:, 0], tri[:, 1], tri[:, 2]])
    adjacency = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n_vertices, n_vertices)).tocsr()
    adjacency.data[:] = 1.0                                                  # an edge counts once
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    return (sp.diags(degree) - adjacency).tocsr()


def extend_to_mesh(rig: Rig, adaptation: RigAdaptation, fade: float | None = None) -> np.ndarray:
    """(M, V, 3) vertex corrections: the adaptation's marker corrections on their support vertices, carried
    biharmonically over the deformable skin, zero from ``fade`` (rig units; default 1.5 times the median
    distance between a marker and its nearest neighbour) away from every marker point."""
    points = rig.marker_set(adaptation.marker_set).subset(adaptation.markers)
    fixed_values = _marker_corrections(rig, points, adaptation.corrections)
    n = len(rig.vertices)
    marked = np.zeros(n, bool)
    marked[np.unique(points.vertices)] = True
    marker_xyz = points.positions(rig.vertices)
    if fade is None:
        gaps = np.linalg.norm(marker_xyz[:, None] - marker_xyz[None], axis=-1)
        np.fill_diagonal(gaps, np.inf)
        fade = 1.5 * float(np.median(gaps.min(axis=1)))
    nearest = np.min(np.linalg.norm(rig.vertices[:, None] - marker_xyz[None], axis=-1), axis=1)
    zero = (~rig.deformable | (nearest >= fade)) & ~marked
    # Skin pieces that no marker reaches (and that the fade does not pin) stay as built, too.
    laplacian = mesh_laplacian(n, rig.triangles)
    _, label = connected_components(laplacian != 0, directed=False)
    reached = np.isin(label, np.unique(label[marked]))
    zero |= ~reached & ~marked
    free = ~(marked | zero)
    out = np.zeros_like(fixed_values)
    out[:, marked] = fixed_values[:, marked]
    if free.any():
        bilaplacian = (laplacian @ laplacian).tocsc()
        free_idx, fixed_idx = np.flatnonzero(free), np.flatnonzero(~free)
        system = splu(bilaplacian[free_idx][:, free_idx].tocsc())
        known = out[:, fixed_idx].transpose(1, 0, 2).reshape(len(fixed_idx), -1)   # (F, M * 3)
        rhs = -(bilaplacian[free_idx][:, fixed_idx] @ known)
        out[:, free_idx] = system.solve(np.asarray(rhs)).reshape(len(free_idx), len(rig.muscles), 3) \
            .transpose(1, 0, 2)
    return out


def intact_corrections(rig: Rig, vertex_corrections: np.ndarray) -> tuple[np.ndarray, dict]:
    """``(corrections, scaled)``: ``vertex_corrections`` (M, V, 3) with each muscle's scaled back, where needed,
    so that the muscle alone at either end of its declared range (every other channel at rest) leaves ``rig``'s
    face intact as the pictures draw it (the lid guard, then the torn-geometry check) whenever the rig as built
    does: the rig's ranges are chosen so (``tools/build_rig.py``), and a performer's adaptation must not undo
    that. ``scaled`` maps each muscle scaled back to the share of its correction kept (the largest intact one
    found by bisection from the rig as built, ``INTACT_BISECTIONS`` steps); a muscle that tears the face alone as
    built is left as it was (the tear is the rig's), and so is a rig deformed muscle after muscle (the book's face:
    its pictures are not the summed model checked here)."""
    from streamer.core.meshcheck import MeshChecker
    from streamer.core.warp import EyeGuard

    if rig.meta.get("sequential"):
        return np.array(vertex_corrections, dtype=np.float64, copy=True), {}
    checker = MeshChecker(rig.vertices, rig.triangles, rig.deformable)
    guard = EyeGuard.for_mesh(rig.vertices, rig.triangles, rig.deformable)
    built = rig.mesh_field
    ranges = rig.ranges
    rest = np.clip(0.0, ranges[:, 0], ranges[:, 1])
    out = np.array(vertex_corrections, dtype=np.float64, copy=True)
    scaled = {}
    n_muscles = len(rig.muscles)
    for m in range(n_muscles):
        if not out[m].any():
            continue
        # The other channels' corrections at rest (none, unless a range starts above 0).
        others = np.einsum("c,cvd->vd", np.where(np.arange(n_muscles) == m, 0.0, rest[:n_muscles]), out)
        ends = []
        for end in sorted({float(ranges[m, 0]), float(ranges[m, 1])} - {float(rest[m])}):
            q = rest.copy()
            q[m] = end
            ends.append((q, end * out[m]))

        def torn(share: float) -> bool:
            # Corrections are added to the muscles' displacement before the jaw turns the face.
            return any(checker.check(guard.apply(built.deform_adding(q, others + share * moved))).torn
                       for q, moved in ends)

        if not torn(1.0) or torn(0.0):
            continue
        low, high = 0.0, 1.0
        for _ in range(INTACT_BISECTIONS):
            mid = 0.5 * (low + high)
            low, high = (low, mid) if torn(mid) else (mid, high)
        out[m] *= low
        scaled[rig.muscles[m].name] = low
    return out, scaled


def adapt_rig(rig: Rig, adaptation: RigAdaptation, intact: bool = True) -> Rig:
    """``rig`` with the adaptation's corrections on its vertices; with ``intact`` (the default) each muscle's
    scaled back where it alone would tear the face within its range (:func:`intact_corrections`; ``meta["adapted"]
    ["intact_scaled"]`` says which, and by how much). Raises UsageError if the adaptation was learnt for another
    rig (its name or fingerprint differs)."""
    if adaptation.rig != rig.name or adaptation.fingerprint != rig_fingerprint(rig, adaptation.marker_set):
        raise UsageError(f"the rig adaptation was learnt for rig {adaptation.rig!r} as it was then "
                         f"(fingerprint {adaptation.fingerprint}); rig {rig.name!r} differs")
    if adaptation.channels != rig.channels[: len(rig.muscles)]:
        raise UsageError(f"the rig adaptation's channels differ from rig {rig.name}'s")
    unknown = set(adaptation.markers) - set(rig.marker_set(adaptation.marker_set).names)
    if unknown:
        raise UsageError(f"the rig adaptation names markers rig {rig.name}'s set {adaptation.marker_set!r} lacks: "
                         f"{', '.join(sorted(unknown)[:4])}")
    corrections = extend_to_mesh(rig, adaptation)
    scaled = {}
    if intact:
        corrections, scaled = intact_corrections(rig, corrections)
    adapted = _with_corrections(rig, corrections)
    adapted.meta["adapted"] = {"strength": adaptation.strength, **adaptation.info, "intact_scaled": scaled}
    return adapted


def performer_rig(rig: Rig, adaptation: RigAdaptation | None) -> tuple[Rig, str]:
    """The rig to solve and show a performer on: ``rig`` adapted by their calibration's ``adaptation`` when it
    was learnt for this rig, else ``rig`` as built. Returns ``(rig, status)``: status is ``"adapted"``,
    ``"as built"`` (no adaptation) or a sentence saying why the adaptation does not apply (another rig, or this
    rig changed since)."""
    if adaptation is None:
        return rig, "as built"
    if adaptation.rig != rig.name:
        return rig, f"the calibration's rig adaptation is for rig {adaptation.rig!r}, not {rig.name!r}: rig as built"
    try:
        return adapt_rig(rig, adaptation), "adapted"
    except UsageError as exc:
        return rig, f"{exc}: rig as built (calibrate again to adapt it)"
