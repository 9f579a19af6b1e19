"""The marker-driven face: a rig's mesh warped through the markers themselves, as one linear map.

What it is for. The muscle solve shows what the rig's muscles make of a frame; it leaves part of the motion
unexplained (18.6% on the AnimFace Cheeks calibration), so the exaggerated markers sit off its mesh. The warp shows
what was measured: the mesh moved so that each of the rig's marker points lands exactly on its marker, the skin
between them following smoothly.

The jaw. A jaw opening is a rotation: carried as a displacement, a 44 mm drop of the chin (88 mm at Θ = 2) folds
the mouth's corners over. So the lower face is first turned about the rig's own hinge, each vertex by its jaw
weight times the angle that best explains the jaw markers' motion (least squares, inside the rig's jaw range), as
the rig's jaw turns it; the map below carries the rest.

The map. ``W`` (V x K) such that the mesh's displacement from (the turned) rest is ``W @ D`` for the markers'
displacements ``D`` (K, 3) from (the turned) marker points, all in the rig's frame and units. Each column is a
biharmonic field over the skin: the displacement ``x`` (one coordinate, V values) minimising ``x^T Q x`` with
``Q = L^T L`` (``L`` the mesh graph's uniform Laplacian, as the rig adaptation uses), subject to

* ``B x = e_k``: the barycentric blend ``B`` (K x V) of each marker's three support vertices is 1 for marker k and
  0 for the others, so the warped marker points equal the markers (exact, to rounding);
* ``x = 0`` on the still vertices: the eyeballs (the rig's non-deformable parts), the skull, neck and ears (the
  deformable vertices farther than ``reach`` over the skin from every marker point) and the lids' rims (below).

Following the skin rather than space keeps the lips apart: the upper and lower lips are separate rows of
vertices joined only at the mouth's corners (87 mm apart over the skin on streamer-face where they are 33 mm apart
in space), so a jaw opening that carries the lower lip and chin markers down hardly reaches the upper lip, which
follows its own markers. The solve is one sparse factorisation and K right-hand sides: ``X = Q_ff^-1 B_f^T``,
``W_f = X (B_f X)^-1`` (f: the free vertices), precomputed once per rig and marker list; a frame is one product.

The eyelids. The markers sit on the lids' skin above and below the eyes, not on their rims, so they cannot say
where a rim is: carried by W, a smile's rising cheek marker carries the lower rim up with it, and the rims cross
and the eyes tear open. The lower rims (the skin within ``LID_RIM`` of an eyeball, below its centre) are
therefore held still with the skull, and the lower lids' skin between rim and marker follows the markers. The
upper lid follows its markers (a blink), down to the held lower rim and no further. The eyeballs stay put too; a
lid marker moved down carries lid vertices along a straight line into the ball, and one moved up lifts the lid
off it. :class:`EyeGuard`, the one step after the product (over the few hundred lid vertices only), first floors
each upper-lid vertex's elevation about its eyeball's centre a little above the lower rim's at its azimuth (a
soft, monotone floor: the closing lid meets the lower one without crossing or folding), then puts each vertex
near the rims back at its rest distance from the centre along the ball's radius (fully on the ball, fading out
``LID_HOLD`` off it) and keeps every vertex within ``LID_ZONE`` of a ball at least ``LID_CLEARANCE_KEPT`` of its
rest clearance off it: the lids slide over the balls. What this still leaves (the lower lids' skin folded between
the held rim and a marker that moves far toward it) is measured in docs/preview.md.

Pure: arrays in, arrays out, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numba import njit
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.sparse.linalg import splu

from streamer.core.adaptation import mesh_laplacian
from streamer.errors import UsageError

#: How far over the skin from the nearest marker point the warp reaches (rig units, mm on streamer-face): beyond
#: it the skin is the skull's and stays. The AnimFace markers are about 15 mm apart; the jaw's markers sit 40 mm
#: above the throat, whose skin then stretches over that distance when the jaw drops.
DEFAULT_REACH = 45.0
#: Skin vertices this close to an eyeball at rest (rig units) are the lids' rims: the warp holds the lower ones (the
#: AnimFace lid markers sit on the lids' skin 2.6 mm and more off the balls on streamer-face, the rims 1 to 2 mm).
LID_RIM = 2.0
#: The upper lid closes down to the held lower rim and no further: its vertices' elevation about the eyeball's
#: centre stays this many radians above the lower rim's at their azimuth, approached softly over ``LID_SOFT``
#: radians (a monotone floor: vertices keep their order, so the closing lid does not fold).
LID_GAP = 0.04
LID_SOFT = 0.05
#: Lid vertices keep at least this fraction of their rest distance outside the eyeball.
LID_CLEARANCE_KEPT = 0.8
#: Vertices this far (rig units) outside an eyeball at rest are lid vertices the guard watches.
LID_ZONE = 8.0
#: Lid vertices this close to their eyeball at rest (the lid's rim, which lies on the ball) are held at their rest
#: distance from its centre, fully on the ball and fading out to here; farther out (the lid markers sit 2.6 mm and
#: more off the ball on streamer-face) only the floor acts, so the markers stay exact.
LID_HOLD = 2.0


def _edge_graph(vertices: np.ndarray, triangles: np.ndarray) -> sp.csr_matrix:
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    graph = sp.coo_matrix((lengths, (edges[:, 0], edges[:, 1])), shape=(len(vertices),) * 2).tocsr()
    return graph.maximum(graph.T).tocsr()


def eyeballs(vertices: np.ndarray, triangles: np.ndarray, deformable: np.ndarray) -> list[tuple[np.ndarray, float,
                                                                                                 np.ndarray]]:
    """The rig's eyeballs (its non-deformable connected parts, as the rig format says): (centre (3,), radius,
    vertex indices) each, the centre and radius those of the part's bounding box."""
    still = np.flatnonzero(~np.asarray(deformable, bool))
    if not len(still):
        return []
    tris = triangles[(~deformable)[triangles].all(axis=1)]
    local = -np.ones(len(vertices), dtype=np.int64)
    local[still] = np.arange(len(still))
    graph = sp.coo_matrix((np.ones(len(tris) * 2), (local[np.r_[tris[:, 0], tris[:, 1]]],
                                                     local[np.r_[tris[:, 1], tris[:, 2]]])),
                          shape=(len(still),) * 2)
    _, label = connected_components(graph, directed=False)
    out = []
    for part in np.unique(label):
        members = still[label == part]
        pts = vertices[members]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre = (lo + hi) / 2.0
        radius = float(np.median(np.linalg.norm(pts - centre, axis=1)))
        out.append((centre, radius, members))
    return out


def _elevation(offset: np.ndarray) -> np.ndarray:
    """Elevation (radians) of points about an eyeball's centre: the angle up from its forward axis (+z) in the
    y-z plane."""
    return np.arctan2(offset[:, 1], offset[:, 2])


@njit(cache=True)
def _guard_lids(out, upper, upper_eye, upper_floor, soft, lids, eye, centres, rest, hold, floors):
    """:meth:`EyeGuard.apply` in place on ``out`` (V, 3), compiled: each step's new positions are all computed from
    the positions before it, then written, as the whole-array form does."""
    n_up = upper.shape[0]
    new_y, new_z = np.empty(n_up), np.empty(n_up)
    for i in range(n_up):
        v, e = upper[i], upper_eye[i]
        o1, o2 = out[v, 1] - centres[e, 1], out[v, 2] - centres[e, 2]
        height = np.arctan2(o1, o2) - upper_floor[i]
        turn = (height if height >= soft else soft * np.exp(min(height, soft) / soft - 1.0)) - height
        cos, sin = np.cos(turn), np.sin(turn)
        new_y[i] = centres[e, 1] + o2 * sin + o1 * cos
        new_z[i] = centres[e, 2] + o2 * cos - o1 * sin
    for i in range(n_up):
        out[upper[i], 1] = new_y[i]
        out[upper[i], 2] = new_z[i]
    n_lids = lids.shape[0]
    moved = np.empty((n_lids, 3))
    for i in range(n_lids):
        v, e = lids[i], eye[i]
        o0, o1, o2 = out[v, 0] - centres[e, 0], out[v, 1] - centres[e, 1], out[v, 2] - centres[e, 2]
        distance = max(np.sqrt(o0 * o0 + o1 * o1 + o2 * o2), 1e-12)
        wanted = max(hold[i] * rest[i] + (1.0 - hold[i]) * distance, floors[i])
        ratio = wanted / distance
        moved[i, 0] = centres[e, 0] + o0 * ratio
        moved[i, 1] = centres[e, 1] + o1 * ratio
        moved[i, 2] = centres[e, 2] + o2 * ratio
    for i in range(n_lids):
        out[lids[i], 0] = moved[i, 0]
        out[lids[i], 1] = moved[i, 1]
        out[lids[i], 2] = moved[i, 2]


@dataclass(frozen=True, eq=False)
class EyeGuard:
    """Keeps the lids on the eyeballs, in two steps (module docstring).

    1. Upper-lid vertex ``upper[i]`` (in front of eyeball ``upper_eye[i]``, above its centre) keeps its elevation
       above ``upper_floor[i]`` (the held lower rim's at its rest azimuth, plus ``LID_GAP``), softly: below
       ``floor + soft`` the height above the floor ``x`` becomes ``soft * exp(x / soft - 1)`` (monotone, smooth at
       ``floor + soft``), turned about the ball's horizontal axis (its distance from the centre kept).
    2. Lid vertex ``lids[i]`` (the deformable vertices within ``LID_ZONE`` of eyeball ``eye[i]`` at rest) has its
       distance from the ball's centre blended back toward its rest distance ``rest[i]`` by ``hold[i]`` (1 on the
       ball, 0 from ``LID_HOLD`` off it) and kept at least ``floors[i]``, along the ball's radius.
    """

    lids: np.ndarray
    eye: np.ndarray
    centres: np.ndarray
    rest: np.ndarray
    hold: np.ndarray
    floors: np.ndarray
    upper: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    upper_eye: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    upper_floor: np.ndarray = field(default_factory=lambda: np.zeros(0))
    soft: float = LID_SOFT

    @classmethod
    def for_mesh(cls, vertices, triangles, deformable, kept: float = LID_CLEARANCE_KEPT,
                 zone: float = LID_ZONE, hold: float = LID_HOLD, rim: float = LID_RIM, gap: float = LID_GAP,
                 soft: float = LID_SOFT) -> "EyeGuard":
        vertices = np.asarray(vertices, dtype=np.float64)
        deformable = np.asarray(deformable, bool)
        parts, uppers = [], []
        for i, (centre, radius, _) in enumerate(eyeballs(vertices, np.asarray(triangles), deformable)):
            offset = vertices - centre
            distance = np.linalg.norm(offset, axis=1)
            near = np.flatnonzero(deformable & (distance < radius + zone))
            clearance = np.maximum(distance[near] - radius, 0.0)
            # Smoothstep from 1 at the ball to 0 at ``hold``: no crease where the guard lets go.
            u = np.clip(clearance / hold, 0.0, 1.0)
            parts.append((near, np.full(len(near), i), centre, distance[near], 1.0 - u * u * (3.0 - 2.0 * u),
                          radius + kept * clearance))
            front = deformable & (offset[:, 2] > 0)
            lower_rim = np.flatnonzero(front & (distance < radius + rim) & (offset[:, 1] < 0))
            upper = np.flatnonzero(front & (distance < radius + zone) & (offset[:, 1] >= 0))
            if len(lower_rim) >= 2 and len(upper):
                azimuth = np.arctan2(offset[:, 0], offset[:, 2])
                order = np.argsort(azimuth[lower_rim])
                floor = np.interp(azimuth[upper], azimuth[lower_rim][order],
                                  _elevation(offset[lower_rim])[order]) + gap
                above = _elevation(offset[upper]) > floor + soft      # at rest the floor does not act
                uppers.append((upper[above], np.full(int(above.sum()), i), floor[above]))
        if not parts:
            empty = np.zeros(0)
            return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), empty, empty, empty)
        extra = {} if not uppers else dict(
            upper=np.concatenate([p[0] for p in uppers]), upper_eye=np.concatenate([p[1] for p in uppers]),
            upper_floor=np.concatenate([p[2] for p in uppers]), soft=float(soft))
        return cls(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                   np.array([p[2] for p in parts]), np.concatenate([p[3] for p in parts]),
                   np.concatenate([p[4] for p in parts]), np.concatenate([p[5] for p in parts]), **extra)

    def apply(self, vertices: np.ndarray) -> np.ndarray:
        """``vertices`` (V, 3) with the upper lids floored and the lid vertices at their held distance from their
        eyeball (a copy; the input is left alone). Compiled (one pass over each step's vertices: the contraction
        limiter runs this on every face it checks); :meth:`apply_reference` is the same steps in numpy, and the
        two agree to rounding (their ``exp``, ``sin``, ``cos`` and ``arctan2`` are the C library's and numpy's
        own: tests/core/test_warp.py)."""
        out = np.array(vertices, dtype=np.float64, order="C", copy=True)
        if out.ndim != 2 or out.shape[1] != 3:
            raise UsageError(f"the lid guard takes (V, 3) vertices, got {out.shape}")
        _guard_lids(out, self.upper, self.upper_eye, self.upper_floor, float(self.soft), self.lids, self.eye,
                    self.centres, self.rest, self.hold, self.floors)
        return out

    def apply_reference(self, vertices: np.ndarray) -> np.ndarray:
        """:meth:`apply` in numpy, whole arrays at a time: the steps as the class docstring writes them."""
        out = np.array(vertices, dtype=np.float64, copy=True)
        if len(self.upper):
            centre = self.centres[self.upper_eye]
            offset = out[self.upper] - centre
            height = _elevation(offset) - self.upper_floor
            s = self.soft
            turn = np.where(height >= s, height, s * np.exp(np.minimum(height, s) / s - 1.0)) - height
            cos, sin = np.cos(turn), np.sin(turn)
            out[self.upper, 1] = centre[:, 1] + offset[:, 2] * sin + offset[:, 1] * cos
            out[self.upper, 2] = centre[:, 2] + offset[:, 2] * cos - offset[:, 1] * sin
        if not len(self.lids):
            return out
        offset = out[self.lids] - self.centres[self.eye]
        distance = np.maximum(np.linalg.norm(offset, axis=1), 1e-12)
        wanted = np.maximum(self.hold * self.rest + (1.0 - self.hold) * distance, self.floors)
        out[self.lids] = self.centres[self.eye] + offset * (wanted / distance)[:, None]
        return out


@dataclass(frozen=True, eq=False)
class MarkerWarp:
    """A rig's mesh driven by marker points (K, 3) in the rig's frame: the jaw's rotation fitted to the markers
    (:meth:`jaw_angle`) turns the lower face about the rig's hinge, then ``W`` carries what the rotation leaves of
    each marker's displacement over the skin, then the eye guard. Every marker point lands on its marker (the
    guard aside: a lid marker pushed into its eyeball rides on the ball).

    Attributes:
        markers: the K marker names, the columns of ``weights``.
        rest_vertices: (V, 3) the rig's rest mesh.
        rest_points: (K, 3) the markers' points on the rest mesh.
        weights: (V, K) the map W (zero rows on still vertices).
        still: (V,) bool, the vertices held at rest (eyeballs, skull).
        guard: the lid guard.
        support, support_weights: (K, 3) each marker point's three vertices and blend weights.
        jaw: the rig's :class:`~streamer.core.muscles.JawRotation`, or None (no jaw: W carries everything).
        jaw_weights: (V,) each vertex's share of the jaw's angle; marker_jaw_weights (K,) each marker point's.
    """

    markers: tuple[str, ...]
    rest_vertices: np.ndarray
    rest_points: np.ndarray
    weights: np.ndarray
    still: np.ndarray
    guard: EyeGuard
    support: np.ndarray | None = None
    support_weights: np.ndarray | None = None
    jaw: object = None
    jaw_weights: np.ndarray | None = None
    marker_jaw_weights: np.ndarray | None = None

    def jaw_angle(self, points) -> float:
        """The jaw angle (radians, inside the rig's range) whose rotation best explains the markers' displacement
        (least squares over the seen markers, each weighted by its jaw weight; Gauss-Newton from the rest)."""
        if self.jaw is None:
            return 0.0
        y = np.asarray(points, dtype=np.float64)
        seen = np.isfinite(y).all(axis=1) & (self.marker_jaw_weights > 0)
        if not seen.any():
            return 0.0
        # The marker points as the turned mesh carries them: each the blend of its three turned support vertices.
        support, blend, y = self.support[seen], self.support_weights[seen], y[seen]
        rest, w = self.rest_vertices[support].reshape(-1, 3), self.jaw_weights[support].reshape(-1)
        angle = 0.0
        for _ in range(6):
            turned = self.jaw.rotate(rest, w * angle)
            points = np.einsum("kj,kjd->kd", blend, turned.reshape(-1, 3, 3))
            rates = (w[:, None] * np.cross(self.jaw.axis, turned - self.jaw.pivot)).reshape(-1, 3, 3)
            tangent = np.einsum("kj,kjd->kd", blend, rates)
            step = float(np.sum(tangent * (y - points)) / max(float(np.sum(tangent * tangent)), 1e-12))
            angle = min(max(angle + step, self.jaw.low), self.jaw.high)
            if abs(step) < 1e-9:
                break
        return angle

    def _turned(self, angle: float) -> tuple[np.ndarray, np.ndarray]:
        """(rest mesh, rest marker points) turned by the jaw at ``angle``."""
        if self.jaw is None or angle == 0.0:
            return self.rest_vertices, self.rest_points
        turned = self.jaw.rotate(self.rest_vertices, self.jaw_weights * angle)
        # The marker points as the turned mesh carries them (the blend of their turned support vertices), so W's
        # exactness at the markers holds whatever the angle.
        return turned, np.einsum("kj,kjd->kd", self.support_weights, turned[self.support])

    def displacement(self, points, angle: float = 0.0) -> np.ndarray:
        """(V, 3) ``W`` applied to what the jaw's rotation by ``angle`` leaves of the markers' displacement; a
        missing (NaN) marker counts as turned with the jaw and otherwise at rest."""
        _, turned_points = self._turned(angle)
        d = np.asarray(points, dtype=np.float64) - turned_points
        d = np.where(np.isfinite(d), d, 0.0)
        return self.weights @ d

    def unguarded(self, points) -> np.ndarray:
        """(V, 3) the warped mesh before the eye guard."""
        angle = self.jaw_angle(points)
        turned, _ = self._turned(angle)
        return turned + self.displacement(points, angle)

    def vertices(self, points) -> np.ndarray:
        """(V, 3) the warped mesh for marker points (K, 3) in the rig's frame, lids kept on the eyeballs."""
        return self.guard.apply(self.unguarded(points))


def marker_warp(rig, markers=None, marker_set: str | None = None, reach: float = DEFAULT_REACH,
                rim: float = LID_RIM) -> MarkerWarp:
    """The :class:`MarkerWarp` of ``rig`` for ``markers`` (names; default: the whole marker set), on its marker set
    ``marker_set`` (default: the one sharing the most names). Markers the set lacks are left out; UsageError if
    fewer than 3 remain."""
    if not rig.marker_sets:
        raise UsageError(f"rig {rig.name} has no marker set to warp by")
    if marker_set is None:
        wanted = None if markers is None else set(markers)
        marker_set = max(rig.marker_sets, key=lambda n: len(rig.marker_sets[n].names) if wanted is None
                         else len(wanted & set(rig.marker_sets[n].names)))
    points = rig.marker_set(marker_set)
    names = points.names if markers is None else tuple(m for m in markers if m in points.names)
    if len(names) < 3:
        raise UsageError(f"rig {rig.name}'s marker set {marker_set} names {len(names)} of the markers; the warp "
                         "needs 3 or more")
    points = points.subset(names)
    vertices, triangles = rig.vertices, rig.triangles
    n, k = len(vertices), len(names)
    deformable = np.asarray(rig.deformable, bool)

    support = np.unique(points.vertices)
    over_skin = dijkstra(_edge_graph(vertices, triangles), indices=support, min_only=True)
    still = ~deformable | (over_skin > reach)
    # The lower lids' rims stay on the eyeballs (module docstring): no marker says where a rim is.
    for centre, radius, _ in eyeballs(vertices, triangles, deformable):
        still |= deformable & (np.linalg.norm(vertices - centre, axis=1) < radius + rim) & (vertices[:, 1] < centre[1])
    still[support] = False
    if not deformable[support].all():
        raise UsageError(f"rig {rig.name}: a marker of set {marker_set} sits on a non-deformable part")

    blend = sp.coo_matrix((points.weights.ravel(), (np.repeat(np.arange(k), 3), points.vertices.ravel())),
                          shape=(k, n)).tocsr()
    laplacian = mesh_laplacian(n, triangles)
    bilaplacian = (laplacian.T @ laplacian).tocsc()
    free = np.flatnonzero(~still)
    q_ff = bilaplacian[free][:, free].tocsc()
    # A free piece of skin that no still vertex anchors would leave Q_ff singular (a constant costs nothing);
    # a tiny membrane term anchors it without changing the anchored solution measurably.
    q_ff = q_ff + sp.identity(len(free), format="csc") * (1e-9 * float(abs(q_ff).max()))
    b_f = blend[:, free].toarray()
    x = splu(q_ff).solve(np.ascontiguousarray(b_f.T))              # (F, K)
    gram = b_f @ x                                                  # (K, K)
    try:
        w_free = np.linalg.solve(gram.T, x.T).T                     # X (B X)^-1
    except np.linalg.LinAlgError as exc:
        raise UsageError(f"rig {rig.name}: two markers of set {marker_set} share their support vertices; "
                         "the warp cannot hold both") from exc
    weights = np.zeros((n, k))
    weights[free] = w_free
    jaw_weights = np.asarray(rig.jaw_weights, dtype=np.float64) if rig.jaw is not None else None
    return MarkerWarp(markers=names, rest_vertices=vertices.copy(), rest_points=points.positions(vertices),
                      weights=weights, still=still,
                      guard=EyeGuard.for_mesh(vertices, triangles, deformable), support=points.vertices,
                      support_weights=points.weights, jaw=rig.jaw, jaw_weights=jaw_weights,
                      marker_jaw_weights=None if jaw_weights is None else np.einsum(
                          "kj,kj->k", points.weights, jaw_weights[points.vertices]))
