"""Offscreen rendering in a real GL context (OSMesa unless the environment names another platform)."""

import os

# PyOpenGL fixes its platform when first imported: choose before anything imports pyrender.
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import math
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from streamer import render
from streamer.errors import UsageError

REPO = Path(__file__).resolve().parents[1]
WATERS = REPO / "tests" / "data" / "waters-simpleface"

SIZE = 120
BACKGROUND = (1.0, 1.0, 1.0)


@pytest.fixture(scope="module")
def renderer():
    with render.FaceRenderer(SIZE, SIZE, style=render.RenderStyle(background=BACKGROUND)) as r:
        yield r


@pytest.fixture(scope="module")
def waters():
    """(rest vertices, triangles, happiness vertices) of Waters' face: the OBJ, and the reference npz's smile."""
    mesh = trimesh.load(WATERS / "waters_face_full_mirrored.obj", process=False)
    ref = np.load(WATERS / "expressions-reference.npz")
    happy = ref["deformed_vertices"][list(ref["expressions"]).index("Happiness")]
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), happy


def foreground(img, background=BACKGROUND):
    """Pixels that differ from the background colour."""
    bg = np.round(np.array(background) * 255).astype(int)
    return np.abs(img.astype(int) - bg).max(axis=2) > 8


def bbox(mask):
    rows, cols = np.nonzero(mask)
    return rows.min(), rows.max(), cols.min(), cols.max()


# ----------------------------------------------------------------------------------------------------------------
# Platform


def test_platform_named_in_environment_is_used_as_it_is():
    assert render.select_platform() == os.environ["PYOPENGL_PLATFORM"]


def test_platform_not_offscreen_is_refused(monkeypatch):
    monkeypatch.setenv("PYOPENGL_PLATFORM", "glx")
    with pytest.raises(render.RenderUnavailableError, match="glx"):
        render.select_platform()
    with pytest.raises(UsageError):
        render.probe_platform("glx")


def _choose_in_child(env_extra, preferred):
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    env.update(env_extra)
    code = ("import sys; from streamer.render import select_platform, RenderUnavailableError\n"
            f"try: print(select_platform({preferred!r}))\n"
            "except RenderUnavailableError as e: print('ERROR', e)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         cwd=REPO)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_falls_back_to_osmesa_when_egl_does_not_work():
    # pyrender's EGL platform refuses a device index that does not exist: a real EGL failure, in a fresh process.
    assert _choose_in_child({"EGL_DEVICE_ID": "99"}, ("egl", "osmesa")) == "osmesa"


def test_clear_error_when_no_platform_works():
    out = _choose_in_child({"EGL_DEVICE_ID": "99"}, ("egl",))
    assert out.startswith("ERROR no offscreen GL platform works")
    assert "egl: ValueError: Invalid device ID (99)" in out
    assert "libosmesa6" in out  # says what to install


# ----------------------------------------------------------------------------------------------------------------
# Camera


def test_camera_axes_for_front_and_three_quarter():
    front = render.view_basis(render.FRONT)
    assert np.allclose(front, np.eye(3))  # right = +x, up = +y, toward the camera = +z (the face's forward)
    tq = render.view_basis(render.THREE_QUARTER)
    back = tq[2]
    # 35 degrees toward the subject's left (+x), 10 degrees up.
    assert math.isclose(math.degrees(math.asin(back[1])), 10.0, abs_tol=1e-9)
    assert math.isclose(math.degrees(math.atan2(back[0], back[2])), 35.0, abs_tol=1e-9)
    assert np.allclose(tq @ tq.T, np.eye(3))


def test_projection_agrees_with_gl(renderer):
    # A small sphere rendered by GL lands where Camera.project says its centre goes.
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    plane = trimesh.creation.box(extents=(4.0, 3.0, 0.1))
    centre = np.array([0.9, -0.6, 0.3])
    camera = render.frame_camera(plane.vertices, render.THREE_QUARTER, renderer.aspect)
    img = renderer.render(plane.vertices, plane.faces,
                          markers=[render.MarkerLayer(centre[None], color=(1.0, 0.0, 0.0), radius=0.05)],
                          camera=camera)
    red = (img[:, :, 0].astype(int) - img[:, :, 1:].max(axis=2)) > 60
    assert 5 < red.sum() < 200
    rows, cols = np.nonzero(red)
    expected = camera.project(centre[None], SIZE, SIZE)[0]
    assert abs(cols.mean() + 0.5 - expected[0]) < 1.0
    assert abs(rows.mean() + 0.5 - expected[1]) < 1.0


@pytest.mark.parametrize("extents, limiting", [((1.0, 3.0, 0.5), "rows"), ((3.0, 1.0, 0.5), "cols")])
def test_framing_leaves_the_margin_in_the_tighter_direction(renderer, extents, limiting):
    box = trimesh.creation.box(extents=extents)
    margin = 0.1
    camera = render.frame_camera(box.vertices, render.FRONT, renderer.aspect, margin=margin)
    top, bottom, left, right = bbox(foreground(renderer.render(box.vertices, box.faces, camera=camera)))
    gap = margin * SIZE
    lo, hi = (top, bottom) if limiting == "rows" else (left, right)
    # The box's near face is the widest thing seen; it touches the margin on both sides (front view, centred).
    assert abs(lo - gap) <= 1.5 and abs((SIZE - 1 - hi) - gap) <= 1.5
    other_lo, other_hi = (left, right) if limiting == "rows" else (top, bottom)
    assert other_lo > gap + 10 and SIZE - 1 - other_hi > gap + 10
    assert abs((other_lo + other_hi) / 2 - (SIZE - 1) / 2) <= 1.0


def test_framing_refuses_nothing_to_frame():
    with pytest.raises(UsageError):
        render.frame_camera(np.full((3, 3), np.nan))


# ----------------------------------------------------------------------------------------------------------------
# Faces


def test_face_renders_shaded_and_fills_the_frame(renderer, waters):
    rest, tris, _ = waters
    img = renderer.render(rest, tris)
    face = foreground(img)
    assert 0.2 < face.mean() < 0.8
    top, bottom, left, right = bbox(face)
    # Waters' face is taller than wide: it spans the height, minus the default margin at each end.
    assert abs(top - 0.06 * SIZE) <= 1.5 and abs(SIZE - 1 - bottom - 0.06 * SIZE) <= 1.5
    assert abs((left + right) / 2 - (SIZE - 1) / 2) <= 2
    # Lit, not flat: the skin has a real spread of brightness.
    lum = img[face].mean(axis=1)
    assert np.percentile(lum, 95) - np.percentile(lum, 5) > 30


def test_rendering_is_deterministic_and_works_from_any_thread(renderer, waters):
    rest, tris, _ = waters
    here = renderer.render(rest, tris)
    results = {}

    def worker(i):
        results[i] = renderer.render(rest, tris)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for img in results.values():
        assert np.array_equal(img, here)


def test_frames_reuse_their_shader_programs(renderer, waters):
    # pyrender under OSMesa recompiled (and kept) every program on every frame until FaceRenderer keyed them
    # without the context: a sequence must not grow the GL state.
    rest, tris, happy = waters
    markers = [render.MarkerLayer(rest[:5])]
    renderer.render(rest, tris, markers=markers)
    first = renderer.program_count()
    for vertices in (happy, rest, happy):
        renderer.render(vertices, tris, markers=markers)
    assert renderer.program_count() == first


def test_winding_does_not_change_the_picture(renderer, waters):
    # Waters' mesh winds clockwise seen from the front; wound either way it must be lit from the front.
    rest, tris, _ = waters
    assert np.array_equal(renderer.render(rest, tris), renderer.render(rest, tris[:, ::-1]))
    assert float(np.dot(np.cross(*(rest[tris[:, 1:]] - rest[tris[:, :1]]).transpose(1, 0, 2)).sum(0),
                        [0, 0, 1])) < 0  # the data really is wound the other way


def test_smile_changes_the_picture_where_the_face_moved(renderer, waters):
    # Happiness moves the mouth corners and cheeks most (up to 0.78 face units); about half the vertices stay.
    rest, tris, happy = waters
    camera = render.frame_camera(np.concatenate([rest, happy]), render.FRONT, renderer.aspect)
    before = renderer.render(rest, tris, camera=camera)
    after = renderer.render(happy, tris, camera=camera)
    changed = np.abs(before.astype(int) - after.astype(int)).max(axis=2) > 4
    assert changed.sum() > 0.02 * foreground(before).sum()
    shift = np.linalg.norm(happy - rest, axis=1)
    mouth = (shift > 0.5 * shift.max()) & (rest[:, 1] < 0)  # the lower face (y runs -8.7 .. 7.5)
    still = shift < 0.02 * shift.max()
    assert mouth.sum() >= 10 and still.sum() >= 100

    def changed_at(points):
        px = np.floor(camera.project(points, SIZE, SIZE)).astype(int)
        return changed[px[:, 1], px[:, 0]].mean()

    assert changed_at(rest[mouth]) > 0.4
    assert changed_at(rest[still]) < 0.05


def test_marker_layers_in_two_colours_and_missing_markers(renderer, waters):
    rest, tris, happy = waters
    pick = np.arange(0, len(rest), 25)
    exaggerated = happy[pick] + np.array([0.0, 0.0, 0.3])  # in front of the skin so both are seen
    exaggerated[0] = np.nan  # a missing marker is not drawn
    img = renderer.render(rest, tris, markers=[
        render.MarkerLayer(rest[pick], render.ORIGINAL_MARKER_COLOR),
        render.MarkerLayer(exaggerated, render.EXAGGERATED_MARKER_COLOR)])
    r, g, b = (img[:, :, i].astype(int) for i in range(3))
    blue = (b - r > 60) & (b - g > 30)
    orange = (r - b > 100) & (r - g > 60)
    assert blue.sum() > 10 and orange.sum() > 10
    plain = renderer.render(rest, tris)
    r, g, b = (plain[:, :, i].astype(int) for i in range(3))
    assert ((b - r > 60) & (b - g > 30)).sum() == 0  # skin is never taken for a marker
    assert ((r - b > 100) & (r - g > 60)).sum() < orange.sum() / 4


def test_flat_shading(waters):
    rest, tris, _ = waters
    with render.FaceRenderer(SIZE, SIZE, style=render.RenderStyle(smooth=False)) as flat:
        faceted = flat.render(rest, tris)
    with render.FaceRenderer(SIZE, SIZE) as smooth:
        rounded = smooth.render(rest, tris)
    assert np.array_equal(foreground(faceted), foreground(rounded))  # same silhouette
    assert np.abs(faceted.astype(int) - rounded.astype(int)).max() > 20  # different shading inside it


def test_bad_meshes_are_refused(renderer):
    tri = np.array([[0, 1, 2]])
    with pytest.raises(UsageError):
        renderer.render(np.zeros((3, 2)), tri)
    with pytest.raises(UsageError):
        renderer.render(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), tri)
    with pytest.raises(UsageError):
        renderer.render(np.eye(3), np.array([[0, 1, 3]]))
    with pytest.raises(UsageError):
        render.MarkerLayer(np.zeros((2, 3)), color=(255, 0, 0))


def test_closed_renderer_refuses_work():
    r = render.FaceRenderer(16, 16)
    r.close()
    r.close()  # twice is fine
    with pytest.raises(UsageError):
        r.render(np.eye(3), np.array([[0, 1, 2]]))


# ----------------------------------------------------------------------------------------------------------------
# Files


def _frames(n, size=(32, 48)):
    out = []
    for i in range(n):
        img = np.zeros((*size, 3), np.uint8)
        img[:, :, 0] = 40 * i
        img[4:12, 6 + 3 * i:14 + 3 * i] = 255
        out.append(img)
    return out


def test_png_and_image_folder_round_trip(tmp_path):
    frames = _frames(3)
    paths = render.write_image_folder(frames, tmp_path / "seq", first_number=10)
    assert [p.name for p in paths] == ["frame_000010.png", "frame_000011.png", "frame_000012.png"]
    for p, img in zip(paths, frames):
        assert np.array_equal(np.asarray(Image.open(p).convert("RGB")), img)


def test_gif_has_every_frame(tmp_path):
    frames = _frames(4)
    path = render.write_video(frames, tmp_path / "clip.gif", fps=10)
    with Image.open(path) as gif:
        assert gif.n_frames == 4
        assert gif.info["duration"] == 100


@pytest.mark.skipif(shutil.which("ffmpeg") is None or shutil.which("ffprobe") is None,
                    reason="ffmpeg/ffprobe not installed (tools/setup.sh installs Debian's ffmpeg)")
def test_mp4_through_ffmpeg(tmp_path):
    frames = _frames(5, size=(33, 47))  # odd sizes are padded to even
    path = render.write_video(frames, tmp_path / "clip.mp4", fps=25)
    probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
                            "stream=nb_read_frames,width,height,r_frame_rate", "-of", "csv=p=0", str(path)],
                           capture_output=True, text=True, check=True)
    width, height, rate, count = probe.stdout.strip().split(",")
    assert (int(width), int(height), rate, int(count)) == (48, 34, "25/1", 5)


def test_unwritable_output_names_the_path(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(render.ImageWriteError, match="file/x.png: cannot write"):
        render.save_png(_frames(1)[0], blocker / "x.png")
    with pytest.raises(render.ImageWriteError, match="cannot make the folder"):
        render.write_image_folder(_frames(1), blocker / "seq")


def test_video_without_ffmpeg_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no ffmpeg anywhere on it
    with pytest.raises(render.VideoError, match="needs ffmpeg"):
        render.write_video(_frames(2), tmp_path / "clip.mp4", fps=25)
    with pytest.raises(UsageError, match="unknown video type"):
        render.write_video(_frames(2), tmp_path / "clip.avi", fps=25)


# ----------------------------------------------------------------------------------------------------------------
# Grid


def test_grid_pastes_cells_unchanged_under_their_labels():
    cell = (30, 20)
    rng = np.random.default_rng(0)
    blocks = [[[rng.integers(0, 256, (*cell, 3), dtype=np.uint8) for _ in range(3)] for _ in range(2)]
              for _ in range(2)]
    rows, cols = ["Surprise", "Anger"], [render.theta_label(t) for t in (1.0, 1.2, 1.5)]
    img = render.compose_grid(blocks, rows, cols, group_labels=["rig A", "rig B"], title="Fig. 3")
    layout = render.GridLayout()
    # Sizes by construction: label column, 2 blocks of 3 cells with gaps, a gap between blocks, and a right gap.
    width = layout.row_label_width + 2 * (3 * 20 + 2 * layout.gap) + layout.block_gap + layout.gap
    height = layout.title_height + 2 * layout.header_height + 2 * 30 + layout.gap + layout.gap
    assert img.shape == (height, width, 3)
    geo = render.grid_geometry(2, 2, 3, cell, title=True)
    for b in range(2):
        for r in range(2):
            for c in range(3):
                top, left = geo.cells[b][r][c]
                assert np.array_equal(img[top:top + 30, left:left + 20], blocks[b][r][c])
    first_top, first_left = geo.cells[0][0][0]
    assert (first_top, first_left) == (layout.title_height + 2 * layout.header_height, layout.row_label_width)
    dark = img.max(axis=2) < 128
    # Text where the labels go: the title, group labels and column labels above the cells, row labels left.
    assert dark[:layout.title_height].any()
    assert dark[layout.title_height:layout.title_height + layout.header_height].any()
    assert dark[first_top - layout.header_height:first_top, first_left:first_left + 20].any()
    for r in range(2):
        top = geo.cells[0][r][0][0]
        assert dark[top:top + 30, :layout.row_label_width].any()


def test_grid_checks_its_shape():
    cell = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(UsageError):
        render.compose_grid([[[cell, cell]]], ["a"], ["x"])
    with pytest.raises(UsageError):
        render.compose_grid([[[cell]]], ["a"], ["x"], group_labels=["A", "B"])
    with pytest.raises(UsageError):
        render.compose_grid([[[cell, np.zeros((5, 4, 3), np.uint8)]]], ["a"], ["x", "y"])


# ----------------------------------------------------------------------------------------------------------------
# Openings and colours


def holed_sheet(n=8, hole=(3, 5)):
    """An n x n grid of unit squares in the x-y plane facing +z, without the squares hole[0]..hole[1]-1 in both
    directions: one outer border and one square opening of (hole[1] - hole[0])^2 squares."""
    xs, ys = np.meshgrid(np.arange(n + 1, dtype=float), np.arange(n + 1, dtype=float))
    vertices = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    tris = []
    for j in range(n):
        for i in range(n):
            if hole[0] <= i < hole[1] and hole[0] <= j < hole[1]:
                continue
            a, b, c, d = j * (n + 1) + i, j * (n + 1) + i + 1, (j + 1) * (n + 1) + i + 1, (j + 1) * (n + 1) + i
            tris += [[a, b, c], [a, c, d]]
    return vertices, np.array(tris)


def test_boundary_loops_of_a_sheet_with_a_hole():
    vertices, tris = holed_sheet()
    loops = render.boundary_loops(tris)
    assert sorted(len(loop) for loop in loops) == [8, 32]  # the hole's 2x2 squares: 8 edges; the border: 32
    (opening,) = render.opening_loops(vertices, tris)
    corners = vertices[opening][:, :2]
    assert corners.min() == 3 and corners.max() == 5 and len(opening) == 8
    # Consecutive loop vertices are neighbours on the grid.
    steps = np.abs(np.diff(vertices[np.r_[opening, opening[:1]]][:, :2], axis=0)).sum(axis=1)
    assert np.all(steps == 1)


def test_openings_are_dark_unless_asked_otherwise():
    vertices, tris = holed_sheet()
    centre = np.array([[4.0, 4.0, 0.0]])
    results = {}
    for cavity in (render.RenderStyle().cavity, None):
        with render.FaceRenderer(64, 64, style=render.RenderStyle(cavity=cavity)) as r:
            camera = render.frame_camera(vertices, render.FRONT, 1.0)
            img = r.render(vertices, tris, camera=camera)
        x, y = np.floor(camera.project(centre, 64, 64)[0]).astype(int)
        results[cavity is None] = img[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3).astype(int)
        sx, sy = np.floor(camera.project([[1.5, 1.5, 0.0]], 64, 64)[0]).astype(int)
        skin = img[sy, sx].astype(int)
    assert np.all(results[True] == 255)  # open: the white background shows through
    assert np.all(results[False].sum(axis=1) < 0.5 * skin.sum())  # closed: a pocket much darker than the skin


def test_vertex_colours_paint_the_mesh(renderer):
    vertices, tris = holed_sheet(hole=(0, 0))
    colors = np.tile([0.8, 0.8, 0.8], (len(vertices), 1))
    colors[vertices[:, 0] < 4.0] = [0.9, 0.1, 0.1]
    camera = render.frame_camera(vertices, render.FRONT, renderer.aspect)
    img = renderer.render(vertices, tris, camera=camera, vertex_colors=colors).astype(int)
    left, right = camera.project([[1.0, 4.0, 0.0], [7.0, 4.0, 0.0]], SIZE, SIZE).astype(int)
    assert img[left[1], left[0], 0] - img[left[1], left[0], 1] > 80  # red half
    assert abs(img[right[1], right[0], 0] - img[right[1], right[0], 1]) < 10  # grey half
    with pytest.raises(UsageError):
        renderer.render(vertices, tris, vertex_colors=colors[:-1])
