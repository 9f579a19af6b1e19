"""`streamer solve` end to end on real files: the built-in synthetic take against its truth, and AnimFace."""

import json
from pathlib import Path

import numpy as np
import pytest

from streamer import cli

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data"


def _last_json(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _read_csv(path):
    lines = Path(path).read_text().strip().splitlines()
    header = lines[0].split(",")
    values = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    return header, values


@pytest.fixture(scope="module")
def synth_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("solve")
    take, truth, cal = folder / "demo.c3d", folder / "truth.npz", folder / "cal.npz"
    assert cli.main(["-q", "synth", "--seconds", "24", "--seed", "11", "-o", str(take), "--truth", str(truth)]) == 0
    # The skull markers named, as for AnimFace takes (tests/data/README.md): left to itself, the automatic choice
    # can take four markers that move together in a short take (the lower lids, say) for the skull.
    assert cli.main(["-q", "calibrate", str(take), "-o", str(cal), "--iterations", "100",
                     "--stable", "ForeHead_M,ForeHead_L,ForeHead_R,NoseTop"]) == 0
    return folder, take, truth, cal


def test_synth_take_contractions_come_back(synth_files, capsys):
    folder, take, truth_path, cal = synth_files
    capsys.readouterr()
    out = folder / "q.csv"
    assert cli.main(["solve", str(take), "-c", str(cal), "--rate", "1.0", "-o", str(out)]) == 0
    summary = _last_json(capsys)
    truth = np.load(truth_path)
    header, values = _read_csv(out)
    channels = list(truth["channels"])
    assert header == ["frame", "time", *channels]
    assert summary["frames"] == len(values) == len(truth["contractions"])
    assert np.array_equal(values[:, 0], np.arange(len(values)))
    assert values[:, 1] == pytest.approx(np.arange(len(values)) / 60.0, abs=1e-6)
    q = values[:, 2:]
    lo, hi = truth["ranges"].T
    assert ((q >= lo - 1e-9) & (q <= hi + 1e-9)).all()
    # The figure: per channel, the median error over the frames where the channel is engaged.
    span = hi - lo
    engaged = truth["contractions"] > lo + 0.05 * span
    error = np.abs(q - truth["contractions"]) / span
    medians = np.array([np.median(error[engaged[:, c], c]) for c in range(len(channels))])
    assert engaged.sum(axis=0).min() > 30
    assert medians.max() <= 0.05, dict(zip(channels, medians.round(3)))
    # At rate 1 the targets are the captured markers: the fit is at the noise level (0.1 mm per coordinate).
    assert summary["fit_rms_mm"] < 0.6
    assert summary["displacement_rms_mm"] > 5 * summary["fit_rms_mm"]


def test_rate_scales_the_displacement_and_keeps_the_ranges(synth_files, capsys):
    folder, take, truth_path, cal = synth_files
    capsys.readouterr()
    results = {}
    for rate in (1.0, 1.5):
        out = folder / f"q{rate}.csv"
        assert cli.main(["solve", str(take), "-c", str(cal), "--rate", str(rate), "-o", str(out)]) == 0
        results[rate] = (_last_json(capsys), _read_csv(out)[1][:, 2:])
    lo, hi = np.load(truth_path)["ranges"].T
    assert results[1.5][0]["displacement_rms_mm"] > 1.2 * results[1.0][0]["displacement_rms_mm"]
    q15 = results[1.5][1]
    assert ((q15 >= lo - 1e-9) & (q15 <= hi + 1e-9)).all()
    assert q15.mean() > results[1.0][1].mean()          # exaggerated faces need more contraction


def test_solve_errors(synth_files, capsys, tmp_path):
    folder, take, truth, cal = synth_files
    waters = DATA / "waters-simpleface"
    # A rig without a marker set cannot be solved from markers.
    assert cli.main(["solve", str(take), "-c", str(cal), "--rig", str(waters), "-o", str(tmp_path / "x.csv")]) == 2
    assert "marker set" in capsys.readouterr().err
    assert cli.main(["solve", str(take), "-c", str(cal), "--rig", "no-such-rig", "-o", str(tmp_path / "x.csv")]) == 2


@pytest.mark.parametrize("name, frames", [("JawMoCap", 1590), ("CheeksMoCap", 1499)])
def test_animface_takes_at_rate_1_5_meet_the_fit_figure(name, frames, tmp_path, capsys):
    """The issue's figure: fit_rms at most 35% of displacement_rms at Θ = 1.5, on the rig adapted to the performer
    by the calibration (skull markers named, as the data README says); the rig as built is far off on Cheeks."""
    take = DATA / "animface" / f"{name}.c3d"
    ratios = {}
    for fit in ("adapted", "as built"):
        cal = tmp_path / f"{fit}.npz"
        assert cli.main(["-q", "calibrate", str(take), "-o", str(cal), "--neutral", "0:30",
                         "--stable", "ForeHead_M,ForeHead_L,ForeHead_R,NoseTop",
                         *(["--no-rig-fit"] if fit == "as built" else [])]) == 0
        capsys.readouterr()
        out = tmp_path / "q.csv"
        assert cli.main(["solve", str(take), "-c", str(cal), "--rate", "1.5", "-o", str(out)]) == 0
        summary = _last_json(capsys)
        assert summary["rig_fit"] == fit
        assert summary["frames"] == frames and summary["markers_used"] == 41 and summary["units"] == "mm"
        assert 5.0 < summary["displacement_rms_mm"] < 15.0
        ratios[fit] = summary["fit_rms_mm"] / summary["displacement_rms_mm"]
    assert ratios["adapted"] <= 0.35, ratios
    assert ratios["adapted"] < 0.8 * ratios["as built"], ratios


def test_intact_contractions_describe_an_intact_face_and_are_counted(animface, tmp_path, capsys):
    """The Jaw take's widest openings at Θ 2 (frames 300 to 420, as a C3D of their own): solved as they are, some
    frames' contractions tear the adapted rig's face; with --intact none do, and the summary counts those limited."""
    from streamer import faces
    from streamer.core.adaptation import performer_rig
    from streamer.formats.calibration import load_calibration
    from streamer.formats.takes import read_take, write_take
    from streamer.rigs import load_rig

    whole = animface / "JawMoCap.c3d"
    excerpt = tmp_path / "jaw-wide.c3d"
    write_take(read_take(whole).slice(300, 420), excerpt)
    cal = tmp_path / "cal.npz"
    assert cli.main(["-q", "calibrate", str(whole), "-o", str(cal), "--neutral", "0:30",
                     "--stable", "ForeHead_M,ForeHead_L,ForeHead_R,NoseTop"]) == 0
    rig, _ = performer_rig(load_rig(), load_calibration(cal).rig_adaptation)
    checker, guard = faces.skin_checker(rig), faces.lid_guard(rig)
    torn, summaries = {}, {}
    for side, flags in (("as solved", []), ("intact", ["--intact"])):
        capsys.readouterr()
        out = tmp_path / f"{side}.csv"
        assert cli.main(["solve", str(excerpt), "-c", str(cal), "--rate", "2", *flags, "-o", str(out)]) == 0
        summaries[side] = _last_json(capsys)
        q = _read_csv(out)[1][:, 2:]
        torn[side] = sum(checker.check(guard.apply(faces.deform(rig, row))).torn for row in q)
    assert torn["as solved"] > 0 and torn["intact"] == 0, torn
    assert summaries["as solved"]["intact_limited_frames"] is None
    assert summaries["intact"]["intact_limited_frames"] >= torn["as solved"]
    assert summaries["intact"]["frames"] == 120
