"""Torn geometry, measured: what a deformed face mesh must not do, per frame, against its rest mesh.

* **Flipped triangles**: a triangle whose normal turns more than ``FLIP_DEGREES`` from its rest normal (a fold:
  lids or lips crossing, skin turned inside out).
* **Stretched triangles**: an edge longer than ``STRETCH_LIMIT`` times its rest length (skin torn open), or
  shorter than ``1 / STRETCH_LIMIT`` of it (skin crushed into a crease).
* **Lids in the eyeballs**: a skin vertex or edge midpoint near an eyeball (within its radius plus ``LID_ZONE``
  at rest) closer to the ball's centre than its radius: the lid behind or through the ball.

:meth:`MeshChecker.hold_intact` is the one remedy, the last step before a face is drawn: where a deformation
would tear the skin it scales the displacement back toward the rest pose, locally and continuously (module
constants ``HOLD_*``), and leaves every intact part of the face exactly as it was.

Pure: arrays in, counts (or arrays) out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numba import njit
from scipy.sparse.csgraph import dijkstra

from streamer.core.warp import LID_ZONE, eyeballs

#: A triangle turned further than this from its rest orientation is folded over.
FLIP_DEGREES = 90.0
#: Edges may stretch to this many times their rest length (a jaw opening stretches the lips' corners about 2.5
#: times on streamer-face) or shrink to its inverse.
STRETCH_LIMIT = 4.0
#: A lid vertex this much (rig units) inside its eyeball counts as in it (rounding aside).
INSIDE_TOLERANCE = 1e-6
#: ``hold_intact`` keeps the skin inside tighter bounds than the checker's, so that the lid guard after it (which
#: moves lid vertices by fractions of a millimetre) cannot carry it over them.
HOLD_FLIP_DEGREES = 80.0
HOLD_STRETCH = 3.6
HOLD_LID_MARGIN = 0.05
#: How fast the held-back fraction ``t`` of a displacement recovers away from a tear: along an edge, ``t`` may
#: change by no more than what adds this strain to the edge (``HOLD_FADE`` times its rest length over the larger
#: displacement of its two ends), so the held-back patch fades into the free skin without a crease, widely where
#: the skin moves far (the jaw) and within a ring or two where it hardly moves.
HOLD_FADE = 0.3
#: Rounds of scaling back; each finds, per faulty element, the largest intact fraction of its displacement.
HOLD_ROUNDS = 8
#: Bisection steps for that fraction (2^-12: finer than the eye can see).
HOLD_BISECTIONS = 12


@dataclass(frozen=True)
class MeshFaults:
    """Counts of the faults of one deformed mesh; ``worst_stretch`` the largest edge length ratio (either way,
    >= 1), ``deepest`` how far (rig units) the deepest lid point is inside its eyeball (0: none)."""

    flipped: int
    stretched: int
    lid_inside: int
    worst_stretch: float
    deepest: float

    @property
    def torn(self) -> bool:
        return bool(self.flipped or self.stretched or self.lid_inside)


class MeshChecker:
    """Checks deformed versions of one rest mesh (vertices (V, 3), triangles (F, 3), deformable (V,))."""

    def __init__(self, vertices, triangles, deformable, flip_degrees: float = FLIP_DEGREES,
                 stretch_limit: float = STRETCH_LIMIT):
        self.rest = np.asarray(vertices, dtype=np.float64)
        deformable = np.asarray(deformable, bool)
        tris = np.asarray(triangles, dtype=np.int64)
        self.triangles = tris[deformable[tris].all(axis=1)]      # the skin's triangles (eyeballs are rigid)
        self.rest_normals = self._normals(self.rest)
        keep = np.linalg.norm(self.rest_normals, axis=1) > 0
        self.triangles, self.rest_normals = self.triangles[keep], self.rest_normals[keep]
        self.rest_normals /= np.linalg.norm(self.rest_normals, axis=1)[:, None]
        edges = np.sort(np.concatenate([self.triangles[:, [0, 1]], self.triangles[:, [1, 2]],
                                        self.triangles[:, [2, 0]]]), axis=1)
        self.edges = np.unique(edges, axis=0)
        self.rest_lengths = np.linalg.norm(self.rest[self.edges[:, 0]] - self.rest[self.edges[:, 1]], axis=1)
        self.cos_limit = float(np.cos(np.radians(flip_degrees)))
        #: The hold's flip bound as a cosine (the limiter's checks run many times a frame: computed once).
        self.hold_cos_limit = float(np.cos(np.radians(HOLD_FLIP_DEGREES)))
        self.stretch_limit = float(stretch_limit)
        self._incidence = None      # built by the first near()
        self._whole = None          # every element, as a MeshPart (the first faulty_vertices builds it)
        self.balls = []
        for centre, radius, _ in eyeballs(self.rest, tris, deformable):
            near_v = np.flatnonzero(deformable & (np.linalg.norm(self.rest - centre, axis=1) < radius + LID_ZONE))
            mids = 0.5 * (self.rest[self.edges[:, 0]] + self.rest[self.edges[:, 1]])
            near_e = np.flatnonzero(np.linalg.norm(mids - centre, axis=1) < radius + LID_ZONE)
            self.balls.append((centre, radius, near_v, near_e))
        # The hold's lid points (vertices, and edges by their midpoints) and how near each may come to its ball's
        # centre: a point on the ball at rest may stay there, so no floor is above the point's rest distance.
        self.lid_points = []
        for centre, radius, near_v, near_e in self.balls:
            for elements in (near_v[:, None], self.edges[near_e]):
                floor = np.minimum(radius + HOLD_LID_MARGIN,
                                   np.linalg.norm(self.rest[elements].mean(axis=1) - centre, axis=1) - 1e-9)
                # C-contiguous, as the compiled check's one variant takes them (compiled.warm_up compiles it).
                self.lid_points.append((np.ascontiguousarray(centre, dtype=np.float64),
                                        np.ascontiguousarray(elements), floor))

    def _normals(self, v):
        a = v[self.triangles[:, 0]]
        return _cross(v[self.triangles[:, 1]] - a, v[self.triangles[:, 2]] - a)

    def hold_spec(self) -> dict:
        """What a copy of :meth:`hold_intact` elsewhere needs (the preview page's: streamer/web/hold.js), as plain
        lists: the skin's triangles and edges, the lid points and their floors, and the bounds."""
        return {"triangles": self.triangles.reshape(-1).tolist(), "edges": self.edges.reshape(-1).tolist(),
                "lid_points": [{"centre": [float(x) for x in centre], "size": int(elements.shape[1]),
                                "elements": elements.reshape(-1).tolist(), "floor": [round(float(f), 6) for f in floor]}
                               for centre, elements, floor in self.lid_points],
                "flip_cos": self.hold_cos_limit, "stretch": HOLD_STRETCH, "fade": HOLD_FADE,
                "rounds": HOLD_ROUNDS, "bisections": HOLD_BISECTIONS}

    def _fade(self, t, d):
        """``t`` lowered where a neighbour's is lower, so that it recovers along each edge by at most ``HOLD_FADE``
        times the edge's rest length over its ends' larger displacement ``d``: the shortest paths from every held
        vertex (a virtual source joined to each vertex ``u`` by an edge of weight ``t[u]``)."""
        held = np.flatnonzero(t < 1.0)
        if not len(held):
            return t
        n = len(t)
        reach = np.maximum(np.linalg.norm(d[self.edges[:, 0]], axis=1), np.linalg.norm(d[self.edges[:, 1]], axis=1))
        step = HOLD_FADE * self.rest_lengths / np.maximum(reach, 1e-12) + 1e-12     # dijkstra skips 0 weights
        rows = np.concatenate([self.edges[:, 0], self.edges[:, 1], np.full(len(held), n)])
        cols = np.concatenate([self.edges[:, 1], self.edges[:, 0], held])
        weights = np.concatenate([step, step, t[held] + 1e-12])
        graph = sp.csr_matrix((weights, (rows, cols)), shape=(n + 1, n + 1))
        from_held = dijkstra(graph, indices=n, limit=1.0 + 1e-9)[:n]
        return np.minimum(t, np.maximum(from_held - 1e-12, 0.0))

    def _faulty(self, v, cos_limit):
        """The faulty elements of ``v`` by the hold's bounds: ``[(vertex ids (E, m), test, payload), ...]``, one
        entry per kind (triangles, edges, lid points per eyeball); ``test(w, payload)`` says which of the elements
        at positions ``w`` (E, m, 3) are still faulty."""
        out = []
        bad = _flipped(v[self.triangles], self.rest_normals, cos_limit)
        if bad.any():
            out.append((self.triangles[bad], _flipped, (self.rest_normals[bad], cos_limit)))
        bad = _stretched(v[self.edges], self.rest_lengths, HOLD_STRETCH)
        if bad.any():
            out.append((self.edges[bad], _stretched, (self.rest_lengths[bad], HOLD_STRETCH)))
        for centre, elements, floor in self.lid_points:
            bad = _inside(v[elements], centre, floor)
            if bad.any():
                out.append((elements[bad], _inside, (centre, floor[bad])))
        return out

    def faulty_vertices(self, vertices) -> np.ndarray:
        """(V,) bool: the vertices of every element that is faulty by the hold's bounds (the elements
        :meth:`hold_intact` would scale back). Compiled passes, the triangles and edges in one, each eyeball's
        lid points in another (about a tenth of the time numpy's whole-array form takes on a rig's mesh: this runs
        many times a frame in :class:`~streamer.core.intact.IntactLimiter`); the same decisions as
        :meth:`_faulty`, tested."""
        if self._whole is None:
            self._whole = MeshPart(self.triangles, self.rest_normals, self.edges, self.rest_lengths, self.lid_points,
                                   self.hold_cos_limit)
        return self._whole.faulty_vertices(vertices)

    def near(self, vertices) -> "MeshPart":
        """The part of the skin's checks that touches ``vertices`` (V,) bool: its triangles, edges and lid points
        with a vertex among them (a fault there, and the ring of elements around it), in their order here, as a
        :class:`MeshPart` whose ``faulty_vertices`` runs the same compiled tests on those elements only."""
        idx = np.flatnonzero(np.asarray(vertices, dtype=bool))
        if self._incidence is None:
            n = len(self.rest)
            self._incidence = [_Incidence(self.triangles, n), _Incidence(self.edges, n),
                               *[_Incidence(elements, n) for _, elements, _ in self.lid_points]]
        tris, edges, *lids = [incidence.touching(idx) for incidence in self._incidence]
        lid_points = [(centre, np.ascontiguousarray(elements[rows]), np.ascontiguousarray(floor[rows]))
                      for (centre, elements, floor), rows in zip(self.lid_points, lids) if len(rows)]
        return MeshPart(np.ascontiguousarray(self.triangles[tris]), np.ascontiguousarray(self.rest_normals[tris]),
                        np.ascontiguousarray(self.edges[edges]), np.ascontiguousarray(self.rest_lengths[edges]),
                        lid_points, self.hold_cos_limit)

    def hold_intact(self, vertices) -> np.ndarray:
        """``vertices`` (V, 3) with every torn part of the skin scaled back toward the rest pose (a copy).

        Each vertex keeps a fraction ``t`` of its displacement from rest (1 where the skin is intact). Per round,
        each faulty element (a triangle turned more than ``HOLD_FLIP_DEGREES``, an edge stretched or crushed beyond
        ``HOLD_STRETCH``, a lid point within ``HOLD_LID_MARGIN`` of the inside of its eyeball) finds the fraction of
        its vertices' current displacements nearest to 1 at which it is intact (at 0 it is at rest, which is): first
        the largest intact one of 1 - 2^-k, then bisection up to the next (:func:`_nearest_intact_bracket`); each
        vertex's ``t`` is scaled by the smallest fraction of its elements, and ``t`` is then lowered around it so
        that along each edge it recovers by no more than adds ``HOLD_FADE`` of strain (:meth:`_fade`). Within a
        round these steps are continuous in the input (to the bisection's resolution); a round can make a new fault
        where a held element meets one that is not, and whether it does can turn on a micrometre of input, so a face
        moving through such a pose can be held back by millimetres more from one frame to the next (measured on the
        Jaw excerpt at Θ = 2: 1.6 or 16 mm for a 1 µm difference). After ``HOLD_ROUNDS`` rounds, whatever is still
        torn is put at rest, round by round (the one step that is not continuous; each such round puts at least one
        more vertex at rest, and a mesh at rest is intact), so the result is intact by these bounds, always.
        ``tools/bench_hold.py`` measures how much is held on the shared takes.
        """
        v = np.array(vertices, dtype=np.float64, copy=True)
        d = v - self.rest
        t = np.ones(len(v))
        for round_ in range(HOLD_ROUNDS + len(v) + 1):
            faulty = self._faulty(v, self.hold_cos_limit)
            if not faulty:
                return v
            scale = np.ones(len(v))
            moved = t[:, None] * d
            for elements, test, payload in faulty:
                if round_ >= HOLD_ROUNDS:        # still torn: at rest
                    scale[elements.ravel()] = 0.0
                    continue
                rest, step = self.rest[elements], moved[elements]
                low, high = _nearest_intact_bracket(test, rest, step, payload)
                for _ in range(HOLD_BISECTIONS):
                    mid = 0.5 * (low + high)
                    # Each element scaled by its own fraction (a vertex two elements share takes each's in turn).
                    torn = test(rest + mid[:, None, None] * step, *payload)
                    high = np.where(torn, mid, high)
                    low = np.where(torn, low, mid)
                np.minimum.at(scale, elements.ravel(), np.repeat(low, elements.shape[1]))
            t = self._fade(t * scale, d)
            v = self.rest + t[:, None] * d
        return self.rest.copy()      # not reached: each last-resort round puts one more vertex at rest

    def check(self, vertices) -> MeshFaults:
        v = np.asarray(vertices, dtype=np.float64)
        normals = self._normals(v)
        length = np.linalg.norm(normals, axis=1)
        cos = np.einsum("ij,ij->i", normals, self.rest_normals) / np.maximum(length, 1e-300)
        flipped = int(np.sum((cos < self.cos_limit) | (length == 0)))
        lengths = np.linalg.norm(v[self.edges[:, 0]] - v[self.edges[:, 1]], axis=1)
        ratio = np.maximum(lengths / self.rest_lengths, self.rest_lengths / np.maximum(lengths, 1e-300))
        stretched = int(np.sum(ratio > self.stretch_limit))
        inside, deepest = 0, 0.0
        for centre, radius, near_v, near_e in self.balls:
            points = np.concatenate([v[near_v], 0.5 * (v[self.edges[near_e, 0]] + v[self.edges[near_e, 1]])])
            depth = radius - np.linalg.norm(points - centre, axis=1)
            inside += int(np.sum(depth > INSIDE_TOLERANCE))
            deepest = max(deepest, float(depth.max(initial=0.0)))
        return MeshFaults(flipped=flipped, stretched=stretched, lid_inside=inside,
                          worst_stretch=float(ratio.max(initial=1.0)), deepest=max(deepest, 0.0))


class _Incidence:
    """Which elements (rows of an (E, k) array of vertex indices) each vertex belongs to, compressed."""

    def __init__(self, elements: np.ndarray, n_vertices: int):
        flat = elements.reshape(-1)
        order = np.argsort(flat, kind="stable")
        self.element = (order // elements.shape[1]).astype(np.intp)
        self.start = np.searchsorted(flat[order], np.arange(n_vertices + 1)).astype(np.intp)

    def touching(self, vertices: np.ndarray) -> np.ndarray:
        """The elements with a vertex among ``vertices`` (indices), each once, in ascending order."""
        starts, ends = self.start[vertices], self.start[vertices + 1]
        counts = ends - starts
        slots = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        return np.unique(self.element[slots])


class MeshPart:
    """Some of a :class:`MeshChecker`'s elements (:meth:`MeshChecker.near`), checked by the same bounds."""

    def __init__(self, triangles, rest_normals, edges, rest_lengths, lid_points, cos_limit):
        self.triangles, self.rest_normals = triangles, rest_normals
        self.edges, self.rest_lengths = edges, rest_lengths
        self.lid_points = lid_points
        self.cos_limit = cos_limit

    def faulty_vertices(self, vertices) -> np.ndarray:
        """(V,) bool: the vertices of this part's elements that are faulty by the hold's bounds."""
        v = np.ascontiguousarray(vertices, dtype=np.float64)
        bad = np.zeros(len(v), dtype=np.bool_)
        _mark_faulty_skin(v, self.triangles, self.rest_normals, self.cos_limit, self.edges, self.rest_lengths,
                          HOLD_STRETCH, bad)
        for centre, elements, floor in self.lid_points:
            _mark_inside(v, elements, centre, floor, bad)
        return bad


def _nearest_intact_bracket(test, rest, step, payload):
    """(low, high) per element: low the largest of 1 - 2^-k (k = HOLD_BISECTIONS down to 1) at which the element,
    at ``rest + f step``, is intact (0 if none is), high the grid point above it (1 above the top one).

    The bisection that follows looks only between them. Searched from 1 down because a fault need not be monotone
    along the path: an element torn by a hair at 1 but also in the middle of the way (a triangle turning through
    80 degrees and back) would, bisected on [0, 1] from 0.5, be held back to a small fraction or not depending on a
    micrometre of input, a jump of millimetres between two frames that differ by nothing visible."""
    n = len(rest)
    low, high, found = np.zeros(n), np.full(n, 0.5), np.zeros(n, dtype=bool)
    for k in range(HOLD_BISECTIONS, 0, -1):
        f = 1.0 - 2.0 ** -k
        new = ~found & ~test(rest + f * step, *payload)
        low[new] = f
        high[new] = 1.0 if k == HOLD_BISECTIONS else 1.0 - 2.0 ** -(k + 1)
        found |= new
        if found.all():
            break
    return low, high


@njit(cache=True)
def _mark_faulty_skin(v, triangles, rest_normals, cos_limit, edges, rest_lengths, stretch, bad):
    """Marks in ``bad`` the vertices of the triangles :func:`_flipped` and the edges :func:`_stretched` finds
    (the same tests, written out element by element)."""
    for i in range(triangles.shape[0]):
        a, b, c = triangles[i, 0], triangles[i, 1], triangles[i, 2]
        ux, uy, uz = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
        wx, wy, wz = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
        nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        length = np.sqrt(nx * nx + ny * ny + nz * nz)
        dot = nx * rest_normals[i, 0] + ny * rest_normals[i, 1] + nz * rest_normals[i, 2]
        if length == 0.0 or dot / max(length, 1e-300) < cos_limit:
            bad[a] = bad[b] = bad[c] = True
    for i in range(edges.shape[0]):
        a, b = edges[i, 0], edges[i, 1]
        dx, dy, dz = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        rest = rest_lengths[i]
        if max(length / rest, rest / max(length, 1e-300)) > stretch:
            bad[a] = bad[b] = True


@njit(cache=True)
def _mark_inside(v, elements, centre, floor, bad):
    """Marks in ``bad`` the vertices of the lid points :func:`_inside` finds (the same test, point by point: the
    mean of the element's vertices, its distance from the centre summed in the same order)."""
    m = elements.shape[1]
    for i in range(elements.shape[0]):
        px = py = pz = 0.0
        for j in range(m):
            k = elements[i, j]
            px += v[k, 0]
            py += v[k, 1]
            pz += v[k, 2]
        dx, dy, dz = px / m - centre[0], py / m - centre[1], pz / m - centre[2]
        if np.sqrt(dx * dx + dy * dy + dz * dz) < floor[i]:
            for j in range(m):
                bad[elements[i, j]] = True


def _flipped(w, rest_normals, cos_limit):
    """(E,) which triangles at ``w`` (E, 3, 3) turned further than ``cos_limit`` from ``rest_normals``."""
    normals = _cross(w[:, 1] - w[:, 0], w[:, 2] - w[:, 0])
    length = np.linalg.norm(normals, axis=1)
    cos = np.einsum("ij,ij->i", normals, rest_normals) / np.maximum(length, 1e-300)
    return (cos < cos_limit) | (length == 0)


def _stretched(w, rest_lengths, limit):
    """(E,) which edges at ``w`` (E, 2, 3) are longer or shorter than ``limit`` times their rest lengths."""
    lengths = np.linalg.norm(w[:, 1] - w[:, 0], axis=1)
    return np.maximum(lengths / rest_lengths, rest_lengths / np.maximum(lengths, 1e-300)) > limit


def _inside(w, centre, floor):
    """(E,) which lid points (the mean of each element's vertices, ``w`` (E, m, 3)) are closer to the eyeball's
    centre than ``floor`` (E,)."""
    return np.linalg.norm(w.mean(axis=1) - centre, axis=1) < floor


def _cross(a, b):
    """Row-wise cross products of (N, 3) arrays (np.cross's generality costs several times this)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out
