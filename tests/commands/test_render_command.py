"""`streamer render` end to end, in a real offscreen GL context (OSMesa unless the environment names another)."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")  # before anything imports pyrender

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from streamer import cli, faces, render
from streamer.commands import render as render_cmd
from streamer.errors import ContractionsFileError, UsageError
from streamer.formats.contractions import read_contractions

REPO = Path(__file__).resolve().parents[2]
WATERS = REPO / "tests" / "data" / "waters-simpleface"



@pytest.fixture(scope="module")
def reference():
    return np.load(WATERS / "expressions-reference.npz")


def write_contractions(path, channels, rows, rate=30.0):
    lines = [",".join(["frame", "time", *channels])]
    for i, q in enumerate(rows):
        lines.append(",".join([str(i), f"{i / rate:.6f}", *(repr(float(v)) for v in q)]))  # exact: pictures compared
    path.write_text("\n".join(lines) + "\n")
    return path


def png(path):
    return np.asarray(Image.open(path).convert("RGB"))


def test_contractions_csv_frame_matches_the_independent_reference(tmp_path, reference):
    # The book's Happiness macro as a contractions file; the picture must show the face the independent
    # implementation computed for it (expressions-reference.npz), rendered and framed the same way.
    names = [str(n) for n in reference["muscles"]]
    happy = list(reference["expressions"]).index("Happiness")
    csv_path = write_contractions(tmp_path / "q.csv", names, [np.zeros(18), reference["contractions"][happy]])
    out = tmp_path / "f.png"
    assert cli.main(["render", "--contractions", str(csv_path), "--rig", str(WATERS), "--frame", "1",
                     "--size", "96x112", "-o", str(out)]) == 0
    got = png(out)
    assert got.shape == (112, 96, 3)
    rest, tris, expected_vertices = reference["rest_vertices"], reference["triangles"], reference["deformed_vertices"]
    with render.FaceRenderer(96, 112) as r:
        # The command frames a sequence on all its frames: here rest and happy.
        camera = render.frame_camera(np.concatenate([rest, expected_vertices[happy]]), render.FRONT, 96 / 112)
        expected = r.render(expected_vertices[happy], tris, camera=camera)
        at_rest = r.render(rest, tris, camera=camera)
    def differs(a, b):
        return int((np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 8).sum())

    assert differs(expected, at_rest) > 150  # the smile is visible at this size
    assert differs(got, expected) < differs(expected, at_rest) / 10


def test_frames_to_folder_and_gif(tmp_path, reference):
    names = [str(n) for n in reference["muscles"]]
    ramp = [t * reference["contractions"][0] for t in np.linspace(0, 1, 4)]
    csv_path = write_contractions(tmp_path / "q.csv", names, ramp, rate=20.0)
    folder = tmp_path / "seq"
    assert cli.main(["render", "--contractions", str(csv_path), "--rig", str(WATERS), "--frames", "1:4",
                     "--size", "48x56", "-o", str(folder)]) == 0
    files = sorted(p.name for p in folder.iterdir())
    assert files == ["frame_000001.png", "frame_000002.png", "frame_000003.png"]
    frames = [png(folder / f) for f in files]
    assert not np.array_equal(frames[0], frames[2])
    gif = tmp_path / "seq.gif"
    assert cli.main(["render", "--contractions", str(csv_path), "--rig", str(WATERS), "--frames", "0:4",
                     "--size", "48x56", "-o", str(gif)]) == 0
    with Image.open(gif) as g:
        assert g.n_frames == 4 and g.info["duration"] == 50  # 20 Hz from the file's times


def test_preset_and_two_rigs_side_by_side(tmp_path):
    one, two = tmp_path / "one.png", tmp_path / "two.png"
    assert cli.main(["render", "--rig", str(WATERS), "--preset", "Surprise", "--size", "64x72", "-o", str(one)]) == 0
    assert cli.main(["render", "--rig", str(WATERS), "--rig", str(WATERS), "--preset", "Surprise",
                     "--size", "64x72", "-o", str(two)]) == 0
    single, double = png(one), png(two)
    assert single.shape == (72, 64, 3)
    layout = render.GridLayout(row_label_width=0, title_height=0)
    geo = render.grid_geometry(2, 1, 1, (72, 64), layout=layout)
    assert double.shape[:2] == geo.shape
    for block in geo.cells:
        top, left = block[0][0]
        assert np.array_equal(double[top:top + 72, left:left + 64], single)


def test_contractions_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,time,a\n0,0,zz\n")
    with pytest.raises(ContractionsFileError, match="bad.csv: a value is not a number"):
        read_contractions(bad)
    bad.write_text("f,t,a\n0,0,1\n")
    with pytest.raises(ContractionsFileError, match="header"):
        read_contractions(bad)
    bad.write_text("frame,time,a\n0,0,1\n1,0.1\n")
    with pytest.raises(ContractionsFileError, match="line 3"):
        read_contractions(bad)
    assert cli.main(["render", "--contractions", str(bad), "--rig", str(WATERS), "-o",
                     str(tmp_path / "x.png")]) == 1


def test_usage_errors(tmp_path, capsys):
    out = str(tmp_path / "x.png")
    assert cli.main(["render", "--rig", str(WATERS), "-o", out]) == 2  # no source
    assert "nothing to render" in capsys.readouterr().err
    assert cli.main(["render", "--rig", str(WATERS), "--preset", "Smirk", "-o", out]) == 2
    assert "no expression preset 'Smirk'" in capsys.readouterr().err
    assert cli.main(["render", "--rig", str(WATERS), "--preset", "rest", "-o", str(tmp_path / "x.jpg")]) == 2
    with pytest.raises(SystemExit):  # argparse refuses an empty span
        cli.main(["render", "--rig", str(WATERS), "--preset", "rest", "--frames", "5:5", "-o", str(tmp_path)])
    with pytest.raises(UsageError):
        render_cmd.parse_size("12", (1, 1))


# ----------------------------------------------------------------------------------------------------------------
# Takes: exaggerated with the live pipeline, solved on the project's rig

ANIMFACE = REPO / "tests" / "data" / "animface"


@pytest.fixture(scope="module")
def short_take(tmp_path_factory):
    """The first 4 s of the Cheeks take (a smile at about frame 110) and a calibration made on it, as files."""
    from streamer.core.calibration import calibrate
    from streamer.formats.calibration import save_calibration
    from streamer.formats.takes import read_take, write_take

    folder = tmp_path_factory.mktemp("take")
    take = read_take(ANIMFACE / "CheeksMoCap.c3d").slice(0, 240)
    write_take(take, folder / "cheeks.npz")
    calibration = calibrate(take, components=6, max_iter=150)
    save_calibration(calibration, folder / "cheeks-calib.npz")
    return folder / "cheeks.npz", folder / "cheeks-calib.npz", take, calibration


def test_take_frame_shows_the_contractions_the_pipeline_solves(tmp_path, short_take, capsys):
    # The picture of frame 110 at Θ 1.5 is the rig deformed by the contractions that the live pipeline and the solve
    # give for it, run here directly, written as a contractions file and rendered through that source.
    from streamer.core.pipeline import exaggerate_take
    from streamer.core.solve import ContractionSolver
    from streamer.rigs import load_rig

    take_path, calib_path, take, calibration = short_take
    rig = load_rig()
    results = []
    exaggerate_take(take, calibration, 1.5, solver=ContractionSolver(rig, calibration.markers, calibration.neutral),
                    results=results)
    q = np.array([r.contractions for r in results])
    csv_path = write_contractions(tmp_path / "q.csv", rig.channels, q[110:111])
    via_take, via_csv = tmp_path / "take.png", tmp_path / "csv.png"
    assert cli.main(["render", str(take_path), "-c", str(calib_path), "--drive", "muscles", "--rate", "1.5",
                     "--frame", "110", "--size", "80x96", "-o", str(via_take)]) == 0
    report = capsys.readouterr().out.strip().splitlines()[-1]
    assert '"frames": [110, 111]' in report and '"method": "selective"' in report
    assert cli.main(["render", "--contractions", str(csv_path), "--frame", "0", "--size", "80x96",
                     "-o", str(via_csv)]) == 0
    assert np.array_equal(png(via_take), png(via_csv))


def test_take_frame_with_intact_shows_the_limited_contractions(tmp_path, short_take, capsys):
    # At Θ 2 some frames of the smile tear the face as solved; --intact draws the contractions IntactSolver gives
    # for the frame (the same picture as those contractions rendered from a file), not the torn ones held back.
    from streamer.core.intact import IntactSolver
    from streamer.core.pipeline import exaggerate_take
    from streamer.core.solve import ContractionSolver
    from streamer.rigs import load_rig

    take_path, calib_path, take, calibration = short_take
    rig = load_rig()
    solved = {}
    for side in ("plain", "intact"):
        solver = ContractionSolver(rig, calibration.markers, calibration.neutral)
        if side == "intact":
            solver = IntactSolver(solver, faces.intact_limiter(rig))
        results = []
        exaggerate_take(take, calibration, 2.0, solver=solver, results=results)
        solved[side] = np.array([r.contractions for r in results])
    differs = np.flatnonzero(np.abs(solved["plain"] - solved["intact"]).max(axis=1) > 0.05)
    assert len(differs), "no frame of the excerpt is limited at Θ 2"
    frame = int(differs[0])
    via_take = tmp_path / "take.png"
    assert cli.main(["render", str(take_path), "-c", str(calib_path), "--drive", "muscles", "--rate", "2",
                     "--intact", "--frame", str(frame), "--size", "80x96", "-o", str(via_take)]) == 0
    assert '"intact": true' in capsys.readouterr().out.strip().splitlines()[-1]
    pictures = {}
    for side in ("plain", "intact"):
        csv_path = write_contractions(tmp_path / f"{side}.csv", rig.channels, solved[side][frame:frame + 1])
        pictures[side] = tmp_path / f"{side}.png"
        assert cli.main(["render", "--contractions", str(csv_path), "--frame", "0", "--size", "80x96",
                         "-o", str(pictures[side])]) == 0
    assert np.array_equal(png(via_take), png(pictures["intact"]))
    assert not np.array_equal(png(via_take), png(pictures["plain"]))
    # The marker view draws no contractions: --intact there would change nothing, so it is refused.
    assert cli.main(["render", str(take_path), "-c", str(calib_path), "--drive", "markers", "--intact",
                     "--frame", str(frame), "--size", "80x96", "-o", str(tmp_path / "m.png")]) == 2
    assert "--drive muscles" in capsys.readouterr().err


def test_take_grid_layout_and_rates(tmp_path, short_take, capsys):
    take_path, calib_path, _, _ = short_take
    out = tmp_path / "grid.png"
    assert cli.main(["render", str(take_path), "-c", str(calib_path), "--grid", "--rates", "1.0,1.0,1.5",
                     "--expression-frames", "happiness=110,surprise=5", "--rig", "streamer-face", "--rig",
                     str(WATERS), "--size", "48x56", "-o", str(out)]) == 0
    report = capsys.readouterr().out.strip().splitlines()[-1]
    assert '"carried_by_channel_name": ["waters-simpleface"]' in report
    img = png(out)
    geo = render.grid_geometry(2, 2, 3, (56, 48), title=True)
    assert img.shape[:2] == geo.shape

    def cell(b, r, c):
        top, left = geo.cells[b][r][c]
        return img[top:top + 56, left:left + 48].astype(int)

    # Rows in the order of the six expressions: surprise (frame 5, near rest) first, then happiness (frame 110).
    for b in range(2):
        assert np.array_equal(cell(b, 1, 0), cell(b, 1, 1))  # the same rate twice: the same picture
        assert np.abs(cell(b, 1, 2) - cell(b, 1, 0)).max() > 40  # Θ 1.5 exaggerates the smile
        assert np.abs(cell(b, 1, 0) - cell(b, 0, 0)).max() > 40  # the smile is not the rest face


def test_take_markers_in_two_colours(tmp_path, short_take):
    take_path, calib_path, _, _ = short_take
    out = tmp_path / "m.png"
    assert cli.main(["render", str(take_path), "-c", str(calib_path), "--frame", "110", "--markers",
                     "--size", "120x140", "-o", str(out)]) == 0
    r, g, b = (png(out)[:, :, i].astype(int) for i in range(3))
    assert ((b - r > 60) & (b - g > 30)).sum() > 20  # original markers, blue
    assert ((r - b > 100) & (r - g > 60)).sum() > 20  # exaggerated, orange (they moved off the blue ones)


def test_take_needs_a_rig_with_its_markers(tmp_path, short_take, capsys):
    take_path, calib_path, _, _ = short_take
    assert cli.main(["render", str(take_path), "-c", str(calib_path), "--rig", str(WATERS), "--frame", "0",
                     "-o", str(tmp_path / "x.png")]) == 2
    assert "has no marker set for this take's markers" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------------------------
# The built-in synthetic performance


def test_synth_grid_rows_are_the_expressions_at_their_peaks(tmp_path, capsys):
    import json

    from streamer.core.synth import SynthConfig, synthesize
    from streamer.rigs import load_rig

    out = tmp_path / "synth.png"
    assert cli.main(["render", "--synth", "--seconds", "9", "--seed", "3", "--grid", "--rates", "1.0,1.5",
                     "--size", "40x48", "-o", str(out)]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    truth = synthesize(load_rig(), SynthConfig(seconds=9, seed=3))
    played = [name for name, _, _ in truth.segments if name != "neutral"]
    rows = list(report["expression_frames"])
    assert rows and rows == [e for e in faces.EXPRESSIONS if e in played]
    span = np.ptp(truth.ranges, axis=1)
    strength = np.linalg.norm((truth.contractions - truth.ranges[:, 0]) / span, axis=1)
    for name, frame in report["expression_frames"].items():
        first, end = next((a, b) for n, a, b in truth.segments if n == name)
        assert first <= frame < end and strength[frame] >= 0.99 * strength[first:end].max()
    img = png(out)
    geo = render.grid_geometry(1, len(rows), 2, (48, 40), title=True)
    assert img.shape[:2] == geo.shape
    for r in range(len(rows)):
        (t0, l0), (t1, l1) = geo.cells[0][r]
        assert np.abs(img[t0:t0 + 48, l0:l0 + 40].astype(int) - img[t1:t1 + 48, l1:l1 + 40]).max() > 30


def test_take_with_synth_truth_uses_the_truth_peaks(tmp_path, capsys):
    import json

    take, truth = tmp_path / "take.c3d", tmp_path / "truth.npz"
    assert cli.main(["synth", "--seconds", "9", "--seed", "3", "-o", str(take), "--truth", str(truth)]) == 0
    capsys.readouterr()
    assert cli.main(["render", str(take), "--truth", str(truth), "--grid", "--rates", "1.0", "--size", "32x40",
                     "-o", str(tmp_path / "g.png")]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    with np.load(truth) as t:
        segments = {}
        for n, (a, b) in zip(t["segment_names"], t["segment_frames"]):
            segments.setdefault(str(n), (int(a), int(b)))  # an expression's first appearance
        span = np.ptp(t["ranges"], axis=1)
        strength = np.linalg.norm((t["contractions"] - t["ranges"][:, 0]) / span, axis=1)
    played = [n for n in faces.EXPRESSIONS if n in segments]
    assert list(report["expression_frames"]) == played and "expression_match" not in report  # not guessed
    for name, frame in report["expression_frames"].items():
        first, end = segments[name]
        assert first <= frame < end and strength[frame] >= 0.99 * strength[first:end].max()
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    assert cli.main(["render", str(take), "--truth", str(bad), "--grid", "-o", str(tmp_path / "h.png")]) == 1
    assert "not a `streamer synth --truth` file" in capsys.readouterr().err
