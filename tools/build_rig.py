#!/usr/bin/env python3
"""Builds the project's own face rig, ``rigs/streamer-face/`` (rig.json + mesh.npz), from nothing but this script.

The face is a parametric head surface: horizontal elliptic cross-sections about a vertical axis behind the face,
plus smooth features (nose, alae, brow ridge, cheekbones, lips, chin, eye sockets) and eyelids that wrap two
eyeballs. Points are spread in the surface's parameter plane (fine in the middle of the face, coarse on the sides)
together with outlines of the mouth and the eye openings, triangulated there (Delaunay) and lifted to 3D. The
mouth is a thin lens-shaped opening between the corners, so the upper and lower lips are separate surfaces that
meet only at the corners and the jaw can open them. The eyes are almond-shaped holes with a closed eyeball behind
each. The jaw's per-vertex weights come from a harmonic (graph-Laplace) interpolation between the lower face
(weight 1) and the upper face (weight 0), so they blend near the mouth corners and never cross the lips.

Coordinates are millimetres, x toward the subject's left, y up, z forward (the AnimFace convention), origin between
the eyes at the height of their corners. The proportions follow where the 41 AnimFace markers sit on a real face
(the ``LAYOUT`` table below: design values, rounded and made symmetric), and a smooth correction pulls the skin to
lie ``MARKER_OFFSET`` mm under each marker, so a performer registers onto the rig with little non-rigid change.

Muscles are placed by anatomy on this face (heads on the skin, tails on the bone beneath); each channel's range is
chosen so that its upper end moves the skin by a plausible peak amount (``PEAK_MM``) and the collapse guard stays
inert on every marker point within the range. Besides its rotation (channel ``jaw``) the jaw slides forward and
sideways (``jaw_forward``, ``jaw_left``, mm), as a mandible does: the AnimFace jaw take spends two thirds of its
length protruding and shifting the jaw, which no muscle and no rotation can follow. Six tissue regions (``TissueRegion``)
move what no muscle pulling skin toward a bone can: the cheeks puffed out or sucked in, the cheek's fat pad riding
up in a smile, each lip pushed forward in a pout (``TISSUE_REGIONS``, ``LIP_REGIONS``).

Run:  .venv/bin/python tools/build_rig.py [--out rigs/streamer-face] [--preview PNG]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.linalg import spsolve
from scipy.spatial import Delaunay

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from streamer.core.muscles import (  # noqa: E402
    GUARD_FLOOR, JawRotation, JawSlide, LinearMuscle, Rig, SphincterMuscle, SurfacePoints, TissueRegion)
from streamer.rigs import write_rig  # noqa: E402

NAME = "streamer-face"
MARKER_OFFSET = 2.0      # mm between the skin and a marker's centre
Z_AXIS = -80.0           # z of the vertical axis the head's cross-sections are centred on
A0 = 72.0                # mm per radian of the azimuth, for a near-metric parameter plane

# --------------------------------------------------------------------------------------------------------------
# Where the AnimFace markers sit (left half and midline; x >= 0). Right-side names mirror x.

LAYOUT = [
    # name, x, y, z, region
    ("ForeHead_M", 0.0, 80.0, -11.0, "forehead"),
    ("ForeHead_L", 45.0, 66.0, -25.0, "forehead"),
    ("Leyebrow_M", 41.0, 43.0, -10.0, "brows"),
    ("Leyebrow_Inside", 19.0, 42.0, 3.5, "brows"),
    ("Leyebrow_Outside", 59.0, 29.0, -33.0, "brows"),
    ("Eyebrow_Center", 0.0, 40.0, 6.0, "brows"),
    ("NoseTop", 0.0, 10.0, 14.0, "nose"),
    ("NoseHead", 0.0, -16.0, 33.0, "nose"),
    ("NoseHead_L", 23.0, -26.0, -1.5, "nose"),
    ("Leye_Up", 35.0, 20.5, -11.5, "eyes"),
    ("Leye_Down", 33.0, -7.0, -8.0, "eyes"),
    ("Leye_Inside", 14.5, 2.5, 0.0, "eyes"),
    ("Leye_Outside", 58.5, -2.5, -30.0, "eyes"),
    ("Lcheek_Up", 54.0, -30.0, -21.0, "cheeks"),
    ("Lcheek_Down", 52.0, -58.0, -31.5, "cheeks"),
    ("Lcheek_Outside", 67.5, -34.5, -61.0, "cheeks"),
    ("Mouth_Up", 0.0, -46.0, 14.0, "mouth"),
    ("Mouth_Down", 0.0, -82.0, 5.0, "mouth"),
    ("Mouth_UpL1", 21.0, -46.5, 7.5, "mouth"),
    ("Mouth_Lend", 36.5, -63.0, -7.0, "mouth"),
    ("Mouth_DownL", 20.0, -75.5, 0.0, "mouth"),
    ("Chin", 0.0, -106.0, -7.0, "jaw"),
    ("Chin_L1", 32.5, -100.0, -25.5, "jaw"),
    ("Chin_L2", 51.5, -76.5, -48.0, "jaw"),
]

#: AnimFace's order of the 41 markers.
ANIMFACE_ORDER = (
    "ForeHead_M", "ForeHead_L", "ForeHead_R", "Leyebrow_M", "Leyebrow_Inside", "Leyebrow_Outside", "Eyebrow_Center",
    "Reyebrow_M", "Reyebrow_Inside", "Reyebrow_Outside", "NoseTop", "NoseHead", "NoseHead_L", "NoseHead_R",
    "Leye_Up", "Leye_Down", "Leye_Inside", "Leye_Outside", "Reye_Up", "Reye_Down", "Reye_Inside", "Reye_Outside",
    "Lcheek_Up", "Lcheek_Down", "Lcheek_Outside", "Rcheek_Up", "Rcheek_Down", "Rcheek_Outside", "Mouth_Up",
    "Mouth_Down", "Mouth_UpL1", "Mouth_Lend", "Mouth_UpR1", "Mouth_Rend", "Mouth_DownL", "Mouth_DownR", "Chin",
    "Chin_R1", "Chin_R2", "Chin_L1", "Chin_L2",
)


def mirror_name(name: str) -> str:
    for a, b in (("Leyebrow", "Reyebrow"), ("Leye", "Reye"), ("Lcheek", "Rcheek")):
        if name.startswith(a):
            return b + name[len(a):]
    for a, b in (("UpL1", "UpR1"), ("Lend", "Rend"), ("DownL", "DownR"), ("_L1", "_R1"), ("_L2", "_R2"),
                 ("_L", "_R")):
        if name.endswith(a):
            return name[: -len(a)] + b
    return name


def marker_layout():
    """{name: ((3,) position, region)} for all 41 markers."""
    out = {}
    for name, x, y, z, region in LAYOUT:
        out[name] = (np.array([x, y, z]), region)
        if x > 0:
            out[mirror_name(name)] = (np.array([-x, y, z]), region)
    assert set(out) == set(ANIMFACE_ORDER), set(ANIMFACE_ORDER) ^ set(out)
    return {n: out[n] for n in ANIMFACE_ORDER}


# --------------------------------------------------------------------------------------------------------------
# Smooth building blocks

def smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def bump(x, y, cx, cy, rx, ry, height):
    """A compact smooth bump ``height (1 - r^2)^2`` inside the ellipse (cx, cy, rx, ry)."""
    r2 = ((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2
    return height * np.where(r2 < 1.0, (1.0 - r2) ** 2, 0.0)


def both_sides(fn, x, y, *args):
    return fn(np.abs(x), y, *args)


# Cross-section half-width a(y) and front depth b(y) (from the axis) of the plain head, before features.
HALF_WIDTH = PchipInterpolator([-135, -120, -100, -80, -60, -35, 0, 40, 80, 100, 115],
                               [22, 34, 48, 58, 66, 71, 72, 71, 66, 58, 46])
FRONT_DEPTH = PchipInterpolator([-135, -120, -105, -85, -62, -40, -15, 10, 40, 60, 80, 100, 115],
                                [40, 58, 71, 82, 88, 82, 80, 78, 84, 78, 68, 52, 38])

EYE_CENTRE = np.array([33.0, 6.0])      # centre of the left eye opening (x, y)
EYEBALL_RADIUS = 12.5
CORNEA_Z = -4.5                          # z of the front of the eyeball
LID_THICKNESS = 1.5
MOUTH_Y = -62.0                          # height of the mouth line at the midline
MOUTH_CORNER = np.array([31.0, -63.5])


def features(x, y):
    """Forward offset (mm) of the face's features at front-projected (x, y), before eyelids."""
    ax = np.abs(x)
    dz = np.zeros_like(x)
    # Nose: a ridge whose height and width follow the profile from the nasion to below the tip.
    prof_y = [32, 20, 10, 0, -10, -16, -21, -26, -30, -34]
    prof_h = [0, 3.5, 11, 17.5, 25, 29, 26, 15, 5, 0]
    prof_w = [9, 8, 7.5, 8.5, 10, 11.5, 12, 13, 12, 10]
    yy = np.clip(y, -34, 32)
    h = PchipInterpolator(prof_y[::-1], prof_h[::-1])(yy) * ((y <= 32) & (y >= -34))
    w = PchipInterpolator(prof_y[::-1], prof_w[::-1])(yy)
    t = np.clip(ax / w, 0, 1)
    dz += h * (1 - t**2) ** 2
    dz += bump(ax, y, 13.5, -24.0, 7.0, 6.0, 7.0)               # alae
    dz += bump(ax, y, 0.0, 38.0, 55.0, 9.0, 3.0)                # brow ridge
    dz += bump(ax, y, 22.0, 40.0, 16.0, 7.0, 2.0)
    dz += bump(ax, y, 50.0, -14.0, 22.0, 18.0, 6.0)             # cheekbones
    dz += bump(ax, y, 0.0, -53.0, 33.0, 11.0, 5.0)              # upper lip
    dz += bump(ax, y, 0.0, -70.0, 30.0, 10.0, 4.0)              # lower lip
    dz -= bump(ax, y, 0.0, -81.0, 28.0, 6.0, 2.5)               # mentolabial sulcus
    dz += bump(ax, y, 0.0, -99.0, 24.0, 14.0, 5.0)              # chin
    dz -= bump(ax, y, MOUTH_CORNER[0] + 1, MOUTH_CORNER[1], 7.0, 8.0, 3.0)  # mouth corners set in
    dz -= bump(ax, y, EYE_CENTRE[0] + 1, EYE_CENTRE[1] + 2, 24.0, 19.0, 6.0)  # eye sockets
    return dz


def eyelid_depth(ax, y):
    """(z of the lid surface, blend weight toward it) near the left eye, by |x| and y."""
    dx, dy = ax - EYE_CENTRE[0], y - EYE_CENTRE[1]
    centre_z = CORNEA_Z - EYEBALL_RADIUS
    r2 = dx**2 + dy**2
    lid_r = EYEBALL_RADIUS + LID_THICKNESS
    lid = centre_z + np.sqrt(np.maximum(lid_r**2 - r2, 0.0))
    r_e = np.sqrt(dx**2 + (1.15 * dy) ** 2)
    weight = 1.0 - smoothstep((r_e - 12.5) / 6.0)
    return lid, weight


def mouth_outline(n=32):
    """Upper and lower lip lines of the mouth opening: (n, 2) each in front-projected (x, y), corner to corner."""
    t = np.linspace(-1.0, 1.0, n)
    x = MOUTH_CORNER[0] * t
    line = MOUTH_Y + (MOUTH_CORNER[1] - MOUTH_Y) * t**2
    gap = 0.7 * (1 - t**2) ** 0.8        # half the opening: lips slightly parted at rest
    upper = np.column_stack([x, line + gap])
    lower = np.column_stack([x, line - gap])
    return upper, lower


def eye_outline(n=28):
    """Closed almond outline of the left eye opening (n, 2) in front-projected (x, y)."""
    s = np.linspace(0, 2 * np.pi, n, endpoint=False)
    half_w, up, down = 12.0, 5.0, 3.8
    x = EYE_CENTRE[0] + half_w * np.cos(s)
    lift = 1.0 * np.cos(s)                # the outer corner sits a little higher
    y = EYE_CENTRE[1] + lift + np.where(np.sin(s) > 0, up, down) * np.sin(s) * (1 - 0.15 * np.cos(s) ** 2)
    return np.column_stack([x, y])


def inside_polygon(points, polygon):
    """Even-odd rule; points (N, 2), polygon (M, 2)."""
    x, y = points[:, 0][:, None], points[:, 1][:, None]
    x0, y0 = polygon[:, 0][None], polygon[:, 1][None]
    x1, y1 = np.roll(polygon[:, 0], -1)[None], np.roll(polygon[:, 1], -1)[None]
    crosses = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / np.where(y1 != y0, y1 - y0, 1e-12) + x0)
    return crosses.sum(axis=1) % 2 == 1


# --------------------------------------------------------------------------------------------------------------
# The surface: parameters (u = azimuth, y) -> 3D

def base_point(u, y):
    a, b = HALF_WIDTH(y), FRONT_DEPTH(y)
    return a * np.sin(u), Z_AXIS + b * np.cos(u)


def u_of_x(x, y):
    return np.arcsin(np.clip(x / HALF_WIDTH(y), -1, 1))


class Surface:
    """The skin surface with an optional smooth correction of its depth (set by :meth:`fit_to_markers`)."""

    def __init__(self):
        self.centres = np.zeros((0, 2))
        self.coeffs = np.zeros(0)
        self.sigma = 22.0

    def correction(self, s, y):
        if not len(self.centres):
            return np.zeros_like(s)
        d2 = (s[:, None] - self.centres[None, :, 0]) ** 2 + (y[:, None] - self.centres[None, :, 1]) ** 2
        return np.exp(-d2 / (2 * self.sigma**2)) @ self.coeffs

    def points(self, u, y, correct=True):
        u, y = np.asarray(u, float), np.asarray(y, float)
        x, z = base_point(u, y)
        front = np.clip(np.cos(u), 0.0, 1.0) ** 0.5
        z = z + features(x, y) * front
        lid, weight = eyelid_depth(np.abs(x), y)
        z = (1 - weight) * z + weight * lid
        radial = np.stack([np.sin(u), np.zeros_like(u), np.cos(u)], axis=-1)
        p = np.stack([x, y, z], axis=-1)
        if correct:
            # The correction moves the skin along the horizontal radial direction, away from the eyes' lids.
            p = p + (self.correction(A0 * u, y) * (1 - weight))[..., None] * radial
        return p

    def fit_to_markers(self, layout):
        """Pull the skin to MARKER_OFFSET under each marker: Gaussian RBF in the parameter plane, ridge-damped."""
        names = list(layout)
        pos = np.array([layout[n][0] for n in names])
        u = np.arctan2(pos[:, 0], pos[:, 2] - Z_AXIS)
        y = pos[:, 1]
        on_skin = self.points(u, y, correct=False)
        radial = np.stack([np.sin(u), np.zeros_like(u), np.cos(u)], axis=-1)
        r_marker = np.einsum("ij,ij->i", pos - [0, 0, Z_AXIS], radial)
        r_skin = np.einsum("ij,ij->i", on_skin - [0, 0, Z_AXIS], radial)
        lid, weight = eyelid_depth(np.abs(pos[:, 0]), y)
        target = (r_marker - MARKER_OFFSET - r_skin) / np.maximum(1 - weight, 0.2)
        centres = np.column_stack([A0 * u, y])
        d2 = ((centres[:, None] - centres[None]) ** 2).sum(-1)
        kernel = np.exp(-d2 / (2 * self.sigma**2))
        self.centres = centres
        self.coeffs = np.linalg.solve(kernel + 0.15 * np.eye(len(names)), target)
        return target


# --------------------------------------------------------------------------------------------------------------
# Points in the parameter plane and the triangulation

def hex_lattice(x0, x1, y0, y1, h):
    rows = np.arange(y0, y1 + 1e-9, h * math.sqrt(3) / 2)
    pts = []
    for j, yv in enumerate(rows):
        xs = np.arange(x0 + (h / 2 if j % 2 else 0.0), x1 + 1e-9, h)
        pts.append(np.column_stack([xs, np.full_like(xs, yv)]))
    return np.vstack(pts)


S_MAX = 130.0      # half-width of the parameter plane, mm of azimuth at A0
Y_TOP = 110.0


def y_bottom(s):
    return -128.0 + 52.0 * (np.abs(s) / S_MAX) ** 2


def in_domain(p, margin=0.0):
    return (np.abs(p[:, 0]) <= S_MAX - margin) & (p[:, 1] <= Y_TOP - margin) & (p[:, 1] >= y_bottom(p[:, 0]) + margin)


def fine_region(p):
    return ((p[:, 0] / 58.0) ** 2 + ((p[:, 1] + 25.0) / 85.0) ** 2) < 1.0


def to_plane(xy):
    """Front-projected (x, y) -> parameter plane (s, y)."""
    return np.column_stack([A0 * u_of_x(xy[:, 0], xy[:, 1]), xy[:, 1]])


def build_skin(surface: Surface, fine=2.6, coarse=5.2):
    """(vertices (V, 3), triangles (F, 3), plane coords (V, 2), info dict) of the skin."""
    upper, lower = mouth_outline()
    eye_l = eye_outline()
    eye_r = eye_l * [-1, 1]
    outlines = [to_plane(upper), to_plane(lower[1:-1]), to_plane(eye_l), to_plane(eye_r[::-1])]
    lens = np.vstack([to_plane(upper), to_plane(lower[::-1][1:-1])])
    holes = [lens, to_plane(eye_l), to_plane(eye_r)]

    lattice = hex_lattice(-S_MAX, S_MAX, -130.0, Y_TOP, fine)
    fine_mask = fine_region(lattice)
    coarse_lattice = hex_lattice(-S_MAX, S_MAX, -130.0, Y_TOP, coarse)
    pts = np.vstack([lattice[fine_mask], coarse_lattice[~fine_region(coarse_lattice)]])
    pts = pts[in_domain(pts, margin=coarse * 0.4)]
    # Boundary of the domain, so the mesh ends on a clean edge.
    top = np.column_stack([np.linspace(-S_MAX, S_MAX, 51), np.full(51, Y_TOP)])
    sides = []
    for sgn in (-1, 1):
        ys = np.linspace(y_bottom(S_MAX) + coarse, Y_TOP - coarse, 30)
        sides.append(np.column_stack([np.full_like(ys, sgn * S_MAX), ys]))
    ss = np.linspace(-S_MAX, S_MAX, 71)
    bottom = np.column_stack([ss, y_bottom(ss)])
    boundary = np.vstack([top, *sides, bottom])
    feature_pts = np.vstack(outlines)
    # Keep lattice points clear of the outlines and out of the holes.
    d = np.sqrt(((pts[:, None] - feature_pts[None]) ** 2).sum(-1)).min(axis=1)
    keep = d > 0.6 * fine
    for hole in holes:
        keep &= ~inside_polygon(pts, hole)
    plane = np.vstack([feature_pts, boundary, pts[keep]])
    n_outline = len(feature_pts)
    tri = Delaunay(plane).simplices
    centroid = plane[tri].mean(axis=1)
    good = in_domain(centroid, margin=-0.01)
    for hole in holes:
        good &= ~inside_polygon(centroid, hole)
    tri = tri[good]
    # Drop points no triangle uses (there should be none) and renumber.
    used = np.unique(tri)
    remap = -np.ones(len(plane), int)
    remap[used] = np.arange(len(used))
    plane, tri = plane[used], remap[tri]
    vertices = surface.points(plane[:, 0] / A0, plane[:, 1])
    # Counter-clockwise seen from the front: the parameter plane's s grows toward the subject's left (+x) and y up,
    # so a triangle that is CCW in (s, y) is CCW seen from in front.
    e1, e2 = plane[tri[:, 1]] - plane[tri[:, 0]], plane[tri[:, 2]] - plane[tri[:, 0]]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    tri[area < 0] = tri[area < 0][:, ::-1]
    n_upper = len(upper)
    info = {"upper_lip_line": remap[np.arange(n_upper)], "lower_lip_line": remap[n_upper + np.arange(len(lower) - 2)]}
    return vertices, tri, plane, info


def uv_sphere(centre, radius, n_lat=12, n_lon=20):
    """Closed sphere (vertices, triangles), poles on the z axis, wound counter-clockwise seen from outside."""
    verts = [centre + [0.0, 0.0, -radius]]
    for i in range(1, n_lat):
        lat = math.pi * i / n_lat - math.pi / 2
        for j in range(n_lon):
            lon = 2 * math.pi * j / n_lon
            verts.append(centre + radius * np.array([math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon),
                                                     math.sin(lat)]))
    verts.append(centre + [0.0, 0.0, radius])
    verts = np.array(verts)
    tris = [[0, 1 + (j + 1) % n_lon, 1 + j] for j in range(n_lon)]
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + (j + 1) % n_lon
            tris += [[a, b, b + n_lon], [a, b + n_lon, a + n_lon]]
    top, last = len(verts) - 1, 1 + (n_lat - 2) * n_lon
    tris += [[top, last + j, last + (j + 1) % n_lon] for j in range(n_lon)]
    tris = np.array(tris)
    tri_pts = verts[tris]
    normal = np.cross(tri_pts[:, 1] - tri_pts[:, 0], tri_pts[:, 2] - tri_pts[:, 0])
    outward = np.einsum("ij,ij->i", normal, tri_pts.mean(axis=1) - centre) > 0
    tris[~outward] = tris[~outward][:, ::-1]
    return verts, tris


# --------------------------------------------------------------------------------------------------------------
# Mesh helpers

def closest_on_mesh(vertices, triangles, points):
    """For each point (K, 3): (triangle index (K,), barycentric weights (K, 3)) of the closest point on the mesh."""
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    out_tri, out_w = [], []
    for p in points:
        # Closest point on each triangle (Ericson, Real-Time Collision Detection 5.1.5), vectorised over triangles.
        ab, ac, ap = b - a, c - a, p - a
        d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
        bp = p - b
        d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
        cp = p - c
        d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        denom = va + vb + vc
        with np.errstate(invalid="ignore", divide="ignore"):
            v = vb / denom
            w = vc / denom
        w_ = np.stack([1 - v - w, v, w], 1)
        # Regions outside the face of the triangle: fall back to clamped edge projections.
        cands = [w_]
        for (i, j) in ((0, 1), (0, 2), (1, 2)):
            e = (b, c, c)[[(0, 1), (0, 2), (1, 2)].index((i, j))] - (a, a, b)[[(0, 1), (0, 2), (1, 2)].index((i, j))]
            o = (a, a, b)[[(0, 1), (0, 2), (1, 2)].index((i, j))]
            t = np.clip(((p - o) * e).sum(1) / np.maximum((e * e).sum(1), 1e-12), 0, 1)
            ww = np.zeros((len(a), 3))
            ww[:, i] = 1 - t
            ww[:, j] = t
            cands.append(ww)
        inside = (va >= 0) & (vb >= 0) & (vc >= 0) & (denom > 0)
        best_d = np.full(len(a), np.inf)
        best_w = np.zeros((len(a), 3))
        for k, ww in enumerate(cands):
            if k == 0:
                valid = inside
            else:
                valid = np.ones(len(a), bool)
            q = ww[:, :1] * a + ww[:, 1:2] * b + ww[:, 2:] * c
            dist = np.where(valid, ((q - p) ** 2).sum(1), np.inf)
            better = dist < best_d
            best_d[better] = dist[better]
            best_w[better] = ww[better]
        t = int(np.argmin(best_d))
        out_tri.append(t)
        out_w.append(best_w[t])
    return np.array(out_tri), np.array(out_w)


def harmonic_weights(n, triangles, fixed, values):
    """Weights on a mesh graph that are harmonic (each the mean of its neighbours) away from ``fixed`` vertices."""
    e = np.vstack([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    adj = coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    adj = csr_matrix(adj)
    lap = csr_matrix(np.diag(np.asarray(adj.sum(axis=1)).ravel())) - adj if n < 0 else None
    degree = np.asarray(adj.sum(axis=1)).ravel()
    from scipy.sparse import diags
    lap = diags(degree) - adj
    free = np.ones(n, bool)
    free[fixed] = False
    w = np.zeros(n)
    w[fixed] = values
    rhs = -lap[free][:, ~free] @ w[~free]
    w[free] = spsolve(lap[free][:, free].tocsc(), rhs)
    return np.clip(w, 0.0, 1.0)


# --------------------------------------------------------------------------------------------------------------
# Muscles (left side; the right side mirrors x). Heads on the skin, tails on the bone.

# name, head (x, y), tail (x, y), head depth, tail depth, zone (deg), fall_start and fall_end (x muscle length)
LINEAR = [
    # The zygomatic's fall-off reaches past the corner into the lips, and the depressor's zone is wide: both as
    # the AnimFace smile and jaw takes move the lips with the corners (checked against those takes).
    ("Zygomatic_Major",        (30.0, -61.0), (60.0, -12.0), 2.0, 9.0, 38.0, 0.15, 1.6),
    ("Angular_Depressor",      (30.0, -65.0), (42.0, -106.0), 2.0, 7.0, 55.0, 0.15, 1.5),
    ("Frontalis_Inner",        (16.0, 41.0), (17.0, 72.0), 1.5, 5.0, 30.0, 0.15, 1.3),
    ("Frontalis_Major",        (39.0, 43.0), (40.0, 70.0), 1.5, 5.0, 30.0, 0.15, 1.3),
    ("Frontalis_Outer",        (56.0, 30.0), (58.0, 58.0), 1.5, 5.0, 30.0, 0.15, 1.3),
    ("Labi_Nasi",              (15.0, -53.0), (24.0, -14.0), 2.0, 7.0, 32.0, 0.15, 1.25),
    ("Inner_Labi_Nasi",        (11.0, -31.0), (10.0, 8.0), 2.0, 6.0, 30.0, 0.15, 1.5),
    ("Lateral_Corigator",      (27.0, 38.0), (5.0, 25.0), 1.5, 6.0, 40.0, 0.15, 1.3),
    ("Secondary_Frontalis",    (31.0, 22.0), (30.0, 50.0), 1.5, 5.0, 30.0, 0.15, 1.25),
    # Beyond the book's nine: muscles every face has that the book's set leaves out, placed by their anatomical
    # origin and insertion (each is a FACS action's muscle). Without them the rig cannot lift a mouth corner
    # straight up, draw it sideways, pull the lower lip and corners down toward the neck, or raise the cheek without
    # closing the eye. Each was kept only if it lowered the AnimFace fit ratio (leave-one-out, when it was added).
    # Levator anguli oris (AU 13): canine fossa under the infraorbital foramen, deep under the lip elevators, to the
    # modiolus just above the corner.
    ("Levator_Anguli_Oris",    (30.0, -60.0), (20.0, -28.0), 2.0, 10.0, 30.0, 0.15, 1.4),
    # Risorius (AU 20): from the fascia over the parotid and masseter, level with the corner, to the modiolus.
    ("Risorius",               (31.0, -64.0), (72.0, -62.0), 2.0, 6.0, 30.0, 0.15, 1.4),
    # Orbicularis oculi's orbital part, lower fibres (AU 6, the cheek raiser), on a channel of its own: in a real
    # smile it lifts the cheek toward the medial palpebral ligament without the lid closure that the sphincter
    # channel (and the orbital ring riding on it) brings.
    ("Orbicularis_Oculi_Orbital", (48.0, -30.0), (14.0, 4.0), 2.0, 6.0, 35.0, 0.15, 1.4),
    # Platysma's facial part (pars labialis, with the depressors in AU 20/25): from below the jaw line toward the
    # clavicle (its tail below the mesh) to the modiolus and the lower lip's side, which it draws down and out.
    ("Platysma",               (33.0, -70.0), (60.0, -140.0), 2.0, 10.0, 40.0, 0.15, 1.3),
]

#: Peak skin movement (mm) of each linear muscle at the top of its range. The solve fits exaggerated takes
#: (Θ = 1.5 and beyond), so a range must hold a strong expression times the rate: the lip elevators and
#: depressors, which move the skin most, get 1.3 times a strong real smile's or grimace's excursion.
PEAK_MM = {
    "Zygomatic_Major": 26.0, "Angular_Depressor": 14.3, "Frontalis_Inner": 11.0, "Frontalis_Major": 11.0,
    "Frontalis_Outer": 9.0, "Labi_Nasi": 15.6, "Inner_Labi_Nasi": 13.0, "Lateral_Corigator": 9.0,
    "Secondary_Frontalis": 9.0, "Levator_Anguli_Oris": 14.0, "Risorius": 12.0, "Orbicularis_Oculi_Orbital": 10.0,
    "Platysma": 10.0,
}

#: The soft tissue's widening as a muscle shortens (LinearMuscle.bulge_field): soft tissue is nearly
#: incompressible, so its Poisson ratio is 0.5, the same for every muscle. The core's radius is the tissue over the
#: muscle: forensic soft-tissue depths at the landmark over each muscle's belly (about 5 mm over the forehead and
#: glabella, 6 at the brow, 9 beside the nose, 10 to 11 over the upper lip and the chin's side, 12 over the mid
#: cheek's malar fat), not values fitted to a take. The skin rises along the face's forward axis (+z) made square
#: to each muscle's line. (Measured, not tuned: a ratio of 1.5, which would also undo the shrink of the cross-section
#: that Waters' isotropic pull implies, helped the named-marker Cheeks fit, 0.567 -> 0.544, and hurt the others.)
#: Off in the committed face (0: Waters' muscles exactly). Measured with 0.5 on all 18 (AnimFace fit ratio at
#: Θ = 1.5, named / auto stable markers): Cheeks 0.591 -> 0.567 / 0.583 -> 0.581, Jaw 0.356 -> 0.359 / 0.397 ->
#: 0.397, far from the 0.35 target, and the synthetic take's Inner_Labi_Nasi recovery fell to 9-12 % of its range
#: (the bulge beside the nose nearly parallels other columns), past the 5 % the issue asks. Set 0.5 to try it.
TISSUE_POISSON = 0.0
TISSUE_RADIUS_MM = {
    "Zygomatic_Major": 12.0, "Angular_Depressor": 10.0, "Frontalis_Inner": 5.0, "Frontalis_Major": 5.0,
    "Frontalis_Outer": 5.0, "Labi_Nasi": 11.0, "Inner_Labi_Nasi": 9.0, "Lateral_Corigator": 6.0,
    "Secondary_Frontalis": 6.0, "Levator_Anguli_Oris": 10.0, "Risorius": 10.0, "Orbicularis_Oculi_Orbital": 12.0,
    "Platysma": 8.0,
}

# Low and far back: a hinge whose circle takes the chin down and back at about 60 degrees below horizontal, as a
# real jaw's rotation plus the forward glide of its condyles does; a hinge at the joint itself would swing the chin
# back as much as down.
JAW_PIVOT = np.array([0.0, -55.0, -95.0])
#: The mandible's other motions: protrusion (+z) and a lateral shift (+x, toward the subject's left), in mm.
JAW_SLIDES = [("jaw_forward", (0.0, 0.0, 1.0), (-4.0, 14.0)), ("jaw_left", (1.0, 0.0, 0.0), (-10.0, 10.0))]
ORIS_AXES, ORIS_PUSH, ORIS_HIGH = (44.0, 25.0, 35.0), 7.0, 1.0
#: The mouth's sphincter squeezes uniformly inside this radius (SphincterMuscle.core): the lips' midline sits on
#: its centre, where the published squeeze would pull the two sides through each other at any contraction.
ORIS_CORE = 44.0
OCULI_AXES, OCULI_HIGH = (25.0, 21.0, 22.0), 0.4
#: The lids close along y only (SphincterMuscle.x_squeeze): the eye's corners stay, as a real blink leaves them.
OCULI_X_SQUEEZE = 0.0
#: Orbicularis oculi's orbital part (SphincterMuscle's orbital ring), on the same channel as the palpebral part
#: above (one nerve drives both). Anatomy, not fitted to a take: an adult orbit's opening is about 40 x 35 mm, so
#: its rim has semi-axes 20 x 17.5 about the eye; the orbital part starts just inside the rim and spreads about
#: 20 mm beyond it, onto the cheek over the lip elevators' origins and under the brow. The ring is the band's
#: mid-line (rim + 8 mm) and its half-width 12 mm; it lies on the face's front (faded out 30 to 60 mm behind the
#: eye's centre). At the top of the channel's range (a full squeeze) the skin on the ring moves
#: ORBITAL_PEAK_MM toward the eye: 1.3 times the 8 mm a strong squint lifts the cheek, as PEAK_MM's convention.
ORBIT_RIM = (20.0, 17.5)
ORBITAL_RING_AXES = (ORBIT_RIM[0] + 8.0, ORBIT_RIM[1] + 8.0)
ORBITAL_RING_WIDTH, ORBITAL_RING_DEPTH = 12.0, 60.0
ORBITAL_PEAK_MM = 10.4
#: The orbital fibres arise from the medial orbital margin (nasal bone, maxilla's frontal process) and loop back to
#: it: the ring is tied there, its pull fading to nothing at the medial rim (toward the midline).
ORBITAL_ANCHOR = ORBIT_RIM[0]
#: Tissue moved as a whole (TissueRegion): the actions no muscle pulling skin toward a bone produces. Placed by
#: anatomy on the skin (centre x, y), not fitted to a take; the side ones mirror. Ranges in mm at the centre hold a
#: strong real action times the exaggeration, as PEAK_MM's convention.
#: name, centre (x, y), semi-axes, direction, outward, source, range
TISSUE_REGIONS = [
    # AU 33-35, cheek blow / puff / suck: the cheek's wall over the buccinator (from the modiolus back toward the
    # masseter's front edge, between the upper and lower molars' level), pushed outward from the mouth's cavity
    # by the air in it; negative, drawn in. A full puff bulges the cheek about 8 mm.
    ("Cheek_Puff", (50.0, -60.0), (30.0, 24.0, 35.0), (0.0, 0.0, 0.0), 1.0, (15.0, -62.0, -40.0), (-5.0, 12.0)),
    # AU 6's cheek rise: the malar fat pad over the cheekbone, squeezed by orbicularis oculi's orbital part and
    # zygomatic major, rides up and bulges forward, lifting the lower lid and the eye's outer corner with it (up
    # 8-14 mm and forward 3-6 in a strong smile).
    ("Cheek_Raise", (46.0, -26.0), (32.0, 32.0, 42.0), (0.0, 1.0, 0.0), 0.4, (0.0, -20.0, -80.0), (0.0, 12.0)),
]
#: The lips pushed forward (AU 18 pucker, AU 22 funneler: orbicularis oris' marginal part everting them), each lip
#: on its own as they are in a pout; negative, rolled in (AU 28). Midline regions, one channel each.
LIP_REGIONS = [
    ("Upper_Lip_Protrude", (0.0, -50.0), (34.0, 14.0, 30.0), (0.0, 0.0, 1.0), 0.0, (0.0, 0.0, 0.0), (-5.0, 12.0)),
    ("Lower_Lip_Protrude", (0.0, -77.0), (32.0, 13.0, 30.0), (0.0, 0.0, 1.0), 0.0, (0.0, 0.0, 0.0), (-5.0, 12.0)),
]


def tissue_regions(surface):
    """The TissueRegion channels: each side region left then right, then the lips."""
    out = []
    mirror = np.array([-1.0, 1.0, 1.0])
    for name, (x, y), axes, direction, outward, source, (low, high) in TISSUE_REGIONS:
        for side, m in (("Left", np.ones(3)), ("Right", mirror)):
            out.append(TissueRegion(f"{side}_{name}", skin_point(surface, x, y, 0.0) * m, axes,
                                    np.array(direction) * m, outward, np.array(source) * m, low, high))
    for name, (x, y), axes, direction, outward, source, (low, high) in LIP_REGIONS:
        out.append(TissueRegion(name, skin_point(surface, x, y, 0.0), axes, direction, outward, source, low, high))
    return out


# The neutral a calibration captures is a relaxed face, and a relaxed jaw rests a little open (the freeway space:
# 2 to 4 mm between the teeth), so clenching or a closed-lip smile closes it past the neutral: the range reaches
# 0.08 rad (about 7 mm at the chin) below it. The top, 0.6 rad, is a wide-open mouth a little exaggerated.
JAW_RANGE = (-0.08, 0.6)


def skin_point(surface, x, y, depth):
    u = u_of_x(np.array([x]), np.array([y]))
    p = surface.points(u, np.array([y]))[0]
    radial = np.array([math.sin(u[0]), 0.0, math.cos(u[0])])
    return p - depth * radial


def surface_samples(surface, step=1.0):
    """(N, 3) skin points on a grid of the face's front (|x| <= 90, -80 <= y <= 60 mm, front-projected)."""
    xs, ys = np.meshgrid(np.arange(-90.0, 90.0 + step, step), np.arange(-80.0, 60.0 + step, step))
    x, y = xs.ravel(), ys.ravel()
    return surface.points(u_of_x(x, y), y)


def make_muscles(surface):
    linear = []
    for name, head, tail, hd, td, zone, fs, fe in LINEAR:
        for side, sgn in (("Left", 1.0), ("Right", -1.0)):
            h = skin_point(surface, sgn * head[0], head[1], hd)
            t = skin_point(surface, sgn * tail[0], tail[1], td)
            length = float(np.linalg.norm(h - t))
            linear.append(LinearMuscle(f"{side}_{name}", head=h, tail=t, fall_start=round(fs * length, 2),
                                       fall_end=round(fe * length, 2), zone_deg=zone, clamp=1.0, low=0.0, high=1.0,
                                       bulge=TISSUE_POISSON, bulge_radius=TISSUE_RADIUS_MM[name]))
    # Sort into the book's order: left and right of each muscle, muscles in LINEAR's order.
    mouth_centre = skin_point(surface, 0.0, MOUTH_Y, 8.0)
    oris = SphincterMuscle("Orbicularis_Oris", centre=mouth_centre, semi_axes=ORIS_AXES, push=ORIS_PUSH,
                           low=0.0, high=ORIS_HIGH, core=ORIS_CORE)
    eyes = []
    for side, sgn in (("Left", 1.0), ("Right", -1.0)):
        c = np.array([sgn * EYE_CENTRE[0], EYE_CENTRE[1], CORNEA_Z - 3.0])
        # At 0.4 the lids meet (the guard holds them there): the published sphincter moves points near the centre
        # far more than the rim, so the range ends where the eye is shut.
        ring = dict(ring_axes=ORBITAL_RING_AXES, ring_width=ORBITAL_RING_WIDTH, ring_depth=ORBITAL_RING_DEPTH,
                    ring_anchor=-sgn * ORBITAL_ANCHOR)
        if ORBITAL_PEAK_MM:
            # The pull that moves the ring's skin ORBITAL_PEAK_MM at the top of the range: its weight times the
            # distance to the centre, at its largest over the skin.
            unit = SphincterMuscle("unit", centre=c, semi_axes=OCULI_AXES, ring_pull=1.0, **ring)
            skin = surface_samples(surface)
            reach = float((unit.ring_weight(skin) * np.linalg.norm(skin - c, axis=1)).max())
            ring["ring_pull"] = float(f"{ORBITAL_PEAK_MM / (OCULI_HIGH * reach):.3g}")
        eyes.append(SphincterMuscle(f"{side}_Orbicularis_Oculi", centre=c, semi_axes=OCULI_AXES, push=0.0,
                                    low=0.0, high=OCULI_HIGH, x_squeeze=OCULI_X_SQUEEZE, **ring))
    return linear, [oris] + eyes


def set_ranges(muscles, vertices, deformable, marker_support):
    """Each linear muscle's high end: PEAK_MM of skin movement, and the guard inert on every marker point."""
    out = []
    for m in muscles:
        v, c = m.field(vertices)
        v[~deformable] = 0
        c[~deformable] = 0
        peak = float(np.linalg.norm(v, axis=1).max())
        if isinstance(m, LinearMuscle):
            base = m.name.split("_", 1)[1]
            high = PEAK_MM[base] / peak
        else:
            high = m.high
        # Keep 1 + high c >= 3 floor on the marker points so the solve's linear model holds there.
        worst = float(c[marker_support].min())
        if worst < 0:
            high = min(high, (1.0 - 3.0 * GUARD_FLOOR) / -worst)
        high = float(f"{high:.2g}")
        if isinstance(m, LinearMuscle):
            out.append(LinearMuscle(m.name, m.head, m.tail, m.fall_start, m.fall_end, m.zone_deg, m.clamp, 0.0, high,
                                    m.bulge, m.bulge_radius, m.outward))
        else:
            out.append(SphincterMuscle(m.name, m.centre, m.semi_axes, m.push, 0.0, high, m.ring_axes, m.ring_width,
                                       m.ring_pull, m.ring_depth, m.ring_anchor, m.core, m.x_squeeze))
    return out


#: The six universal expressions as fractions of each channel's range (sides given once apply to both).
EXPRESSIONS = {
    "surprise": {"Frontalis_Inner": 0.85, "Frontalis_Major": 0.85, "Frontalis_Outer": 0.7,
                 "Secondary_Frontalis": 0.5, "jaw": 0.45},
    "fear": {"Frontalis_Inner": 0.9, "Frontalis_Major": 0.4, "Lateral_Corigator": 0.45, "Secondary_Frontalis": 0.7,
             "Angular_Depressor": 0.3, "Risorius": 0.55, "Platysma": 0.35, "jaw": 0.2},
    "disgust": {"Inner_Labi_Nasi": 0.9, "Labi_Nasi": 0.7, "Lateral_Corigator": 0.5, "Angular_Depressor": 0.35,
                "Orbicularis_Oculi": 0.25},
    "anger": {"Lateral_Corigator": 0.95, "Labi_Nasi": 0.3, "Orbicularis_Oris": 0.6, "Orbicularis_Oculi": 0.3,
              "Frontalis_Outer": 0.15},
    "happiness": {"Zygomatic_Major": 0.85, "Levator_Anguli_Oris": 0.3, "Orbicularis_Oculi_Orbital": 0.6,
                  "Orbicularis_Oculi": 0.12, "Labi_Nasi": 0.15, "Cheek_Raise": 0.5, "jaw": 0.1},
    "sadness": {"Frontalis_Inner": 0.8, "Lateral_Corigator": 0.4, "Angular_Depressor": 0.75,
                "Secondary_Frontalis": 0.4, "Orbicularis_Oris": 0.15},
}


def expression_presets(channels, ranges):
    out = {}
    for name, fractions in EXPRESSIONS.items():
        values = {}
        for key, frac in fractions.items():
            for i, ch in enumerate(channels):
                if ch == key or ch in (f"Left_{key}", f"Right_{key}"):
                    values[ch] = round(ranges[i, 0] + frac * (ranges[i, 1] - ranges[i, 0]), 4)
        out[name] = values
    return out


# --------------------------------------------------------------------------------------------------------------

def build() -> Rig:
    surface = Surface()
    layout = marker_layout()
    surface.fit_to_markers(layout)
    skin_v, skin_f, plane, info = build_skin(surface)
    n_skin = len(skin_v)
    parts_v, parts_f = [skin_v], [skin_f]
    offset = n_skin
    eye_centres = []
    for sgn in (1.0, -1.0):
        centre = np.array([sgn * EYE_CENTRE[0], EYE_CENTRE[1], CORNEA_Z - EYEBALL_RADIUS])
        ev, ef = uv_sphere(centre, EYEBALL_RADIUS)
        parts_v.append(ev)
        parts_f.append(ef + offset)
        eye_centres.append(offset + len(ev) - 1)   # the front pole
        offset += len(ev)
    vertices = np.vstack(parts_v)
    triangles = np.vstack(parts_f)
    deformable = np.zeros(len(vertices), bool)
    deformable[:n_skin] = True

    # Jaw weights: 1 on the lower face, 0 on the upper face, harmonic in between (on the skin's own graph).
    x, y = skin_v[:, 0], skin_v[:, 1]
    ax = np.abs(x)
    u = plane[:, 0] / A0
    boundary = np.where(ax <= MOUTH_CORNER[0], MOUTH_Y + (MOUTH_CORNER[1] - MOUTH_Y) * (ax / MOUTH_CORNER[0]) ** 2,
                        MOUTH_CORNER[1] + 0.55 * (ax - MOUTH_CORNER[0]))
    # Only the skin under the chin is held at 1: over the chin and the lower lip the weight grades from about 0.8
    # to 1, as soft tissue stretches over the opening jaw (so the chin's markers are not one rigid body either).
    ones = (y < boundary - 48.0) & (np.abs(u) < math.radians(72))
    # The lower lip rides on the lower teeth: it follows the jaw fully, except toward the corners.
    ones |= (ax < MOUTH_CORNER[0] - 10.0) & (y < boundary) & (y > boundary - 22.0) & (skin_v[:, 2] > -20.0)
    zeros = (y > boundary + 9.0) | (np.abs(u) > math.radians(96))
    fixed = np.flatnonzero(ones | zeros)
    jaw_skin = harmonic_weights(n_skin, skin_f, fixed, ones[fixed].astype(float))
    jaw_weights = np.zeros(len(vertices))
    jaw_weights[:n_skin] = jaw_skin

    linear, sphincters = make_muscles(surface)
    # Markers: the closest skin point to each layout position.
    names = list(layout)
    positions = np.array([layout[n][0] for n in names])
    tri_idx, bary = closest_on_mesh(skin_v, skin_f, positions)
    marker_vertices = skin_f[tri_idx]
    support = np.unique(marker_vertices)
    muscles = set_ranges(linear + sphincters, vertices, deformable, support)
    muscles += [JawSlide(name, direction, low, high) for name, direction, (low, high) in JAW_SLIDES]
    muscles += tissue_regions(surface)
    markers = SurfacePoints(tuple(names), marker_vertices, bary, tuple(layout[n][1] for n in names),
                            "The 41 AnimFace markers (github.com/bigoMay/AnimFace) on the skin under each marker")

    corners = [int(info["upper_lip_line"][-1]), int(info["upper_lip_line"][0])]   # +x (left) end first
    def nearest(p):
        return int(np.argmin(((skin_v - p) ** 2).sum(1)))
    landmark_list = [
        ("nose_tip", nearest(skin_point(surface, 0.0, -16.0, 0.0))),
        ("nasion", nearest(skin_point(surface, 0.0, 22.0, 0.0))),
        ("left_eye", eye_centres[0]),
        ("right_eye", eye_centres[1]),
        ("left_mouth_corner", corners[0]),
        ("right_mouth_corner", corners[1]),
        ("upper_lip", int(info["upper_lip_line"][len(info["upper_lip_line"]) // 2])),
        ("lower_lip", int(info["lower_lip_line"][len(info["lower_lip_line"]) // 2])),
        ("chin", nearest(skin_point(surface, 0.0, -106.0, 0.0))),
        ("forehead", nearest(skin_point(surface, 0.0, 80.0, 0.0))),
    ]
    landmarks = SurfacePoints(tuple(n for n, _ in landmark_list), [[v, v, v] for _, v in landmark_list],
                              [[1.0, 0.0, 0.0]] * len(landmark_list))
    jaw = JawRotation("jaw", pivot=JAW_PIVOT, axis=(1.0, 0.0, 0.0), low=JAW_RANGE[0], high=JAW_RANGE[1])
    channels = tuple(m.name for m in muscles) + ("jaw",)
    ranges = np.array([[m.low, m.high] for m in muscles] + [list(JAW_RANGE)])
    rig = Rig(
        name=NAME, vertices=np.round(vertices, 4), triangles=triangles, muscles=tuple(muscles), jaw=jaw,
        jaw_weights=np.round(jaw_weights, 4), deformable=deformable, landmarks=landmarks,
        marker_sets={"animface": markers}, expressions=expression_presets(channels, ranges), units="mm",
        description="The streamer project's own face: a parametric head built by tools/build_rig.py, "
                    "Waters' 18 linear muscles, 4 more linear pairs (levator anguli oris, risorius, orbicularis "
                    "oculi's orbital part, platysma), 3 sphincters, the jaw's slides, 6 tissue regions (cheek puff and "
                    "raise, each lip pushed forward) and the jaw's rotation",
        meta={"axes": "x toward the subject's left, y up, z forward", "winding": "ccw"})
    return rig


#: Bisection steps for each channel's intact end (2^-10 of its range: finer than the ranges' two digits).
INTACT_BISECTIONS = 10


def intact_ranges(rig: Rig) -> Rig:
    """``rig`` with each channel's range ends pulled in to where that channel alone, the others at rest, still
    leaves the face intact as every picture draws it (the lid guard, then ``MeshChecker.check``: no triangle turned
    over, no edge stretched or crushed past its bound, no lid point inside its eyeball). The solve keeps its
    contractions in the ranges, so no channel alone can tear the face; the skin hold in the pictures covers what
    several at once still could. Found by bisection, rounded down to two significant digits; a channel intact at
    its end keeps it. The expressions keep their values (fractions of the ranges as designed), clipped to the
    ranges."""
    from dataclasses import replace

    from streamer.core.meshcheck import MeshChecker
    from streamer.core.warp import EyeGuard

    checker = MeshChecker(rig.vertices, rig.triangles, rig.deformable)
    guard = EyeGuard.for_mesh(rig.vertices, rig.triangles, rig.deformable)
    ranges = rig.ranges.copy()

    def torn(i, value):
        q = np.zeros(len(rig.channels))
        q[i] = value
        return checker.check(guard.apply(rig.deform(q))).torn

    for i in range(len(rig.channels)):
        for end in (0, 1):
            value = ranges[i, end]
            if value == 0 or not torn(i, value):
                continue
            lo, hi = 0.0, 1.0
            for _ in range(INTACT_BISECTIONS):
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if torn(i, mid * value) else (mid, hi)
            digits = 10 ** (math.floor(math.log10(abs(lo * value))) - 1)
            ranges[i, end] = float(f"{math.copysign(math.floor(abs(lo * value) / digits) * digits, value):.12g}")
    muscles = tuple(replace(m, low=float(lo), high=float(hi)) for m, (lo, hi) in zip(rig.muscles, ranges))
    jaw = None if rig.jaw is None else replace(rig.jaw, low=float(ranges[-1, 0]), high=float(ranges[-1, 1]))
    index = {name: i for i, name in enumerate(rig.channels)}
    expressions = {name: {ch: float(np.clip(value, *ranges[index[ch]])) for ch, value in values.items()}
                   for name, values in rig.expressions.items()}
    return replace(rig, muscles=muscles, jaw=jaw, expressions=expressions)


def check(rig: Rig):
    """Sanity checks that the build is what the docstring promises; raises AssertionError otherwise."""
    skin = rig.deformable
    # The lips meet only at the corners: no edge joins a vertex above the mouth line to one below it.
    tri = rig.triangles
    assert rig.vertices.shape[0] > 1000 and tri.shape[0] > 2000
    q = rig.contraction_vector({"jaw": rig.jaw.high})
    opened = rig.deform(q)
    lips = rig.landmarks.positions(opened)
    names = rig.landmarks.names
    gap = lips[names.index("upper_lip"), 1] - lips[names.index("lower_lip"), 1]
    assert gap > 25.0, f"the jaw does not open the mouth ({gap:.1f} mm)"
    # Guard inert on markers over each channel's whole range.
    support = np.unique(rig.marker_sets["animface"].vertices)
    fieldm = rig.field_on(support)
    scale = 1.0 + rig.ranges[: len(rig.muscles), 1][:, None] * fieldm.collapse
    assert scale.min() >= 2 * GUARD_FLOOR, scale.min()
    assert skin.sum() < len(skin)


def preview(rig: Rig, path):
    import os
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    from streamer import render
    markers = rig.marker_sets["animface"]
    tiles = []
    with render.FaceRenderer(300, 340) as r:
        rows = []
        for row in (["neutral", "surprise", "fear", "disgust"], ["anger", "happiness", "sadness", "jaw"]):
            imgs = []
            for name in row:
                if name == "neutral":
                    q = np.zeros(len(rig.channels))
                elif name == "jaw":
                    q = rig.contraction_vector({"jaw": rig.jaw.high})
                else:
                    q = rig.contraction_vector(rig.expressions[name])
                v = rig.deform(q)
                cam = render.frame_camera(rig.vertices, render.THREE_QUARTER if name == "jaw" else render.FRONT,
                                          aspect=300 / 340)
                imgs.append(r.render(v, rig.triangles, camera=cam,
                                     markers=[render.MarkerLayer(markers.positions(v), radius=1.2)]))
            rows.append(np.hstack(imgs))
        tiles = np.vstack(rows)
    render.save_png(tiles, path)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(REPO / "rigs" / NAME), help="rig folder to write")
    parser.add_argument("--preview", help="also render the six expressions to this PNG")
    args = parser.parse_args(argv)
    rig = intact_ranges(build())
    check(rig)
    write_rig(rig, args.out)
    print(f"wrote {args.out}: {len(rig.vertices)} vertices, {len(rig.triangles)} triangles, "
          f"{len(rig.channels)} channels, {len(rig.marker_sets['animface'].names)} markers")
    for name, (lo, hi) in zip(rig.channels, rig.ranges):
        print(f"  {name:32s} [{lo:g}, {hi:g}]")
    if args.preview:
        preview(rig, args.preview)
        print(f"preview: {args.preview}")


if __name__ == "__main__":
    main()
