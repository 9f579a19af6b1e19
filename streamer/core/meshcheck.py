"""Torn geometry, measured: what a deformed face mesh must not do, per frame, against its rest mesh.

* **Flipped triangles**: a triangle whose normal turns more than ``FLIP_DEGREES`` from its rest normal (a fold:
  lids or lips crossing, skin turned inside out).
* **Stretched triangles**: an edge longer than ``STRETCH_LIMIT`` times its rest length (skin torn open), or
  shorter than ``1 / STRETCH_LIMIT`` of it (skin crushed into a crease).
* **Lids in the eyeballs**: a skin vertex or edge midpoint near an eyeball (within its radius plus ``LID_ZONE``
  at rest) closer to the ball's centre than its radius: the lid behind or through the ball.

Pure: arrays in, counts out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from streamer.core.warp import LID_ZONE, eyeballs

#: A triangle turned further than this from its rest orientation is folded over.
FLIP_DEGREES = 90.0
#: Edges may stretch to this many times their rest length (a jaw opening stretches the lips' corners about 2.5
#: times on streamer-face) or shrink to its inverse.
STRETCH_LIMIT = 4.0
#: A lid vertex this much (rig units) inside its eyeball counts as in it (rounding aside).
INSIDE_TOLERANCE = 1e-6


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
        self.stretch_limit = float(stretch_limit)
        self.balls = []
        for centre, radius, _ in eyeballs(self.rest, tris, deformable):
            near_v = np.flatnonzero(deformable & (np.linalg.norm(self.rest - centre, axis=1) < radius + LID_ZONE))
            mids = 0.5 * (self.rest[self.edges[:, 0]] + self.rest[self.edges[:, 1]])
            near_e = np.flatnonzero(np.linalg.norm(mids - centre, axis=1) < radius + LID_ZONE)
            self.balls.append((centre, radius, near_v, near_e))

    def _normals(self, v):
        a, b, c = v[self.triangles[:, 0]], v[self.triangles[:, 1]], v[self.triangles[:, 2]]
        return np.cross(b - a, c - a)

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
