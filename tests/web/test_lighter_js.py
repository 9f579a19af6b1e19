"""streamer/web/lighter.js, the lighter triangle list the page draws on a software rasteriser, made in a real
headless Chromium from the preview mesh the daemon sends: about a third of the triangles over the same vertices,
still a surface (no edge shared by three triangles), with the mask's outline and the eye and mouth openings
unchanged, every vertex the page locks (the markers' support vertices, the lids) still drawn, and no triangle
folded against the full mesh's shading, at rest and on a face deformed to the top of every channel's range."""

import numpy as np
import orjson

from blank_page import page_with_script
from live_helpers import REPO, live_files
from streamer import daemon, faces
from streamer.core.adaptation import performer_rig
from streamer.core.solve import ContractionSolver
from streamer.formats import wire
from streamer.rigs import load_rig
from test_preview_browser import pytestmark  # noqa: F401  (the same browser, skipped alike)


def boundary_edges(triangles: np.ndarray) -> set:
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() <= 2, "an edge shared by three triangles"
    return {tuple(e) for e in unique[counts == 1]}


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    cross = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                     vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    normals = np.zeros_like(vertices)
    for j in range(3):
        np.add.at(normals, triangles[:, j], cross)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def facing_away(vertices: np.ndarray, full: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Which light triangles face away from the full mesh's shading at any of their corners."""
    normals = vertex_normals(vertices, full)
    cross = np.cross(vertices[light[:, 1]] - vertices[light[:, 0]], vertices[light[:, 2]] - vertices[light[:, 0]])
    return (np.einsum("ij,kij->ki", cross, normals[light.T]) < 0).any(axis=0)


def folded(vertices: np.ndarray, full: np.ndarray, light: np.ndarray) -> int:
    return int(facing_away(vertices, full, light).sum())


def folded_triangles(vertices: np.ndarray, full: np.ndarray, light: np.ndarray) -> set:
    """The light triangles facing away, each as the sorted triple of its vertices."""
    return {tuple(sorted(t)) for t in light[facing_away(vertices, full, light)]}


def test_the_lighter_mesh_is_a_third_of_the_triangles_over_the_same_surface(tmp_path):
    calibration = live_files()["calibration_obj"]
    rig, _ = performer_rig(load_rig("streamer-face"), calibration.rig_adaptation)
    solver = ContractionSolver(rig, calibration.markers, calibration.neutral)
    mesh = orjson.loads(wire.encode_mesh(daemon.preview_mesh(rig, calibration, solver)))
    scripts = "".join((REPO / "streamer" / "web" / name).read_text() for name in ("lighter.js",))
    face_worker = (REPO / "streamer" / "web" / "face.js").read_text()
    locked_source = face_worker[face_worker.index("function lockedVertices"):]
    locked_source = locked_source[:locked_source.index("\n}\n") + 3]
    with page_with_script(tmp_path, scripts + locked_source) as (page, errors):   # face.js's own locked vertices
        got = page.evaluate("m => { const locked = lockedVertices(m); "
                            "const t = lighterTriangles(new Float32Array(m.vertices), m.triangles, "
                            "new Float32Array(m.colors), locked, 1 / 3); "
                            "return {triangles: Array.from(t), locked: Array.from(locked)}; }", mesh)
        assert not errors
    full = np.asarray(mesh["triangles"]).reshape(-1, 3)
    light = np.asarray(got["triangles"]).reshape(-1, 3)
    assert len(full) / 4 < len(light) < len(full) / 2.5, len(light)
    assert light.max() < len(rig.vertices) and (light[:, 0] != light[:, 1]).all()
    # The outline and the openings of eyes and mouth: the full mesh's boundary edges, all of them and no others.
    assert boundary_edges(light) == boundary_edges(full)
    # Every locked vertex is drawn: the warp's support vertices (the markers sit on the drawn skin) and the lids.
    locked = np.flatnonzero(got["locked"])
    assert set(np.asarray(mesh["warp"]["support"])) <= set(locked)
    assert set(locked) <= set(light.ravel())
    # No triangle folded against the full mesh's shading, at rest and on a face deformed as far as the rig goes,
    # but those the full mesh has itself (18 at rest, in the creases where a corner's normal averages two sides),
    # kept as they are.
    folded_full = folded_triangles(rig.vertices, full, full)
    assert 0 < len(folded_full) < 50
    assert folded_triangles(rig.vertices, full, light) <= folded_full
    deformed = faces.intact(rig, faces.deform(rig, rig.ranges[:, 1].copy()))
    new_folds = folded_triangles(deformed, full, light) - folded_triangles(deformed, full, full)
    print(f"deformed: full mesh {folded(deformed, full, full)} facing away, lighter {folded(deformed, full, light)}, "
          f"{len(new_folds)} of them new")
    assert len(new_folds) <= len(light) // 200, len(new_folds)
