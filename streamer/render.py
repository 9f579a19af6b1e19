"""Offscreen pictures of faces: pyrender on EGL or OSMesa, owned by one render thread.

What it draws is generic: any triangle mesh (vertices V x 3, triangles F x 3) with optional marker spheres in
several colours (for example the captured markers in one colour and the exaggerated ones in another), seen from a
camera that frames the face by itself. Around that: PNG output, image folders, videos (ffmpeg, or GIF without
it) and the labelled grid of the seed paper's Fig. 3 (rows = expressions, columns = Θ, one block per face model).

GL facts this module is built around (docs/design.md section 5):

* PyOpenGL picks its platform once, when it is first imported, from ``PYOPENGL_PLATFORM``. So the choice is made
  before anything imports pyrender: :func:`select_platform` honours a platform set in the environment, and
  otherwise tries EGL and then OSMesa in a short-lived child process (a failing GL driver can abort the process
  that tries it) and sets the first one that really draws.
* An EGL context works only in the thread that made it. :class:`FaceRenderer` therefore owns a single worker
  thread that creates the pyrender renderer and does every render; callers on any thread submit work to it.
  Software rendering costs tens of milliseconds per frame, so it belongs off the streaming path.

Coordinates: the face looks along ``forward`` with ``up`` up (defaults +z and +y, the AnimFace and Waters
convention: x toward the subject's left, y up, z forward). Images are (H, W, 3) uint8 RGB, row 0 at the top.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import os
import shutil
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from streamer.errors import ImageWriteError, RenderUnavailableError, StreamerError, UsageError, VideoError

log = logging.getLogger(__name__)

#: Offscreen GL platforms, in the order :func:`select_platform` tries them.
PLATFORMS = ("egl", "osmesa")


# --------------------------------------------------------------------------------------------------------------
# Platform selection


_PROBE_SCRIPT = r"""
import os, sys
os.environ["PYOPENGL_PLATFORM"] = sys.argv[1]
import numpy as np
import pyrender
scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 1.0])
triangle = pyrender.Primitive(positions=np.array([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], np.float32),
                              indices=np.array([[0, 1, 2]]),
                              material=pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 0.0, 0.0, 1.0]))
scene.add(pyrender.Mesh([triangle]))
pose = np.eye(4); pose[2, 3] = 2.0
scene.add(pyrender.OrthographicCamera(xmag=1.2, ymag=1.2), pose=pose)
renderer = pyrender.OffscreenRenderer(16, 16)
color, _ = renderer.render(scene, flags=pyrender.RenderFlags.FLAT)
renderer.delete()
# The triangle covers the centre: a real context draws it red; a broken one returns black or garbage.
centre, corner = color[9, 8].astype(int), color[0, 0].astype(int)
sys.exit(0 if centre[0] > 200 and centre[1:].max() < 50 and corner.max() < 50 else 3)
"""

_platform_lock = threading.Lock()
_probe_failures: dict[str, str] = {}


def probe_platform(name: str, timeout: float = 60.0) -> str | None:
    """Try one platform in a child process; return None if it draws, else why not (one line)."""
    if name not in PLATFORMS:
        raise UsageError(f"unknown offscreen GL platform {name!r}; known: {', '.join(PLATFORMS)}")
    env = dict(os.environ, PYOPENGL_PLATFORM=name)
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE_SCRIPT, name], env=env, capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"no answer within {timeout:g} s"
    if done.returncode == 0:
        return None
    if done.returncode == 3:
        return "context made, but the test triangle was not drawn"
    lines = [ln.strip() for ln in done.stderr.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit status {done.returncode}"


def select_platform(preferred: Sequence[str] = PLATFORMS) -> str:
    """Fix this process's offscreen GL platform (``PYOPENGL_PLATFORM``) and return its name.

    A platform already named in the environment is used as it is (no probe). Otherwise each of ``preferred`` is
    tried in a child process, and the first that draws is written to ``os.environ`` (so child processes inherit
    it). Raises :class:`RenderUnavailableError` naming what each platform said when none works, or when PyOpenGL
    was imported before a platform was chosen (it has then fixed its own, which is not offscreen).
    """
    with _platform_lock:
        chosen = os.environ.get("PYOPENGL_PLATFORM")
        if chosen:
            if chosen not in PLATFORMS:
                raise RenderUnavailableError(
                    f"PYOPENGL_PLATFORM={chosen!r} is not an offscreen platform; use one of {', '.join(PLATFORMS)}")
            return chosen
        if "OpenGL" in sys.modules:
            raise RenderUnavailableError(
                "PyOpenGL was imported before an offscreen platform was chosen; set PYOPENGL_PLATFORM=egl or "
                "osmesa in the environment, or call streamer.render.select_platform() before importing pyrender")
        for name in preferred:
            why = _probe_failures.get(name) or probe_platform(name)
            if why is None:
                os.environ["PYOPENGL_PLATFORM"] = name
                log.info("offscreen rendering on %s", name)
                return name
            _probe_failures[name] = why
            log.info("offscreen GL platform %s does not work: %s", name, why)
        detail = "; ".join(f"{n}: {_probe_failures[n]}" for n in preferred)
        raise RenderUnavailableError(
            f"no offscreen GL platform works ({detail}). Install Debian's libegl1 libegl-mesa0 libgl1-mesa-dri "
            "(EGL) or libosmesa6 (OSMesa) and libgl1 (tools/setup.sh does), or set PYOPENGL_PLATFORM")


# --------------------------------------------------------------------------------------------------------------
# Cameras


@dataclass(frozen=True)
class View:
    """A direction to look at the face from.

    ``azimuth_deg`` turns the camera about the up axis toward the subject's left (+x for the default axes);
    ``elevation_deg`` raises it above the face.
    """

    name: str
    azimuth_deg: float = 0.0
    elevation_deg: float = 0.0


FRONT = View("front", 0.0, 0.0)
THREE_QUARTER = View("three-quarter", 35.0, 10.0)
VIEWS = {v.name: v for v in (FRONT, THREE_QUARTER)}


def view_named(name: str) -> View:
    try:
        return VIEWS[name]
    except KeyError:
        raise UsageError(f"unknown view {name!r}; known: {', '.join(VIEWS)}") from None


@dataclass(frozen=True, eq=False)
class Camera:
    """A perspective camera.

    Attributes:
        pose: (4, 4) camera-to-world transform, OpenGL convention (the camera looks along its own -z, +y is up).
        yfov: vertical field of view in radians.
        aspect: width / height of the images it is meant for.
        znear, zfar: clipping distances.
    """

    pose: np.ndarray
    yfov: float
    aspect: float
    znear: float
    zfar: float

    def project(self, points, width: int, height: int) -> np.ndarray:
        """Pixel coordinates (N, 2) of world points (N, 3): column x to the right, row y down, pixel centres at
        integer + 0.5; points behind the camera come out NaN."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        world_to_cam = np.linalg.inv(self.pose)
        cam = pts @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        depth = -cam[:, 2]
        ty = math.tan(self.yfov / 2.0)
        tx = ty * self.aspect
        with np.errstate(divide="ignore", invalid="ignore"):
            ndc_x = cam[:, 0] / (depth * tx)
            ndc_y = cam[:, 1] / (depth * ty)
        out = np.column_stack([(ndc_x + 1.0) * 0.5 * width, (1.0 - ndc_y) * 0.5 * height])
        out[depth <= 0] = np.nan
        return out


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not n > 0:
        raise UsageError(f"direction {v.tolist()} has no length")
    return v / n


def view_basis(view: View, up=(0.0, 1.0, 0.0), forward=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(3, 3) rows: the camera's right, up and backward (toward the camera) axes in world coordinates."""
    up = _unit(up)
    forward = _unit(forward - np.dot(forward, up) * up)
    left = np.cross(up, forward)  # the subject's left: +x for y up, z forward
    az, el = math.radians(view.azimuth_deg), math.radians(view.elevation_deg)
    back = math.cos(el) * (math.cos(az) * forward + math.sin(az) * left) + math.sin(el) * up
    right = _unit(np.cross(up, back))
    cam_up = np.cross(back, right)
    return np.stack([right, cam_up, back])


def frame_camera(points, view: View = FRONT, aspect: float = 1.0, *, up=(0.0, 1.0, 0.0), forward=(0.0, 0.0, 1.0),
                 yfov_deg: float = 25.0, margin: float = 0.06) -> Camera:
    """A camera that looks at ``points`` (..., 3) from ``view`` and fits them all in the picture.

    The nearest fit in the tighter direction leaves ``margin`` (a fraction of the image size) free at that edge:
    the picture is centred on the points' extent across the view, and the camera is placed as close as it can be
    while every point projects inside ``1 - 2 margin`` of the frame. Frame a whole sequence on all its frames'
    points so the face keeps its size and place from frame to frame.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        raise UsageError("cannot frame a camera on no (finite) points")
    if not (0.0 <= margin < 0.5):
        raise UsageError(f"margin must be in [0, 0.5), got {margin}")
    if not (aspect > 0 and 0 < yfov_deg < 170):
        raise UsageError(f"bad camera: aspect {aspect}, yfov {yfov_deg} degrees")
    basis = view_basis(view, up, forward)
    rel = pts @ basis.T  # (N, 3): across, up, toward the camera
    lo, hi = rel.min(axis=0), rel.max(axis=0)
    centre = (lo + hi) / 2.0
    size = float(np.max(hi - lo))
    if size <= 0:
        size = 1.0
    ty = math.tan(math.radians(yfov_deg) / 2.0) * (1.0 - 2.0 * margin)
    tx = ty * aspect
    depth_room = rel[:, 2] - centre[2]
    aim = centre[:2].copy()
    for _ in range(8):
        # Each point needs distance >= its own depth toward the camera + its offset / tan(half angle) ...
        distance = float(np.max(depth_room + np.maximum(np.abs(rel[:, 0] - aim[0]) / tx,
                                                        np.abs(rel[:, 1] - aim[1]) / ty)))
        distance = max(distance, float(hi[2] - centre[2]) + 1e-3 * size)
        # ... and perspective shrinks what lies further back, so re-aim at the middle of the projected extent.
        along = distance - depth_room
        shift = np.zeros(2)
        for axis in range(2):
            slope = (rel[:, axis] - aim[axis]) / along
            lo_i, hi_i = int(np.argmin(slope)), int(np.argmax(slope))
            shift[axis] = (slope[hi_i] + slope[lo_i]) / 2.0 * (along[lo_i] + along[hi_i]) / 2.0
        if np.all(np.abs(shift) < 1e-6 * size):
            break
        aim += shift
    eye = np.array([aim[0], aim[1], centre[2] + distance])
    pose = np.eye(4)
    pose[:3, :3] = basis.T
    pose[:3, 3] = basis.T @ eye
    near = max(distance - (hi[2] - centre[2]), 1e-3 * size) * 0.5
    far = (distance - (lo[2] - centre[2])) * 2.0 + size
    return Camera(pose=pose, yfov=math.radians(yfov_deg), aspect=float(aspect), znear=near, zfar=far)


# --------------------------------------------------------------------------------------------------------------
# What to draw


@dataclass(frozen=True, eq=False)
class MarkerLayer:
    """Marker spheres of one colour.

    Attributes:
        points: (K, 3) centres; rows with a non-finite coordinate (missing markers) are not drawn.
        color: RGB (or RGBA) in 0..1.
        radius: sphere radius in the mesh's units; None picks ``RenderStyle.marker_radius`` x the face's size.
        scale: factor on that automatic radius.
        toward_camera: each sphere is drawn this many radii nearer the camera, along its line of sight (so it
            projects to the same pixel). A smaller layer moved forward shows as a dot inside a larger one where
            the two coincide, instead of vanishing inside it.
    """

    points: np.ndarray
    color: tuple = (0.15, 0.4, 0.95)
    radius: float | None = None
    scale: float = 1.0
    toward_camera: float = 0.0

    def __post_init__(self):
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise UsageError(f"MarkerLayer.points must be (K, 3), got {pts.shape}")
        object.__setattr__(self, "points", pts)
        color = tuple(float(c) for c in self.color)  # pyrender misreads integer colour factors
        if len(color) not in (3, 4) or not all(0.0 <= c <= 1.0 for c in color):
            raise UsageError(f"MarkerLayer.color must be RGB or RGBA in 0..1, got {self.color}")
        object.__setattr__(self, "color", color if len(color) == 4 else (*color, 1.0))


#: Colours for the two usual marker sets.
ORIGINAL_MARKER_COLOR = (0.15, 0.40, 0.95)
EXAGGERATED_MARKER_COLOR = (0.95, 0.30, 0.10)


@dataclass(frozen=True)
class RenderStyle:
    """How faces look: colours in 0..1, lights, marker size (a fraction of the face's largest extent)."""

    background: tuple = (1.0, 1.0, 1.0)
    skin: tuple = (0.80, 0.62, 0.52)
    roughness: float = 0.75
    ambient: float = 0.25
    key_light: float = 2.0
    fill_light: float = 0.8
    marker_radius: float = 0.012
    smooth: bool = True
    #: Openings in the mesh (an open mouth, eye holes) are closed by a dark cavity so they read as openings
    #: rather than as holes onto the background. None leaves them open.
    cavity: tuple | None = (0.09, 0.035, 0.035)


def orient_triangles(vertices: np.ndarray, triangles: np.ndarray, forward=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``triangles`` wound so that the mesh's area-weighted normal points along ``forward``.

    Face meshes come wound either way (Waters' winds clockwise seen from the front); GL lights the side its
    counter-clockwise winding faces, so a face wound the other way would be lit from behind.
    """
    tri = vertices[triangles]
    normal_sum = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(axis=0)
    if float(np.dot(normal_sum, forward)) < 0:
        return triangles[:, ::-1].copy()
    return triangles


def boundary_loops(triangles: np.ndarray) -> list[np.ndarray]:
    """The mesh's boundary loops: each an array of vertex indices in order around one opening or border.

    A boundary edge belongs to one triangle only; following each one's direction (its triangle's winding) from
    vertex to vertex closes the loops of a manifold mesh. Where the boundary is not manifold (a vertex with two
    outgoing boundary edges) the loop through it is left out.
    """
    tri = np.asarray(triangles, dtype=np.int64)
    directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    key = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    edges = directed[counts[inverse.reshape(-1)] == 1]
    starts, first = np.unique(edges[:, 0], return_index=True)
    if len(starts) != len(edges):  # some vertex has two outgoing boundary edges
        bad = set(edges[:, 0][np.setdiff1d(np.arange(len(edges)), first)].tolist())
    else:
        bad = set()
    following = dict(zip(edges[:, 0].tolist(), edges[:, 1].tolist()))
    loops, seen = [], set()
    for start in following:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen and v in following:
            seen.add(v)
            loop.append(v)
            v = following[v]
        if v == start and len(loop) >= 3 and not bad.intersection(loop):
            loops.append(np.array(loop, dtype=np.int64))
    return loops


def opening_loops(vertices: np.ndarray, triangles: np.ndarray, forward=(0.0, 0.0, 1.0)) -> list[np.ndarray]:
    """Boundary loops except the outer border: the loop enclosing the largest area seen along ``forward``."""
    loops = boundary_loops(triangles)
    if len(loops) < 2:
        return []
    f = _unit(forward)
    areas = []
    for loop in loops:
        p = vertices[loop]
        q = p - p.mean(axis=0)
        areas.append(abs(float(np.dot(np.cross(q, np.roll(q, -1, axis=0)).sum(axis=0), f))) / 2.0)
    outer = int(np.argmax(areas))
    return [loop for i, loop in enumerate(loops) if i != outer]


def cavity_mesh(vertices: np.ndarray, loops: list[np.ndarray], forward) -> tuple[np.ndarray, np.ndarray]:
    """``(points, triangles)`` closing each loop with a fan to a point set back behind its centre, by half the
    loop's radius: a shallow dark pocket behind an open mouth or an eye hole."""
    f = _unit(forward)
    points, tris = [], []
    base = 0
    for loop in loops:
        ring = vertices[loop]
        centre = ring.mean(axis=0)
        radius = float(np.linalg.norm(ring - centre, axis=1).max())
        points.append(ring)
        points.append((centre - 0.5 * radius * f)[None])
        n = len(loop)
        i = np.arange(n)
        tris.append(np.column_stack([base + i, base + (i + 1) % n, np.full(n, base + n)]))
        base += n + 1
    if not points:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(points), np.concatenate(tris)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals: the sum of the normals of the triangles around each vertex, weighted by area."""
    tri = vertices[triangles]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, triangles[:, corner], face_n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def check_mesh(vertices, triangles) -> tuple[np.ndarray, np.ndarray]:
    """Validated copies: vertices (V, 3) finite float, triangles (F, 3) int indices into them."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise UsageError(f"vertices must be (V, 3), got {v.shape}")
    if not np.isfinite(v).all():
        raise UsageError("vertices contain NaN or infinite coordinates")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise UsageError(f"triangles must be (F, 3) integers, got {f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise UsageError(f"triangle indices must lie in 0..{len(v) - 1}, got {f.min()}..{f.max()}")
    return v, f.astype(np.int64, copy=False)


def _light_pose(camera_pose: np.ndarray, azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """A directional light's pose: the camera's own, turned about its up and right axes (lights shine along -z),
    so that the light comes from ``azimuth_deg`` to the camera's right and ``elevation_deg`` above it."""
    az, el = math.radians(azimuth_deg), -math.radians(elevation_deg)
    turn_up = np.array([[math.cos(az), 0, math.sin(az)], [0, 1, 0], [-math.sin(az), 0, math.cos(az)]])
    turn_right = np.array([[1, 0, 0], [0, math.cos(el), -math.sin(el)], [0, math.sin(el), math.cos(el)]])
    pose = camera_pose.copy()
    pose[:3, :3] = camera_pose[:3, :3] @ turn_up @ turn_right
    return pose


# --------------------------------------------------------------------------------------------------------------
# The renderer


class _OneContextPrograms(dict):
    """pyrender's shader-program cache, keyed without the GL context.

    pyrender keys compiled programs by (context, shaders, defines). Under OSMesa, PyOpenGL hands out a new Python
    wrapper for the same context at every make-current, which compares unequal, so every frame recompiled every
    program and kept the old ones (measured: 2 compiles per frame, a GL leak over a long sequence). A
    :class:`FaceRenderer` owns exactly one context, so the context part of the key can be dropped.
    """

    @staticmethod
    def _key(key):
        # Keys are (context, (name, value), ...); an already stripped key starts with a (name, value) pair.
        return key[1:] if key and not isinstance(key[0], tuple) else key

    def __contains__(self, key):
        return super().__contains__(self._key(key))

    def __getitem__(self, key):
        return super().__getitem__(self._key(key))

    def __setitem__(self, key, value):
        super().__setitem__(self._key(key), value)


class FaceRenderer:
    """Renders faces offscreen on its own thread.

    ``FaceRenderer(width, height)`` fixes the GL platform (:func:`select_platform`, or ``platform`` if given),
    starts one render thread and makes the pyrender renderer there; every render runs on that thread, so callers
    may be on any thread. :meth:`render` waits for the picture; :meth:`submit` returns a future instead. Use it as
    a context manager, or call :meth:`close`.
    """

    def __init__(self, width: int = 640, height: int = 480, *, style: RenderStyle = RenderStyle(),
                 platform: str | None = None):
        if not (int(width) == width and int(height) == height and 8 <= width <= 8192 and 8 <= height <= 8192):
            raise UsageError(f"image size must be whole pixels between 8 and 8192, got {width} x {height}")
        self.width, self.height, self.style = int(width), int(height), style
        if platform is not None:
            if platform not in PLATFORMS:
                raise UsageError(f"unknown offscreen GL platform {platform!r}; known: {', '.join(PLATFORMS)}")
            current = os.environ.get("PYOPENGL_PLATFORM")
            if current and current != platform and "OpenGL" in sys.modules:
                raise RenderUnavailableError(
                    f"this process already renders with {current}; PyOpenGL cannot switch to {platform}")
            os.environ["PYOPENGL_PLATFORM"] = platform
        self.platform = select_platform()
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="streamer-render")
        self._renderer = None
        self._sphere = None
        self._closed = False
        self._openings_cache: dict = {}
        try:
            self._executor.submit(self._open).result()
        except Exception as exc:  # noqa: BLE001 - any GL failure means "no renderer"; the traceback is logged
            self._executor.shutdown(wait=True)
            log.debug("opening the offscreen renderer failed", exc_info=True)
            raise RenderUnavailableError(
                f"cannot make an offscreen {self.platform} renderer of {self.width} x {self.height}: {exc}") from exc

    @property
    def aspect(self) -> float:
        return self.width / self.height

    # Everything below that touches pyrender runs on the render thread only.

    def _open(self):
        # PyOpenGL logs at INFO that its optional C accelerator is absent; that is no news to our users.
        logging.getLogger("OpenGL").setLevel(max(logging.getLogger("OpenGL").getEffectiveLevel(), logging.WARNING))
        import pyrender
        import trimesh

        self._pyrender = pyrender
        self._renderer = pyrender.OffscreenRenderer(self.width, self.height)
        cache = getattr(getattr(self._renderer, "_renderer", None), "_program_cache", None)
        if cache is not None and type(getattr(cache, "_program_cache", None)) is dict:
            cache._program_cache = _OneContextPrograms(cache._program_cache)
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        self._sphere = (np.asarray(sphere.vertices, dtype=np.float64), np.asarray(sphere.faces, dtype=np.int64))

    def _openings(self, vertices, triangles, forward) -> list[np.ndarray]:
        """Opening loops of a mesh, found once per triangle list (the topology does not change per frame; the outer
        border is told apart on the first vertices seen)."""
        key = (triangles.shape, hash(triangles.tobytes()))
        loops = self._openings_cache.get(key)
        if loops is None:
            loops = opening_loops(vertices, triangles, forward)
            if len(self._openings_cache) > 16:
                self._openings_cache.clear()
            self._openings_cache[key] = loops
        return loops

    def program_count(self) -> int:
        """How many shader programs the GL context holds (constant once every kind of primitive has been drawn)."""
        def count():
            cache = self._renderer._renderer._program_cache._program_cache
            return sum(1 for program in cache.values() if program._in_context())
        return self._executor.submit(count).result()

    def _close(self):
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def _draw(self, vertices, triangles, markers, camera, forward, vertex_colors) -> np.ndarray:
        pyrender = self._pyrender
        style = self.style
        scene = pyrender.Scene(bg_color=[*map(float, style.background[:3]), 1.0],
                               ambient_light=[float(style.ambient)] * 3)
        tris = orient_triangles(vertices, triangles, forward)
        # With per-vertex colours the material is white and the colours carry the skin (GL multiplies them).
        base = [1.0, 1.0, 1.0, 1.0] if vertex_colors is not None else [*map(float, style.skin[:3]), 1.0]
        skin = pyrender.MetallicRoughnessMaterial(baseColorFactor=base, metallicFactor=0.0,
                                                  roughnessFactor=style.roughness, doubleSided=True)
        colors = None if vertex_colors is None else np.column_stack(
            [vertex_colors, np.ones(len(vertex_colors))]).astype(np.float32)
        if style.smooth:
            normals = vertex_normals(vertices, tris)
            face = pyrender.Primitive(positions=vertices.astype(np.float32), normals=normals.astype(np.float32),
                                      color_0=colors, indices=tris, material=skin)
        else:  # flat shading: unshared corners so each triangle carries its own normal
            corners = vertices[tris].reshape(-1, 3)
            face_n = np.repeat(vertex_normals_flat(vertices, tris), 3, axis=0)
            face = pyrender.Primitive(positions=corners.astype(np.float32), normals=face_n.astype(np.float32),
                                      color_0=None if colors is None else colors[tris.reshape(-1)],
                                      indices=np.arange(len(corners)).reshape(-1, 3), material=skin)
        scene.add(pyrender.Mesh([face]))
        if style.cavity is not None:
            loops = self._openings(vertices, tris, forward)
            if loops:
                points, pocket = cavity_mesh(vertices, loops, forward)
                dark = pyrender.MetallicRoughnessMaterial(baseColorFactor=[*map(float, style.cavity[:3]), 1.0],
                                                          metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True)
                normals = np.tile(np.asarray(forward, dtype=np.float32), (len(points), 1))
                scene.add(pyrender.Mesh([pyrender.Primitive(positions=points.astype(np.float32), normals=normals,
                                                            indices=pocket, material=dark)]))

        size = float(np.max(vertices.max(axis=0) - vertices.min(axis=0)))
        sphere_v, sphere_f = self._sphere
        for layer in markers:
            pts = layer.points[np.isfinite(layer.points).all(axis=1)]
            if len(pts) == 0:
                continue
            radius = layer.radius if layer.radius is not None else style.marker_radius * size * layer.scale
            if layer.toward_camera:
                sight = camera.pose[:3, 3] - pts
                sight /= np.linalg.norm(sight, axis=1, keepdims=True)
                pts = pts + layer.toward_camera * radius * sight
            poses = np.tile(np.eye(4), (len(pts), 1, 1))
            poses[:, :3, :3] *= radius
            poses[:, :3, 3] = pts
            material = pyrender.MetallicRoughnessMaterial(baseColorFactor=list(layer.color), metallicFactor=0.0,
                                                          roughnessFactor=0.5)
            prim = pyrender.Primitive(positions=sphere_v.astype(np.float32), normals=sphere_v.astype(np.float32),
                                      indices=sphere_f, material=material, poses=poses)
            scene.add(pyrender.Mesh([prim]))

        cam = pyrender.PerspectiveCamera(yfov=camera.yfov, aspectRatio=camera.aspect, znear=camera.znear,
                                         zfar=camera.zfar)
        scene.add(cam, pose=camera.pose)
        scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=style.key_light),
                  pose=_light_pose(camera.pose, -30.0, 35.0))
        scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=style.fill_light),
                  pose=_light_pose(camera.pose, 40.0, -10.0))
        color, _depth = self._renderer.render(scene)
        return np.ascontiguousarray(color[:, :, :3])

    # Public API: validates on the caller's thread, draws on the render thread.

    def submit(self, vertices, triangles, *, markers: Iterable[MarkerLayer] = (), camera: Camera | None = None,
               view: View = FRONT, up=(0.0, 1.0, 0.0), forward=(0.0, 0.0, 1.0),
               vertex_colors=None) -> concurrent.futures.Future:
        """Queue one picture; the future's result is an (H, W, 3) uint8 image. See :meth:`render`."""
        if self._closed:
            raise UsageError("this FaceRenderer is closed")
        v, f = check_mesh(vertices, triangles)
        if vertex_colors is not None:
            vertex_colors = np.asarray(vertex_colors, dtype=np.float64)
            if vertex_colors.shape != v.shape or not (np.all(vertex_colors >= 0) and np.all(vertex_colors <= 1)):
                raise UsageError(f"vertex_colors must be (V, 3) = {v.shape} in 0..1, got {vertex_colors.shape}")
        layers = tuple(markers)
        for layer in layers:
            if not isinstance(layer, MarkerLayer):
                raise UsageError(f"markers must be MarkerLayer records, got {type(layer).__name__}")
        if camera is None:
            extra = [layer.points for layer in layers]
            camera = frame_camera(np.concatenate([v, *extra]) if extra else v, view, self.aspect, up=up,
                                  forward=forward)
        return self._executor.submit(self._draw, v, f, layers, camera, _unit(forward), vertex_colors)

    def render(self, vertices, triangles, *, markers: Iterable[MarkerLayer] = (), camera: Camera | None = None,
               view: View = FRONT, up=(0.0, 1.0, 0.0), forward=(0.0, 0.0, 1.0), vertex_colors=None) -> np.ndarray:
        """The face (vertices (V, 3), triangles (F, 3)) with ``markers`` drawn over it: (H, W, 3) uint8 RGB.

        Without ``camera`` the picture is framed on this mesh (and its markers) from ``view``; pass a camera made
        by :func:`frame_camera` to keep several pictures framed alike. ``vertex_colors`` (V, 3) in 0..1 paints
        the mesh instead of the style's skin colour (eyes, lips).
        """
        return self.submit(vertices, triangles, markers=markers, camera=camera, view=view, up=up,
                           forward=forward, vertex_colors=vertex_colors).result()

    def close(self):
        if not self._closed:
            self._closed = True
            try:
                self._executor.submit(self._close).result()
            finally:
                self._executor.shutdown(wait=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def vertex_normals_flat(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals of the triangles."""
    tri = vertices[triangles]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


# --------------------------------------------------------------------------------------------------------------
# Files


def save_png(image: np.ndarray, path) -> Path:
    """Write an (H, W, 3) uint8 image as PNG (parent folders are made)."""
    from PIL import Image

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.asarray(image, dtype=np.uint8)).save(path, format="PNG", optimize=True)
    except OSError as exc:
        raise ImageWriteError(path, f"cannot write: {exc.strerror or exc}") from exc
    return path


def write_image_folder(images: Iterable[np.ndarray], folder, *, first_number: int = 0,
                       prefix: str = "frame_") -> list[Path]:
    """Write each image as ``prefix`` + a 6-digit number + ``.png`` in ``folder``; return the paths."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ImageWriteError(folder, f"cannot make the folder: {exc.strerror or exc}") from exc
    return [save_png(img, folder / f"{prefix}{first_number + i:06d}.png") for i, img in enumerate(images)]


def ffmpeg_path() -> str | None:
    return shutil.which("ffmpeg")


#: Video containers :func:`write_video` knows; GIF needs no ffmpeg.
VIDEO_SUFFIXES = (".mp4", ".mkv", ".mov", ".webm", ".gif")


def write_video(images: Iterable[np.ndarray], path, fps: float) -> Path:
    """Encode (H, W, 3) uint8 images as a video at ``fps``.

    ``.gif`` is written by Pillow; the other containers of :data:`VIDEO_SUFFIXES` go through ffmpeg (H.264 for
    mp4/mkv/mov, VP9 for webm), fed raw frames on a pipe. :class:`VideoError` if ffmpeg is needed and missing.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise UsageError(f"{path}: unknown video type {suffix!r}; use one of {', '.join(VIDEO_SUFFIXES)}")
    if not (fps > 0):
        raise UsageError(f"frame rate must be positive, got {fps}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ImageWriteError(path, f"cannot make its folder: {exc.strerror or exc}") from exc
    if suffix == ".gif":
        from PIL import Image

        frames = [Image.fromarray(np.asarray(img, dtype=np.uint8)) for img in images]
        if not frames:
            raise UsageError("no frames to write")
        try:
            frames[0].save(path, save_all=True, append_images=frames[1:],
                           duration=max(int(round(1000.0 / fps)), 10), loop=0, optimize=False)
        except OSError as exc:
            raise ImageWriteError(path, f"cannot write: {exc.strerror or exc}") from exc
        return path
    exe = ffmpeg_path()
    if exe is None:
        raise VideoError(f"{path}: writing {suffix} needs ffmpeg, which is not installed (Debian: apt-get install "
                         "ffmpeg; tools/setup.sh installs it); write .gif or an image folder instead")
    codec = ["-c:v", "libvpx-vp9", "-b:v", "0", "-crf", "32"] if suffix == ".webm" else \
        ["-c:v", "libx264", "-preset", "veryfast", "-crf", "20"]
    proc = None
    count = 0
    try:
        for img in images:
            img = np.ascontiguousarray(img, dtype=np.uint8)
            if proc is None:
                h, w = img.shape[:2]
                # yuv420p wants even sizes; pad by one pixel rather than fail on odd ones.
                cmd = [exe, "-hide_banner", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24",
                       "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
                       *codec, "-pix_fmt", "yuv420p", str(path)]
                proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
                shape = img.shape
            elif img.shape != shape:
                raise UsageError(f"video frames must all be {shape}, frame {count} is {img.shape}")
            proc.stdin.write(img.tobytes())
            count += 1
        if proc is None:
            raise UsageError("no frames to write")
        proc.stdin.close()
        err = proc.stderr.read().decode(errors="replace").strip()
        if proc.wait() != 0:
            raise VideoError(f"{path}: ffmpeg failed: {err.splitlines()[-1] if err else 'exit ' + str(proc.returncode)}")
    except BrokenPipeError as exc:
        err = proc.stderr.read().decode(errors="replace").strip() if proc else ""
        raise VideoError(f"{path}: ffmpeg stopped reading: {err}") from exc
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
    return path


# --------------------------------------------------------------------------------------------------------------
# The labelled grid (the seed paper's Fig. 3)


@dataclass(frozen=True)
class GridLayout:
    """Pixel sizes of the grid's parts."""

    gap: int = 4
    block_gap: int = 16
    row_label_width: int = 96
    header_height: int = 22
    title_height: int = 28
    font_size: float = 11.0
    background: tuple = (255, 255, 255)
    text_color: str = "#222222"


@dataclass(frozen=True, eq=False)
class GridGeometry:
    """Where things are in a grid image: ``cells[b][r][c]`` = (top, left) of a cell of size ``cell_shape``."""

    shape: tuple[int, int]
    cell_shape: tuple[int, int]
    cells: list = field(default_factory=list)
    group_label_centres: list = field(default_factory=list)
    column_label_centres: list = field(default_factory=list)
    row_label_centres: list = field(default_factory=list)
    title_centre: tuple | None = None


def grid_geometry(n_blocks: int, n_rows: int, n_cols: int, cell_shape: tuple[int, int], *,
                  layout: GridLayout = GridLayout(), title: bool = False, group_labels: bool = True) -> GridGeometry:
    """The layout of :func:`compose_grid` (pure arithmetic, no drawing)."""
    ch, cw = cell_shape
    top = (layout.title_height if title else 0) + (layout.header_height if group_labels else 0) + layout.header_height
    block_w = n_cols * cw + (n_cols - 1) * layout.gap
    width = layout.row_label_width + n_blocks * block_w + (n_blocks - 1) * layout.block_gap + layout.gap
    height = top + n_rows * ch + (n_rows - 1) * layout.gap + layout.gap
    cells, groups, columns = [], [], []
    for b in range(n_blocks):
        left0 = layout.row_label_width + b * (block_w + layout.block_gap)
        cells.append([[(top + r * (ch + layout.gap), left0 + c * (cw + layout.gap)) for c in range(n_cols)]
                      for r in range(n_rows)])
        group_y = (layout.title_height if title else 0) + layout.header_height / 2
        groups.append((group_y, left0 + block_w / 2))
        col_y = top - layout.header_height / 2
        columns.append([(col_y, left0 + c * (cw + layout.gap) + cw / 2) for c in range(n_cols)])
    rows = [(top + r * (ch + layout.gap) + ch / 2, layout.row_label_width / 2) for r in range(n_rows)]
    title_centre = (layout.title_height / 2, width / 2) if title else None
    return GridGeometry(shape=(height, width), cell_shape=(ch, cw), cells=cells, group_label_centres=groups,
                        column_label_centres=columns, row_label_centres=rows, title_centre=title_centre)


def compose_grid(blocks: Sequence[Sequence[Sequence[np.ndarray]]], row_labels: Sequence[str],
                 column_labels: Sequence[str], *, group_labels: Sequence[str] | None = None, title: str | None = None,
                 layout: GridLayout = GridLayout()) -> np.ndarray:
    """One labelled image from ``blocks[b][r][c]``, each an (h, w, 3) uint8 image of the same size.

    Blocks (one per face model, labelled ``group_labels``) sit side by side; inside each, rows are labelled on the
    left with ``row_labels`` (the expressions) and columns on top with ``column_labels`` (the Θ values). Cells are
    pasted unchanged; text never overlaps them. Labels are drawn with matplotlib (Agg).
    """
    n_blocks = len(blocks)
    if n_blocks == 0:
        raise UsageError("a grid needs at least one block")
    n_rows, n_cols = len(blocks[0]), len(blocks[0][0]) if blocks[0] else 0
    if n_rows != len(row_labels) or n_cols != len(column_labels) or n_rows == 0 or n_cols == 0:
        raise UsageError(f"grid of {n_rows} x {n_cols} cells needs as many row and column labels, got "
                         f"{len(row_labels)} and {len(column_labels)}")
    if group_labels is not None and len(group_labels) != n_blocks:
        raise UsageError(f"{n_blocks} blocks need {n_blocks} group labels, got {len(group_labels)}")
    cell_shape = np.asarray(blocks[0][0][0]).shape[:2]
    for b, block in enumerate(blocks):
        if len(block) != n_rows or any(len(row) != n_cols for row in block):
            raise UsageError(f"block {b} is not {n_rows} x {n_cols}")
        for row in block:
            for img in row:
                if np.asarray(img).shape != (*cell_shape, 3):
                    raise UsageError(f"grid cells must all be {cell_shape[0]} x {cell_shape[1]} RGB")
    geo = grid_geometry(n_blocks, n_rows, n_cols, tuple(cell_shape), layout=layout, title=title is not None,
                        group_labels=group_labels is not None)

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    height, width = geo.shape
    dpi = 100.0
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor=np.array(layout.background) / 255.0)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.set_axis_off()
    text = dict(color=layout.text_color, fontsize=layout.font_size, ha="center", va="center")
    if title is not None:
        ax.text(geo.title_centre[1], geo.title_centre[0], title, fontweight="bold",
                **{**text, "fontsize": layout.font_size * 1.2})
    for b in range(n_blocks):
        if group_labels is not None:
            y, x = geo.group_label_centres[b]
            ax.text(x, y, group_labels[b], fontweight="bold", **text)
        for c, (y, x) in enumerate(geo.column_label_centres[b]):
            ax.text(x, y, column_labels[c], **text)
    for r, (y, x) in enumerate(geo.row_label_centres):
        ax.text(x, y, row_labels[r], **text)
    fig.canvas.draw()
    canvas = np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()
    if canvas.shape[:2] != (height, width):  # rounding of the figure size; never expected at dpi 100
        raise StreamerError(f"grid canvas came out {canvas.shape[:2]}, expected {(height, width)}")
    ch, cw = cell_shape
    for b, block in enumerate(blocks):
        for r, row in enumerate(block):
            for c, img in enumerate(row):
                top, left = geo.cells[b][r][c]
                canvas[top:top + ch, left:left + cw] = img
    return canvas


def theta_label(theta: float) -> str:
    return f"Θ = {theta:.1f}"
