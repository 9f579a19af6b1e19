"""streamer calibrate on the real AnimFace takes: the file it writes, checked against an independent rigid fit
and projection, and its bad-input paths (one-line errors, exit 1 or 2, no traceback)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import kabsch_reference, lbfgsb_projection, read_c3d_points


@pytest.fixture(scope="module")
def jaw_paper(animface, tmp_path_factory):
    """The full Jaw take calibrated with the paper method, neutral 0:30 (the README's rest)."""
    from streamer.cli import main

    path = tmp_path_factory.mktemp("calibrate") / "jaw-paper.npz"
    assert main(["-q", "calibrate", str(animface / "JawMoCap.c3d"), "-o", str(path), "--method", "paper",
                 "--neutral", "0:30"]) == 0
    return path


def load(path):
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def stabilised(frames, stable, neutral):
    """Frames in the neutral's head frame by an independent rigid fit (Horn) of the skull markers."""
    out = np.empty_like(frames)
    for i, frame in enumerate(frames):
        r, t = kabsch_reference(neutral[stable], frame[stable])
        out[i] = (frame - t) @ r
    return out


def last_line(err):
    lines = [line for line in err.strip().splitlines() if line.strip()]
    return lines[-1] if lines else ""


def test_paper_calibration_of_the_jaw_take(jaw_paper, animface):
    cal = load(jaw_paper)
    points, labels, _ = read_c3d_points(animface / "JawMoCap.c3d")
    assert list(cal["markers"]) == labels
    assert str(cal["method"]) == "paper" and str(cal["units"]) == "mm"
    k = len(labels)
    assert cal["basis"].shape == (3 * k, 8) and cal["weights"].shape == (8, 1590)
    assert list(cal["neutral_window"]) == [0, 30]
    assert list(cal["stable_markers"]) == [labels[i] for i in cal["stable"]] and len(cal["stable"]) >= 3
    # The neutral is the mean of the first 30 frames brought into its own head frame.
    head = stabilised(points, cal["stable"], cal["neutral"])
    np.testing.assert_allclose(head[:30].mean(axis=0), cal["neutral"], atol=0.01)
    # The offset makes the stabilised calibration matrix non-negative.
    matrix = head.reshape(1590, -1).T + cal["offset"][:, None]
    assert matrix.min() >= 0
    # D never increased over the sweeps.
    assert np.all(np.diff(cal["divergence"]) <= 1e-6 * cal["divergence"][0])


def test_file_weights_are_the_converged_weights_on_the_final_basis(jaw_paper, animface):
    cal = load(jaw_paper)
    points, _, _ = read_c3d_points(animface / "JawMoCap.c3d")
    head = stabilised(points, cal["stable"], cal["neutral"])
    matrix = head.reshape(head.shape[0], -1).T + cal["offset"][:, None]
    for j in range(0, 1590, 53):
        reference = lbfgsb_projection(cal["basis"], matrix[:, j])
        np.testing.assert_allclose(cal["weights"][:, j], reference, atol=2e-6 * reference.max())
    np.testing.assert_allclose(cal["weight_mean"], cal["weights"].mean(axis=1), rtol=1e-12)
    np.testing.assert_allclose(cal["weight_std"], cal["weights"].std(axis=1), rtol=1e-12)


def test_summary_and_automatic_neutral(cli, animface_excerpts, tmp_path):
    out_path = tmp_path / "cal.npz"
    code, out, err = cli("calibrate", animface_excerpts["Cheeks"], "-o", out_path, "--components", "6",
                         "--iterations", "100")
    assert code == 0, err
    assert "found automatically" in out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["method"] == "selective" and summary["components"] == 6 and summary["frames"] == 300
    assert summary["nmf_sweeps"] <= 100
    cal = load(out_path)
    start, end = cal["neutral_window"]
    assert summary["neutral"] == [start, end] and f"frames {start}:{end}" in out
    assert 0 <= start < end <= 300 and end - start == 30


def test_stable_none_and_named(cli, animface_excerpts, tmp_path):
    points, labels, _ = read_c3d_points(animface_excerpts["Jaw"])
    none_path = tmp_path / "none.npz"
    assert cli("calibrate", animface_excerpts["Jaw"], "-o", none_path, "--method", "paper", "--stable", "none",
               "--neutral", "0:30", "--iterations", "50")[0] == 0
    cal = load(none_path)
    assert cal["stable"].size == 0
    np.testing.assert_allclose(cal["neutral"], points[:30].mean(axis=0), atol=1e-9)
    assert (points.reshape(300, -1).T + cal["offset"][:, None]).min() >= 0  # the raw coordinates, offset
    named = tmp_path / "named.npz"
    names = "ForeHead_M,ForeHead_L,ForeHead_R,NoseTop"
    assert cli("calibrate", animface_excerpts["Jaw"], "-o", named, "--stable", names, "--neutral", "0:30",
               "--iterations", "50")[0] == 0
    assert sorted(load(named)["stable_markers"]) == sorted(names.split(","))


def test_several_takes_make_one_calibration(cli, animface_excerpts, tmp_path):
    path = tmp_path / "both.npz"
    code, out, err = cli("calibrate", animface_excerpts["Jaw"], animface_excerpts["Cheeks"], "-o", path,
                         "--method", "paper", "--neutral", "0:30", "--iterations", "50")
    assert code == 0, err
    cal = load(path)
    assert cal["weights"].shape[1] == 600
    assert json.loads(out.strip().splitlines()[-1])["frames"] == 600


def test_takes_with_gaps_calibrate(cli, animface_excerpts, tmp_path):
    path = tmp_path / "gaps.npz"
    code, _, err = cli("calibrate", animface_excerpts["JawGaps"], "-o", path, "--neutral", "0:30",
                       "--iterations", "50")
    assert code == 0, err
    cal = load(path)
    assert cal["weights"].shape[1] == 300 and np.isfinite(cal["weights"]).all()


# ------------------------------------------------------------------------------------------ bad input
def write_bytes(path, data):
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("case", ["missing", "garbage", "truncated", "unknown_method", "neutral_reversed",
                                  "neutral_text", "neutral_outside", "components", "stable_unknown",
                                  "stable_two", "other_markers", "unwritable"])
def test_bad_input_gives_one_line_error_and_exit_code(case, cli, animface_excerpts, tmp_path):
    jaw = animface_excerpts["Jaw"]
    out = tmp_path / "cal.npz"
    args, code_expected, fragment = None, None, None
    if case == "missing":
        args, code_expected, fragment = [tmp_path / "absent.c3d", "-o", out], 2, "absent.c3d"
    elif case == "garbage":
        bad = write_bytes(tmp_path / "garbage.c3d", b"this is not a C3D file at all" * 40)
        args, code_expected, fragment = [bad, "-o", out], 1, "garbage.c3d"
    elif case == "truncated":
        bad = write_bytes(tmp_path / "cut.c3d", jaw.read_bytes()[:5000])
        args, code_expected, fragment = [bad, "-o", out], 1, "cut.c3d"
    elif case == "unknown_method":
        args, code_expected, fragment = [jaw, "-o", out, "--method", "magic"], 2, "magic"
    elif case == "neutral_reversed":
        args, code_expected, fragment = [jaw, "-o", out, "--neutral", "30:10"], 2, "30:10"
    elif case == "neutral_text":
        args, code_expected, fragment = [jaw, "-o", out, "--neutral", "start"], 2, "start"
    elif case == "neutral_outside":
        args, code_expected, fragment = [jaw, "-o", out, "--neutral", "280:400"], 2, "280:400"
    elif case == "components":
        args, code_expected, fragment = [jaw, "-o", out, "--components", "0"], 2, "components"
    elif case == "stable_unknown":
        args, code_expected, fragment = [jaw, "-o", out, "--stable", "ForeHead_M,ForeHead_L,Antenna"], 2, "Antenna"
    elif case == "stable_two":
        args, code_expected, fragment = [jaw, "-o", out, "--stable", "ForeHead_M,ForeHead_L"], 2, "3"
    elif case == "other_markers":
        from streamer.core.take import Take
        from streamer.formats.takes import write_take

        other = tmp_path / "other.npz"
        rng = np.random.default_rng(0)
        write_take(Take(markers=tuple(f"P{i}" for i in range(41)), frames=rng.normal(0, 30, (60, 41, 3)), rate=60.0),
                   other)
        args, code_expected, fragment = [jaw, other, "-o", out], 1, "marker set"
    elif case == "unwritable":
        args, code_expected, fragment = [jaw, "-o", tmp_path / "no" / "such" / "cal.npz", "--iterations", "5"], 1, \
            "cannot write"
    code, stdout, err = cli("calibrate", *args)
    assert code == code_expected, err
    assert "Traceback" not in err
    line = last_line(err)
    assert line.startswith("streamer calibrate: error:"), err
    assert fragment in line, line
    assert not out.exists() or case == "unwritable"


def take_with_a_marker_never_seen(source, path):
    from streamer.formats.takes import read_take, write_take

    take = read_take(source)
    frames = take.frames.copy()
    frames[:, take.markers.index("Mouth_Lend")] = np.nan
    write_take(take.replace(frames=frames), path)
    return path


def test_a_marker_never_seen_in_the_neutral_range_is_a_clear_input_error(cli, animface_excerpts, tmp_path):
    source = take_with_a_marker_never_seen(animface_excerpts["Jaw"], tmp_path / "hidden.c3d")
    code, _, err = cli("calibrate", source, "-o", tmp_path / "cal.npz", "--neutral", "0:30")
    assert code == 1 and "Traceback" not in err
    assert "missing in every frame of the neutral range 0:30" in last_line(err)


def test_a_marker_never_seen_gives_only_the_error_line(streamer_process, animface_excerpts, tmp_path):
    # A real process: in this one pytest would catch the warnings before they reach stderr.
    source = take_with_a_marker_never_seen(animface_excerpts["Jaw"], tmp_path / "hidden.c3d")
    result = streamer_process("calibrate", source, "-o", tmp_path / "cal.npz", "--neutral", "0:30")
    assert result.returncode == 1
    assert [line for line in result.stderr.splitlines() if line.strip()] == [last_line(result.stderr)]


def test_bad_input_through_the_installed_command(streamer_process, tmp_path):
    bad = write_bytes(tmp_path / "garbage.c3d", b"\x00" * 700)
    result = streamer_process("calibrate", bad, "-o", tmp_path / "cal.npz")
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    assert last_line(result.stderr).startswith("streamer calibrate: error:") and "garbage.c3d" in result.stderr
    result = streamer_process("calibrate", tmp_path / "absent.trc", "-o", tmp_path / "cal.npz")
    assert result.returncode == 2 and "absent.trc" in last_line(result.stderr)


def test_calibrate_adapts_the_rig_to_the_performer_unless_told_not_to(cli, animface_excerpts, tmp_path):
    path = tmp_path / "adapted.npz"
    code, out, err = cli("calibrate", animface_excerpts["Cheeks"], "-o", path, "--neutral", "0:30",
                         "--iterations", "50")
    assert code == 0, err
    fit = json.loads(out.strip().splitlines()[-1])["rig_fit"]
    assert fit["rig"] == "streamer-face" and fit["frames"] == 300
    assert fit["fit_ratio_adapted"] < 0.8 * fit["fit_ratio_template"]
    assert "rig streamer-face adapted to the performer" in out
    cal = load(path)
    assert cal["rig_fit_corrections"].shape == (len(cal["rig_fit_channels"]), 41, 3)
    assert json.loads(str(cal["rig_fit"]))["rig"] == "streamer-face"
    plain = tmp_path / "plain.npz"
    code, out, err = cli("calibrate", animface_excerpts["Cheeks"], "-o", plain, "--neutral", "0:30",
                         "--iterations", "50", "--no-rig-fit")
    assert code == 0, err
    assert json.loads(out.strip().splitlines()[-1])["rig_fit"] == "off" and "rig_fit" not in load(plain)
    # The NMF part is the same either way.
    np.testing.assert_array_equal(load(plain)["basis"], cal["basis"])


WATERS = Path(__file__).resolve().parents[1] / "data" / "waters-simpleface"


def test_a_rig_it_cannot_adapt_is_skipped_with_the_reason(cli, animface_excerpts, tmp_path):
    """Waters' face has no marker set (it gives no regions either): the calibration is made, the rig fit is not,
    and the summary says why."""
    code, out, err = cli("calibrate", animface_excerpts["Cheeks"], "-o", tmp_path / "w.npz", "--neutral",
                         "0:30", "--iterations", "20", "--rig", WATERS)
    assert code == 0, err
    assert "no marker set" in json.loads(out.strip().splitlines()[-1])["rig_fit"]
    assert "rig not adapted" in out


def test_a_bad_rig_fit_strength_is_a_one_line_usage_error(cli, animface_excerpts, tmp_path):
    code, out, err = cli("calibrate", animface_excerpts["Cheeks"], "-o", tmp_path / "s.npz", "--neutral", "0:30",
                         "--iterations", "20", "--rig-fit-strength", "0")
    assert code == 2 and "strength" in last_line(err) and "Traceback" not in err


def test_a_take_longer_than_the_caps_says_what_its_fits_learnt_from(cli, animface_excerpts, tmp_path, monkeypatch):
    from streamer.core import adaptation, methods

    monkeypatch.setattr(methods, "NMF_MAX_FRAMES", 120)
    monkeypatch.setattr(adaptation, "DEFAULT_MAX_FRAMES", 150)
    code, out, err = cli("calibrate", animface_excerpts["Cheeks"], "-o", tmp_path / "cal.npz", "--neutral", "0:30",
                         "--iterations", "50")
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["frames"] == 300 and summary["nmf_basis_frames"] == 120
    assert summary["rig_fit"]["frames"] == 150 and summary["rig_fit"]["take_frames"] == 300
    assert "NMF basis learnt from 120 of the 300 frames" in out and "learnt from 150 of its 300 frames" in out
    assert load(tmp_path / "cal.npz")["weights"].shape[1] == 300
