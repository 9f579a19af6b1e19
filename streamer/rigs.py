"""Face rigs on disk: the project's rig format, the built-in rigs, and Waters' SimpleFace files.

A rig folder (format described in ``rigs/README.md``) holds ``rig.json`` (muscles, jaw, landmarks, marker sets,
expression presets) and ``mesh.npz`` (vertices, triangles, per-vertex jaw weights and the deformable mask).
Built-in rigs ship in the wheel as ``streamer/_rigs/<name>/`` (pyproject's force-include of the top-level
``rigs/``); a source checkout reads them from ``rigs/`` beside the package.

``load_rig(name_or_path)`` accepts a built-in rig's name, a rig folder, a ``rig.json`` path, or a folder of
Waters' SimpleFace files (faceline.dat, index.dat, muscle.dat, expression-macros.dat).
"""

from __future__ import annotations

import importlib.resources
import io
import json
import math
import re
from pathlib import Path

import numpy as np

from streamer.core.muscles import (
    JawRotation,
    JawSlide,
    LinearMuscle,
    Rig,
    SphincterMuscle,
    SurfacePoints,
    TissueRegion,
)
from streamer.errors import RigError, UsageError
from streamer.formats._files import load_bounded_npz

#: The project's own rig, used when no rig is named.
DEFAULT_RIG = "streamer-face"
RIG_FORMAT = "streamer-rig"
RIG_VERSION = 1
WATERS_FILES = ("faceline.dat", "index.dat", "muscle.dat", "expression-macros.dat")


def _rig_error(path, problem: str) -> RigError:
    return RigError(f"{path}: {problem}")


# --------------------------------------------------------------------------------------------------- built-ins

def _builtin_roots():
    """Where built-in rigs live: the installed package data first, then a source checkout's ``rigs/``."""
    roots = []
    try:
        packaged = importlib.resources.files("streamer").joinpath("_rigs")
        if packaged.is_dir():
            roots.append(packaged)
    except (ModuleNotFoundError, FileNotFoundError):
        pass
    source = Path(__file__).resolve().parent.parent / "rigs"
    if source.is_dir():
        roots.append(source)
    return roots


def list_rigs() -> list[str]:
    """Names of the built-in rigs."""
    names = set()
    for root in _builtin_roots():
        for entry in root.iterdir():
            if entry.is_dir() and entry.joinpath("rig.json").is_file():
                names.add(entry.name)
    return sorted(names)


def load_rig(name_or_path=None) -> Rig:
    """A rig by built-in name (default :data:`DEFAULT_RIG`), rig folder, ``rig.json`` file or SimpleFace folder."""
    if name_or_path is None or str(name_or_path) == "":
        name_or_path = DEFAULT_RIG
    text = str(name_or_path)
    path = Path(text).expanduser()
    looks_like_path = isinstance(name_or_path, Path) or "/" in text or text.startswith(".") or path.exists()
    if looks_like_path:
        if path.is_file() and path.name == "rig.json":
            return read_rig(path.parent)
        if path.is_dir():
            if (path / "rig.json").is_file():
                return read_rig(path)
            if any((path / f).is_file() for f in WATERS_FILES):
                return read_waters_simpleface(path)
            raise _rig_error(path, "neither a rig folder (rig.json) nor Waters SimpleFace files")
        raise _rig_error(path, "no such rig folder or file")
    for root in _builtin_roots():
        folder = root.joinpath(text)
        if folder.joinpath("rig.json").is_file():
            return read_rig(folder)
    known = ", ".join(list_rigs()) or "none"
    raise UsageError(f"no built-in rig named {text!r} (built-in rigs: {known}; or give a folder)")


# ------------------------------------------------------------------------------------------------ rig format

def _surface_points(entries, where) -> SurfacePoints:
    try:
        names = [e["name"] for e in entries]
        vertices = [e["vertices"] for e in entries]
        weights = [e["weights"] for e in entries]
        regions = [e.get("region", "") for e in entries]
    except (KeyError, TypeError) as exc:
        raise RigError(f"{where}: each point needs name, vertices and weights ({exc!r})") from exc
    try:
        return SurfacePoints(tuple(names), np.array(vertices, dtype=np.int64).reshape(-1, 3),
                             np.array(weights, dtype=np.float64).reshape(-1, 3), tuple(regions))
    except (ValueError, UsageError) as exc:
        raise RigError(f"{where}: {exc}") from exc


def _muscle_from_json(entry, where):
    kind = entry.get("type")
    low, high = entry.get("range", (0.0, 1.0))
    if kind == "linear":
        return LinearMuscle(
            name=entry["name"], head=entry["head"], tail=entry["tail"], fall_start=float(entry["fall_start"]),
            fall_end=float(entry["fall_end"]), zone_deg=float(entry["zone_deg"]),
            clamp=float(entry.get("clamp", 1.0)), low=low, high=high,
            bulge=float(entry.get("bulge", 0.0)), bulge_radius=float(entry.get("bulge_radius", 0.0)),
            outward=entry.get("outward", (0.0, 0.0, 1.0)))
    if kind == "sphincter":
        axes = [math.inf if a is None else float(a) for a in entry["semi_axes"]]
        ring = entry.get("orbital_ring")     # absent: the published sphincter
        extra = {} if ring is None else dict(
            ring_axes=ring["semi_axes"], ring_width=float(ring["width"]), ring_pull=float(ring["pull"]),
            ring_depth=math.inf if ring.get("depth") is None else float(ring["depth"]),
            ring_anchor=float(ring.get("anchor", 0.0)))
        return SphincterMuscle(name=entry["name"], centre=entry["centre"], semi_axes=axes,
                               push=float(entry.get("push", 0.0)), low=low, high=high,
                               core=float(entry.get("core", 0.0)), x_squeeze=float(entry.get("x_squeeze", 1.0)),
                               **extra)
    if kind == "slide":
        return JawSlide(name=entry["name"], direction=entry["direction"], low=low, high=high)
    if kind == "region":
        return TissueRegion(name=entry["name"], centre=entry["centre"], semi_axes=entry["semi_axes"],
                            direction=entry.get("direction", (0.0, 0.0, 0.0)),
                            outward=float(entry.get("outward", 0.0)), source=entry.get("source", (0.0, 0.0, 0.0)),
                            low=low, high=high)
    raise RigError(f"{where}: muscle type must be 'linear', 'sphincter', 'slide' or 'region', got {kind!r}")


def _read_bytes(folder, name: str) -> bytes:
    try:
        return folder.joinpath(name).read_bytes()
    except OSError as exc:
        raise _rig_error(folder.joinpath(name), f"cannot read: {exc.strerror or exc}") from exc


#: A rig's mesh NPZ, uncompressed, at the most (the built-in face is about 1 MB).
MAX_MESH_BYTES = 256 * 2**20


def _read_mesh(folder, mesh_name: str):
    """(vertices (V, 3), triangles (F, 3), jaw_weights (V,), deformable (V,)) from the rig's mesh NPZ, each
    checked for type, shape and finiteness; every problem is a RigError naming the mesh file."""
    where = folder.joinpath(mesh_name)
    data = _read_bytes(folder, mesh_name)
    arrays = load_bounded_npz(data, "rig mesh", lambda problem: _rig_error(where, problem),
                              MAX_MESH_BYTES, MAX_MESH_BYTES)
    for key in ("vertices", "triangles"):
        if key not in arrays:
            raise _rig_error(where, f"not a rig mesh (no {key!r})")
    vertices, triangles = arrays["vertices"], arrays["triangles"]
    if vertices.dtype.kind not in "fiu" or vertices.ndim != 2 or vertices.shape[1:] != (3,):
        raise _rig_error(where, f"'vertices' must be a (V, 3) number array, got {vertices.dtype} {vertices.shape}")
    vertices = vertices.astype(np.float64)
    if not np.isfinite(vertices).all():
        raise _rig_error(where, "'vertices' must be finite")
    n = len(vertices)
    if triangles.dtype.kind not in "iu" or triangles.ndim != 2 or triangles.shape[1:] != (3,):
        raise _rig_error(where, f"'triangles' must be an (F, 3) integer array, got {triangles.dtype} {triangles.shape}")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= n):
        raise _rig_error(where, "a triangle names a vertex that does not exist")
    jaw_weights = arrays.get("jaw_weights", np.zeros(n))
    deformable = arrays.get("deformable", np.ones(n, bool))
    if jaw_weights.dtype.kind not in "fiu" or jaw_weights.shape != (n,) or not np.isfinite(jaw_weights).all():
        raise _rig_error(where, f"'jaw_weights' must be {n} finite numbers, got {jaw_weights.dtype} {jaw_weights.shape}")
    if deformable.dtype.kind not in "biu" or deformable.shape != (n,):
        raise _rig_error(where, f"'deformable' must be {n} flags, got {deformable.dtype} {deformable.shape}")
    return vertices, triangles.astype(np.int64), jaw_weights.astype(np.float64), deformable.astype(bool)


def read_rig(folder) -> Rig:
    """A rig from a folder (a path or an importlib Traversable) holding rig.json and its mesh file."""
    folder = Path(folder) if isinstance(folder, str) else folder
    where = folder.joinpath("rig.json")
    try:
        doc = json.loads(_read_bytes(folder, "rig.json").decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _rig_error(where, f"not valid JSON: {exc}") from exc
    except RecursionError:
        raise _rig_error(where, "not valid JSON: nested too deeply") from None
    if not isinstance(doc, dict) or doc.get("format") != RIG_FORMAT:
        raise _rig_error(where, f"not a {RIG_FORMAT} file (no \"format\": \"{RIG_FORMAT}\")")
    version = doc.get("version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise _rig_error(where, f"\"version\" must be a whole number, got {version!r}")
    if version > RIG_VERSION:
        raise _rig_error(where, f"rig format version {version} is newer than this program's {RIG_VERSION}")
    mesh_name = doc.get("mesh", "mesh.npz")
    if not isinstance(mesh_name, str) or not mesh_name or "/" in mesh_name or "\\" in mesh_name:
        raise _rig_error(where, f"\"mesh\" must name a file in the rig's folder, got {mesh_name!r}")
    vertices, triangles, jaw_weights, deformable = _read_mesh(folder, mesh_name)
    try:
        muscles = tuple(_muscle_from_json(m, f"{where}: muscle {m.get('name', i)}")
                        for i, m in enumerate(doc.get("muscles", [])))
        jaw = None
        if doc.get("jaw"):
            j = doc["jaw"]
            low, high = j.get("range", (0.0, 0.4))
            jaw = JawRotation(name=j.get("name", "jaw"), pivot=j["pivot"], axis=j["axis"], low=low, high=high)
        landmarks = _surface_points(doc.get("landmarks", []), f"{where}: landmarks") if doc.get("landmarks") else None
        marker_sets = {}
        for set_name, entry in doc.get("marker_sets", {}).items():
            points = _surface_points(entry["markers"], f"{where}: marker set {set_name}")
            marker_sets[set_name] = SurfacePoints(points.names, points.vertices, points.weights, points.regions,
                                                  entry.get("description", ""))
        return Rig(
            name=doc.get("name", getattr(folder, "name", "rig")), vertices=vertices, triangles=triangles,
            muscles=muscles, jaw=jaw, jaw_weights=jaw_weights, deformable=deformable, landmarks=landmarks,
            marker_sets=marker_sets, expressions={k: dict(v) for k, v in doc.get("expressions", {}).items()},
            units=doc.get("units", "mm"), description=doc.get("description", ""),
            meta={"source": str(folder), "axes": doc.get("axes", ""), "winding": doc.get("winding", "ccw")})
    except RigError:
        raise
    # What a hostile description makes the builders raise (UsageError is a ValueError: the file is at fault
    # here; AttributeError: an entry that should be an object is not).
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError) as exc:
        raise _rig_error(where, f"malformed rig description: {exc!r}") from exc


def _points_json(points: SurfacePoints) -> list:
    out = []
    for i, name in enumerate(points.names):
        entry = {"name": name, "vertices": [int(v) for v in points.vertices[i]],
                 "weights": [round(float(w), 6) for w in points.weights[i]]}
        if points.regions[i]:
            entry["region"] = points.regions[i]
        out.append(entry)
    return out


def _r(values, digits=4):
    return [round(float(v), digits) for v in values]


def rig_to_json(rig: Rig) -> dict:
    """The rig.json document of ``rig`` (mesh arrays excluded)."""
    muscles = []
    for m in rig.muscles:
        if isinstance(m, LinearMuscle):
            muscles.append({"name": m.name, "type": "linear", "head": _r(m.head), "tail": _r(m.tail),
                            "fall_start": m.fall_start, "fall_end": m.fall_end, "zone_deg": m.zone_deg,
                            "clamp": m.clamp, "range": [m.low, m.high]})
            if m.bulge:   # absent = 0: Waters' muscle
                muscles[-1].update(bulge=m.bulge, bulge_radius=m.bulge_radius, outward=_r(m.outward, 6))
        elif isinstance(m, JawSlide):
            muscles.append({"name": m.name, "type": "slide", "direction": _r(m.direction, 6), "range": [m.low, m.high]})
        elif isinstance(m, TissueRegion):
            muscles.append({"name": m.name, "type": "region", "centre": _r(m.centre), "semi_axes": _r(m.semi_axes),
                            "direction": _r(m.direction, 6), "outward": m.outward, "source": _r(m.source),
                            "range": [m.low, m.high]})
        else:
            axes = [None if not math.isfinite(a) else round(float(a), 4) for a in m.semi_axes]
            muscles.append({"name": m.name, "type": "sphincter", "centre": _r(m.centre), "semi_axes": axes,
                            "push": m.push, "range": [m.low, m.high]})
            if m.core:    # absent = 0: the published squeeze
                muscles[-1]["core"] = m.core
            if m.x_squeeze != 1.0:    # absent = 1: the published squeeze
                muscles[-1]["x_squeeze"] = m.x_squeeze
            if m.ring_pull:   # absent = the published sphincter
                muscles[-1]["orbital_ring"] = {
                    "semi_axes": _r(m.ring_axes), "width": m.ring_width, "pull": m.ring_pull,
                    "depth": m.ring_depth if math.isfinite(m.ring_depth) else None,
                    "anchor": m.ring_anchor}
    doc = {
        "format": RIG_FORMAT, "version": RIG_VERSION, "name": rig.name, "description": rig.description,
        "units": rig.units, "axes": rig.meta.get("axes", "x toward the subject's left, y up, z forward"),
        "winding": rig.meta.get("winding", "ccw"), "mesh": "mesh.npz", "muscles": muscles,
    }
    if rig.jaw is not None:
        doc["jaw"] = {"name": rig.jaw.name, "pivot": _r(rig.jaw.pivot), "axis": _r(rig.jaw.axis, 6),
                      "range": [rig.jaw.low, rig.jaw.high], "units": "rad"}
    if rig.landmarks is not None:
        doc["landmarks"] = _points_json(rig.landmarks)
    doc["marker_sets"] = {name: {"description": pts.description, "markers": _points_json(pts)}
                          for name, pts in rig.marker_sets.items()}
    doc["expressions"] = {name: {c: round(float(v), 4) for c, v in values.items()}
                          for name, values in rig.expressions.items()}
    return doc


_NUMBER_LIST = re.compile(r"\[\s*((?:-?[\d.eE+-]+|null)(?:\s*,\s*(?:-?[\d.eE+-]+|null))*)\s*\]")


def write_rig(rig: Rig, folder) -> Path:
    """Write ``rig`` as ``folder/rig.json`` + ``folder/mesh.npz``; returns the folder. A rig adapted to a
    performer is refused: the file format holds rigs as built (the adaptation lives in the calibration)."""
    if rig.corrections is not None:
        raise UsageError(f"rig {rig.name} is adapted to a performer; write the rig as built (its adaptation lives "
                         "in the performer's calibration)")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=rig.vertices, triangles=rig.triangles.astype(np.int32),
                        jaw_weights=rig.jaw_weights.astype(np.float32), deformable=rig.deformable)
    (folder / "mesh.npz").write_bytes(buf.getvalue())
    text = json.dumps(rig_to_json(rig), indent=1)
    # Keep short lists of numbers on one line: a point per line reads (and diffs) better than a number per line.
    text = _NUMBER_LIST.sub(lambda m: "[" + ", ".join(t.strip() for t in m.group(1).split(",")) + "]", text)
    (folder / "rig.json").write_text(text + "\n", encoding="utf-8")
    return folder


# ----------------------------------------------------------------------------------------- Waters SimpleFace

def _tokens(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="latin-1").split()
    except OSError as exc:
        raise _rig_error(path, f"cannot read: {exc.strerror or exc}") from exc


def _count(tokens, path) -> int:
    try:
        n = int(tokens[0])
    except (IndexError, ValueError) as exc:
        raise _rig_error(path, "does not start with a count") from exc
    if n < 0:
        raise _rig_error(path, f"negative count {n}")
    return n


def _read_faceline(path: Path) -> np.ndarray:
    tokens = _tokens(path)
    n = _count(tokens, path)
    if len(tokens) < 1 + 3 * n:
        raise _rig_error(path, f"announces {n} vertices but holds {(len(tokens) - 1) // 3}")
    try:
        return np.array(tokens[1:1 + 3 * n], dtype=np.float64).reshape(n, 3)
    except ValueError as exc:
        raise _rig_error(path, f"a vertex coordinate is not a number ({exc})") from exc


def _read_index(path: Path, n_vertices: int) -> np.ndarray:
    tokens = _tokens(path)
    n = _count(tokens, path)
    if len(tokens) < 1 + 4 * n:
        raise _rig_error(path, f"announces {n} polygons but holds {(len(tokens) - 1) // 4}")
    try:
        rows = np.array(tokens[1:1 + 4 * n], dtype=np.int64).reshape(n, 4)
    except ValueError as exc:
        raise _rig_error(path, f"an index is not an integer ({exc})") from exc
    triangles = []
    for row in rows:
        if row[0] == 1000:  # the book's marker for a triangle
            triangles.append(row[1:4])
        else:  # a quad, split along its first diagonal
            triangles.append(row[[0, 1, 2]])
            triangles.append(row[[0, 2, 3]])
    tris = np.array(triangles, dtype=np.int64) - 1
    if tris.min() < 0 or tris.max() >= n_vertices:
        raise _rig_error(path, f"an index lies outside 1..{n_vertices}")
    return tris


def _read_muscles(path: Path):
    tokens = _tokens(path)
    n = _count(tokens, path)
    if len(tokens) < 1 + 11 * n:
        raise _rig_error(path, f"announces {n} muscles but holds {(len(tokens) - 1) // 11}")
    out = []
    for i in range(n):
        chunk = tokens[1 + 11 * i: 12 + 11 * i]
        try:
            values = [float(t) for t in chunk[1:]]
        except ValueError as exc:
            raise _rig_error(path, f"muscle {i + 1} ({chunk[0]}): a parameter is not a number") from exc
        out.append((chunk[0], values))
    return out


def _read_macros(path: Path, muscle_names):
    tokens = _tokens(path)
    n = _count(tokens, path)
    per = 1 + 2 * len(muscle_names)
    if len(tokens) < 1 + per * n:
        raise _rig_error(path, f"announces {n} expressions of {len(muscle_names)} muscles but is shorter")
    macros = {}
    for i in range(n):
        chunk = tokens[1 + per * i: 1 + per * (i + 1)]
        names, values = chunk[1::2], chunk[2::2]
        if list(names) != list(muscle_names):
            raise _rig_error(path, f"expression {chunk[0]}: muscles are not those of muscle.dat in its order")
        try:
            macros[chunk[0]] = {m: float(v) for m, v in zip(names, values)}
        except ValueError as exc:
            raise _rig_error(path, f"expression {chunk[0]}: a value is not a number") from exc
    return macros


def read_waters_simpleface(folder) -> Rig:
    """The book's face as a rig, from a folder of Waters' SimpleFace files (read in place).

    The half face (x <= 0) is mirrored as the book's code does: vertices on x = 0 are shared (welded), the others
    are appended mirrored in file order, and each triangle (a, b, c) is mirrored as (b', a', c'). Muscles keep
    file order, which is the order the book applies them in; each channel's range is [0, max(clampv, largest
    value the book's macros use)] because the book's code ignores clampv and its macros exceed it. No jaw, no
    sphincters. Units are the book's face units; the mesh winds clockwise seen from the front.
    """
    folder = Path(folder)
    missing = [f for f in WATERS_FILES if not (folder / f).is_file()]
    if missing:
        raise _rig_error(folder, f"missing SimpleFace files: {', '.join(missing)}")
    half = _read_faceline(folder / "faceline.dat")
    half_tris = _read_index(folder / "index.dat", len(half))
    on_plane = np.abs(half[:, 0]) < 1e-9
    mirror_index = np.arange(len(half))
    off_plane = np.flatnonzero(~on_plane)
    mirror_index[off_plane] = len(half) + np.arange(len(off_plane))
    vertices = np.vstack([half, half[off_plane] * np.array([-1.0, 1.0, 1.0])])
    mirrored = mirror_index[half_tris][:, [1, 0, 2]]
    triangles = np.vstack([half_tris, mirrored])

    raw = _read_muscles(folder / "muscle.dat")
    names = [name for name, _ in raw]
    macros = _read_macros(folder / "expression-macros.dat", names)
    muscles = []
    for name, (hx, hy, hz, tx, ty, tz, fs, fe, zone, clampv) in raw:
        used = max([0.0] + [m[name] for m in macros.values()])
        try:
            muscles.append(LinearMuscle(name=name, head=(hx, hy, hz), tail=(tx, ty, tz), fall_start=fs,
                                        fall_end=fe, zone_deg=zone, clamp=clampv, low=0.0,
                                        high=max(clampv, used)))
        except UsageError as exc:
            raise _rig_error(folder / "muscle.dat", str(exc)) from exc
    return Rig(name="waters-simpleface", vertices=vertices, triangles=triangles, muscles=tuple(muscles),
               expressions=macros, units="face",
               description="Keith Waters' SimpleFace (Parke & Waters, Computer Facial Animation), mirrored",
               meta={"source": str(folder), "winding": "cw", "sequential": True,
                     "axes": "book's axes: y up, z forward, Left_* muscles at x < 0"})
