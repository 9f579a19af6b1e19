"""The marker-driven face: a rig's mesh warped through the markers themselves, as one linear map.

What it is for. The muscle solve shows what the rig's muscles make of a frame; it leaves part of the motion
unexplained (18.6% on the AnimFace Cheeks calibration), so the exaggerated markers sit off its mesh. The warp shows
what was measured: the mesh moved so that each of the rig's marker points lands exactly on its marker, the skin
between them following smoothly.

The map. ``W`` (V x K) such that the mesh's displacement from rest is ``W @ D`` for the markers' displacements ``D``
(K, 3) from the rig's marker points (all in the rig's frame and units). Each column is a biharmonic field over the
skin: the displacement ``x`` (one coordinate, V values) minimising ``x^T Q x`` with ``Q = L^T L`` (``L`` the mesh
graph's uniform Laplacian, as the rig adaptation uses), subject to

* ``B x = e_k``: the barycentric blend ``B`` (K x V) of each marker's three support vertices is 1 for marker k and
  0 for the others, so the warped marker points equal the markers (exact, to rounding);
* ``x = 0`` on the still vertices: the eyeballs (the rig's non-deformable parts) and the skull, neck and ears:
  the deformable vertices farther than ``reach`` over the skin from every marker point.

Following the skin rather than space keeps the lips apart: the upper and lower lips are separate rows of
vertices joined only at the mouth's corners (87 mm apart over the skin on streamer-face where they are 33 mm apart
in space), so a jaw opening that carries the lower lip and chin markers down hardly reaches the upper lip, which
follows its own markers. The solve is one sparse factorisation and K right-hand sides: ``X = Q_ff^-1 B_f^T``,
``W_f = X (B_f X)^-1`` (f: the free vertices), precomputed once per rig and marker list; a frame is one product.

The eyelids. The lids are skin wrapped round the eyeballs, which stay put; a lid marker moved down (a blink,
doubled by Θ = 2) carries lid vertices along a straight line, into the ball. :class:`EyeGuard` keeps every lid
vertex at least its own rest clearance's ``LID_CLEARANCE_KEPT`` fraction outside its eyeball, pushing it out
along the ball's radius: the one step after the product, over the few hundred lid vertices only.

Pure: arrays in, arrays out, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.sparse.linalg import splu

from streamer.core.adaptation import mesh_laplacian
from streamer.errors import UsageError

#: How far over the skin from the nearest marker point the warp reaches (rig units, mm on streamer-face): beyond
#: it the skin is the skull's and stays. The AnimFace markers are about 15 mm apart; the jaw's markers sit 40 mm
#: above the throat, whose skin then stretches over that distance when the jaw drops.
DEFAULT_REACH = 45.0
#: Lid vertices keep at least this fraction of their rest distance outside the eyeball.
LID_CLEARANCE_KEPT = 0.5
#: Vertices this far (rig units) outside an eyeball at rest are lid vertices the guard watches.
LID_ZONE = 8.0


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


@dataclass(frozen=True, eq=False)
class EyeGuard:
    """Keeps lid vertices outside the eyeballs: vertex ``lids[i]`` at least ``floors[i]`` from ``centres[eye[i]]``.
    """

    lids: np.ndarray
    eye: np.ndarray
    centres: np.ndarray
    floors: np.ndarray

    @classmethod
    def for_mesh(cls, vertices, triangles, deformable, kept: float = LID_CLEARANCE_KEPT,
                 zone: float = LID_ZONE) -> "EyeGuard":
        vertices = np.asarray(vertices, dtype=np.float64)
        deformable = np.asarray(deformable, bool)
        lids, eye, centres, floors = [], [], [], []
        for i, (centre, radius, _) in enumerate(eyeballs(vertices, np.asarray(triangles), deformable)):
            distance = np.linalg.norm(vertices - centre, axis=1)
            near = np.flatnonzero(deformable & (distance < radius + zone))
            clearance = np.maximum(distance[near] - radius, 0.0)
            lids.append(near)
            eye.append(np.full(len(near), i))
            centres.append(centre)
            floors.append(radius + kept * clearance)
        if not lids:
            return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0))
        return cls(np.concatenate(lids), np.concatenate(eye), np.array(centres), np.concatenate(floors))

    def apply(self, vertices: np.ndarray) -> np.ndarray:
        """``vertices`` (V, 3) with every lid vertex inside its floor pushed out along the eyeball's radius (a
        copy; the input is left alone)."""
        out = np.array(vertices, dtype=np.float64, copy=True)
        if not len(self.lids):
            return out
        offset = out[self.lids] - self.centres[self.eye]
        distance = np.linalg.norm(offset, axis=1)
        inside = distance < self.floors
        if inside.any():
            scale = self.floors[inside] / np.maximum(distance[inside], 1e-12)
            out[self.lids[inside]] = self.centres[self.eye[inside]] + offset[inside] * scale[:, None]
        return out


@dataclass(frozen=True, eq=False)
class MarkerWarp:
    """A rig's mesh driven by marker points: ``vertices(points)`` is the rest mesh plus ``W @ (points -
    rest_points)``, then the eye guard.

    Attributes:
        markers: the K marker names, the columns of ``weights``.
        rest_vertices: (V, 3) the rig's rest mesh.
        rest_points: (K, 3) the markers' points on the rest mesh.
        weights: (V, K) the map W (zero rows on still vertices).
        still: (V,) bool, the vertices held at rest (eyeballs, skull).
        guard: the lid guard.
    """

    markers: tuple[str, ...]
    rest_vertices: np.ndarray
    rest_points: np.ndarray
    weights: np.ndarray
    still: np.ndarray
    guard: EyeGuard

    def displacement(self, points) -> np.ndarray:
        """(V, 3) the mesh's displacement for marker points (K, 3) in the rig's frame; a missing (NaN) marker
        counts as at rest."""
        d = np.asarray(points, dtype=np.float64) - self.rest_points
        d = np.where(np.isfinite(d), d, 0.0)
        return self.weights @ d

    def vertices(self, points) -> np.ndarray:
        """(V, 3) the warped mesh for marker points (K, 3) in the rig's frame, lids kept outside the eyeballs."""
        return self.guard.apply(self.rest_vertices + self.displacement(points))


def marker_warp(rig, markers=None, marker_set: str | None = None, reach: float = DEFAULT_REACH) -> MarkerWarp:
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
    return MarkerWarp(markers=names, rest_vertices=vertices.copy(), rest_points=points.positions(vertices),
                      weights=weights, still=still,
                      guard=EyeGuard.for_mesh(vertices, triangles, deformable))
